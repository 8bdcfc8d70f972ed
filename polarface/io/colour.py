"""sRGB <-> linear transfer functions (IEC 61966-2-1). Linear colour inside, sRGB only at the edges.

Works on numpy arrays and torch tensors alike (only elementwise ops with `where`).
"""

from __future__ import annotations

import numpy as np


def _where(cond, a, b):
    if isinstance(cond, np.ndarray):
        return np.where(cond, a, b)
    import torch

    return torch.where(cond, a, b)


def srgb_to_linear(x):
    """Decode sRGB-encoded values in [0, 1] to linear: x/12.92 below 0.04045, ((x+0.055)/1.055)^2.4 above."""
    lo = x / 12.92
    hi = ((x.clip(0.04045, None) + 0.055) / 1.055) ** 2.4
    return _where(x <= 0.04045, lo, hi)


def linear_to_srgb(x):
    """Encode linear values to sRGB (the inverse of `srgb_to_linear`); negative input maps to 0."""
    x = x.clip(0.0, None)
    lo = x * 12.92
    hi = 1.055 * x.clip(0.0031308, None) ** (1.0 / 2.4) - 0.055
    return _where(x <= 0.0031308, lo, hi)
