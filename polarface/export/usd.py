"""USD export (usd-core): a mesh with a UsdPreviewSurface in the specular workflow, the same maps as glTF.

- ``/head`` (Xform, the default prim; up axis Y, metersPerUnit 1 like glTF) → ``/head/mesh`` (Mesh:
  points in the run's world units, vertex normals, ``primvars:st`` = polarface's uv unchanged, since
  UsdUVTexture's st origin is the image's bottom-left, like polarface's v up; no subdivision).
- ``/head/material/surface`` (UsdPreviewSurface): ``useSpecularWorkflow`` 1, ``metallic`` 0,
  ``roughness`` from the fitted α → GGX mapping, ``diffuseColor`` ← base_color.png (sRGB),
  ``specularColor`` ← specular.png × 0.04 · scale (raw; F0 = 0.04 k_s; edge colour is white in
  UsdPreviewSurface), ``normal`` ← normal.png × 2 − 1 (raw; tangent space from st, +Y = +t).
- Texture readers: UsdUVTexture with ``inputs:st`` from a UsdPrimvarReader_float2 reading ``st``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from polarface.export.maps import ExportAsset
from polarface.io.atomic import atomic_files


def _texture(stage, material_path: str, name: str, file: str, st_output, color_space: str,
             scale=(1.0, 1.0, 1.0, 1.0), bias=(0.0, 0.0, 0.0, 0.0)):
    tex = UsdShade.Shader.Define(stage, f"{material_path}/{name}")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(file)
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_output)
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(color_space)
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
    tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
    tex.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*scale))
    tex.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*bias))
    return tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)


def write_usd(asset: ExportAsset, out: Path) -> list[Path]:
    """Write ``out`` (.usda text or .usdc/.usd binary crate) and ``<stem>_textures/`` beside it; atomic, as
    `polarface.export.gltf.write_gltf` (``out`` renamed last: the previous export stays whole until then)."""
    with atomic_files() as staged:
        return _write_usd(asset, Path(out), staged)


def _write_usd(asset: ExportAsset, out: Path, staged) -> list[Path]:
    out.parent.mkdir(parents=True, exist_ok=True)
    folder = out.parent / f"{out.stem}_textures"
    paths = asset.write_maps(folder, ("base_color", "normal", "specular", "sss_albedo"), staged)
    rel = {k: f"./{folder.name}/{p.name}" for k, p in paths.items()}

    tmp = staged(out, keep_suffix=True)  # USD picks the format (text or crate) from the suffix
    stage = Usd.Stage.CreateNew(str(tmp))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/head")
    stage.SetDefaultPrim(root.GetPrim())

    m = asset.mesh
    mesh = UsdGeom.Mesh.Define(stage, "/head/mesh")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(m.positions.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(m.n_faces, 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(m.faces.reshape(-1).astype(np.int32)))
    normals = m.normals / np.linalg.norm(m.normals, axis=1, keepdims=True)
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    lo, hi = m.bbox()
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.astype(float)), Gf.Vec3f(*hi.astype(float))]))
    st = UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                           UsdGeom.Tokens.vertex)
    st.Set(Vt.Vec2fArray.FromNumpy(m.uvs.astype(np.float32)))

    mpath = "/head/material"
    material = UsdShade.Material.Define(stage, mpath)
    surface = UsdShade.Shader.Define(stage, f"{mpath}/surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(asset.roughness.roughness))
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")

    reader = UsdShade.Shader.Define(stage, f"{mpath}/st_reader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    f0 = 0.04 * asset.specular_scale
    connections = {
        "diffuseColor": _texture(stage, mpath, "base_color", rel["base_color"], st_out, "sRGB"),
        "specularColor": _texture(stage, mpath, "specular", rel["specular"], st_out, "raw",
                                  scale=(f0, f0, f0, 1.0)),
        "normal": _texture(stage, mpath, "normal", rel["normal"], st_out, "raw",
                           scale=(2.0, 2.0, 2.0, 1.0), bias=(-1.0, -1.0, -1.0, 0.0)),
    }
    for name, output in connections.items():
        surface.CreateInput(name, Sdf.ValueTypeNames.Normal3f if name == "normal"
                            else Sdf.ValueTypeNames.Color3f).ConnectToSource(output)
    if "sss_albedo" in rel:
        _texture(stage, mpath, "sss_albedo", rel["sss_albedo"], st_out, "sRGB")
        material.GetPrim().SetCustomDataByKey("polarface:sss_albedo",
                                              "sss_albedo: single-scattering albedo, Chiang et al. 2016 inversion")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return [out, *paths.values()]
