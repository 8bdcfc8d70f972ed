"""`polarface render`: every frame of a render request rendered from a run directory to
DIR/<stem>.exr (linear), DIR/<stem>.png (sRGB preview) and DIR/<stem>_mask.png."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polarface.capture.capture_folder import enclosing_capture, refuse_output_inside_capture
from polarface.capture.manifest import load_manifest
from polarface.errors import InputError
from polarface.io.colour import linear_to_srgb
from polarface.io.images import write_exr, write_png
from polarface.progress import progress as progress_bar
from polarface.render.frames import render_frame, scene_from_run
from polarface.rundir import read_run_dir


def render_request(run_dir, cameras, out, *, device="cpu", progress=True, filtering="trilinear",
                   allow_outside_paths: bool = False) -> list[Path]:
    run = read_run_dir(run_dir)  # refuses an unfinished reconstruction
    manifest = load_manifest(cameras, scene_scale=run.material.scene_scale, require_files=False,
                             allow_outside_paths=allow_outside_paths)
    for cap in {manifest.root if (manifest.root / "capture.json").is_file() else None, enclosing_capture(out)} - {None}:
        refuse_output_inside_capture(out, cap, "render output folder")  # the request's capture, or any capture
    refuse_shared_stems(manifest)
    scene = scene_from_run(run, device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    intensity = manifest.light_intensity(default=run.material.light_intensity)
    written = []
    for frame in progress_bar(manifest.frames, desc="rendering", unit="frame", enabled=progress):
        r = render_frame(scene, frame, light_intensity=intensity, light_color=manifest.light.color,
                         filtering=filtering)
        stem = out / frame.stem
        write_exr(stem.with_suffix(".exr"), r.image)
        write_png(stem.with_suffix(".png"), linear_to_srgb(np.clip(r.image, 0.0, 1.0)), bits=8)
        write_png(out / f"{frame.stem}_mask.png", r.mask.astype(np.float32), bits=8)
        written.append(stem.with_suffix(".exr"))
    return written


def refuse_shared_stems(manifest) -> None:
    """One set of output files a frame (`<stem>.exr/.png/_mask.png`): two frames of a render request with
    one stem would overwrite each other, so that is one InputError naming both (render and evaluate)."""
    first = {}
    for frame in manifest.frames:
        other = first.setdefault(frame.stem, frame)
        if other is not frame:
            raise InputError(manifest.path, f"frames {other.index} ({other.name}) and {frame.index} ({frame.name}) "
                             f"would both be rendered to {frame.stem}.exr/.png", frame=frame.index, key="file_path",
                             expected="a different file name (stem) for every frame of a render request")
