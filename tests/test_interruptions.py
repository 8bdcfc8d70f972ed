"""Interrupted real runs (docs/reliability.md): `polarface reconstruct` of the tiny synthetic capture
(smoke preset at 64 px, 20 iterations a level, a checkpoint after every iteration) killed with
SIGKILL at several points — during ray casting, inside a level, while writing outputs, at random
times — then run again with `--resume`: the textures equal the uninterrupted run's bitwise (CPU).
SIGTERM/SIGINT stop cleanly (checkpoint, exit status 128 + signal, a line saying how to resume).
A full disk / no permission (a patched write raising ENOSPC / EACCES after writing half its bytes)
ends with one line naming the path, no partial file, an unfinished (refused) run directory, and a
resume that finishes with the same textures."""

from __future__ import annotations

import errno
import io
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from run_compare import assert_same_textures

from polarface.config import make_config
from polarface.errors import InputError, OutputError
from polarface.jobs.reconstruct import CHECKPOINT, reconstruct
from polarface.optim.checkpoint import load_checkpoint
from polarface.rundir import read_run_dir

pytestmark = pytest.mark.slow

ARGS = ["--preset", "smoke", "--resolution", "64", "--max-iterations", "20", "--checkpoint-minutes", "0", "--quiet"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}


def _cmd(capture: Path, out: Path, resume: bool = False) -> list[str]:
    return [sys.executable, "-m", "polarface.cli", "reconstruct", str(capture), "--out", str(out), *ARGS] + (
        ["--resume"] if resume else [])


def _run(capture: Path, out: Path, resume: bool = False) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd(capture, out, resume), env=ENV, capture_output=True, text=True, timeout=300,
                          check=False)


@pytest.fixture(scope="module")
def reference(synthetic_tiny_capture, tmp_path_factory):
    """The uninterrupted run (subprocess, as every run below) and its wall time in seconds."""
    out = tmp_path_factory.mktemp("reference") / "run"
    t = time.monotonic()
    r = _run(synthetic_tiny_capture, out)
    assert r.returncode == 0, r.stderr
    assert (out / "DONE").is_file() and not (out / "UNFINISHED").exists()
    return out, time.monotonic() - t


def _wait_for(proc: subprocess.Popen, cond, timeout: float = 120.0) -> bool:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


def _kill_then_resume(capture: Path, out: Path, reference: Path, when) -> str:
    """Start a run, SIGKILL it when `when(out)` holds, resume it; returns where it was killed."""
    p = subprocess.Popen(_cmd(capture, out), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    hit = _wait_for(p, lambda: when(out))
    p.send_signal(signal.SIGKILL)
    p.wait()
    where = _where(out) if hit else "after it finished"
    if not (out / "DONE").is_file():  # an interrupted run directory is refused by evaluate / render
        with pytest.raises(InputError, match="has not finished"):
            read_run_dir(out)
    r = _run(capture, out, resume=True)
    assert r.returncode == 0, f"killed {where}: resume failed: {r.stderr}"
    assert_same_textures(reference, out)
    assert not list(out.rglob("*.partial")) or where == "writing outputs"
    return where


def _where(out: Path) -> str:
    if (out / "textures").exists():
        return "writing outputs"
    ck = out / CHECKPOINT
    if not ck.is_file():
        return "before the first checkpoint"
    try:
        s = load_checkpoint(ck)
    except InputError:
        return "while writing the first checkpoint"
    if s["phase"] == 0 and s["level"] == 0 and s["level_state"]["iteration"] == 0 and not s["metrics"]["phases"]:
        return "during ray casting (first checkpoint only)"
    return f"phase {s['phase']} level {s['level']} iteration {s['level_state']['iteration']}"


def test_sigkill_during_ray_casting_then_resume(synthetic_tiny_capture, reference, tmp_path):
    ref, _ = reference

    def casting(out: Path) -> bool:
        c = out / "cache" / "records"
        return c.is_dir() and any(c.glob("*.npy"))
    where = _kill_then_resume(synthetic_tiny_capture, tmp_path / "run", ref, casting)
    assert where.startswith(("during ray casting", "phase 0 level 0")), where


def test_sigkill_inside_a_level_then_resume(synthetic_tiny_capture, reference, tmp_path):
    ref, _ = reference

    def mid_level(out: Path) -> bool:  # the diffuse step's second level has started
        try:
            s = load_checkpoint(out / CHECKPOINT)
        except (InputError, FileNotFoundError):
            return False
        return s["level"] >= 1 and s["level_state"]["iteration"] >= 3
    where = _kill_then_resume(synthetic_tiny_capture, tmp_path / "run", ref, mid_level)
    assert "level" in where, where


def test_sigkill_while_writing_outputs_then_resume(synthetic_tiny_capture, reference, tmp_path):
    ref, _ = reference
    where = _kill_then_resume(synthetic_tiny_capture, tmp_path / "run", ref,
                              lambda out: (out / "textures").exists())
    assert where in ("writing outputs", "after it finished"), where


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sigkill_at_a_random_moment_then_resume(synthetic_tiny_capture, reference, tmp_path, seed):
    ref, seconds = reference
    delay = random.Random(seed).uniform(0.0, 1.0) * seconds * 0.8
    t0 = []

    def after_delay(out: Path) -> bool:  # counted from when the run directory is claimed
        if not t0:
            if (out / ".polarface-lock").exists():
                t0.append(time.monotonic())
            return False
        return time.monotonic() - t0[0] >= delay
    _kill_then_resume(synthetic_tiny_capture, tmp_path / "run", ref, after_delay)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_sigint_checkpoint_and_clean_exit(synthetic_tiny_capture, reference, tmp_path, sig):
    ref, _ = reference
    out = tmp_path / "run"
    p = subprocess.Popen(_cmd(synthetic_tiny_capture, out), env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)

    def fitting() -> bool:
        try:
            return load_checkpoint(out / CHECKPOINT)["level_state"]["iteration"] >= 2
        except (InputError, FileNotFoundError):
            return False
    assert _wait_for(p, fitting), "the run ended before it was signalled"
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 128 + sig, (p.returncode, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"stopped by {signal.Signals(sig).name}" in err and "--resume" in err and str(out) in err, err
    state = load_checkpoint(out / CHECKPOINT)  # a valid checkpoint of where it stopped
    assert state["level_state"]["optimizer"] is not None or state["level_state"]["iteration"] == 0
    assert not (out / "DONE").exists() and not (out / ".polarface-lock").exists()
    r = _run(synthetic_tiny_capture, out, resume=True)
    assert r.returncode == 0, r.stderr
    assert_same_textures(ref, out)


def test_sigterm_during_ray_casting(synthetic_tiny_capture, reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "run"
    p = subprocess.Popen(_cmd(synthetic_tiny_capture, out), env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    c = out / "cache" / "records"
    assert _wait_for(p, lambda: c.is_dir() and any(c.glob("*.npy")))
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143 and "Traceback" not in err and "--resume" in err, (p.returncode, err)
    r = _run(synthetic_tiny_capture, out, resume=True)
    assert r.returncode == 0, r.stderr
    assert_same_textures(ref, out)


def test_a_stop_that_c_code_wrapped_is_still_a_clean_stop(synthetic_tiny_capture, inprocess_reference, tmp_path,
                                                          monkeypatch):
    """A SIGTERM handled while C code calls back into Python (os.fspath running Path.__fspath__, as in a CI
    run) reaches the job as SystemError("... returned a result with an exception set") caused by the
    StopRequested: it must end as the stop (exit 143, how to resume), and the resume must finish."""
    from polarface.jobs import reconstruct as job
    from polarface.stop_signals import StopRequested

    real = job.build_capture_records

    def stopped_inside(*a, **kw):
        real(*a, **kw)  # the records are cast and cached; the signal lands as the call returns
        try:
            raise StopRequested(signal.SIGTERM)
        except StopRequested as e:
            raise SystemError("<built-in function fspath> returned a result with an exception set") from e
    monkeypatch.setattr(job, "build_capture_records", stopped_inside)
    out = tmp_path / "run"
    with pytest.raises(StopRequested) as e:
        reconstruct(synthetic_tiny_capture, out, _cfg(), progress=False)
    assert e.value.exit_code == 143 and "--resume" in str(e.value) and str(out) in str(e.value)
    monkeypatch.setattr(job, "build_capture_records", real)
    reconstruct(synthetic_tiny_capture, out, _cfg(), resume=True, progress=False)
    assert_same_textures(inprocess_reference, out)


def test_stop_in_chain_finds_the_stop_behind_wrappers():
    from polarface.stop_signals import StopRequested, stop_in_chain

    stop = StopRequested(signal.SIGINT)
    try:
        try:
            raise stop
        except StopRequested:
            raise RuntimeError("wrapped") from None  # __cause__ None, __context__ kept: still found
    except RuntimeError as e:
        wrapped_by_context = e
    assert stop_in_chain(wrapped_by_context) is stop
    assert stop_in_chain(SystemError("x")) is None and stop_in_chain(None) is None
    loop = ValueError("a")
    loop.__context__ = ValueError("b")
    loop.__context__.__context__ = loop  # a cycle ends the walk
    assert stop_in_chain(loop) is None


# ------------------------------------------------------------------------------ full disk, no permission


def _cfg():
    return make_config("smoke", resolution=64, max_iterations=20, checkpoint_minutes=0.0)


@pytest.fixture(scope="module")
def inprocess_reference(synthetic_tiny_capture, tmp_path_factory):
    out = tmp_path_factory.mktemp("inproc") / "run"
    reconstruct(synthetic_tiny_capture, out, _cfg(), progress=False)
    return out


class _HalfThenFail:
    """A file whose writes store half their bytes, then raise OSError(code)."""

    def __init__(self, f, code: int) -> None:
        self.f, self.code = f, code

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        raise OSError(self.code, os.strerror(self.code), self.f.name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_write_failure_while_writing_outputs_leaves_a_resumable_run(synthetic_tiny_capture, inprocess_reference,
                                                                   tmp_path, monkeypatch, code):
    from polarface.io import atomic

    real_open = open

    def failing_open(p, mode="r", **kw):
        f = real_open(p, mode, **kw)
        return _HalfThenFail(f, code) if "textures" in str(p) and "w" in mode else f
    monkeypatch.setattr(atomic, "open", failing_open, raising=False)
    out = tmp_path / "run"
    with pytest.raises(OutputError) as e:
        reconstruct(synthetic_tiny_capture, out, _cfg(), progress=False)
    msg = str(e.value)
    assert "textures" in msg and os.strerror(code) in msg and "--resume" in msg and "\n" not in msg, msg
    assert ".partial" not in msg  # names the file meant, not the temporary one
    assert not list(out.rglob("*.partial")), list(out.rglob("*.partial"))
    assert not (out / "DONE").exists() and not (out / "metrics.json").exists()
    with pytest.raises(InputError, match="has not finished"):
        read_run_dir(out)
    load_checkpoint(out / CHECKPOINT)  # still valid
    monkeypatch.undo()
    reconstruct(synthetic_tiny_capture, out, _cfg(), progress=False, resume=True)
    assert_same_textures(inprocess_reference, out)


def test_full_disk_during_a_checkpoint_keeps_the_previous_one(synthetic_tiny_capture, inprocess_reference,
                                                              tmp_path, monkeypatch):
    real_save = torch.save
    calls = {"n": 0}

    def failing_save(obj, f, *a, **k):
        calls["n"] += 1
        if calls["n"] == 30:  # mid-level in the diffuse step's second level
            buf = io.BytesIO()
            real_save(obj, buf, *a, **k)
            f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_save(obj, f, *a, **k)
    monkeypatch.setattr(torch, "save", failing_save)
    out = tmp_path / "run"
    with pytest.raises(OutputError, match="No space left on device.*--resume"):
        reconstruct(synthetic_tiny_capture, out, _cfg(), progress=False)
    state = load_checkpoint(out / CHECKPOINT)  # the previous checkpoint, intact
    assert state["level"] == 1 and not list((out / "checkpoints").glob("*.tmp"))
    monkeypatch.undo()
    reconstruct(synthetic_tiny_capture, out, _cfg(), progress=False, resume=True)
    assert_same_textures(inprocess_reference, out)
