"""benchmarks/bounce.py, one bounce of diffuse interreflection for the mismatch worlds, against closed
forms: inside a Lambertian sphere lit from its centre every point receives k_d times the radiance that
leaves the wall (the estimator has no variance there, so the tessellation is the only error); a plane
receives nothing; the estimate is linear in the albedo at the bounce and bounded by energy."""

from __future__ import annotations

import math

import numpy as np
import torch

from benchmarks.bounce import OneBounce, _basis
from polarface.geometry.mesh import build_mesh
from tests.test_raycast import _plane, _sphere

DT = torch.float64


def _lambert(k, ci, co):
    return k / math.pi * ((ci > 0) & (co > 0)).to(k.dtype)


def _inside_sphere(r: float = 0.5, n_lon: int = 192, n_lat: int = 96):
    raw = _sphere(r, n_lon, n_lat)
    raw = type(raw)(raw.positions, raw.faces[:, ::-1].copy(), raw.corner_uvs[:, ::-1].copy(), None, "<inside>")
    return build_mesh(raw)


def test_basis_is_orthonormal():
    n = torch.nn.functional.normalize(torch.randn(1000, 3, dtype=DT), dim=-1)
    n[0] = torch.tensor([0.0, 0.0, -1.0], dtype=DT)
    t1, t2 = _basis(n)
    for a, b in ((t1, t2), (t1, n), (t2, n)):
        assert float((a * b).sum(-1).abs().max()) < 1e-12
    for a in (t1, t2):
        assert float((a.norm(dim=-1) - 1).abs().max()) < 1e-12


def test_inside_a_lambertian_sphere_lit_from_its_centre():
    """L_ind = k_d · L_1 with L_1 = (k_d/π) e / r² everywhere inside (1 %: the tessellated sphere)."""
    r, k, e = 0.5, 0.6, 2.0
    mesh = _inside_sphere(r)
    bounce = OneBounce(mesh, samples=8)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(200, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    pts = pts[np.abs(pts[:, 1]) < 0.9]  # away from the poles' slivers
    x = torch.as_tensor(pts * r * 0.999, dtype=DT)
    n = -torch.as_tensor(pts, dtype=DT)
    w_o = n.clone()
    albedo = torch.full((3, 8, 8), k, dtype=DT)
    out = bounce.radiance(albedo, torch.full((len(x), 3), k, dtype=DT), x, n, n, w_o, torch.zeros(len(x), 3, dtype=DT),
                          torch.full((len(x), 1), e, dtype=DT), _lambert)
    want = k * (k / math.pi) * e / r**2
    assert float((out / want - 1).abs().max()) < 0.01, float((out / want - 1).abs().max())


def test_a_plane_receives_nothing_and_the_estimate_is_linear_in_the_albedo():
    mesh = build_mesh(_plane(1.0))
    bounce = OneBounce(mesh, samples=4)
    x = torch.tensor([[0.1, 0.2, 0.0], [-0.2, 0.0, 0.0]], dtype=DT)
    n = torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=DT)
    light = torch.tensor([[0.0, 0.0, 0.5]] * 2, dtype=DT)
    out = bounce.radiance(torch.full((3, 4, 4), 0.5, dtype=DT), torch.full((2, 3), 0.5, dtype=DT), x, n, n, n, light,
                          torch.ones(2, 1, dtype=DT), _lambert)
    assert float(out.abs().max()) == 0.0
    sphere = _inside_sphere(0.5, 96, 48)
    gen = torch.Generator().manual_seed(0)
    pts = torch.nn.functional.normalize(torch.randn(100, 3, generator=gen, dtype=DT), dim=-1)
    x, n = pts * 0.4995, -pts
    light = torch.tensor([[0.1, 0.05, 0.0]], dtype=DT).expand(100, 3)
    outs = []
    for k_y in (0.3, 0.6):
        b = OneBounce(sphere, samples=16, seed=3)  # the same directions for both
        outs.append(b.radiance(torch.full((3, 8, 8), k_y, dtype=DT), torch.full((100, 3), 0.5, dtype=DT), x, n, n,
                               n, light, torch.ones(100, 1, dtype=DT), _lambert))
    assert torch.allclose(outs[1], 2 * outs[0], rtol=1e-12, atol=0)
    assert float(outs[0].min()) > 0
