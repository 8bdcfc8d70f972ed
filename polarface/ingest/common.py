"""What every importer shares: a tool's cameras (`ToolCamera`) become capture frames: polarization, kind
and split from the image paths, the images and the mesh checked against the cameras, and `capture.json`
written (images referenced in place by relative path, or copied). Every check runs before anything is
written, and nothing is written outside OUT.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from polarface.capture.cameras import Camera, Intrinsics, c2w_opengl_to_opencv
from polarface.capture.manifest import FORMAT, load_manifest
from polarface.errors import InputError
from polarface.ingest.frames_sidecar import SIDECAR_NAME
from polarface.io.meshes import load_mesh

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".heic", ".heif", ".exr", ".tif", ".tiff")
# `polarface frames` writes this sidecar next to the frames it decodes from a video.
FRAMES_SIDECAR = SIDECAR_NAME
# A camera sees the mesh when at least this fraction of (a sample of) its vertices project into the image.
MIN_VISIBLE_FRACTION = 0.05
DIST_KEYS = ("k1", "k2", "k3", "p1", "p2")


@dataclass(frozen=True)
class ToolCamera:
    """One registered image as a tool gives it, converted to the capture format's conventions.

    name: the image's path relative to the images folder (what the polarization/kind globs match).
    where: how the tool's file names this entry (for messages), e.g. "image_id 3" or "camera 'IMG_1'".
    c2w_gl: 4x4 camera-to-world, OpenGL camera axes, in the tool's world frame and units.
    intrinsics: fl_x fl_y cx cy w h, and k1 k2 k3 p1 p2 (OpenCV's radial-tangential model) where the
    tool's model has distortion; pixels, origin at the image's top-left corner, pixel centres at +0.5.
    """

    name: str
    where: str
    image: Path
    c2w_gl: np.ndarray = field(repr=False)
    intrinsics: dict = field(default_factory=dict)
    mask: Path | None = None


@dataclass(frozen=True)
class ImportOptions:
    mesh: Path
    out: Path
    cross: tuple[str, ...] = ()  # globs or N-M ranges (`matches`), any of them; empty: the path contains "cross"
    parallel: tuple[str, ...] = ()  # the same; empty: the path contains "parallel"
    video: str | None = None  # glob; None: the path contains "video" or the image came from `polarface frames`
    val_every: int | None = None  # None: a few photos of each polarization; 0: none
    copy: bool = False
    skip_unpolarized: bool = False

    def __post_init__(self) -> None:
        for k in ("cross", "parallel"):  # one pattern given as a string is one pattern, not its characters
            v = getattr(self, k)
            object.__setattr__(self, k, (v,) if isinstance(v, str) else tuple(v or ()))


def warn(message: str) -> None:
    """A warning for the user (the command prints it as one line)."""
    warnings.warn(message, UserWarning, stacklevel=2)


def list_images(root: Path) -> list[Path]:
    """Image files under `root` (recursively), sorted."""
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _natural_key(s: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _matches(name: str, pattern: str) -> bool:
    """A glob matches the image's relative path or its file name (case-insensitive); a pattern N-M (two
    whole numbers) matches a file name whose last number lies in [N, M] (nerfstudio's frame_00001.png)."""
    name, pattern = name.lower(), pattern.lower()
    file = name.rsplit("/", 1)[-1]
    span = re.fullmatch(r"(\d+)-(\d+)", pattern.strip())
    if span:
        numbers = re.findall(r"\d+", file.rsplit(".", 1)[0])
        return bool(numbers) and int(span[1]) <= int(numbers[-1]) <= int(span[2])
    return fnmatch.fnmatchcase(name, pattern) or fnmatch.fnmatchcase(file, pattern)


def matches_any(name: str, patterns) -> bool:
    return any(_matches(name, p) for p in patterns)


def polarization_of(name: str, opts: ImportOptions) -> str | None:
    cross = matches_any(name, opts.cross) if opts.cross else "cross" in name.lower()
    parallel = matches_any(name, opts.parallel) if opts.parallel else "parallel" in name.lower()
    if cross and parallel:
        return "both"
    return "cross" if cross else "parallel" if parallel else None


def kind_of(name: str, image: Path, opts: ImportOptions) -> str:
    if opts.video:
        return "video" if _matches(name, opts.video) else "photo"
    return "video" if "video" in name.lower() or (image.parent / FRAMES_SIDECAR).is_file() else "photo"


def name_list(items, limit: int = 5) -> str:
    items = list(items)
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(repr(i) for i in items[:limit]) + more


def assign_polarization(source: Path, cams: list[ToolCamera], opts: ImportOptions) -> list[tuple[ToolCamera, str]]:
    out, unmatched = [], []
    rule = ("the --cross/--parallel patterns" if opts.cross or opts.parallel
            else "a path containing 'cross' or 'parallel', or --cross PATTERN / --parallel PATTERN")
    for c in cams:
        pol = polarization_of(c.name, opts)
        if pol == "both":
            raise InputError(source, f"{c.where}: image {c.name!r} matches both the cross and the parallel rule",
                             expected="exactly one of " + rule)
        if pol is None:
            unmatched.append(c.name)
            continue
        out.append((c, pol))
    if unmatched:
        if not opts.skip_unpolarized:
            raise InputError(source, f"{len(unmatched)} image(s) have no polarization: {name_list(unmatched)}",
                             expected=rule + " (or --skip-unpolarized)")
        warn(f"{source}: {len(unmatched)} image(s) with no polarization skipped: {name_list(unmatched)}")
    for pol in ("cross", "parallel"):
        if not any(p == pol for _, p in out):
            raise InputError(source, f"no frame has polarization {pol!r} ({len(out)} frame(s) matched the other)",
                             expected=f"at least one image matching {rule}")
    return out


def assign_splits(frames: list[dict], val_every: int | None, source: Path) -> None:
    """Mark held-out frames (`split: val`) per polarization, in name order. Photos are held out where a
    polarization has at least two (evaluation at full resolution); default: about one in eight, at
    most 3 and at least 1 of 3 or more, spread evenly; `val_every` N: every N-th (0: none)."""
    for pol in ("cross", "parallel"):
        group = sorted((f for f in frames if f["polarization"] == pol), key=lambda f: _natural_key(f["file_path"]))
        photos = [f for f in group if f["kind"] == "photo"]
        cand = photos if len(photos) >= 2 else group
        if val_every is None:
            k = 0 if len(cand) < 3 else min(3, max(1, len(cand) // 8))
            picks = [cand[int((i + 0.5) * len(cand) / k)] for i in range(k)]
        elif val_every > 0:
            picks = cand[val_every - 1::val_every]
        else:
            picks = []
        if picks and len(picks) >= len(cand):
            what = "photos" if cand is photos else "frames"
            raise InputError("--val-every", f"{val_every} would hold out all {len(cand)} {pol} {what}",
                             expected="a larger N (or 0: no held-out frames)")
        for f in group:
            f["split"] = "val" if any(f is p for p in picks) else "train"


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) as polarface reads the image (EXIF orientation applied to JPEG/HEIC)."""
    if path.suffix.lower() in (".jpg", ".jpeg", ".png"):
        from PIL import Image

        with Image.open(path) as im:
            w, h = im.size
            if path.suffix.lower() != ".png" and im.getexif().get(0x0112, 1) in (5, 6, 7, 8):
                w, h = h, w
        return w, h
    from polarface.io.images import read_image

    px = read_image(path).pixels
    return px.shape[1], px.shape[0]


def check_images(source: Path, cams: list[ToolCamera]) -> None:
    for c in cams:
        if not c.image.is_file():
            raise InputError(source, f"{c.where}: image {c.name!r} not found: {c.image}",
                             expected="the image file in the images folder")
        w, h = image_size(c.image)
        iw, ih = int(c.intrinsics["w"]), int(c.intrinsics["h"])
        if (w, h) != (iw, ih):
            raise InputError(source, f"{c.where}: image {c.name!r} is {w}x{h} pixels but its camera is {iw}x{ih}",
                             expected="the images the tool was run on, at their original size and orientation")
        if c.mask is not None and not c.mask.is_file():
            raise InputError(source, f"{c.where}: mask not found: {c.mask}", key="mask_path", expected="a mask image")


def _camera(c: ToolCamera) -> Camera:
    i = c.intrinsics
    dist = tuple(float(i.get(k, 0.0)) for k in DIST_KEYS)
    intr = Intrinsics(float(i["fl_x"]), float(i["fl_y"]), float(i["cx"]), float(i["cy"]), int(i["w"]), int(i["h"]),
                      "OPENCV" if any(dist) else "PINHOLE", dist)
    return Camera(intr, c2w_opengl_to_opencv(c.c2w_gl))


def visible_fraction(camera: Camera, points: np.ndarray) -> float:
    """Fraction of `points` (world) that project into the camera's image, in front of it."""
    from polarface.capture.cameras import project

    intr = camera.intrinsics
    w2c = camera.w2c
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    front = z > 1e-12
    # only points near the field of view go through the distortion polynomial (it folds back far outside)
    xn, yn = pc[:, 0] / np.where(front, z, 1.0), pc[:, 1] / np.where(front, z, 1.0)
    near = front & (np.abs(xn) < 1.5 * intr.width / intr.fx) & (np.abs(yn) < 1.5 * intr.height / intr.fy)
    if not near.any():
        return 0.0
    uv, _ = project(camera, points[near])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    return float(inside.sum()) / len(points)


def check_mesh_in_view(mesh_path: Path, positions: np.ndarray, cams: list[ToolCamera]) -> None:
    """The mesh must be in the cameras' frame and units: seen by at least one camera, not around them."""
    pts = positions[:: max(1, len(positions) // 4000)]
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    centres = np.stack([c.c2w_gl[:3, 3] for c in cams])
    if np.all((centres > lo) & (centres < hi)):
        raise InputError(mesh_path, f"every camera lies inside the mesh's bounding box ({lo.round(4).tolist()} to "
                                    f"{hi.round(4).tolist()})",
                         expected="the mesh in the photogrammetry tool's frame and units (wrong scale?)")
    blind = [c.name for c in cams if visible_fraction(_camera(c), pts) < MIN_VISIBLE_FRACTION]
    if len(blind) == len(cams):
        raise InputError(mesh_path, f"the mesh lies outside every camera's view ({len(cams)} cameras; mesh bounding "
                                    f"box {lo.round(4).tolist()} to {hi.round(4).tolist()})",
                         expected="the mesh in the photogrammetry tool's frame and units (wrong frame or scale?)")
    if blind:
        warn(f"{mesh_path}: {len(blind)} of {len(cams)} cameras see little or none of the mesh "
             f"(under {MIN_VISIBLE_FRACTION:.0%} of its vertices in view): {name_list(blind)}")


def _out_checks(out: Path, input_dirs: list[Path]) -> None:
    out = out.resolve()
    for d in input_dirs:
        d = d.resolve()
        if out == d or out.is_relative_to(d):
            raise InputError(out, f"lies inside an input folder ({d}); nothing is written into the input",
                             expected="an --out folder outside the images and the tool's model")
    if (out / "capture.json").exists():
        raise InputError(out / "capture.json", "already exists", expected="a new --out folder")


def _relative(path: Path, out: Path) -> str:
    return Path(os.path.relpath(path.resolve(), out.resolve())).as_posix()


def _load_positions(mesh_path: Path) -> np.ndarray:
    try:
        return load_mesh(mesh_path).positions
    except InputError as e:
        if "no UVs" in str(e):
            raise InputError(mesh_path, "mesh has no UVs (texture coordinates)",
                             expected=f"a mesh with UVs: run `polarface uv {mesh_path} --out MESH_WITH_UVS` first") from e
        raise


def write_capture(source: Path, cams: list[ToolCamera], opts: ImportOptions, *, images_root: Path,
                  input_dirs: list[Path] = ()) -> dict:
    """Check everything, then write OPTS.out/capture.json (and copies with --copy). Returns a summary."""
    out = Path(opts.out)
    _out_checks(out, [images_root, *input_dirs])
    if not cams:
        raise InputError(source, "no registered camera", expected="cameras with poses")
    positions = _load_positions(Path(opts.mesh))
    check_images(source, cams)
    pairs = assign_polarization(source, cams, opts)
    cams = [c for c, _ in pairs]
    check_mesh_in_view(Path(opts.mesh), positions, cams)

    distorted = any(any(c.intrinsics.get(k, 0.0) for k in DIST_KEYS) for c in cams)
    frames, copies = [], []
    for c, pol in pairs:
        fr = {"file_path": None, "transform_matrix": np.asarray(c.c2w_gl, dtype=np.float64).tolist(),
              "polarization": pol, "kind": kind_of(c.name, c.image, opts)}
        for k in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            fr[k] = c.intrinsics[k]
        if distorted:
            for k in DIST_KEYS:
                fr[k] = float(c.intrinsics.get(k, 0.0))
        if opts.copy:
            rel = Path(c.name)
            if rel.is_absolute() or ".." in rel.parts:
                rel = Path(c.image.name)
            dst = out / "images" / rel
            copies.append((c.image, dst))
            fr["file_path"] = _relative(dst, out)
            if c.mask is not None:
                mdst = (out / "masks" / rel).with_suffix(c.mask.suffix)
                copies.append((c.mask, mdst))
                fr["mask_path"] = _relative(mdst, out)
        else:
            fr["file_path"] = _relative(c.image, out)
            if c.mask is not None:
                fr["mask_path"] = _relative(c.mask, out)
        frames.append(fr)
    assign_splits(frames, opts.val_every, source)
    mesh_src = Path(opts.mesh)
    if opts.copy:
        copies.append((mesh_src, out / mesh_src.name))
        mesh_ref = mesh_src.name
    else:
        mesh_ref = _relative(mesh_src, out)
    manifest = {"format": FORMAT, "mesh": mesh_ref, "camera_model": "OPENCV" if distorted else "PINHOLE",
                "frames": frames}

    out.mkdir(parents=True, exist_ok=True)
    for src, dst in copies:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
    path = out / "capture.json"
    path.write_text(json.dumps(manifest, indent=1))
    side = float((positions.max(axis=0) - positions.min(axis=0)).max())
    # what was written reads back as a valid capture (in place, its paths lead out of it on purpose)
    load_manifest(path, mesh_largest_side=lambda _p: side, allow_outside_paths=not opts.copy)
    counts = {f"{pol} {split}": sum(1 for f in frames if f["polarization"] == pol and f["split"] == split)
              for pol in ("cross", "parallel") for split in ("train", "val")}
    return {"capture": path, "frames": len(frames), "counts": counts, "in_place": not opts.copy,
            "videos": sum(1 for f in frames if f["kind"] == "video"), "camera_model": manifest["camera_model"]}
