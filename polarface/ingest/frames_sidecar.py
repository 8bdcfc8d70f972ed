"""The JSON sidecar `polarface frames` writes next to its images (`frames.json`), and how other
commands (the importers) ask whether an image came from `frames` and what it recorded.

Format `polarface-frames/1`: {"format", "frames": [entry, ...]}, one entry per written image:
  file            the image's file name in the folder
  source          the video or photo it came from (absolute path)
  kind            "video" or "photo"
  frame_index     the frame's number in the video, in presentation order from 0 (0 for photos)
  timestamp       presentation time in seconds from the start of the video (0 for photos)
  sharpness       the measure of `polarface.ingest.sharpness.sharpness` (unitless, higher is sharper)
  rotation        display rotation applied to a video frame, degrees clockwise (FFmpeg autorotate)
  mirrored        whether the display matrix mirrored it too (applied)
  exif_orientation  a photo's EXIF orientation (1..8, applied), null for video frames
  source_bits     bits per sample of the source (8, 10, 12, 16); bit_depth: of the written image
  exposure_time, iso, f_number   EXIF tags of a photo (null where absent; always null for video)
  exposure_value  t * ISO / N^2 (null where unknown), see `polarface.ingest.photo_exif`
  exposure        exposure_value relative to the median of this run's known values (1 where unknown; where
                  only some photos have an f-number, t * ISO for all: `photo_exif.exposures_of`)
  exif_orientation is the file's EXIF value also for a HEIC, whose orientation libheif applies
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from polarface.errors import InputError

SIDECAR_NAME = "frames.json"
SIDECAR_FORMAT = "polarface-frames/1"


def write_sidecar(folder: Path, entries: list[dict]) -> Path:
    """Write FOLDER/frames.json with the given entries."""
    path = Path(folder) / SIDECAR_NAME
    path.write_text(json.dumps({"format": SIDECAR_FORMAT, "frames": entries}, indent=1) + "\n", encoding="utf-8")
    return path


@lru_cache(maxsize=64)
def _load(path: Path, mtime_ns: int) -> dict[str, dict]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read the frames sidecar: {exc}", expected="JSON written by polarface frames") from None
    if not isinstance(doc, dict) or doc.get("format") != SIDECAR_FORMAT or not isinstance(doc.get("frames"), list):
        raise InputError(path, "is not a frames sidecar", key="format", expected=repr(SIDECAR_FORMAT))
    return {str(e.get("file")): e for e in doc["frames"] if isinstance(e, dict)}


def read_sidecar(folder: str | Path) -> dict[str, dict] | None:
    """The entries of FOLDER/frames.json keyed by file name, or None if the folder has none."""
    path = Path(folder).resolve() / SIDECAR_NAME
    if not path.is_file():
        return None
    return _load(path, path.stat().st_mtime_ns)


def sidecar_entry(image_path: str | Path) -> dict | None:
    """The sidecar entry of an image written by `polarface frames`, or None if it was not."""
    p = Path(image_path)
    entries = read_sidecar(p.parent)
    return None if entries is None else entries.get(p.name)


def came_from_frames(image_path: str | Path) -> bool:
    """True if the image was written by `polarface frames` (its folder's sidecar lists it)."""
    return sidecar_entry(image_path) is not None


def came_from_video(image_path: str | Path) -> bool:
    """True if `polarface frames` extracted the image from a video (the capture format's kind 'video')."""
    entry = sidecar_entry(image_path)
    return entry is not None and entry.get("kind") == "video"
