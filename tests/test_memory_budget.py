"""`--memory-budget` and its levers (docs/reconstruction.md, "Memory budget"): each lever leaves the fit
as it is (chunked batches: up to rounding, float64 here), the plan sets them in order until its estimate
fits, and a run under a budget writes the same maps, records the budget and says when its peak went past."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from polarface.config import make_config
from polarface.geometry.capture_geometry import load_capture
from polarface.geometry.capture_records import build_capture_records
from polarface.geometry.gbuffer import FrameTable, MeshTensors
from polarface.geometry.records import CastOptions
from polarface.io.images import read_image
from polarface.jobs import cost_model
from polarface.jobs.plan import fit_memory, make_plan
from polarface.jobs.reconstruct import train_frames
from polarface.optim.fit import batch_backward, level_data
from polarface.optim.params import FitVariables
from polarface.optim.phases import phases_for
from polarface.shading.light import light_rgb

DT = torch.float64


@pytest.fixture(scope="module")
def level(synthetic_tiny_capture):
    cap = load_capture(synthetic_tiny_capture)
    cfg = make_config("smoke", device="cpu")
    mesh = MeshTensors.from_mesh(cap.mesh, "cpu", dtype=DT)
    frames = FrameTable.from_frames(cap.frames, "cpu")
    light = light_rgb(cap.manifest.light.color, cap.manifest.light_intensity(), "cpu").to(DT)
    phase = phases_for(cfg)[1]  # the specular step: maps and the global α
    rec = build_capture_records(cap, train_frames(cap, cfg, phase.polarizations), CastOptions(), progress=False)
    return cfg, mesh, frames, light, phase, rec


def _variables(phase, res, seed=3):
    v = FitVariables.initial(res, albedo=0.5, gain=0.3, roughness_blend=0.45, device="cpu", dtype=DT)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # a non-constant point, so every map's gradient has texture
        for k in ("diffuse_albedo", "specular_gain", "ambient"):
            v.tensors[k].add_(0.05 * torch.rand(v.tensors[k].shape, generator=gen, dtype=DT))
    v.set_trainable(phase.trainable + ("ambient",))
    return v


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_chunked_batch_has_the_whole_batch_loss_and_gradients(level, backend):
    cfg, mesh, frames, light, phase, rec = level
    res = 64
    data = level_data(rec, res, True, mesh, frames, cache_mb=0.0)
    gb = data.batch(torch.arange(4), mesh, frames)
    out = {}
    for chunk in (0, 1000, len(gb) // 3 + 7):
        v = _variables(phase, res)
        loss = batch_backward(v, gb, light, replace(cfg, batch_chunk_records=chunk), res, backend, True)
        out[chunk] = (float(loss), {k: v.tensors[k].grad.clone() for k in v.trainable})
    assert len(gb) > 3000  # several chunks of 1000
    ref_loss, ref_grads = out[0]
    for chunk, (loss, grads) in out.items():
        assert loss == pytest.approx(ref_loss, rel=1e-12), chunk
        for k, g in ref_grads.items():
            assert float((grads[k] - g).abs().max()) <= 1e-10 * float(g.abs().max()), (chunk, k)


def test_decoded_cache_and_host_slices_give_the_same_batch(level):
    """The level's records decoded once (the cache) or per batch from contiguous per-frame slices: equal."""
    cfg, mesh, frames, light, phase, rec = level
    cached = level_data(rec, 128, True, mesh, frames, cache_mb=2048.0)
    fresh = level_data(rec, 128, True, mesh, frames, cache_mb=0.0)
    assert cached.gbuffer is not None and fresh.gbuffer is None
    which = torch.tensor([5, 0, 2])
    a, b = cached.batch(which, mesh, frames), fresh.batch(which, mesh, frames)
    for k in a.__dataclass_fields__:
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    n = len(fresh.records)
    a, b = cached.decoded_range(n // 3, n // 2, mesh, frames), fresh.decoded_range(n // 3, n // 2, mesh, frames)
    assert all(torch.equal(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)


def test_the_plan_sets_the_levers_in_order_until_the_estimate_fits(synthetic_tiny_capture, tmp_path):
    cap = load_capture(synthetic_tiny_capture)
    plan = make_plan(cap, tmp_path / "run", preset="smoke", resolution=256)
    cfg, steps = plan.cfg, plan.steps
    assert plan.levers == () and cfg.gbuffer_cache_mb > 0 and cfg.batch_chunk_records == 0
    full = plan.estimate.peak_mb
    # on a GPU (the estimate only: nothing runs there), limit 1 MB: every lever that lowers the estimate, in
    # order; the uncertainty pass's sums are the peak until it is off, then the batches' chunks lower it too.
    # Records in host memory would not: this capture's levels fit in one decoding chunk on the device anyway
    c, est, said = fit_memory(replace(cfg, device="cuda"), steps, "cuda", 1.0)
    assert [s.split(" ")[1] for s in said] == ["decoded-record", "uncertainty.exr", "through"], said
    assert c.gbuffer_cache_mb == 0 and 0 < c.batch_chunk_records and c.uncertainty == "off" and c.records_on == "device"
    # the paper's scale (40 M records a step, 4096², 8 M a batch): each lever lowers the estimate and costs time
    lv = cost_model.LevelWork(4096, 12e6, 35, 8e6, 300, 3000)
    big = (cost_model.StepWork("diffuse", 245, 40e6, (lv,)),)
    running = replace(cfg, resolution=4096, uncertainty="off", device="cuda")
    previous = cost_model.estimate(big, 4096, "cuda", levers=cost_model.MemoryLevers.of(running))
    for change in ({"gbuffer_cache_mb": 0.0}, {"batch_chunk_records": 1 << 20}, {"records_on": "host"}):
        running = replace(running, **change)
        now = cost_model.estimate(big, 4096, "cuda", levers=cost_model.MemoryLevers.of(running))
        assert now.peak_mb < previous.peak_mb and now.fit_s_max >= previous.fit_s_max, change  # memory for time
        previous = now
    # on the CPU: a budget just under the estimate sets the first lever only, and it fits
    c, est, said = fit_memory(replace(cfg, memory_budget_mb=full - 5), steps, "cpu", full - 5)
    assert len(said) == 1 and c.gbuffer_cache_mb == 0 and c.batch_chunk_records == 0 and est.peak_mb <= full - 5
    # and one under everything the levers can do sets them all and still does not fit: the run refuses
    p = make_plan(cap, tmp_path / "run", preset="smoke", resolution=256, overrides={"memory_budget_mb": 100.0})
    assert not p.fits_memory and len(p.levers) == 3 and "--memory-budget 100 MB" in p.over_memory()


def test_a_run_under_a_budget_writes_the_same_maps_and_says_its_peak(synthetic_tiny_capture, tmp_path):
    """A budget just under the estimate turns the decoded-record cache off: the maps are bit for bit the
    unconstrained run's, metrics.json keeps the budget, and a warning says so exactly when the measured
    peak went past it."""
    cap = load_capture(synthetic_tiny_capture)
    base = ["--preset", "smoke", "--resolution", "64", "--max-iterations", "15", "--min-iterations", "15",
            "--quiet", "--uncertainty", "off", "--solver", "adam"]
    plan = make_plan(cap, tmp_path / "x", preset="smoke", resolution=64,
                     overrides={"max_iterations": 15, "min_iterations": 15, "uncertainty": "off", "solver": "adam"})
    budget = plan.estimate.peak_mb - 5.0  # within the cache's saving (~113 B a record of a level)
    cmd = [sys.executable, "-m", "polarface.cli", "reconstruct", str(synthetic_tiny_capture)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    runs = {}
    for name, extra in (("plain", []), ("budget", ["--memory-budget", f"{budget:.0f}MB"])):
        out = tmp_path / name
        r = subprocess.run(cmd + ["--out", str(out)] + base + extra, capture_output=True, text=True, env=env,
                           cwd=tmp_path, check=False)
        assert r.returncode == 0, r.stderr
        runs[name] = out
    saved = json.loads((runs["budget"] / "config.json").read_text())
    assert saved["gbuffer_cache_mb"] == 0 and saved["batch_chunk_records"] == 0 and saved["records_on"] == "device"
    assert json.loads((runs["plain"] / "config.json").read_text())["gbuffer_cache_mb"] > 0
    m = json.loads((runs["budget"] / "metrics.json").read_text())
    assert m["memory_budget_mb"] == pytest.approx(round(budget))
    went_past = m["peak_rss_mb"] > m["memory_budget_mb"]
    assert any("went past --memory-budget" in w for w in m.get("warnings") or []) == went_past
    assert "memory_budget_mb" not in json.loads((runs["plain"] / "metrics.json").read_text())
    for name in ("diffuse_albedo", "specular_gain", "normal", "ambient"):
        a = read_image(runs["plain"] / "textures" / f"{name}.exr").pixels
        b = read_image(runs["budget"] / "textures" / f"{name}.exr").pixels
        assert np.array_equal(a, b), name


@pytest.mark.parametrize("text,mb", [("6GB", 6144.0), ("800mb", 800.0), ("1.5G", 1536.0), ("512", 512.0),
                                     ("2 GiB", 2048.0)])
def test_memory_budget_sizes(text, mb):
    from polarface.commands.options import size_mb

    assert size_mb(text) == mb


@pytest.mark.parametrize("text", ["", "0", "-1GB", "6TB", "lots", "inf"])
def test_memory_budget_bad_sizes_say_what_is_expected(text):
    import argparse

    from polarface.commands.options import size_mb

    with pytest.raises(argparse.ArgumentTypeError, match="expected a size such as 6GB"):
        size_mb(text)
