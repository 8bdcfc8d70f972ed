"""Blender (a real glTF client) imports the GLB that `polarface export` writes, wires its Principled BSDF,
and renders the head like polarface's own renderer does (tools/blender/render_gltf.py).

The stated view: the camera of the tiny synthetic capture's held-out frontal frame (`cross_photo_0034`,
its rotation and centre), a 192x108 pinhole with that frame's field of view, a point light at the
camera (the flash, co-located), both polarizations' terms (`parallel`). The run directory is the
capture's ground truth with its ambient map removed (the ambient term is not exported).
Cycles CPU, 16 samples, direct light only. Exposure is matched by the least-squares scale over the
pixels both renders cover; PSNR and FLIP are on the display-encoded images over those pixels
(polarface.eval.metrics, as `polarface evaluate` measures).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from polarface.cli import main
from polarface.eval.metrics import flip, psnr, to_display
from polarface.export.roughness import fit_roughness
from polarface.io.images import read_image, write_exr

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "blender" / "render_gltf.py"
FRAME = "images/cross_photo_0034.png"
SIZE = (192, 108)

#: Measured (Blender 3.4.1, Cycles, 16 spp): 19.6 dB (docs/export.md). The BRDFs differ (Principled:
#: GGX + Smith + a Disney diffuse with retro-reflection; polarface: two-lobe Blinn-Phong + Cook-Torrance G +
#: Ashikhmin-Shirley, whose diffuse falls off faster towards grazing), so the bound says how much.
MIN_PSNR_DB = 18.0
MAX_FLIP = 0.40  # measured 0.344 (mean LDR-FLIP, default 67 ppd)
#: The normal-map convention: tilting every normal 20° towards +v and 8° towards +u changes Blender's
#: render the way it changes polarface's (correlation of the two change images, measured 0.96); the same
#: export with the green channel flipped (the classic convention slip) does not (measured -0.52).
MIN_RESPONSE_CORRELATION = 0.9
MAX_FLIPPED_CORRELATION = 0.0

pytestmark = pytest.mark.skipif(shutil.which("blender") is None,
                                reason="blender not installed (.ci/run installs Debian's blender)")


def _run_dir_copy(src: Path, dst: Path, flip_green: bool, tilt: bool) -> Path:
    shutil.copytree(src, dst)
    (dst / "textures" / "ambient.exr").unlink(missing_ok=True)
    n = read_image(dst / "textures" / "normal.exr").pixels[..., :3].astype(np.float64)
    if tilt:  # a strong, direction-revealing relief on top of the skin's: tilt 20° towards +v, 8° towards +u
        n = n + np.array([math.tan(math.radians(8.0)), math.tan(math.radians(20.0)), 0.0]) * n[..., 2:3]
    if flip_green:
        n[..., 1] = -n[..., 1]
    write_exr(dst / "textures" / "normal.exr", (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32))
    (dst / "textures" / "normal.png").unlink(missing_ok=True)
    return dst


def _request(capture: Path, out: Path) -> dict:
    manifest = json.loads((capture / "capture.json").read_text())
    frame = next(f for f in manifest["frames"] if f["file_path"] == FRAME)
    w, h = SIZE
    fl = float(frame.get("fl_x", manifest.get("fl_x"))) * w / float(frame.get("w", manifest.get("w")))
    request = {"format": "polarface-capture/1", "mesh": str(capture / "mesh.obj"), "camera_model": "PINHOLE",
               "light": {"intensity": 10.0},
               "frames": [{"file_path": "view.exr", "transform_matrix": frame["transform_matrix"],
                           "polarization": "parallel", "fl_x": fl, "fl_y": fl, "cx": w / 2, "cy": h / 2,
                           "w": w, "h": h}]}
    out.write_text(json.dumps(request))
    return request["frames"][0]


def _matched(ref: np.ndarray, test: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(PSNR dB, mean FLIP) of `test` against `ref` after the least-squares exposure scale over `mask`,
    both display-encoded (polarface.eval.metrics)."""
    s = float(np.sum(ref[mask] * test[mask]) / np.sum(test[mask] ** 2))
    a, b = to_display(ref), to_display(test * s)
    return psnr(b, a, mask), flip(b, a, mask)


@pytest.mark.slow
def test_blender_imports_and_renders_like_polarface(synthetic_tiny_capture, tmp_path):
    gt = synthetic_tiny_capture / "ground_truth"
    runs = {"skin": _run_dir_copy(gt, tmp_path / "skin", flip_green=False, tilt=False),
            "tilt": _run_dir_copy(gt, tmp_path / "tilt", flip_green=False, tilt=True),
            "tilt_flipped": _run_dir_copy(gt, tmp_path / "tilt_flipped", flip_green=True, tilt=True)}
    frame = _request(synthetic_tiny_capture, tmp_path / "request.json")
    pf = {}
    for name in ("skin", "tilt"):
        assert main(["render", str(runs[name]), "--cameras", str(tmp_path / "request.json"), "--out",
                     str(tmp_path / f"polarface_{name}"), "--quiet", "--allow-outside-paths"]) == 0  # its mesh key
        pf[name] = read_image(tmp_path / f"polarface_{name}" / "view.exr").pixels[..., :3]
    pf_mask = read_image(tmp_path / "polarface_skin" / "view_mask.png").pixels[..., 0] > 0.5
    for name, run in runs.items():  # Blender 3.x reads the gain from specularColorTexture only
        assert main(["export", str(run), "--format", "glb", "--out", str(tmp_path / f"{name}.glb"),
                     "--gltf-specular", "color"]) == 0
    # the default form (the gain in specularTexture.a): what Blender 3.4 makes of it
    assert main(["export", str(runs["skin"]), "--format", "glb", "--out", str(tmp_path / "skin_weight.glb")]) == 0
    names = [*runs, "skin_weight"]

    centre = np.asarray(frame["transform_matrix"], dtype=np.float64)[:3, 3].tolist()
    job = {"glbs": [{"path": str(tmp_path / f"{n}.glb"), "out": str(tmp_path / f"blender_{n}.exr")} for n in names],
           "camera": {"transform_matrix": frame["transform_matrix"], "fl_x": frame["fl_x"], "w": SIZE[0],
                      "h": SIZE[1]},
           "light_position": centre, "samples": 16, "report": str(tmp_path / "blender.json")}
    (tmp_path / "job.json").write_text(json.dumps(job))
    proc = subprocess.run(["blender", "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                           str(SCRIPT), "--", str(tmp_path / "job.json")],
                          check=False, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "blender.json").read_text())

    entry = report["renders"][0]
    assert entry["meshes"] == 1
    inputs = entry["inputs"]
    base = inputs["Base Color"]
    assert base["linked"] and base["from_node"] == "TEX_IMAGE" and base["images"][0]["colorspace"] == "sRGB"
    normal = inputs["Normal"]
    assert normal["linked"] and normal["from_node"] == "NORMAL_MAP" and normal["normal_map_space"] == "TANGENT"
    assert normal["images"][0]["colorspace"] == "Non-Color" and normal["normal_map_strength"] == 1.0
    assert inputs["Specular"]["linked"] and inputs["Specular"]["images"], inputs["Specular"]
    assert inputs["Roughness"]["value"] == pytest.approx(fit_roughness(0.4).roughness, abs=1e-5)
    assert inputs["Metallic"]["value"] == 0.0
    # specularTexture: Blender 3.4's importer keeps it on its (non-rendering) glTF Material Output node and
    # derives the Principled Specular from the specular colour alone (factor 1: Specular 0.5, F0 = 0.04).
    weight = report["renders"][names.index("skin_weight")]
    assert not weight["inputs"]["Specular"]["linked"], weight["inputs"]["Specular"]
    assert weight["inputs"]["Specular"]["value"] == pytest.approx(0.5, abs=1e-6)
    assert any(v["linked"] and v["images"] for v in weight["gltf_output"].values()), weight["gltf_output"]

    bl, bl_mask = {}, None
    for n in names:
        img = read_image(tmp_path / f"blender_{n}.exr").pixels
        bl[n] = img[..., :3]
        bl_mask = img[..., 3] > 0.5 if bl_mask is None else bl_mask & (img[..., 3] > 0.5)
    mask = pf_mask & bl_mask
    overlap = float(mask.sum() / pf_mask.sum())
    psnr_db, flip_mean = _matched(pf["skin"], bl["skin"], mask)
    d_pf = (pf["tilt"] - pf["skin"]).sum(-1)[mask]
    r_good = float(np.corrcoef(d_pf, (bl["tilt"] - bl["skin"]).sum(-1)[mask])[0, 1])
    r_flip = float(np.corrcoef(d_pf, (bl["tilt_flipped"] - bl["skin"]).sum(-1)[mask])[0, 1])
    psnr_w, flip_w = _matched(pf["skin"], bl["skin_weight"], mask)
    print(f"blender {report['blender']}: PSNR {psnr_db:.2f} dB, FLIP {flip_mean:.4f}, mask overlap {overlap:.3f}, normal-map response "
          f"correlation {r_good:.3f} (green flipped: {r_flip:.3f}); specularTexture form (gain lost): "
          f"PSNR {psnr_w:.2f} dB, FLIP {flip_w:.4f}")
    assert overlap > 0.97
    assert psnr_db >= MIN_PSNR_DB
    assert flip_mean <= MAX_FLIP
    assert r_good >= MIN_RESPONSE_CORRELATION
    assert r_flip <= MAX_FLIPPED_CORRELATION


#: OBJ + MTL: Blender's default OBJ importer (wm.obj_import, 3.4.1) against the glTF (colour form) render
#: of the same run, same camera and light. Measured on the smoke run: 37.1 dB as imported (normal.png and
#: specular.png read as sRGB, the specular map straight into Specular), 82.0 dB after the export's
#: <stem>_blender.py (docs/export.md, "OBJ in Blender").
MIN_OBJ_FIXED_PSNR_DB = 50.0
MAX_OBJ_PLAIN_PSNR_DB = 45.0


def _render(job: dict, tmp_path: Path) -> dict:
    """Run tools/blender/render_gltf.py on `job`; its report."""
    job = {**job, "report": str(tmp_path / "blender.json")}
    (tmp_path / "job.json").write_text(json.dumps(job))
    proc = subprocess.run(["blender", "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                           str(SCRIPT), "--", str(tmp_path / "job.json")],
                          check=False, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((tmp_path / "blender.json").read_text())


@pytest.mark.slow
def test_blender_reads_the_obj_export_right_only_with_its_script(synthetic_tiny_capture, smoke_run, tmp_path):
    """The OBJ export in Blender: as imported, the data maps are read as sRGB colour (no MTL option
    changes that); the shipped <stem>_blender.py makes them Non-Color, wires the normal map and the
    specular scale, and the render then matches the glTF export's."""
    frame = _request(synthetic_tiny_capture, tmp_path / "request.json")
    obj = tmp_path / "obj" / "head.obj"
    assert main(["export", str(smoke_run), "--format", "obj", "--out", str(obj)]) == 0
    script = obj.parent / "head_blender.py"
    assert script.is_file()
    assert main(["export", str(smoke_run), "--format", "glb", "--out", str(tmp_path / "head.glb"),
                 "--gltf-specular", "color"]) == 0
    items = {"glb": {"path": str(tmp_path / "head.glb")}, "plain": {"path": str(obj)},
             "fixed": {"path": str(obj), "script": str(script)}}
    for name, item in items.items():
        item["out"] = str(tmp_path / f"blender_{name}.exr")
    centre = np.asarray(frame["transform_matrix"], dtype=np.float64)[:3, 3].tolist()
    report = _render({"glbs": list(items.values()), "light_position": centre, "samples": 16,
                      "camera": {"transform_matrix": frame["transform_matrix"], "fl_x": frame["fl_x"],
                                 "w": SIZE[0], "h": SIZE[1]}}, tmp_path)
    plain, fixed = (report["renders"][i]["inputs"] for i in (1, 2))

    # as Blender imports it: every image sRGB, the specular map straight into Specular
    assert plain["Normal"]["images"][0]["colorspace"] == "sRGB"
    assert plain["Specular"]["from_node"] == "TEX_IMAGE" and plain["Specular"]["images"][0]["colorspace"] == "sRGB"
    # after the shipped script: data maps Non-Color, base colour sRGB, the normal map wired, F0 = 0.04 k_s
    assert fixed["Base Color"]["from_node"] == "TEX_IMAGE"
    assert fixed["Base Color"]["images"][0]["colorspace"] == "sRGB"
    normal = fixed["Normal"]
    assert normal["linked"] and normal["from_node"] == "NORMAL_MAP" and normal["normal_map_space"] == "TANGENT"
    assert normal["images"][0]["image"] == "normal.png" and normal["images"][0]["colorspace"] == "Non-Color"
    assert normal["normal_map_strength"] == 1.0
    spec = fixed["Specular"]
    assert spec["images"][0]["image"] == "specular.png" and spec["images"][0]["colorspace"] == "Non-Color"
    gain = read_image(smoke_run / "textures" / "specular_gain.exr").pixels[..., 0]
    scale = max(float(gain.max()), 1.0)  # specular.png holds k_s / scale; Blender's F0 = 0.08 Specular
    assert spec["from_node"] == "MATH" and spec["math"]["operation"] == "MULTIPLY"
    assert spec["math"]["value"] == pytest.approx(0.5 * scale, rel=1e-4)
    alpha = json.loads((smoke_run / "material.json").read_text())["roughness_blend"]
    assert fixed["Roughness"]["value"] == pytest.approx(fit_roughness(alpha).roughness, abs=1e-5)

    img = {n: read_image(tmp_path / f"blender_{n}.exr").pixels for n in items}
    mask = np.logical_and.reduce([v[..., 3] > 0.5 for v in img.values()])
    assert mask.sum() > 0.9 * (img["glb"][..., 3] > 0.5).sum()  # the same head in the same place
    ref = to_display(img["glb"][..., :3])
    fixed_db = psnr(to_display(img["fixed"][..., :3]), ref, mask)
    plain_db = psnr(to_display(img["plain"][..., :3]), ref, mask)
    print(f"OBJ vs glTF in Blender {report['blender']}: as imported {plain_db:.1f} dB, with the script {fixed_db:.1f} dB")
    assert fixed_db >= MIN_OBJ_FIXED_PSNR_DB
    assert plain_db <= MAX_OBJ_PLAIN_PSNR_DB
