"""Rendering whole frames from a run directory: render requests, synthetic captures, evaluation.

Every pixel centre is ray-cast; pixels that see the mesh are decoded and shaded by the one renderer
(`polarface.render.render`); a shadow ray per pixel is traced when the light is not at the camera.
Background pixels are 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from polarface.capture.frame_images import load_attenuation
from polarface.capture.manifest import Frame
from polarface.geometry.gbuffer import FrameTable, MeshTensors, decode
from polarface.geometry.mesh import Mesh, build_mesh
from polarface.geometry.raycast import EmbreeCaster
from polarface.geometry.records import (
    CastOptions,
    Records,
    build_frame_records,
    is_colocated,
    shadowed,
)
from polarface.io.meshes import load_mesh
from polarface.render.renderer import Lighting, render
from polarface.rundir import RunDir
from polarface.shading.brdf import Material
from polarface.shading.light import light_rgb
from polarface.textures.texture_set import TextureSet

RENDER_CAST = CastOptions(silhouette_band=0, min_cos=-2.0, drop_shadowed=False)


@dataclass
class Scene:
    """What rendering needs, resident on one device."""

    mesh: Mesh
    mesh_t: MeshTensors
    caster: EmbreeCaster
    textures: TextureSet
    material: Material
    diffuse_scale_parallel: torch.Tensor
    light_intensity: float
    device: torch.device

    def lighting(self, intensity: float, color: np.ndarray) -> Lighting:
        return Lighting(light_rgb(color, intensity, self.device), self.diffuse_scale_parallel.to(self.device))


def scene_from_run(run: RunDir, device="cpu", mesh: Mesh | None = None) -> Scene:
    m = run.material
    mesh = mesh if mesh is not None else build_mesh(load_mesh(run.mesh_path)).scaled(m.scene_scale)
    device = torch.device(device)
    return Scene(
        mesh=mesh, mesh_t=MeshTensors.from_mesh(mesh, device), caster=EmbreeCaster(mesh.positions, mesh.faces),
        textures=TextureSet.from_images(run.textures, device),
        material=Material(m.roughness_blend, tuple(m.lobe_exponents), m.lobes_normalized, m.f0,
                          diffuse_lambert_blend=m.diffuse_lambert_blend),
        diffuse_scale_parallel=torch.tensor(m.diffuse_scale_parallel, dtype=torch.float32, device=device),
        light_intensity=m.light_intensity, device=device,
    )


@dataclass(frozen=True)
class FrameRender:
    image: np.ndarray  # (H,W,3) float32 linear
    mask: np.ndarray  # (H,W) bool: pixel sees the mesh


def render_frame(scene: Scene, frame: Frame, *, light_intensity: float, light_color: np.ndarray,
                 filtering: str = "trilinear", chunk: int = 1 << 20, use_attenuation: bool = True,
                 shader=render) -> FrameRender:
    """Render one frame (its camera, polarization, exposure, attenuation and light position). `shader`:
    `polarface.render.renderer.render` (the model), or a function of the same signature that shades the
    records otherwise (the benchmark's mismatch worlds, `benchmarks/world.py`)."""
    cam = frame.camera
    w, h = cam.intrinsics.width, cam.intrinsics.height
    atten = load_attenuation(frame) if use_attenuation else None
    # RENDER_CAST keeps every pixel that sees the mesh, so the records are the frame's hit mask.
    rec_np = build_frame_records(scene.caster, scene.mesh, cam, frame.light_position, 0, attenuation=atten,
                                 options=RENDER_CAST)
    mask = np.zeros(h * w, bool)
    mask[rec_np["pixel"]] = True
    colocated = is_colocated(frame.light_position, cam.centre)
    dev = scene.device
    table = FrameTable.from_frames([frame], dev)  # the records carry frame id 0
    lighting = scene.lighting(light_intensity, light_color)
    image = np.zeros((h * w, 3), np.float32)
    for s in range(0, len(rec_np), chunk):
        part = rec_np[s:s + chunk]
        with torch.no_grad():
            gb = decode(Records.from_numpy(part).to(dev), scene.mesh_t, table)
            vis = None
            if not colocated:
                occ = shadowed(scene.caster, gb.position.double().cpu().numpy(), gb.normal.double().cpu().numpy(),
                               frame.light_position)
                vis = torch.as_tensor(~occ, device=dev)
            out = shader(scene.textures, gb, scene.material, lighting, filtering=filtering, visibility=vis)
        image[part["pixel"]] = out.value.float().cpu().numpy()
    return FrameRender(image.reshape(h, w, 3), mask.reshape(h, w))
