"""Hardening (docs/reliability.md): image headers checked in the format the bytes say, memory within the
stated limits (images, OBJ), a full disk while writing a checkpoint or the record cache, hostile numbers
in the JSON files, and the viewer's server. Each test builds the hostile file or state itself."""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from polarface.capture.manifest import load_manifest
from polarface.cli import main
from polarface.errors import InputError
from polarface.io import images
from polarface.io.images import read_image, write_jpeg, write_png
from polarface.io.meshes import load_mesh
from polarface.optim.checkpoint import load_checkpoint, save_checkpoint

W, H = 8, 6
QUAD_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n"
BIG = "__BIG__"  # a placeholder in JSON text for a number json.dumps cannot write (a 5000-digit integer)


def _one_line(e: BaseException) -> str:
    msg = str(e)
    assert msg and "\n" not in msg, repr(msg)
    return msg


def _capture(root: Path, doc_edit=None) -> Path:
    """A valid one-frame capture (8x6 PNG, a quad); `doc_edit(doc)` changes its capture.json first."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "mesh.obj").write_text(QUAD_OBJ)
    write_png(root / "images/f0.png", np.full((H, W, 3), 0.5, np.float32), bits=8)
    m = np.eye(4)
    m[2, 3] = 3.0
    doc = {"format": "polarface-capture/1", "mesh": "mesh.obj", "fl_x": 10.0, "cx": 4.0, "w": W, "h": H,
           "scene_scale": 1.0, "light": {"intensity": 10.0},
           "frames": [{"file_path": "images/f0.png", "transform_matrix": m.tolist(), "polarization": "cross",
                       "exposure": 1.0}]}
    if doc_edit is not None:
        doc_edit(doc)
    (root / "capture.json").write_text(json.dumps(doc))
    return root / "capture.json"


_PROBE = textwrap.dedent("""
    import sys
    from polarface.errors import InputError
    from polarface.peak_memory import peak_rss_mb
    what, path = sys.argv[1], sys.argv[2]
    if what == "frame":
        from polarface.capture.frame_images import load_frame_image
        from polarface.capture.manifest import load_manifest
        m = load_manifest(path)
        run = lambda: load_frame_image(m, m.frames[0])
    elif what == "textures":
        from polarface.rundir import read_textures
        run = lambda: read_textures(path)
    elif what == "mesh":
        from polarface.io.meshes import load_mesh
        run = lambda: print("faces", len(load_mesh(path).faces))
    else:
        from polarface.io.images import read_image
        run = lambda: read_image(path)
    before = peak_rss_mb()
    try:
        run()
        print("loaded")
    except InputError as e:
        print("refused", e)
    print(peak_rss_mb() - before)
""")


def _probe(what: str, path: Path) -> tuple[str, float]:
    """Run the reader in a subprocess: (its first line, the growth of its peak RSS in MB)."""
    out = subprocess.run([sys.executable, "-c", _PROBE, what, str(path)], capture_output=True, text=True, timeout=120,
                         check=False, env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines = out.stdout.strip().splitlines()
    assert out.returncode == 0 and lines, out
    return lines[0], float(lines[-1])


# ------------------------------------------------------------------- image formats sniffed from their bytes


def _jpeg_claiming(path: Path, w: int, h: int) -> None:
    """A real 16x16 JPEG whose SOF0 segment is patched to say w x h."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("src.jpg")
    write_jpeg(tmp, np.full((16, 16, 3), 0.5, np.float32))
    data = bytearray(tmp.read_bytes())
    tmp.unlink()
    at = data.index(b"\xff\xc0") + 5  # marker, length (2), precision (1), then height, width
    data[at:at + 4] = struct.pack(">HH", h, w)
    path.write_bytes(bytes(data))


def _exr_claiming(path: Path, w: int, h: int, channels: int = 3) -> None:
    """A real 4x4 EXR (`channels` float channels) whose data/display windows are patched to w x h."""
    import OpenEXR

    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    chans = {f"c{i:02d}": np.zeros((4, 4), np.float32) for i in range(channels)} if channels != 3 else \
        {"RGB": np.zeros((4, 4, 3), np.float32)}
    with OpenEXR.File(header, chans) as exr:
        exr.write(str(path))
    data = bytearray(path.read_bytes())
    for name in (b"dataWindow", b"displayWindow"):
        at = data.index(name + b"\0box2i\0") + len(name) + 7 + 4
        data[at:at + 16] = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    path.write_bytes(bytes(data))


def _tiff_claiming(path: Path, w: int, h: int) -> None:
    """A little-endian TIFF header whose first directory says w x h (SubIFD: as a DNG's raw image)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ifd0 = struct.pack("<H", 3) + struct.pack("<HHII", 256, 4, 1, 16) + struct.pack("<HHII", 257, 4, 1, 16) \
        + struct.pack("<HHII", 330, 4, 1, 8 + 2 + 36 + 4) + struct.pack("<I", 0)
    sub = struct.pack("<H", 2) + struct.pack("<HHII", 256, 4, 1, w) + struct.pack("<HHII", 257, 4, 1, h) \
        + struct.pack("<I", 0)
    path.write_bytes(b"II*\0" + struct.pack("<I", 8) + ifd0 + sub + b"\0" * 64)


def _webp_claiming(path: Path, w: int, h: int) -> None:
    """A WebP whose VP8X chunk says a w x h canvas."""
    path.parent.mkdir(parents=True, exist_ok=True)
    vp8x = b"VP8X" + struct.pack("<I", 10) + b"\0\0\0\0" + (w - 1).to_bytes(3, "little") + (h - 1).to_bytes(3, "little")
    path.write_bytes(b"RIFF" + struct.pack("<I", 4 + len(vp8x)) + b"WEBP" + vp8x)


def _heic_claiming(path: Path, w: int, h: int) -> None:
    """A real 16x16 HEIC written by pillow-heif whose `ispe` property (the size libheif allocates) is patched
    to w x h; Pillow's lazy open still reports 16x16, and libheif's decoder raises a RuntimeError."""
    pillow_heif = pytest.importorskip("pillow_heif")
    from PIL import Image as PILImage

    pillow_heif.register_heif_opener()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("src.heic")
    PILImage.fromarray(np.full((16, 16, 3), 128, np.uint8)).save(tmp, quality=90)
    data = bytearray(tmp.read_bytes())
    tmp.unlink()
    at = data.index(b"ispe") + 8  # type, version and flags (4), then width, height
    data[at:at + 8] = struct.pack(">II", w, h)
    path.write_bytes(bytes(data))


CLAIMING = {"jpeg": _jpeg_claiming, "exr": _exr_claiming, "tiff": _tiff_claiming, "webp": _webp_claiming,
            "heic": _heic_claiming}


def _no_decode(*a, **k):
    raise AssertionError("decoded although the header says the image is too large")


@pytest.mark.parametrize("fmt", sorted(CLAIMING))
@pytest.mark.parametrize("name", ["images/cross_video_0000.png", "raw/photo.dng"])
def test_every_format_header_is_checked_whatever_the_file_is_called(tmp_path, monkeypatch, fmt, name):
    path = tmp_path / name
    CLAIMING[fmt](path, 40_000, 30_000)
    for decoder in ("_read_png", "_read_exr", "_read_dng", "_read_pillow", "_read_heif_deep"):
        monkeypatch.setattr(images, decoder, _no_decode)
    with pytest.raises(InputError, match=r"40000x30000 pixels, too large to decode") as e:
        read_image(path)
    assert "DecompressionBomb" not in _one_line(e.value)


def test_a_file_that_is_no_image_format_is_refused_before_decoding(tmp_path, monkeypatch):
    path = tmp_path / "f0.png"
    path.write_bytes(b"#!/bin/sh\necho this is not an image\n" * 4)
    monkeypatch.setattr(images, "_read_png", _no_decode)
    with pytest.raises(InputError, match=r"f0\.png: is not an image polarface reads"):
        read_image(path)


@pytest.mark.parametrize("case", ["frame_jpeg_16000x11000", "jpeg_20000", "texture_jpeg_32768"])
def test_jpeg_named_png_refused_without_allocating(tmp_path, case):
    if case == "frame_jpeg_16000x11000":  # a phone's frame dump: the manifest says 8x6
        cap = _capture(tmp_path / "cap")
        _jpeg_claiming(tmp_path / "cap/images/f0.png", 16_000, 11_000)
        what, path, words = "frame", cap, "16000x11000 but the manifest says w=8, h=6"
    elif case == "jpeg_20000":
        path = tmp_path / "bomb.png"
        _jpeg_claiming(path, 20_000, 20_000)
        what, words = "image", "20000x20000 pixels, too large to decode"
    else:  # a run directory's texture (no EXR beside it)
        _jpeg_claiming(tmp_path / "run/textures/diffuse_albedo.png", 32_768, 32_768)
        what, path, words = "textures", tmp_path / "run", "32768x32768 pixels, too large to decode"
    line, grown = _probe(what, path)
    assert line.startswith("refused") and words in line and "DecompressionBomb" not in line, line
    assert grown < 64.0, f"peak RSS grew by {grown} MB while refusing {case}"


def test_sparse_image_file_is_refused_before_it_is_read(tmp_path):
    """An 8x6 PNG followed by 2 GB of zeros (a sparse file: nothing on disk)."""
    path = tmp_path / "f0.png"
    write_png(path, np.full((H, W, 3), 0.5, np.float32), bits=8)
    os.truncate(path, 2 << 30)
    line, grown = _probe("image", path)
    assert line.startswith("refused") and f"file is {2 << 30} bytes for a 8x6 PNG image" in line, line
    assert grown < 64.0, f"peak RSS grew by {grown} MB"


def test_decoded_size_over_the_memory_cap_is_refused(tmp_path, monkeypatch):
    """10000 x 10000 pixels is within the pixel limit, but 16 float channels of it are 6.4 GB."""
    from polarface.io.image_header import MAX_DECODED_BYTES

    path = tmp_path / "deep.exr"
    _exr_claiming(path, 10_000, 10_000, channels=16)
    assert 10_000 * 10_000 * 16 * 4 > MAX_DECODED_BYTES
    monkeypatch.setattr(images, "_read_exr", _no_decode)
    with pytest.raises(InputError, match=r"16 channels would take 6103 MiB decoded"):
        read_image(path)


# -------------------------------------------------------------------------------- OBJ within its limits


def _grid_obj(path: Path, n: int) -> tuple[int, int]:
    """An n x n grid of vertices with UVs and normals, two triangles a cell: (vertex lines, triangles)."""
    k = np.arange(n * n).reshape(n, n) + 1
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, 1:].ravel(), k[1:, :-1].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    xy = np.stack(np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n)), -1).reshape(-1, 2)
    with open(path, "w") as f:
        f.writelines(f"v {x:.6f} {y:.6f} 0\n" for x, y in xy)
        f.writelines(f"vt {x:.6f} {y:.6f}\n" for x, y in xy)
        f.writelines("vn 0 0 1\n" for _ in range(len(xy)))
        f.writelines(f"f {p}/{p}/{p} {q}/{q}/{q} {r}/{r}/{r}\n" for p, q, r in tris)
    return 3 * len(xy), len(tris)


def test_obj_reading_stays_within_its_stated_bytes_and_the_limits_fit(tmp_path):
    from polarface.io.mesh_limits import (
        MAX_MESH_FACES,
        MAX_MESH_READ_BYTES,
        MAX_MESH_VERTICES,
        OBJ_BYTES_PER_FACE,
        OBJ_BYTES_PER_VERTEX,
    )

    # a mesh at the limits can be read within the stated memory
    assert MAX_MESH_FACES * OBJ_BYTES_PER_FACE + 3 * MAX_MESH_VERTICES * OBJ_BYTES_PER_VERTEX <= MAX_MESH_READ_BYTES
    path = tmp_path / "grid.obj"
    vertex_lines, triangles = _grid_obj(path, 300)
    line, grown = _probe("mesh", path)
    assert line == f"faces {triangles}", line
    bound = (triangles * OBJ_BYTES_PER_FACE + vertex_lines * OBJ_BYTES_PER_VERTEX) / 2**20
    assert grown <= bound, f"reading {triangles} triangles took {grown:.0f} MB, more than the stated {bound:.0f} MB"


def test_sparse_obj_of_nul_bytes_is_refused_at_once(tmp_path):
    path = tmp_path / "mesh.obj"
    path.write_text(QUAD_OBJ)
    os.truncate(path, 2 << 30)  # 2 GB of NUL bytes after the quad (sparse: nothing on disk)
    line, grown = _probe("mesh", path)
    assert line.startswith("refused") and "line 10: holds a NUL byte, not OBJ text" in line, line
    assert grown < 64.0, f"peak RSS grew by {grown} MB"


def test_obj_nul_padding_after_the_last_line_is_still_read(tmp_path):
    (tmp_path / "m.obj").write_bytes(QUAD_OBJ.encode() + b"\n\0")  # as ZBrush ends its files
    assert load_mesh(tmp_path / "m.obj").faces.shape == (2, 3)


def test_obj_n_gons_count_their_triangles_against_the_limit(tmp_path, monkeypatch):
    from polarface.io.meshes import obj

    monkeypatch.setattr(obj, "MAX_MESH_FACES", 3)
    (tmp_path / "m.obj").write_text(QUAD_OBJ.replace("f 1/1 2/2 3/3 4/4", "f 1/1 2/2 3/3 4/4 1/1 2/2"))
    with pytest.raises(InputError, match=r"triangle count 4 exceeds the limit"):
        load_mesh(tmp_path / "m.obj")


@pytest.mark.parametrize("index", ["1" + "0" * 29, "-" + "9" * 40])
def test_obj_face_index_beyond_any_limit_is_one_line(tmp_path, index):
    (tmp_path / "m.obj").write_text(QUAD_OBJ + f"f 1/1 2/2 {index}/3\n")
    with pytest.raises(InputError, match=r"m\.obj.*line 10: cannot parse") as e:
        load_mesh(tmp_path / "m.obj")
    _one_line(e.value)


# ---------------------------------------------------------------------------------------------- disk full


def _failing_torch_save(how: str):
    """torch.save writing a few bytes, then failing as a full disk makes it fail."""
    def save(obj, f, *a, **k):
        out = open(f, "wb") if isinstance(f, str | Path) else f  # noqa: SIM115
        out.write(b"PK\x03\x04 half a checkpoint")
        if how == "oserror":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if how == "torch_with_context":  # what torch raises when the file object's write fails
            try:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            except OSError:
                raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598") from None
        raise RuntimeError("[enforce fail at inline_container.cc:672] . PytorchStreamWriter failed writing file "
                           "data/0: file write failed")
    return save


@pytest.mark.parametrize("how", ["oserror", "torch_with_context", "torch_bare"])
def test_disk_full_while_writing_a_checkpoint_is_an_oserror_naming_it(tmp_path, monkeypatch, how):
    ckpt = tmp_path / "run" / "checkpoints" / "latest.pt"
    save_checkpoint(ckpt, {"level": 1})
    monkeypatch.setattr(torch, "save", _failing_torch_save(how))
    with pytest.raises(OSError) as e:
        save_checkpoint(ckpt, {"level": 2})
    assert e.value.filename == str(ckpt), e.value
    assert e.value.errno == (errno.EIO if how == "torch_bare" else errno.ENOSPC)
    if how == "torch_bare":
        assert "disk full" in str(e.value), e.value
    monkeypatch.undo()
    assert load_checkpoint(ckpt)["level"] == 1  # the previous checkpoint, intact
    assert sorted(p.name for p in ckpt.parent.iterdir()) == ["latest.pt"]


def test_reconstruct_with_a_full_disk_at_its_first_checkpoint_is_one_line(tmp_path, monkeypatch, capsys):
    cap = _capture(tmp_path / "cap")
    monkeypatch.setattr(torch, "save", _failing_torch_save("torch_with_context"))
    run = tmp_path / "run"
    rc = main(["reconstruct", str(cap), "--out", str(run), "--preset", "smoke", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 3 and len(err.splitlines()) == 1 and "unexpected" not in err, err
    assert f"{run / 'checkpoints' / 'latest.pt'}: No space left on device" in err and "--resume" in err, err


def test_record_cache_write_failure_leaves_no_temporary_file(tmp_path, monkeypatch):
    from polarface.geometry.capture_geometry import load_capture
    from polarface.geometry.capture_records import build_capture_records

    capture = load_capture(_capture(tmp_path / "cap"))
    real_save = np.save

    def half_then_full(file, arr, *a, **k):
        buf = io.BytesIO()
        real_save(buf, arr, *a, **k)
        out = open(file, "wb") if isinstance(file, str | Path) else file  # noqa: SIM115
        out.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        out.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(np, "save", half_then_full)
    cache = tmp_path / "run" / "cache" / "records"
    with pytest.raises(OSError) as e:
        build_capture_records(capture, [0], cache_dir=cache, progress=False)
    assert e.value.errno == errno.ENOSPC
    left = sorted(p.name for p in cache.iterdir())
    assert not [n for n in left if "tmp" in n or "partial" in n or n.endswith(".npy")], left
    monkeypatch.undo()
    records = build_capture_records(capture, [0], cache_dir=cache, progress=False)  # cast again, cached
    assert sorted(p.suffix for p in cache.iterdir()) == [".json", ".npy"] and records is not None


# --------------------------------------------------------------------------------------- hostile numbers

DEEP = "[" * 100_000 + "]" * 100_000


@pytest.fixture
def material_run(synthetic_tiny_capture, tmp_path) -> Path:
    """A copy of the tiny capture's ground-truth run directory (finished, small)."""
    run = tmp_path / "run"
    shutil.copytree(synthetic_tiny_capture / "ground_truth", run)
    return run


def _edit_material(run: Path, **values) -> None:
    d = json.loads((run / "material.json").read_text())
    d.update(values)
    text = json.dumps(d)
    for v in values.values():
        if isinstance(v, str) and v.startswith(BIG):
            text = text.replace(json.dumps(v), v.removeprefix(BIG))
    (run / "material.json").write_text(text)


@pytest.mark.parametrize("which", ["capture.json", "material.json", "metrics.json", "config.json"])
def test_deeply_nested_json_is_one_input_error_naming_the_file(tmp_path, which):
    from polarface.io.config_file import read_config
    from polarface.io.run_metrics import RunMetrics
    from polarface.rundir import read_material

    path = tmp_path / which
    path.write_text('{"format": ' + DEEP + "}")
    reader = {"capture.json": load_manifest, "material.json": read_material, "metrics.json": RunMetrics.read,
              "config.json": read_config}[which]
    with pytest.raises(InputError, match=r"nested too deeply") as e:
        reader(path)
    assert e.value.file == str(path) and _one_line(e.value)


def _big(doc: dict, where: str, key: str) -> None:
    target = doc["frames"][0] if where == "frame" else doc
    if key == "transform_matrix":
        target[key][0][3] = BIG
    else:
        target[key] = BIG


@pytest.mark.parametrize("digits", [400, 5000])
@pytest.mark.parametrize("where, key", [("top", "w"), ("top", "fl_x"), ("top", "cx"), ("top", "scene_scale"),
                                        ("frame", "exposure"), ("frame", "transform_matrix")])
def test_huge_integers_in_capture_json_are_one_line_naming_the_key(tmp_path, digits, where, key):
    cap = _capture(tmp_path / "cap", lambda d: _big(d, where, key))
    cap.write_text(cap.read_text().replace(json.dumps(BIG), "9" * digits))
    with pytest.raises(InputError) as e:
        load_manifest(cap)
    assert e.value.key == key and _one_line(e.value)
    assert f"an integer of {digits} digits" in str(e.value) or key == "transform_matrix", e.value


@pytest.mark.parametrize("digits", [400, 5000])
def test_huge_texture_resolution_is_one_line_in_every_command(material_run, tmp_path, capsys, digits):
    from polarface.rundir import read_run_dir

    _edit_material(material_run, texture_resolution=BIG + "9" * digits)
    with pytest.raises(InputError) as e:
        read_run_dir(material_run)  # what evaluate, render, export, view and report read the run with
    assert e.value.key == "texture_resolution" and _one_line(e.value)
    rc = main(["export", str(material_run), "--format", "gltf", "--out", str(tmp_path / "head.glb")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "texture_resolution" in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("key, value", [("lobe_exponents", [0.0, 48.0]), ("lobe_exponents", [12.0, -48.0]),
                                        ("f0", 1.0), ("f0", -0.01), ("light_intensity", 1e308),
                                        ("texture_resolution", 10**12), ("texture_resolution", 64.5)])
def test_material_numbers_out_of_range_are_refused_where_it_is_read(material_run, key, value):
    from polarface.export.maps import load_asset
    from polarface.rundir import read_run_dir

    _edit_material(material_run, **{key: value})
    for reader in (read_run_dir, load_asset):  # evaluate / render / view read it with the first, export the second
        with pytest.raises(InputError) as e:
            reader(material_run)
        assert e.value.key is not None and e.value.key.startswith(key) and _one_line(e.value), e.value


def test_render_request_light_intensity_is_bounded(tmp_path):
    cap = _capture(tmp_path / "cap", lambda d: d["light"].update(intensity=1e308))
    with pytest.raises(InputError) as e:
        load_manifest(cap)
    assert e.value.key == "intensity" and "too large" in _one_line(e.value)


# ------------------------------------------------------------------------------------------------ viewer


@pytest.fixture
def viewer():
    from polarface.viewer.data import ViewerData
    from polarface.viewer.server import ViewerServer

    data = ViewerData(scene={}, files={"scene.json": b"{}", "mesh.bin": bytes(8 << 20)})
    with ViewerServer(data, 0) as server:
        yield server.httpd.server_address[1]


def _status(port: int, request: bytes) -> int | None:
    """The status code of a raw request (None: the server closed the connection without answering)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request)
        first = s.recv(64)
    return int(first.split()[1]) if first.startswith(b"HTTP/") else None


def _get(port: int, path: bytes, host: bytes | None) -> int | None:
    return _status(port, b"GET " + path + b" HTTP/1.1\r\n" + (b"Host: " + host + b"\r\n" if host is not None else b"")
                   + b"Connection: close\r\n\r\n")


def test_viewer_answers_only_to_local_host_names(viewer):
    port = str(viewer).encode()
    for host in (b"127.0.0.1:" + port, b"localhost:" + port, b"[::1]:" + port, b"LocalHost:" + port):
        assert _get(viewer, b"/data/scene.json", host) == 200, host
    for host in (b"evil.example:" + port, b"localhost.evil.example:" + port, b"127.0.0.1.nip.io:" + port,
                 b"127.0.0.1:1", b"", None):
        assert _get(viewer, b"/data/scene.json", host) in (403, 421), host


def test_viewer_nul_in_the_path_is_400_without_a_traceback(viewer, capfd):
    host = b"127.0.0.1:" + str(viewer).encode()
    for path in (b"/\x00", b"/index.html\x00.js", b"/data/\x00mesh.bin"):
        assert _get(viewer, path, host) == 400, path
    assert _get(viewer, b"/", host) == 200
    err = capfd.readouterr().err
    assert "Traceback" not in err and "ValueError" not in err, err


def test_viewer_clients_that_go_away_print_nothing(viewer, capfd):
    host = b"127.0.0.1:" + str(viewer).encode()
    for i in range(40):
        s = socket.create_connection(("127.0.0.1", viewer), timeout=10)
        if i % 2:  # ask for 8 MB and reset the connection before reading it
            s.sendall(b"GET /data/mesh.bin HTTP/1.1\r\nHost: " + host + b"\r\n\r\n")
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()  # even ones: an idle connection closed without a request
    deadline = time.monotonic() + 10
    while _get(viewer, b"/", host) != 200 and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)  # the handlers of the closed connections finish
    err = capfd.readouterr().err
    assert "Traceback" not in err and "BrokenPipe" not in err and "ConnectionReset" not in err, err
