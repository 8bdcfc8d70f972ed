"""Nothing lost, nobody let in (docs/reliability.md): hostile checkpoints, concurrent writers, image and
mesh bombs, escaping paths, unfinished run directories. The interruption tests (SIGKILL / SIGTERM /
full disk on real runs) are in test_interruptions.py; the property-based fuzzer in test_fuzz_inputs.py."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from polarface.capture.frame_images import load_frame_image
from polarface.capture.manifest import load_manifest
from polarface.cli import main
from polarface.errors import InputError
from polarface.geometry.capture_geometry import load_capture
from polarface.io.image_header import MAX_IMAGE_PIXELS, read_image_header
from polarface.io.images import read_image, write_exr, write_png
from polarface.io.meshes import load_mesh
from polarface.io.run_lock import LOCK_NAME, RunDirBusy, claim_run_dir
from polarface.optim.checkpoint import load_checkpoint, save_checkpoint

REPO = Path(__file__).resolve().parents[1]
W, H = 8, 6
QUAD_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n"


def _capture(root: Path, **frame_overrides) -> Path:
    """A valid one-frame capture; `frame_overrides` replace keys of its frame."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "mesh.obj").write_text(QUAD_OBJ)
    write_png(root / "images/f0.png", np.full((H, W, 3), 0.5, np.float32), bits=8)
    m = np.eye(4)
    m[2, 3] = 3.0
    frame = {"file_path": "images/f0.png", "transform_matrix": m.tolist(), "polarization": "cross",
             **frame_overrides}
    doc = {"format": "polarface-capture/1", "mesh": "mesh.obj", "fl_x": 10.0, "w": W, "h": H, "scene_scale": 1.0,
           "frames": [frame]}
    (root / "capture.json").write_text(json.dumps(doc))
    return root / "capture.json"


# ------------------------------------------------------------------------------------------ no pickle


class _Payload:
    """Unpickling this creates the file `marker` (stands for any code an attacker would run)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickle_bearing_checkpoint_is_refused_and_its_payload_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    ckpt = tmp_path / "run" / "checkpoints" / "latest.pt"
    ckpt.parent.mkdir(parents=True)
    torch.save({"config": {}, "phase": 0, "x": _Payload(marker)}, ckpt)
    with pytest.raises(InputError, match="refused.*could run code") as e:
        load_checkpoint(ckpt)
    assert str(ckpt) in str(e.value) and "\n" not in str(e.value)
    assert not marker.exists()


def test_reconstruct_resume_and_cli_refuse_a_pickle_checkpoint(tmp_path, capsys):
    cap = _capture(tmp_path / "cap")
    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    torch.save({"config": {}, "x": _Payload(marker)}, run / "checkpoints" / "latest.pt")
    rc = main(["reconstruct", str(cap), "--out", str(run), "--preset", "smoke", "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "refused" in err and len(err.strip().splitlines()) == 1, err
    assert not marker.exists()


def test_checkpoint_round_trip_keeps_tensors_numbers_and_numpy(tmp_path):
    p = tmp_path / "c.pt"
    opt = torch.optim.Adam([torch.nn.Parameter(torch.ones(3))])
    payload = {"config": {"a": [1, 2.5, "x", None, True]}, "t": torch.arange(4.0),
               "evidence": np.linspace(0, 1, 6, dtype=np.float32).reshape(2, 3), "opt": opt.state_dict(),
               "gen": torch.Generator().get_state(), "hist": [0.5, 0.25]}
    save_checkpoint(p, payload)
    got = load_checkpoint(p)
    assert got["config"] == payload["config"] and got["hist"] == payload["hist"]
    np.testing.assert_array_equal(got["evidence"].numpy(), payload["evidence"])
    assert torch.equal(got["gen"], payload["gen"])
    assert not list(tmp_path.glob("*.tmp"))


def test_no_pickle_anywhere_in_the_package():
    """Every loader of the package refuses pickles: no weights_only=False, no allow_pickle=True, no
    pickle.load, and every np.load passes allow_pickle=False."""
    for py in (REPO / "polarface").rglob("*.py"):
        src = py.read_text()
        assert "weights_only=False" not in src, py
        assert "allow_pickle=True" not in src, py
        assert not re.search(r"pickle\.loads?\(", src), py
        for call in re.findall(r"np\.load\([^)]*\)", src):
            assert "allow_pickle=False" in call, (py, call)
        for call in re.findall(r"torch\.load\([^)]*\)", src):
            assert "weights_only=True" in call, (py, call)


# ------------------------------------------------------------------------------------------ run lock


def test_second_writer_is_refused_with_the_owner_named(tmp_path):
    run = tmp_path / "run"
    with claim_run_dir(run) as me:
        rec = json.loads((run / LOCK_NAME).read_text())
        assert rec["pid"] == os.getpid() and rec["host"] == socket.gethostname()
        with pytest.raises(RunDirBusy, match=f"pid {os.getpid()} on host {re.escape(socket.gethostname())}") as e, claim_run_dir(run):
            pass
        assert e.value.owner == me
    assert not (run / LOCK_NAME).exists()  # released
    with claim_run_dir(run):  # and claimable again
        pass


_HOLDER = textwrap.dedent("""
    import sys, time
    from polarface.io.run_lock import claim_run_dir
    with claim_run_dir(sys.argv[1]):
        print("claimed", flush=True)
        time.sleep(120)
""")


def test_other_process_holds_it_then_dies_and_its_lock_is_taken_over(tmp_path):
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "claimed"
        with pytest.raises(RunDirBusy, match=f"pid {p.pid} "), claim_run_dir(run):
            pass
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert json.loads((run / LOCK_NAME).read_text())["pid"] == p.pid  # the dead owner's lock file stays
    with claim_run_dir(run):  # ... and is taken over
        assert json.loads((run / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_recorded_owner_rules_when_flock_is_free(tmp_path):
    """A lock file without a held flock (a filesystem where flock does nothing, or a crash): a dead pid
    on this host is taken over, a live one or another host's is respected."""
    run = tmp_path / "run"
    run.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    rec = {"host": socket.gethostname(), "pid": dead.pid, "started": time.time() - 60}
    (run / LOCK_NAME).write_text(json.dumps(rec))
    with claim_run_dir(run):
        pass
    (run / LOCK_NAME).write_text(json.dumps({**rec, "pid": os.getppid(), "started": time.time()}))  # alive (and
    # recorded after it started, as an owner does: a start before its process's is a reused pid, test_hardening_paths)
    with pytest.raises(RunDirBusy, match=f"pid {os.getppid()} "), claim_run_dir(run):
        pass
    (run / LOCK_NAME).write_text(json.dumps({**rec, "host": "elsewhere.example"}))
    with pytest.raises(RunDirBusy, match="elsewhere.example.*if it is gone, delete"), claim_run_dir(run):
        pass


def test_reconstruct_refuses_a_claimed_run_dir(tmp_path, capsys):
    cap = _capture(tmp_path / "cap")
    run = tmp_path / "run"
    with claim_run_dir(run):
        rc = main(["reconstruct", str(cap), "--out", str(run), "--preset", "smoke", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and f"in use by pid {os.getpid()}" in err and len(err.strip().splitlines()) == 1, err


# --------------------------------------------------------------------------------- image and mesh bombs


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _png_bomb(path: Path, width: int, height: int, rows: int) -> None:
    """A valid-looking 8-bit grey PNG announcing width x height, with `rows` rows of zeros compressed."""
    comp = zlib.compressobj(9)
    row = b"\0" * (width + 1)
    idat = b"".join(comp.compress(row) for _ in range(rows)) + comp.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b""))


def _exr_bomb(path: Path, side: int) -> None:
    """A real EXR whose header's dataWindow/displayWindow are patched to side x side."""
    write_exr(path, np.zeros((4, 4, 3), np.float32))
    data = bytearray(path.read_bytes())
    for name in (b"dataWindow", b"displayWindow"):
        at = data.index(name + b"\0box2i\0") + len(name) + 7 + 4
        data[at:at + 16] = struct.pack("<iiii", 0, 0, side - 1, side - 1)
    path.write_bytes(bytes(data))


_RSS_PROBE = textwrap.dedent("""
    import sys
    from polarface.errors import InputError
    from polarface.io.images import read_image
    from polarface.peak_memory import peak_rss_mb
    before = peak_rss_mb()
    try:
        read_image(sys.argv[1])
        print("decoded")
    except InputError as e:
        print("refused", e)
    print(peak_rss_mb() - before)
""")


@pytest.mark.parametrize("kind", ["png_100000", "png_20000_full", "exr_100000"])
def test_oversized_image_header_refused_without_allocating(tmp_path, kind):
    path = tmp_path / ("bomb.exr" if kind.startswith("exr") else "bomb.png")
    if kind == "png_100000":
        _png_bomb(path, 100_000, 100_000, rows=64)
    elif kind == "png_20000_full":  # 400 MB of pixels (1.6 GB as float32) in ~400 kB: every row present
        _png_bomb(path, 20_000, 20_000, rows=20_000)
    else:
        _exr_bomb(path, 100_000)
    assert path.stat().st_size < 2_000_000
    hdr = read_image_header(path)
    assert hdr is not None and hdr.width * hdr.height > MAX_IMAGE_PIXELS
    out = subprocess.run([sys.executable, "-c", _RSS_PROBE, str(path)], capture_output=True, text=True, timeout=120, check=False,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines = out.stdout.strip().splitlines()
    assert out.returncode == 0 and lines[0].startswith("refused") and "too large" in lines[0], out
    assert float(lines[-1]) < 64.0, f"peak RSS grew by {lines[-1]} MB while refusing {kind}"


def test_frame_image_size_checked_against_the_manifest_before_decoding(tmp_path, monkeypatch):
    cap = _capture(tmp_path / "cap")
    _png_bomb(tmp_path / "cap/images/f0.png", 4000, 3000, rows=1)  # a plausible photo size, w/h say 8x6
    m = load_manifest(cap)
    from polarface.io import images

    def no_decode(*a, **k):
        raise AssertionError("decoded although the header disagrees with the manifest")
    monkeypatch.setattr(images, "_read_png", no_decode)
    with pytest.raises(InputError, match=r"4000x3000 but the manifest says w=8, h=6") as e:
        load_frame_image(m, m.frames[0])
    assert e.value.frame == 0 and e.value.key == "file_path"


def test_run_dir_textures_must_match_the_albedo_header(tmp_path):
    from polarface.rundir import read_textures
    t = tmp_path / "run" / "textures"
    write_exr(t / "diffuse_albedo.exr", np.zeros((8, 8, 3), np.float32))
    _exr_bomb(t / "specular_gain.exr", 50_000)
    write_exr(t / "normal.exr", np.zeros((8, 8, 3), np.float32))
    with pytest.raises(InputError, match=r"specular_gain\.exr.*50000x50000 but the albedo is w=8, h=8"):
        read_textures(tmp_path / "run")


def test_mesh_counts_limited_before_parsing(tmp_path):
    ply = tmp_path / "bomb.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    b"property float z\nelement face 1000000000000\nproperty list uchar int vertex_indices\n"
                    b"end_header\n" + b"\0" * 36)
    with pytest.raises(InputError, match=r"bomb\.ply.*'face' element count 1000000000000 exceeds the limit"):
        load_mesh(ply)
    gltf = tmp_path / "bomb.gltf"
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}}]}],
           "accessors": [{"componentType": 5126, "type": "VEC3", "count": 10**12},
                         {"componentType": 5126, "type": "VEC2", "count": 10**12}]}
    gltf.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"bomb\.gltf.*accessor 0 count"):
        load_mesh(gltf)


# -------------------------------------------------------------------------------------- escaping paths


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink"])
def test_paths_escaping_the_capture_folder_are_refused_unless_allowed(tmp_path, how):
    outside = tmp_path / "outside.png"
    write_png(outside, np.full((H, W, 3), 0.5, np.float32), bits=8)
    root = tmp_path / "cap"
    if how == "symlink":
        root.mkdir()
        (root / "link.png").symlink_to(outside)
        value = "link.png"
    else:
        value = "../outside.png" if how == "dotdot" else str(outside)
    cap = _capture(root, file_path=value)
    with pytest.raises(InputError, match=r"leads outside the capture folder") as e:
        load_manifest(cap)
    assert e.value.key == "file_path" and e.value.frame == 0
    m = load_manifest(cap, allow_outside_paths=True)
    assert m.frames[0].file_path == outside.resolve()


def test_mesh_and_attenuation_paths_escaping_are_refused(tmp_path):
    (tmp_path / "m.obj").write_text(QUAD_OBJ)
    cap = _capture(tmp_path / "cap")
    doc = json.loads(cap.read_text())
    doc["mesh"] = "../m.obj"
    cap.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="key 'mesh'.*leads outside"):
        load_capture(cap)
    doc["mesh"] = "mesh.obj"
    doc["light"] = {"attenuation_map": "/etc/hostname"}
    cap.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="key 'attenuation_map'.*leads outside"):
        load_capture(cap)


def test_cli_refuses_outside_paths_and_outputs_inside_the_capture(tmp_path, capsys):
    write_png(tmp_path / "outside.png", np.full((H, W, 3), 0.5, np.float32), bits=8)
    cap = _capture(tmp_path / "cap", file_path="../outside.png")
    rc = main(["reconstruct", str(cap), "--out", str(tmp_path / "run"), "--preset", "smoke", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "leads outside the capture folder" in err and len(err.strip().splitlines()) == 1, err
    cap2 = _capture(tmp_path / "cap2")
    before = sorted(p.relative_to(cap2.parent) for p in cap2.parent.rglob("*"))
    rc = main(["reconstruct", str(cap2.parent), "--out", str(cap2.parent / "run"), "--preset", "smoke", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "inside the capture folder" in err, err
    assert sorted(p.relative_to(cap2.parent) for p in cap2.parent.rglob("*")) == before  # nothing written


# ---------------------------------------------------------------------------------- unfinished run dirs


def test_evaluate_and_render_refuse_an_unfinished_run_dir(synthetic_tiny_capture, tmp_path, capsys):
    import shutil

    from polarface.io import run_state
    run = tmp_path / "run"
    shutil.copytree(synthetic_tiny_capture / "ground_truth", run)
    run_state.begin(run)  # as reconstruct does first: the directory now holds an unfinished run
    rc = main(["evaluate", str(run), str(synthetic_tiny_capture), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "has not finished" in err and "--resume" in err and len(err.strip().splitlines()) == 1, err
    rc = main(["render", str(run), "--cameras", str(synthetic_tiny_capture / "capture.json"),
               "--out", str(tmp_path / "renders"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "has not finished" in err, err
    assert not (tmp_path / "renders").exists()
    run_state.finish(run)
    from polarface.rundir import read_run_dir
    assert read_run_dir(run).textures["diffuse_albedo"].shape[-1] == 3


def test_atomic_png_write_failure(tmp_path, monkeypatch):
    import errno

    from polarface.io import atomic
    target = tmp_path / "x.png"
    write_png(target, np.full((4, 4), 0.25, np.float32), bits=8)
    good = target.read_bytes()
    real_open = open

    class HalfThenFull:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device", self.f.name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    monkeypatch.setattr(atomic, "open", lambda p, mode="r", **k: HalfThenFull(real_open(p, mode, **k)), raising=False)
    with pytest.raises(OSError) as e:
        write_png(target, np.full((4, 4), 0.75, np.float32), bits=8)
    assert e.value.errno == errno.ENOSPC
    assert target.read_bytes() == good  # the previous complete file, not half of the new one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.png"]
    assert read_image(target).pixels.mean() == pytest.approx(64 / 255)


@pytest.mark.parametrize("change, key, words", [
    (lambda d: d.update(evidence_prior_mode="auto"), "evidence_prior_mode", "unknown key"),  # a newer version's
    (lambda d: d["schedule"].update(gn_step="x"), "schedule.gn_step", "unknown key"),
    (lambda d: d.pop("schedule"), "schedule", "missing"),
    (lambda d: d.update(evidence_prior_choices=[0.01, [0.01, 0.1, 1.0]]), "evidence_prior_choices", "pair"),
    (lambda d: d.update(evidence_prior_normal="strong"), "evidence_prior_normal", "a weight or null"),
])
def test_resume_with_a_config_json_this_version_cannot_take_is_one_line(tmp_path, capsys, change, key, words):
    """--resume with auto choices reads RUN_DIR/config.json: a key it does not know (written by a newer
    polarface) or a missing one is one line naming the file and the key, before any work."""
    from polarface.config import make_config
    from polarface.io.config_file import read_config

    cap = _capture(tmp_path / "cap")
    run = tmp_path / "run"
    run.mkdir()
    d = make_config("smoke").to_json()
    change(d)
    (run / "config.json").write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        read_config(run / "config.json")
    assert e.value.key == key and words in str(e.value), str(e.value)
    rc = main(["reconstruct", str(cap), "--out", str(run), "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "config.json" in err and key in err and len(err.strip().splitlines()) == 1, err
