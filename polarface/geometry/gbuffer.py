"""Decode compact records into the per-pixel geometry the shading needs (a G-buffer), on any device.

Names carry the convention: w_i points from the surface towards the light, w_o towards the camera,
both unit; `light_dist` is d in I / d^2; `exposure_atten` is exposure * M(p) (the frame's exposure times
the flash attenuation map at the pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from polarface.geometry.mesh import Mesh
from polarface.geometry.records import Records
from polarface.vectors import unit


@dataclass(frozen=True)
class MeshTensors:
    positions: torch.Tensor  # (V,3)
    uvs: torch.Tensor  # (V,2)
    normals: torch.Tensor  # (V,3)
    tangents: torch.Tensor  # (V,4)
    faces: torch.Tensor  # (F,3) int64

    @classmethod
    def from_mesh(cls, mesh: Mesh, device="cpu", dtype=torch.float32) -> "MeshTensors":
        def t(a):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)

        return cls(t(mesh.positions), t(mesh.uvs), t(mesh.normals), t(mesh.tangents),
                   torch.as_tensor(mesh.faces, dtype=torch.int64, device=device))


@dataclass(frozen=True)
class FrameTable:
    """Per-frame values indexed by a record's frame id."""

    centre: torch.Tensor  # (F,3) camera centres, scaled world
    light_position: torch.Tensor  # (F,3)
    exposure: torch.Tensor  # (F,)
    parallel: torch.Tensor  # (F,) bool: parallel-polarized (specular observed)

    def to(self, device) -> "FrameTable":
        return FrameTable(*(getattr(self, k).to(device) for k in self.__dataclass_fields__))

    @classmethod
    def from_frames(cls, frames, device="cpu") -> "FrameTable":
        """From manifest frames (`polarface.capture.manifest.Frame`); a record's frame id indexes them, so
        for a whole capture pass `manifest.frames` (id = the frame's index in the manifest)."""
        return cls(
            centre=torch.as_tensor(np.stack([f.camera.centre for f in frames]), dtype=torch.float64, device=device),
            light_position=torch.as_tensor(np.stack([f.light_position for f in frames]), dtype=torch.float64,
                                           device=device),
            exposure=torch.as_tensor([f.exposure for f in frames], dtype=torch.float64, device=device),
            parallel=torch.as_tensor([f.polarization == "parallel" for f in frames], dtype=torch.bool, device=device),
        )


@dataclass(frozen=True)
class GBuffer:
    uv: Float[Tensor, "N 2"]
    position: Float[Tensor, "N 3"]
    normal: Float[Tensor, "N 3"]  # interpolated vertex normal, unit
    tangent: Float[Tensor, "N 3"]  # interpolated tangent (not yet orthogonalized)
    tangent_sign: Float[Tensor, "N 1"]
    w_i: Float[Tensor, "N 3"]  # towards the light, unit
    w_o: Float[Tensor, "N 3"]  # towards the camera, unit
    light_dist: Float[Tensor, "N 1"]
    log2_footprint: Float[Tensor, " N"]
    exposure_atten: Float[Tensor, "N 1"]  # exposure * M(p)
    parallel: Bool[Tensor, " N"]
    target: Float[Tensor, "N 3"]  # linear target colour
    pixel: Int[Tensor, " N"]
    frame: Int[Tensor, " N"]

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    def select(self, idx: torch.Tensor) -> "GBuffer":
        return GBuffer(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})

    def slice(self, start: int, stop: int) -> "GBuffer":
        """Records start … stop − 1 (views, no copy)."""
        return GBuffer(**{k: getattr(self, k)[start:stop] for k in self.__dataclass_fields__})

    @staticmethod
    def cat(parts: list["GBuffer"]) -> "GBuffer":
        return GBuffer(**{k: torch.cat([getattr(p, k) for p in parts]) for k in GBuffer.__dataclass_fields__})


GBUFFER_BYTES_PER_RECORD = 4 * 24 + 1 + 8 + 8  # float32 fields + parallel + pixel + frame


def corner_weights(b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """(N,3,1) weights of a triangle's corners at barycentrics b1, b2 ((N,); raycast.py's convention:
    the point is (1 − b1 − b2) v0 + b1 v1 + b2 v2)."""
    return torch.stack([1.0 - b1 - b2, b1, b2], dim=-1)[..., None]


def interpolate(attr: torch.Tensor, faces: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Per-vertex values attr (V,C) at points on `faces` ((N,3) vertex indices) with corner weights w."""
    return (attr[faces] * w).sum(dim=1)


def decode(records: Records, mesh: MeshTensors, frames: FrameTable) -> GBuffer:
    """Records (on the mesh's device) -> G-buffer in the mesh tensors' dtype."""
    dtype = mesh.positions.dtype
    tri = records.tri.long()
    frame = records.frame_ids()
    b1, b2 = records.barycentrics(dtype)
    w = corner_weights(b1, b2)
    f = mesh.faces[tri]  # (N,3)

    def interp(attr):
        return interpolate(attr, f, w)

    pos = interp(mesh.positions)
    normal = unit(interp(mesh.normals))
    tan4 = mesh.tangents[f]
    tangent = (tan4[..., :3] * w).sum(dim=1)
    sign = torch.where(tan4[:, 0, 3:] < 0, -1.0, 1.0).to(dtype)
    to_light = frames.light_position.to(dtype)[frame] - pos
    dist = (to_light * to_light).sum(-1, keepdim=True).sqrt()
    w_i = to_light / dist.clamp_min(1e-20)
    w_o = unit(frames.centre.to(dtype)[frame] - pos)
    exposure_atten = frames.exposure.to(dtype)[frame, None] * records.atten.to(dtype)[:, None]
    return GBuffer(
        uv=interp(mesh.uvs), position=pos, normal=normal, tangent=tangent, tangent_sign=sign,
        w_i=w_i, w_o=w_o, light_dist=dist, log2_footprint=records.log2_footprint.to(dtype),
        exposure_atten=exposure_atten, parallel=frames.parallel[frame], target=records.rgb.to(dtype),
        pixel=records.pixel.long(), frame=frame,
    )
