"""What a HEIC/HEIF file says of its image, read without decoding it (ISO/IEC 23008-12 item properties in
its `meta` box): the size it states (`ispe`, `spatial_extent`), and whether it turns its image itself, by
an `irot` (rotation) or `imir` (mirror) property. libheif applies those when decoding and pillow-heif then
resets the EXIF orientation to 1; a file without them (written by a tool that kept the orientation only
in EXIF) decodes as stored, and its EXIF orientation is still to be applied (`polarface.io.images`)."""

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


def _properties(path: Path):
    """(type, content start, end, meta) of every item property (`meta/iprp/ipco/*`) of the file; none
    where the file has no readable meta box."""
    try:
        meta = _meta(Path(path))
    except (OSError, struct.error):
        return
    if not meta:
        return
    for kind, a, b in _boxes(meta, 0, len(meta)):
        if kind == b"iprp":
            for k2, a2, b2 in _boxes(meta, a, b):
                if k2 == b"ipco":
                    for k3, a3, b3 in _boxes(meta, a2, b2):
                        yield k3, a3, b3, meta


def has_transform(path: str | Path) -> bool:
    """True if the file's item properties include a rotation or a mirror (libheif applies them)."""
    return any(kind in TRANSFORM_BOXES for kind, _, _, _ in _properties(Path(path)))


def spatial_extent(path: str | Path) -> tuple[int, int] | None:
    """The largest (width, height) any `ispe` (image spatial extents) property of the file states, as
    stored (before irot), or None where it has none: what libheif would allocate to decode it, read
    without decoding (Pillow's lazy open may report another item's, e.g. a tile's, size)."""
    sizes = [struct.unpack(">II", meta[a + 4:a + 12]) for kind, a, b, meta in _properties(Path(path))
             if kind == b"ispe" and b - a >= 12]  # version and flags (4 bytes), width, height
    return max(sizes, key=lambda wh: wh[0] * wh[1]) if sizes else None


def orientation_to_apply(path: Path, exif_orientation) -> int:
    """The EXIF orientation still to apply to a decoded HEIC/HEIF: libheif has applied the file's own
    rotation/mirror (`irot`/`imir`) if it has one (pillow-heif then resets the EXIF tag to 1 and keeps
    the file's value as info['original_orientation']); a file without them decodes as stored, so its
    EXIF orientation (`exif_orientation`, the file's value) is applied here."""
    o = int(exif_orientation or 1)
    return o if 1 < o <= 8 and not has_transform(path) else 1
