r"""The normal map's low-pass penalty (``--normal-lowpass W``; issue 10: "the mesh carries the low
frequencies, the normal map the detail"):

    L_lp(n) = W · ½ · (1/M) Σ_{p covered} |(B * n_xy)_p|²,

n_xy the tangent-space normal map's x and y channels (flat = (0, 0, 1): x = y = 0), B a normalized
Gaussian blur with σ = R · `SIGMA_FRACTION` texels at a level of R² texels (the same physical scale, 1/64
of the UV square, at every level), separable, zero outside the map; M the number of covered texels. The
data term is a mean over records, this one a mean over covered texels, so W does not depend on the
resolution or on the number of records. Tilts of n broader than ~σ are pulled toward the mesh's normal,
finer detail barely feels the penalty.

Adam adds `penalty` to its loss. The Gauss-Newton solver, whose per-texel systems cannot hold the
coupling of B, majorizes it (majorization-minimization): ‖D_m B‖ ≤ 1 (B's kernel is non-negative and sums
to 1, zero padding; D_m the covered texels' mask), so with g = ∇L_lp(n₀) = (W/M) Bᵀ D_m B n₀,

    L_lp(n) ≤ L_lp(n₀) + ⟨g, n − n₀⟩ + (W/M) · ½ |n_xy − n₀_xy|²,

a separable bound that touches L_lp at n₀: `NormalLowpass.add` puts g into each texel's normal x, y
gradient rows and W/M onto their diagonal (the data sums' units: the loss's), and the value into the loss
the step control compares."""

from __future__ import annotations

import math

import torch

SIGMA_FRACTION = 1.0 / 64.0  # σ of the blur, as a fraction of the level's resolution
TRUNCATE = 3.0  # the kernel's radius, in σ


def kernel(resolution: int, dtype: torch.dtype, device=None) -> torch.Tensor:
    """(2r+1,) the normalized 1-D Gaussian of a level of `resolution`² texels (r = ⌈3σ⌉, at least 1)."""
    sigma = resolution * SIGMA_FRACTION
    r = max(1, int(math.ceil(TRUNCATE * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).to(dtype=dtype, device=device)


def band(resolution: int, dtype: torch.dtype, device=None) -> torch.Tensor:
    """(R, R) the 1-D blur as a banded symmetric matrix (zero outside the map)."""
    k = kernel(resolution, dtype, device)
    r = (len(k) - 1) // 2
    i = torch.arange(resolution, device=device)
    d = i[None, :] - i[:, None]
    return torch.where(d.abs() <= r, k[(d + r).clamp(0, 2 * r)], torch.zeros((), dtype=dtype, device=device))


def blur(x: torch.Tensor) -> torch.Tensor:
    """B * x for a (C, R, R) map: the separable Gaussian, zero outside the map (B is symmetric: Bᵀ = B); two
    dense matrix products (BLAS; faster on the CPU than a 1-channel convolution with a kernel of ~R/10 taps:
    ~0.3 s for value and gradient at 1024², 2 cores; O(R³), so ~20 s at 4096²)."""
    b = band(x.shape[-1], x.dtype, x.device)
    return b @ x @ b


def penalty(normal: torch.Tensor, mask: torch.Tensor, weight: float) -> torch.Tensor:
    """L_lp (module docstring) of a (3, R, R) normal map over `mask` ((R, R), covered texels); differentiable."""
    m = mask.to(normal.dtype)
    b = blur(normal[:2])
    return 0.5 * weight * (m * b.square()).sum() / m.sum().clamp_min(1.0)


class NormalLowpass:
    """The Gauss-Newton solver's separable majorizer of L_lp at the current normal map (module docstring)."""

    def __init__(self, weight: float, mask: torch.Tensor):
        self.weight, self.mask = float(weight), mask
        self.curvature = self.weight / max(float(mask.sum()), 1.0)  # W/M: the bound's diagonal

    def value_and_gradient(self, normal: torch.Tensor) -> tuple[float, torch.Tensor]:
        """L_lp at `normal` (3, R, R) and its gradient (3, R, R; the z channel's is 0)."""
        with torch.enable_grad():
            n = normal.detach().clone().requires_grad_(True)
            value = penalty(n, self.mask, self.weight)
            (grad,) = torch.autograd.grad(value, n)
        return float(value.detach()), grad

    def add(self, acc: torch.Tensor, layout, variables) -> float:
        """Add the bound's gradient and curvature to the per-texel sums (R*R, channels; `gauss_newton.Layout`)
        of a pass whose step trains the normal; returns L_lp."""
        value, grad = self.value_and_gradient(variables.tensors["normal"])
        sl = layout.map_slices["normal"]
        for j in (0, 1):
            p = sl.start + j
            acc[:, layout.diag[p]] += self.curvature
            acc[:, layout.n_sym + p] += grad[j].reshape(-1).to(acc.dtype)
        return value
