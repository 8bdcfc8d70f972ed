"""The fused kernels' parallel passes (`fused_kernel`, bands of texture rows, the even bands at once then
the odd ones): no two bands that run at once touch the same element of the levels written in place, and
the loss, gradients and Gauss-Newton sums equal the serial pass's (`PARALLEL` False) to float64 rounding,
bitwise the same from call to call and on one or two numba threads."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

numba = pytest.importorskip("numba")

from polarface.optim import fused_kernel as fk
from polarface.optim import gauss_newton as gn
from polarface.optim.params import FitVariables
from tests.test_fast_backend import DT, loss_and_grads, random_gbuffer, random_maps
from tests.test_gauss_newton import _problem


def _edge_uv(n: int, rng: np.random.Generator) -> np.ndarray:
    """uv with v on and next to the bands' edges (k / BANDS), at 0 and 1, and anywhere."""
    edges = np.arange(fk.BANDS + 1) / fk.BANDS
    v = np.concatenate([np.repeat(edges, 3) + np.tile([-1e-12, 0.0, 1e-12], fk.BANDS + 1), rng.random(n)])
    v = np.clip(v, 0.0, 1.0)
    return np.stack([rng.random(v.shape[0]), v], 1)


def _overlaps(res: int, trilinear: bool) -> tuple[int, int, int]:
    """Elements of a res² pyramid's in-place levels that two bands of one parity both touch; where the
    levels written per band begin, and the pyramid's size."""
    rng = np.random.default_rng(4)
    uv = _edge_uv(6000, rng)
    l2f = rng.uniform(-12.0, 0.0, uv.shape[0])  # every level of the pyramid
    n_lev = int(np.log2(res)) + 1 if trilinear else 1
    hh = np.array([max(1, res >> k) for k in range(n_lev)], np.int64)
    off = np.cumsum([0] + [3 * h * h for h in hh[:-1]]).astype(np.int64)  # three channels
    size = int(off[-1] + 3 * hh[-1] ** 2)
    cs = fk.coarse_start(off, hh, fk.BANDS, size)
    order, starts = fk.record_bands(uv, fk.BANDS)
    idx = np.empty((4, 8), np.int64)
    wts = np.empty((4, 8), np.float64)
    pl = np.empty((4, 8), np.int64)
    owner = {}  # (in-place element, parity) -> band
    bad = 0
    for b in range(fk.BANDS):
        for r in order[starts[b]:starts[b + 1]]:
            fk._taps(uv[r, 0], uv[r, 1], l2f[r], off, hh, hh, trilinear, idx, wts, pl, 0)
            for j in range(8 if trilinear else 4):
                for c in range(3):
                    i = int(idx[0, j] + c * pl[0, j])
                    if i < cs and owner.setdefault((i, b % 2), b) != b:
                        bad += 1
    return bad, cs, size


@pytest.mark.parametrize("trilinear", [True, False])
def test_bands_that_run_at_once_never_touch_one_element(trilinear, monkeypatch):
    bad, cs, size = _overlaps(128, trilinear)
    assert bad == 0 and 0 < cs and (cs < size) == trilinear  # trilinear: levels of both kinds
    monkeypatch.setattr(fk, "_BAND_ROWS", 1)  # at 16², bands a row high: bands of one parity share rows
    bad, cs, _ = _overlaps(16, trilinear)
    assert cs > 0 and bad > 0


def test_record_bands_sorts_by_row_band():
    uv = _edge_uv(500, np.random.default_rng(1))
    order, starts = fk.record_bands(uv, fk.BANDS)
    assert sorted(order.tolist()) == list(range(uv.shape[0])) and starts[-1] == uv.shape[0]
    band = np.clip(np.floor((1.0 - uv[:, 1]) * fk.BANDS), 0, fk.BANDS - 1).astype(int)
    for b in range(fk.BANDS):
        mine = order[starts[b]:starts[b + 1]]
        assert (band[mine] == b).all() and (np.diff(mine) > 0).all()  # each band's records in their order


def _with(monkeypatch, parallel: bool, threads: int, fn):
    monkeypatch.setattr(fk, "PARALLEL", parallel)
    old = numba.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        return fn()
    finally:
        numba.set_num_threads(old)


def _assert_close(a, b, what, rel=1e-12):
    scale = float(b.abs().max())
    assert scale > 0, what
    assert float((a - b).abs().max()) <= rel * scale, what


def _assert_same(a, b, what):
    assert torch.equal(a, b), what


@pytest.mark.parametrize("filtering", ["trilinear", "bilinear"])
def test_parallel_loss_and_gradients_equal_the_serial_pass(filtering, monkeypatch):
    gen = torch.Generator().manual_seed(5)
    res = 128  # levels 128² and 64² written in place by 16 bands, the coarser ones per band
    gb = random_gbuffer(20000, gen, colocated=False, footprint_range=(-13.0, -1.0))
    maps = random_maps(res, gen, 64)
    s = torch.tensor([0.93, 0.96, 1.0], dtype=DT)
    kw = {"lobe_exponents": (12.0, 48.0), "lobes_normalized": True, "f0": 0.04, "use_fresnel": True}

    def run():
        return loss_and_grads("fast", maps, 0.4, s, gb, kw, res, True, filtering)

    serial = _with(monkeypatch, False, 2, run)
    par = _with(monkeypatch, True, 2, run)
    again = _with(monkeypatch, True, 2, run)
    one_thread = _with(monkeypatch, True, 1, run)
    assert abs(float(par[0]) - float(serial[0])) <= 1e-12 * float(serial[0])
    for k, g in serial[1].items():
        _assert_close(par[1][k], g, k)
        _assert_same(again[1][k], par[1][k], k)
        _assert_same(one_thread[1][k], par[1][k], k)
    assert float(again[0]) == float(par[0]) == float(one_thread[0])


@pytest.mark.parametrize("step", ["diffuse", "specular"])
def test_parallel_gn_sums_equal_the_serial_pass(step, monkeypatch):
    cfg, phase, v16, _, light, _ = _problem(step, seed=6)
    res = 128
    gen = torch.Generator().manual_seed(8)
    v = FitVariables({**v16.tensors, **random_maps(res, gen)})
    chunks = [random_gbuffer(12000, gen, colocated=False, footprint_range=(-13.0, -1.0)) for _ in range(2)]
    if step == "specular":
        for g in chunks:
            g.parallel[:] = True
    cfg = replace(cfg, backend="fast", resolution=res)

    def run():
        return gn.normal_equations(v, phase, lambda: iter(chunks), light, cfg, res, None)

    serial = _with(monkeypatch, False, 2, run)
    par = _with(monkeypatch, True, 2, run)
    again = _with(monkeypatch, True, 2, run)
    one_thread = _with(monkeypatch, True, 1, run)
    assert len(serial.tex) == res * res
    for what in ("tex", "h_gg", "g_g"):
        a, b = getattr(par, what), getattr(serial, what)
        if b.numel():
            _assert_close(a, b, what)
        _assert_same(getattr(again, what), a, what)
        _assert_same(getattr(one_thread, what), a, what)
    assert abs(par.loss - serial.loss) <= 1e-12 * serial.loss
    assert again.loss == par.loss == one_thread.loss
