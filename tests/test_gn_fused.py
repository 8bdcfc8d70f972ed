"""`--solver gn --backend fast`: the fused kernel's Gauss-Newton sums (`fused_kernel.gn_sums`) against the
autograd path of `normal_equations` — per-texel packed H, g and the texture–global coupling C, the globals'
H_gg and g_g, the loss and the mean |residual| — in float64 on random G-buffers: 1e-9 of each block's
largest value (the two sum in different orders); with the diffuse fall-off β fitted (a global of the
diffuse step) and fixed (the specular step after it)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

pytest.importorskip("numba")

from polarface.optim import fused_kernel
from polarface.optim import gauss_newton as gn
from polarface.optim.params import FitVariables
from tests.test_fast_backend import random_gbuffer, random_maps
from tests.test_gauss_newton import _problem


def _sums(backend, cfg, phase, v, chunks, light, res, floor):
    return gn.normal_equations(v, phase, lambda: iter(chunks), light, replace(cfg, backend=backend), res, floor)


def _close(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    tol = 1e-9 * max(float(b.abs().max()), 1e-300)
    assert float((a - b).abs().max()) <= tol, what


@pytest.mark.parametrize("filtering", ["trilinear", "bilinear"])
@pytest.mark.parametrize("step", ["diffuse", "specular", "diffuse-falloff", "specular-falloff"])
@pytest.mark.parametrize("floor", [None, 1e-3])
def test_fused_sums_equal_the_autograd_path(step, filtering, floor, monkeypatch):
    calls = []
    real = fused_kernel.gn_sums
    monkeypatch.setattr(fused_kernel, "gn_sums", lambda *a: calls.append(1) or real(*a))
    cfg, phase, v, gb, light, res = _problem(step, seed=3)
    cfg = replace(cfg, filtering=filtering)
    gen = torch.Generator().manual_seed(7)
    other = random_gbuffer(1500, gen, colocated=True, footprint_range=(-8.0, -1.0))  # reaches the 1x1 level
    if step == "specular":
        other.parallel[:] = True
    chunks = [gb, other]
    ref = _sums("reference", cfg, phase, v, chunks, light, res, floor)
    fast = _sums("fast", cfg, phase, v, chunks, light, res, floor)
    assert len(calls) == 2  # both chunks took the kernel
    layout = gn.Layout(phase.trainable)
    assert ref.tex.shape == fast.tex.shape == (res * res, layout.channels)
    n_sym, P = layout.n_sym, layout.P
    _close(fast.tex[:, :n_sym], ref.tex[:, :n_sym], "H")
    _close(fast.tex[:, n_sym:n_sym + P], ref.tex[:, n_sym:n_sym + P], "g")
    if layout.G:
        _close(fast.tex[:, n_sym + P:], ref.tex[:, n_sym + P:], "C")
        _close(fast.h_gg, ref.h_gg, "H_gg")
        _close(fast.g_g, ref.g_g, "g_g")
    assert abs(fast.loss - ref.loss) <= 1e-12 * ref.loss
    assert abs(fast.mean_abs - ref.mean_abs) <= 1e-12 * ref.mean_abs


def test_a_pyramid_that_does_not_halve_takes_the_autograd_path_per_chunk(monkeypatch):
    """At 12² the pyramid halves exactly down to 3² only: a chunk that reaches level 3 takes the autograd
    path, one that stays above it the kernel; the sums still equal the autograd path's."""
    calls = []
    real = fused_kernel.gn_sums
    monkeypatch.setattr(fused_kernel, "gn_sums", lambda *a: calls.append(1) or real(*a))
    cfg, phase, v16, _, light, _ = _problem("specular", seed=5)
    res = 12
    gen = torch.Generator().manual_seed(11)
    maps = random_maps(res, gen)
    v = FitVariables({**v16.tensors, **maps})
    shallow = random_gbuffer(2000, gen, colocated=False, footprint_range=(-7.0, -2.2))  # level < 2 + 0.6
    deep = random_gbuffer(2000, gen, colocated=False, footprint_range=(-6.0, -0.7))  # reaches level 3
    for g in (shallow, deep):
        g.parallel[:] = True
    ref = _sums("reference", cfg, phase, v, [shallow, deep], light, res, None)
    fast = _sums("fast", cfg, phase, v, [shallow, deep], light, res, None)
    assert len(calls) == 1
    _close(fast.tex, ref.tex, "sums")
    _close(fast.h_gg, ref.h_gg, "H_gg")
    assert abs(fast.loss - ref.loss) <= 1e-12 * ref.loss


@pytest.mark.parametrize("step", ["diffuse", "specular"])
@pytest.mark.parametrize("held", [False, True])
def test_fused_texel_solves_equal_the_batched_ones(step, held):
    """`solve_step(fused=True)` (one texel at a time in numba) against the batched PyTorch solve: the
    maps' and the globals' steps to 1e-9 of their largest value, with λ large and small, with and
    without normals held (`--normal-min-views`), a few texels made indefinite (the extra damping)."""
    cfg, phase, v, gb, light, res = _problem(step, seed=2)
    eq = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, None)
    layout = gn.Layout(phase.trainable)
    cover = (eq.tex[:, layout.diag].sum(1) > 0).reshape(res, res).float()
    seen = torch.nonzero(cover.reshape(-1) > 0, as_tuple=True)[0][:5]
    eq.tex[seen] = 0.0  # five texels whose damped system is not positive definite: the extra damping
    eq.tex[seen[:, None], layout.diag[None]] = -1e-12
    free = None
    if held:
        gen = torch.Generator().manual_seed(1)
        free = torch.rand(res, res, generator=gen) < 0.5
    for lam in (1e-6, 0.3):
        ref = gn.solve_step(eq, layout, lam, cover, 1.5, free)
        fast = gn.solve_step(eq, layout, lam, cover, 1.5, free, fused=True)
        _close(fast[0], ref[0], f"map step, lambda {lam}")
        if layout.G:
            _close(fast[1], ref[1], f"global step, lambda {lam}")
