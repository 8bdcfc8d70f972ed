"""Reading and validating `capture.json` (capture format v1, `polarface-capture/1`).

Every key of the spec is read here; bad values raise `InputError` naming the file, the frame and the
key. Keys the spec does not define (nerfstudio writes a few of its own) are reported, not used.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polarface.capture.cameras import Camera, Intrinsics, c2w_opengl_to_opencv
from polarface.errors import InputError
from polarface.io.image_header import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE
from polarface.io.json_file import read_json_object

FORMAT = "polarface-capture/1"
MAX_LIGHT_INTENSITY = 1e6  # the light's intensity (default 10): more would overflow rendered float32 values
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "p1", "p2")
TOP_KEYS = {"format", "mesh", "color_space", "color_correction", "scene_scale", "light", "camera_model", "frames",
            *INTRINSIC_KEYS}
FRAME_KEYS = {"file_path", "transform_matrix", "polarization", "kind", "mask_path", "exposure", "split",
              "attenuation_map", "light_position", *INTRINSIC_KEYS}
LIGHT_KEYS = {"intensity", "color", "offset", "attenuation_map"}
# Keys that nerfstudio / instant-ngp tools write and that carry nothing polarface needs.
KNOWN_FOREIGN = {"applied_transform", "ply_file_path", "orientation_override", "aabb_scale", "camera_angle_x",
                 "camera_angle_y", "depth_file_path", "colmap_im_id", "sharpness", "is_fisheye", "k4",
                 "auto_scale_poses_override", "mask_color"}


@dataclass(frozen=True)
class Light:
    intensity: float | None  # None: not given (a capture then uses 10.0, a render request the run's)
    color: np.ndarray  # (3,)
    offset: np.ndarray  # (3,) camera frame of transform_matrix (OpenGL axes), scaled world units
    attenuation_map: Path | None


@dataclass(frozen=True)
class Frame:
    index: int
    file_path: Path  # absolute
    name: str  # file_path as written in the manifest
    camera: Camera  # scaled world units, OpenCV convention inside
    c2w_gl: np.ndarray  # the manifest's matrix with its translation scaled
    polarization: str  # "cross" | "parallel"
    kind: str  # "photo" | "video"
    split: str  # "train" | "val"
    exposure: float
    mask_path: Path | None
    attenuation_map: Path | None
    light_position: np.ndarray  # (3,) scaled world position of the point light for this frame
    flash_position: np.ndarray  # (3,) where the capture's flash is: camera centre + R · light.offset

    @property
    def stem(self) -> str:
        return Path(self.name).stem


@dataclass(frozen=True)
class Manifest:
    path: Path  # the capture.json
    root: Path  # its folder
    mesh_path: Path | None
    color_space: str
    color_correction: np.ndarray | None  # (3,4)
    scene_scale: float
    scene_scale_given: bool
    light: Light
    camera_model: str
    frames: tuple[Frame, ...]

    def light_intensity(self, default: float = 10.0) -> float:
        return self.light.intensity if self.light.intensity is not None else default

    def select(self, polarization: str | None = None, split: str | None = None, kind: str | None = None):
        return [f for f in self.frames if (polarization is None or f.polarization == polarization)
                and (split is None or f.split == split) and (kind is None or f.kind == kind)]


class _Reader:
    def __init__(self, path: Path, allow_outside: bool = False) -> None:
        self.path = path
        self.allow_outside = allow_outside

    def fail(self, msg, key=None, frame=None, expected=None):
        raise InputError(self.path, msg, key=key, frame=frame, expected=expected)

    def number(self, d: dict, key: str, default=None, frame=None, positive=False, at_most=math.inf):
        if key not in d:
            if default is None:
                self.fail("missing", key, frame, "a number")
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(f"{v!r} is not a number", key, frame, "a number")
        if not math.isfinite(v):
            self.fail(f"{v!r} is not finite", key, frame, "a finite number")
        if positive and v <= 0:
            self.fail(f"{v!r} is not positive", key, frame, "a number > 0")
        if v > at_most:
            self.fail(f"{v!r} is too large", key, frame, f"at most {at_most:g}")
        return float(v)

    def array(self, d: dict, key: str, shape: tuple, frame=None) -> np.ndarray:
        v = d[key]
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail("is not a numeric array", key, frame, f"an array of shape {shape}")
        if a.shape != shape:
            self.fail(f"has shape {a.shape}", key, frame, f"shape {shape}")
        if not np.all(np.isfinite(a)):
            self.fail("contains NaN or inf", key, frame, "finite numbers")
        return a

    def choice(self, d: dict, key: str, options: tuple, default=None, frame=None) -> str:
        if key not in d:
            if default is None:
                self.fail("missing", key, frame, " or ".join(repr(o) for o in options))
            return default
        v = d[key]
        if v not in options:
            self.fail(f"{v!r} is not allowed", key, frame, " or ".join(repr(o) for o in options))
        return v

    def file(self, root: Path, d: dict, key: str, frame=None, must_exist=True, contained=True) -> Path:
        v = d[key]
        if not isinstance(v, str) or not v:
            self.fail(f"{v!r} is not a path", key, frame, "a path relative to the capture folder")
        if "\0" in v:
            self.fail(f"{v!r} contains a NUL character", key, frame, "a path relative to the capture folder")
        try:
            p = (root / v).resolve()  # follows symlinks: a link out of the folder is outside too
            exists = p.is_file()
        except (OSError, ValueError, RuntimeError) as e:  # too long, a symlink loop, ...
            self.fail(f"{v!r} is not a usable path ({e})", key, frame, "a path relative to the capture folder")
        if contained and not self.allow_outside and root != p and root not in p.parents:
            self.fail(f"{v!r} leads outside the capture folder {root} (to {p})", key, frame,
                      "a path inside the capture folder (or the option --allow-outside-paths)")
        if must_exist and not exists:
            self.fail(f"file not found: {p}", key, frame, "an existing file")
        return p


def check_rigid(r: _Reader, m: np.ndarray, frame: int) -> None:
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        r.fail(f"last row is {m[3].tolist()}", "transform_matrix", frame, "last row [0, 0, 0, 1]")
    rot = m[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        r.fail("the 3x3 part is not a rotation (not orthonormal or a reflection)", "transform_matrix", frame,
               "a rigid camera-to-world transform")


def _intrinsics(r: _Reader, top: dict, fr: dict, model: str, i: int) -> Intrinsics:
    def get(key, default=None, positive=False):
        if key in fr:
            return r.number(fr, key, frame=i, positive=positive)
        if key in top:
            return r.number(top, key, positive=positive)
        if default is None:
            r.fail("missing (neither in the frame nor at top level)", key, i, "intrinsics in pixels")
        return default

    w, h = get("w", positive=True), get("h", positive=True)
    if w != int(w) or h != int(h):
        r.fail("image size must be whole pixels", "w" if w != int(w) else "h", i, "an integer")
    if max(w, h) > MAX_IMAGE_SIDE or w * h > MAX_IMAGE_PIXELS:
        r.fail(f"image size {int(w)}x{int(h)} exceeds the limit", "w" if w > h else "h", i,
               f"at most {MAX_IMAGE_SIDE} pixels a side and {MAX_IMAGE_PIXELS} pixels in all")
    fx = get("fl_x", positive=True)
    fy = get("fl_y", fx, positive=True)
    cx, cy = get("cx", w / 2), get("cy", h / 2)
    dist = (0.0,) * 5
    if model == "OPENCV":
        dist = tuple(get(k, 0.0) for k in ("k1", "k2", "k3", "p1", "p2"))
    return Intrinsics(fx, fy, cx, cy, int(w), int(h), model, dist)


def _report_unknown(r: _Reader, d: dict, allowed: set, where: str) -> None:
    unknown = sorted(set(d) - allowed - KNOWN_FOREIGN)
    if unknown:
        warnings.warn(f"{r.path}: {where}: keys not in polarface-capture/1 are not used: {', '.join(unknown)}",
                      stacklevel=3)


def load_manifest(path: str | Path, *, scene_scale: float | None = None, mesh_largest_side=None,
                  require_files: bool = True, allow_outside_paths: bool = False) -> Manifest:
    """Parse and validate a capture.json (or a render request).

    scene_scale: overrides the file's (render requests use the run's). mesh_largest_side: a callable
    taking the mesh path and returning the mesh's largest bounding-box side (default scene_scale).
    require_files: images, masks and attenuation maps must exist (False for render requests).
    allow_outside_paths: accept paths leading outside the manifest's folder (`../`, absolute paths,
    symlinks out); by default every path must lie inside it.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "capture.json"
    r = _Reader(path, allow_outside_paths)
    top = read_json_object(path, "a capture folder with capture.json (an object with 'format' and 'frames')")
    root = path.parent.resolve()
    fmt = top.get("format")
    if fmt != FORMAT:
        r.fail(f"{fmt!r} is not a supported format", "format", expected=repr(FORMAT))
    _report_unknown(r, top, TOP_KEYS, "top level")
    mesh_path = None
    if "mesh" in top:
        mesh_path = r.file(root, top, "mesh", must_exist=True)
    elif require_files:
        r.fail("missing", "mesh", expected="a mesh path (.obj, .ply, .glb, .gltf)")
    color_space = r.choice(top, "color_space", ("srgb", "linear"), default="srgb")
    cc = r.array(top, "color_correction", (3, 4)) if "color_correction" in top else None
    model = r.choice(top, "camera_model", ("PINHOLE", "OPENCV"), default="PINHOLE")

    given = "scene_scale" in top
    if scene_scale is not None:
        scale = float(scene_scale)
    elif given:
        scale = r.number(top, "scene_scale", positive=True)
    else:
        if mesh_largest_side is None or mesh_path is None:
            r.fail("missing and no mesh to derive it from", "scene_scale", expected="a number > 0")
        side = float(mesh_largest_side(mesh_path)) if mesh_path is not None else 0.0
        if not side > 0:
            r.fail("the mesh has zero extent, so the default scene_scale is undefined", "mesh")
        scale = 1.0 / side

    light_d = top.get("light", {})
    if not isinstance(light_d, dict):
        r.fail("is not an object", "light", expected="an object with intensity/color/offset/attenuation_map")
    _report_unknown(r, light_d, LIGHT_KEYS, "light")
    light = Light(
        intensity=r.number(light_d, "intensity", positive=True, at_most=MAX_LIGHT_INTENSITY)
        if "intensity" in light_d else None,
        color=r.array(light_d, "color", (3,)) if "color" in light_d else np.ones(3),
        offset=(r.array(light_d, "offset", (3,)) if "offset" in light_d else np.zeros(3)) * scale,
        attenuation_map=(r.file(root, light_d, "attenuation_map", must_exist=require_files)
                         if "attenuation_map" in light_d else None),
    )

    frames_d = top.get("frames")
    if not isinstance(frames_d, list) or not frames_d:
        r.fail("missing or empty", "frames", expected="a non-empty array of frames")
    frames = []
    for i, fr in enumerate(frames_d):
        if not isinstance(fr, dict):
            r.fail("is not an object", "frames", i, "an object")
        _report_unknown(r, fr, FRAME_KEYS, f"frame {i}")
        if "file_path" not in fr:
            r.fail("missing", "file_path", i, "an image path")
        fp = r.file(root, fr, "file_path", i, must_exist=require_files)
        if "transform_matrix" not in fr:
            r.fail("missing", "transform_matrix", i, "a 4x4 camera-to-world matrix")
        m = r.array(fr, "transform_matrix", (4, 4), i)
        check_rigid(r, m, i)
        m = m.copy()
        m[:3, 3] *= scale
        pol = r.choice(fr, "polarization", ("cross", "parallel"), frame=i)
        intr = _intrinsics(r, top, fr, model, i)
        cam = Camera(intr, c2w_opengl_to_opencv(m))
        flash = m[:3, 3] + m[:3, :3] @ light.offset
        lp = r.array(fr, "light_position", (3,), i) * scale if "light_position" in fr else flash
        frames.append(Frame(
            index=i, file_path=fp, name=str(fr["file_path"]), camera=cam, c2w_gl=m, polarization=pol,
            kind=r.choice(fr, "kind", ("photo", "video"), default="photo", frame=i),
            split=r.choice(fr, "split", ("train", "val"), default="train", frame=i),
            exposure=r.number(fr, "exposure", 1.0, frame=i, positive=True),
            mask_path=(r.file(root, fr, "mask_path", i, must_exist=require_files)
                       if "mask_path" in fr else None),
            attenuation_map=(r.file(root, fr, "attenuation_map", i, must_exist=require_files)
                             if "attenuation_map" in fr else light.attenuation_map),
            light_position=lp, flash_position=flash,
        ))
    return Manifest(path, root, mesh_path, color_space, cc, scale, given, light, model, tuple(frames))
