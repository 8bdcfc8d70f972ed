"""`polarface batch`: many captures, one Ray task each (inspect -> reconstruct -> evaluate -> report),
on this machine (a local Ray instance) or on an existing Ray cluster (docs/scale.md).

Layout under ROOT: `ROOT/<name>/` is each capture's run directory, exactly what `polarface reconstruct`
writes (plus `eval/` and `report.html`); `ROOT/batch-state/<name>/` holds the task's lock (the whole
task holds it, `polarface.io.run_lock`: one task per capture at a time, a dead owner's lock is taken
over) and its `status.json`; `ROOT/batch.json` every run's result and metrics.

Progress: the task writes its stage to `status.json` (atomically) and the driver polls the files.
A status file rather than a Ray actor because the run directory is already where a run's state lives
(checkpoint, lock, DONE): a restarted driver, a second driver or a user with `cat` sees the same
stage; it costs no extra Ray process; and the task function stays free of Ray (`run_capture` is
importable and callable without it). Where ROOT is not shared by the nodes, the driver sees only
queued / done / failed (it says so at the start).

Fault tolerance: a task whose worker dies (SIGKILL, OOM killer, a node lost) is retried by Ray
(`max_retries`) and continues from the run's checkpoint (`reconstruct(resume=True)`); a task that
raises is not retried (`retry_exceptions=False`): an input error (`InputError`) or any other failure
comes back as `failed` with its one-line reason. A run already finished is not submitted again.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import socket
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from polarface.errors import InputError, require_optional
from polarface.failures import Failure
from polarface.io import run_state
from polarface.io.atomic import write_json_atomic
from polarface.io.eval_scores import EvalReport
from polarface.io.run_lock import LOCK_NAME, RunDirBusy, claim_run_dir, pid_alive
from polarface.io.run_metrics import RunMetrics

BATCH_FORMAT = "polarface-batch/1"
BATCH_JSON = "batch.json"
STATE_DIR = "batch-state"
STATUS_NAME = "status.json"
LOCAL_OBJECT_STORE_MB = 200  # tasks get paths and return small dicts: the object store stays nearly empty
TERMINAL = ("done", "failed", "stopped")


def _ray():
    return require_optional("ray", "batch", "polarface batch")


# ------------------------------------------------------------------------------------------ captures


def expand_captures(items) -> list[Path]:
    """Capture folders (or capture.json files) from paths, glob patterns and list files (a `.txt` with
    one path or pattern a line, `#` comments; relative lines are relative to the list). In order, each
    once; InputError for a pattern that matches nothing or a path that does not exist."""
    found: list[Path] = []

    def add(text: str, base: Path | None = None) -> None:
        p = Path(text).expanduser()
        if base is not None and not p.is_absolute():
            p = base / p
        if glob.has_magic(str(p)):
            hits = sorted(Path(h) for h in glob.glob(str(p)))
            hits = [h for h in hits if h.is_dir() and (h / "capture.json").is_file() or h.name == "capture.json"]
            if not hits:
                raise InputError(text, "the pattern matches no capture", expected="capture folders (with capture.json)")
            for h in hits:
                found.append(h.parent if h.name == "capture.json" else h)
        elif p.is_file() and p.suffix == ".txt":
            for line in p.read_text(encoding="utf-8").splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    add(line, p.parent)
        elif p.exists():
            found.append(p.parent if p.is_file() else p)
        else:
            raise InputError(p, "no such capture", expected="a capture folder, its capture.json, a glob pattern or a "
                             ".txt list of captures")

    for item in items:
        add(str(item))
    seen, out = set(), []
    for p in found:
        key = os.path.abspath(p)
        if key not in seen:
            seen.add(key)
            out.append(Path(key))
    if not out:
        raise InputError(" ".join(map(str, items)), "no captures given", expected="at least one capture")
    return out


def run_names(captures: list[Path]) -> list[str]:
    """One run-directory name per capture: its folder name, with a hash of its path where two share one."""
    names = [c.name for c in captures]
    return [n if names.count(n) == 1 else f"{n}-{hashlib.sha1(str(c).encode()).hexdigest()[:8]}"
            for n, c in zip(names, captures)]


# ------------------------------------------------------------------------------------- the task


@dataclass(frozen=True)
class RunSpec:
    """What one task is sent over the network: paths and options, never images."""

    capture: str
    run_dir: str
    state_dir: str
    preset: str = "auto"
    resolution: int | str = "auto"
    device: str = "auto"
    overrides: dict = field(default_factory=dict)
    allow_outside_paths: bool = False
    threads: int | None = None  # torch threads in the task (the CPUs it asked Ray for)


def read_status(state_dir: Path) -> dict | None:
    try:
        d = json.loads((Path(state_dir) / STATUS_NAME).read_text(encoding="utf-8"))
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


#: how many of a task's latest stages status.json keeps (for the driver's echo)
RECENT_STAGES = 16


class _Status:
    def __init__(self, spec: RunSpec, starts: int):
        self.path = Path(spec.state_dir) / STATUS_NAME
        self.d = {"capture": spec.capture, "run_dir": spec.run_dir, "state": "running", "stage": "starting",
                  "reason": None, "host": socket.gethostname(), "pid": os.getpid(), "starts": starts,
                  "resumed_from": None}

    def set(self, stage: str, **kw) -> None:
        """The task's stage now; `recent` keeps the last RECENT_STAGES stages of this start, numbered, so
        the driver, polling every `poll_seconds`, echoes a stage that lasted less than that too."""
        seq = self.d.get("seq", 0) + 1
        recent = [*self.d.get("recent", []), [seq, stage]][-RECENT_STAGES:]
        self.d.update(stage=stage, seq=seq, recent=recent, updated=time.time(), **kw)
        write_json_atomic(self.path, self.d)


def _checkpoint_position(run_dir: Path) -> dict | None:
    from polarface.jobs.reconstruct import CHECKPOINT
    from polarface.optim.checkpoint import load_checkpoint

    ck = run_dir / CHECKPOINT
    if not ck.is_file():
        return None
    s = load_checkpoint(ck)
    return {"phase": int(s["phase"]), "level": int(s["level"]), "iteration": int(s["level_state"]["iteration"]),
            "total_iterations": int(s["total_iterations"])}


def _release_foreign_lock(folder: Path, owner_gone) -> None:
    """A lock left by a process on another host that `owner_gone(host, pid)` says is dead: delete it (what
    RunDirBusy tells a user to do by hand). Locks of this host are taken over by claim_run_dir itself."""
    if owner_gone is None:
        return
    lock = folder / LOCK_NAME
    try:
        d = json.loads(lock.read_text(encoding="utf-8"))
        host, pid = str(d["host"]), int(d["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return
    if host != socket.gethostname() and owner_gone(host, pid):
        lock.unlink(missing_ok=True)


def run_capture(spec: RunSpec, owner_gone=None) -> dict:
    """One capture, end to end: inspect, reconstruct (resuming from the checkpoint when there is one),
    evaluate the held-out frames, write report.html. Never raises for a failed capture: returns a dict
    with `status` "done" | "failed" | "stopped" and, if not done, `reason` (one line) and `error`
    ("input" for bad input, "busy", "error"). `owner_gone(host, pid)`: whether a lock owner on
    another host is dead (the Ray side asks that host). Importable and callable without Ray."""
    from polarface.stop_signals import stop_in_chain

    t0 = time.perf_counter()
    state_dir, run_dir = Path(spec.state_dir), Path(spec.run_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    prev = read_status(state_dir)
    starts = (prev or {}).get("starts", 0) + 1 if (prev or {}).get("state") == "running" else 1
    status = _Status(spec, starts)
    result = {"capture": spec.capture, "run_dir": spec.run_dir, "host": socket.gethostname(), "pid": os.getpid(),
              "starts": starts}
    try:
        for folder in (state_dir, run_dir):
            _release_foreign_lock(folder, owner_gone)
        with claim_run_dir(state_dir):
            status.set("inspecting")
            result.update(_run(spec, run_dir, status))
        result.update(status="done", seconds=time.perf_counter() - t0)
        status.set("done", state="done")
    except RunDirBusy as e:
        result.update(status="failed", reason=str(e), error="busy")
        # the status file belongs to the live owner: leave it
    except InputError as e:
        result.update(status="failed", reason=str(e).splitlines()[0], error="input")
        _final(status, "failed", result["reason"])
    except Exception as e:  # noqa: BLE001 - one line back to the driver, the trace in the run's log
        from polarface.failures import append_trace, explain

        if (stop := stop_in_chain(e)) is not None:  # SIGTERM/SIGINT, also when C code wrapped it (stop_signals)
            result.update(status="stopped", reason=str(stop).splitlines()[0], error="stopped")
            _final(status, "stopped", result["reason"])
        else:
            f = explain(e, spec.device)
            if run_dir.is_dir():
                f.log = append_trace(run_dir / "reconstruct.log", e)
            result.update(status="failed", reason=f.line(), error="error")
            _final(status, "failed", result["reason"])
    result["seconds"] = time.perf_counter() - t0
    return result


def _final(status: _Status, state: str, reason: str) -> None:
    try:
        status.set(state, state=state, reason=reason)
    except OSError:
        pass


def _choices(spec: RunSpec, run_dir: Path, resume: bool) -> tuple[str, int | str]:
    """With --resume-like continuation and auto choices: the interrupted run's preset and resolution."""
    preset, res = spec.preset, spec.resolution
    cfg_file = run_dir / "config.json"
    if resume and cfg_file.is_file() and "auto" in (preset, res):
        from polarface.io.config_file import read_config

        saved = read_config(cfg_file)
        preset = saved.preset if preset == "auto" else preset
        res = saved.resolution if res == "auto" else res
    return preset, res


def _run(spec: RunSpec, run_dir: Path, status: _Status) -> dict:
    from polarface.jobs.evaluate import evaluate_run
    from polarface.jobs.reconstruct import CHECKPOINT, reconstruct

    if spec.threads:
        import torch

        torch.set_num_threads(spec.threads)
    out: dict = {}
    timings: dict = {}
    finished = (run_dir / run_state.DONE).is_file() and (run_dir / "metrics.json").is_file()
    if not finished:
        from polarface.geometry.capture_geometry import load_capture
        from polarface.jobs.inspect_capture import inspect_capture
        from polarface.jobs.plan import format_plan, make_plan

        t = time.perf_counter()
        inspect_capture(spec.capture, allow_outside_paths=spec.allow_outside_paths)
        timings["inspect"] = time.perf_counter() - t
        resume = run_dir.is_dir() and ((run_dir / CHECKPOINT).is_file() or (run_dir / LOCK_NAME).exists()
                                       or run_state.is_unfinished(run_dir))
        resumed_from = _checkpoint_position(run_dir) if resume else None
        if resume:
            status.set("resuming" + (" from the checkpoint (phase {phase}, level {level}, iteration {iteration})"
                                     .format(**resumed_from) if resumed_from else " (no checkpoint yet: from the start)"),
                       resumed_from=resumed_from)
        out["resumed_from"] = resumed_from
        preset, resolution = _choices(spec, run_dir, resume)
        capture = load_capture(spec.capture, allow_outside_paths=spec.allow_outside_paths)
        plan = make_plan(capture, run_dir, preset=preset, resolution=resolution, device=spec.device,
                         overrides=spec.overrides)
        if not plan.fits_memory:
            raise Failure(f"the estimated peak memory ({plan.estimate.peak_mb:,.0f} MB) exceeds {plan.over_memory()} "
                          f"on {socket.gethostname()}",
                          "a lower --resolution, or nodes with more memory")
        t = time.perf_counter()
        reconstruct(capture, run_dir, plan.cfg, resume=resume, progress=False, plan_text=format_plan(plan),
                    allow_outside_paths=spec.allow_outside_paths, report=False,
                    on_stage=lambda text: status.set(text))
        timings["reconstruct"] = time.perf_counter() - t
    metrics = RunMetrics.read(run_dir / "metrics.json")
    device = metrics.device
    report_json = run_dir / "eval" / "report.json"
    if not report_json.is_file():
        status.set("evaluating")
        t = time.perf_counter()
        evaluate_run(run_dir, spec.capture, device=device, progress=False, allow_outside_paths=spec.allow_outside_paths)
        timings["evaluate"] = time.perf_counter() - t
    if not (run_dir / "report.html").is_file() or not finished:
        from polarface.report.page import write_report

        status.set("writing the report")
        write_report(run_dir, spec.capture)
    means = EvalReport.read(report_json).means.to_json()
    out.update(metrics={
        "device": device, "texture_resolution": metrics.texture_resolution,
        "total_iterations": metrics.total_iterations,
        "reconstruct_seconds_last_session": metrics.seconds_this_session,
        "peak_rss_mb": metrics.peak_rss_mb, "cuda_peak_mb": metrics.cuda_peak_mb,
        "roughness_blend": metrics.roughness_blend,
        "held_out": means,
    }, timings=timings)
    return out


def is_complete(run_dir: Path) -> bool:
    """A run the batch need not touch again: reconstructed, evaluated, reported."""
    run_dir = Path(run_dir)
    return ((run_dir / run_state.DONE).is_file() and (run_dir / "eval" / "report.json").is_file()
            and (run_dir / "report.html").is_file())


# --------------------------------------------------------------------------------- the Ray side


def _owner_gone(host: str, pid: int) -> bool:
    """Inside a task: is process `pid` on Ray node `host` dead? A node Ray lists as dead (or not at all)
    holds no live process; on a live node a zero-CPU task pinned to it looks."""
    ray = _ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    nodes = [n for n in ray.nodes() if n.get("NodeManagerHostname") == host]
    alive = [n for n in nodes if n.get("Alive")]
    if not alive:
        return bool(nodes)  # known and dead: gone; never seen: cannot tell (keep the lock)
    probe = ray.remote(num_cpus=0)(pid_alive).options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(alive[0]["NodeID"], soft=False))
    return not ray.get(probe.remote(pid), timeout=60)


def _task(spec: RunSpec) -> dict:
    return run_capture(spec, owner_gone=_owner_gone)


def _sees(path: str) -> bool:
    return Path(path).is_file()


def storage_check(root: Path) -> tuple[bool, str]:
    """Whether every alive node sees ROOT (a probe file written here, looked for by a zero-CPU task on
    each node). One node that is this machine: shared by definition, no task."""
    ray = _ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    nodes = [n for n in ray.nodes() if n.get("Alive")]
    me = socket.gethostname()
    if all(n.get("NodeManagerHostname") == me for n in nodes):
        return True, f"{len(nodes)} node (this machine): {root} is local to it"
    probe = root / f".batch-probe-{uuid.uuid4().hex}"
    probe.write_text("probe\n")
    try:
        fn = ray.remote(num_cpus=0)(_sees)
        refs = [fn.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                .remote(str(probe)) for n in nodes]
        seen = ray.get(refs, timeout=120)
    finally:
        probe.unlink(missing_ok=True)
    blind = [n.get("NodeManagerHostname") or n.get("NodeManagerAddress") for n, s in zip(nodes, seen) if not s]
    if not blind:
        return True, f"{len(nodes)} nodes, all see {root} (shared storage)"
    return False, (f"{root} is NOT shared: {len(blind)} of {len(nodes)} nodes ({', '.join(map(str, blind[:5]))}) "
                   "do not see it; runs placed there write their run directories on that node, progress shows only "
                   "queued / done / failed and a retried task cannot resume on another node (docs/scale.md)")


@dataclass
class BatchOptions:
    preset: str = "auto"
    resolution: int | str = "auto"
    device: str = "auto"
    overrides: dict = field(default_factory=dict)
    allow_outside_paths: bool = False
    address: str | None = None
    gpus_per_run: float | str = "auto"
    cpus_per_run: float = 1.0
    max_retries: int = 3
    num_cpus: int | None = None  # the local instance's CPUs (default: all)
    object_store_mb: int = LOCAL_OBJECT_STORE_MB
    poll_seconds: float = 0.5


def _connect(ray, opts: BatchOptions) -> tuple[bool, str]:
    """Connect; returns (whether this call started Ray and must stop it, a line saying where)."""
    if ray.is_initialized():
        return False, "Ray: the instance already connected in this process"
    quiet = {"log_to_driver": False, "logging_level": "warning"}
    address = opts.address or os.environ.get("RAY_ADDRESS")  # ray.init() itself would join RAY_ADDRESS
    if address:
        try:
            ray.init(address=address, **quiet)
        except ConnectionError as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise Failure(f"cannot join the Ray cluster at {address}: {first}",
                          "start it with `ray start --head` (docs/scale.md), check the address, or leave out --address "
                          "to start a local Ray instance") from None
        return True, f"Ray: joined the cluster at {address}"
    ray.init(num_cpus=opts.num_cpus, object_store_memory=opts.object_store_mb * 2**20, include_dashboard=False,
             **quiet)
    return True, f"Ray: started a local instance ({int(ray.cluster_resources().get('CPU', 0))} CPUs)"


def _line(name: str, text: str) -> str:
    return f"{name}: {text}"


def run_batch(captures, root, opts: BatchOptions | None = None, *, echo=print) -> dict:
    """Run every capture (paths / patterns / .txt lists) into ROOT/<name>/ as Ray tasks; prints one line per
    capture and stage change through `echo`; writes and returns ROOT/batch.json's content."""
    opts = opts or BatchOptions()
    ray = _ray()
    root = Path(root).absolute()
    caps = expand_captures(captures)
    names = run_names(caps)
    root.mkdir(parents=True, exist_ok=True)
    batch_path = root / BATCH_JSON
    previous = {}
    try:
        previous = {e["name"]: e for e in json.loads(batch_path.read_text(encoding="utf-8")).get("runs", [])}
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        pass
    t0, started = time.perf_counter(), time.time()
    entries: dict[str, dict] = {}
    pending: dict = {}
    gpus, storage = opts.gpus_per_run, ""
    owned, where = _connect(ray, opts)
    try:
        echo(where)
        shared, storage = storage_check(root)
        echo(("storage: " if shared else "warning: ") + storage)
        gpus = opts.gpus_per_run
        if gpus == "auto":
            gpus = 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
        remote = ray.remote(_task).options(num_cpus=opts.cpus_per_run, num_gpus=gpus, max_retries=opts.max_retries,
                                           retry_exceptions=False)
        threads = max(1, int(opts.cpus_per_run)) if opts.cpus_per_run else None
        # a task without a GPU from Ray does not take one of the node's anyway
        device = "cpu" if not gpus and opts.device == "auto" else opts.device
        last_seen: dict[str, tuple] = {}
        for cap, name in zip(caps, names):
            run_dir, state_dir = root / name, root / STATE_DIR / name
            entry = {"name": name, "capture": str(cap), "run_dir": str(run_dir)}
            if is_complete(run_dir) and previous.get(name, {}).get("status") == "done":
                entries[name] = {**previous[name], **entry, "this_batch": False}
                echo(_line(name, "done (in an earlier batch)"))
                continue
            spec = RunSpec(str(cap), str(run_dir), str(state_dir), opts.preset, opts.resolution, device,
                           dict(opts.overrides), opts.allow_outside_paths, threads)
            entries[name] = {**entry, "status": "queued"}
            pending[remote.remote(spec)] = name
            echo(_line(name, "queued"))
        _write_batch(batch_path, root, entries, opts, gpus, storage)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=opts.poll_seconds)
            for name in pending.values():
                _echo_stage(name, root / STATE_DIR / name, last_seen, echo, started)
            for ref in ready:
                name = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as e:  # noqa: BLE001 - retries exhausted, a lost node, a task that could not start
                    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                    res = {"status": "failed", "reason": f"{type(e).__name__}: {first[:300]}", "error": "ray"}
                entries[name] = {**entries[name], **res, "this_batch": True}
                _echo_stage(name, root / STATE_DIR / name, last_seen, echo, started)
                echo(_line(name, "done" + _brief(res) if res["status"] == "done"
                           else f"{res['status']}: {res.get('reason')}"))
                _write_batch(batch_path, root, entries, opts, gpus, storage)
    except KeyboardInterrupt:
        for ref in list(pending):
            ray.cancel(ref, force=True)
        for name in pending.values():
            entries[name]["status"] = "stopped"
        _write_batch(batch_path, root, entries, opts, gpus, storage)
        raise
    finally:
        if owned:
            ray.shutdown()
    doc = _write_batch(batch_path, root, entries, opts, gpus, storage, seconds=time.perf_counter() - t0)
    for row in format_table(doc).splitlines():
        echo(row)
    return doc


def _brief(res: dict) -> str:
    m = (res.get("metrics") or {}).get("held_out", {}).get("all") or {}
    psnr = f", held-out PSNR {m['psnr']:.2f} dB" if isinstance(m.get("psnr"), int | float) else ""
    return f" ({res.get('seconds', 0):.1f} s{psnr})"


def _echo_stage(name: str, state_dir: Path, last_seen: dict, echo, started: float) -> None:
    s = read_status(state_dir)
    if not s or s.get("state") in TERMINAL or s.get("updated", 0) < started - 1.0:
        return  # no status (yet, or ROOT not shared), a final one (the result says it), or one from before this batch
    starts, seen = s.get("starts"), last_seen.get(name)
    if seen and seen[0] != starts:
        echo(_line(name, f"worker lost; retried (start {starts} on {s.get('host')})"))
    after = seen[1] if seen and seen[0] == starts else 0
    recent = s.get("recent") if isinstance(s.get("recent"), list) else [[s.get("seq", 1), s.get("stage")]]
    for item in recent:
        if isinstance(item, list) and len(item) == 2 and isinstance(item[0], int) and item[0] > after:
            echo(_line(name, str(item[1])))
            after = item[0]
    last_seen[name] = (starts, after)


def _write_batch(path: Path, root: Path, entries: dict, opts: BatchOptions, gpus, storage: str,
                 seconds: float | None = None) -> dict:
    doc = {"format": BATCH_FORMAT, "root": str(root), "storage": storage,
           "options": {**{k: v for k, v in asdict(opts).items() if k not in ("poll_seconds",)}, "gpus_per_run": gpus},
           "runs": list(entries.values())}
    if seconds is not None:
        doc["seconds"] = seconds
    write_json_atomic(path, doc)
    return doc


def format_table(doc: dict) -> str:
    """The summary table: one row per capture."""
    rows = [("run", "status", "seconds", "PSNR dB", "SSIM", "FLIP", "note")]
    for e in doc["runs"]:
        m = ((e.get("metrics") or {}).get("held_out") or {}).get("all") or {}

        def num(k, spec, m=m):
            v = m.get(k)
            return format(v, spec) if isinstance(v, int | float) else "-"
        note = e.get("reason") or ("earlier batch" if e.get("this_batch") is False else "")
        if e.get("resumed_from"):
            r = e["resumed_from"]
            note = f"resumed at phase {r['phase']} level {r['level']} iteration {r['iteration']}"
        secs = e.get("seconds")
        rows.append((e["name"], e.get("status", "?"), f"{secs:.1f}" if isinstance(secs, int | float) else "-",
                     num("psnr", ".2f"), num("ssim", ".4f"), num("flip", ".4f"), note))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:-1], widths)) + "  " + r[-1] for r in rows]
    done = sum(e.get("status") == "done" for e in doc["runs"])
    lines.append(f"{done} of {len(doc['runs'])} done; {doc['root']}/{BATCH_JSON}")
    return "\n".join(line.rstrip() for line in lines)
