"""`polarface frames`: images for a capture from a phone's videos and photos.

Videos are decoded (`video_frames`), cut into windows (every N frames, or 1/F seconds) and the first
or the sharpest frame of each window is written as PNG: 8-bit from 8-bit video, 16-bit from deeper
(10-bit HEVC) video. Photos are written upright (EXIF orientation applied): JPEG/PNG/HEIC as PNG of
their bit depth, DNG as linear float EXR (the capture format reads EXR as linear whatever its
`color_space`). Every written image gets an entry in the folder's `frames.json` sidecar
(`frames_sidecar`), with its EXIF exposure where the source had one.
"""

from __future__ import annotations

import glob
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polarface.errors import InputError
from polarface.ingest.frames_sidecar import SIDECAR_NAME, write_sidecar
from polarface.ingest.photo_exif import PhotoExposure, exposures_of, read_exposure
from polarface.ingest.sharpness import sharpness
from polarface.ingest.video_frames import VIDEO_SUFFIXES, VideoFrame, decode, probe
from polarface.io.atomic import is_stale_partial, partial_name
from polarface.io.images import (
    DNG_SUFFIXES,
    HEIF_SUFFIXES,
    JPEG_SUFFIXES,
    PNG_SUFFIXES,
    read_image,
    write_exr,
    write_png,
)

PHOTO_SUFFIXES = JPEG_SUFFIXES + PNG_SUFFIXES + HEIF_SUFFIXES + DNG_SUFFIXES
DEFAULT_FPS = 2.0


@dataclass(frozen=True)
class Selection:
    """Which video frames to keep: one per window of `every` frames, or of 1/`fps` seconds (one of
    the two); the window's first frame, or its sharpest with `sharpest`."""

    every: int | None = None
    fps: float | None = None
    sharpest: bool = False

    def window(self, index: int, timestamp: float) -> int:
        """The window a frame (its index in presentation order, its timestamp in seconds) falls in."""
        if self.every is not None:
            return index // self.every
        return math.floor(timestamp * float(self.fps or DEFAULT_FPS) + 1e-6)


def _names(sources: list[Path]) -> dict[Path, str]:
    """A flat, unique output stem per source: its path below the sources' common folder, parts joined
    by '_' (so a 'cross'/'parallel' folder name stays in the image name)."""
    parents = [str(s.parent) for s in sources]
    common = Path(os.path.commonpath(parents)) if parents else Path(".")
    stems = {s: "_".join(s.relative_to(common).with_suffix("").parts) for s in sources}
    counts: dict[str, int] = {}
    for v in stems.values():
        counts[v] = counts.get(v, 0) + 1
    return {s: (v + "_" + s.suffix.lstrip(".").lower() if counts[v] > 1 else v) for s, v in stems.items()}


def _check_out(out: Path, sources: list[Path]) -> None:
    for s in sources:
        if s.parent == out:
            raise InputError(out, f"is the folder of the input {s.name}", key="--out",
                             expected="a folder apart from the inputs (nothing is written into them)")
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder", key="--out", expected="a new or empty folder")
    if out.is_dir() and any(out.iterdir()):
        raise InputError(out, "is not empty", key="--out",
                         expected=f"a new or empty folder (it would get the images and {SIDECAR_NAME})")


def _entry(file: str, source: Path, kind: str, pixels_sharpness: float, bits_out: int, **extra) -> dict:
    base = {"file": file, "source": str(source), "kind": kind, "frame_index": 0, "timestamp": 0.0,
            "sharpness": pixels_sharpness, "bit_depth": bits_out, "rotation": 0, "mirrored": False,
            "exif_orientation": None, "source_bits": 8, "exposure_time": None, "iso": None, "f_number": None,
            "exposure_value": None}
    base.update(extra)
    return base


def _video(src: Path, stem: str, out: Path, sel: Selection, log: Callable[[str], None]) -> list[dict]:
    entries: list[dict] = []
    best: tuple[int, float, VideoFrame] | None = None  # (window, score, frame)
    n = 0
    info: VideoFrame | None = None

    def flush(item):
        _, score, fr = item
        bits = 8 if fr.pixels.dtype == np.uint8 else 16
        name = f"{stem}_f{fr.index:06d}.png"
        write_png(out / name, fr.pixels.astype(np.float32) / np.float32(255 if bits == 8 else 65535), bits)
        entries.append(_entry(name, src, "video", score if score >= 0 else sharpness(fr.pixels), bits,
                              frame_index=fr.index, timestamp=round(fr.timestamp, 6), rotation=fr.rotation,
                              mirrored=fr.mirrored, source_bits=fr.source_bits))

    seen: set[int] = set()

    def wanted(index: int, timestamp: float) -> bool:  # all frames for --sharpest, else each window's first
        if sel.sharpest:
            return True
        w = sel.window(index, timestamp)
        first = w not in seen
        seen.add(w)
        return first

    for fr in decode(src, wanted):
        n += 1
        info = fr
        if fr.pixels is None:
            continue
        w = sel.window(fr.index, fr.timestamp)
        if best is not None and w != best[0]:
            flush(best)
            best = None
        if sel.sharpest:
            score = sharpness(fr.pixels)
            if best is None or score > best[1]:
                best = (w, score, fr)
        elif best is None:
            best = (w, -1.0, fr)
    if best is not None:
        flush(best)
    if n == 0:
        raise InputError(src, "the video stream has no frames", expected="a video with at least one frame")
    meta = probe(src)
    log(f"{src}: {n} frames decoded ({meta['codec']}, {info.source_bits}-bit, {meta['fps']:.3g} fps, "
        f"turned {info.rotation} deg clockwise{', mirrored' if info.mirrored else ''}), {len(entries)} written")
    return entries


def _photo(src: Path, stem: str, out: Path, log: Callable[[str], None]) -> dict:
    img = read_image(src)  # orientation applied
    exp = read_exposure(src)
    rgb = img.pixels[..., :3] if img.channels >= 3 else np.repeat(img.pixels[..., :1], 3, axis=2)
    if src.suffix.lower() in DNG_SUFFIXES:
        name, bits = stem + ".exr", 32
        write_exr(out / name, rgb)
    else:
        name, bits = stem + ".png", img.bit_depth
        write_png(out / name, rgb, bits)
    log(f"{src}: photo {img.width}x{img.height}, {img.bit_depth}-bit"
        + (f", exposure {exp.exposure_time:.4g} s, ISO {exp.iso:.4g}" if exp.value is not None else ", no EXIF exposure")
        + (f", f/{exp.f_number:.3g}" if exp.f_number else "") + f" -> {name}")
    return _entry(name, src, "photo", sharpness(rgb), bits, exif_orientation=exp.orientation,
                  source_bits=img.bit_depth, exposure_time=exp.exposure_time, iso=exp.iso, f_number=exp.f_number,
                  exposure_value=exp.value)


def extract_frames(sources: list[str | Path], out: str | Path, selection: Selection = Selection(),
                   log: Callable[[str], None] = print) -> list[dict]:
    """Write the images of `sources` (videos and photos) into the new folder `out` with its sidecar;
    returns the sidecar's entries."""
    srcs = [Path(s).resolve() for s in sources]
    if not srcs:
        raise InputError("frames", "no inputs given", expected="one or more videos or photos")
    for s in srcs:
        suffix = s.suffix.lower()
        if suffix not in VIDEO_SUFFIXES + PHOTO_SUFFIXES:
            raise InputError(s, f"unsupported file extension '{s.suffix}'",
                             expected="a video (" + ", ".join(VIDEO_SUFFIXES) + ") or a photo ("
                             + ", ".join(PHOTO_SUFFIXES) + ")")
        if not s.is_file():
            raise InputError(s, "file not found", expected="an existing video or photo")
    if selection.every is not None and selection.every < 1:
        raise InputError("--every", f"{selection.every} is not a positive frame count", expected="an integer >= 1")
    if selection.fps is not None and not selection.fps > 0:
        raise InputError("--fps", f"{selection.fps} is not a positive rate", expected="frames per second > 0")
    out = Path(out).resolve()
    _check_out(out, srcs)
    # Written into a hidden folder beside `out`, renamed to `out` once complete: an interrupted run leaves
    # no half folder under the name (a rerun starts again; a dead run's hidden folder is removed then).
    _remove_dead_staging(out)
    staging = partial_name(out)
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        names = _names(srcs)
        entries: list[dict] = []
        for s in srcs:
            if s.suffix.lower() in VIDEO_SUFFIXES:
                entries.extend(_video(s, names[s], staging, selection, log))
            else:
                entries.append(_photo(s, names[s], staging, log))
        tags = [PhotoExposure(e["exposure_time"], e["iso"], e["f_number"]) for e in entries]
        rel = exposures_of(tags, [str(out / e["file"]) for e in entries])
        for e, r in zip(entries, rel):
            e["exposure"] = r
        write_sidecar(staging, entries)
        if out.is_dir():
            out.rmdir()  # new or empty (`_check_out`)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return entries


def _remove_dead_staging(out: Path) -> None:
    """Remove the hidden folders (`.<out>.<pid>.partial`) that `frames` runs now dead left beside `out`."""
    for p in out.parent.glob(f".{glob.escape(out.name)}.*.partial"):
        if p.is_dir() and not p.is_symlink() and is_stale_partial(p.name):
            shutil.rmtree(p, ignore_errors=True)
