"""Small vector helpers shared by geometry and shading (torch)."""

from __future__ import annotations

import torch


def unit(v: torch.Tensor, eps: float = 1e-30) -> torch.Tensor:
    """v / |v| along the last axis (rsqrt of the squared length: several times faster on the CPU than
    torch.nn.functional.normalize for (N,3) tensors)."""
    return v * torch.rsqrt((v * v).sum(-1, keepdim=True).clamp_min(eps))
