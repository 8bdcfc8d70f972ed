"""OBJ/MTL export: the mesh (polarface's uv, v up, as OBJ wants), a .mtl referencing the maps, a
``<stem>_colour_space.txt`` that says how each map is encoded (OBJ has no word for it) and
``<stem>_blender.py``, the step Blender's OBJ importers need (``polarface.export.obj_blender``)."""

from __future__ import annotations

from pathlib import Path

from polarface.export.maps import ExportAsset
from polarface.export.obj_blender import blender_script
from polarface.io.atomic import atomic_files
from polarface.io.meshes import write_obj

MATERIAL = "polarface_skin"


def colour_space_note(asset: ExportAsset, rel: dict[str, str]) -> str:
    fit = asset.roughness
    lines = [
        "polarface export: how each map is encoded (8-bit PNG, row 0 = the top of UV space, v = 1)",
        f"{rel['base_color']}: diffuse albedo, sRGB-encoded colour (map_Kd)",
        (f"{rel['specular']}: specular gain k_s / {asset.specular_scale:.6g}, LINEAR (raw, non-colour), "
        "grey; specular reflectance at normal incidence F0 = 0.04 * k_s (map_Ks)"),
        (f"{rel['normal']}: tangent-space normal, LINEAR (raw), (n + 1) / 2; +X = +u, +Y = +v (OpenGL "
        "convention, as Blender), tangent frame MikkTSpace-style from the uvs (norm / map_Bump)"),
        (f"roughness: GGX roughness {fit.roughness:.6f} (a = r^2 = {fit.ggx_alpha:.6f}), fitted to the "
        f"two-lobe Blinn-Phong blend alpha = {asset.run.material.roughness_blend:.6g} "
        f"(relative L2 error of D {fit.relative_l2_error:.3f}) (Pr)"),
        "metallic: 0 (Pm)",
    ]
    if "blender" in rel:
        lines.append(f"Blender: its OBJ importers read the LINEAR maps as sRGB colour; run {rel['blender']} in "
                     "Blender for the material as written (docs/export.md of polarface)")
    if "sss_albedo" in rel:
        lines.append(f"{rel['sss_albedo']}: single-scattering albedo for a random-walk SSS medium, "
                     "sRGB-encoded (Chiang et al. 2016 inversion of the diffuse albedo)")
    return "\n".join(lines) + "\n"


def write_obj_export(asset: ExportAsset, out: Path) -> list[Path]:
    """Write ``out`` (.obj), ``<stem>.mtl``, ``<stem>_textures/``, ``<stem>_colour_space.txt`` and
    ``<stem>_blender.py``; atomic, as `polarface.export.gltf.write_gltf` (``out`` renamed last)."""
    with atomic_files() as stage:
        return _write_obj_export(asset, Path(out), stage)


def _write_obj_export(asset: ExportAsset, out: Path, stage) -> list[Path]:
    folder = out.parent / f"{out.stem}_textures"
    paths = asset.write_maps(folder, ("base_color", "normal", "specular", "sss_albedo"), stage)
    rel = {k: f"{folder.name}/{p.name}" for k, p in paths.items()}
    m = asset.mesh
    mtl = out.with_suffix(".mtl")
    fit = asset.roughness
    f0 = 0.04 * asset.specular_scale
    script = blender_path(out)
    note = colour_space_note(asset, {**rel, "blender": script.name})
    stage(mtl).write_text(
        "# written by polarface export\n"
        + "".join(f"# {line}\n" for line in note.splitlines())
        + f"newmtl {MATERIAL}\n"
        "Ka 0 0 0\nKd 1 1 1\n"
        f"Ks {f0:.6g} {f0:.6g} {f0:.6g}\n"
        f"Ns {max(2.0 / max(fit.ggx_alpha, 1e-4) ** 2 - 2.0, 0.0):.6g}\n"
        f"Pr {fit.roughness:.6f}\nPm 0\nd 1\nillum 2\n"
        f"map_Kd {rel['base_color']}\n"
        f"map_Ks {rel['specular']}\n"
        f"norm {rel['normal']}\n"
        f"map_Bump -bm 1 {rel['normal']}\n",
        encoding="utf-8")
    note_path = out.parent / f"{out.stem}_colour_space.txt"
    stage(note_path).write_text(note, encoding="utf-8")
    stage(script).write_text(blender_script(asset, out.name, MATERIAL,
                                            {k: paths[k].name for k in ("base_color", "normal", "specular")}),
                             encoding="utf-8")
    write_obj(stage(out), m.positions, m.faces, m.uvs[m.faces], m.normals[m.faces], mtl_name=mtl.name,
              material_name=MATERIAL)
    return [out, mtl, note_path, script, *paths.values()]


def blender_path(out: Path) -> Path:
    """The Blender script beside the OBJ ``out``."""
    return Path(out).parent / f"{Path(out).stem}_blender.py"
