"""Bilinear splatting: the adjoint of a bilinear texture lookup, accumulating per-record values onto
the four texels around each record's uv (row 0 = v = 1). The fit's per-texel evidence and the
baselines' texture-space averages both use it."""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor


def splat_bilinear(acc: Float[Tensor, "RR C"], values: Float[Tensor, "N C"], uv: Float[Tensor, "N 2"], r: int) -> None:
    """Add each record's values onto its four bilinear taps of `acc` (R*R, C; row * R + column, row 0 =
    v = 1), border-clamped as grid_sample's "border" padding with align_corners=False: the transpose of
    `sampling.sample_bilinear`. index_add_ (index_put_ with accumulate is not deterministic on the CPU)."""
    x = uv[:, 0].to(values.dtype) * r - 0.5
    y = (1.0 - uv[:, 1].to(values.dtype)) * r - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.long(), y0.long()
    for dx, wx in ((0, 1.0 - fx), (1, fx)):
        for dy, wy in ((0, 1.0 - fy), (1, fy)):
            xi = (x0 + dx).clamp(0, r - 1)
            yi = (y0 + dy).clamp(0, r - 1)
            acc.index_add_(0, yi * r + xi, values * wx * wy)


def texel_weights(uv: Float[Tensor, "N 2"], weight: Float[Tensor, "N 1"] | Float[Tensor, " N"], resolution: int) -> Float[Tensor, "R R"]:
    """(R,R) sum over records of W times the record's bilinear tap weights (row 0 = v = 1): how much
    evidence each texel gets at this level."""
    r = resolution
    acc = torch.zeros(r * r, 1, dtype=torch.float32, device=uv.device)
    splat_bilinear(acc, weight.reshape(-1, 1).float(), uv, r)
    return acc.view(r, r)


def nearest_texel(uv: Float[Tensor, "N 2"], resolution: int) -> Tensor:
    """(N,) int64 flat index (row * R + column, row 0 = v = 1) of the texel whose centre is nearest each uv."""
    r = resolution
    x = (uv[:, 0].float() * r).floor().long().clamp(0, r - 1)
    y = ((1.0 - uv[:, 1].float()) * r).floor().long().clamp(0, r - 1)
    return y * r + x
