"""`polarface batch` (docs/scale.md): captures as Ray tasks on a local Ray cluster of two worker processes
(started by the fixture, stopped after). Three tiny synthetic captures, one malformed (an image missing):
the two good runs finish with the same textures as `polarface reconstruct` run alone (bitwise: one torch
thread in both, as tests/test_interruptions.py), the malformed one is reported with its one-line reason
and not retried; a second batch on the same ROOT does only what is left; a worker SIGKILLed in the middle
of a level is retried by Ray and resumes from the run's checkpoint to the same textures."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from run_compare import assert_same_textures

from polarface.errors import InputError
from polarface.jobs.batch import STATE_DIR, RunSpec, expand_captures, read_status, run_capture, run_names

FIT = ["--preset", "smoke", "--resolution", "64", "--max-iterations", "20", "--min-iterations", "20",
       "--checkpoint-minutes", "0"]
ENV_THREADS = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
ENV = {**os.environ, **ENV_THREADS}


@pytest.fixture(scope="module")
def captures(synthetic_tiny_capture, tmp_path_factory) -> Path:
    """Folder with a/, b/ (copies of the tiny capture) and c/ (one image missing: malformed)."""
    root = tmp_path_factory.mktemp("batch_captures")
    for name in "abc":
        shutil.copytree(synthetic_tiny_capture, root / name, ignore=shutil.ignore_patterns("ground_truth"))
    missing = sorted((root / "c" / "images").iterdir())[0]
    missing.unlink()
    return root


def test_captures_from_patterns_lists_and_paths(captures, tmp_path):
    lst = tmp_path / "list.txt"
    lst.write_text(f"# the good ones\n{captures / 'a'}\n{captures / 'b' / 'capture.json'}\n")
    assert expand_captures([str(captures / "*")]) == [captures / n for n in "abc"]
    assert expand_captures([str(lst), str(captures / "a")]) == [captures / "a", captures / "b"]
    with pytest.raises(InputError, match="matches no capture"):
        expand_captures([str(tmp_path / "nothing*")])
    assert run_names([Path("/x/head"), Path("/y/head"), Path("/y/other")])[2] == "other"
    assert len(set(run_names([Path("/x/head"), Path("/y/head")]))) == 2


def test_the_driver_echoes_stages_shorter_than_its_poll(tmp_path):
    """Stages a task passes through between two polls of the driver are all echoed, in order, once; a
    restarted task's stages after the 'worker lost' line (the status once kept only the latest stage, so
    a short 'resuming from the checkpoint' was missed by a driver polling every 0.5 s)."""
    from polarface.jobs.batch import _echo_stage, _Status

    spec = RunSpec("cap", str(tmp_path / "run"), str(tmp_path / "state"))
    (tmp_path / "state").mkdir()
    seen, last = [], {}
    first = _Status(spec, starts=1)
    for stage in ("inspecting", "ray casting (diffuse)", "level 1 of 6"):
        first.set(stage)
    _echo_stage("a", tmp_path / "state", last, seen.append, started=0.0)
    _echo_stage("a", tmp_path / "state", last, seen.append, started=0.0)  # nothing new: nothing echoed
    second = _Status(spec, starts=2)
    for stage in ("inspecting", "resuming from the checkpoint", "level 2 of 6"):
        second.set(stage)
    _echo_stage("a", tmp_path / "state", last, seen.append, started=0.0)
    stages = [ln.split(": ", 1)[1] for ln in seen]
    assert stages[:3] == ["inspecting", "ray casting (diffuse)", "level 1 of 6"], seen
    assert stages[3].startswith("worker lost; retried (start 2"), seen
    assert stages[4:] == ["inspecting", "resuming from the checkpoint", "level 2 of 6"], seen


def test_a_malformed_capture_fails_with_its_input_error_without_ray(captures, tmp_path):
    spec = RunSpec(str(captures / "c"), str(tmp_path / "c"), str(tmp_path / STATE_DIR / "c"))
    res = run_capture(spec)
    assert res["status"] == "failed" and res["error"] == "input", res
    assert "file not found" in res["reason"] and "\n" not in res["reason"]
    assert not (tmp_path / "c").exists()  # nothing started
    assert read_status(tmp_path / STATE_DIR / "c")["state"] == "failed"


def test_a_lock_left_on_another_host_is_released_only_when_its_owner_is_gone(captures, tmp_path):
    spec = RunSpec(str(captures / "c"), str(tmp_path / "c"), str(tmp_path / STATE_DIR / "c"))
    lock = tmp_path / STATE_DIR / "c" / ".polarface-lock"
    asked = []

    def owner_gone(answer):
        def ask(host, pid):
            asked.append((host, pid))
            return answer
        return ask
    for answer, expected in ((None, "busy"), (False, "busy"), (True, "input")):
        lock.parent.mkdir(parents=True, exist_ok=True)
        lock.write_text(json.dumps({"host": "elsewhere", "pid": 4242, "started": 0.0}) + "\n")
        res = run_capture(spec, owner_gone=None if answer is None else owner_gone(answer))
        assert res["error"] == expected, (answer, res)
        if expected == "busy":
            assert "pid 4242 on host elsewhere" in res["reason"] and lock.is_file()
    assert asked == [("elsewhere", 4242)] * 2
    assert not lock.exists()  # the task that took it over released it


def test_without_ray_the_error_names_the_extra(monkeypatch, captures, tmp_path):
    from polarface.errors import InputError
    from polarface.jobs.batch import run_batch

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(InputError) as e:  # the CLI's case: tests/test_optional_dependencies.py
        run_batch([str(captures / "a")], tmp_path / "runs")
    assert "needs ray" in str(e.value) and "pip install 'polarface[batch]'" in str(e.value)


# ----------------------------------------------------------------------------------- on Ray


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray instance with two CPUs (two worker processes for the one-CPU tasks); its address."""
    ray = pytest.importorskip("ray")
    repo = str(Path(__file__).resolve().parents[1])  # the workers (started with this environment) import this checkout
    before = {k: os.environ.get(k) for k in ("PYTHONPATH", "RAY_AUTH_MODE")}  # ray.init sets RAY_AUTH_MODE

    def restore(*names):
        for k in names:
            if before[k] is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = before[k]
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (repo, before["PYTHONPATH"]) if p)
    try:
        ray.init(num_cpus=2, object_store_memory=100 * 2**20, include_dashboard=False, log_to_driver=False,
                 logging_level="warning")
    finally:
        restore("PYTHONPATH")
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        restore("RAY_AUTH_MODE")


@pytest.fixture(scope="module")
def reference(captures, tmp_path_factory) -> Path:
    """`polarface reconstruct` of the good capture, alone (one torch thread, as each batch task)."""
    out = tmp_path_factory.mktemp("batch_reference") / "run"
    r = subprocess.run([sys.executable, "-m", "polarface.cli", "reconstruct", str(captures / "a"), "--out", str(out),
                        *FIT, "--quiet"], env=ENV, capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
def test_batch_of_three_on_a_local_cluster(ray_cluster, captures, reference, tmp_path):
    root = tmp_path / "runs"  # the command in its own process, joining the fixture's cluster with --address
    env = {**os.environ, **ENV_THREADS}  # now: with the RAY_AUTH_MODE that ray.init set (token, Ray >= 2.59)
    r = subprocess.run([sys.executable, "-m", "polarface.cli", "batch", str(captures / "*"), "--out", str(root),
                        *FIT, "--address", ray_cluster, "--cpus-per-run", "1", "--max-retries", "2"],
                       env=env, capture_output=True, text=True, timeout=400, check=False)
    out, err = r.stdout, r.stderr
    assert r.returncode == 1, (r.returncode, out, err)  # one capture failed
    assert "1 of 3 captures did not finish (c)" in err, err
    assert out.startswith(f"Ray: joined the cluster at {ray_cluster}"), out
    lines = out.splitlines()
    for name in "ab":  # one line per stage, in order
        stages = [ln.split(": ", 1)[1] for ln in lines if ln.startswith(f"{name}: ")]
        assert stages[0] == "queued" and stages[-1].startswith("done ("), stages
        levels = [s for s in stages if s.startswith("level ")]
        assert levels[0].startswith("level 1 of 6") and levels[-1].startswith("level 6 of 6"), stages
        assert any(s.startswith("ray casting") for s in stages) and "evaluating" in stages, stages
    failed = [ln for ln in lines if ln.startswith("c: failed: ")]
    assert len(failed) == 1 and "file not found" in failed[0], out
    assert any(ln.startswith("run ") and "status" in ln for ln in lines)  # the summary table

    doc = json.loads((root / "batch.json").read_text())
    runs = {e["name"]: e for e in doc["runs"]}
    assert {n: runs[n]["status"] for n in "abc"} == {"a": "done", "b": "done", "c": "failed"}
    assert runs["c"]["error"] == "input" and runs["c"]["starts"] == 1  # reported, not retried
    for n in "ab":
        assert runs[n]["metrics"]["held_out"]["all"]["psnr"] > 20, runs[n]["metrics"]
        assert runs[n]["resumed_from"] is None
        assert_same_textures(reference, root / n)
        assert (root / n / "report.html").is_file() and (root / n / "eval" / "report.json").is_file()
    assert not (root / "c").exists()

    # started again: only what is left (the malformed capture, which fails again)
    from polarface.jobs.batch import BatchOptions, run_batch

    seen: list[str] = []
    mtime = (root / "a" / "textures").stat().st_mtime_ns
    doc2 = run_batch([str(captures / "*")], root, BatchOptions(preset="smoke", resolution=64), echo=seen.append)
    assert "a: done (in an earlier batch)" in seen and "b: done (in an earlier batch)" in seen, seen
    assert "a: queued" not in seen and "c: queued" in seen, seen
    assert [e["status"] for e in doc2["runs"]] == ["done", "done", "failed"]
    assert (root / "a" / "textures").stat().st_mtime_ns == mtime


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_retried_and_resumes_from_its_checkpoint(ray_cluster, captures, reference,
                                                                           tmp_path):
    from polarface.jobs.batch import BatchOptions, run_batch
    from polarface.jobs.reconstruct import CHECKPOINT
    from polarface.optim.checkpoint import load_checkpoint

    root = tmp_path / "runs"
    state, run = root / STATE_DIR / "a", root / "a"
    killed: list[tuple[int, dict]] = []

    def killer():  # SIGKILL the worker once the second level is a few iterations in (checkpointed)
        t = time.monotonic()
        while time.monotonic() - t < 240:
            s = read_status(state)
            try:
                ck = load_checkpoint(run / CHECKPOINT)
            except (InputError, FileNotFoundError):
                ck = None
            if s and s.get("state") == "running" and ck and ck["level"] >= 1 and ck["level_state"]["iteration"] >= 3:
                killed.append((s["pid"], {"level": ck["level"], "iteration": ck["level_state"]["iteration"]}))
                os.kill(s["pid"], signal.SIGKILL)
                return
            time.sleep(0.02)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    seen: list[str] = []
    opts = BatchOptions(preset="smoke", resolution=64, overrides={"max_iterations": 20, "min_iterations": 20,
                                                                  "checkpoint_minutes": 0.0}, max_retries=2)
    doc = run_batch([str(captures / "a")], root, opts, echo=seen.append)
    th.join(5)
    assert killed, "the run finished before the worker could be killed"
    pid, at = killed[0]
    (e,) = doc["runs"]
    assert e["status"] == "done", e
    assert e["starts"] == 2 and e["pid"] != pid, e  # a second start, in another worker process
    rf = e["resumed_from"]  # from the checkpoint, not from zero
    assert rf is not None and (rf["phase"], rf["level"]) >= (0, at["level"]) and rf["total_iterations"] > 20, rf
    assert any(ln.startswith("a: worker lost; retried") for ln in seen), seen
    assert any("resuming from the checkpoint" in ln for ln in seen), seen
    log = (run / "reconstruct.log").read_text()
    assert "resuming at phase" in log
    assert_same_textures(reference, run)
