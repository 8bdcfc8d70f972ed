"""`polarface calibrate color|flash`: colour chart -> `color_correction`, flat-target photos -> the
flash attenuation map; optionally written into a copy of a capture's manifest (docs/calibration.md)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from polarface.errors import InputError

PATH_KEYS = ("file_path", "mask_path", "attenuation_map")


def _floats(text: str, n: int | None, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(what, f"{text!r} is not a comma-separated list of numbers", expected="e.g. 0.01,0,0") from None
    if n is not None and len(v) != n:
        raise InputError(what, f"{text!r} has {len(v)} numbers", expected=f"{n} numbers")
    return v


def apply_target(capture: Path, out_json: Path | None, in_place: bool) -> tuple[Path, Path]:
    """(CAPTURE's capture.json, the manifest to write) for --apply, checked before any work is done."""
    src = capture / "capture.json" if capture.is_dir() else capture
    if not src.is_file():
        raise InputError(src, "capture manifest not found", key="--apply", expected="a capture folder or capture.json")
    if (out_json is None) == (not in_place):
        raise InputError(src, "--apply needs exactly one of --apply-out FILE (a new manifest) or --in-place",
                         key="--apply", expected="where to write the calibrated manifest")
    dest = src if in_place else Path(out_json)
    if not in_place and dest.resolve() == src.resolve():
        raise InputError(dest, "--apply-out is the capture's own manifest", key="--apply-out",
                         expected="a new file (or --in-place to overwrite it on purpose)")
    return src, dest


def manifest_copy(capture: Path, out_json: Path | None, in_place: bool, edit) -> Path:
    """Apply `edit(manifest dict, rel)` to CAPTURE's capture.json and write it to OUT_JSON (relative
    paths rewritten to stay valid from there) or, with in_place, over the original (a backup
    capture.json.bak is kept). `rel(path)` gives a path as the written manifest must name it."""
    src, dest = apply_target(capture, out_json, in_place)
    m = json.loads(src.read_text())
    base = dest.parent.resolve()

    def rel(p: str | Path) -> str:
        return os.path.relpath(Path(p).resolve(), base)

    if not in_place:
        root = src.parent.resolve()
        for f in m.get("frames", []):
            for k in PATH_KEYS:
                if k in f:
                    f[k] = rel(root / f[k])
        if "mesh" in m:
            m["mesh"] = rel(root / m["mesh"])
        if isinstance(m.get("light"), dict) and "attenuation_map" in m["light"]:
            m["light"]["attenuation_map"] = rel(root / m["light"]["attenuation_map"])
    edit(m, rel)
    if in_place:
        src.with_suffix(".json.bak").write_text(src.read_text())
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(m, indent=1) + "\n")
    return dest


def cmd_color(a) -> None:
    from polarface.calibrate.color_chart import calibrate_color
    from polarface.calibrate.reference import patch_names

    corners = None
    if a.corners:
        if len(a.images) != 1:
            raise InputError("--corners", "corners can be given for one image only", expected="one IMAGE")
        corners = [np.array([_floats(c, 2, "--corners") for c in a.corners])]
        if len(corners[0]) != 4:
            raise InputError("--corners", f"{len(corners[0])} points given", expected="4 points x,y")
    if a.apply:
        apply_target(a.apply, a.apply_out, a.in_place)  # refused before the detection, not after
    fit = calibrate_color(a.images, corners=corners, color_space=a.color_space)
    names = patch_names()
    width = max(map(len, names))
    for s, before, after in zip(fit.samples, fit.delta_e_before, fit.delta_e_after):
        print(f"{s.path}: chart found ({s.detector}), corners {np.round(s.corners).astype(int).tolist()}")
        for n, b, af, c in zip(names, before, after, s.clipped):
            print(f"  {n:<{width}} ΔE2000 {b:6.2f} -> {af:5.2f}{'  (clipped, not fitted)' if c else ''}")
    for path, why in fit.skipped:
        print(f"polarface: warning: {path}: left out: {why}", file=sys.stderr)
    print(f"mean ΔE2000: {fit.delta_e_before.mean():.2f} before, {fit.delta_e_after.mean():.2f} after"
          + (f" ({len(fit.samples)} of {len(a.images)} photos)" if fit.skipped else ""))
    print("color_correction:", json.dumps(np.round(fit.matrix, 6).tolist()))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(fit.to_json(), indent=1) + "\n")
        print(f"written: {a.out}")
    if a.apply:
        def edit(m, rel):
            m["color_correction"] = np.round(fit.matrix, 6).tolist()

        print(f"calibrated manifest: {manifest_copy(a.apply, a.apply_out, a.in_place, edit)}")
        if a.apply_out is not None:
            print("  (it refers to the capture's own files: pass --allow-outside-paths to inspect / reconstruct it)")


def _check_hfov(a) -> None:
    """Without --capture, --hfov must be a pinhole's field of view."""
    if a.capture is not None:
        return
    if a.hfov is None:
        raise InputError("--hfov", "the camera is unknown", expected="--capture CAPTURE or --hfov DEGREES")
    if not 0 < a.hfov < 180:
        raise InputError("--hfov", f"{a.hfov:g} degrees is not a pinhole field of view", expected="degrees in (0, 180)")


def _intrinsics_for(a, w: int, h: int):
    from polarface.capture.cameras import Intrinsics

    if a.capture is not None:
        from polarface.capture.manifest import load_manifest

        # only the cameras are read: the scene's scale does not matter (the capture need not state it)
        m = load_manifest(a.capture, scene_scale=1.0, require_files=False)
        for f in sorted(m.frames, key=lambda f: f.kind != "photo"):
            if (f.camera.intrinsics.width, f.camera.intrinsics.height) == (w, h):
                return f.camera.intrinsics
        raise InputError(m.path, f"no frame is {w}x{h} like the flat-target photos", key="frames",
                         expected="flat-target photos taken with the capture's photo resolution")
    _check_hfov(a)
    f = w / (2.0 * np.tan(np.deg2rad(a.hfov) / 2))
    return Intrinsics(f, f, w / 2, h / 2, w, h)


def cmd_flash(a) -> None:
    from polarface.calibrate.color_chart import linear_photo
    from polarface.calibrate.flash import TargetPose, fit_attenuation, flash_position_cv, sample_photo
    from polarface.io.images import write_exr

    n = len(a.images)

    def per_photo(values, name, default):
        values = values if values else [default]
        if len(values) == 1:
            return values * n
        if len(values) != n:
            raise InputError(name, f"{len(values)} values for {n} photos", expected=f"1 or {n} values")
        return values

    dist, yaw, pitch = (per_photo(a.distance, "--distance", None), per_photo(a.yaw, "--yaw", 0.0),
                        per_photo(a.pitch, "--pitch", 0.0))
    if dist[0] is None:
        raise InputError("--distance", "missing", expected="the target's distance in metres (one, or one per photo)")
    bad = [d for d in dist if not (np.isfinite(d) and d > 0)]
    if bad:
        raise InputError("--distance", f"{bad[0]:g} is not a distance in front of the camera",
                         expected="metres > 0 (one, or one per photo)")
    if a.out.suffix.lower() != ".exr":
        raise InputError(a.out, f"'{a.out.suffix}' is not .exr", key="--out",
                         expected="an .exr file (the map is written as a one-channel float EXR)")
    _check_hfov(a)  # before any photo is read
    if a.apply:
        apply_target(a.apply, a.apply_out, a.in_place)
    photos, size = [], None
    for p in a.images:
        lin, enc = linear_photo(p, a.color_space)
        h, w = lin.shape[:2]
        if size is not None and size != (w, h):
            raise InputError(p, f"photo is {w}x{h}, the first is {size[0]}x{size[1]}", key="image",
                             expected="all photos at one resolution")
        size = (w, h)
        photos.append(sample_photo(lin, enc, str(p)))
    intr = _intrinsics_for(a, *size)
    poses = [TargetPose(d, y, pt) for d, y, pt in zip(dist, yaw, pitch)]
    fit = fit_attenuation(photos, poses, intr, flash_position_cv(_floats(a.flash_offset, 3, "--flash-offset")),
                          degree=a.degree, paths=[str(p) for p in a.images])
    m = fit.map()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_exr(a.out, m)
    report = fit.to_json([str(p) for p in a.images])
    report["min"], report["max"] = float(m.min()), float(m.max())
    a.out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    for ph in report["photos"]:
        rep = ("n/a (one photo)" if ph["repeatability_rms"] is None else
               f"{100 * ph['repeatability_rms']:.2f} % RMS / {100 * ph['repeatability_max']:.2f} % max")
        print(f"{ph['image']}: residual {100 * ph['residual_rms']:.2f} % RMS, repeatability {rep}")
    print(f"M: {w}x{h}, peak 1, min {m.min():.3f}; written: {a.out} (+ {a.out.with_suffix('.json').name})")
    if a.apply:
        def edit(mj, rel):
            mj.setdefault("light", {})["attenuation_map"] = rel(a.out)

        print(f"calibrated manifest: {manifest_copy(a.apply, a.apply_out, a.in_place, edit)}")
        if a.apply_out is not None:
            print("  (it refers to the capture's own files: pass --allow-outside-paths to inspect / reconstruct it)")


def _apply_args(s) -> None:
    s.add_argument("--apply", type=Path, default=None, metavar="CAPTURE",
                   help="also write the result into a copy of CAPTURE's manifest (needs --apply-out or --in-place) (default: none)")
    s.add_argument("--apply-out", type=Path, default=None, metavar="FILE",
                   help="the calibrated manifest to write (paths rewritten relative to it); CAPTURE is not touched (default: none)")
    s.add_argument("--in-place", action="store_true",
                   help="overwrite CAPTURE/capture.json instead (a backup capture.json.bak is kept); default off")
    s.add_argument("--color-space", choices=("srgb", "linear"), default="srgb",
                   help="encoding of 8/16-bit photos, as the capture's color_space (default srgb; EXR is linear)")


EXAMPLE = "polarface calibrate color chart.jpg --out chart.json"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="colour chart and flash attenuation calibration (docs/calibration.md)",
        description="Calibrate what the fit cannot learn: `color` fits the capture's 3x4 color_correction to a "
                    "photographed ColorChecker Classic (ΔE2000 per patch before and after); `flash` fits the flash "
                    "attenuation map M from photos of a flat matte target (docs/calibration.md).")
    sub = p.add_subparsers(dest="calibrate_command", required=True, metavar="WHAT",
                           help="what to calibrate: color (a colour chart) or flash (the attenuation map)")

    s = sub.add_parser("color", help="fit the capture's 3x4 color_correction to a ColorChecker Classic")
    s.add_argument("images", type=Path, nargs="+", metavar="IMAGE",
                   help="cross-polarized flash photos of the chart (all patches in view, none clipped)")
    s.add_argument("--out", type=Path, default=None,
                   help="report JSON to write (the matrix, ΔE2000 per patch before/after); default: print only")
    s.add_argument("--corners", nargs=4, metavar="X,Y", default=None,
                   help="the chart's outer corners in pixels, in order: at dark skin (brown), bluish green, "
                        "black, white; skips detection (refined automatically by a few pixels); one IMAGE only (default: detect)")
    _apply_args(s)
    s.set_defaults(func=cmd_color)

    s = sub.add_parser("flash", help="fit the flash attenuation map M from photos of a flat matte target")
    s.add_argument("images", type=Path, nargs="+", metavar="IMAGE",
                   help="photos of a flat, matte, uniform target (white wall or card) filling the frame, "
                        "taken with the capture's phone, flash and filters")
    s.add_argument("--out", type=Path, required=True,
                   help="attenuation map to write (EXR, the photos' resolution, peak 1) and OUT.json (residuals) (required)")
    s.add_argument("--distance", type=float, nargs="+", required=True, metavar="M",
                   help="camera-to-target distance along the target's normal, metres (one, or one per photo) (required)")
    s.add_argument("--yaw", type=float, nargs="+", default=None, metavar="DEG",
                   help="target turned about the camera's vertical axis, degrees, + = its right side farther "
                        "(one or one per photo; default 0)")
    s.add_argument("--pitch", type=float, nargs="+", default=None, metavar="DEG",
                   help="target turned about the camera's horizontal axis, degrees, + = its top farther (default 0)")
    s.add_argument("--flash-offset", default="0,0,0", metavar="X,Y,Z",
                   help="flash position relative to the lens, metres, camera axes x right, y up, z backwards "
                        "(as light.offset; default 0,0,0)")
    s.add_argument("--capture", type=Path, default=None,
                   help="take the camera (intrinsics, distortion) from this capture's frames of the photos' size (default: none, --hfov)")
    s.add_argument("--hfov", type=float, default=None,
                   help="else: horizontal field of view, degrees (pinhole, centred) (default: none)")
    s.add_argument("--degree", type=int, default=4, help="total degree of the polynomial of log M (default 4)")
    _apply_args(s)
    s.set_defaults(func=cmd_flash)

