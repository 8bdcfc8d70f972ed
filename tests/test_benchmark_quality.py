"""The quick quality suite end to end (`python -m benchmarks.quality --suite quick`, ~5 min on 2 cores):
the tiny noise-free synthetic capture, the `smoke` schedule with a fixed 100 iterations a level, the
full method, the ablations the paper makes claims about and the three baselines. Asserts the orderings
that hold on this scene, each by a stated margin:

MARGINS below are about half of what the suite measured on the development machine (numbers in
docs/benchmarks.md), so that run-to-run noise (thread scheduling, BLAS) does not flip them but a
change that erases an effect does. A claim that did *not* hold there is asserted as a finding (the
claims table must say "no"), not hidden: see FINDINGS and test_findings.

Set POLARFACE_QUALITY_OUT=DIR to keep (and on a rerun, reuse: the runner skips finished methods) the
suite's outputs in DIR instead of a temporary folder.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from benchmarks.quality import (  # noqa: E402
    MEASURES,
    SUITES,
    check_claims,
    format_claims_summary,
    measure,
    run_suite,
)
from benchmarks.quality.scores import MethodScores
from polarface.io.eval_scores import EvalReport
from polarface.io.run_metrics import RunMetrics
from polarface.jobs.baselines import BASELINES

pytestmark = pytest.mark.slow  # the quick suite end to end, ~5 min on 2 cores

# (method, reference, measure) -> the least margin by which the method must be worse than the reference.
# Measured 2026-12-13 on the 2-core development machine (margin in brackets), asserted at about half.
MARGINS = {
    ("no_attenuation", "full", "albedo_psnr"): 0.7,  # dB (1.47)
    ("no_attenuation", "full", "heldout_psnr"): 3.0,  # dB (5.87)
    ("no_fresnel", "full", "albedo_psnr"): 2.5,  # dB (4.97)
    ("no_fresnel", "full", "heldout_psnr"): 8.0,  # dB (17.39)
    ("video_only", "full", "albedo_hf_error"): 0.14,  # (0.268: 0.951 vs 0.683)
    ("video_only", "full", "normal_hf_error"): 0.4,  # (0.829: 0.864 vs 0.036)
    ("finest_only", "full", "albedo_hf_error"): 0.35,  # (0.719: 1.402 vs 0.683)
    ("finest_only", "full", "normal_hf_error"): 0.06,  # (0.128: 0.163 vs 0.036)
    ("stitched", "full", "albedo_psnr"): 6.0,  # dB (12.18)
    ("stitched", "full", "heldout_psnr"): 7.0,  # dB (14.35)
    ("delit", "full", "albedo_psnr"): 1.5,  # dB (3.17)
    ("delit", "full", "heldout_psnr"): 4.0,  # dB (7.83)
    ("delit_as", "full", "heldout_psnr"): 3.0,  # dB (6.29)
}
# Claims asserted only not to be reversed: the method must not be worse than the reference by more than
# this (a negative margin bound). delit_as (least-squares inversion of eq. (4) with the mesh normals) on the
# noise-free albedo is within noise of the full method at 100 iterations a level (measured +0.17 dB); the
# full suite (converged) measures the claim.
NOT_REVERSED = {("delit_as", "full", "albedo_psnr"): -0.5}
# Claims that do not hold on this scene with this schedule (findings the table must report as "no"). If
# one starts to hold after a change, that is news: move it to MARGINS.
# - finest_only_trilinear, albedo: the finest level directly but with trilinear lookups, with the same
#   total iteration budget (300 at 256² instead of 100 each at 64, 128, 256 per step), is *sharper*
#   (0.429 vs 0.683; measured margin -0.254): trilinear lookups keep coarse-footprint records from
#   blurring the top level. (Bilinear, `finest_only`, the paper's ablation, is worse, as claimed.)
# - video_only against finest_only, albedo: the bilinear finest-only albedo is noisy (HF energy 2.31,
#   band error 1.402), the video-only one smooth (0.951): measured margin -0.452.
FINDINGS = {("finest_only_trilinear", "full", "albedo_hf_error"), ("video_only", "finest_only", "albedo_hf_error")}
# Not asserted either way: the joint step's leakage (margins 0.014 / 0.042 / 0.001 in correlation, within
# the 0.05 resolution: with the cross-polarized frames in the joint fit, they pin the diffuse map) and
# finest_only_trilinear on the normal map (-0.015 on 0.036).


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = os.environ.get("POLARFACE_QUALITY_OUT")
    out = Path(out) if out else tmp_path_factory.mktemp("quality")
    try:
        import matplotlib  # noqa: F401

        figures = True
    except ImportError:
        figures = False
    results = run_suite("quick", out, progress=False, figures=figures)
    return out / "quality-quick", results, figures


def _scene(results):
    return results["scenes"]["synthetic-clean"]


def test_outputs(quick):
    root, results, figures = quick
    saved = json.loads((root / "results.json").read_text())
    assert set(saved["scenes"]["synthetic-clean"]["methods"]) >= set(SUITES["quick"].methods)
    md = (root / "results.md").read_text()
    assert "| full |" in md and "The paper's claims" in md
    if figures:
        for kind in ("heldout", "textures", "crops", "renders"):
            assert (root / "figures" / f"synthetic-clean-{kind}.png").is_file(), kind
    for m in SUITES["quick"].methods:
        run = root / "scenes" / "synthetic-clean" / "runs" / m
        assert (run / "scores.json").is_file() and (run / "eval").is_dir(), m
        # every file the runner writes reads back through its type and writes the same bytes
        text = (run / "scores.json").read_text()
        assert json.dumps(MethodScores.read(run / "scores.json").to_json(), indent=2) + "\n" == text, m
        assert saved["scenes"]["synthetic-clean"]["methods"][m] == json.loads(text), m
        if m in BASELINES:
            assert not (run / "metrics.json").exists() and (run / "bake_seconds.json").is_file(), m
        else:
            RunMetrics.read(run / "metrics.json")
        EvalReport.read(run / "eval" / "report.json")


def test_full_method_is_good(quick):
    """The reference itself must be a good fit, or the comparisons mean little."""
    s = _scene(quick[1])["methods"]["full"]
    assert measure(s, "albedo_psnr") >= 35.0, s.measures.textures
    assert measure(s, "heldout_psnr") >= 35.0, s.held_out
    assert s.measures.textures.covered_fraction > 0.15


@pytest.mark.parametrize("key", sorted(MARGINS), ids=lambda k: "-".join(k))
def test_claim_holds_by_margin(quick, key):
    method, ref, m = key
    methods = _scene(quick[1])["methods"]
    a, b = measure(methods[ref], m), measure(methods[method], m)
    higher = MEASURES[m][1]
    margin = (a - b) if higher else (b - a)
    assert margin >= MARGINS[key], f"{method} vs {ref} on {m}: {b:.4f} vs {a:.4f} (margin {margin:.4f} < {MARGINS[key]})"


@pytest.mark.parametrize("key", sorted(NOT_REVERSED), ids=lambda k: "-".join(k))
def test_claim_not_reversed(quick, key):
    method, ref, m = key
    methods = _scene(quick[1])["methods"]
    a, b = measure(methods[ref], m), measure(methods[method], m)
    margin = (a - b) if MEASURES[m][1] else (b - a)
    assert margin >= NOT_REVERSED[key], f"{method} vs {ref} on {m}: {b:.4f} vs {a:.4f} (margin {margin:.4f})"


def test_findings(quick):
    """Every claim is in the table; those measured not to hold are reported as such."""
    claims = _scene(quick[1])["claims"]
    assert claims == check_claims(_scene(quick[1])["methods"])
    by_key = {(c["method"], c["reference"], c["measure"]): c for c in claims}
    for key in MARGINS:
        assert by_key[key]["holds"] is True, key
    for key in FINDINGS:
        assert by_key[key]["holds"] is False, (key, by_key[key])


def test_claims_summary_has_a_column_a_scene(quick):
    """The cross-scene summary (the full suite's) puts each scene's verdict and margin side by side."""
    scene = _scene(quick[1])
    two = {"scenes": {"a": scene, "b": {**scene, "claims": [{**c, "verdict": "no", "margin": -1.0}
                                                          for c in scene["claims"]]}}}
    rows = [r for r in format_claims_summary(two) if r.startswith("| Fig. 8: ignoring Fresnel")]
    c = next(c for c in scene["claims"] if (c["method"], c["measure"]) == ("no_fresnel", "albedo_psnr"))
    assert rows == [f"| {c['claim']} | no_fresnel | full | {MEASURES['albedo_psnr'][0]} | yes ({c['margin']:.3f}) "
                    f"| **no** (-1.000) |"]
