"""polarface.io.run_metrics: metrics.json files written before its optional keys existed read (the keys
as None) and write back unchanged; a malformed file is one InputError naming the file and the key.
(A real run's file round trip: tests/test_reconstruct.py.)"""

from __future__ import annotations

import copy
import json

import pytest

from polarface.errors import InputError
from polarface.io.run_metrics import RunMetrics

# the layout of a metrics.json from before loss_history, clipped_pixels, views and evidence (2026-12-13)
_LEVEL = {"resolution": 16, "iterations": 20, "seconds": 1.13, "final_loss": 0.063, "first_loss": 0.071,
          "converged": False, "records": 381418, "frames": 32, "touched_texels": 256, "peak_rss_mb": 608.8}
OLD = {"phases": [{"name": "diffuse", "frames": 32, "records": 381432, "record_bytes": 9154368,
                   "ray_cast_seconds": 1.5, "levels": [_LEVEL], "seconds": 8.5}],
       "records": {}, "seconds_this_session": 16.7, "peak_rss_mb": 667.7, "cuda_peak_mb": None, "device": "cpu",
       "texture_resolution": 64, "total_iterations": 120, "roughness_blend": 0.64,
       "diffuse_scale_parallel": [1.0, 1.0, 1.0]}


CHOICE = {"weight": 0.1, "held_out_loss": {"0.1": 0.0123, "0.01": 0.0125}, "held_frames": 4, "passes": 21}


@pytest.mark.parametrize("choice", [CHOICE, {**CHOICE, "normal_weight": 0.1}])  # before / since the normal's own
def test_a_levels_evidence_prior_choice_reads_and_writes_back_unchanged(tmp_path, choice):
    d = copy.deepcopy(OLD)
    d["phases"][0]["levels"][0]["evidence_prior"] = choice
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(d))
    m = RunMetrics.read(path)
    assert m.steps[0].levels[0].evidence_prior == choice
    assert m.to_json() == d


SOLVER = {"solver": "gn", "median_views": 2.0, "few_views_below": 3, "reason": "the median texel is seen by 2"}


@pytest.mark.parametrize("solver", [SOLVER, {**SOLVER, "solver": "adam", "median_views": None}])
def test_the_solver_auto_choice_reads_and_writes_back_unchanged(tmp_path, solver):
    d = {**copy.deepcopy(OLD), "solver_choice": solver}
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(d))
    m = RunMetrics.read(path)
    assert m.solver_choice == solver and m.to_json() == d
    assert RunMetrics.from_json(OLD).solver_choice is None  # before --solver auto (or a solver given)


def test_an_old_file_reads_with_its_newer_keys_none_and_writes_back_unchanged(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(OLD))
    m = RunMetrics.read(path)
    assert m.evidence is None and m.warnings is None and m.frame_gain is None and m.cuda_peak_mb is None
    step = m.steps[0]
    assert step.clipped_pixels is None and step.views is None and step.levels[0].loss_history is None
    assert step.levels[0].touched_texels == 256 and step.seconds == 8.5
    assert m.to_json() == OLD and list(m.to_json()) == list(OLD)


@pytest.mark.parametrize("change, key, expected", [
    (lambda d: d.pop("peak_rss_mb"), "peak_rss_mb", "a number"),
    (lambda d: d["phases"][0]["levels"][0].update(seconds="1.1"), "phases[0].levels[0].seconds", "a number"),
    (lambda d: d["phases"][0].update(frames=True), "phases[0].frames", "an integer"),
    (lambda d: d.update(phases={}), "phases", "a list"),
    (lambda d: d.update(diffuse_scale_parallel=[1, "a", 1]), "diffuse_scale_parallel", "a list of numbers"),
    (lambda d: d.update(evidence={"chart_texels": 3}), "evidence.filled_texels", "an integer"),
    (lambda d: d["phases"][0]["levels"][0].update(evidence_prior=[0.1]), "phases[0].levels[0].evidence_prior",
     "an object"),
    (lambda d: d["phases"][0]["levels"][0].update(evidence_prior={**CHOICE, "held_out_loss": {"0.1": "low"}}),
     "phases[0].levels[0].evidence_prior.held_out_loss.0.1", "a number"),
    (lambda d: d["phases"][0]["levels"][0].update(evidence_prior={k: v for k, v in CHOICE.items() if k != "weight"}),
     "phases[0].levels[0].evidence_prior.weight", "a number"),
    (lambda d: d.update(solver_choice={**SOLVER, "solver": "lbfgs"}), "solver_choice.solver", "'adam' or 'gn'"),
    (lambda d: d.update(solver_choice={**SOLVER, "median_views": "two"}), "solver_choice.median_views",
     "a number or null"),
    (lambda d: d.update(solver_choice="gn"), "solver_choice", "an object"),
])
def test_a_malformed_file_is_one_input_error_naming_the_key(tmp_path, change, key, expected):
    d = copy.deepcopy(OLD)
    change(d)
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        RunMetrics.read(path)
    assert e.value.file == str(path) and e.value.key == key and e.value.expected == expected, str(e.value)


def test_not_json_or_missing_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        RunMetrics.read(tmp_path / "metrics.json")
    (tmp_path / "metrics.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        RunMetrics.read(tmp_path / "metrics.json")
