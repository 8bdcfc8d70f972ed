"""Image dimensions read from the file header, before any pixel is decoded.

A 100 000 x 100 000 PNG is a few kilobytes on disk and ~40 GB decoded: every image polarface reads
(frames, masks, attenuation maps, textures of a run directory) is first checked here against a
stated maximum (`MAX_IMAGE_PIXELS`, `MAX_IMAGE_SIDE`, `MAX_DECODED_BYTES`) and, where the size is known
in advance (a frame's manifest `w`/`h`, the run's albedo size), against that size.

The format is the one the file's first bytes say, whatever its name ends in (a JPEG named `.png` is
decoded as a JPEG by OpenCV, so it is checked as one): PNG's IHDR chunk; JPEG and HEIF through Pillow's
lazy `Image.open` (no decoding; EXIF orientation applied to the size); EXR through OpenEXR's header-only
read; TIFF (DNG) by walking its image directories (the largest image in them); WebP from its first chunk. A file that
is none of these, and not another format Pillow can read the header of, is refused before decoding. A
file much larger than its decoded pixels (`MAX_SLACK_BYTES` more than twice them: a sparse file, a
PNG followed by gigabytes of zeros) is refused before it is read.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

from polarface.errors import InputError
from polarface.io.heif_boxes import orientation_to_apply, spatial_extent

MAX_IMAGE_SIDE = 32768  # pixels, either side
MAX_IMAGE_PIXELS = 1 << 28  # width x height (268 M; a 16384 x 16384 texture; float32 RGB: 3 GiB decoded)
MAX_EXR_CHANNELS = 16
MAX_DECODED_BYTES = 1 << 32  # every channel as float32 (4 GiB: 2^28 pixels of RGBA)
MAX_SLACK_BYTES = 16 << 20  # metadata (EXIF, ICC, previews) a file may hold beyond twice its raw pixels
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels (a palette decodes to RGB)
_TIFF_MAX_IFDS = 256


@dataclass(frozen=True)
class ImageHeader:
    width: int
    height: int
    channels: int | None = None  # where the header says
    sample_bytes: int | None = None  # bytes a decoded sample takes (before the float32 conversion)
    kind: str = ""  # the format the bytes say: "PNG", "JPEG", "EXR", "TIFF", "HEIF", "WebP", or Pillow's name

    def raw_bytes(self) -> int:
        """The decoded pixels' bytes in the file's own sample type (4 channels of 4 bytes where unknown)."""
        return self.width * self.height * (self.channels or 4) * (self.sample_bytes or 4)


def sniff_format(head: bytes) -> str | None:
    """The image format the first bytes of a file say (None: not one of the formats polarface knows)."""
    if head.startswith(_PNG_SIGNATURE):
        return "PNG"
    if head.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if head.startswith(b"v/1\x01"):
        return "EXR"
    if head[:4] in (b"II*\0", b"MM\0*"):
        return "TIFF"
    if head[4:8] == b"ftyp":
        return "HEIF"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WebP"
    return None


def _png_header(path: Path) -> ImageHeader | None:
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None  # not a (complete) PNG header: the decoder reports it
    w, h, bits, colour = struct.unpack(">IIBB", head[16:26])
    return ImageHeader(w, h, _PNG_CHANNELS.get(colour, 4), 2 if bits == 16 else 1, "PNG")


def pillow_image():
    """`PIL.Image`, its decompression-bomb check set to polarface's own limit (which is checked first, so
    Pillow's DecompressionBombError, raised past twice its limit, never comes up)."""
    from PIL import Image as PILImage

    PILImage.MAX_IMAGE_PIXELS = MAX_IMAGE_PIXELS
    return PILImage


def _pillow_header(path: Path, heif: bool) -> ImageHeader | None:
    PILImage = pillow_image()  # noqa: N806

    if heif:
        try:
            import pillow_heif
        except ImportError:
            return None  # the reader explains how to install it
        pillow_heif.register_heif_opener()
    PILImage.MAX_IMAGE_PIXELS = None  # the size is checked here, against polarface's limits (restored below)
    try:
        with PILImage.open(path) as im:  # lazy: reads the header only
            w, h = im.size
            kind, bands = im.format or "image", len(im.getbands())
            try:
                orientation = im.getexif().get(0x0112, 1)
            except Exception:  # noqa: BLE001  # a broken EXIF block: the decoder decides
                orientation = 1
            if heif:  # libheif turns the image by its irot/imir; one with neither is turned by EXIF
                orientation = orientation_to_apply(path, im.info.get("original_orientation"))
    except Exception:  # noqa: BLE001
        return None  # unreadable header: the decoder reports it
    finally:
        PILImage.MAX_IMAGE_PIXELS = MAX_IMAGE_PIXELS
    if heif:  # what libheif would allocate (an item's stated size; coded sizes are padded, so only past the limits)
        stated = spatial_extent(path)
        if stated is not None and (max(stated) > MAX_IMAGE_SIDE or stated[0] * stated[1] > MAX_IMAGE_PIXELS):
            w, h = stated
    if orientation in (5, 6, 7, 8):
        w, h = h, w
    return ImageHeader(w, h, max(bands, 1), 2 if heif else None, kind)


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
    return ImageHeader(int(x1) - int(x0) + 1, int(y1) - int(y0) + 1, n, 4, "EXR")


def _tiff_header(path: Path) -> ImageHeader | None:
    """The largest width and height in a TIFF's image directories (IFD chain and SubIFDs: a DNG's raw
    image is in one), or None where the structure cannot be read (the decoder reports it)."""
    w = h = 0
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size

        def read(at: int, n: int) -> bytes:
            if at < 0 or at + n > size:
                raise ValueError("offset outside the file")
            f.seek(at)
            return f.read(n)

        try:
            head = read(0, 8)
            end = "<" if head[:2] == b"II" else ">"
            todo, seen = [struct.unpack(end + "I", head[4:8])[0]], set()
            while todo and len(seen) < _TIFF_MAX_IFDS:
                at = todo.pop()
                if at == 0 or at in seen:
                    continue
                seen.add(at)
                (n,) = struct.unpack(end + "H", read(at, 2))
                entries = read(at + 2, 12 * n + 4)
                for i in range(n):
                    tag, typ, count, value = struct.unpack(end + "HHI4s", entries[12 * i:12 * i + 12])
                    scalar = struct.unpack(end + "H", value[:2])[0] if typ == 3 else struct.unpack(end + "I", value)[0]
                    if tag == 256:
                        w = max(w, scalar)
                    elif tag == 257:
                        h = max(h, scalar)
                    elif tag == 330 and typ in (4, 13):  # SubIFDs
                        offsets = value if count == 1 else read(scalar, 4 * min(count, _TIFF_MAX_IFDS))
                        todo += struct.unpack(end + "I" * (len(offsets) // 4), offsets)
                todo.append(struct.unpack(end + "I", entries[12 * n:])[0])
        except (ValueError, struct.error):
            return None
    return ImageHeader(w, h, 3, 2, "TIFF") if w and h else None


def _webp_header(path: Path) -> ImageHeader | None:
    """A WebP's canvas (VP8X) or frame (VP8, VP8L) size from its first chunk."""
    with open(path, "rb") as f:
        head = f.read(30)
    if len(head) < 30:
        return None
    chunk = head[12:16]
    if chunk == b"VP8X":
        w, h = int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1
    elif chunk == b"VP8 " and head[23:26] == b"\x9d\x01\x2a":
        w, h = (struct.unpack("<H", head[i:i + 2])[0] & 0x3FFF for i in (26, 28))
    elif chunk == b"VP8L" and head[20] == 0x2F:
        bits = int.from_bytes(head[21:25], "little")
        w, h = (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    else:
        return None
    return ImageHeader(w, h, 4, 1, "WebP")


def read_image_header(path: str | Path) -> ImageHeader | None:
    """The image's size from its header, in the format its bytes say (whatever the file is called).
    None where a known format's header cannot be read (the decoder then reports the file as broken);
    InputError for a file that is no image format polarface knows."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(16)
        if not head:
            return None  # empty: the decoder reports it
        kind = sniff_format(head)
        if kind == "PNG":
            return _png_header(path)
        if kind == "EXR":
            return _exr_header(path)
        if kind == "TIFF":
            return _tiff_header(path)
        if kind == "WebP":
            return _webp_header(path)
        hdr = _pillow_header(path, heif=kind == "HEIF")  # JPEG, HEIF; or another format (BMP, PPM, ...)
    except OSError:
        return None
    if hdr is None and kind is None:
        raise InputError(path, f"is not an image polarface reads (it starts with {head[:8]!r})",
                         expected="a PNG, JPEG, OpenEXR, DNG/TIFF, HEIC/HEIF or WebP file")
    return hdr


def check_image_header(path: str | Path, *, expected: tuple[int, int] | None = None,
                       max_pixels: int = MAX_IMAGE_PIXELS, key: str | None = None,
                       frame: int | None = None, expected_source: str = "the manifest says") -> ImageHeader | None:
    """InputError unless the header's size is within the limits (and equals `expected` = (w, h); a TIFF/DNG's
    largest directory is held to the limits only: its decoded size is the raw crop)."""
    hdr = read_image_header(path)
    if hdr is None:
        return None
    w, h = hdr.width, hdr.height
    if w <= 0 or h <= 0:
        raise InputError(path, f"image header says {w}x{h} pixels", key=key, frame=frame,
                         expected="a positive width and height")
    if expected is not None and hdr.kind != "TIFF" and (w, h) != tuple(expected):
        raise InputError(path, f"image is {w}x{h} but {expected_source} w={expected[0]}, h={expected[1]}",
                         key=key, frame=frame, expected=f"a {expected[0]}x{expected[1]} image")
    if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE or w * h > max_pixels:
        raise InputError(path, f"{hdr.kind} header says {w}x{h} pixels, too large to decode", key=key, frame=frame,
                         expected=f"at most {MAX_IMAGE_SIDE} pixels a side and {max_pixels} pixels in all")
    if hdr.channels is not None and hdr.channels > MAX_EXR_CHANNELS:
        raise InputError(path, f"EXR header lists {hdr.channels} channels", key=key, frame=frame,
                         expected=f"at most {MAX_EXR_CHANNELS} channels")
    decoded = w * h * (hdr.channels or 4) * 4
    if decoded > MAX_DECODED_BYTES:
        raise InputError(path, f"{w}x{h} pixels of {hdr.channels or 4} channels would take {decoded >> 20} MiB "
                         "decoded, too large to decode", key=key, frame=frame,
                         expected=f"at most {MAX_DECODED_BYTES >> 20} MiB of float32 samples")
    on_disk = Path(path).stat().st_size
    if on_disk > 2 * hdr.raw_bytes() + MAX_SLACK_BYTES:
        raise InputError(path, f"file is {on_disk} bytes for a {w}x{h} {hdr.kind} image", key=key, frame=frame,
                         expected=f"at most twice its pixels' bytes plus {MAX_SLACK_BYTES >> 20} MiB")
    return hdr
