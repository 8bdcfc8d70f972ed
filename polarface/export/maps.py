"""What every export format shares: the run's mesh with its tangent frame and the maps, converted once.

Maps keep polarface's row order (row 0 = v = 1, the top of the image is the top of UV space): that is
already glTF's (image top = v_gltf 0, v_gltf = 1 − v), USD's and OBJ's image order, so only the
texture coordinates change per format, never the pixels. Written maps are 8-bit PNG:

- ``base_color.png``: the diffuse albedo k_d, clipped to [0, 1], sRGB-encoded (RGB).
- ``normal.png``: the tangent-space normal, unit length, encoded (n + 1) / 2, linear (RGB; +X = +u,
  +Y = +v = towards the image top, +Z out of the surface: the OpenGL / glTF / Blender convention).
- ``specular.png``: the specular gain k_s / ``specular_scale``, linear, grey (USD and OBJ).
- ``specular_weight.png``: the same gain, linear, 16-bit RGBA with the gain in every channel (glTF's
  KHR_materials_specular specularTexture: its alpha is the specular strength; the grey RGB only makes
  the file viewable).
- ``specular_color.png``: the same gain sRGB-encoded, 16-bit (glTF's KHR_materials_specular
  specularColorTexture, ``--gltf-specular color``: sRGB; 16 bits so that Blender decodes it to linear
  floats, see docs/export.md).
- ``sss_albedo.png`` (``--sss``): the single-scattering albedo of ``polarface.export.sss``, sRGB-encoded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from polarface.errors import InputError
from polarface.export.roughness import RoughnessFit, fit_roughness
from polarface.export.sss import single_scattering_albedo
from polarface.geometry.mesh import Mesh, build_mesh
from polarface.io.colour import linear_to_srgb
from polarface.io.images import write_png
from polarface.io.meshes import load_mesh
from polarface.rundir import RunDir, read_run_dir
from polarface.textures.resize import resize_texture

MAP_FILES = {"base_color": "base_color.png", "normal": "normal.png", "specular": "specular.png",
             "specular_weight": "specular_weight.png", "specular_color": "specular_color.png", "sss_albedo": "sss_albedo.png"}
MAP_BITS = {"specular_weight": 16, "specular_color": 16}


@dataclass(frozen=True)
class ExportAsset:
    run: RunDir
    mesh: Mesh  # in the run's world units (as mesh.obj), polarface uv (v up), tangents with w
    maps: dict[str, np.ndarray]  # encoded [0, 1] HxWxC images, keys of MAP_FILES
    roughness: RoughnessFit
    specular_scale: float  # specular gain = specular.png value × specular_scale

    def write_maps(self, folder: Path, keys: tuple[str, ...], stage=None) -> dict[str, Path]:
        """Write the maps among ``keys`` that this asset has (PNG) into ``folder``; returns their paths.
        ``stage`` (`polarface.io.atomic.atomic_files`): each is written under its temporary name."""
        folder.mkdir(parents=True, exist_ok=True)
        out = {}
        for key in keys:
            if key in self.maps:
                out[key] = folder / MAP_FILES[key]
                write_png(stage(out[key]) if stage else out[key], self.maps[key], bits=MAP_BITS.get(key, 8))
        return out


def _resize(img: np.ndarray, resolution: int) -> np.ndarray:
    t = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).to(torch.float64)
    return resize_texture(t, resolution).numpy().transpose(1, 2, 0)


def load_asset(run_dir: str | Path, resolution: int = 0, sss: bool = False) -> ExportAsset:
    """Read a run directory and convert its maps (optionally resized to ``resolution``² texels)."""
    run = read_run_dir(run_dir)
    if resolution < 0 or resolution > 16384:
        raise InputError("--resolution", f"{resolution} is out of range", expected="0 (the run's) or 1 … 16384")
    tex = dict(run.textures)
    if resolution:
        tex = {k: _resize(v, resolution) for k, v in tex.items()}
    fit = fit_roughness(run.material.roughness_blend, run.material.lobe_exponents, run.material.lobes_normalized)
    gain = tex["specular_gain"][..., :1] * fit.gain_factor
    scale = max(float(gain.max()), 1.0)
    normal = tex["normal"].astype(np.float64)
    normal = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    kd = np.clip(tex["diffuse_albedo"], 0.0, 1.0)
    spec = np.clip(gain / scale, 0.0, 1.0)
    maps = {
        "base_color": linear_to_srgb(kd),
        "normal": (normal + 1.0) * 0.5,
        "specular": spec,
        "specular_weight": np.repeat(spec, 4, axis=-1),
        "specular_color": linear_to_srgb(np.repeat(spec, 3, axis=-1)),
    }
    if sss:
        maps["sss_albedo"] = linear_to_srgb(single_scattering_albedo(kd))
    mesh = build_mesh(load_mesh(run.mesh_path))
    return ExportAsset(run, mesh, maps, fit, scale)
