"""polarface.jobs.baselines: stitched and delit textures written as run directories that the evaluation
scores like any reconstruction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polarface.eval.textures import compare_textures
from polarface.io.images import read_image
from polarface.jobs.baselines import BASELINES, write_baseline_run
from polarface.jobs.evaluate import evaluate_run
from polarface.rundir import read_run_dir

pytestmark = pytest.mark.slow  # an end-to-end run of more than ~20 s on 2 cores

RES = 128


@pytest.fixture(scope="module")
def baseline_runs(synthetic_tiny_capture, tmp_path_factory):
    root = tmp_path_factory.mktemp("baselines")
    return {m: write_baseline_run(synthetic_tiny_capture, root / m, m, RES) for m in BASELINES}


def test_run_directories_are_complete(baseline_runs):
    for method, run in baseline_runs.items():
        r = read_run_dir(run)
        t = r.textures
        assert t["diffuse_albedo"].shape == (RES, RES, 3) and np.isfinite(t["diffuse_albedo"]).all()
        assert (t["specular_gain"] == 0).all() and (t["ambient"] == 0).all()
        np.testing.assert_allclose(t["normal"][..., 2], 1.0)
        assert r.material.texture_resolution == RES and r.material.light_intensity == 10.0
        cov = read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5
        assert 0.1 < cov.mean() < 0.9
        assert json.loads((run / "baseline.json").read_text())["method"] == method


def _ratios(run, capture):
    """Per-texel, per-channel ratio of the baseline's albedo to the truth over its covered texels."""
    r, g = read_run_dir(run), read_run_dir(capture / "ground_truth")
    cov = read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5
    gt = g.textures["diffuse_albedo"].reshape(RES, 2, RES, 2, 3).mean(axis=(1, 3))  # 256² truth, area averaged
    return r.textures["diffuse_albedo"][cov] / gt[cov], r, g, cov


def test_delighting_recovers_the_albedo_scale(baseline_runs, synthetic_tiny_capture):
    """Inverting eq. (4) with the mesh normals gets the albedo within a few percent on the noise-free
    capture (what is left: normal-map shading, ambient). The Lambertian inversion misses the
    Ashikhmin-Shirley angular factor (~+10 % head-on, low at grazing angles): its median is about right
    (measured 0.995-0.998) but its per-texel ratios spread much wider (mean |ratio - 1| measured 0.062
    against 0.023 for eq. (4); asserted: under 0.04, and at least 1.8x apart)."""
    ratio_as, r, g, cov = _ratios(baseline_runs["delit_as"], synthetic_tiny_capture)
    np.testing.assert_allclose(np.median(ratio_as, axis=0), 1.0, atol=0.04)
    ratio_l, *_ = _ratios(baseline_runs["delit"], synthetic_tiny_capture)
    assert np.all(np.abs(np.median(ratio_l, axis=0) - 1.0) < 0.15), np.median(ratio_l, axis=0)
    spread_as, spread_l = np.abs(ratio_as - 1).mean(), np.abs(ratio_l - 1).mean()
    assert spread_as < 0.04 and spread_l > 1.8 * spread_as, (spread_l, spread_as)
    s = compare_textures(r.textures, g.textures, cov)
    assert s.albedo_psnr > 30.0, s


def test_stitched_keeps_the_shading(baseline_runs, synthetic_tiny_capture):
    """The stitched texture is the mean target colour: shading (1/d², n·ω, M, exposure) is baked in, so
    its albedo error is much larger than the delit one's, and it is darker towards the charts' edges."""
    s = {m: compare_textures(read_run_dir(run).textures, read_run_dir(synthetic_tiny_capture / "ground_truth").textures,
                             read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5)
         for m, run in baseline_runs.items()}
    assert s["stitched"].albedo_mean_rel_error > 2 * s["delit_as"].albedo_mean_rel_error


def test_baselines_are_scored_like_runs(baseline_runs, synthetic_tiny_capture, tmp_path):
    rep = evaluate_run(baseline_runs["delit_as"], synthetic_tiny_capture, out_dir=tmp_path, progress=False)
    assert rep.means.cross.psnr > 30.0
    # no specular model: the parallel-polarized frames are reproduced worse than the cross-polarized ones
    assert rep.means.parallel.psnr < rep.means.cross.psnr
