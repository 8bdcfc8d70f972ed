"""Image dimensions read from the file header, before any pixel is decoded.

A 100 000 x 100 000 PNG is a few kilobytes on disk and ~40 GB decoded: every image polarface reads
(frames, masks, attenuation maps, textures of a run directory) is first checked here against a
stated maximum (`MAX_IMAGE_PIXELS`, `MAX_IMAGE_SIDE`) and, where the size is known in advance (a
frame's manifest `w`/`h`, the run's albedo size), against that size. Only the header is read: PNG's
IHDR chunk, JPEG/HEIF through Pillow's lazy `Image.open` (no decoding; EXIF orientation applied to
the size), EXR through OpenEXR's header-only read.
"""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

from polarface.errors import InputError
from polarface.io.heif_boxes import orientation_to_apply

MAX_IMAGE_SIDE = 32768  # pixels, either side
MAX_IMAGE_PIXELS = 1 << 28  # width x height (268 M; a 16384 x 16384 texture; float32 RGB: 3 GiB decoded)
MAX_EXR_CHANNELS = 16
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class ImageHeader:
    width: int
    height: int
    channels: int | None = None  # where the header says (EXR)


def _png_header(path: Path) -> ImageHeader | None:
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None  # not a PNG: the decoder reports it
    w, h = struct.unpack(">II", head[16:24])
    return ImageHeader(w, h)


def _pillow_header(path: Path, heif: bool) -> ImageHeader | None:
    from PIL import Image as PILImage

    if heif:
        try:
            import pillow_heif
        except ImportError:
            return None  # the reader explains how to install it
        pillow_heif.register_heif_opener()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PILImage.DecompressionBombWarning)
            with PILImage.open(path) as im:  # lazy: reads the header only
                w, h = im.size
                try:
                    orientation = im.getexif().get(0x0112, 1)
                except Exception:  # noqa: BLE001  # a broken EXIF block: the decoder decides
                    orientation = 1
                if heif:  # libheif turns the image by its irot/imir; one with neither is turned by EXIF
                    orientation = orientation_to_apply(path, im.info.get("original_orientation"))
    except PILImage.DecompressionBombError as exc:
        raise InputError(path, f"image is too large to decode ({exc})",
                         expected=f"at most {MAX_IMAGE_PIXELS} pixels") from None
    except Exception:  # noqa: BLE001
        return None  # unreadable header: the decoder reports it
    if orientation in (5, 6, 7, 8):
        w, h = h, w
    return ImageHeader(w, h)


def _exr_header(path: Path) -> ImageHeader | None:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as exr:
            header = exr.header()
            chans = header.get("channels")
            (x0, y0), (x1, y1) = header["dataWindow"]
    except Exception:  # noqa: BLE001
        return None  # the decoder reports it
    n = len(chans) if chans is not None else None
    return ImageHeader(int(x1) - int(x0) + 1, int(y1) - int(y0) + 1, n)


def read_image_header(path: str | Path) -> ImageHeader | None:
    """The image's size from its header (None where the header cannot be read: the decoder then
    reports the file as broken). Only PNG, JPEG, HEIC/HEIF and EXR are known."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".png":
            return _png_header(path)
        if suffix in (".jpg", ".jpeg"):
            return _pillow_header(path, heif=False)
        if suffix in (".heic", ".heif"):
            return _pillow_header(path, heif=True)
        if suffix == ".exr":
            return _exr_header(path)
    except OSError:
        return None
    return None


def check_image_header(path: str | Path, *, expected: tuple[int, int] | None = None,
                       max_pixels: int = MAX_IMAGE_PIXELS, key: str | None = None,
                       frame: int | None = None, expected_source: str = "the manifest says") -> ImageHeader | None:
    """InputError unless the header's size is within the limits (and equals `expected` = (w, h))."""
    hdr = read_image_header(path)
    if hdr is None:
        return None
    w, h = hdr.width, hdr.height
    if w <= 0 or h <= 0:
        raise InputError(path, f"image header says {w}x{h} pixels", key=key, frame=frame,
                         expected="a positive width and height")
    if expected is not None and (w, h) != tuple(expected):
        raise InputError(path, f"image is {w}x{h} but {expected_source} w={expected[0]}, h={expected[1]}",
                         key=key, frame=frame, expected=f"a {expected[0]}x{expected[1]} image")
    if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE or w * h > max_pixels:
        raise InputError(path, f"image header says {w}x{h} pixels, too large to decode", key=key, frame=frame,
                         expected=f"at most {MAX_IMAGE_SIDE} pixels a side and {max_pixels} pixels in all")
    if hdr.channels is not None and hdr.channels > MAX_EXR_CHANNELS:
        raise InputError(path, f"EXR header lists {hdr.channels} channels", key=key, frame=frame,
                         expected=f"at most {MAX_EXR_CHANNELS} channels")
    return hdr
