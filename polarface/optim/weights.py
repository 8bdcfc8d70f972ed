"""The per-pixel loss weight of eq. (6): W = (n.w)(1 - l) for l < 1, else 0, with l the mip level the
pixel would look up at the current texture resolution R (l = max(0, log2(R * footprint)))."""

from __future__ import annotations

import torch

from polarface.textures.sampling import mip_level


def observation_weight(normal: torch.Tensor, w_o: torch.Tensor, log2_footprint: torch.Tensor, resolution: int,
                       mip_selection: bool = True) -> torch.Tensor:
    """(N,1) weights. normal: the mesh's interpolated normal; w_o: unit direction to the camera.
    Without mip selection (the "finest level only" ablation) W = n.w for every record."""
    cos = (normal * w_o).sum(-1, keepdim=True).clamp_min(0.0)
    if not mip_selection:
        return cos
    level = mip_level(log2_footprint, resolution)[:, None]
    return torch.where(level < 1.0, cos * (1.0 - level), torch.zeros_like(cos))


def usable_at_level(log2_footprint: torch.Tensor, resolution: int, mip_selection: bool = True) -> torch.Tensor:
    """(N,) bool: records whose weight can be non-zero at this resolution (l < 1)."""
    if not mip_selection:
        return torch.ones_like(log2_footprint, dtype=torch.bool)
    return mip_level(log2_footprint.float(), resolution) < 1.0
