r"""Worlds that are not the paper's model: shaders for the mismatch scenes (issue 10, finding 2).

polarface fits eqs. (1)–(5): an Ashikhmin–Shirley diffuse, a Fresnel-modulated ambient and a two-lobe
Blinn–Phong specular. Real skin is none of these. A *world* renders the same ground-truth maps through
other reflectance laws, so that the benchmark sees what the fit does when its model is wrong:

- ``lambert-ggx``: Lambertian diffuse ``k_d / π``, a constant ambient ``k_a``, and a GGX / Smith
  specular lobe ``k_s D_GGX(n·h) G_Smith F(h·ω_i) / (4 (n·ω_i)(n·ω_o))`` (GGX α = ``GGX_ALPHA``,
  exact dielectric Fresnel with η = ``ETA``).
- ``skin-ggx``: a Fresnel-transmission diffuse
  ``k_d / (π N) (1 − F(n·ω_i))(1 − F(n·ω_o))`` (N makes the directional albedo at normal incidence
  ``k_d``), the same ambient and GGX lobe.

Geometry, the flash (exposure · M(p) · (n·ω_i)₊ / d²), shadows and the polarizers (cross: diffuse +
ambient; parallel: s · diffuse + ambient + specular) are the capture's, as for every scene. With a
`bounce` (`benchmarks.bounce.OneBounce`), one bounce of diffuse interreflection is added, Monte Carlo
ray traced against the mesh (depolarized: through either filter as the diffuse term). Not modelled:
further bounces and subsurface transport (Mitsuba 3, see shared/design/dependencies.md, was not wired in).
The ground-truth maps keep their meaning: ``k_d`` is
the diffuse albedo at normal incidence, ``k_s`` the specular gain (scale of the lobe), ``k_a`` the ambient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from polarface.render.renderer import RenderOutput, sample_textures
from polarface.shading.brdf import BRDFTerms
from polarface.shading.light import point_light_irradiance
from polarface.shading.normal_map import apply_normal_map
from polarface.vectors import unit

ETA = 1.4  # skin's refractive index (F0 = 0.028)
GGX_ALPHA = 0.3  # between the paper's Blinn-Phong exponents 12 and 48 (GGX α ≈ sqrt(2 / (p + 2)): 0.38, 0.20)
WORLDS = ("lambert-ggx", "skin-ggx")


def fresnel_dielectric(cos: torch.Tensor, eta: float = ETA) -> torch.Tensor:
    """Unpolarized Fresnel reflectance of a dielectric of index `eta` (light from outside), cos in [0, 1]."""
    c = cos.clamp(0.0, 1.0)
    g = torch.sqrt(eta * eta - 1.0 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def _transmission_norm(eta: float = ETA, n: int = 4096) -> float:
    """N = (1 − F(1)) · 2∫₀¹ (1 − F(μ)) μ dμ: the directional albedo at normal incidence of (1−F)(1−F)/π."""
    mu = (np.arange(n) + 0.5) / n
    t = 1.0 - fresnel_dielectric(torch.as_tensor(mu, dtype=torch.float64), eta).numpy()
    f1 = float(fresnel_dielectric(torch.ones((), dtype=torch.float64), eta))
    return (1.0 - f1) * float(2.0 * np.mean(t * mu))


TRANSMISSION_NORM = _transmission_norm()


def ggx_specular(n_dot_h, n_dot_i, n_dot_o, h_dot_i, alpha: float = GGX_ALPHA, eta: float = ETA):
    """GGX / Smith (uncorrelated) microfacet BRDF with dielectric Fresnel, without the gain; 0 off the hemisphere."""
    a2 = alpha * alpha
    nh = n_dot_h.clamp(0.0, 1.0)
    d = a2 / (math.pi * (nh * nh * (a2 - 1.0) + 1.0).square())

    def g1(c):
        c = c.clamp(1e-6, 1.0)
        return 2.0 * c / (c + torch.sqrt(a2 + (1.0 - a2) * c * c))
    ci, co = n_dot_i.clamp(1e-6, 1.0), n_dot_o.clamp(1e-6, 1.0)
    return d * g1(ci) * g1(co) * fresnel_dielectric(h_dot_i, eta) / (4.0 * ci * co)


@dataclass(frozen=True)
class World:
    name: str
    bounce: object | None = field(default=None, compare=False)  # a benchmarks.bounce.OneBounce, or None

    def __post_init__(self) -> None:
        if self.name not in WORLDS:
            raise ValueError(f"unknown world {self.name!r}; choose one of {', '.join(WORLDS)}")

    def diffuse(self, k_d, n_dot_i, n_dot_o):
        if self.name == "lambert-ggx":
            return k_d / math.pi
        t = (1.0 - fresnel_dielectric(n_dot_i)) * (1.0 - fresnel_dielectric(n_dot_o))
        return k_d * t / (math.pi * TRANSMISSION_NORM)

    def render(self, textures, gb, material, lighting, *, filtering: str = "trilinear", visibility=None) -> RenderOutput:
        """`polarface.render.renderer.render`'s signature (`material` unused): the world's linear values."""
        tex = sample_textures(textures, gb, filtering)
        n = apply_normal_map(tex["normal"], gb.normal, gb.tangent, gb.tangent_sign)
        ci = (n * gb.w_i).sum(-1, keepdim=True)
        co = (n * gb.w_o).sum(-1, keepdim=True)
        valid = ((ci > 0) & (co > 0)).to(ci.dtype)
        h = unit(gb.w_i + gb.w_o)
        fd = self.diffuse(tex["diffuse_albedo"], ci, co) * valid
        fa = tex["ambient"] * valid
        fs = tex["specular_gain"] * ggx_specular((n * h).sum(-1, keepdim=True), ci, co,
                                                  (h * gb.w_i).sum(-1, keepdim=True)) * valid
        terms = BRDFTerms(fd, fa, fs).observed(gb.parallel, lighting.diffuse_scale_parallel)  # the polarizers
        irradiance = point_light_irradiance(gb.exposure_atten, ci, gb.light_dist)
        if visibility is not None:
            irradiance = irradiance * visibility.to(irradiance.dtype)[:, None]
        value = lighting.light_rgb.to(fd.dtype) * irradiance * terms.total()
        if self.bounce is not None:
            ind = self.bounce.radiance(textures.diffuse_albedo, tex["diffuse_albedo"], gb.position, gb.normal, n,
                                       gb.w_o, gb.position + gb.w_i * gb.light_dist, gb.exposure_atten,
                                       self.diffuse).to(value)
            s_par = lighting.diffuse_scale_parallel.to(value).reshape(1, -1)
            ind = torch.where(gb.parallel.reshape(-1, 1), ind * s_par, ind)  # depolarized, as the diffuse term
            value = value + lighting.light_rgb.to(value) * ind
        return RenderOutput(value, terms.diffuse, terms.ambient, terms.specular, irradiance, n)
