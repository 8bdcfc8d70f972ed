"""The fitted diffuse fall-off (`--fit-diffuse-falloff`, issue 10): β in f_d = (1 − β)·eq. (4) + β·k_d/π.
β = 0 is the paper's model, bit for bit; β is written to material.json and read back by everything that
renders a run; the fused backend, which has no β, hands such batches to the reference path; and a fit of
a capture rendered by a Lambertian world (benchmarks/world.py) finds β near 1 and a truer albedo than
the paper's fixed fall-off."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from polarface.errors import InputError
from polarface.optim.batch_loss import batch_loss
from polarface.render.renderer import Lighting
from polarface.rundir import MaterialFile, read_material, write_material
from polarface.shading.brdf import Material, evaluate_brdf
from polarface.textures.texture_set import TextureSet
from tests.test_fast_backend import random_gbuffer, random_maps

DT = torch.float64


def _cos(n=500, seed=0):
    g = torch.Generator().manual_seed(seed)
    nrm = torch.tensor([0.0, 0.0, 1.0], dtype=DT).expand(n, 3)
    wi = torch.nn.functional.normalize(torch.rand(n, 3, generator=g, dtype=DT) - torch.tensor([0.5, 0.5, -0.2]), dim=-1)
    wo = torch.nn.functional.normalize(torch.rand(n, 3, generator=g, dtype=DT) - torch.tensor([0.5, 0.5, -0.2]), dim=-1)
    kd = torch.rand(n, 3, generator=g, dtype=DT)
    return kd, nrm, wi, wo


def test_beta_zero_is_the_papers_diffuse_bit_for_bit_and_one_is_lambert():
    kd, n, wi, wo = _cos()
    paper = evaluate_brdf(kd, None, kd * 0.1, n, wi, wo, Material())
    zero_t = evaluate_brdf(kd, None, kd * 0.1, n, wi, wo, Material(diffuse_lambert_blend=torch.tensor(0.0, dtype=DT)))
    assert torch.equal(zero_t.diffuse, paper.diffuse)  # a trained β that is still 0: the same numbers
    one = evaluate_brdf(kd, None, kd * 0.1, n, wi, wo, Material(diffuse_lambert_blend=1.0))
    seen = ((n * wi).sum(-1) > 0) & ((n * wo).sum(-1) > 0)
    assert torch.allclose(one.diffuse[seen], kd[seen] / math.pi, rtol=1e-14)
    assert torch.equal(one.ambient, paper.ambient)  # β touches the diffuse term only
    half = evaluate_brdf(kd, None, None, n, wi, wo, Material(diffuse_lambert_blend=0.5)).diffuse
    assert torch.allclose(half, 0.5 * (paper.diffuse + one.diffuse), rtol=1e-14)
    with pytest.raises(ValueError, match="diffuse_lambert_blend"):
        Material(diffuse_lambert_blend=1.5)


def test_material_json_keeps_beta_and_refuses_one_out_of_range(tmp_path):
    p = tmp_path / "material.json"
    write_material(p, MaterialFile(diffuse_lambert_blend=0.625))
    assert read_material(p).diffuse_lambert_blend == 0.625
    d = json.loads(p.read_text())
    del d["diffuse_lambert_blend"]  # a run written before β existed: the paper's diffuse
    p.write_text(json.dumps(d))
    assert read_material(p).diffuse_lambert_blend == 0.0
    d["diffuse_lambert_blend"] = 1.2
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="diffuse_lambert_blend") as e:
        read_material(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_fast_backend_hands_a_beta_to_the_reference_path():
    pytest.importorskip("numba")
    gen = torch.Generator().manual_seed(5)
    gb = random_gbuffer(2000, gen, colocated=False)
    maps = random_maps(16, gen)
    light = Lighting(torch.tensor([3.0, 2.5, 2.0], dtype=DT), torch.tensor([0.9, 1.0, 1.1], dtype=DT))
    for beta in (0.4, torch.tensor(0.0, dtype=DT, requires_grad=True)):
        mat = Material(0.3, diffuse_lambert_blend=beta)
        ref = batch_loss(TextureSet(**maps), gb, mat, light, 16, backend="reference")
        fast = batch_loss(TextureSet(**maps), gb, mat, light, 16, backend="fast")
        assert float(fast.detach()) == float(ref.detach())
    # and β changes the loss (it is used at all)
    base = batch_loss(TextureSet(**maps), gb, Material(0.3), light, 16, backend="fast")
    assert abs(float(batch_loss(TextureSet(**maps), gb, Material(0.3, diffuse_lambert_blend=0.4), light, 16,
                                backend="fast")) - float(base)) > 1e-6


@pytest.fixture(scope="module")
def lambert_capture(synthetic_tiny_capture, tmp_path_factory):
    """The tiny synthetic capture's frames rendered again by the Lambertian world (benchmarks/world.py:
    Lambert diffuse, constant ambient, GGX specular), noise free, 16-bit."""
    from benchmarks.world import World
    from polarface.jobs.synth.synth import render_capture_images

    out = tmp_path_factory.mktemp("lambert") / "capture"
    shutil.copytree(synthetic_tiny_capture, out, ignore=shutil.ignore_patterns("images"))
    manifest = json.loads((out / "capture.json").read_text())
    render_capture_images(out, manifest, np.random.default_rng(0), noise=False, bits=16, image_format="png",
                          progress=False, shader=World("lambert-ggx").render)
    return out


@pytest.mark.slow
def test_a_lambertian_world_is_fitted_with_beta_near_one_and_a_truer_albedo(lambert_capture, tmp_path):
    """smoke preset at 64 px (the diffuse step decides β): β ≥ 0.8 (truth 1), and the albedo's error
    against the truth falls by more than a third against the paper's fixed fall-off (β = 0)."""
    from polarface.config import make_config
    from polarface.io.images import read_image
    from polarface.jobs.reconstruct import reconstruct
    from polarface.rundir import read_run_dir

    truth = read_image(lambert_capture / "ground_truth" / "textures" / "diffuse_albedo.exr").pixels
    cfg = make_config("smoke", resolution=64, max_iterations=300, min_iterations=300, checkpoint_minutes=60.0)
    errors = {}
    for fit in (False, True):
        out = tmp_path / f"falloff_{fit}"
        reconstruct(lambert_capture, out, replace(cfg, fit_diffuse_falloff=fit), progress=False, report=False)
        run = read_run_dir(out)
        if fit:
            assert run.material.diffuse_lambert_blend >= 0.8, run.material
        else:
            assert run.material.diffuse_lambert_blend == 0.0
        alb = run.textures["diffuse_albedo"]
        cov = np.rint(read_image(out / "textures" / "coverage.png").pixels[..., 0] * 255) == 255  # seen enough
        t = torch.nn.functional.interpolate(torch.from_numpy(truth).permute(2, 0, 1)[None], size=alb.shape[:2],
                                            mode="area")[0].permute(1, 2, 0).numpy()
        errors[fit] = float(np.sqrt(np.mean((alb[cov] - t[cov]) ** 2)))
    assert errors[True] < 0.67 * errors[False], errors
