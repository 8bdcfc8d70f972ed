"""End-to-end reconstruction of the noise-free tiny synthetic capture with the `smoke` preset, and the
properties of the fit: recovery of known textures, held-out fidelity, valid ranges, decreasing loss,
resume = uninterrupted, clear errors.

Tolerances (noise-free data, 256^2 ground truth, covered texels = evidence >= 2):
- albedo PSNR >= 35 dB: a run that fits nothing (constant 0.5) scores ~9 dB, a blurred or biased fit
  ~25-30 dB; the smoke fit measured ~50 dB here.
- mean normal error <= 3 deg: a flat normal map is 5.4 deg off the ground truth's pores and wrinkles.
- specular gain relative error <= 15 % where the true gain > 0.2 (the oily T-zone; a constant 0.3
  gain scores ~32 %), and its correlation with the truth >= 0.8 over covered texels.
- held-out PSNR >= 40 dB averaged per polarization, every val frame >= 37 dB.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from polarface.config import ABLATIONS, make_config
from polarface.errors import InputError
from polarface.eval.textures import compare_textures
from polarface.io.images import read_image
from polarface.jobs.evaluate import evaluate_run
from polarface.jobs.reconstruct import reconstruct
from polarface.optim.phases import phases_for
from polarface.optim.weights import observation_weight
from polarface.rundir import read_run_dir


def _scores(run, capture):
    r, g = read_run_dir(run), read_run_dir(capture / "ground_truth")
    cov = read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5
    return compare_textures(r.textures, g.textures, cov), r, g


def test_recovers_ground_truth_textures(smoke_run, synthetic_tiny_capture):
    s, r, g = _scores(smoke_run, synthetic_tiny_capture)
    assert s.covered_fraction > 0.15, s
    assert s.albedo_psnr >= 35.0, s
    assert s.normal_mean_deg <= 3.0, s
    assert s.gain_rel_error <= 0.15, s
    assert s.gain_correlation >= 0.8, s
    # The parallel-filter diffuse scale is recovered per channel (truth 0.93, 0.96, 1.0).
    np.testing.assert_allclose(r.material.diffuse_scale_parallel, g.material.diffuse_scale_parallel, atol=0.02)


@pytest.mark.slow
def test_constant_textures_fail_the_same_tolerances(synthetic_tiny_capture, tmp_path):
    """The tolerances above mean something: an unfitted run (the initial values) fails them."""
    g = read_run_dir(synthetic_tiny_capture / "ground_truth")
    cov = np.ones(g.textures["diffuse_albedo"].shape[:2], bool)
    flat = {"diffuse_albedo": np.full_like(g.textures["diffuse_albedo"], 0.5),
            "specular_gain": np.full_like(g.textures["specular_gain"], 0.3),
            "normal": np.broadcast_to(np.array([0, 0, 1], np.float32), g.textures["normal"].shape).copy(),
            "ambient": np.zeros_like(g.textures["ambient"])}
    s = compare_textures(flat, g.textures, cov)
    assert s.albedo_psnr < 35.0 and s.gain_rel_error > 0.15 and s.normal_mean_deg > 3.0


def test_held_out_frames(smoke_run, synthetic_tiny_capture):
    """Held-out PSNR >= 40 dB averaged per polarization (as `evaluate` reports it), and no single val
    frame below 37 dB (co-located val views at +-40 deg yaw see grazing, weakly constrained texels
    near the silhouette: ~39-42 dB measured; the novel-light views ~49-51 dB)."""
    report = evaluate_run(smoke_run, synthetic_tiny_capture, progress=False)
    for group in ("cross", "parallel"):
        assert report.means.get(group).frames > 0
        assert report.means.get(group).psnr >= 40.0, (group, report.means.get(group))
    assert report.means.novel.frames > 0 and report.means.co_located.frames > 0
    for f in report.frames:
        assert f.psnr >= 37.0 and f.ssim > 0.99 and f.flip < 0.05, f


def test_run_directory_layout_and_metrics(smoke_run):
    for name in ("diffuse_albedo", "specular_gain", "normal", "ambient"):
        assert (smoke_run / "textures" / f"{name}.exr").is_file()
    for name in ("diffuse_albedo", "specular_gain", "normal"):
        assert read_image(smoke_run / "textures" / f"{name}.png").bit_depth == 16
    for f in ("material.json", "mesh.obj", "mesh.mtl", "config.json", "metrics.json", "reconstruct.log"):
        assert (smoke_run / f).is_file(), f
    m = json.loads((smoke_run / "metrics.json").read_text())
    assert [p["name"] for p in m["phases"]] == ["diffuse", "specular"]
    for p in m["phases"]:
        assert [lv["resolution"] for lv in p["levels"]] == [64, 128, 256]
        for lv in p["levels"]:
            assert lv["iterations"] > 0 and lv["seconds"] > 0 and lv["records"] > 0 and lv["peak_rss_mb"] > 0
        # finer levels keep fewer records (mip selection drops large footprints)
        assert p["levels"][-1]["records"] <= p["levels"][0]["records"]
    assert m["peak_rss_mb"] > 0 and m["cuda_peak_mb"] is None
    cfg = json.loads((smoke_run / "config.json").read_text())
    assert cfg["preset"] == "smoke" and cfg["seed"] == 0


def test_metrics_json_reads_as_run_metrics_and_writes_back_the_same_file(smoke_run):
    """metrics.json is a public format: the typed form (`polarface.io.run_metrics`) carries every key and
    writes the file back as it was (keys, nesting, order and values)."""
    from polarface.io.run_metrics import RunMetrics

    m = json.loads((smoke_run / "metrics.json").read_text())
    typed = RunMetrics.read(smoke_run / "metrics.json")
    assert typed.to_json() == m and json.dumps(typed.to_json()) == json.dumps(m)
    assert [s.name for s in typed.steps] == ["diffuse", "specular"] and typed.evidence is not None
    assert typed.steps[0].levels[0].loss_history == m["phases"][0]["levels"][0]["loss_history"]
    assert typed.peak_rss_mb == m["peak_rss_mb"] and typed.warnings is None and typed.frame_gain is None


def test_loss_decreases_within_every_level(smoke_run):
    m = json.loads((smoke_run / "metrics.json").read_text())
    for p in m["phases"]:
        for lv in p["levels"]:
            assert lv["final_loss"] < lv["first_loss"], (p["name"], lv)


def test_parameters_in_range(smoke_run):
    r = read_run_dir(smoke_run)
    cov = read_image(smoke_run / "textures" / "coverage.png").pixels[..., 0] > 0.5
    t = r.textures
    assert (t["diffuse_albedo"] >= 0).all() and (t["specular_gain"] >= 0).all() and (t["ambient"] >= 0).all()
    n = t["normal"][cov]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    assert (n[:, 2] > 0).all()
    assert 0.0 <= r.material.roughness_blend <= 1.0


def test_weight_is_zero_exactly_where_mip_level_reaches_one():
    r = 256
    log2_fp = torch.tensor([-12.0, -9.0, -8.5, -8.0, -7.99, -7.0, -3.0])  # l = 0, 0, 0.5, 1, ~1, 1, 5
    n = torch.tensor([[0.0, 0.0, 1.0]]).expand(7, 3)
    w_o = torch.tensor([[0.0, 0.6, 0.8]]).expand(7, 3)  # n.w = 0.8
    w = observation_weight(n, w_o, log2_fp, r)[:, 0]
    level = (log2_fp + 8.0).clamp_min(0)
    assert torch.all((w == 0) == (level >= 1))
    torch.testing.assert_close(w[level < 1], 0.8 * (1 - level[level < 1]))
    assert torch.all(observation_weight(n, w_o, log2_fp, r, mip_selection=False)[:, 0] == 0.8)


def _tiny_cfg(**kw):
    return make_config("smoke", resolution=64, levels=(16, 32, 64), max_iterations=20, min_iterations=20,
                       window=5, **kw)


@pytest.mark.slow
def test_resume_equals_uninterrupted(synthetic_tiny_capture, tmp_path):
    cfg = _tiny_cfg()
    full = tmp_path / "full"
    reconstruct(synthetic_tiny_capture, full, cfg, progress=False)
    part = tmp_path / "part"
    from polarface.optim.fit import FitInterrupted

    with pytest.raises(FitInterrupted):  # dies in the middle of the diffuse step's second level
        reconstruct(synthetic_tiny_capture, part, cfg, progress=False, stop_after_iterations=30)
    assert not (part / "metrics.json").exists()
    reconstruct(synthetic_tiny_capture, part, cfg, progress=False, resume=True)
    a, b = read_run_dir(full), read_run_dir(part)
    for k in a.textures:
        np.testing.assert_array_equal(a.textures[k], b.textures[k], err_msg=k)
    assert a.material == b.material


@pytest.mark.slow
def test_resume_from_a_mid_level_checkpoint(synthetic_tiny_capture, tmp_path):
    cfg = _tiny_cfg(checkpoint_minutes=0.0)  # a checkpoint after every iteration
    full = tmp_path / "full"
    reconstruct(synthetic_tiny_capture, full, cfg, progress=False)
    part = tmp_path / "part"
    from polarface.optim.fit import FitInterrupted

    with pytest.raises(FitInterrupted):
        reconstruct(synthetic_tiny_capture, part, cfg, progress=False, stop_after_iterations=67)
    reconstruct(synthetic_tiny_capture, part, cfg, progress=False, resume=True)
    a, b = read_run_dir(full), read_run_dir(part)
    for k in a.textures:
        np.testing.assert_array_equal(a.textures[k], b.textures[k], err_msg=k)


def test_refuses_to_overwrite_and_to_resume_nothing(synthetic_tiny_capture, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "precious.txt").write_text("mine")
    with pytest.raises(InputError, match="not empty"):
        reconstruct(synthetic_tiny_capture, out, _tiny_cfg(), progress=False)
    assert (out / "precious.txt").read_text() == "mine"
    with pytest.raises(InputError, match="no checkpoint"):  # a folder of someone else's: nothing of a run to continue
        reconstruct(synthetic_tiny_capture, out, _tiny_cfg(), progress=False, resume=True)
    assert sorted(p.name for p in out.iterdir()) == ["precious.txt"]
    # (--resume on a folder never made or empty starts the run: test_hardening_paths.py)


def test_ablation_switches():
    assert [p.name for p in phases_for(make_config("smoke"))] == ["diffuse", "specular"]
    assert [p.name for p in phases_for(make_config("smoke", **ABLATIONS["joint"]))] == ["joint"]
    assert make_config("smoke", **ABLATIONS["finest_only"]).levels() == (256,)
    assert make_config("smoke", **ABLATIONS["finest_only"]).filtering == "bilinear"
    assert make_config("smoke", **ABLATIONS["finest_only_trilinear"]).filtering == "trilinear"
    assert make_config("paper").levels() == (512, 1024, 2048, 4096)
    assert make_config("paper", resolution=2048).levels() == (256, 512, 1024, 2048)
    assert set(ABLATIONS) == {"full", "no_attenuation", "no_fresnel", "joint", "finest_only",
                              "finest_only_trilinear", "video_only", "photo_only"}
