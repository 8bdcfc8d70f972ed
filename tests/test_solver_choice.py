"""`--solver auto` (polarface.optim.solver_choice): adam, or gn with the few-views settings where the first
step's median texel at its last level is seen by fewer than FEW_VIEWS frames; chosen after the ray cast,
kept across a resume, reported in metrics.json."""

from __future__ import annotations

import json

import pytest
from run_compare import assert_same_textures

from polarface.config import make_config
from polarface.optim.prior_choice import AUTO_CHOICES
from polarface.optim.solver_choice import (
    FEW_VIEWS,
    SolverChoice,
    choose,
    few_views_config,
    is_few_views_config,
    resolved,
)


def test_the_median_views_decide_below_few_views_gn_else_adam():
    cfg = make_config("fast", solver="auto")
    assert FEW_VIEWS == 3
    assert choose(cfg, 1.0).solver == "gn"
    assert choose(cfg, 2.0).solver == "gn"
    assert choose(cfg, 3.0).solver == "adam"
    assert choose(cfg, 40.0).solver == "adam"
    assert choose(cfg, None).solver == "adam"  # nothing seen at the last level: nothing to hold near anything
    ex = choose(make_config("fast", solver="auto", fit_exposure="gain"), 1.0)
    assert (ex.solver, ex.median_views) == ("adam", None) and "--fit-exposure" in ex.reason  # gn fits no gains


def test_the_few_views_settings_keep_what_was_given():
    g = few_views_config(make_config("fast", solver="auto"))
    assert (g.solver, g.fit_diffuse_falloff, g.normal_min_views, g.evidence_prior_choices, g.backend) == \
        ("gn", True, 3, AUTO_CHOICES, "fast")
    assert is_few_views_config(g)
    given = few_views_config(make_config("fast", solver="auto", normal_min_views=5, evidence_prior=0.1))
    assert (given.normal_min_views, given.evidence_prior, given.evidence_prior_choices) == (5, 0.1, ())
    pair = few_views_config(make_config("fast", solver="auto", evidence_prior_normal=0.1))
    assert pair.evidence_prior_choices == () and pair.evidence_prior_normal == 0.1
    listed = few_views_config(make_config("fast", solver="auto", evidence_prior_choices=(0.03, 0.3)))
    assert listed.evidence_prior_choices == (0.03, 0.3)
    # a solver given is never replaced; auto resolved to adam changes nothing else
    adam = make_config("fast", solver="adam")
    assert resolved(adam, SolverChoice("gn", 1.0, "")) is adam
    auto = make_config("fast", solver="auto")
    assert resolved(auto, SolverChoice("adam", 5.0, "")) == make_config("fast", solver="adam")
    assert resolved(auto, SolverChoice("gn", 1.0, "")) == g


def test_the_choice_reads_back_and_refuses_what_it_cannot_be():
    c = SolverChoice("gn", 2.0, "why")
    assert SolverChoice.from_json(json.loads(json.dumps(c.to_json()))) == c
    for bad in ({"solver": "lbfgs"}, {"median_views": 2.0}, [1, 2]):
        with pytest.raises(ValueError, match="solver_choice"):
            SolverChoice.from_json(bad)


@pytest.mark.slow
def test_auto_keeps_adam_where_texels_are_seen_often(synthetic_tiny_capture, tmp_path):
    """The tiny capture at 64² (median 12 views): adam, bit-identical to asking for it; the choice's median is
    the one metrics.json reports for the diffuse step."""
    from polarface.jobs.reconstruct import reconstruct

    base = dict(resolution=64, levels=(16, 32, 64), max_iterations=20, min_iterations=20, uncertainty="off")
    m = reconstruct(synthetic_tiny_capture, tmp_path / "auto", make_config("smoke", solver="auto", **base),
                    progress=False)
    reconstruct(synthetic_tiny_capture, tmp_path / "adam", make_config("smoke", solver="adam", **base), progress=False)
    assert m.solver_choice["solver"] == "adam"
    assert m.solver_choice["median_views"] == m.steps[0].views.median_views >= FEW_VIEWS
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["solver"] == "auto"  # as asked
    assert_same_textures(tmp_path / "auto", tmp_path / "adam")


@pytest.mark.slow
def test_auto_fits_with_gn_where_texels_are_seen_once_and_resumes_with_its_choice(synthetic_tiny_capture, tmp_path):
    """The tiny capture at 512² (the median texel seen by one frame): gn with the few-views settings, the same
    maps as asking for them; a run stopped in its second step resumes with the choice it made (from the
    checkpoint) to the same maps; no hint to use the settings it used."""
    pytest.importorskip("numba")
    from polarface.jobs.reconstruct import reconstruct
    from polarface.optim.fit import FitInterrupted

    base = dict(resolution=512, levels=(128, 256, 512), gn_iterations=2, uncertainty="off", checkpoint_minutes=0.0)
    auto = make_config("smoke", solver="auto", **base)
    m = reconstruct(synthetic_tiny_capture, tmp_path / "auto", auto, progress=False)
    assert m.solver_choice["solver"] == "gn"
    assert m.solver_choice["median_views"] == m.steps[0].views.median_views < FEW_VIEWS
    assert m.steps[0].views.share_normal_fixed is not None  # --normal-min-views 3 was on
    assert m.steps[0].levels[-1].evidence_prior is not None  # --evidence-prior auto chose
    assert all("--solver auto (the default)" not in w for w in m.warnings or [])
    reconstruct(synthetic_tiny_capture, tmp_path / "asked", few_views_config(auto), progress=False)
    assert_same_textures(tmp_path / "auto", tmp_path / "asked")

    with pytest.raises(FitInterrupted):
        reconstruct(synthetic_tiny_capture, tmp_path / "part", auto, progress=False,
                    stop_after_iterations=m.total_iterations - 2)
    r = reconstruct(synthetic_tiny_capture, tmp_path / "part", auto, progress=False, resume=True)
    assert r.solver_choice == m.solver_choice
    assert_same_textures(tmp_path / "auto", tmp_path / "part")


def test_the_plan_fits_the_memory_of_either_solver_auto_may_choose(synthetic_tiny_capture, tmp_path):
    """The plan cannot know the choice (it comes after the ray cast): its peak is the larger of adam's and the
    few-views gn's, and a budget under gn's peak sets the levers gn needs (the maps unchanged by them)."""
    from polarface.geometry.capture_geometry import load_capture
    from polarface.jobs.plan import make_plan

    cap = load_capture(synthetic_tiny_capture)
    o = {"max_iterations": 15, "min_iterations": 15, "uncertainty": "off"}

    def plan(**kw):
        return make_plan(cap, tmp_path / "run", preset="smoke", resolution=64, device="cpu", overrides={**o, **kw})

    adam, auto = plan(solver="adam"), plan(solver="auto")
    gn = plan(solver="gn", fit_diffuse_falloff=True, normal_min_views=3, evidence_prior_choices=AUTO_CHOICES,
              backend="fast")  # the few-views settings, asked for
    assert auto.estimate.peak_mb == pytest.approx(max(adam.estimate.peak_mb, gn.estimate.peak_mb))
    assert auto.estimate.fit_s_max == pytest.approx(adam.estimate.fit_s_max)  # the times shown are adam's
    (why,) = [w for what, _, w in auto.choices if what == "solver"]
    assert "after the ray cast" in why and f"fewer than {FEW_VIEWS} frames" in why
    assert gn.estimate.peak_mb > adam.estimate.peak_mb  # so the memory line is gn's (this capture, 64²)
    tight = plan(solver="auto", memory_budget_mb=gn.estimate.peak_mb - 5)
    assert tight.levers and tight.cfg.gbuffer_cache_mb == 0 and tight.fits_memory
    assert tight.cfg.solver == "auto"
    assert not plan(solver="auto", memory_budget_mb=adam.estimate.peak_mb + 1).fits_memory  # adam's would, gn's not


def test_a_checkpoint_whose_choice_is_malformed_is_one_input_error_naming_it(synthetic_tiny_capture, tmp_path):
    from polarface.errors import InputError
    from polarface.jobs.reconstruct import CHECKPOINT, reconstruct
    from polarface.optim.checkpoint import load_checkpoint, save_checkpoint
    from polarface.optim.fit import FitInterrupted

    cfg = make_config("smoke", solver="auto", resolution=64, levels=(16, 32, 64), max_iterations=20,
                      min_iterations=20, uncertainty="off", checkpoint_minutes=0.0)
    run = tmp_path / "run"
    with pytest.raises(FitInterrupted):
        reconstruct(synthetic_tiny_capture, run, cfg, progress=False, stop_after_iterations=5)
    state = load_checkpoint(run / CHECKPOINT)
    assert state["solver_choice"]["solver"] == "adam"  # the choice is in the checkpoint
    save_checkpoint(run / CHECKPOINT, {**state, "solver_choice": {"solver": "lbfgs"}})
    with pytest.raises(InputError) as e:
        reconstruct(synthetic_tiny_capture, run, cfg, progress=False, resume=True)
    assert e.value.file == str(run / CHECKPOINT) and e.value.key == "solver_choice", str(e.value)
