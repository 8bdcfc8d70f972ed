"""benchmarks/world.py, the mismatch scenes' shaders: the physics they claim (Fresnel limits, the
transmission diffuse's normalization, a reciprocal GGX lobe that loses energy, never creates it), and,
where a world coincides with a model ablation, the same values as the project's renderer."""

from __future__ import annotations

import math

import pytest
import torch

from benchmarks.world import ETA, GGX_ALPHA, World, fresnel_dielectric, ggx_specular
from polarface.render.renderer import Lighting, render
from polarface.shading.brdf import Material
from polarface.textures.texture_set import TextureSet
from tests.test_fast_backend import random_gbuffer, random_maps

DT = torch.float64


def _hemisphere(n: int = 400):
    """Midpoint quadrature over the hemisphere around +z: directions (M,3) and solid-angle weights (M,)."""
    mu = (torch.arange(n, dtype=DT) + 0.5) / n  # cos θ, uniform: dω = dμ dφ
    phi = (torch.arange(2 * n, dtype=DT) + 0.5) / (2 * n) * 2 * math.pi
    m, p = torch.meshgrid(mu, phi, indexing="ij")
    s = torch.sqrt(1 - m * m)
    d = torch.stack([s * torch.cos(p), s * torch.sin(p), m], -1).reshape(-1, 3)
    return d, torch.full((d.shape[0],), (1.0 / n) * (2 * math.pi / (2 * n)), dtype=DT)


def test_fresnel_limits():
    f = fresnel_dielectric(torch.tensor([1.0, 0.0, 0.5], dtype=DT))
    assert f[0].item() == pytest.approx(((ETA - 1) / (ETA + 1)) ** 2, rel=1e-12)
    assert f[1].item() == pytest.approx(1.0, abs=1e-12)
    assert f[0] < f[2] < f[1]


def test_transmission_diffuse_has_albedo_kd_at_normal_incidence():
    d, w = _hemisphere()
    one = torch.ones(len(d), 1, dtype=DT)
    cos = d[:, 2:3]
    f = World("skin-ggx").diffuse(torch.full((len(d), 3), 0.6, dtype=DT), cos, one)
    albedo = (f * cos * w[:, None]).sum(0)
    assert torch.allclose(albedo, torch.full((3,), 0.6, dtype=DT), rtol=1e-4)  # quadrature error < 1e-4
    lam = World("lambert-ggx").diffuse(torch.full((len(d), 3), 0.6, dtype=DT), cos, one)
    assert torch.allclose((lam * cos * w[:, None]).sum(0), torch.full((3,), 0.6, dtype=DT), rtol=1e-4)


def test_ggx_is_reciprocal_and_loses_energy():
    d, w = _hemisphere()
    n = torch.tensor([0.0, 0.0, 1.0], dtype=DT)
    for theta_o in (0.0, 0.6, 1.2):
        wo = torch.tensor([math.sin(theta_o), 0.0, math.cos(theta_o)], dtype=DT).expand_as(d)
        h = d + wo
        h = h / h.norm(dim=-1, keepdim=True)
        f_io = ggx_specular((h @ n)[:, None], (d @ n)[:, None], (wo @ n)[:, None], (h * d).sum(-1, keepdim=True))[:, 0]
        f_oi = ggx_specular((h @ n)[:, None], (wo @ n)[:, None], (d @ n)[:, None], (h * wo).sum(-1, keepdim=True))[:, 0]
        assert torch.allclose(f_io, f_oi, rtol=1e-12)
        albedo = float((f_io * d[:, 2] * w).sum())
        # Smith GGX with Fresnel: well under 1 (F ~ 0.03 near normal incidence), above 0
        assert 0.005 < albedo < 1.0, (theta_o, albedo)
    # the lobe's peak: at normal view and light, D(1) G(1) F(1) / 4 with D(1) = 1/(π α²), G(1) = 1
    one = torch.ones(1, 1, dtype=DT)
    f0 = ((ETA - 1) / (ETA + 1)) ** 2
    assert ggx_specular(one, one, one, one).item() == pytest.approx(f0 / (4 * math.pi * GGX_ALPHA**2), rel=1e-5)


def test_lambert_world_equals_the_no_fresnel_model_on_cross_frames():
    """Cross-polarized (no specular): Lambert diffuse + constant ambient is the model's "no Fresnel"
    ablation, so the two shaders must agree to float64 precision — the geometry, normal map, flash and
    polarizer code paths of the world are the renderer's."""
    gen = torch.Generator().manual_seed(3)
    gb = random_gbuffer(3000, gen, colocated=False)
    gb = type(gb)(**{**gb.__dict__, "parallel": torch.zeros_like(gb.parallel)})
    tex = TextureSet(**random_maps(16, gen))
    light = Lighting(torch.tensor([3.0, 2.5, 2.0], dtype=DT), torch.tensor([0.9, 0.8, 0.85], dtype=DT))
    ref = render(tex, gb, Material(0.4, use_fresnel=False), light).value
    got = World("lambert-ggx").render(tex, gb, Material(0.4), light).value
    assert torch.allclose(got, ref, rtol=1e-12, atol=1e-15)
    skin = World("skin-ggx").render(tex, gb, Material(0.4), light).value
    assert not torch.allclose(skin, ref, rtol=1e-3)  # a different diffuse fall-off


def test_unknown_world_is_refused():
    with pytest.raises(ValueError, match="unknown world"):
        World("phong")
