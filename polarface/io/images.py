"""Image files in and out: PNG (8/16 bit), JPEG, HEIC/HEIF, OpenEXR and (read only) DNG, as HxWxC
float32 numpy arrays.

Integer formats are returned as ENCODED values in [0, 1] (no transfer function is applied here; see
`polarface.io.colour` for sRGB <-> linear). EXR files are returned as their raw (linear) float values,
DNG raw photos as linear camera-white-balanced sRGB-primaries values in [0, 1] (rawpy/LibRaw, gamma 1,
no auto brightening), flagged `is_float` like EXR because they are linear. The EXIF orientation is
applied to JPEG, HEIC, PNG and DNG, so pixels come out the way the camera showed them.

PNG is read and written with OpenCV because Pillow silently reduces 16-bit RGB PNGs to 8 bit.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from polarface.errors import InputError, require_optional
from polarface.io.atomic import atomic_path, write_bytes_atomic
from polarface.io.heif_boxes import orientation_to_apply
from polarface.io.image_header import check_image_header, pillow_image

PNG_SUFFIXES = (".png",)
JPEG_SUFFIXES = (".jpg", ".jpeg")
HEIF_SUFFIXES = (".heic", ".heif")
EXR_SUFFIXES = (".exr",)
DNG_SUFFIXES = (".dng",)
IMAGE_SUFFIXES = PNG_SUFFIXES + JPEG_SUFFIXES + HEIF_SUFFIXES + EXR_SUFFIXES + DNG_SUFFIXES
_EXPECTED_FORMATS = "an image file ending in " + ", ".join(IMAGE_SUFFIXES)


@dataclass(frozen=True)
class Image:
    """A decoded image.

    pixels: float32 HxWxC (C = 1, 3 or 4). ENCODED values in [0, 1] for integer formats, raw linear
    values for EXR and DNG. is_float: True for EXR and DNG (linear values). bit_depth: 8 or 16 for
    integer formats and DNG; 16 (half) or 32 for EXR. path: the file it was read from.
    """

    pixels: np.ndarray
    is_float: bool
    bit_depth: int
    path: str

    @property
    def height(self) -> int:
        """Number of pixel rows."""
        return int(self.pixels.shape[0])

    @property
    def width(self) -> int:
        """Number of pixel columns."""
        return int(self.pixels.shape[1])

    @property
    def channels(self) -> int:
        """Number of channels (1, 3 or 4)."""
        return int(self.pixels.shape[2])


def read_image(path: str | Path, *, expected_size: tuple[int, int] | None = None) -> Image:
    """Read a PNG, JPEG, HEIC/HEIF, EXR or DNG file; every failure is an `InputError` naming the file.

    The header is checked first (`polarface.io.image_header`: the stated maximum size and, if given,
    `expected_size` = (w, h)), so an oversized image is refused before anything is decoded."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(path, f"unsupported image file extension '{path.suffix}'", expected=_EXPECTED_FORMATS)
    if not path.is_file():
        raise InputError(path, "image file not found", expected="an existing readable file")
    check_image_header(path, expected=expected_size)
    if suffix in PNG_SUFFIXES:
        return _read_png(path)
    if suffix in EXR_SUFFIXES:
        return _read_exr(path)
    if suffix in DNG_SUFFIXES:
        return _read_dng(path)
    return _read_pillow(path, heif=suffix in HEIF_SUFFIXES)


def _as_hwc(pixels: np.ndarray) -> np.ndarray:
    """Give a 2-D array a trailing channel axis of size 1."""
    return pixels[:, :, None] if pixels.ndim == 2 else pixels


def _read_png(path: Path) -> Image:
    """Decode a PNG with OpenCV (keeps 16 bit), BGR(A) -> RGB(A), scale to [0, 1]."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
        raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    except (OSError, cv2.error) as exc:
        raise InputError(path, f"cannot decode PNG image: {exc}", expected="a valid PNG file") from None
    if raw is None:
        raise InputError(path, "cannot decode PNG image (corrupt or not a PNG)", expected="a valid PNG file")
    if raw.dtype == np.uint8:
        scale, bits = 255.0, 8
    elif raw.dtype == np.uint16:
        scale, bits = 65535.0, 16
    else:
        raise InputError(path, f"unsupported PNG sample type {raw.dtype}", expected="8- or 16-bit PNG")
    raw = _as_hwc(raw)
    if raw.shape[2] == 3:
        raw = raw[:, :, ::-1]
    elif raw.shape[2] == 4:
        raw = raw[:, :, [2, 1, 0, 3]]
    elif raw.shape[2] == 2:  # grey + alpha (OpenCV normally expands this to BGRA already)
        raw = np.concatenate([raw[:, :, :1]] * 3 + [raw[:, :, 1:]], axis=2)
    pixels = np.ascontiguousarray(raw, dtype=np.float32) / np.float32(scale)
    pixels = apply_exif_orientation(pixels, _png_orientation(path))
    return Image(pixels=pixels, is_float=False, bit_depth=bits, path=str(path))


def _png_orientation(path: Path) -> int:
    """The EXIF orientation (1..8) of a PNG's eXIf chunk, 1 if it has none (OpenCV ignores it)."""
    PILImage = pillow_image()  # noqa: N806

    try:
        with PILImage.open(path) as im:  # reads the chunks before the image data only
            if "exif" not in im.info:  # (an eXIf chunk must come before IDAT)
                return 1
            value = int(im.getexif().get(0x0112, 1) or 1)
    except (OSError, ValueError, KeyError, TypeError, SyntaxError, struct.error):
        return 1  # the pixels decoded with OpenCV; a broken EXIF block is not worth refusing the file
    return value if 1 <= value <= 8 else 1


def apply_exif_orientation(pixels: np.ndarray, orientation: int) -> np.ndarray:
    """Turn HxW[xC] pixels stored with EXIF `orientation` (1..8) upright (what Pillow's exif_transpose does)."""
    a = np.asarray(pixels)
    if orientation == 2:
        a = a[:, ::-1]
    elif orientation == 3:
        a = a[::-1, ::-1]
    elif orientation == 4:
        a = a[::-1]
    elif orientation == 5:
        a = a.swapaxes(0, 1)
    elif orientation == 6:
        a = np.rot90(a, k=-1)
    elif orientation == 7:
        a = a[::-1, ::-1].swapaxes(0, 1)
    elif orientation == 8:
        a = np.rot90(a, k=1)
    return np.ascontiguousarray(a)


def _read_dng(path: Path) -> Image:
    """Demosaic a DNG with rawpy (LibRaw): linear (gamma 1), camera white balance, no auto brightening,
    16-bit, sRGB primaries, the file's orientation applied; returned as linear [0, 1] floats
    (1 = the file's white level)."""
    rawpy = require_optional("rawpy", "capture", f"{path}: reading a DNG raw photo")
    try:
        with rawpy.imread(str(path)) as raw:
            # adjust_maximum_thr=0: scale by the file's white level, not by this photo's brightest
            # pixel (LibRaw's default), or frames with highlights would be darkened differently
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                  output_color=rawpy.ColorSpace.sRGB, adjust_maximum_thr=0.0)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise InputError(path, f"cannot decode DNG image: {exc}", expected="a valid DNG file") from None
    pixels = np.ascontiguousarray(_as_hwc(rgb), dtype=np.float32) / np.float32(65535.0)
    return Image(pixels=pixels, is_float=True, bit_depth=16, path=str(path))


def _register_heif(path: Path) -> None:
    """Register the pillow_heif opener, or explain how to install it."""
    require_optional("pillow_heif", "capture", f"{path}: reading a HEIC/HEIF photo",
                     package="pillow-heif").register_heif_opener()


def _read_heif_deep(path: Path) -> Image | None:
    """A 10/12-bit HEIC as 16-bit (pillow-heif scales the samples to 16 bits; libheif has applied the
    file's rotation and mirror), or None for an 8-bit one (read through Pillow like a JPEG)."""
    import pillow_heif

    try:
        hf = pillow_heif.open_heif(path, convert_hdr_to_8bit=False)
        if int(hf.info.get("bit_depth", 8) or 8) <= 8:
            return None
        arr = np.asarray(hf)
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(path, f"cannot decode HEIC/HEIF image: {exc}", expected="a valid HEIC/HEIF file") from None
    if arr.dtype != np.uint16:
        return None
    pixels = np.ascontiguousarray(_as_hwc(arr), dtype=np.float32) / np.float32(65535.0)
    pixels = apply_exif_orientation(pixels, orientation_to_apply(path, pillow_heif.set_orientation(dict(hf.info))))
    return Image(pixels=pixels, is_float=False, bit_depth=16, path=str(path))


def _read_pillow(path: Path, heif: bool) -> Image:
    """Decode a JPEG or HEIC/HEIF with Pillow, applying the EXIF orientation."""
    from PIL import ImageOps, UnidentifiedImageError

    PILImage = pillow_image()  # noqa: N806

    if heif:
        _register_heif(path)
        deep = _read_heif_deep(path)
        if deep is not None:
            return deep
    kind = "HEIC/HEIF" if heif else "JPEG"
    try:
        with PILImage.open(path) as im:
            im.load()
            heif_turn = orientation_to_apply(path, im.info.get("original_orientation")) if heif else 1
            im = ImageOps.exif_transpose(im)
            bits = 16 if im.mode in ("I;16", "I;16B", "I;16L", "I") else 8
            if im.mode in ("L", "RGB", "RGBA"):
                arr = np.asarray(im)
            elif im.mode == "LA":
                arr = np.asarray(im.convert("RGBA"))
            elif bits == 16:
                arr = np.asarray(im).astype(np.uint16)
            else:
                arr = np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError, RuntimeError) as exc:  # RuntimeError: libheif's
        raise InputError(path, f"cannot decode {kind} image: {exc}", expected=f"a valid {kind} file") from None
    scale = 65535.0 if bits == 16 else 255.0
    pixels = np.ascontiguousarray(_as_hwc(arr), dtype=np.float32) / np.float32(scale)
    pixels = apply_exif_orientation(pixels, heif_turn)
    return Image(pixels=pixels, is_float=False, bit_depth=bits, path=str(path))


def _read_exr(path: Path) -> Image:
    """Decode an EXR with the OpenEXR 3.x API: R,G,B[,A] -> 3/4 channels, Y[,A] -> 1 (or RGBA)."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            chans = {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}
    except Exception as exc:  # OpenEXR raises plain RuntimeError/Exception types
        raise InputError(path, f"cannot decode EXR image: {exc}", expected="a valid OpenEXR file") from None
    names = set(chans)
    if {"R", "G", "B"} <= names:
        order = ["R", "G", "B"] + (["A"] if "A" in names else [])
    elif "Y" in names:
        order = ["Y", "Y", "Y", "A"] if "A" in names else ["Y"]
    elif len(names) == 1:
        order = list(names)
    else:
        raise InputError(
            path, f"EXR has channels {sorted(names)}", expected="channels R,G,B[,A] or Y[,A] or a single channel"
        )
    bits = 16 if all(chans[n].dtype == np.float16 for n in order) else 32
    pixels = np.stack([chans[n].astype(np.float32) for n in order], axis=2)
    return Image(pixels=np.ascontiguousarray(pixels), is_float=True, bit_depth=bits, path=str(path))


def _check_pixels(path: str | Path, pixels: np.ndarray) -> np.ndarray:
    """Validate an HxW or HxWxC (C = 1, 3, 4) array and return it as HxWxC."""
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[2] not in (1, 3, 4) or pixels.shape[0] == 0 or pixels.shape[1] == 0:
        raise InputError(path, f"cannot write pixels of shape {pixels.shape}",
                         expected="HxW or HxWxC with C in 1, 3, 4")
    return pixels


def write_exr(path: str | Path, pixels: np.ndarray, half: bool = False) -> None:
    """Write float pixels as a ZIP-compressed EXR: 1 channel as "Y", 3 as "RGB", 4 as "RGBA"."""
    import OpenEXR

    pixels = _check_pixels(path, pixels)
    data = np.ascontiguousarray(pixels, dtype=np.float16 if half else np.float32)
    n = data.shape[2]
    channels = {"Y": data[:, :, 0].copy()} if n == 1 else {("RGB" if n == 3 else "RGBA"): data}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, channels) as exr:
        exr.write(str(tmp))


def _quantize(pixels: np.ndarray, bits: int) -> np.ndarray:
    """Encoded [0, 1] floats -> uint8/uint16 (clipped, rounded with np.rint)."""
    top = 255 if bits == 8 else 65535
    values = np.rint(np.clip(np.nan_to_num(pixels.astype(np.float64), nan=0.0), 0.0, 1.0) * top)
    return values.astype(np.uint8 if bits == 8 else np.uint16)


def write_png(path: str | Path, pixels: np.ndarray, bits: int) -> None:
    """Write ENCODED [0, 1] pixels (HxW or HxWxC, C = 1/3/4) as an 8- or 16-bit PNG with OpenCV."""
    if bits not in (8, 16):
        raise InputError(path, f"unsupported PNG bit depth {bits}", expected="8 or 16")
    data = _quantize(_check_pixels(path, pixels), bits)
    if data.shape[2] == 3:
        data = data[:, :, ::-1]
    elif data.shape[2] == 4:
        data = data[:, :, [2, 1, 0, 3]]
    else:
        data = data[:, :, 0]
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(data))
    if not ok:
        raise InputError(path, "OpenCV failed to encode the PNG", expected="writable pixels")
    write_bytes_atomic(path, encoded.tobytes())


def write_jpeg(path: str | Path, pixels: np.ndarray, quality: int = 95) -> None:
    """Write ENCODED [0, 1] pixels (HxW or HxWxC, C = 1/3; alpha is dropped) as an 8-bit JPEG via Pillow."""
    from PIL import Image as PILImage

    data = _quantize(_check_pixels(path, pixels), 8)
    if data.shape[2] == 4:
        data = data[:, :, :3]
    im = PILImage.fromarray(data[:, :, 0] if data.shape[2] == 1 else data, "L" if data.shape[2] == 1 else "RGB")
    with atomic_path(path) as tmp:
        im.save(str(tmp), format="JPEG", quality=int(quality))


def resize_bilinear(pixels: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear resize to (height, width) with pixel centres aligned (cv2 INTER_LINEAR); keeps the channel axis."""
    pixels = np.asarray(pixels)
    had_channel_axis = pixels.ndim == 3
    out = cv2.resize(pixels, (int(width), int(height)), interpolation=cv2.INTER_LINEAR)
    if had_channel_axis and out.ndim == 2:
        out = out[:, :, None]
    return out
