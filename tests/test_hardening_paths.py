"""Hardening (issue 30, part A; docs/reliability.md): a run directory from someone else cannot aim our
writes (a symlinked lock or folder), exports and reports are never truncated under their names, `render`
never writes into a capture, a stale lock of a reused pid is taken over, and what an interrupted run
leaves (an early run directory, `.partial` files, a half `frames` folder, a hostile cache header) does
not block the next one. Each test builds the hostile file or state itself."""

from __future__ import annotations

import errno
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from polarface.cli import main
from polarface.errors import InputError
from polarface.io.images import write_png
from polarface.io.run_lock import LOCK_NAME, RunDirBusy, claim_run_dir

SMOKE = ["--preset", "smoke", "--resolution", "64", "--max-iterations", "20", "--checkpoint-minutes", "0"]


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "unexpected" not in err and "Traceback" not in err, err
    return lines[0]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture
def sleeper():
    """A live process that is not polarface (it started now)."""
    p = subprocess.Popen(["sleep", "60"])
    yield p
    p.kill()
    p.wait()


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _copy_run(smoke_run: Path, tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    (run / LOCK_NAME).unlink(missing_ok=True)
    return run


# ------------------------------------------------------------------------------ 1: the lock is no link


def test_run_lock_refuses_a_symlink_or_a_file_that_is_not_regular(tmp_path):
    run = tmp_path / "r1"
    run.mkdir()
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    (run / LOCK_NAME).symlink_to(victim)
    with pytest.raises(InputError, match="symbolic link") as e, claim_run_dir(run):
        pass
    assert str(run / LOCK_NAME) in str(e.value) and "\n" not in str(e.value)
    assert victim.read_text() == "precious\n"
    (run / LOCK_NAME).unlink()
    os.mkfifo(run / LOCK_NAME)  # not a regular file either
    with pytest.raises(InputError, match="not a regular file"), claim_run_dir(run):
        pass


def test_reconstruct_and_resume_never_write_through_a_symlinked_lock(synthetic_tiny_capture, tmp_path, capsys):
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    for extra in ([], ["--resume"]):
        run = tmp_path / f"r{len(extra)}"
        run.mkdir()
        (run / LOCK_NAME).symlink_to(victim)
        rc = main(["reconstruct", str(synthetic_tiny_capture), "--out", str(run), "--quiet", *SMOKE, *extra])
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and LOCK_NAME in line and "symbolic link" in line, line
        assert victim.read_text() == "precious\n"


# --------------------------------------------------------------- 2: run-directory folders are no links


def test_write_textures_refuses_a_symlinked_textures_folder(tmp_path):
    from polarface.rundir import write_textures

    run, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    run.mkdir()
    elsewhere.mkdir()
    (run / "textures").symlink_to(elsewhere)
    with pytest.raises(InputError, match="symbolic link") as e:
        write_textures(run, {"diffuse_albedo": np.zeros((4, 4, 3), np.float32)})
    assert str(run / "textures") in str(e.value)
    assert list(elsewhere.iterdir()) == []


def test_report_with_a_symlinked_eval_folder_writes_nothing_there(smoke_run, synthetic_tiny_capture, tmp_path,
                                                                   capsys):
    run = _copy_run(smoke_run, tmp_path)
    shutil.rmtree(run / "eval", ignore_errors=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (run / "eval").symlink_to(elsewhere)
    rc = main(["report", str(run), "--capture", str(synthetic_tiny_capture)])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and str(run / "eval") in line and "symbolic link" in line, line
    assert list(elsewhere.iterdir()) == []


def test_resume_with_a_symlinked_textures_folder_rewrites_nothing_there(smoke_run, synthetic_tiny_capture, tmp_path):
    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct

    run = _copy_run(smoke_run, tmp_path)
    elsewhere = tmp_path / "elsewhere"
    shutil.move(run / "textures", elsewhere)
    (run / "textures").symlink_to(elsewhere)
    before = _snapshot(elsewhere)
    stamps = {p.name: p.stat().st_mtime_ns for p in elsewhere.iterdir()}
    with pytest.raises(InputError, match="symbolic link") as e:
        reconstruct(synthetic_tiny_capture, run, make_config("smoke"), resume=True, progress=False)
    assert str(run / "textures") in str(e.value)
    assert _snapshot(elsewhere) == before
    assert {p.name: p.stat().st_mtime_ns for p in elsewhere.iterdir()} == stamps


# ------------------------------------------------------------------------------ 4: export is atomic


def _fail_half(write):
    """A writer that stores half of what `write(path)` would, then fails as a full disk does."""
    def fake(path):
        write(path)
        data = Path(path).read_bytes()
        Path(path).write_bytes(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")
    return fake


@pytest.mark.parametrize("fmt", ["glb", "gltf", "usd", "obj"])
def test_an_export_that_fails_midway_keeps_the_previous_export(fmt, synthetic_tiny_capture, tmp_path, monkeypatch,
                                                                capsys):
    run = synthetic_tiny_capture / "ground_truth"
    folder = tmp_path / "export"
    out = folder / {"glb": "head.glb", "gltf": "head.gltf", "usd": "head.usdc", "obj": "head.obj"}[fmt]
    assert main(["export", str(run), "--format", fmt, "--out", str(out)]) == 0
    capsys.readouterr()
    before = _snapshot(folder)
    if fmt in ("glb", "gltf"):  # the main file's write stores half its bytes, then the disk is full
        import pygltflib

        name = "save_binary" if fmt == "glb" else "save_json"
        real = getattr(pygltflib.GLTF2, name)
        monkeypatch.setattr(pygltflib.GLTF2, name, lambda self, path: _fail_half(lambda p: real(self, p))(path))
    elif fmt == "obj":
        import polarface.export.obj as obj_export

        real = obj_export.write_obj
        monkeypatch.setattr(obj_export, "write_obj", lambda path, *a, **k: _fail_half(
            lambda p: real(p, *a, **k))(path))
    else:  # the writer stops after the stage was created (killed midway)
        import polarface.export.usd as usd_export

        class Dies:
            @staticmethod
            def Apply(prim):
                raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(usd_export.UsdShade, "MaterialBindingAPI", Dies)
    # a different export (other resolution) over the first: every file would change
    rc = main(["export", str(run), "--format", fmt, "--out", str(out), "--resolution", "16"])
    line = _one_line(capsys.readouterr().err)
    assert rc == 3 and "No space left" in line and str(folder) in line, line
    assert _snapshot(folder) == before  # the previous export, whole; no temporary file left
    assert not [p for p in folder.rglob("*") if "partial" in p.name]


# ---------------------------------------------------------------------------- 5: render and captures


def _request(root: Path, capture: Path, names: list[str]) -> Path:
    doc = json.loads((capture / "capture.json").read_text())
    doc["frames"] = [{**doc["frames"][0], "file_path": n} for n in names]
    doc.pop("mesh", None)
    doc["light"].pop("attenuation_map", None)  # a request needs no file beside it
    root.mkdir(parents=True, exist_ok=True)
    (root / "req.json").write_text(json.dumps(doc))
    return root / "req.json"


def test_render_refuses_an_out_folder_inside_a_capture(synthetic_tiny_capture, tmp_path, capsys):
    cap = tmp_path / "cap"  # a capture folder; the request (its frame named as a captured one) lies elsewhere
    req = _request(tmp_path / "req", synthetic_tiny_capture, ["images/cross_video_0000.png"])
    shutil.copy(synthetic_tiny_capture / "capture.json", (cap / "images").mkdir(parents=True) or cap)
    frame = cap / "images" / "cross_video_0000.png"
    write_png(frame, np.full((4, 4, 3), 0.5, np.float32), bits=8)
    before = frame.read_bytes()
    rc = main(["render", str(synthetic_tiny_capture / "ground_truth"), "--cameras", str(req), "--out",
               str(cap / "images"), "--quiet"])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "inside the capture folder" in line, line
    assert frame.read_bytes() == before and sorted(p.name for p in (cap / "images").iterdir()) == [frame.name]


def test_render_refuses_two_request_frames_of_one_stem(synthetic_tiny_capture, tmp_path, capsys):
    req = _request(tmp_path / "req", synthetic_tiny_capture, ["a/view.png", "b/view.png"])
    out = tmp_path / "renders"
    rc = main(["render", str(synthetic_tiny_capture / "ground_truth"), "--cameras", str(req), "--out", str(out),
               "--quiet"])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "a/view.png" in line and "b/view.png" in line, line
    assert not out.exists() or not any(out.iterdir())


def test_evaluate_refuses_a_request_with_two_frames_of_one_stem_before_rendering(synthetic_tiny_capture, tmp_path,
                                                                                   capsys):
    """evaluate --requests renders each request frame to <stem>.exr/.png as render does: the same refusal,
    before anything (held-out frames included) is rendered."""
    req = _request(tmp_path / "req", synthetic_tiny_capture, ["a/view.png", "b/view.png"])
    out = tmp_path / "eval"
    rc = main(["evaluate", str(synthetic_tiny_capture / "ground_truth"), str(synthetic_tiny_capture),
               "--out", str(out), "--requests", str(req), "--quiet"])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and "a/view.png" in line and "b/view.png" in line, line
    assert not out.exists() or not any(out.iterdir())


# ----------------------------------------------------------------------- 6: report.html is atomic


def test_a_full_disk_while_writing_the_report_keeps_the_previous_one(smoke_run, tmp_path):
    from polarface.report.page import write_report

    run = _copy_run(smoke_run, tmp_path)
    assert (run / "DONE").is_file()
    old = (run / "report.html").read_bytes()
    limit = len(old) // 2  # a file may not grow past this: the page's write fails midway (EFBIG), as a full disk
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        with pytest.raises(OSError) as e:
            write_report(run)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)
    assert e.value.errno == errno.EFBIG and "report.html" in str(e.value.filename)
    assert (run / "report.html").read_bytes() == old  # a DONE run never shows a truncated report
    assert not [p for p in run.iterdir() if "partial" in p.name]


# -------------------------------------------------------------------- 7: a stale lock of a reused pid


def test_a_lock_whose_pid_now_belongs_to_a_later_process_is_taken_over(tmp_path, sleeper):
    run = tmp_path / "run"
    run.mkdir()
    rec = {"host": socket.gethostname(), "pid": sleeper.pid, "started": time.time() - 3 * 86400}
    (run / LOCK_NAME).write_text(json.dumps(rec))  # three days old; the pid is alive, but a process of today
    with claim_run_dir(run) as me:
        assert json.loads((run / LOCK_NAME).read_text())["pid"] == me.pid
    (run / LOCK_NAME).write_text(json.dumps({**rec, "started": time.time()}))  # recorded by that very process
    with pytest.raises(RunDirBusy, match=f"pid {sleeper.pid} ") as e, claim_run_dir(run):
        pass
    assert f"delete {run / LOCK_NAME}" in str(e.value) and "\n" not in str(e.value)  # how to clear it


# -------------------------------------------------------------- 11: leftovers after an interruption


def test_resume_of_a_run_killed_before_its_directory_or_checkpoint_existed_starts_again(tmp_path):
    from polarface.config import make_config
    from polarface.jobs.reconstruct import check_run_dir

    cfg = make_config("smoke")
    assert check_run_dir(tmp_path / "never_made", cfg, resume=True) is None  # killed before the mkdir
    (tmp_path / "empty").mkdir()
    assert check_run_dir(tmp_path / "empty", cfg, resume=True) is None
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="no checkpoint"):  # not a run's early files: not ours to start over
        check_run_dir(tmp_path / "foreign", cfg, resume=True)


def test_resume_removes_the_partial_files_of_dead_writers(smoke_run, synthetic_tiny_capture, tmp_path, sleeper,
                                                         capsys):
    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct

    run = _copy_run(smoke_run, tmp_path)
    dead = run / "textures" / f".specular_gain.exr.{_dead_pid()}.partial"
    live = run / "textures" / f".normal.exr.{sleeper.pid}.partial"
    for p in (dead, live):
        p.write_bytes(b"half")
    reconstruct(synthetic_tiny_capture, run, make_config("smoke"), resume=True, progress=False, report=False)
    assert not dead.exists()  # SIGKILLed writer's leftover: removed
    assert live.exists()  # a living process's: its business


def test_frames_interrupted_then_run_again(tmp_path, monkeypatch):
    import polarface.ingest.extract_frames as ef

    inputs = tmp_path / "in"
    inputs.mkdir()
    for n in ("a", "b"):
        write_png(inputs / f"{n}.png", np.full((6, 8, 3), 0.5, np.float32), bits=8)
    out = tmp_path / "frames"
    real = ef.write_sidecar
    monkeypatch.setattr(ef, "write_sidecar", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        ef.extract_frames([inputs / "a.png", inputs / "b.png"], out, log=lambda _: None)
    assert not out.exists() or not any(out.iterdir())  # no half folder under the name
    monkeypatch.setattr(ef, "write_sidecar", real)
    left = tmp_path / f".frames.{_dead_pid()}.partial"  # what a SIGKILLed `frames` leaves (docs/capture.md)
    left.mkdir()
    (left / "a.png").write_bytes(b"half")
    entries = ef.extract_frames([inputs / "a.png", inputs / "b.png"], out, log=lambda _: None)
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "b.png", "frames.json"] and len(entries) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "in"]  # nothing left beside it


def test_a_cache_header_claiming_too_many_records_is_cast_again(synthetic_tiny_capture, tmp_path):
    from polarface.geometry.capture_geometry import load_capture
    from polarface.geometry.capture_records import build_capture_records
    from polarface.geometry.records import RECORD_DTYPE

    capture = load_capture(synthetic_tiny_capture)
    ids = [f.index for f in capture.frames if f.split == "train"][:1]
    cache = tmp_path / "cache"
    first = build_capture_records(capture, ids, cache_dir=cache, progress=False)
    (npy,) = cache.glob("*.npy")
    with open(npy, "wb") as f:  # a header claiming 10^13 records (218 TiB), a few bytes of data
        np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(RECORD_DTYPE),
                                                 "fortran_order": False, "shape": (10**13,)})
        f.write(b"\0" * 64)
    again = build_capture_records(capture, ids, cache_dir=cache, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(again.fields().values(), first.fields().values()))
    assert np.load(npy).shape == (len(first),)  # cast again and stored again
