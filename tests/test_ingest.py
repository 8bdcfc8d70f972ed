"""`polarface import colmap|metashape|nerfstudio` on files written by the tools' own conventions: a
synthetic capture's cameras written as a COLMAP model by pycolmap's own writer (text and binary, with
the rigs/frames files of COLMAP >= 3.12), as a Metashape XML with a non-trivial chunk similarity and an
unaligned camera, and as a nerfstudio transforms.json with ns-process-data's applied_transform; imported
back they must give the same cameras (pose to 1e-6 of the mesh size, intrinsics exact) and labels.
Then every input error of the importers, through the command line."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from ingest_export import (
    random_rotation,
    write_colmap,
    write_metashape,
    write_nerfstudio,
)

from polarface.capture.manifest import load_manifest
from polarface.cli import main
from polarface.geometry.capture_geometry import load_capture
from polarface.ingest.colmap import colmap_cameras, import_colmap
from polarface.ingest.common import ImportOptions
from polarface.ingest.metashape import import_metashape
from polarface.ingest.nerfstudio import import_nerfstudio
from polarface.io.meshes import load_mesh, write_obj

pytest.importorskip("pycolmap")

# ns-process-data's applied_transform for COLMAP input (nerfstudio colmap_utils: swap x/y, flip z)
NS_APPLIED = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])


@pytest.fixture(scope="module")
def truth(synthetic_tiny_capture):
    """The synthetic capture's manifest in its own world units (scene_scale 1) and its mesh size."""
    m = load_manifest(synthetic_tiny_capture / "capture.json", scene_scale=1.0)
    pos = load_mesh(synthetic_tiny_capture / "mesh.obj").positions
    return m, float((pos.max(0) - pos.min(0)).max())


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns for p in folder.rglob("*")}


def _assert_same_cameras(imported: Path, truth, *, skipped=()) -> None:
    m, size = truth
    got = load_manifest(imported / "capture.json", scene_scale=1.0, allow_outside_paths=True)
    by_name = {Path(f.name).name: f for f in m.frames}
    assert len(got.frames) == len(m.frames) - len(skipped)
    for f in got.frames:
        want = by_name[Path(f.name).name]
        assert f.file_path == want.file_path or f.file_path.read_bytes() == want.file_path.read_bytes()
        assert np.abs(f.c2w_gl - want.c2w_gl).max() < 1e-6 * size, f.name
        assert f.camera.intrinsics == want.camera.intrinsics, f.name  # exact, model and distortion included
        assert (f.polarization, f.kind) == (want.polarization, want.kind), f.name
    for pol in ("cross", "parallel"):
        val = got.select(polarization=pol, split="val")
        assert 1 <= len(val) <= 3 and all(f.kind == "photo" for f in val)
        assert len(got.select(polarization=pol, split="train")) > len(val)
    assert not {Path(m.frames[i].name).name for i in skipped} & {Path(f.name).name for f in got.frames}
    cap = load_capture(imported, allow_outside_paths=True)  # the mesh and every image load through the project's own reader
    assert len(cap.frames) == len(got.frames)


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_colmap_round_trip(truth, synthetic_tiny_capture, tmp_path, binary):
    model = write_colmap(truth[0], tmp_path / "sparse" / "0", binary=binary)
    ext = "bin" if binary else "txt"
    assert {p.name for p in model.iterdir()} == {f"{n}.{ext}" for n in ("cameras", "images", "points3D", "rigs",
                                                                          "frames")}
    before = _snapshot(synthetic_tiny_capture)
    import_colmap(model, synthetic_tiny_capture / "images",
                  ImportOptions(mesh=synthetic_tiny_capture / "mesh.obj", out=tmp_path / "capture"))
    assert _snapshot(synthetic_tiny_capture) == before
    _assert_same_cameras(tmp_path / "capture", truth)
    doc = json.loads((tmp_path / "capture" / "capture.json").read_text())
    assert doc["camera_model"] == "OPENCV" and doc["frames"][0]["file_path"].startswith("../")


def test_colmap_unregistered_image_skipped_with_warning(truth, synthetic_tiny_capture, tmp_path):
    # pycolmap writes a model's registered images only; the unregistered one is an image without a camera
    model = write_colmap(truth[0], tmp_path / "model", binary=True, unregistered=(3,))
    with pytest.warns(UserWarning, match=r"1 image\(s\) have no camera in .* not used: 'cross_video_0003.png'"):
        import_colmap(model, synthetic_tiny_capture / "images",
                      ImportOptions(mesh=synthetic_tiny_capture / "mesh.obj", out=tmp_path / "capture"))
    _assert_same_cameras(tmp_path / "capture", truth, skipped=(3,))


def test_colmap_camera_models(truth, synthetic_tiny_capture, tmp_path):
    """Each model the format can express maps onto fl_x fl_y cx cy (+ k1 k2 p1 p2) as COLMAP defines it."""
    m = truth[0]
    sub = [f for f in m.frames if f.kind == "photo" and f.split == "train"][:1] + \
          [f for f in m.frames if f.kind == "video"][:1]
    for name in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"):
        model = write_colmap(m, tmp_path / name, binary=False, models={1: name, 2: name})
        cams, _ = colmap_cameras(model, synthetic_tiny_capture / "images")
        by = {c.name: c for c in cams}
        for f in sub:
            i, got = f.camera.intrinsics, by[Path(f.name).name].intrinsics
            assert (got["w"], got["h"], got["fl_x"], got["cx"], got["cy"]) == (i.width, i.height, i.fx, i.cx, i.cy)
            assert got["fl_y"] == (i.fy if name in ("PINHOLE", "OPENCV") else i.fx)
            want = {"SIMPLE_PINHOLE": {}, "PINHOLE": {}, "SIMPLE_RADIAL": {"k1": i.dist[0]},
                    "RADIAL": {"k1": i.dist[0], "k2": i.dist[1]},
                    "OPENCV": {"k1": i.dist[0], "k2": i.dist[1], "p1": i.dist[3], "p2": i.dist[4]}}[name]
            assert {k: got[k] for k in ("k1", "k2", "k3", "p1", "p2") if k in got} == want


def test_metashape_round_trip(truth, synthetic_tiny_capture, tmp_path):
    rng = np.random.default_rng(3)
    xml = write_metashape(truth[0], tmp_path / "cameras.xml", chunk_rotation=random_rotation(rng),
                          chunk_translation=[1.7, -0.4, 2.2], chunk_scale=3.25, unaligned=(5,))
    before = _snapshot(synthetic_tiny_capture)
    with pytest.warns(UserWarning, match=r"1 camera\(s\) not aligned.*'cross_video_0005'"):
        import_metashape(xml, synthetic_tiny_capture / "images",
                         ImportOptions(mesh=synthetic_tiny_capture / "mesh.obj", out=tmp_path / "capture"))
    assert _snapshot(synthetic_tiny_capture) == before
    _assert_same_cameras(tmp_path / "capture", truth, skipped=(5,))


def test_metashape_calibration_convention(tmp_path):
    """cx/cy are offsets from the image centre, b1 adds to fx, Metashape's P1/P2 are OpenCV's p2/p1."""
    from polarface.ingest.metashape import metashape_cameras

    img = tmp_path / "img"
    img.mkdir()
    from PIL import Image

    Image.new("RGB", (40, 30)).save(img / "cross_a.png")
    (tmp_path / "c.xml").write_text(
        '<?xml version="1.0"?><document><chunk><sensors><sensor id="0" type="frame"><resolution width="40" '
        'height="30"/><calibration type="frame" class="initial"><resolution width="40" height="30"/><f>10</f>'
        '</calibration><calibration type="frame" class="adjusted"><resolution width="40" height="30"/><f>50</f>'
        '<cx>1.5</cx><cy>-2.25</cy><b1>0.5</b1><k1>0.1</k1><k2>0.01</k2><k3>0.001</k3><p1>0.003</p1><p2>-0.004</p2>'
        '</calibration></sensor></sensors><cameras><camera id="0" sensor_id="0" label="cross_a"><transform>'
        '1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</transform></camera></cameras></chunk></document>')
    cams, unaligned, _ = metashape_cameras(tmp_path / "c.xml", img)
    assert unaligned == [] and cams[0].image == img / "cross_a.png"
    assert cams[0].intrinsics == {"fl_x": 50.5, "fl_y": 50.0, "cx": 21.5, "cy": 12.75, "w": 40, "h": 30,
                                  "k1": 0.1, "k2": 0.01, "k3": 0.001, "p1": -0.004, "p2": 0.003}
    # Metashape's camera axes are OpenCV's: identity camera-to-chunk looks along +z, i.e. OpenGL -z flipped
    assert np.allclose(cams[0].c2w_gl[:3, :3], np.diag([1.0, -1.0, -1.0]))


def test_nerfstudio_round_trip(truth, synthetic_tiny_capture, tmp_path):
    m = truth[0]
    ns = tmp_path / "ns"
    ns.mkdir()
    shutil.copytree(synthetic_tiny_capture / "images", ns / "images")
    # as ns-process-data writes it: poses in the rotated frame; the mesh here is in the original (COLMAP) one
    write_nerfstudio(_relocated(m, synthetic_tiny_capture, ns), ns / "transforms.json", applied_transform=NS_APPLIED)
    import_nerfstudio(ns / "transforms.json", ImportOptions(mesh=synthetic_tiny_capture / "mesh.obj",
                                                            out=tmp_path / "capture", copy=True),
                      undo_applied_transform=True)
    _assert_same_cameras(tmp_path / "capture", truth)
    doc = json.loads((tmp_path / "capture" / "capture.json").read_text())
    assert doc["mesh"] == "mesh.obj" and all(f["file_path"].startswith("images/") for f in doc["frames"])
    # without the undo, the poses are the file's own (rotated by applied_transform)
    import_nerfstudio(ns / "transforms.json", ImportOptions(mesh=synthetic_tiny_capture / "mesh.obj",
                                                            out=tmp_path / "capture2"))
    got = load_manifest(tmp_path / "capture2" / "capture.json", scene_scale=1.0, allow_outside_paths=True)
    a = np.eye(4)
    a[:3] = NS_APPLIED
    assert np.abs(got.frames[7].c2w_gl - a @ m.frames[7].c2w_gl).max() < 1e-12


def _relocated(m, capture: Path, folder: Path):
    """The manifest with its frames' images pointing into `folder`/images (same files, copied)."""
    from dataclasses import replace

    frames = tuple(replace(f, file_path=(folder / "images" / f.file_path.name).resolve()) for f in m.frames)
    return replace(m, frames=frames)


# ---------------------------------------------------------------------------------------------- errors


def _cli(args, capsys) -> tuple[int, str]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    errors = [e for e in err if e.startswith("polarface: error:")]
    assert rc != 0 and len(errors) == 1, err
    return rc, errors[0]


@pytest.fixture(scope="module")
def colmap_model(truth, tmp_path_factory):
    return write_colmap(truth[0], tmp_path_factory.mktemp("model") / "sparse", binary=True)


def _base(model, capture, out):
    return ["import", "colmap", model, "--images", capture / "images", "--mesh", capture / "mesh.obj", "--out", out]


def test_error_missing_image(colmap_model, synthetic_tiny_capture, tmp_path, capsys):
    images = tmp_path / "images"
    shutil.copytree(synthetic_tiny_capture / "images", images)
    (images / "parallel_photo_0018.png").unlink()
    _, err = _cli(["import", "colmap", colmap_model, "--images", images, "--mesh", synthetic_tiny_capture / "mesh.obj",
                    "--out", tmp_path / "out"], capsys)
    assert str(colmap_model) in err and "'parallel_photo_0018.png' not found" in err and "image_id" in err
    assert not (tmp_path / "out").exists()


def test_image_without_camera_is_a_warning(colmap_model, synthetic_tiny_capture, tmp_path, capsys):
    images = tmp_path / "images"
    shutil.copytree(synthetic_tiny_capture / "images", images)
    shutil.copy(images / "cross_photo_0016.png", images / "cross_photo_extra.png")
    rc = main(["import", "colmap", str(colmap_model), "--images", str(images), "--mesh",
               str(synthetic_tiny_capture / "mesh.obj"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 0 and "1 image(s) have no camera" in err and "cross_photo_extra.png" in err


def test_error_polarization_with_no_frames(colmap_model, synthetic_tiny_capture, tmp_path, capsys):
    _, err = _cli(_base(colmap_model, synthetic_tiny_capture, tmp_path / "out") + ["--cross", "*nothing*",
                                                                                   "--skip-unpolarized"], capsys)
    assert "no frame has polarization 'cross'" in err
    _, err = _cli(_base(colmap_model, synthetic_tiny_capture, tmp_path / "out") + ["--cross", "*nothing*"], capsys)
    assert "35 image(s) have no polarization" in err and "cross_video_0000.png" in err
    _, err = _cli(_base(colmap_model, synthetic_tiny_capture, tmp_path / "out") + ["--cross", "*photo*"], capsys)
    assert "matches both the cross and the parallel rule" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("how", ["moved", "scaled"])
def test_error_mesh_outside_every_view(colmap_model, synthetic_tiny_capture, tmp_path, capsys, how):
    raw = load_mesh(synthetic_tiny_capture / "mesh.obj")
    pos = raw.positions + np.array([0.0, 0.0, 5.0]) if how == "moved" else raw.positions * 100.0
    write_obj(tmp_path / "wrong.obj", pos, raw.faces, raw.corner_uvs)
    args = _base(colmap_model, synthetic_tiny_capture, tmp_path / "out")
    args[args.index("--mesh") + 1] = tmp_path / "wrong.obj"
    _, err = _cli(args, capsys)
    assert "wrong.obj" in err and ("outside every camera's view" in err if how == "moved" else "inside the mesh" in err)
    assert "frame and units" in err and not (tmp_path / "out").exists()


def test_error_unsupported_camera_model(truth, synthetic_tiny_capture, tmp_path, capsys):
    model = write_colmap(truth[0], tmp_path / "fish", binary=False, models={2: "OPENCV_FISHEYE"})
    _, err = _cli(_base(model, synthetic_tiny_capture, tmp_path / "out"), capsys)
    assert "camera model OPENCV_FISHEYE" in err and "SIMPLE_RADIAL" in err and "camera 2" in err


def test_error_image_size_mismatch(truth, synthetic_tiny_capture, tmp_path, capsys):
    from dataclasses import replace

    m = truth[0]
    half = tuple(replace(f, camera=replace(f.camera, intrinsics=replace(f.camera.intrinsics, width=192, height=108)))
                 if f.kind == "photo" else f for f in m.frames)
    model = write_colmap(replace(m, frames=half), tmp_path / "half", binary=False)
    _, err = _cli(_base(model, synthetic_tiny_capture, tmp_path / "out"), capsys)
    assert "is 384x216 pixels but its camera is 192x108" in err


def test_error_output_inside_input_and_existing(colmap_model, synthetic_tiny_capture, tmp_path, capsys):
    _, err = _cli(_base(colmap_model, synthetic_tiny_capture, synthetic_tiny_capture / "images" / "cap"), capsys)
    assert "lies inside an input folder" in err
    assert not (synthetic_tiny_capture / "images" / "cap").exists()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "capture.json").write_text("{}")
    _, err = _cli(_base(colmap_model, synthetic_tiny_capture, tmp_path / "out"), capsys)
    assert "capture.json: already exists" in err


def test_error_val_every_and_model_folder(colmap_model, synthetic_tiny_capture, tmp_path, capsys):
    _, err = _cli(_base(colmap_model, synthetic_tiny_capture, tmp_path / "out") + ["--val-every", "1"], capsys)
    assert "--val-every" in err and "hold out all" in err
    _, err = _cli(_base(tmp_path, synthetic_tiny_capture, tmp_path / "out"), capsys)
    assert "no COLMAP model here" in err


def test_error_metashape_inputs(truth, synthetic_tiny_capture, tmp_path, capsys):
    xml = write_metashape(truth[0], tmp_path / "c.xml", chunk_rotation=np.eye(3), chunk_translation=[0, 0, 0],
                          chunk_scale=1.0)
    base = ["import", "metashape", xml, "--images", synthetic_tiny_capture / "images", "--mesh",
            synthetic_tiny_capture / "mesh.obj", "--out", tmp_path / "out"]
    text = xml.read_text()
    xml.write_text(text.replace("<k1>", "<b2>0.3</b2><k1>", 1))
    _, err = _cli(base, capsys)
    assert "sensor 0" in err and "b2 = 0.3" in err
    xml.write_text(text.replace('type="frame"', 'type="fisheye"', 1))
    _, err = _cli(base, capsys)
    assert "sensor 0 is a 'fisheye' camera" in err
    xml.write_text(text.replace('label="cross_video_0001"', 'label="cross_video_9999"'))
    _, err = _cli(base, capsys)
    assert "camera 'cross_video_9999'" in err and "not found" in err
    xml.write_text("<document><chunk></chunk></document>")
    _, err = _cli(base, capsys)
    assert "no <chunk> with <sensors> and <cameras>" in err
    assert not (tmp_path / "out").exists()


def test_error_nerfstudio_inputs(truth, synthetic_tiny_capture, tmp_path, capsys):
    doc = json.loads(write_nerfstudio(truth[0], tmp_path / "t.json").read_text())
    base = ["import", "nerfstudio", tmp_path / "t.json", "--mesh", synthetic_tiny_capture / "mesh.obj",
            "--out", tmp_path / "out"]
    for change, expect in ((lambda d: d.update(camera_model="OPENCV_FISHEYE"), "'OPENCV_FISHEYE' is not supported"),
                           (lambda d: d["frames"][4].pop("fl_x"), "frame 4, key 'fl_x': missing"),
                           (lambda d: d["frames"][2].update(k4=0.1), "frame 2, key 'k4'"),
                           (lambda d: d["frames"][1].update(transform_matrix=[[1, 0], [0, 1]]),
                            "frame 1, key 'transform_matrix'")):
        d = json.loads(json.dumps(doc))
        change(d)
        (tmp_path / "t.json").write_text(json.dumps(d))
        _, err = _cli(base, capsys)
        assert expect in err, err
    (tmp_path / "t.json").write_text(json.dumps(doc))
    _, err = _cli(base + ["--undo-applied-transform"], capsys)
    assert "key 'applied_transform': missing" in err
    assert not (tmp_path / "out").exists()


def test_nerfstudio_frame_names_split_by_repeated_patterns(truth, synthetic_tiny_capture, tmp_path, capsys):
    """ns-process-data renames the images frame_00001.png ... in their sorted order (cross_* before
    parallel_*): repeated --cross / --parallel patterns all count, N-M ranges split the numbered names,
    and the default rule's error names the flags."""
    from dataclasses import replace

    m = truth[0]
    ns = tmp_path / "ns"
    (ns / "images").mkdir(parents=True)
    order = sorted(m.frames, key=lambda f: f.file_path.name)
    frames, pol = [], {}
    for i, f in enumerate(order):
        dst = ns / "images" / f"frame_{i + 1:05d}.png"
        shutil.copy(f.file_path, dst)
        frames.append(replace(f, file_path=dst.resolve()))
        pol[dst.name] = f.polarization
    write_nerfstudio(replace(m, frames=tuple(frames)), ns / "transforms.json")
    n_cross = sum(p == "cross" for p in pol.values())
    assert 4 < n_cross < len(order)
    base = ["import", "nerfstudio", ns / "transforms.json", "--mesh", synthetic_tiny_capture / "mesh.obj"]
    _, err = _cli(base + ["--out", tmp_path / "out0"], capsys)
    assert "--cross" in err and "--parallel" in err, err
    # the cross range given in two parts, the parallel one as a range and a glob on one file name
    last = f"frame_{len(order):05d}.png"
    rc = main([str(a) for a in base + ["--out", tmp_path / "out", "--cross", "1-4", "--cross", f"5-{n_cross}",
                                       "--parallel", f"{n_cross + 1}-{len(order) - 1}", "--parallel", last]])
    assert rc == 0, capsys.readouterr().err
    got = load_manifest(tmp_path / "out" / "capture.json", scene_scale=1.0, allow_outside_paths=True)
    assert len(got.frames) == len(order)
    assert all(f.polarization == pol[f.file_path.name] for f in got.frames)


def test_colmap_rig_with_a_non_reference_sensor(truth, synthetic_tiny_capture, tmp_path):
    """COLMAP >= 3.12 poses frames of rigs: an image of a rig's second sensor is at
    sensor_from_rig * rig_from_world, which the importer must compose (pycolmap does)."""
    import pycolmap

    a, b = truth[0].frames[20], truth[0].frames[21]
    rec = pycolmap.Reconstruction()
    i = a.camera.intrinsics
    for cid in (1, 2):
        cam = pycolmap.Camera.create_from_model_name(cid, "PINHOLE", i.fx, i.width, i.height)
        cam.params = [i.fx, i.fy, i.cx, i.cy]
        rec.add_camera(cam)
    w2c_a, w2c_b = np.linalg.inv(a.camera.c2w), np.linalg.inv(b.camera.c2w)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(rec.cameras[1].sensor_id)
    rig.add_sensor(rec.cameras[2].sensor_id, pycolmap.Rigid3d((w2c_b @ a.camera.c2w)[:3]))
    rec.add_rig(rig)
    images = [pycolmap.Image(name=Path(f.name).name, camera_id=k + 1, image_id=k + 1) for k, f in enumerate((a, b))]
    frame = pycolmap.Frame(frame_id=1, rig_id=1)
    for im in images:
        frame.add_data_id(im.data_id)
    frame.rig_from_world = pycolmap.Rigid3d(w2c_a[:3])
    rec.add_frame(frame)
    for im in images:
        im.frame_id = 1
        rec.add_image(im)
    rec.write_text(tmp_path)
    assert "CAMERA 2 1" in (tmp_path / "rigs.txt").read_text()  # a sensor with its own pose in the rig
    cams, _ = colmap_cameras(tmp_path, synthetic_tiny_capture / "images")
    assert [c.name for c in cams] == [Path(a.name).name, Path(b.name).name]
    for c, f in zip(cams, (a, b)):
        assert np.abs(c.c2w_gl - f.c2w_gl).max() < 1e-6 * truth[1]
