"""`normal_lowpass` (polarface.optim.lowpass): the penalty on the normal map's blurred x, y against a dense
BᵀB in float64, its separable majorizer (≥ the penalty, equal at the point it is taken), the Gauss-Newton
sums with it (both backends), and whole runs: W = 0 changes nothing, a large W flattens the blurred map."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from polarface.optim import gauss_newton as gn
from polarface.optim import lowpass
from tests.test_gauss_newton import _problem

DT = torch.float64


def _dense_blur(res: int) -> torch.Tensor:
    """(R², R²) B as a matrix, row-major texels (y, x), zero outside the map."""
    k = lowpass.kernel(res, DT)
    r = (len(k) - 1) // 2
    b1 = torch.zeros(res, res, dtype=DT)
    for i in range(res):
        for j in range(max(0, i - r), min(res, i + r + 1)):
            b1[i, j] = k[j - i + r]
    return torch.kron(b1, b1)


def _random_map(res: int, gen: torch.Generator) -> torch.Tensor:
    n = torch.randn(3, res, res, generator=gen, dtype=DT) * 0.3
    n[2] += 1.0
    return n / n.norm(dim=0, keepdim=True)


@pytest.mark.parametrize("res", [8, 40])
def test_penalty_and_gradient_equal_the_dense_form(res):
    """W/(2M) Σ_p m_p (B n)_p² and its gradient (W/M) BᵀD_m B n over the x, y channels, 1e-9 relative;
    ‖D_m B‖₂ ≤ 1 (what the majorizer needs)."""
    gen = torch.Generator().manual_seed(res)
    n = _random_map(res, gen)
    mask = torch.rand(res, res, generator=gen) < 0.6
    w = 2.5
    B = _dense_blur(res)
    m = mask.reshape(-1).to(DT)
    M = float(m.sum())
    xy = n[:2].reshape(2, -1)
    bn = xy @ B.T
    want = 0.5 * w / M * float((m * bn.square()).sum())
    want_grad = (w / M) * ((m * bn) @ B)  # Bᵀ D_m B n, per channel
    lp = lowpass.NormalLowpass(w, mask)
    value, grad = lp.value_and_gradient(n)
    assert abs(value - want) <= 1e-9 * want
    assert float((grad[:2].reshape(2, -1) - want_grad).abs().max()) <= 1e-9 * float(want_grad.abs().max())
    assert float(grad[2].abs().max()) == 0.0
    assert float(torch.linalg.matrix_norm(m[:, None] * B, ord=2)) <= 1.0 + 1e-12


def test_majorizer_bounds_the_penalty_and_touches_it():
    """L(n₀) + ⟨g, n − n₀⟩ + (W/M)/2 |n_xy − n₀_xy|² ≥ L(n) for random n (steps small and large), = at n₀."""
    res = 32
    gen = torch.Generator().manual_seed(3)
    mask = torch.rand(res, res, generator=gen) < 0.7
    lp = lowpass.NormalLowpass(4.0, mask)
    n0 = _random_map(res, gen)
    v0, g = lp.value_and_gradient(n0)
    for scale in (1e-3, 0.1, 1.0):
        for _ in range(5):
            n = n0 + scale * torch.randn(3, res, res, generator=gen, dtype=DT)
            v, _ = lp.value_and_gradient(n)
            d = n - n0
            bound = v0 + float((g * d).sum()) + 0.5 * lp.curvature * float(d[:2].square().sum())
            assert bound >= v - 1e-12 * max(v, 1e-12), (scale, bound, v)


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_gn_sums_with_the_penalty_are_the_sums_without_plus_its_terms(backend):
    """`NormalLowpass.add` on a pass's per-texel sums: the normal's x, y diagonal + W/M and gradient rows +
    ∇L (dense form, 1e-9), every other channel bitwise unchanged; the loss + L."""
    if backend == "fast":
        pytest.importorskip("numba")
    cfg, phase, v, gb, light, res = _problem("diffuse", seed=5)
    cfg = replace(cfg, backend=backend)
    layout = gn.Layout(phase.trainable)
    eq = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, irls_floor=None)
    before, loss = eq.tex.clone(), eq.loss
    mask = torch.zeros(res, res, dtype=torch.bool)
    mask[2:14, 1:12] = True
    lp = lowpass.NormalLowpass(0.7, mask)
    value = lp.add(eq.tex, layout, v)
    n = v.tensors["normal"]
    B = _dense_blur(res)
    m = mask.reshape(-1).to(DT)
    bn = n[:2].reshape(2, -1) @ B.T
    M = float(m.sum())
    assert abs(value - 0.5 * 0.7 / M * float((m * bn.square()).sum())) <= 1e-9 * value
    grad = (0.7 / M) * ((m * bn) @ B)
    sl = layout.map_slices["normal"]
    changed = torch.zeros(layout.channels, dtype=torch.bool)
    for j in (0, 1):
        p = sl.start + j
        d = int(layout.diag[p])
        q = layout.n_sym + p
        changed[d] = changed[q] = True
        assert float((eq.tex[:, d] - before[:, d] - 0.7 / M).abs().max()) <= 1e-12 * float(before[:, d].abs().max())
        assert float((eq.tex[:, q] - before[:, q] - grad[j]).abs().max()) <= 1e-9 * float(grad.abs().max())
    assert torch.equal(eq.tex[:, ~changed], before[:, ~changed])
    assert eq.loss == loss  # add returns the value; fit_level_gn adds it to the pass's loss


def _blurred_xy(run) -> float:
    """RMS over the map of the written normal map's blurred x, y."""
    from polarface.rundir import read_run_dir

    n = torch.from_numpy(np.ascontiguousarray(read_run_dir(run).textures["normal"])).double().permute(2, 0, 1)
    return float(lowpass.blur(n[:2]).square().mean().sqrt())


@pytest.mark.slow
@pytest.mark.parametrize("solver,backend", [("gn", "fast"), ("adam", "reference")])
def test_runs_with_the_penalty(synthetic_tiny_capture, tmp_path, solver, backend):
    """A tiny run: with W = 0 the maps are bitwise those of the default configuration; with W = 1000 the
    written normal map's blurred x, y are < 0.3 of the unpenalized run's."""
    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct
    from polarface.rundir import read_run_dir

    if backend == "fast":
        pytest.importorskip("numba")
    base = dict(resolution=64, levels=(16, 32, 64), solver=solver, backend=backend, gn_iterations=4,
                max_iterations=20, min_iterations=20, uncertainty="off")
    runs = {}
    for name, extra in (("default", {}), ("zero", {"normal_lowpass": 0.0}), ("big", {"normal_lowpass": 1000.0})):
        runs[name] = tmp_path / name
        reconstruct(synthetic_tiny_capture, runs[name], make_config("smoke", **base, **extra), progress=False,
                    report=False)
    a, b = read_run_dir(runs["default"]).textures, read_run_dir(runs["zero"]).textures
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    free, big = _blurred_xy(runs["default"]), _blurred_xy(runs["big"])
    assert big < 0.3 * free, (big, free)
