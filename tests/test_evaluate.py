"""`polarface evaluate`: the ground truth scores (near) perfectly on the held-out frames of its own
synthetic capture, a wrong run does not, the report and comparison images are written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from polarface.cli import main
from polarface.errors import InputError
from polarface.io.eval_scores import EvalReport, FrameScore
from polarface.io.images import read_image
from polarface.jobs.evaluate import evaluate_run, format_report, heat_map
from polarface.rundir import read_textures, write_textures


@pytest.fixture(scope="module")
def gt_eval(synthetic_tiny_capture, tmp_path_factory):
    """The CLI run on the ground truth (all val frames) plus a small render request."""
    cap = synthetic_tiny_capture
    tmp = tmp_path_factory.mktemp("eval_gt")
    manifest = json.loads((cap / "capture.json").read_text())
    fr = dict(manifest["frames"][0])
    scale = 0.25
    request = {"format": "polarface-capture/1", "camera_model": "PINHOLE", "frames": [{
        "file_path": "req_view.exr", "transform_matrix": fr["transform_matrix"], "polarization": "parallel",
        "fl_x": fr["fl_x"] * scale, "fl_y": fr["fl_y"] * scale, "cx": fr["cx"] * scale, "cy": fr["cy"] * scale,
        "w": int(fr["w"] * scale), "h": int(fr["h"] * scale)}]}
    req = tmp / "request.json"
    req.write_text(json.dumps(request))
    out, js = tmp / "out", tmp / "report.json"
    rc = main(["evaluate", str(cap / "ground_truth"), str(cap), "--json", str(js), "--out", str(out),
               "--requests", str(req), "--quiet"])
    return {"rc": rc, "out": out, "json": json.loads(js.read_text()), "path": js, "manifest": manifest}


def test_cli_returns_zero(gt_eval):
    assert gt_eval["rc"] == 0


def test_ground_truth_scores_on_every_val_frame(gt_eval):
    rep = gt_eval["json"]
    val = [f for f in gt_eval["manifest"]["frames"] if f.get("split") == "val"]
    assert len(rep["frames"]) == len(val) > 0
    assert {f["name"] for f in rep["frames"]} == {f["file_path"] for f in val}
    for f in rep["frames"]:
        psnr = float("inf") if f["psnr"] == "inf" else f["psnr"]
        assert psnr >= 50.0, f
        assert f["ssim"] > 0.99, f
        assert f["flip"] < 0.01, f
        assert f["pixels"] > 1000
    lights = {f["light"] for f in rep["frames"]}
    assert lights == {"co-located", "novel"}  # the tiny preset has a novel-light val view per polarization


def test_report_means_and_lpips_null_with_reason(gt_eval):
    rep = gt_eval["json"]
    assert rep["format"] == "polarface-eval/1"
    for group in ("all", "cross", "parallel", "co-located", "novel"):
        m = rep["means"][group]
        assert set(m) == {"frames", "psnr", "ssim", "flip", "lpips"}
        assert m["frames"] >= 1
    assert rep["means"]["cross"]["frames"] + rep["means"]["parallel"]["frames"] == len(rep["frames"])
    from polarface.eval.metrics import lpips_weights_status

    ok, _ = lpips_weights_status()
    if ok:
        assert isinstance(rep["means"]["all"]["lpips"], float)
    else:
        assert rep["means"]["all"]["lpips"] is None
        assert all(f["lpips"] is None for f in rep["frames"])
        assert isinstance(rep["lpips_reason"], str) and rep["lpips_reason"]


def test_report_reads_as_types_and_writes_back_the_same_bytes(gt_eval):
    path = gt_eval["path"]
    text = path.read_text()
    rep = EvalReport.read(path)
    assert rep.to_json() == json.loads(text)
    assert json.dumps(rep.to_json(), indent=2, allow_nan=False) + "\n" == text
    assert rep.means.all.frames == len(rep.frames) == rep.means.cross.frames + rep.means.parallel.frames
    assert rep.means.co_located.frames + rep.means.novel.frames == len(rep.frames)
    assert [g for g, _ in rep.means.groups()] == list(gt_eval["json"]["means"])


@pytest.mark.parametrize("change, key, expected", [
    (lambda d: d["means"]["all"].pop("psnr"), "means.all.psnr", 'a number or "inf"'),
    (lambda d: d["frames"][1].update(ssim="0.99"), "frames[1].ssim", 'a number or "inf"'),
    (lambda d: d["frames"][0].update(pixels=None), "frames[0].pixels", "an integer"),
    (lambda d: d["means"].update(everything={}), "means.everything", "one of all, cross, parallel, co-located, novel"),
    (lambda d: d.update(format="polarface-eval/0"), "format", "'polarface-eval/1'"),
    (lambda d: d.update(notes="one note"), "notes", "a list"),
])
def test_a_malformed_report_is_one_input_error_naming_the_key(gt_eval, tmp_path, change, key, expected):
    d = json.loads(gt_eval["path"].read_text())
    change(d)
    path = tmp_path / "report.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        EvalReport.read(path)
    assert e.value.file == str(path) and e.value.key == key and e.value.expected == expected, str(e.value)
    assert "\n" not in str(e.value)


def test_a_non_finite_score_is_inf_in_the_report_and_null_in_benchmark_scores():
    f = FrameScore(name="a.exr", polarization="cross", kind="photo", light="novel", psnr=float("inf"), ssim=1.0,
                   flip=0.0, lpips=None, pixels=7)
    assert f.to_json()["psnr"] == "inf" and f.to_json(nonfinite_null=True)["psnr"] is None
    assert FrameScore.from_json(f.to_json(), "r.json", "frames[0]") == f
    back = FrameScore.from_json(f.to_json(nonfinite_null=True), "s.json", "frames[0]", nonfinite_null=True)
    assert np.isnan(back.psnr) and back.lpips is None and back.to_json(nonfinite_null=True) == f.to_json(nonfinite_null=True)


def test_compare_pngs_and_request_renders(gt_eval):
    out = gt_eval["out"]
    for f in gt_eval["json"]["frames"]:
        img = read_image(out / f"{Path(f['name']).stem}_compare.png")
        w, h = next((fr["w"], fr["h"]) for fr in gt_eval["manifest"]["frames"] if fr["file_path"] == f["name"])
        assert img.bit_depth == 8 and img.pixels.shape[:2] == (h, 3 * w)
    assert len(gt_eval["json"]["renders"]) == 1
    exr = Path(gt_eval["json"]["renders"][0])
    assert exr.is_file() and exr.with_suffix(".png").is_file()
    assert read_image(exr).pixels.max() > 0


def test_wrong_albedo_scores_clearly_lower(synthetic_tiny_capture, tmp_path):
    cap = synthetic_tiny_capture
    run = tmp_path / "wrong_run"
    shutil.copytree(cap / "ground_truth", run)
    tex = read_textures(run)
    write_textures(run, {"diffuse_albedo": tex["diffuse_albedo"] * 0.7})
    val = [f for f in json.loads((cap / "capture.json").read_text())["frames"] if f.get("split") == "val"]
    pick = [Path(val[0]["file_path"]).stem, Path(val[-1]["file_path"]).stem]  # a cross and a parallel frame
    rep = evaluate_run(run, cap, progress=False, frames=pick)
    assert isinstance(rep, EvalReport) and len(rep.frames) == 2
    assert {f.polarization for f in rep.frames} == {"cross", "parallel"}
    for f in rep.frames:
        assert f.psnr < 35.0, f
        assert f.flip > 0.01, f
    assert (run / "eval" / "report.json").is_file()
    assert (run / "eval" / f"{pick[0]}_compare.png").is_file()
    text = format_report(rep)
    assert pick[0] in text and "mean cross" in text


def test_no_val_frames_is_an_input_error(synthetic_tiny_capture, tmp_path):
    cap = synthetic_tiny_capture
    m = json.loads((cap / "capture.json").read_text())
    m["mesh"] = str(cap / "mesh.obj")
    for f in m["frames"]:
        f["split"] = "train"
    (tmp_path / "capture.json").write_text(json.dumps(m))
    with pytest.raises(InputError) as e:
        evaluate_run(cap / "ground_truth", tmp_path, out_dir=tmp_path / "out", progress=False,
                     allow_outside_paths=True)  # the mesh lies in another folder
    assert e.value.key == "split" and "capture.json" in str(e.value)
    assert main(["evaluate", str(cap / "ground_truth"), str(tmp_path), "--out", str(tmp_path / "o"), "--quiet",
                 "--allow-outside-paths"]) == 2


def test_heat_map_ramp():
    err = np.array([[0.0, 0.05, 1.0]], np.float32)
    rgb = heat_map(err, np.array([[True, True, False]]))
    assert rgb.shape == (1, 3, 3)
    assert rgb[0, 0].max() < 0.05  # zero error is (near) black
    assert rgb[0, 1].sum() > rgb[0, 0].sum()
    assert np.allclose(rgb[0, 2], 0.12)  # outside the mask: grey
