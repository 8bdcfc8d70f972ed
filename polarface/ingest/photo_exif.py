"""A photo's exposure from its EXIF tags, and the relative `exposure` of a set of frames.

The light a pixel collects is proportional to exposure time t (seconds) times the sensor gain
(ISO speed S) divided by the f-number N squared (the aperture's area goes as 1/N^2). So a frame's
exposure value is  H = t * S / N^2 , or t * S where the file has no f-number (phones have a fixed
aperture, so it cancels). A set of frames gets  exposure_i = H_i / median(H)  (the median of the
frames that have the tags), which is what `capture.json`'s per-frame `exposure` means: the factor
the frame's linear values were scaled by relative to the others.

Assumed: the flash (a phone's LED) is lit for the whole exposure, so its light scales with t (a
xenon flash, whose pulse is shorter than the shutter, breaks this); the camera's ISO is a linear
gain; no exposure compensation or HDR merging changed the image after capture; the phone's tone
curve is the sRGB curve the capture declares. A frame without the tags gets exposure 1, and a set
with such frames gives one warning that names how many and the first. A set where only some frames
have an f-number uses it for none (`exposures_of`), with one warning.

`relative_exposures` is the one function importers call; it reads the `frames` sidecar where the
images came from `polarface frames` (their EXIF is gone) and the files' own EXIF otherwise.
"""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

EXIF_IFD = 0x8769
TAG_ORIENTATION = 0x0112
TAG_EXPOSURE_TIME = 0x829A
TAG_F_NUMBER = 0x829D
TAG_ISO = 0x8827  # PhotographicSensitivity (ISOSpeedRatings)


@dataclass(frozen=True)
class PhotoExposure:
    """EXIF exposure tags of one photo: exposure_time (s), iso, f_number (None where absent) and
    orientation (EXIF 1..8, 1 = upright)."""

    exposure_time: float | None
    iso: float | None
    f_number: float | None
    orientation: int = 1

    @property
    def value(self) -> float | None:
        """H = t * ISO / N^2 (t * ISO without an f-number), or None without exposure time or ISO."""
        if not self.exposure_time or not self.iso:
            return None
        n2 = self.f_number**2 if self.f_number else 1.0
        return float(self.exposure_time) * float(self.iso) / n2


def _number(v) -> float | None:
    if isinstance(v, (tuple, list)):
        v = v[0] if v else None
    try:
        x = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if np.isfinite(x) and x > 0 else None


def _open_pillow(path: Path):
    from PIL import Image as PILImage

    if path.suffix.lower() in (".heic", ".heif"):
        try:
            import pillow_heif
        except ImportError:
            return None
        pillow_heif.register_heif_opener()
    try:
        return PILImage.open(path)
    except (OSError, ValueError, SyntaxError):  # not an image Pillow knows (a DNG it cannot parse): no EXIF
        return None


def _tiff_tags(path: Path) -> PhotoExposure | None:
    """Exposure tags of a TIFF-based raw file (DNG) read with Pillow's TIFF directory parser, from IFD0
    and its EXIF IFD (Pillow cannot open a raw file's mosaic image, but its tags are plain TIFF)."""
    from PIL.TiffImagePlugin import ImageFileDirectory_v2

    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            if head[:4] not in (b"II*\x00", b"MM\x00*"):
                return None
            order = "<" if head[:2] == b"II" else ">"

            def ifd_at(offset: int):
                d = ImageFileDirectory_v2(ifh=head)
                fh.seek(offset)
                d.load(fh)
                return d

            ifd0 = ifd_at(struct.unpack(order + "I", head[4:8])[0])
            sub = ifd_at(int(ifd0[EXIF_IFD])) if EXIF_IFD in ifd0 else {}
    except (OSError, ValueError, KeyError, TypeError, SyntaxError, struct.error):
        return None

    def tag(t):
        return _number(sub.get(t, ifd0.get(t)))

    orientation = int(ifd0.get(TAG_ORIENTATION, 1) or 1)
    return PhotoExposure(tag(TAG_EXPOSURE_TIME), tag(TAG_ISO), tag(TAG_F_NUMBER),
                         orientation if 1 <= orientation <= 8 else 1)


def read_exposure(path: str | Path) -> PhotoExposure:
    """The EXIF exposure tags of a JPEG, PNG, HEIC/HEIF, TIFF or DNG (all None if it has none)."""
    if Path(path).suffix.lower() == ".dng":
        found = _tiff_tags(Path(path))
        return found if found is not None else PhotoExposure(None, None, None)
    im = _open_pillow(Path(path))
    if im is None:
        return PhotoExposure(None, None, None)
    with im:
        try:
            exif = im.getexif()
            sub = exif.get_ifd(EXIF_IFD)
        except (OSError, ValueError, KeyError, TypeError, SyntaxError, struct.error):  # a broken EXIF block
            return PhotoExposure(None, None, None)

        def tag(t):
            return _number(sub.get(t, exif.get(t)))

        # pillow-heif hands over a HEIC's EXIF with the orientation reset to 1, the file's value kept here
        orientation = int(im.info.get("original_orientation") or exif.get(TAG_ORIENTATION, 1) or 1)
        return PhotoExposure(tag(TAG_EXPOSURE_TIME), tag(TAG_ISO), tag(TAG_F_NUMBER),
                             orientation if 1 <= orientation <= 8 else 1)


def normalize_exposures(values: list[float | None], names: list[str]) -> list[float]:
    """H values (None where unknown) -> relative exposures: H / median(known H); unknown -> 1, with
    one warning naming how many and the first."""
    known = [v for v in values if v is not None]
    missing = [n for v, n in zip(values, names) if v is None]
    if missing:
        warnings.warn(f"{missing[0]}" + (f" and {len(missing) - 1} other frame(s)" if len(missing) > 1 else "")
                      + ": no EXIF exposure time / ISO (video frames have none); their relative exposure is taken as 1 (lock exposure and "
                      "ISO while capturing so that this is right)", stacklevel=2)
    ref = float(np.median(known)) if known else 1.0
    return [v / ref if v is not None else 1.0 for v in values]


def exposures_of(found: list[PhotoExposure], names: list[str]) -> list[float]:
    """Relative exposures of a set of frames' EXIF tags. Where some frames with an exposure time and ISO
    carry an f-number and others do not, the f-number is left out for all of them (H = t * ISO: a
    phone's aperture is fixed, and dividing only some frames by N^2 would put them N^2 off the
    others), with one warning."""
    timed = [(e, n) for e, n in zip(found, names) if e.value is not None]
    lacking = [n for e, n in timed if not e.f_number]
    if lacking and len(lacking) < len(timed):
        warnings.warn(f"{lacking[0]}" + (f" and {len(lacking) - 1} other frame(s)" if len(lacking) > 1 else "")
                      + f": no EXIF f-number, while {len(timed) - len(lacking)} frame(s) have one: exposures from "
                      "exposure time and ISO only, the f-number left out for every frame (a phone's aperture "
                      "is fixed)", stacklevel=2)
        found = [replace(e, f_number=None) for e in found]
    return normalize_exposures([e.value for e in found], names)


def _from_sidecar(entry: dict) -> PhotoExposure:
    return PhotoExposure(_number(entry.get("exposure_time")), _number(entry.get("iso")), _number(entry.get("f_number")))


def relative_exposures(image_paths: list[str | Path]) -> list[float]:
    """The relative `exposure` of each image of a capture, normalized over the whole list (so cross
    and parallel frames from separate folders stay comparable): from the tags the `frames` sidecar
    recorded where the image came from `polarface frames`, else from the image's own EXIF."""
    from polarface.ingest.frames_sidecar import sidecar_entry

    found = []
    for p in image_paths:
        entry = sidecar_entry(p)
        found.append(_from_sidecar(entry) if entry is not None else read_exposure(p))
    return exposures_of(found, [str(p) for p in image_paths])
