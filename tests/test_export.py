"""`polarface export`: glTF (Khronos validator, the glTF spec's tangent-space rule), USD (reopened with
pxr), OBJ/MTL (reread), the α → GGX fit and the SSS albedo inversion, and the command's errors."""

from __future__ import annotations

import itertools
import json
import math
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pygltflib
import pytest
import torch

from polarface.cli import main
from polarface.export.roughness import fit_roughness, ggx_distribution
from polarface.export.sss import random_walk_albedo, single_scattering_albedo
from polarface.geometry.mesh import build_mesh
from polarface.io.colour import srgb_to_linear
from polarface.io.meshes import load_mesh
from polarface.rundir import read_run_dir
from polarface.shading.normal_map import apply_normal_map

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / "tools" / "gltf-validator"


@pytest.fixture(scope="module")
def exports(synthetic_tiny_capture, tmp_path_factory) -> dict[str, Path]:
    """Every format, from the tiny capture's ground-truth run directory (with --sss)."""
    out = tmp_path_factory.mktemp("exports")
    run = synthetic_tiny_capture / "ground_truth"
    paths = {"glb": out / "head.glb", "gltf": out / "gltf" / "head.gltf", "usd": out / "usd" / "head.usda",
             "obj": out / "obj" / "head.obj"}
    for fmt, path in paths.items():
        assert main(["export", str(run), "--format", fmt, "--out", str(path), "--sss"]) == 0
    paths["glb_color"] = out / "head_color.glb"  # the Blender 3.x form
    assert main(["export", str(run), "--format", "glb", "--out", str(paths["glb_color"]), "--sss",
                 "--gltf-specular", "color"]) == 0
    paths["run"] = run
    return paths


# ------------------------------------------------------------------------------------------------ glTF

def _validate(*paths: Path) -> list[dict]:
    """The Khronos glTF validator's reports (tools/gltf-validator/validate.js)."""
    node = shutil.which("node")
    if node is None or not (VALIDATOR / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("node or tools/gltf-validator/node_modules missing (.ci/run installs them: npm ci)")
    proc = subprocess.run([node, str(VALIDATOR / "validate.js"), *map(str, paths)],
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_khronos_validator_reports_no_errors(exports):
    for report in _validate(exports["glb"], exports["gltf"], exports["glb_color"]):
        issues = report["issues"]
        codes = [(m["code"], m.get("pointer")) for m in issues["messages"]]
        assert issues["numErrors"] == 0, codes
        assert issues["numWarnings"] == 0, codes
        # The one info: the SSS map is stored but no core glTF slot uses it.
        assert codes == [("UNUSED_OBJECT", "/textures/3")], codes
        assert report["info"]["extensionsUsed"] == ["KHR_materials_specular"]


def _glb_image(doc: pygltflib.GLTF2, index: int) -> np.ndarray:
    """Decode an embedded PNG (OpenCV's decoder at full bit depth); [0, 1] floats RGB(A), rows as stored."""
    view = doc.bufferViews[doc.images[index].bufferView]
    data = doc.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img[..., [2, 1, 0, 3][: img.shape[2]] if img.shape[2] == 4 else [2, 1, 0]]
    return img.astype(np.float64) / scale


def _accessor(doc: pygltflib.GLTF2, index: int) -> np.ndarray:
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc.type]
    dtype = "<u4" if acc.componentType == 5125 else "<f4"
    raw = doc.binary_blob()[view.byteOffset + (acc.byteOffset or 0):][:acc.count * n * 4]
    return np.frombuffer(raw, dtype=dtype).reshape(acc.count, n)


def test_gltf_material_and_vertex_data(exports):
    doc = pygltflib.GLTF2().load(str(exports["glb"]))
    mat = doc.materials[0]
    fit = fit_roughness(0.4)
    assert mat.pbrMetallicRoughness.metallicFactor == 0.0
    assert mat.pbrMetallicRoughness.roughnessFactor == pytest.approx(fit.roughness, abs=1e-6)
    spec = mat.extensions["KHR_materials_specular"]
    run = read_run_dir(exports["run"])
    # KHR_materials_specular: F0 = 0.04 * specularColorFactor * linear(specularColorTexture) * specular,
    # F90 = specular, specular = specularFactor * specularTexture.a. polarface: k_s * Schlick(F0 = 0.04).
    assert set(spec) == {"specularFactor", "specularTexture"}  # the gain is <= 1 here: colour factor 1
    tex = _glb_image(doc, doc.textures[spec["specularTexture"]["index"]].source)
    assert tex.shape[2] == 4
    weight = tex[..., 3] * spec["specularFactor"]  # linear (the spec: alpha is data)
    assert np.abs(weight - run.textures["specular_gain"][..., 0]).max() < 2e-4  # F0/0.04 = F90 = k_s, 16-bit
    doc = pygltflib.GLTF2().load(str(exports["glb_color"]))  # --gltf-specular color: F0 = 0.04 k_s, F90 = 1
    spec = doc.materials[0].extensions["KHR_materials_specular"]
    assert "specularTexture" not in spec and spec["specularFactor"] == 1.0
    tex = _glb_image(doc, doc.textures[spec["specularColorTexture"]["index"]].source)
    ks = srgb_to_linear(tex[..., 0]) * spec["specularColorFactor"][0]
    assert np.abs(ks - run.textures["specular_gain"][..., 0]).max() < 2e-4  # 16-bit quantization
    doc = pygltflib.GLTF2().load(str(exports["glb"]))
    base = _glb_image(doc, doc.textures[mat.pbrMetallicRoughness.baseColorTexture.index].source)
    assert np.abs(srgb_to_linear(base[..., :3]) - run.textures["diffuse_albedo"]).max() < 0.004  # 8-bit sRGB
    attrs = doc.meshes[0].primitives[0].attributes
    t = _accessor(doc, attrs.TANGENT)
    n = _accessor(doc, attrs.NORMAL)
    assert set(np.unique(t[:, 3])) <= {-1.0, 1.0}
    assert np.allclose(np.linalg.norm(t[:, :3], axis=1), 1, atol=1e-6)
    assert np.abs(np.sum(t[:, :3] * n, axis=1)).max() < 1e-5
    mesh = load_mesh(exports["glb"])  # polarface's own glTF reader (v_gltf = 1 - v undone)
    ref = load_mesh(run.mesh_path)
    assert mesh.faces.shape == ref.faces.shape
    assert np.allclose(np.sort(mesh.corner_uvs.reshape(-1, 2), axis=0), np.sort(ref.corner_uvs.reshape(-1, 2), axis=0),
                       atol=1e-6)


def test_gltf_normal_map_follows_the_gltf_tangent_space_rule(exports):
    """At points sampled on the surface, the shading normal a glTF client computes by the spec
    (interpolated NORMAL and TANGENT, bitangent = w · (N × T), texel at TEXCOORD_0 with the image's row 0
    at v_gltf = 0, map xyz = 2·rgb − 1, all read back from the .glb with an independent PNG decoder)
    equals polarface's shading normal (its own map, uv and tangent frame, `apply_normal_map`)."""
    doc = pygltflib.GLTF2().load(str(exports["glb"]))
    prim = doc.meshes[0].primitives[0]
    idx = _accessor(doc, prim.indices).reshape(-1, 3)
    n_g, t_g, uv_g = (_accessor(doc, getattr(prim.attributes, k)) for k in ("NORMAL", "TANGENT", "TEXCOORD_0"))
    nmap_g = _glb_image(doc, doc.textures[doc.materials[0].normalTexture.index].source)[..., :3] * 2 - 1

    from polarface.export.maps import load_asset

    asset = load_asset(exports["run"])
    m = asset.mesh
    nmap_pf = read_run_dir(exports["run"]).textures["normal"]
    rng = np.random.default_rng(1)
    faces = rng.integers(0, len(idx), 4000)
    bary = rng.dirichlet([1, 1, 1], len(faces))

    def interp(attr, f_idx):
        return np.einsum("fk,fkc->fc", bary, attr[f_idx[faces]])

    def nearest(img, u, v_top):  # v_top: 0 at image row 0
        h, w = img.shape[:2]
        return img[np.clip((v_top * h).astype(int), 0, h - 1), np.clip((u * w).astype(int), 0, w - 1)]

    # glTF client, by the spec
    uv = interp(uv_g, idx)
    tex = nearest(nmap_g, uv[:, 0], uv[:, 1])
    nn = interp(n_g, idx)
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    tt = interp(t_g[:, :3], idx)
    tt -= np.sum(tt * nn, axis=1, keepdims=True) * nn
    tt /= np.linalg.norm(tt, axis=1, keepdims=True)
    bb = t_g[idx[faces, 0], 3:4] * np.cross(nn, tt)
    s_gltf = tex[:, :1] * tt + tex[:, 1:2] * bb + tex[:, 2:3] * nn
    s_gltf /= np.linalg.norm(s_gltf, axis=1, keepdims=True)

    # polarface
    uv_pf = interp(m.uvs, m.faces)
    tex_pf = nearest(nmap_pf, uv_pf[:, 0], 1.0 - uv_pf[:, 1])  # row 0 = v = 1
    s_pf = apply_normal_map(torch.as_tensor(tex_pf), torch.as_tensor(interp(m.normals, m.faces)),
                            torch.as_tensor(interp(m.tangents[:, :3], m.faces)),
                            torch.as_tensor(m.tangents[m.faces[faces, 0], 3])).numpy()
    # the map is not flat, so a flip of either axis would show
    assert np.percentile(np.degrees(np.arccos(np.clip(np.sum(s_pf * nn, 1), -1, 1))), 90) > 5.0
    angle = np.degrees(np.arccos(np.clip(np.sum(s_gltf * s_pf, axis=1), -1, 1)))
    assert np.percentile(angle, 99) < 1.0  # 8-bit encoding of the map: ≤ ~0.5°
    flipped = s_gltf - 2 * np.sum(s_gltf * bb, axis=1, keepdims=True) * bb
    assert np.median(np.degrees(np.arccos(np.clip(np.sum(flipped * s_pf, 1), -1, 1)))) > 3.0


# ------------------------------------------------------------------------------------------------- USD

def test_usd_preview_surface_network(exports):
    from pxr import Usd, UsdGeom, UsdShade

    path = exports["usd"]
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/head/mesh"))
    assert stage.GetDefaultPrim().GetPath() == "/head" and UsdGeom.GetStageUpAxis(stage) == "Y"
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    assert material.GetPath() == "/head/material"
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetIdAttr().Get() == "UsdPreviewSurface"
    assert surface.GetInput("useSpecularWorkflow").Get() == 1
    assert surface.GetInput("metallic").Get() == 0.0
    assert surface.GetInput("roughness").Get() == pytest.approx(fit_roughness(0.4).roughness, abs=1e-6)
    expected = {"diffuseColor": ("base_color.png", "sRGB", (1, 1, 1, 1), (0, 0, 0, 0)),
                "specularColor": ("specular.png", "raw", (0.04, 0.04, 0.04, 1), (0, 0, 0, 0)),
                "normal": ("normal.png", "raw", (2, 2, 2, 1), (-1, -1, -1, 0))}
    for name, (file, space, scale, bias) in expected.items():
        src, out_name, _ = surface.GetInput(name).GetConnectedSource()
        tex = UsdShade.Shader(src.GetPrim())
        assert tex.GetIdAttr().Get() == "UsdUVTexture" and out_name == "rgb"
        asset = tex.GetInput("file").Get()
        assert Path(asset.resolvedPath).is_file() and Path(asset.path).name == file
        assert tex.GetInput("sourceColorSpace").Get() == space
        assert tuple(tex.GetInput("scale").Get()) == pytest.approx(scale)
        assert tuple(tex.GetInput("bias").Get()) == pytest.approx(bias)
        reader = UsdShade.Shader(tex.GetInput("st").GetConnectedSource()[0].GetPrim())
        assert reader.GetIdAttr().Get() == "UsdPrimvarReader_float2" and reader.GetInput("varname").Get() == "st"
    st = np.asarray(UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("st").Get())
    run_mesh = load_mesh(exports["run"] / "mesh.obj")
    render_mesh = build_mesh(run_mesh)  # the vertices the export writes: st is polarface's uv, v up
    assert np.allclose(st, render_mesh.uvs, atol=1e-6)
    points = np.asarray(mesh.GetPointsAttr().Get())
    assert np.allclose(points, render_mesh.positions, atol=1e-6)
    assert st.min() >= 0 and st.max() <= 1
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    assert (counts == 3).all() and len(counts) == len(run_mesh.faces)


def test_usd_passes_every_usd_validator(exports):
    """usd-core's own validation framework, every registered validator (30 in usd-core 26.11)."""
    from pxr import Usd, UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) > 10
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(exports["usd"])))
    assert [(e.GetName(), e.GetMessage()) for e in errors] == []


# ------------------------------------------------------------------------------------------------- OBJ

def test_obj_mtl_reference_the_maps_and_state_colour_spaces(exports):
    path = exports["obj"]
    mesh = load_mesh(path)  # the project's OBJ reader, as a capture would read it
    ref = load_mesh(exports["run"] / "mesh.obj")
    assert mesh.faces.shape == ref.faces.shape and np.allclose(mesh.positions, ref.positions, atol=1e-9)
    mtl = path.with_suffix(".mtl").read_text()
    refs = {line.split()[0]: line.split()[-1] for line in mtl.splitlines() if line.startswith(("map_", "norm"))}
    assert set(refs) == {"map_Kd", "map_Ks", "norm", "map_Bump"}
    for rel in refs.values():
        assert (path.parent / rel).is_file(), rel
    assert f"Pr {fit_roughness(0.4).roughness:.6f}" in mtl and "Pm 0" in mtl
    note = (path.parent / "head_colour_space.txt").read_text()
    assert "base_color.png: diffuse albedo, sRGB" in note and "specular.png: specular gain" in note
    assert "LINEAR" in note and "sss_albedo.png" in note
    assert "# " + note.splitlines()[1] in mtl


def test_export_says_what_blender_needs(exports, tmp_path, capsys):
    """One line after the export where Blender would read the file wrongly (tests/test_export_blender.py
    measures both): the default glTF form loses the gain in Blender 3.x, the OBJ needs its script."""
    run = exports["run"]
    assert main(["export", str(run), "--format", "glb", "--out", str(tmp_path / "a.glb")]) == 0
    out = capsys.readouterr().out
    assert "Blender 3.x" in out and "--gltf-specular color" in out, out
    assert main(["export", str(run), "--format", "glb", "--out", str(tmp_path / "b.glb"), "--gltf-specular",
                 "color"]) == 0
    assert "Blender" not in capsys.readouterr().out
    assert main(["export", str(run), "--format", "obj", "--out", str(tmp_path / "obj" / "head.obj")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    script = tmp_path / "obj" / "head_blender.py"
    assert len(out) == 2 and str(script) in out[1] and script.is_file(), out
    compile(script.read_text(), str(script), "exec")  # Python; tests/test_export_blender.py runs it in Blender
    assert script.name in (tmp_path / "obj" / "head_colour_space.txt").read_text()  # and in the .mtl's header


# --------------------------------------------------------------------------------------- the mappings

def test_roughness_fit_is_a_minimum_and_monotone():
    fits = [fit_roughness(a) for a in np.linspace(0.0, 1.0, 11)]
    r = [f.roughness for f in fits]
    assert all(b > a for a, b in itertools.pairwise(r))  # more of the wide lobe → rougher
    for f in fits:
        assert f.roughness == pytest.approx(math.sqrt(f.ggx_alpha))
        assert f.relative_l2_error < 0.21  # measured 0.105-0.205 (docs/export.md)
        assert f.gain_factor == pytest.approx(1.0, abs=1e-9)
    # a true minimum: the GGX a 5% either side fits worse (error measured independently on a fine grid)
    from polarface.export.roughness import blinn_phong_distribution

    mu = np.cos(np.linspace(0, math.pi / 2, 200001))
    w = np.abs(np.gradient(mu)) * mu
    d = blinn_phong_distribution(mu, 0.4, (12, 48), True)
    f = fit_roughness(0.4)
    err = [math.sqrt(np.sum(w * (ggx_distribution(mu, f.ggx_alpha * k) - d) ** 2) / np.sum(w * d * d))
           for k in (0.95, 1.0, 1.05)]
    assert err[1] < err[0] and err[1] < err[2]
    assert err[1] == pytest.approx(f.relative_l2_error, rel=1e-3)
    # non-normalized lobes: same shape fit, the integral goes to the gain
    fn = fit_roughness(0.4, normalized=False)
    assert fn.gain_factor == pytest.approx(2 * math.pi * (0.4 / 14 + 0.6 / 50), rel=1e-6)


def test_sss_inversion_recovers_random_walk_albedo():
    """Chiang et al. 2016's inversion against a Monte Carlo random walk in a semi-infinite medium."""
    assert single_scattering_albedo(np.array([0.0]))[0] == pytest.approx(0.0, abs=1e-5)
    assert single_scattering_albedo(np.array([1.0]))[0] == pytest.approx(1.0, abs=1e-4)
    a = np.linspace(0, 1, 101)
    assert np.all(np.diff(single_scattering_albedo(a)) > 0) and np.all(single_scattering_albedo(a[1:-1]) > a[1:-1])
    for rho in (0.5, 0.8, 0.95):  # measured within 0.008 with 1e5 paths
        albedo = random_walk_albedo(rho, n_paths=50_000, seed=2)
        assert single_scattering_albedo(np.array([albedo]))[0] == pytest.approx(rho, abs=0.015)
        s = math.sqrt(1 - rho)  # van de Hulst's relation, whose inverse Chiang et al. fitted
        assert albedo == pytest.approx((1 - s) * (1 - 0.139 * s) / (1 + 1.17 * s), abs=0.01)


def test_sss_map_written(exports):
    doc = pygltflib.GLTF2().load(str(exports["glb"]))
    names = [img.name for img in doc.images]
    assert "sss_albedo" in names
    sss = _glb_image(doc, names.index("sss_albedo"))[..., :3]
    kd = read_run_dir(exports["run"]).textures["diffuse_albedo"]
    assert np.abs(srgb_to_linear(sss) - single_scattering_albedo(kd)).max() < 0.01


# ------------------------------------------------------------------------------------------ the command

def test_export_errors_are_one_line_and_write_nothing(exports, tmp_path, capsys):
    run = exports["run"]
    before = sorted(p.name for p in run.rglob("*"))
    assert main(["export", str(run), "--format", "glb", "--out", str(tmp_path / "head.gltf")]) == 2
    assert "does not fit --format glb" in capsys.readouterr().err
    assert main(["export", str(run), "--format", "obj", "--out", str(run / "x.obj")]) == 2
    assert "would write into the run directory" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing"), "--format", "glb", "--out", str(tmp_path / "a.glb")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "run directory not found" in err
    assert sorted(p.name for p in run.rglob("*")) == before


def test_export_resolution(exports, tmp_path):
    out = tmp_path / "small.glb"
    assert main(["export", str(exports["run"]), "--format", "glb", "--out", str(out), "--resolution", "64"]) == 0
    doc = pygltflib.GLTF2().load(str(out))
    assert _glb_image(doc, 0).shape[:2] == (64, 64)
    issues = _validate(out)[0]["issues"]  # without --sss not even the unused-texture info
    assert (issues["numErrors"], issues["numWarnings"], issues["numInfos"], issues["numHints"]) == (0, 0, 0, 0)


def test_specular_gain_above_one_goes_into_the_factor(exports, tmp_path):
    from polarface.io.images import read_image, write_exr

    run = tmp_path / "run"
    shutil.copytree(exports["run"], run)
    ks = read_image(run / "textures" / "specular_gain.exr").pixels[..., :1] * 3.0
    write_exr(run / "textures" / "specular_gain.exr", ks)
    (run / "textures" / "specular_gain.png").unlink()
    for form in ("weight", "color"):
        out = tmp_path / f"head_{form}.glb"
        assert main(["export", str(run), "--format", "glb", "--out", str(out), "--gltf-specular", form]) == 0
        assert _validate(out)[0]["issues"]["numErrors"] == 0  # specularFactor stays in glTF's [0, 1]
        doc = pygltflib.GLTF2().load(str(out))
        spec = doc.materials[0].extensions["KHR_materials_specular"]
        assert spec["specularFactor"] == 1.0
        assert spec["specularColorFactor"] == pytest.approx([float(ks.max())] * 3, rel=1e-6)
        if form == "weight":  # F0 = 0.04 * max * (k_s / max); F90 = k_s / max (glTF's F90 is at most 1)
            tex = _glb_image(doc, doc.textures[spec["specularTexture"]["index"]].source)[..., 3]
        else:
            tex = srgb_to_linear(_glb_image(doc, doc.textures[spec["specularColorTexture"]["index"]].source)[..., 0])
        assert np.abs(tex * spec["specularColorFactor"][0] - ks[..., 0]).max() < 1e-3
