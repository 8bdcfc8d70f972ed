"""Whether a HEIC/HEIF file turns its image itself: an `irot` (rotation) or `imir` (mirror) item property
in its `meta` box (ISO/IEC 23008-12). libheif applies those when decoding and pillow-heif then resets
the EXIF orientation to 1; a file without them (written by a tool that kept the orientation only in
EXIF) decodes as stored, and its EXIF orientation is still to be applied (`polarface.io.images`)."""

from __future__ import annotations

import struct
from pathlib import Path

TRANSFORM_BOXES = (b"irot", b"imir")
MAX_META_BYTES = 64 << 20


def _boxes(data: bytes, start: int, end: int):
    """(type, content start, end) of the boxes in data[start:end]."""
    i = start
    while i + 8 <= end:
        size, kind = struct.unpack(">I4s", data[i:i + 8])
        head = 8
        if size == 1 and i + 16 <= end:
            size, head = struct.unpack(">Q", data[i + 8:i + 16])[0], 16
        elif size == 0:
            size = end - i
        if size < head:
            return
        yield kind, i + head, min(i + size, end)
        i += size


def _meta(path: Path) -> bytes | None:
    """The top-level `meta` box's content (after its version and flags), read without the image data."""
    with open(path, "rb") as fh:
        while True:
            head = fh.read(8)
            if len(head) < 8:
                return None
            size, kind = struct.unpack(">I4s", head)
            got = 8
            if size == 1:
                size, got = struct.unpack(">Q", fh.read(8))[0], 16
            if size < got:  # 0 (to the end of the file) or broken: no meta box we can use
                return None
            if kind == b"meta":
                return fh.read(size - got)[4:] if size - got <= MAX_META_BYTES else None
            fh.seek(size - got, 1)


def has_transform(path: str | Path) -> bool:
    """True if the file's item properties include a rotation or a mirror (libheif applies them)."""
    try:
        meta = _meta(Path(path))
    except (OSError, struct.error):
        return False
    if not meta:
        return False
    for kind, a, b in _boxes(meta, 0, len(meta)):
        if kind == b"iprp":
            for k2, a2, b2 in _boxes(meta, a, b):
                if k2 == b"ipco" and any(k3 in TRANSFORM_BOXES for k3, _, _ in _boxes(meta, a2, b2)):
                    return True
    return False


def orientation_to_apply(path: Path, exif_orientation) -> int:
    """The EXIF orientation still to apply to a decoded HEIC/HEIF: libheif has applied the file's own
    rotation/mirror (`irot`/`imir`) if it has one (pillow-heif then resets the EXIF tag to 1 and keeps
    the file's value as info['original_orientation']); a file without them decodes as stored, so its
    EXIF orientation (`exif_orientation`, the file's value) is applied here."""
    o = int(exif_orientation or 1)
    return o if 1 < o <= 8 and not has_transform(path) else 1
