"""The pipeline on a CUDA device (marked `cuda`: skipped without one, see conftest.py). Run where a
GPU is available, e.g. by benchmarks/gpu_check.sh."""

from __future__ import annotations

import json

import pytest
import torch

from polarface.optim.batch_loss import batch_loss
from polarface.render.renderer import Lighting
from polarface.shading.brdf import Material
from polarface.textures.texture_set import TextureSet

pytestmark = pytest.mark.cuda


def test_batch_loss_on_cuda_matches_cpu():
    """The reference loss and its gradients on the GPU equal the CPU's (float64, random G-buffers)."""
    from test_fast_backend import random_gbuffer, random_maps

    gen = torch.Generator().manual_seed(5)
    gb = random_gbuffer(4000, gen, False)
    maps = random_maps(32, gen)
    out = {}
    for dev in ("cpu", "cuda"):
        leaves = {k: v.to(dev).requires_grad_(True) for k, v in maps.items()}
        g = type(gb)(**{k: v.to(dev) for k, v in gb.__dict__.items()})
        mat = Material(torch.tensor(0.4, dtype=torch.float64, device=dev))
        light = Lighting(torch.tensor([3.0, 2.5, 2.0], dtype=torch.float64, device=dev),
                         torch.tensor([0.93, 0.96, 1.0], dtype=torch.float64, device=dev))
        loss = batch_loss(TextureSet(**leaves), g, mat, light, 32, backend="fast")  # falls back to reference
        loss.backward()
        out[dev] = (float(loss), {k: v.grad.cpu() for k, v in leaves.items()})
    assert abs(out["cuda"][0] - out["cpu"][0]) <= 1e-10 * out["cpu"][0]
    for k, g in out["cpu"][1].items():
        assert float((out["cuda"][1][k] - g).abs().max()) <= 1e-8 * float(g.abs().max()), k


def test_reconstruct_and_evaluate_with_device_cuda(synthetic_tiny_capture, tmp_path):
    """`polarface reconstruct --device cuda` (smoke preset, short levels) then `evaluate --device cuda`."""
    from polarface.cli import main

    run = tmp_path / "run"
    assert main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--preset", "smoke",
                 "--max-iterations", "60", "--device", "cuda", "--quiet"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["device"].startswith("cuda") and m["cuda_peak_mb"] > 0
    assert all(lv["iterations"] > 0 for ph in m["phases"] for lv in ph["levels"])
    rep = tmp_path / "eval.json"
    assert main(["evaluate", str(run), str(synthetic_tiny_capture), "--json", str(rep), "--device", "cuda",
                 "--quiet"]) == 0
    means = json.loads(rep.read_text())["means"]
    assert means["all"]["psnr"] > 25.0  # 60 iterations a level already reproduce the held-out views


def test_gauss_newton_normal_equations_on_cuda_match_cpu():
    """--solver gn's sums (lookup adjoint, batched Jacobian, Schur step) on the GPU equal the CPU's in
    float64 (random G-buffer, the specular step: maps and globals)."""
    from test_gauss_newton import _problem

    from polarface.optim import gauss_newton as gn
    from polarface.optim.params import FitVariables

    cfg, phase, v, gb, light, res = _problem("specular")
    out = {}
    for dev in ("cpu", "cuda"):
        w = FitVariables({k: t.to(dev) for k, t in v.tensors.items()})
        g = type(gb)(**{k: t.to(dev) for k, t in gb.__dict__.items()})
        eq = gn.normal_equations(w, phase, lambda g=g: [g], light.to(dev), cfg, res, None)
        st, sg = gn.solve_step(eq, gn.Layout(phase.trainable), 1e-2, torch.ones(res, res, dtype=torch.bool, device=dev))
        out[dev] = (eq.loss, eq.tex.cpu(), st.cpu(), sg.cpu())
    assert abs(out["cuda"][0] - out["cpu"][0]) <= 1e-10 * out["cpu"][0]
    for a, b in zip(out["cuda"][1:], out["cpu"][1:]):
        assert float((a - b).abs().max()) <= 1e-8 * float(b.abs().max() + 1e-30)


def test_reconstruct_with_solver_gn_on_cuda(synthetic_tiny_capture, tmp_path):
    from polarface.cli import main

    run = tmp_path / "run"
    assert main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--preset", "smoke",
                 "--solver", "gn", "--device", "cuda", "--quiet"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["device"].startswith("cuda") and m["cuda_peak_mb"] > 0
    for ph in m["phases"]:
        for lv in ph["levels"]:
            h = lv["loss_history"]
            assert all(b <= a for a, b in zip(h, h[1:])) and h[-1] < h[0]


def test_records_in_host_memory_give_the_same_fit_as_on_the_gpu(synthetic_tiny_capture, tmp_path):
    """`FitConfig.records_on` "host" (pinned, copied a frame slice at a time) against "device", with the
    decoded-record cache off and chunked batches (the memory levers): the same level losses and maps."""
    from dataclasses import replace

    from polarface.config import make_config
    from polarface.io.images import read_image
    from polarface.jobs.reconstruct import reconstruct

    cfg = make_config("smoke", device="cuda", max_iterations=20, min_iterations=20, uncertainty="off")
    runs = {}
    for name, change in (("device", {}), ("host", {"records_on": "host", "gbuffer_cache_mb": 0.0}),
                         ("chunks", {"records_on": "host", "batch_chunk_records": 5000})):
        m = reconstruct(synthetic_tiny_capture, tmp_path / name, replace(cfg, **change), progress=False)
        runs[name] = [lv.loss_history for ph in m.steps for lv in ph.levels]
    assert runs["host"] == runs["device"]  # the same records decoded on the GPU: the same numbers
    for a, b in zip(runs["chunks"], runs["device"]):
        assert max(abs(x - y) / y for x, y in zip(a, b)) < 2e-2  # chunk sums: rounding, amplified by Adam (CPU: 4e-3)
    a = read_image(tmp_path / "host" / "textures" / "diffuse_albedo.exr").pixels
    b = read_image(tmp_path / "device" / "textures" / "diffuse_albedo.exr").pixels
    assert (a == b).all()
