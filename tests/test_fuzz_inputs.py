"""Property-based fuzzing (hypothesis) of what a user hands the tool: capture.json values, meshes and
image headers. Every case either loads or raises the one-line `InputError` naming the file — never
another exception, never a traceback (docs/reliability.md)."""

from __future__ import annotations

import json
import os
import shutil
import struct
import tempfile
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polarface.capture.frame_images import load_attenuation, load_frame_image, load_mask
from polarface.errors import InputError
from polarface.geometry.capture_geometry import load_capture
from polarface.io.images import read_image, write_exr, write_jpeg, write_png
from polarface.io.meshes import load_mesh, write_glb

W, H = 8, 6
QUAD_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n"
FUZZ = settings(max_examples=80, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _one_line_input_error(fn, *args) -> None:
    """Run fn; it may succeed; if it raises, it must be a one-line InputError."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fn(*args)
    except InputError as e:
        msg = str(e)
        assert msg and "\n" not in msg and e.file, repr(msg)


@pytest.fixture(scope="module")
def base_capture(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz") / "cap"
    (root / "images").mkdir(parents=True)
    (root / "mesh.obj").write_text(QUAD_OBJ)
    for i in range(2):
        write_png(root / f"images/f{i}.png", np.full((H, W, 3), 0.5, np.float32), bits=8)
        write_png(root / f"images/m{i}.png", np.ones((H, W), np.float32), bits=8)
    write_exr(root / "att.exr", np.ones((3, 4, 1), np.float32))
    return root


def _doc() -> dict:
    frames = []
    for i in range(2):
        m = np.eye(4)
        m[2, 3] = 3.0 + i
        frames.append({"file_path": f"images/f{i}.png", "transform_matrix": m.tolist(), "polarization": "cross",
                       "mask_path": f"images/m{i}.png", "exposure": 1.0, "split": "train", "kind": "photo"})
    return {"format": "polarface-capture/1", "mesh": "mesh.obj", "fl_x": 10.0, "w": W, "h": H, "cx": 4.0,
            "color_space": "srgb", "camera_model": "PINHOLE", "scene_scale": 1.0,
            "light": {"intensity": 10.0, "color": [1, 1, 1], "offset": [0, 0, 0], "attenuation_map": "att.exr"},
            "frames": frames}


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**64), 2**64) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12) | st.sampled_from(["../mesh.obj", "/etc/passwd", "images/f1.png", "att.exr", "", "."]),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=12)
TOP = ["format", "mesh", "fl_x", "fl_y", "w", "h", "cx", "cy", "k1", "color_space", "color_correction",
       "camera_model", "scene_scale", "light", "frames"]
FRAME = ["file_path", "transform_matrix", "polarization", "mask_path", "exposure", "split", "kind",
         "attenuation_map", "light_position", "w", "h", "fl_x"]
LIGHT = ["intensity", "color", "offset", "attenuation_map"]
EDIT = st.tuples(st.sampled_from(["top", "frame", "light"]), st.integers(0, 20), JSON_VALUES, st.booleans())


def _load_everything(path: Path) -> None:
    cap = load_capture(path)
    for f in cap.frames:
        load_frame_image(cap.manifest, f)
        load_mask(f)
        load_attenuation(f)


@settings(FUZZ, max_examples=50)
@given(edits=st.lists(EDIT, min_size=1, max_size=4))
def test_fuzz_capture_json_values(base_capture, edits):
    doc = _doc()
    for where, k, value, delete in edits:
        if where == "top":
            target, key = doc, TOP[k % len(TOP)]
        elif where == "light":
            target, key = doc["light"] if isinstance(doc.get("light"), dict) else doc, LIGHT[k % len(LIGHT)]
        else:
            frames = doc.get("frames")
            if not isinstance(frames, list) or not frames or not isinstance(frames[k % len(frames)], dict):
                continue
            target, key = frames[k % len(frames)], FRAME[k % len(FRAME)]
        if delete:
            target.pop(key, None)
        else:
            target[key] = value
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "cap"
        shutil.copytree(base_capture, root)
        (root / "capture.json").write_text(json.dumps(doc))
        _one_line_input_error(_load_everything, root)


@FUZZ
@given(text=st.text(max_size=300))
def test_fuzz_capture_json_text(base_capture, text):
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "cap"
        shutil.copytree(base_capture, root)
        (root / "capture.json").write_text(json.dumps(_doc())[: len(text)] + text)
        _one_line_input_error(_load_everything, root)


# ---------------------------------------------------------------------------------------------- meshes

NUM = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-5, 5).map(str),
                st.sampled_from(["x", "", "1e999", "-0", "nan"]))
IDX = st.one_of(st.integers(-6, 8).map(str), st.sampled_from(["", "x", "99999999999999999999"]))
CORNER = st.tuples(IDX, IDX, IDX, st.integers(1, 3)).map(lambda t: "/".join(t[: t[3]]))
OBJ_LINE = st.one_of(
    st.lists(NUM, min_size=0, max_size=4).map(lambda p: " ".join(["v", *p])),
    st.lists(NUM, min_size=0, max_size=3).map(lambda p: " ".join(["vt", *p])),
    st.lists(NUM, min_size=0, max_size=4).map(lambda p: " ".join(["vn", *p])),
    st.lists(CORNER, min_size=0, max_size=5).map(lambda p: " ".join(["f", *p])),
    st.text(max_size=20), st.sampled_from(["\\", "# c", "o x", "usemtl a", "\0"]))


@FUZZ
@given(lines=st.lists(OBJ_LINE, max_size=14), keep_valid=st.booleans())
def test_fuzz_obj(lines, keep_valid):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.obj"
        p.write_text((QUAD_OBJ if keep_valid else "") + "\n".join(lines) + "\n", errors="surrogatepass")
        _one_line_input_error(load_mesh, p)


@pytest.fixture(scope="module")
def valid_mesh_files(tmp_path_factory) -> dict[str, bytes]:
    import plyfile

    d = tmp_path_factory.mktemp("meshes")
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = pos[faces][..., :2]
    write_glb(d / "m.glb", pos, faces, uvs, np.tile([0.0, 0.0, 1.0], (2, 3, 1)))
    v = np.array([tuple(p) + (p[0], p[1]) for p in pos], dtype=[(c, "f4") for c in ("x", "y", "z", "s", "t")])
    f = np.array([(list(t),) for t in faces], dtype=[("vertex_indices", "i4", (3,))])
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(f, "face")]).write(
        str(d / "m.ply"))
    out = {name: (d / name).read_bytes() for name in ("m.glb", "m.ply")}
    load_mesh(d / "m.glb"), load_mesh(d / "m.ply")  # both valid to begin with
    return out


def _mutate(data: bytes, flips: list[tuple[int, int]], cut: int | None) -> bytes:
    b = bytearray(data)
    for at, value in flips:
        b[at % len(b)] = value
    return bytes(b[:cut] if cut is not None else b)


MUTATION = {"flips": st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6),
            "cut": st.none() | st.integers(0, 400)}


@FUZZ
@given(kind=st.sampled_from(["m.glb", "m.ply"]), **MUTATION)
def test_fuzz_binary_meshes(valid_mesh_files, kind, flips, cut):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / kind
        p.write_bytes(_mutate(valid_mesh_files[kind], flips, cut))
        _one_line_input_error(load_mesh, p)


# --------------------------------------------------------------------------------------- image headers


@pytest.fixture(scope="module")
def valid_images(tmp_path_factory) -> dict[str, bytes]:
    d = tmp_path_factory.mktemp("images")
    px = np.random.default_rng(0).random((H, W, 3)).astype(np.float32)
    write_png(d / "a.png", px, bits=16)
    write_jpeg(d / "a.jpg", px)
    write_exr(d / "a.exr", px)
    return {n: (d / n).read_bytes() for n in ("a.png", "a.jpg", "a.exr")}


@FUZZ
@given(kind=st.sampled_from(["a.png", "a.jpg", "a.exr"]),
       flips=st.lists(st.tuples(st.integers(0, 80), st.integers(0, 255)), max_size=6), cut=st.none() | st.integers(0, 120))
def test_fuzz_image_headers(valid_images, kind, flips, cut):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / kind
        p.write_bytes(_mutate(valid_images[kind], flips, cut))
        _one_line_input_error(read_image, p)
        _one_line_input_error(lambda q: read_image(q, expected_size=(W, H)), p)


@FUZZ
@given(width=st.integers(0, 2**32 - 1), height=st.integers(0, 2**32 - 1), good_crc=st.booleans())
def test_fuzz_png_dimensions(valid_images, width, height, good_crc):
    b = bytearray(valid_images["a.png"])
    b[16:24] = struct.pack(">II", width, height)
    if good_crc:
        b[29:33] = struct.pack(">I", zlib.crc32(bytes(b[12:29])) & 0xFFFFFFFF)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "a.png"
        p.write_bytes(bytes(b))
        _one_line_input_error(lambda q: read_image(q, expected_size=(W, H)), p)
        _one_line_input_error(read_image, p)


# ------------------------------------------------------------------------------------------ run directories

MAPS = ("diffuse_albedo", "specular_gain", "normal", "ambient")
MATERIAL_KEYS = ("format", "roughness_blend", "lobe_exponents", "lobes_normalized", "f0", "diffuse_scale_parallel",
                 "light_intensity", "scene_scale", "texture_resolution", "diffuse_lambert_blend")
RAW = {"__huge400__": "9" * 400, "__huge5000__": "-" + "9" * 5000, "__deep__": "[" * 5000 + "]" * 5000,
       "__e400__": "1e400"}  # JSON text json.dumps would not write
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**70), 2**70),
                    st.sampled_from([0, 1, -1, 0.999999, 1.0, 1e308, 5e-324, 2**53 + 1, *RAW]))
MATERIAL_VALUES = st.one_of(st.sampled_from(sorted(RAW)), NUMBERS, JSON_VALUES, st.lists(NUMBERS, max_size=4))
TEXTURE_HARM = ("delete", "dir", "garbage", "empty", "link_outside", "link_dangling", "link_loop", "fifo",
                "small_exr", "bomb_exr", "truncated", "swap_png", "sparse", "nan")
MATERIAL_EDIT = st.tuples(st.sampled_from(MATERIAL_KEYS), MATERIAL_VALUES, st.booleans())
TEXTURE_EDIT = st.tuples(st.sampled_from(MAPS), st.sampled_from(TEXTURE_HARM), st.booleans())
MESH_HARM = st.sampled_from([None] * 6 + ["garbage", "nul", "dir", "delete", "link_outside"])


@pytest.fixture(scope="module")
def base_run(smoke_run, tmp_path_factory) -> Path:
    """What a reader reads of the smoke run (textures, material.json, mesh.obj, the DONE marker)."""
    root = tmp_path_factory.mktemp("fuzz_run") / "run"
    (root / "textures").mkdir(parents=True)
    for name in ("material.json", "mesh.obj", "DONE"):
        shutil.copy2(smoke_run / name, root / name)
    for f in (smoke_run / "textures").iterdir():
        if f.stem in MAPS:
            shutil.copy2(f, root / "textures" / f.name)
    return root


def _harm_texture(run: Path, name: str, harm: str, exr: bool) -> None:
    p = run / "textures" / f"{name}.{'exr' if exr else 'png'}"
    if harm == "swap_png":  # the EXR gone: the PNG preview (or nothing) is read instead
        (run / "textures" / f"{name}.exr").unlink(missing_ok=True)
        return
    good = p.read_bytes() if p.is_file() else b""
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif os.path.lexists(p):  # a file, a link, a FIFO an earlier edit left
        p.unlink()
    if harm == "dir":
        p.mkdir()
    elif harm == "garbage":
        p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    elif harm == "empty":
        p.write_bytes(b"")
    elif harm == "link_outside":
        p.symlink_to("/etc/hostname")
    elif harm == "link_dangling":
        p.symlink_to(run / "nowhere.exr")
    elif harm == "link_loop":
        p.symlink_to(p)
    elif harm == "fifo":
        os.mkfifo(p)
    elif harm in ("small_exr", "nan"):
        write_exr(p, np.full((4, 4, 3), np.nan if harm == "nan" else 0.5, np.float32))
    elif harm == "bomb_exr":
        write_exr(p, np.zeros((4, 4, 3), np.float32))
        data = bytearray(p.read_bytes())
        at = data.index(b"dataWindow\0box2i\0") + 10 + 7 + 4
        data[at:at + 16] = struct.pack("<iiii", 0, 0, 99_999, 99_999)
        p.write_bytes(bytes(data))
    elif harm == "truncated":
        p.write_bytes(good[: len(good) // 3])
    elif harm == "sparse":
        p.write_bytes(good)
        os.truncate(p, 1 << 31)


def _harm_mesh(run: Path, harm: str) -> None:
    p = run / "mesh.obj"
    p.unlink()  # a regular file: only edited while it is one
    if harm == "garbage":
        p.write_bytes(b"v 0 0 0\nf 1 2 3\n\xff\xfe" * 3)
    elif harm == "nul":
        p.write_bytes(b"v 0 0 0\n\0\0\0\nvt 0 0\n")
    elif harm == "dir":
        p.mkdir()
    elif harm == "link_outside":
        p.symlink_to("/etc/hostname")


def _read_run_as_the_commands_do(run: Path) -> None:
    """What evaluate / render / view (read_run_dir, then the scene they render) and export (load_asset) do
    first with a run directory."""
    from polarface.export.maps import load_asset
    from polarface.render.frames import scene_from_run
    from polarface.rundir import read_run_dir

    scene_from_run(read_run_dir(run))
    load_asset(run)


@settings(FUZZ, max_examples=60)
@given(materials=st.lists(MATERIAL_EDIT, max_size=2), textures=st.lists(TEXTURE_EDIT, max_size=3), mesh=MESH_HARM)
def test_fuzz_run_directories(base_run, materials, textures, mesh):
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        shutil.copytree(base_run, run, symlinks=True)
        material = json.loads((run / "material.json").read_text())
        for key, value, delete in materials:
            if delete and key != "format":
                material.pop(key, None)
            else:
                material[key] = value
        text = json.dumps(material)
        for placeholder, raw in RAW.items():
            text = text.replace(json.dumps(placeholder), raw)
        (run / "material.json").write_text(text)
        for name, harm, exr in textures:
            _harm_texture(run, name, harm, exr)
        if mesh is not None:
            _harm_mesh(run, mesh)
        _one_line_input_error(_read_run_as_the_commands_do, run)
