"""The run directory (spec, "Reconstruction outputs"): textures, material.json and the mesh.

Textures are HxWxC numpy images with row 0 = v = 1. EXR is the primary form (linear; the normal map
raw tangent-space xyz in [-1, 1]); 16-bit PNG previews are written beside them (albedo sRGB-encoded,
specular gain linear, normal (n + 1) / 2).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from polarface.capture.manifest import MAX_LIGHT_INTENSITY
from polarface.errors import InputError
from polarface.geometry.mesh import Mesh
from polarface.io.atomic import write_json_atomic
from polarface.io.colour import linear_to_srgb, srgb_to_linear
from polarface.io.image_header import MAX_IMAGE_SIDE, check_image_header
from polarface.io.images import read_image, write_exr, write_png
from polarface.io.json_file import read_json_object
from polarface.io.meshes import write_mtl, write_obj
from polarface.io.run_paths import run_output
from polarface.io.run_state import require_finished
from polarface.textures.texture_set import TEXTURE_CHANNELS

MATERIAL_FORMAT = "polarface-material/1"


@dataclass(frozen=True)
class MaterialFile:
    roughness_blend: float = 0.5
    lobe_exponents: tuple[float, float] = (12.0, 48.0)
    lobes_normalized: bool = True
    f0: float = 0.04
    diffuse_scale_parallel: tuple[float, float, float] = (1.0, 1.0, 1.0)
    light_intensity: float = 10.0
    scene_scale: float = 1.0
    texture_resolution: int = 0
    diffuse_lambert_blend: float = 0.0  # β: f_d = (1 − β)·eq. (4) + β·k_d/π (0: the paper's diffuse)
    format: str = field(default=MATERIAL_FORMAT)

    def to_json(self) -> dict:
        d = asdict(self)
        d["lobe_exponents"] = list(self.lobe_exponents)
        d["diffuse_scale_parallel"] = list(self.diffuse_scale_parallel)
        return {"format": d.pop("format"), **d}


def read_material(path: Path) -> MaterialFile:
    d = read_json_object(path, "material.json of a run directory")
    if d.get("format") != MATERIAL_FORMAT:
        raise InputError(path, f"format is {d.get('format')!r}", key="format", expected=repr(MATERIAL_FORMAT))
    default = MaterialFile()
    out = {}
    for key in ("roughness_blend", "f0", "light_intensity", "scene_scale", "texture_resolution",
                "diffuse_lambert_blend"):
        v = d.get(key, getattr(default, key))
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(path, f"{v!r} is not a finite number", key=key, expected="a number")
        out[key] = v
    for key in ("roughness_blend", "diffuse_lambert_blend"):
        if not 0.0 <= out[key] <= 1.0:
            raise InputError(path, f"{out[key]} is outside [0, 1]", key=key)
    if out["scene_scale"] <= 0 or out["light_intensity"] <= 0:
        raise InputError(path, "must be > 0", key="scene_scale" if out["scene_scale"] <= 0 else "light_intensity")
    for key, n in (("lobe_exponents", 2), ("diffuse_scale_parallel", 3)):
        v = d.get(key, list(getattr(default, key)))
        numbers = isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        a = np.asarray(v, dtype=np.float64) if numbers else None
        if a is None or a.shape != (n,) or not np.all(np.isfinite(a)):
            raise InputError(path, f"{v!r} is not {n} numbers", key=key, expected=f"an array of {n} numbers")
        out[key] = tuple(float(x) for x in a)
    ln = d.get("lobes_normalized", True)
    if not isinstance(ln, bool):
        raise InputError(path, f"{ln!r} is not a boolean", key="lobes_normalized", expected="true or false")
    out["lobes_normalized"] = ln
    _check_material_ranges(path, out)
    out["texture_resolution"] = int(out["texture_resolution"])
    return MaterialFile(**out)


MAX_LOBE_EXPONENT = 1e4  # a lobe narrower than this is a mirror; rendered values stay finite in float32


def _check_material_ranges(path: Path, out: dict) -> None:
    """material.json's numbers within what evaluate, render and export can use (one InputError naming the key)."""
    for i, p in enumerate(out["lobe_exponents"]):
        if not 0.0 < p <= MAX_LOBE_EXPONENT:
            raise InputError(path, f"{p} is outside (0, {MAX_LOBE_EXPONENT:g}]", key=f"lobe_exponents[{i}]",
                             expected="a Blinn-Phong exponent > 0")
    if not 0.0 <= out["f0"] < 1.0:
        raise InputError(path, f"{out['f0']} is outside [0, 1)", key="f0", expected="a Fresnel reflectance in [0, 1)")
    if out["light_intensity"] > MAX_LIGHT_INTENSITY:
        raise InputError(path, f"{out['light_intensity']:g} is too large", key="light_intensity",
                         expected=f"at most {MAX_LIGHT_INTENSITY:g} (rendered values stay finite)")
    r = out["texture_resolution"]
    if r != int(r) or not 0 <= r <= MAX_IMAGE_SIDE:
        raise InputError(path, f"{r} is not a texture size", key="texture_resolution",
                         expected=f"an integer in [0, {MAX_IMAGE_SIDE}]")


def write_material(path: Path, material: MaterialFile) -> None:
    write_json_atomic(path, material.to_json())


def write_textures(run_dir: Path, images: dict[str, np.ndarray]) -> None:
    """Write the four maps as EXR (float32) plus 16-bit PNG previews into RUN_DIR/textures/."""
    for name, img in images.items():
        img = np.asarray(img, dtype=np.float32)
        write_exr(run_output(run_dir, f"textures/{name}.exr"), img)
        if name == "diffuse_albedo":
            write_png(run_output(run_dir, f"textures/{name}.png"), linear_to_srgb(img), bits=16)
        elif name == "specular_gain":
            write_png(run_output(run_dir, f"textures/{name}.png"), img, bits=16)
        elif name == "normal":
            write_png(run_output(run_dir, f"textures/{name}.png"), (img + 1.0) / 2.0, bits=16)


def read_textures(run_dir: Path) -> dict[str, np.ndarray]:
    """The four maps of a run directory (EXR preferred; 16-bit PNG accepted where no EXR is present)."""
    tdir = Path(run_dir) / "textures"
    out = {}
    size = None  # the albedo's header size: every other map must match it before it is decoded
    for name, channels in TEXTURE_CHANNELS.items():
        exr, png = tdir / f"{name}.exr", tdir / f"{name}.png"
        src = exr if exr.is_file() else png if png.is_file() else None
        if src is not None:
            hdr = check_image_header(src, expected=size, expected_source="the albedo is")
            if size is None and hdr is not None:
                size = (hdr.width, hdr.height)
        if exr.is_file():
            img = read_image(exr).pixels
        elif png.is_file():
            img = read_image(png).pixels
            if name == "diffuse_albedo":
                img = srgb_to_linear(img[..., :3])
            elif name == "normal":
                img = img[..., :3] * 2.0 - 1.0
            elif name == "ambient":
                img = srgb_to_linear(img[..., :3])
        elif name == "ambient":
            continue  # optional: zero ambient
        else:
            raise InputError(exr, "texture not found", expected=f"textures/{name}.exr (or .png)")
        if img.shape[-1] < channels:
            img = np.repeat(img[..., :1], channels, axis=-1)
        img = img[..., :channels].astype(np.float32)
        if not np.all(np.isfinite(img)):
            raise InputError(exr if exr.is_file() else png, "texture contains NaN or inf")
        out[name] = img
    shape = out["diffuse_albedo"].shape[:2]
    if "ambient" not in out:
        out["ambient"] = np.zeros((*shape, 3), np.float32)
    for name, img in out.items():
        if img.shape[:2] != shape:
            raise InputError(tdir / f"{name}.exr", f"texture is {img.shape[1]}x{img.shape[0]}, the albedo is "
                             f"{shape[1]}x{shape[0]}", expected="all textures the same size")
    return out


def write_mesh(run_dir: Path, mesh: Mesh, scene_scale: float) -> None:
    """mesh.obj + mesh.mtl in the capture's world units (positions / scene_scale)."""
    f = mesh.faces
    write_obj(run_output(run_dir, "mesh.obj"), mesh.positions / scene_scale, f, mesh.uvs[f], mesh.normals[f],
              mtl_name="mesh.mtl", material_name="skin")
    write_mtl(run_output(run_dir, "mesh.mtl"), "skin", {
        "diffuse": "textures/diffuse_albedo.png", "specular": "textures/specular_gain.png",
        "normal": "textures/normal.png"})


FILLED_CODE = 64  # coverage.png: a texel with too little evidence, its values filled from its UV chart


def write_evidence(run_dir: Path, evidence: np.ndarray, min_evidence: float, filled: np.ndarray | None = None,
                   views: np.ndarray | None = None, uncertainty: np.ndarray | None = None) -> None:
    """textures/evidence.exr (the per-texel sum of the observation weights W at the last level) and
    textures/coverage.png (8-bit: 255 where evidence >= min_evidence; FILLED_CODE where `filled`, the
    texels below it whose values were filled from their chart's seen texels; 0 elsewhere). Readers
    that threshold at 0.5 keep reading "seen enough". With `views`: textures/views.exr, the number of
    training frames that see each texel at the last level (float32 counts). With `uncertainty` (R, R, 3):
    textures/uncertainty.exr, how sure the albedo, normal and gain of each texel are (R, G, B; 0 sure, 1
    not constrained by any pixel; `polarface.optim.uncertainty`)."""
    evidence = np.asarray(evidence, dtype=np.float32)
    write_exr(run_output(run_dir, "textures/evidence.exr"), evidence)
    if views is not None:
        write_exr(run_output(run_dir, "textures/views.exr"), np.asarray(views, dtype=np.float32))
    if uncertainty is not None:
        write_exr(run_output(run_dir, "textures/uncertainty.exr"), np.asarray(uncertainty, dtype=np.float32))
    seen = evidence >= min_evidence
    code = np.where(seen, 255, FILLED_CODE * (filled & ~seen) if filled is not None else 0)
    write_png(run_output(run_dir, "textures/coverage.png"), code.astype(np.float32) / 255.0, bits=8)


@dataclass(frozen=True)
class RunDir:
    path: Path
    material: MaterialFile
    textures: dict[str, np.ndarray]
    mesh_path: Path


def read_run_dir(path: str | Path) -> RunDir:
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "run directory not found", expected="a folder with textures/, material.json, mesh.obj")
    require_finished(path)
    material = read_material(path / "material.json")
    mesh_path = path / "mesh.obj"
    if not mesh_path.is_file():
        raise InputError(mesh_path, "file not found", expected="the run's mesh (mesh.obj)")
    return RunDir(path, material, read_textures(path), mesh_path)
