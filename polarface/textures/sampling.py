"""Texture lookups at record uv's: bilinear at one level, or trilinear through a mip pyramid.

Texture layout: (C, H, W) tensors whose row 0 is the top of the image, i.e. v = 1 (OBJ/Blender
convention); u = 0 is column 0's left edge. Texel centres sit at ((i + 0.5)/W, 1 - (j + 0.5)/H).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from polarface.textures.splat import splat_bilinear


def uv_to_grid(uv: Float[Tensor, "N 2"]) -> Float[Tensor, "1 1 N 2"]:
    """uv (N,2) -> grid_sample coordinates (1,1,N,2): x = 2u - 1, y = 1 - 2v (row 0 is v = 1)."""
    g = torch.stack([uv[:, 0] * 2.0 - 1.0, 1.0 - uv[:, 1] * 2.0], dim=-1)
    return g[None, None]


def sample_bilinear(texture: Float[Tensor, "C H W"], uv: Float[Tensor, "N 2"]) -> Float[Tensor, "N C"]:
    """Bilinear lookup of a (C,H,W) texture at uv (N,2) -> (N,C); edges clamp."""
    out = F.grid_sample(texture[None], uv_to_grid(uv).to(texture.dtype), mode="bilinear",
                        padding_mode="border", align_corners=False)
    return out[0, :, 0].transpose(0, 1)


def mip_pyramid(texture: torch.Tensor, levels: int | None = None) -> list[torch.Tensor]:
    """Box-filtered pyramid [level 0 = texture, level 1 = half size, ...] (differentiable)."""
    pyr = [texture]
    max_levels = int(math.floor(math.log2(max(texture.shape[-2:])))) + 1
    levels = max_levels if levels is None else min(levels, max_levels)
    while len(pyr) < levels:
        t = pyr[-1]
        h, w = max(1, t.shape[-2] // 2), max(1, t.shape[-1] // 2)
        pyr.append(F.adaptive_avg_pool2d(t[None], (h, w))[0])
    return pyr


def mip_level(log2_footprint: Float[Tensor, "*N"], resolution: int) -> Float[Tensor, "*N"]:
    """The mip level l = max(0, log2(R * footprint)) a pixel would look up at texture resolution R."""
    return (log2_footprint + math.log2(resolution)).clamp_min(0.0)


def sample_trilinear(texture: Float[Tensor, "C H W"], uv: Float[Tensor, "N 2"], level: Float[Tensor, " N"]
                     ) -> Float[Tensor, "N C"]:
    """Trilinear lookup: bilinear in the two mip levels around `level` (N,), blended linearly."""
    top = int(torch.ceil(level.max()).item()) + 1 if level.numel() else 1
    pyr = mip_pyramid(texture, top)
    level = level.clamp(0.0, len(pyr) - 1)
    out = torch.zeros(uv.shape[0], texture.shape[0], dtype=texture.dtype, device=texture.device)
    for k, tex in enumerate(pyr):
        wk = (1.0 - (level - k).abs()).clamp_min(0.0)
        idx = torch.nonzero(wk > 0, as_tuple=True)[0]
        if idx.numel() == 0:
            continue
        out = out.index_add(0, idx, wk[idx, None].to(tex.dtype) * sample_bilinear(tex, uv[idx]))
    return out




class LookupAdjoint:
    """The transpose of lookups, summed over calls: `add(values, uv, level)` for every chunk of records,
    then `total()` — texel-major (R*R, C), row k = row * R + column (row 0 = v = 1) holding
    sum_r w_rk values_r, w_rk the weight texel k has in record r's lookup of an (C,R,R) texture:
    `sample_trilinear` at `level`, or `sample_bilinear` when `level` is None. A coarse mip texel is the box
    mean of its 2^l x 2^l finest texels, so its share goes to each of them divided by 4^l (summed per
    level, spread once in `total`). A resolution that does not halve exactly down the pyramid takes the
    adjoint by autograd through the lookup itself. tests/test_gauss_newton.py checks both against autograd."""

    def __init__(self, resolution: int, channels: int, dtype=torch.float32, device=None):
        self.r, self.c, self.dtype, self.device = resolution, channels, dtype, device
        self.levels: list[Tensor] = []

    def _level(self, k: int) -> Tensor:
        while len(self.levels) <= k:
            s = max(1, self.r >> len(self.levels))
            self.levels.append(torch.zeros(s * s, self.c, dtype=self.dtype, device=self.device))
        return self.levels[k]

    def add(self, values: Float[Tensor, "N C"], uv: Float[Tensor, "N 2"], level: Float[Tensor, " N"] | None) -> None:
        r = self.r
        if level is None:
            splat_bilinear(self._level(0), values, uv, r)
            return
        n_levels = int(torch.ceil(level.max()).item()) + 1 if level.numel() else 1
        n_levels = min(n_levels, int(math.floor(math.log2(r))) + 1)
        if r % (1 << (n_levels - 1)):
            self._level(0).add_(_autograd_adjoint(values, uv, r, level.clamp(0.0, n_levels - 1)))
            return
        level = level.clamp(0.0, n_levels - 1)
        for k in range(n_levels):
            wk = (1.0 - (level - k).abs()).clamp_min(0.0)
            idx = torch.nonzero(wk > 0, as_tuple=True)[0]
            if idx.numel():
                splat_bilinear(self._level(k), values[idx] * wk[idx, None].to(values.dtype), uv[idx], r >> k)

    def total(self) -> Float[Tensor, "RR C"]:
        out = self._level(0) if len(self.levels) == 1 else None
        for k in range(len(self.levels) - 1, -1, -1):  # coarse to fine: out = up(out) / 4 + level k
            if out is not None and k < len(self.levels) - 1:
                s = self.r >> (k + 1)
                out = out.view(s, s, self.c).repeat_interleave(2, 0).repeat_interleave(2, 1).reshape(4 * s * s, self.c)
                out = out / 4.0 + self.levels[k]
            elif out is None:
                out = self.levels[k]
        return out


def lookup_adjoint(values: Float[Tensor, "N C"], uv: Float[Tensor, "N 2"], resolution: int,
                   level: Float[Tensor, " N"] | None = None) -> Float[Tensor, "RR C"]:
    """`LookupAdjoint` of one set of records."""
    acc = LookupAdjoint(resolution, values.shape[1], values.dtype, values.device)
    acc.add(values, uv, level)
    return acc.total()

def _autograd_adjoint(values: Tensor, uv: Tensor, r: int, level: Tensor) -> Tensor:
    z = torch.zeros(values.shape[1], r, r, dtype=values.dtype, device=values.device, requires_grad=True)
    with torch.enable_grad():
        (grad,) = torch.autograd.grad(sample_trilinear(z, uv, level), z, grad_outputs=values)
    return grad.reshape(values.shape[1], r * r).T
