"""glTF 2.0 export (binary .glb or text .gltf + .bin + PNGs), written with pygltflib.

Mapping (docs/export.md has the reasons and the measured checks):

- mesh: the run's render vertices (split at UV seams), POSITION in the run's world units (the units of
  mesh.obj), NORMAL, TANGENT (xyz unit, w = ±1 handedness, bitangent = w · (n × t): polarface's frame
  unchanged), TEXCOORD_0 = (u, 1 − v), uint32 indices.
- baseColorTexture: sRGB diffuse albedo; metallicFactor 0; roughnessFactor from the fitted
  α → GGX mapping (``polarface.export.roughness``), one value for the whole face like the run's α.
- normalTexture: polarface's map as is (+Y = +v is the image's up, which is glTF's +Y).
- KHR_materials_specular (``specular`` = "weight", the default): specularTexture (linear 16-bit RGBA,
  the gain in its alpha) × specularFactor 1, and specularColorFactor = the gain's maximum when it is
  above 1 (else 1, omitted), so that F0 = 0.04 · specularColorFactor · specularFactor · A = 0.04 · k_s
  and F90 = specularFactor · A = k_s (k_s / max where the gain exceeds 1: glTF caps F90 at 1).
  polarface's specular term is k_s · Schlick(F0 = 0.04): the same F0 and F90. No
  specularColorTexture: with both, a glTF viewer multiplies them (F0 = 0.04 · k_s²).
- ``specular`` = "color" (``--gltf-specular color``): the gain in specularColorTexture (sRGB, 16-bit)
  × specularColorFactor, specularFactor 1: the same F0, F90 = 1. Blender 3.4's importer derives the
  Principled *Specular* from the specular colour only and ignores specularTexture, so this is the
  form a Blender 3.x user needs (measured, docs/export.md).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pygltflib as g

from polarface.export.maps import ExportAsset
from polarface.io.atomic import atomic_files

_FLOAT, _UINT = 5126, 5125
_LINEAR_MIPMAP_LINEAR, _LINEAR, _REPEAT = 9987, 9729, 10497


def vertex_arrays(asset: ExportAsset) -> dict[str, np.ndarray]:
    """The glTF vertex attributes (float32) and indices (uint32) of the asset's mesh."""
    m = asset.mesh
    n = m.normals / np.linalg.norm(m.normals, axis=1, keepdims=True)
    t = m.tangents[:, :3] / np.linalg.norm(m.tangents[:, :3], axis=1, keepdims=True)
    uv = np.stack([m.uvs[:, 0], 1.0 - m.uvs[:, 1]], axis=1)
    return {
        "indices": m.faces.astype("<u4").reshape(-1),
        "POSITION": m.positions.astype("<f4"),
        "NORMAL": n.astype("<f4"),
        "TANGENT": np.concatenate([t, np.sign(m.tangents[:, 3:4])], axis=1).astype("<f4"),
        "TEXCOORD_0": uv.astype("<f4"),
    }


SPECULAR_FORMS = ("weight", "color")  # which KHR_materials_specular texture carries the gain


def _material(asset: ExportAsset, textures: dict[str, int]) -> g.Material:
    fit = asset.roughness
    if "specular_weight" in textures:
        spec = {"specularFactor": 1.0, "specularTexture": {"index": textures["specular_weight"]}}
        if asset.specular_scale != 1.0:
            spec["specularColorFactor"] = [asset.specular_scale] * 3
    else:
        spec = {"specularFactor": 1.0, "specularColorFactor": [asset.specular_scale] * 3,
                "specularColorTexture": {"index": textures["specular_color"]}}
    extras = {"roughness_blend": asset.run.material.roughness_blend,
              "diffuse_lambert_blend": asset.run.material.diffuse_lambert_blend, "ggx_alpha": fit.ggx_alpha,
              "fit_relative_l2_error": fit.relative_l2_error, "specular_gain_scale": asset.specular_scale}
    if "sss_albedo" in textures:
        extras["sss_albedo_texture"] = textures["sss_albedo"]  # single-scattering albedo, Chiang et al. 2016
    return g.Material(
        name="polarface_skin",
        pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorTexture=g.TextureInfo(index=textures["base_color"]),
            metallicFactor=0.0, roughnessFactor=round(fit.roughness, 6)),
        normalTexture=g.NormalMaterialTexture(index=textures["normal"], scale=1.0),
        extensions={"KHR_materials_specular": spec},
        extras={"polarface": extras},
    )


def write_gltf(asset: ExportAsset, out: Path, specular: str = "weight") -> list[Path]:
    """Write ``out`` (.glb: one file; .gltf: beside it ``<stem>.bin`` and ``<stem>_textures/``).
    ``specular``: "weight" (specularTexture, the glTF spec's form) or "color" (specularColorTexture,
    what Blender 3.x imports). Atomic: every file is written under a temporary name and renamed once all
    are complete (``out`` last), so an interrupted export leaves the previous one as it was."""
    if specular not in SPECULAR_FORMS:
        raise ValueError(f"specular must be one of {SPECULAR_FORMS}, not {specular!r}")
    with atomic_files() as stage:
        return _write_gltf(asset, Path(out), specular, stage)


def _write_gltf(asset: ExportAsset, out: Path, specular: str, stage) -> list[Path]:
    binary = out.suffix.lower() == ".glb"
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = vertex_arrays(asset)
    written = [out]
    blob = bytearray()
    views: list[g.BufferView] = []

    def add_view(data: bytes, target: int | None) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        return len(views) - 1

    accessors = [g.Accessor(bufferView=add_view(arrays["indices"].tobytes(), g.ELEMENT_ARRAY_BUFFER),
                            componentType=_UINT, count=int(arrays["indices"].size), type=g.SCALAR)]
    attrs = {}
    for name, kind in (("POSITION", g.VEC3), ("NORMAL", g.VEC3), ("TANGENT", g.VEC4), ("TEXCOORD_0", g.VEC2)):
        a = arrays[name]
        acc = g.Accessor(bufferView=add_view(a.tobytes(), g.ARRAY_BUFFER), componentType=_FLOAT,
                         count=int(a.shape[0]), type=kind)
        if name == "POSITION":
            acc.min, acc.max = a.min(0).astype(float).tolist(), a.max(0).astype(float).tolist()
        accessors.append(acc)
        attrs[name] = len(accessors) - 1

    images, textures = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) if binary else out.parent / f"{out.stem}_textures"
        paths = asset.write_maps(folder, ("base_color", "normal", f"specular_{specular}", "sss_albedo"),
                                 None if binary else stage)
        for key, path in paths.items():
            if binary:
                images.append(g.Image(bufferView=add_view(path.read_bytes(), None), mimeType="image/png", name=key))
            else:
                images.append(g.Image(uri=f"{folder.name}/{path.name}", name=key))
                written.append(path)
            textures[key] = len(images) - 1

    doc = g.GLTF2(
        asset=g.Asset(version="2.0", generator="polarface export"),
        scene=0, scenes=[g.Scene(nodes=[0])], nodes=[g.Node(mesh=0, name="head")],
        meshes=[g.Mesh(name="head", primitives=[g.Primitive(
            attributes=g.Attributes(**attrs), indices=0, material=0, mode=g.TRIANGLES)])],
        accessors=accessors, bufferViews=views,
        samplers=[g.Sampler(magFilter=_LINEAR, minFilter=_LINEAR_MIPMAP_LINEAR, wrapS=_REPEAT, wrapT=_REPEAT)],
        images=images,
        textures=[g.Texture(sampler=0, source=i, name=img.name) for i, img in enumerate(images)],
        materials=[_material(asset, textures)],
        extensionsUsed=["KHR_materials_specular"],
    )
    data = bytes(blob) + b"\0" * (-len(blob) % 4)
    if binary:
        doc.buffers = [g.Buffer(byteLength=len(data))]
        doc.set_binary_blob(data)
        doc.save_binary(str(stage(out)))
    else:
        bin_path = out.with_suffix(".bin")
        stage(bin_path).write_bytes(data)
        doc.buffers = [g.Buffer(byteLength=len(data), uri=bin_path.name)]
        doc.save_json(str(stage(out)))
        written.append(bin_path)
    return written
