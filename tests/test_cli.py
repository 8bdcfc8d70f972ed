"""The command line for people: help for every argument, --version, the registry order, automatic
choices on the CPU, the plan's estimates against a real run, plain progress lines in logs, and
failures as one line with the trace in the run's log.

Estimate tolerance: the cost model (polarface/cost_model.py) is fitted to the speed benchmark on one
contended core; on the tiny capture a run's CPU time must lie within a factor ESTIMATE_TIME_FACTOR of
the estimate and its peak RSS within ESTIMATE_MEMORY_FACTOR. CPU time (user + sys of the run's
process), not wall time: on a shared machine the wall clock measures the other jobs too.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from polarface import __version__, cli
from polarface.cli import COMMANDS, build_parser, main
from polarface.geometry.capture_geometry import load_capture

ESTIMATE_TIME_FACTOR = 3.0
ESTIMATE_MEMORY_FACTOR = 1.5
REPO = Path(__file__).resolve().parents[1]


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def test_every_argument_has_help_with_its_default():
    parser = build_parser()
    subs = _subparsers(parser)
    assert set(subs) >= {"synth", "inspect", "reconstruct", "evaluate", "render", "demo"}
    problems = []
    for name, sp in list(subs.items()):  # nested commands too (polarface import colmap ...)
        subs.update({f"{name} {k}": v for k, v in _subparsers(sp).items()})
    for name, sp in subs.items():
        assert sp.description or " " in name, f"{name} has no description"
        for a in sp._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            label = f"{name} {'/'.join(a.option_strings) or a.dest}"
            if not a.help or len(a.help) < 15:
                problems.append(f"{label}: no help")
            elif a.option_strings and not a.required and "default" not in a.help:
                problems.append(f"{label}: help does not state the default")
            elif a.option_strings and a.required and "required" not in a.help:
                problems.append(f"{label}: help does not say it is required")
    for a in parser._actions:
        if not isinstance(a, argparse._SubParsersAction):
            assert a.help, a
    assert not problems, "\n".join(problems)


def test_top_level_help_lists_commands_in_the_users_order_with_examples(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "No math here" not in out
    names = []  # the command each registered module adds, in the registry's order
    for m in COMMANDS:
        mod = cli._load(m)
        if mod is not None:
            sub = argparse.ArgumentParser().add_subparsers()
            mod.add_parser(sub)
            names += list(sub.choices)
    listed = [m.group(1) for m in re.finditer(r"^  (\w+) ", out.split("commands, in the order")[1], re.MULTILINE)]
    assert listed[:len(names)] == names
    examples = re.findall(r"^  polarface (\w+)", out.split("examples, in the order")[1], re.MULTILINE)
    assert examples == names
    assert "polarface reconstruct my_capture --out my_run" in out


def test_a_missing_registered_module_is_skipped(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", ("polarface.commands.not_written_yet",) + COMMANDS)
    assert "reconstruct" in _subparsers(build_parser())


def test_version_prints_the_package_version_and_the_torch_build(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert f"polarface {version('polarface')}" in out and __version__ == version("polarface")
    assert f"torch {torch.__version__}" in out
    assert ("CPU only" in out) == (torch.version.cuda is None)
    text = (REPO / "polarface" / "__init__.py").read_text()
    assert not re.search(r"__version__\s*=\s*['\"]\d", text), "the version is written in pyproject.toml only"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the choices without a GPU")
def test_auto_choices_on_the_cpu(synthetic_tiny_capture, tmp_path):
    """preset auto -> fast, device auto -> cpu; resolution auto -> the finest of 1024 / 512 / ... at
    which >= 10 % of the records (and >= 4 frames) keep a weight — checked against the real records."""
    from polarface.config import make_config
    from polarface.geometry.capture_records import build_capture_records
    from polarface.geometry.records import CastOptions
    from polarface.jobs.plan import MIN_KEPT_FRACTION, make_plan
    from polarface.jobs.reconstruct import train_frames
    from polarface.optim.weights import usable_at_level

    cap = load_capture(synthetic_tiny_capture)
    plan = make_plan(cap, tmp_path / "run")
    choices = {w: (v, why) for w, v, why in plan.choices}
    assert choices["device"][0] == "cpu" and "auto" in choices["device"][1]
    assert choices["preset"][0] == "fast" and "no GPU" in choices["preset"][1]
    assert "paper schedule" in choices["preset"][1]  # says what the GPU schedule would cost here
    r = int(choices["resolution"][0])
    assert plan.cfg.resolution == r and plan.cfg.preset == "fast" and plan.cfg.device == "cpu"
    assert "footprints" in choices["resolution"][1] and f"at {2 * r}" in choices["resolution"][1]
    # The real records (cast in full, not the survey's sample) agree with the choice.
    cfg = make_config("fast")
    ids = train_frames(cap, cfg, ("cross",))
    rec = build_capture_records(cap, ids, CastOptions(), progress=False)
    share = {res: float(usable_at_level(rec.log2_footprint, res).float().mean()) for res in (r, 2 * r)}
    assert share[r] >= MIN_KEPT_FRACTION and share[2 * r] < MIN_KEPT_FRACTION, share
    est = plan.steps[0]
    assert abs(est.records - len(rec)) / len(rec) < 0.05, (est.records, len(rec))


def _cpu_children() -> float:
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


@pytest.mark.slow
def test_dry_run_estimate_against_a_real_run_and_plain_log_lines(synthetic_tiny_capture, tmp_path):
    """--dry-run prints the plan and writes nothing; the run prints the same plan, then one plain line
    per level (stderr not a terminal: no carriage returns); its CPU time and peak RSS are within the
    stated factors of the estimate."""
    from polarface.jobs.plan import make_plan

    run = tmp_path / "run"
    args = ["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--preset", "smoke",
            "--resolution", "64", "--max-iterations", "20", "--min-iterations", "20"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "polarface.cli"]
    dry = subprocess.run(cmd + args + ["--dry-run"], check=False, capture_output=True, text=True, env=env,
                         cwd=tmp_path)
    assert dry.returncode == 0, dry.stderr
    assert not run.exists(), "--dry-run wrote the run directory"
    for key in ("device ", "preset ", "resolution ", "levels ", "step diffuse", "step specular", "time ",
                "memory ", "writes "):
        assert key in dry.stdout, key
    cpu0 = _cpu_children()
    real = subprocess.run(cmd + args, check=False, capture_output=True, text=True, env=env,
                         cwd=tmp_path)
    cpu = _cpu_children() - cpu0
    assert real.returncode == 0, real.stderr
    assert "\r" not in real.stderr and "\r" not in real.stdout
    level_lines = [ln for ln in real.stderr.splitlines() if re.match(r"(diffuse|specular) \d+px: 20/20 it", ln)]
    assert len(level_lines) == 6, real.stderr  # 3 levels x 2 steps, one line each
    assert all("loss" in ln and "at max iterations" in ln for ln in level_lines)
    assert real.stdout.startswith(dry.stdout.split("  memory")[0].split("  device")[0])
    log = (run / "reconstruct.log").read_text()
    assert "plan (an estimate" in log and "\r" not in log

    plan = make_plan(load_capture(synthetic_tiny_capture), run, preset="smoke", resolution=64,
                     overrides={"max_iterations": 20, "min_iterations": 20})
    est = plan.estimate
    assert est.seconds_min == pytest.approx(est.seconds_max)  # min = max iterations: one figure
    metrics = json.loads((run / "metrics.json").read_text())
    measured_rss = metrics["peak_rss_mb"]
    print(f"estimate {est.seconds_max:.1f} s, {est.peak_mb:.0f} MB; measured CPU {cpu:.1f} s, "
          f"wall {metrics['seconds_this_session']:.1f} s, peak RSS {measured_rss:.0f} MB")
    assert 1 / ESTIMATE_TIME_FACTOR <= cpu / est.seconds_max <= ESTIMATE_TIME_FACTOR, (cpu, est.seconds_max)
    assert 1 / ESTIMATE_MEMORY_FACTOR <= measured_rss / est.peak_mb <= ESTIMATE_MEMORY_FACTOR, (measured_rss, est.peak_mb)
    # the records the plan expected, against those the run cast
    for step, ph in zip(plan.steps, metrics["phases"]):
        assert abs(step.records - ph["records"]) / ph["records"] < 0.05, (step.records, ph["records"])


def test_cuda_asked_for_without_one_is_one_line(synthetic_tiny_capture, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    rc = main(["reconstruct", str(synthetic_tiny_capture), "--out", str(tmp_path / "run"), "--device", "cuda"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert "--device cuda" in err and "--device cpu" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_estimate_over_free_memory_refuses_with_options_that_fit(synthetic_tiny_capture, tmp_path, capsys,
                                                                 monkeypatch):
    import polarface.jobs.plan as plan_mod
    from polarface.jobs.plan import make_plan

    plan = make_plan(load_capture(synthetic_tiny_capture), tmp_path / "x", preset="smoke", resolution=256)
    _, est, levers = plan_mod.fit_memory(plan.cfg, plan.steps, "cpu", 1.0)  # every memory lever set
    assert levers
    # free memory just under the estimate of the full run with every lever, above that of the video frames only
    monkeypatch.setattr(plan_mod, "free_memory_mb", lambda device: (est.peak_mb - 20) / plan_mod.MEMORY_HEADROOM)
    rc = main(["reconstruct", str(synthetic_tiny_capture), "--out", str(tmp_path / "run"), "--preset", "smoke",
               "--resolution", "256", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert "exceeds the free memory" in err and "--ignore-memory-estimate" in err
    assert "with the decoded-record cache off" in err  # the levers it tried
    assert "--ablate video_only" in err  # fewer records: fits
    assert not (tmp_path / "run").exists()


def test_nan_loss_is_one_line_and_the_trace_is_in_the_log(synthetic_tiny_capture, tmp_path, capsys, monkeypatch):
    from polarface.optim import batch_loss

    # the reference backend's loss (polarface.optim.batch_loss), poisoned
    monkeypatch.setattr(batch_loss, "weighted_l1", lambda a, b, w: (a - b).abs().mean() * float("nan"))
    run = tmp_path / "run"
    rc = main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--preset", "smoke",
               "--resolution", "64", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert "loss became nan" in err and "Try:" in err and str(run / "reconstruct.log") in err
    log = (run / "reconstruct.log").read_text()
    assert "Traceback" in log and "FloatingPointError" in log


def test_failures_say_what_to_try():
    from polarface.failures import explain

    oom = explain(torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"), "cuda")
    assert "ran out of memory (GPU)" in oom.line() and "--resolution" in oom.line() and "--device cpu" in oom.line()
    cpu = explain(RuntimeError("[enforce fail at alloc_cpu.cpp:117] DefaultCPUAllocator: can't allocate memory"))
    assert "ran out of memory (RAM)" in cpu.line()
    other = explain(KeyError("x"))
    assert "unexpected KeyError" in other.line() and "--verbose" in other.line()


def test_progress_is_a_bar_on_a_terminal_and_lines_otherwise():
    import io

    from tqdm import tqdm

    from polarface.progress import LineProgress, progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    assert isinstance(progress(range(3), stream=Tty(), desc="x"), tqdm)
    buf = io.StringIO()
    bar = progress(total=5, stream=buf, desc="diffuse 64px", unit="it", every_s=0.0)
    assert isinstance(bar, LineProgress)
    for _ in range(5):
        bar.update(1)
    bar.set_postfix_str("loss 0.1, converged")
    bar.close()
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and len(lines) == 6  # every_s=0: a line per update, then the last
    assert lines[-1].startswith("diffuse 64px: 5/5 it, loss 0.1, converged")
    assert "left at most" in lines[0]
    quiet = io.StringIO()
    list(progress(range(3), stream=quiet, enabled=False))
    assert quiet.getvalue() == ""


def test_survey_records_match_the_real_records(synthetic_tiny_capture):
    """The survey behind the plan: per frame records within 5 %, median footprint within 0.1 (log2)."""
    from polarface.geometry.capture_records import frame_records
    from polarface.geometry.raycast import EmbreeCaster
    from polarface.geometry.records import CastOptions
    from polarface.geometry.survey import survey_frames

    cap = load_capture(synthetic_tiny_capture)
    ids = [f.index for f in cap.frames if f.split == "train"][::9]
    sv = survey_frames(cap.mesh, {i: cap.frames[i].camera for i in ids})
    caster = EmbreeCaster(cap.mesh.positions, cap.mesh.faces)
    for s in sv:
        rec = frame_records(cap, caster, s.frame, CastOptions())
        assert abs(s.records - len(rec)) / len(rec) < 0.05, (s.frame, s.records, len(rec))
        assert abs(np.median(s.log2_footprint) - np.median(rec["log2_footprint"].astype(np.float32))) < 0.1


def test_a_non_empty_run_dir_is_refused_before_any_work(synthetic_tiny_capture, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    rc = main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run)])
    out, err = capsys.readouterr()
    assert rc == 2 and "not empty" in err and "plan" not in out
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]


def test_resume_takes_the_interrupted_runs_auto_choices(synthetic_tiny_capture, tmp_path, capsys):
    from polarface.config import make_config

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(make_config("smoke", resolution=128).dumps())
    rc = main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--resume", "--dry-run"])
    out = capsys.readouterr().out
    assert rc == 0
    assert re.search(r"preset +smoke \(from the interrupted run\)", out), out
    assert re.search(r"resolution +128 \(from the interrupted run\)", out), out
    # begun with adam (before --solver auto was the default): it continues with adam, no choice to make
    assert not re.search(r"^ +solver ", out, re.M), out


def _subcommand_help(name: str) -> str:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return " ".join(sub.choices[name].format_help().split())  # argparse's line wrapping undone


def test_synth_help_says_what_the_tiny_preset_writes(synthetic_tiny_capture):
    """`synth --help`'s counts are the frames the tiny capture's capture.json lists, per polarization."""
    frames = json.loads((synthetic_tiny_capture / "capture.json").read_text())["frames"]
    for pol in ("cross", "parallel"):
        mine = [f for f in frames if f["polarization"] == pol]
        photos = [f for f in mine if f["kind"] == "photo"]
        video = [f for f in mine if f["kind"] == "video"]
        held = sum(f["split"] == "val" for f in mine)
        text = _subcommand_help("synth")
        w, h = photos[0]["w"], photos[0]["h"]
        vw, vh = video[0]["w"], video[0]["h"]
        assert (f"tiny: {len(photos)} photos {w}x{h} ({held} held out) + {len(video)} video frames {vw}x{vh} "
                "per polarization") in text, text


def test_an_explicit_resolution_the_capture_cannot_fill_is_refused(synthetic_tiny_capture, tmp_path, capsys):
    """--resolution 3000 on the tiny capture: its finest level would keep no record, so it is refused before
    any work, in one line naming the resolution --resolution auto picks, which runs."""
    from polarface.jobs.plan import REFUSE_KEPT_FRACTION, make_plan

    cap = load_capture(synthetic_tiny_capture)
    steps = make_plan(cap, tmp_path / "x", resolution=3000).steps
    assert any(s.levels[-1].records < REFUSE_KEPT_FRACTION * s.records for s in steps)  # why it is refused
    auto = make_plan(cap, tmp_path / "x").cfg.resolution
    run = tmp_path / "run"
    assert main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--resolution", "3000",
                 "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--resolution: 3000" in err and f"--resolution {auto}," in err, err
    assert not run.exists()
    assert main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--resolution", str(auto),
                 "--dry-run"]) == 0
