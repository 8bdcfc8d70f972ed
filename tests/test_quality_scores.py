"""benchmarks.quality.scores: a scores.json the quality runner writes (a baseline run on the tiny capture,
evaluated and scored as the suite does) reads back through `MethodScores` and writes the same bytes; a
malformed one is one InputError naming the key. (The whole suite's files: tests/test_benchmark_quality.py.)"""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.quality.claims import measure
from benchmarks.quality.runner import _method_key, _run_method, score_method
from benchmarks.quality.scores import MethodScores
from benchmarks.quality.suites import SUITES
from polarface.errors import InputError
from polarface.io.run_metrics import RunMetrics


@pytest.fixture(scope="module")
def baseline_scores(synthetic_tiny_capture, tmp_path_factory):
    cap = synthetic_tiny_capture
    cfg = SUITES["quick"].config("synthetic-clean", "cpu")
    run = tmp_path_factory.mktemp("quality_scores") / "stitched"
    key = _run_method("stitched", cfg, cap, run, "cpu", progress=False)
    assert key == _method_key("stitched", cfg)
    res = 64
    mask = np.zeros((res, res), bool)
    mask[8:56, 8:56] = True
    thin = np.zeros_like(mask)
    thin[20:30, 20:30] = True
    scores = score_method("stitched", key, run, cap, mask, thin, "cpu")
    return run, scores


def test_scores_file_reads_back_and_writes_the_same_bytes(baseline_scores):
    run, scores = baseline_scores
    path = run / "scores.json"
    text = path.read_text()
    back = MethodScores.read(path)
    assert back.to_json() == json.loads(text) == scores.to_json()
    assert json.dumps(back.to_json(), indent=2) + "\n" == text
    assert back.held_out.all.frames == len(back.frames) > 0 and back.measures.thin_evidence.texels > 0
    # a baseline's gain map is constant: its correlation is nan, written null, read back as nan
    assert json.loads(text)["textures"]["gain_correlation"] is None and np.isnan(back.measures.textures.gain_correlation)
    assert measure(back, "heldout_psnr") == measure(scores, "heldout_psnr") == back.held_out.all.psnr
    assert back.records == [] and back.peak_rss_mb is None and back.fit_seconds > 0


def test_a_baseline_run_has_no_stand_in_metrics_json(baseline_scores):
    run, _ = baseline_scores
    assert not (run / "metrics.json").exists()  # a baseline is not a reconstruction
    with pytest.raises(InputError, match="file not found"):
        RunMetrics.read(run / "metrics.json")


@pytest.mark.parametrize("change, key, expected", [
    (lambda d: d["held_out"]["all"].update(psnr="inf"), "held_out.all.psnr", "a number or null"),
    (lambda d: d["sharpness"]["normal"].pop("band_rel_error"), "sharpness.normal.band_rel_error", "a number or null"),
    (lambda d: d.update(records=[1.5]), "records", "a list of integers"),
    (lambda d: d["frames"][0].pop("light"), "frames[0].light", "a string"),
])
def test_a_malformed_scores_file_is_one_input_error_naming_the_key(baseline_scores, tmp_path, change, key, expected):
    run, _ = baseline_scores
    d = json.loads((run / "scores.json").read_text())
    change(d)
    path = tmp_path / "scores.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        MethodScores.read(path)
    assert e.value.file == str(path) and e.value.key == key and e.value.expected == expected, str(e.value)
