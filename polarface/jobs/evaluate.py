"""`polarface evaluate RUN_DIR CAPTURE`: held-out evaluation of a run directory against a capture.

Every frame with `"split": "val"` is rendered from the run (its camera, polarization, exposure, flash
attenuation and light position) and compared with the frame's image over the pixels that see the mesh
and lie in the frame's mask (if it has one). Metrics (`polarface.eval.metrics`) are computed on
display images, sRGB(clip(linear, 0, 1)), as the paper's Table 1: masked PSNR, SSIM, FLIP, and
LPIPS-AlexNet where its weights are present on the machine (else null, with the reason).

Outputs, in OUT (default RUN_DIR/eval/): `<stem>_compare.png` per val frame (target | render | error
heat map, 8-bit sRGB), `report.json` (or the path given; its schema is `polarface.io.eval_scores.EvalReport`),
and for each render request `requests/<name>/<stem>.exr|.png|_mask.png`.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from polarface.capture.capture_folder import refuse_output_inside_capture
from polarface.capture.frame_images import load_frame_image, load_mask
from polarface.capture.manifest import Frame, Manifest, load_manifest
from polarface.errors import InputError
from polarface.eval import metrics
from polarface.io.atomic import write_text_atomic
from polarface.io.eval_scores import EvalMeans, EvalReport, FrameScore, GroupMeans
from polarface.io.images import write_exr, write_png
from polarface.io.run_paths import refuse_links, run_output
from polarface.jobs.render_request import refuse_shared_stems
from polarface.progress import progress as progress_bar
from polarface.render.frames import render_frame, scene_from_run
from polarface.rundir import read_run_dir

METRICS = ("psnr", "ssim", "flip", "lpips")
CONVENTION = ("display images: sRGB(clip(linear, 0, 1)); pixels = seen by the mesh in the render ∩ frame mask; "
              "PSNR peak 1; SSIM Gaussian 11x11 σ=1.5, K1=0.01, K2=0.03, mask eroded by 5 px; "
              "FLIP LDR at 67 ppd (flip-evaluator); LPIPS AlexNet v0.1; means are over frames")
ERROR_SCALE = 0.1  # |diff| (display units, mean over channels) at the top of the heat-map ramp
OUTSIDE_GREY = 0.12  # heat-map value of pixels not in the evaluation mask (drawn in grey)

# Control points of a magma-like ramp (black -> purple -> red-orange -> pale yellow), linear interpolation.
_RAMP = np.array([
    [0.001, 0.000, 0.014], [0.170, 0.042, 0.365], [0.316, 0.071, 0.485], [0.550, 0.161, 0.506],
    [0.716, 0.215, 0.475], [0.868, 0.317, 0.413], [0.987, 0.535, 0.382], [0.996, 0.765, 0.544],
    [0.987, 0.991, 0.750]], np.float32)


def _mean(values: list[float | None]) -> float | None:
    if not values or any(v is None for v in values):
        return None
    return float(np.mean(values))


def summarize(frames: list[FrameScore]) -> EvalMeans:
    """Means over frames: all of them, per polarization and per light kind (groups without frames are left out).
    A mean is null when one of its frames has no value (LPIPS without weights)."""
    def means(fs: list[FrameScore]) -> GroupMeans | None:
        return GroupMeans(frames=len(fs), **{k: _mean([getattr(f, k) for f in fs]) for k in METRICS}) if fs else None

    return EvalMeans(all=means(frames), cross=means([f for f in frames if f.polarization == "cross"]),
                     parallel=means([f for f in frames if f.polarization == "parallel"]),
                     co_located=means([f for f in frames if f.light == "co-located"]),
                     novel=means([f for f in frames if f.light == "novel"]))


def heat_map(error: np.ndarray, mask: np.ndarray | None = None, scale: float = ERROR_SCALE) -> np.ndarray:
    """HxW error -> HxWx3 display colours on the magma-like ramp, error/scale clipped to [0, 1];
    pixels outside the mask are drawn flat grey."""
    x = np.clip(np.asarray(error, np.float32) / scale, 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(x.astype(np.int64), len(_RAMP) - 2)
    f = (x - i)[..., None]
    rgb = _RAMP[i] * (1 - f) + _RAMP[i + 1] * f
    if mask is not None:
        rgb[~mask] = OUTSIDE_GREY
    return rgb.astype(np.float32)


def compare_image(target_display: np.ndarray, render_display: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """target | render | heat map of |render - target| (mean over channels), side by side (H x 3W x 3)."""
    err = np.abs(render_display - target_display).mean(axis=2)
    return np.concatenate([target_display, render_display, heat_map(err, mask)], axis=1)


def light_kind(frame: Frame) -> str:
    """"novel" where the frame's light is not the capture's flash (camera centre + light.offset; with no
    offset: the camera centre), i.e. the frame has its own `light_position`; else "co-located"."""
    d = np.linalg.norm(frame.light_position - frame.flash_position)
    return "novel" if d > 1e-6 * max(1.0, float(np.linalg.norm(frame.camera.centre))) else "co-located"


def _request_name(path: Path, used: set[str]) -> str:
    p = Path(path)
    name = p.name if p.is_dir() else (p.parent.name if p.stem == "capture" else p.stem)
    name = name or "request"
    base, k = name, 2
    while name in used:
        name, k = f"{base}_{k}", k + 1
    used.add(name)
    return name


def evaluate_run(run_dir, capture, *, out_dir=None, json_path=None, device="cpu", requests=(), progress=True,
                 frames=None, filtering: str = "trilinear", allow_outside_paths: bool = False) -> EvalReport:
    """Render every val frame of CAPTURE from RUN_DIR, score it, write compare PNGs and the JSON report.

    out_dir: default RUN_DIR/eval. json_path: default OUT/report.json. requests: render-request files
    (capture.json format, no images needed), rendered to OUT/requests/<name>/. frames: optional names
    or stems restricting which val frames are evaluated. The capture's cameras are read with the run's
    `scene_scale` (material.json); light intensity is the capture's `light.intensity` if given, else the
    run's; colour is the capture's `light.color`. Raises InputError if the capture has no val frame.
    """
    run = read_run_dir(run_dir)
    scale = run.material.scene_scale
    manifest = load_manifest(capture, scene_scale=scale, require_files=False, allow_outside_paths=allow_outside_paths)
    val = list(manifest.select(split="val"))
    if not val:
        raise InputError(manifest.path, "no frame has \"split\": \"val\", so there is nothing held out to evaluate",
                         key="split", expected="at least one frame with \"split\": \"val\"")
    if frames is not None:
        wanted = set(frames)
        val = [f for f in val if f.name in wanted or f.stem in wanted]
        if not val:
            raise InputError(manifest.path, f"none of the val frames is named {sorted(wanted)}", key="split")

    request_manifests = [(req, load_manifest(req, scene_scale=scale, require_files=False,
                                             allow_outside_paths=allow_outside_paths)) for req in requests]
    for _, rm in request_manifests:  # before anything is rendered
        refuse_shared_stems(rm)

    in_run = out_dir is None  # RUN/eval: the run directory's folders must not lead elsewhere (io.run_paths)

    def folder(rel: str | Path = "") -> Path:
        if in_run:
            return run_output(run.path, Path("eval", rel), folder=True)
        (Path(out_dir) / rel).mkdir(parents=True, exist_ok=True)
        return Path(out_dir) / rel

    out = Path(out_dir) if out_dir is not None else Path(run.path) / "eval"
    refuse_output_inside_capture(out, manifest.root)
    if json_path is not None:
        refuse_output_inside_capture(json_path, manifest.root, "report")
    elif in_run:
        refuse_links(run.path, "eval/report.json")
    folder()
    scene = scene_from_run(run, device)
    notes: list[str] = []

    # The capture's light intensity is in its own scaled units²; convert if its scale is not the run's.
    if manifest.light.intensity is not None:
        intensity = manifest.light.intensity
        cap_scale = _capture_scale(manifest, scene, scale)
        if cap_scale is not None and abs(cap_scale - scale) > 1e-6 * scale:
            intensity *= (scale / cap_scale) ** 2
            msg = (f"the capture's scene_scale {cap_scale:g} differs from the run's {scale:g}: cameras read with the "
                   f"run's, light.intensity converted to {intensity:g}")
            warnings.warn(msg, stacklevel=2)
            notes.append(msg)
    else:
        intensity = run.material.light_intensity
    colour = manifest.light.color

    scores: list[FrameScore] = []
    lpips_reason: str | None = None
    for frame in progress_bar(val, desc="evaluating", unit="frame", enabled=progress):
        target = load_frame_image(manifest, frame)
        r = render_frame(scene, frame, light_intensity=intensity, light_color=colour, filtering=filtering)
        mask = r.mask.copy()
        fmask = load_mask(frame)
        if fmask is not None:
            mask &= fmask
        if not mask.any():
            raise InputError(frame.file_path, "no pixel of this val frame sees the run's mesh (inside its mask)",
                             frame=frame.index, expected="a view of the mesh")
        t_disp, r_disp = metrics.to_display(target), metrics.to_display(r.image)
        lp, reason = metrics.lpips_alex(r_disp, t_disp, mask, device=str(device))
        lpips_reason = lpips_reason or reason
        scores.append(FrameScore(
            name=frame.name, polarization=frame.polarization, kind=frame.kind, light=light_kind(frame),
            psnr=metrics.psnr(r_disp, t_disp, mask), ssim=metrics.ssim(r_disp, t_disp, mask),
            flip=metrics.flip(r_disp, t_disp, mask), lpips=lp, pixels=int(mask.sum()),
        ))
        write_png(out / f"{frame.stem}_compare.png", compare_image(t_disp, r_disp, mask), bits=8)

    renders: list[str] = []
    used: set[str] = set()
    for req, rm in request_manifests:
        rdir = folder(Path("requests", _request_name(Path(req), used)))
        r_int = rm.light_intensity(default=run.material.light_intensity)
        for frame in progress_bar(rm.frames, desc=f"rendering {Path(req).name}", unit="frame",
                                  enabled=progress):
            r = render_frame(scene, frame, light_intensity=r_int, light_color=rm.light.color, filtering=filtering)
            write_exr(rdir / f"{frame.stem}.exr", r.image)
            write_png(rdir / f"{frame.stem}.png", metrics.to_display(r.image), bits=8)
            write_png(rdir / f"{frame.stem}_mask.png", r.mask.astype(np.float32), bits=8)
            renders.append(str(rdir / f"{frame.stem}.exr"))

    report = EvalReport(frames=scores, means=summarize(scores), lpips_reason=lpips_reason, convention=CONVENTION,
                        run_dir=str(Path(run.path).resolve()), capture=str(manifest.path), renders=renders,
                        notes=notes)
    jp = Path(json_path) if json_path is not None else out / "report.json"
    jp.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(jp, json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n")
    return report


def _capture_scale(manifest: Manifest, scene, run_scale: float) -> float | None:
    """The capture's own scene_scale: its `scene_scale` key, else 1 / the largest side of the mesh (the
    run's mesh, in the capture's world units, stands in for the capture's). None if it cannot be told."""
    try:
        v = json.loads(manifest.path.read_text()).get("scene_scale")
    except (OSError, ValueError, AttributeError):
        return None
    if v is not None:
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and v > 0 else None
    side = scene.mesh.largest_side() / run_scale
    return 1.0 / side if side > 0 else None


def _fmt(v, digits: int) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v:.{digits}f}"


def format_report(report: EvalReport) -> str:
    """A compact text table: one row per val frame, then the means."""
    rows = [("frame", "pol", "light", "PSNR", "SSIM", "FLIP", "LPIPS")]
    for f in report.frames:
        rows.append((Path(f.name).stem, f.polarization, f.light, _fmt(f.psnr, 2), _fmt(f.ssim, 4), _fmt(f.flip, 4),
                     _fmt(f.lpips, 4)))
    rows.append(None)
    for group, m in report.means.groups():
        rows.append((f"mean {group} ({m.frames})", "", "", _fmt(m.psnr, 2), _fmt(m.ssim, 4),
                     _fmt(m.flip, 4), _fmt(m.lpips, 4)))
    widths = [max(len(r[i]) for r in rows if r) for i in range(7)]
    lines = []
    for r in rows:
        if r is None:
            lines.append("-" * (sum(widths) + 2 * 6))
            continue
        lines.append("  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    if report.lpips_reason:
        lines.append(f"LPIPS: not computed: {report.lpips_reason}")
    lines.extend(f"note: {n}" for n in report.notes)
    return "\n".join(lines)
