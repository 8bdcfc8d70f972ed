r"""The one place where the BRDF ``f = f_s + f_d + f_a`` is composed (docs/method.md, section BRDF).

Fitting, rendering, evaluation and export all call :func:`evaluate_brdf`; the formulas themselves
live in :mod:`~polarface.shading.fresnel`, :mod:`~polarface.shading.specular` and
:mod:`~polarface.shading.diffuse`. General form (docs/method.md, "Away from co-location"), with ``ω_i``
towards the light, ``ω_o`` towards the camera and ``h = normalize(ω_i + ω_o)``:

.. math::
    f_d = \tfrac{28 k_d}{23\pi}(1 - F_0)\,a(\mathbf n\cdot\omega_i)\,a(\mathbf n\cdot\omega_o)
          \quad\text{(eq. (4))},\qquad a(c) = 1 - (1 - c/2)^5

(with a diffuse Lambert blend β ≠ 0, ``f_d = (1 − β)·eq. (4) + β k_d/π``: the diffuse angular fall-off
as a global fitted from the data, ``reconstruct --fit-diffuse-falloff``; β = 0 is the paper's model)

    f_a = k_a\,(1 - (1 - F_0)\,a(\mathbf n\cdot\omega_i)\,a(\mathbf n\cdot\omega_o)) \quad\text{(eq. (5))}

    f_s = k_s\,D(\mathbf n\cdot\mathbf h)\,G\,F / (4(\mathbf n\cdot\omega_i)(\mathbf n\cdot\omega_o)),
          \quad F = F_0 + (1 - F_0)(1 - \mathbf n\cdot\omega_i)^5 \quad\text{(eqs. (2), (3))}

all 0 where ``n·ω_i ≤ 0`` or ``n·ω_o ≤ 0``. With ``ω_i = ω_o`` these are exactly the paper's
co-located equations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from polarface.shading.diffuse import (
    ambient,
    ashikhmin_shirley_diffuse,
    lambertian_diffuse,
)
from polarface.shading.specular import specular
from polarface.vectors import unit


@dataclass(frozen=True)
class Material:
    """Global material values, as in ``material.json`` (``polarface-material/1``).

    Attributes:
        roughness_blend: α in ``D = α D_12 + (1 − α) D_48``; a tensor while it is optimized.
        lobe_exponents: the two Blinn-Phong exponents ``(12, 48)``.
        lobes_normalized: use ``(p + 2)/(2π)``-normalized lobes (the excerpt does not say; default on).
        f0: skin reflectance at normal incidence (0.04).
        use_fresnel: ``False`` is the paper's "no Fresnel" ablation (Fig. 8): every Fresnel factor
            is dropped — diffuse becomes Lambertian ``k_d/π``, ambient the constant ``k_a``,
            specular uses the constant ``F = F0``.
        diffuse_lambert_blend: β in ``f_d = (1 − β) f_AS + β k_d/π`` (0: eq. (4), the paper's; 1:
            Lambertian); a tensor while it is optimized (``--fit-diffuse-falloff``).
    """

    roughness_blend: float | Tensor = 0.5
    lobe_exponents: tuple[float, float] = (12.0, 48.0)
    lobes_normalized: bool = True
    f0: float = 0.04
    use_fresnel: bool = True
    diffuse_lambert_blend: float | Tensor = 0.0

    def __post_init__(self) -> None:
        exps = tuple(float(p) for p in self.lobe_exponents)
        if len(exps) != 2 or any(p <= 0 for p in exps):
            raise ValueError(f"lobe_exponents must be two positive numbers, got {self.lobe_exponents!r}")
        object.__setattr__(self, "lobe_exponents", exps)
        if not 0.0 <= float(self.f0) < 1.0:
            raise ValueError(f"f0 must lie in [0, 1), got {self.f0!r}")
        if not isinstance(self.roughness_blend, Tensor) and not 0.0 <= self.roughness_blend <= 1.0:
            raise ValueError(f"roughness_blend must lie in [0, 1], got {self.roughness_blend!r}")
        b = self.diffuse_lambert_blend
        if not isinstance(b, Tensor) and not 0.0 <= b <= 1.0:
            raise ValueError(f"diffuse_lambert_blend must lie in [0, 1], got {b!r}")

    @property
    def blends_lambert(self) -> bool:
        """True where β enters the diffuse term: a tensor (trained or fitted), or a number other than 0.
        β = 0 as a number is eq. (4) exactly, with no extra operations."""
        b = self.diffuse_lambert_blend
        return isinstance(b, Tensor) or b != 0.0


@dataclass(frozen=True)
class ShadingCosines:
    """The cosines every term needs, each ``(...,1)``: ``n·ω_i``, ``n·ω_o``, ``n·h``, ``ω_o·h``."""

    n_dot_i: Tensor
    n_dot_o: Tensor
    n_dot_h: Tensor
    o_dot_h: Tensor


@dataclass(frozen=True)
class BRDFTerms:
    """The three BRDF terms of one evaluation.

    Attributes:
        diffuse: ``f_d``, ``(...,3)``.
        ambient: ``f_a``, ``(...,3)``.
        specular: ``f_s``, ``(...,1)`` (``k_s`` is a scalar gain).
    """

    diffuse: Tensor
    ambient: Tensor
    specular: Tensor

    def total(self, include_specular: bool = True) -> Tensor:
        """``f_d + f_a (+ f_s)``, ``(...,3)``; cross-polarized frames see ``include_specular=False``."""
        f = self.diffuse + self.ambient
        return f + self.specular if include_specular else f

    def observed(self, parallel: Tensor, diffuse_scale_parallel: Tensor) -> "BRDFTerms":
        """The terms a polarized frame observes: cross-polarized ``f_d + f_a`` (no specular);
        parallel-polarized ``s·f_d + f_a + f_s`` with ``s`` the per-channel diffuse scale of the
        parallel filter setting. ``parallel``: ``(...,)`` bool; ``diffuse_scale_parallel``: ``(3,)``."""
        par = parallel[..., None]
        s = diffuse_scale_parallel.to(self.diffuse.dtype)
        return BRDFTerms(diffuse=torch.where(par, self.diffuse * s, self.diffuse), ambient=self.ambient,
                         specular=torch.where(par, self.specular, torch.zeros_like(self.specular)))


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(dim=-1, keepdim=True)


def shade_cosines(n: Tensor, w_i: Tensor, w_o: Tensor) -> ShadingCosines:
    """``n·ω_i``, ``n·ω_o``, ``n·h``, ``ω_o·h`` with ``h = normalize(ω_i + ω_o)``.

    Args:
        n, w_i, w_o: ``(...,3)`` unit vectors (shading normal, towards the light, towards the
            camera); they broadcast. Co-located (``w_i = w_o``): ``h = ω``, ``ω_o·h = 1``.
    """
    h = unit(w_i + w_o)
    return ShadingCosines(
        n_dot_i=_dot(n, w_i), n_dot_o=_dot(n, w_o), n_dot_h=_dot(n, h), o_dot_h=_dot(w_o, h)
    )


def _zeros(like: Tensor, channels: int) -> Tensor:
    return torch.zeros(like.shape[:-1] + (channels,), dtype=like.dtype, device=like.device)


def evaluate_brdf(
    k_d: Tensor | None,
    k_s: Tensor | None,
    k_a: Tensor | None,
    n: Tensor,
    w_i: Tensor,
    w_o: Tensor,
    material: Material | None = None,
) -> BRDFTerms:
    """Evaluate ``f_d``, ``f_a`` and ``f_s`` (paper eqs. (2)–(5), general form; see module docstring).

    Args:
        k_d: diffuse albedo ``(...,3)``; ``None`` gives a zero diffuse term.
        k_s: specular gain ``(...,1)`` or ``(...)``; ``None`` gives a zero specular term (e.g.
            cross-polarized rendering, phase 1).
        k_a: ambient map ``(...,3)``; ``None`` gives a zero ambient term.
        n, w_i, w_o: ``(...,3)`` unit vectors: shading normal, towards the light, towards the camera.
        material: the global values (default :class:`Material()`); ``use_fresnel=False`` is the
            "no Fresnel" ablation — Lambertian ``k_d/π`` diffuse, constant ``k_a`` ambient,
            ``F = F0`` specular; ``diffuse_lambert_blend`` β blends eq. (4) toward Lambert (a scalar, or
            ``(...,1)`` per point).

    Returns:
        :class:`BRDFTerms`, every term 0 where ``n·ω_i ≤ 0`` or ``n·ω_o ≤ 0`` (finite gradients).
    """
    m = Material() if material is None else material
    cos = shade_cosines(n, w_i, w_o)
    ci, co = cos.n_dot_i, cos.n_dot_o
    ref = ci * co  # (...,1), the broadcast point shape

    if k_d is None:
        f_d = _zeros(ref, 3)
    elif m.use_fresnel:
        f_d = ashikhmin_shirley_diffuse(k_d, ci, co, m.f0)
        if m.blends_lambert:
            b = m.diffuse_lambert_blend
            f_d = (1.0 - b) * f_d + b * lambertian_diffuse(k_d, ci, co)
    else:
        f_d = lambertian_diffuse(k_d, ci, co)

    f_a = _zeros(ref, 3) if k_a is None else ambient(k_a, ci, co, m.f0, use_fresnel=m.use_fresnel)

    if k_s is None:
        f_s = _zeros(ref, 1)
    else:
        if isinstance(k_s, Tensor) and k_s.ndim == n.ndim - 1:
            k_s = k_s.unsqueeze(-1)
        f_s = specular(
            k_s,
            ci,
            co,
            cos.n_dot_h,
            cos.o_dot_h,
            m.roughness_blend,
            m.lobe_exponents,
            m.lobes_normalized,
            m.f0,
            use_fresnel=m.use_fresnel,
        )
    return BRDFTerms(diffuse=f_d, ambient=f_a, specular=f_s)
