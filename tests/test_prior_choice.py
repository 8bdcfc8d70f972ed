"""Choosing the evidence prior's weight by held-out frames (polarface.optim.prior_choice, --evidence-prior
auto): which frames are held out, that the chunks hold exactly those frames' records, the option's parsing
and a whole run's choice on the tiny capture, in metrics.json and the log."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch

from polarface.config import FitConfig, make_config
from polarface.optim import prior_choice as pc


def test_every_fifth_frame_is_held_out_between_training_ones():
    assert pc.split_frames(pc.MIN_FRAMES - 1) is None
    train, held = pc.split_frames(12)
    assert held.tolist() == [2, 7]
    assert sorted(train.tolist() + held.tolist()) == list(range(12))
    train, held = pc.split_frames(pc.MIN_FRAMES)
    assert len(held) == 1 and len(train) == pc.MIN_FRAMES - 1


class _Data:
    """The parts of LevelData that frame_chunks reads; decoded_range returns the record indices."""

    def __init__(self, counts):
        self.counts = torch.tensor(counts)
        self.starts = torch.cumsum(self.counts, 0) - self.counts

    def decoded_range(self, a, b, mesh, frames):
        return torch.arange(a, b)


def test_frame_chunks_hold_exactly_those_frames_records_in_bounded_pieces():
    data = _Data([5, 0, 7, 3])
    pieces = list(pc.frame_chunks(data, torch.tensor([0, 2, 3]), None, None, chunk=4))
    assert all(len(p) <= 4 for p in pieces)
    assert torch.cat(pieces).tolist() == list(range(0, 5)) + list(range(5, 12)) + list(range(12, 15))
    assert list(pc.frame_chunks(data, torch.tensor([1]), None, None, chunk=4)) == []
    assert pc.record_count(data, torch.tensor([0, 3])) == 8


def test_the_choice_round_trips_through_json():
    c = pc.PriorChoice(0.1, {"0.1": 0.5, "0.01": 0.6}, 3, 40)
    assert c.normal_weight == 0.1 and c.key == "0.1"
    assert pc.PriorChoice.from_json(json.loads(json.dumps(c.to_json()))) == c
    c = pc.PriorChoice(0.01, {"0.1": 0.5, "0.01/0.1": 0.4}, 3, 40, normal_weight=0.1)
    assert c.key == "0.01/0.1" and pc.PriorChoice.from_json(json.loads(json.dumps(c.to_json()))) == c
    old = {"weight": 0.1, "held_out_loss": {"0.1": 0.5}, "held_frames": 1, "passes": 9}  # before the normal's own weight
    assert pc.PriorChoice.from_json(old).normal_weight == 0.1


def test_a_candidate_is_one_weight_or_the_maps_and_the_normals():
    assert pc.as_weights(0.1) == (0.1, 0.1) and pc.as_weights((0.01, 0.1)) == (0.01, 0.1)
    assert pc.weight_key(0.1) == "0.1" and pc.weight_key((0.01, 0.1)) == "0.01/0.1" and pc.weight_key((1, 1)) == "1"
    assert pc.parse_weights("0.01/0.1") == (0.01, 0.1) and pc.parse_weights("0.1/0.1") == 0.1
    # auto: a path from weak to strong, the normal map's weight raised first
    assert [pc.as_weights(c) for c in pc.AUTO_CHOICES] == [(0.01, 0.01), (0.01, 0.1), (0.1, 0.1)]
    for bad in ("0.1/", "a", "0.1/0.2/0.3", "-1", "1/-1"):
        with pytest.raises(ValueError):
            pc.parse_weights(bad)


@pytest.mark.parametrize("text, expected", [("auto", pc.AUTO_CHOICES), ("0.05", (0.05,)), ("0.01,0.3", (0.01, 0.3)),
                                            ("0.01, 0.1 ,1", (0.01, 0.1, 1.0)), ("0.01/0.1", ((0.01, 0.1),)),
                                            ("0.01,0.01/0.1, 0.1", (0.01, (0.01, 0.1), 0.1))])
def test_evidence_prior_takes_a_weight_auto_or_a_list(text, expected):
    from polarface.commands.reconstruct import prior_weights

    assert prior_weights(text) == expected


def test_old_config_json_without_the_choices_reads():
    d = make_config("smoke").to_json()
    del d["evidence_prior_choices"]
    assert FitConfig.from_json(d).evidence_prior_choices == ()
    d["evidence_prior_choices"] = [0.01, 0.1]
    assert FitConfig.from_json(d).evidence_prior_choices == (0.01, 0.1)
    del d["evidence_prior_normal"]
    assert FitConfig.from_json(d).evidence_prior_normal is None


def test_config_json_keeps_the_normal_maps_weight_and_pairs_of_candidates():
    cfg = make_config("smoke", solver="gn", evidence_prior_normal=0.1, evidence_prior_choices=pc.AUTO_CHOICES)
    back = FitConfig.from_json(json.loads(cfg.dumps()))
    assert back == cfg and back.evidence_prior_choices == (0.01, (0.01, 0.1), 0.1)


@pytest.mark.slow
def test_a_run_chooses_at_every_level_and_says_so(synthetic_tiny_capture, tmp_path):
    """On the tiny noise-free capture (many views a texel) the maps fitted with 0.01 predict the held-out
    frames better than with 1.0 at both steps' last level: the choice there is 0.01; every level records
    its choice with both held-out losses in metrics.json and in reconstruct.log."""
    pytest.importorskip("numba")
    from polarface.jobs.reconstruct import reconstruct

    cfg = make_config("smoke", resolution=64, levels=(16, 32, 64), solver="gn", gn_iterations=8, backend="fast",
                      evidence_prior_choices=(1.0, 0.01))
    out = tmp_path / "run"
    m = reconstruct(synthetic_tiny_capture, out, cfg, progress=False)
    for step in m.steps:
        for lv in step.levels:
            ch = lv.evidence_prior
            assert set(ch["held_out_loss"]) == {"1", "0.01"} and ch["held_frames"] >= 1 and ch["passes"] > 2, ch
            assert ch["weight"] == float(min(ch["held_out_loss"], key=ch["held_out_loss"].get))
        ch = step.levels[-1].evidence_prior
        assert ch["weight"] == 0.01 and ch["held_out_loss"]["0.01"] < ch["held_out_loss"]["1"], ch
    # ScheduleConfig.gn_choice_rel_tol: a looser tolerance stops the candidates' fits sooner (the first level
    # starts from the same point, so its candidates' histories agree up to the looser rule's stop: never more
    # passes there), fewer passes spent choosing over the run
    loose = reconstruct(synthetic_tiny_capture, tmp_path / "loose", replace(cfg, schedule=replace(
        cfg.schedule, gn_choice_rel_tol=1e-2)), progress=False)

    def passes(metrics):
        return [lv.evidence_prior["passes"] for step in metrics.steps for lv in step.levels]

    assert passes(loose)[0] <= passes(m)[0] and sum(passes(loose)) < sum(passes(m)), (passes(loose), passes(m))
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["phases"][1]["levels"][-1]["evidence_prior"]["weight"] == 0.01
    assert "evidence prior 0.01 chosen by" in (out / "reconstruct.log").read_text()


def test_the_plan_counts_the_passes_spent_choosing(synthetic_tiny_capture, tmp_path):
    """The plan's passes a level with --evidence-prior auto: its own, plus one fit per candidate on the
    training frames' share (4/5 at these frame counts) and one pass over all records — so its time estimate
    grows by about that share, and the plan says why."""
    from polarface.geometry.capture_geometry import load_capture
    from polarface.jobs.plan import choosing_share, format_plan, make_plan

    cap = load_capture(synthetic_tiny_capture)
    base = make_plan(cap, tmp_path / "a", preset="smoke", resolution=64, overrides={"solver": "gn"})
    auto = make_plan(cap, tmp_path / "b", preset="smoke", resolution=64,
                     overrides={"solver": "gn", "evidence_prior_choices": (0.01, 0.1)})
    for sb, sa in zip(base.steps, auto.steps):
        for lb, la in zip(sb.levels, sa.levels):
            share = choosing_share(auto.cfg, lb.frames)
            assert 1.5 < share < 2.0, share  # two candidates on 4/5 of the frames
            assert la.max_iterations == lb.max_iterations + math.ceil(share * lb.max_iterations) + 1
    assert 2.0 < auto.estimate.fit_s_max / base.estimate.fit_s_max < 3.2
    assert "each level first fits once per candidate weight (0.01, 0.1)" in format_plan(auto)
    assert choosing_share(base.cfg, 20) == 0.0 and choosing_share(auto.cfg, pc.MIN_FRAMES - 1) == 0.0
