"""Schlick's Fresnel approximation, the paper's eq. (3)."""

from __future__ import annotations

import torch
from torch import Tensor


def schlick(cos_theta: Tensor, f0: float | Tensor = 0.04) -> Tensor:
    r"""Schlick's approximation of the Fresnel reflectance, paper eq. (3).

    .. math::  F(\mathbf n, \omega) = F_0 + (1 - F_0)\,(1 - \mathbf n^\top\omega)^5

    The cosine is ``n·ω`` (*not* ``h·ω``: with co-located light and camera ``h = ω`` and the latter
    would be constant), clamped to ``[0, 1]``; so ``F(1) = F0`` exactly and ``F(0) = 1``.

    Args:
        cos_theta: ``n·ω``, any shape ``(...)``.
        f0: reflectance at normal incidence (skin: 0.04); a float or a tensor broadcastable to
            ``cos_theta``.

    Returns:
        ``F`` with the broadcast shape of ``cos_theta`` and ``f0``.
    """
    c = torch.as_tensor(cos_theta).clamp(0.0, 1.0)
    return f0 + (1.0 - f0) * (1.0 - c) ** 5
