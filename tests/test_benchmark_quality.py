"""The quick quality suite end to end (`python -m benchmarks.quality --suite quick`, ~5 min on 2 cores):
the tiny noise-free synthetic capture, the `smoke` schedule with a fixed 100 iterations a level, the
full method, the ablations the paper makes claims about and the three baselines. Asserts the orderings
that hold on this scene, each by a stated margin:

MARGINS below are about half of what the suite measured on the development machine (numbers in
docs/benchmarks.md), so that run-to-run noise (thread scheduling, BLAS) does not flip them but a
change that erases an effect does. Claims that did *not* hold there are asserted as findings (the
claims table must say "no"), not hidden: see test_findings.

Set POLARFACE_QUALITY_OUT=DIR to keep (and on a rerun, reuse: the runner skips finished methods) the
suite's outputs in DIR instead of a temporary folder.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # benchmarks/ is a folder of the repository, not an installed package

from benchmarks.quality import SUITES, check_claims, measure, run_suite  # noqa: E402

# (method, reference, measure) -> the least margin by which the method must be worse than the reference
MARGINS = {
    ("no_attenuation", "full", "albedo_psnr"): 1.0,  # dB
    ("no_attenuation", "full", "heldout_psnr"): 1.0,  # dB
    ("no_fresnel", "full", "albedo_psnr"): 1.0,  # dB
    ("no_fresnel", "full", "heldout_psnr"): 3.0,  # dB
    ("stitched", "full", "albedo_psnr"): 5.0,  # dB
    ("stitched", "full", "heldout_psnr"): 3.0,  # dB
    ("delit", "full", "albedo_psnr"): 2.0,  # dB
    ("delit", "full", "heldout_psnr"): 1.0,  # dB
}
# claims measured not to hold on this scene (findings the table must report as "no")
FINDINGS: set[tuple[str, str, str]] = set()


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
    assert set(saved["scenes"]["synthetic-clean"]["methods"]) == set(SUITES["quick"].methods)
    md = (root / "results.md").read_text()
    assert "| full |" in md and "The paper's claims" in md
    if figures:
        for kind in ("heldout", "textures", "crops", "renders"):
            assert (root / "figures" / f"synthetic-clean-{kind}.png").is_file(), kind
    for m in SUITES["quick"].methods:
        run = root / "scenes" / "synthetic-clean" / "runs" / m
        assert (run / "scores.json").is_file() and (run / "eval").is_dir(), m


def test_full_method_is_good(quick):
    """The reference itself must be a good fit, or the comparisons mean little."""
    s = _scene(quick[1])["methods"]["full"]
    assert measure(s, "albedo_psnr") >= 35.0, s["textures"]
    assert measure(s, "heldout_psnr") >= 35.0, s["held_out"]
    assert s["textures"]["covered_fraction"] > 0.15


@pytest.mark.parametrize("key", sorted(MARGINS), ids=lambda k: "-".join(k))
def test_claim_holds_by_margin(quick, key):
    method, ref, m = key
    methods = _scene(quick[1])["methods"]
    a, b = measure(methods[ref], m), measure(methods[method], m)
    higher = m.endswith("psnr")
    margin = (a - b) if higher else (b - a)
    assert margin >= MARGINS[key], f"{method} vs {ref} on {m}: {b:.4f} vs {a:.4f} (margin {margin:.4f} < {MARGINS[key]})"


def test_findings(quick):
    """Every claim is in the table; those measured not to hold are reported as such."""
    claims = _scene(quick[1])["claims"]
    assert claims == check_claims(_scene(quick[1])["methods"])
    by_key = {(c["method"], c["reference"], c["measure"]): c for c in claims}
    for key in MARGINS:
        assert by_key[key]["holds"] is True, key
    for key in FINDINGS:
        assert by_key[key]["holds"] is False, (key, by_key[key])
