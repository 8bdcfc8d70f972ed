"""`polarface export RUN_DIR --format glb|gltf|usd|obj --out PATH [--resolution N] [--sss]`."""

from __future__ import annotations

from pathlib import Path

from polarface.errors import InputError, require_optional

SUFFIXES = {"glb": (".glb",), "gltf": (".gltf",), "usd": (".usd", ".usda", ".usdc"), "obj": (".obj",)}


GLTF_SPECULAR = ("weight", "color")  # = polarface.export.gltf.SPECULAR_FORMS (that module is imported lazily)


def export_run(run_dir: Path, fmt: str, out: Path, resolution: int = 0, sss: bool = False,
               gltf_specular: str = "weight") -> list[Path]:
    """Export a run directory; returns the files written. ``out``'s suffix must fit ``fmt``.
    ``gltf_specular`` (glTF only): which KHR_materials_specular texture carries the gain."""
    if fmt not in SUFFIXES:
        raise InputError("--format", f"{fmt!r} is not a format", expected=" | ".join(SUFFIXES))
    if gltf_specular not in GLTF_SPECULAR:
        raise InputError("--gltf-specular", f"{gltf_specular!r} is not a form", expected=" | ".join(GLTF_SPECULAR))
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES[fmt]:
        raise InputError(out, f"suffix {out.suffix or '(none)'!r} does not fit --format {fmt}",
                         expected=" or ".join(SUFFIXES[fmt]))
    run_dir = Path(run_dir).resolve()
    if out.resolve().parent == run_dir or run_dir in out.resolve().parents:
        raise InputError(out, "would write into the run directory", expected="a path outside RUN_DIR")
    if fmt == "usd":  # before reading the run: the one optional dependency of the export
        require_optional("pxr", "export", "polarface export --format usd", package="usd-core")
    from polarface.export.maps import load_asset

    asset = load_asset(run_dir, resolution=resolution, sss=sss)
    if fmt in ("glb", "gltf"):
        from polarface.export.gltf import write_gltf

        return write_gltf(asset, out, specular=gltf_specular)
    if fmt == "usd":
        from polarface.export.usd import write_usd

        return write_usd(asset, out)
    from polarface.export.obj import write_obj_export

    return write_obj_export(asset, out)


def blender_note(fmt: str, gltf_specular: str, written: list[Path]) -> str | None:
    """The one line a Blender user needs after an export (docs/export.md, "Results with the real programs")."""
    if fmt == "obj":
        script = next(p for p in written if p.name.endswith("_blender.py"))
        return (f"Blender: its OBJ importer reads normal.png and specular.png as sRGB colour (no MTL option "
                f"changes that): run {script} in Blender (Scripting > Open > Run Script, or blender --python "
                f"{script}) for the material as exported")
    if fmt in ("glb", "gltf") and gltf_specular == "weight":
        return ("Blender 3.x: its glTF importer ignores specularTexture, where this file keeps the specular gain: "
                "--gltf-specular color writes the form it reads (Blender 4.x: docs/export.md)")
    return None


def _run(a) -> None:
    written = export_run(a.run_dir, a.format, a.out, a.resolution, a.sss, a.gltf_specular)
    print(f"exported {a.run_dir} as {a.format}: {written[0]} (+{len(written) - 1} file(s))")
    note = blender_note(a.format, a.gltf_specular, written)
    if note:
        print(note)


EXAMPLE = "polarface export run --format glb --out head.glb"


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "export", help="export a run directory as glTF 2.0 (.glb/.gltf), USD or OBJ/MTL with its maps",
        description="Writes the mesh (normals, tangents, uvs) and the maps as PNG: sRGB base colour, tangent-space "
                    "normal map, specular gain, a GGX roughness fitted to the run's two-lobe blend. "
                    "Conventions: docs/export.md.")
    s.add_argument("run_dir", type=Path, help="run directory (textures/, material.json, mesh.obj); only read")
    s.add_argument("--format", required=True, choices=tuple(SUFFIXES),
                   help="glb: binary glTF, one file; gltf: text glTF + .bin + textures folder; usd: "
                        "UsdPreviewSurface (.usda text, .usdc/.usd binary) + textures folder; obj: OBJ + MTL + "
                        "textures folder + colour-space note (required)")
    s.add_argument("--out", type=Path, required=True,
                   help="output file (.glb | .gltf | .usd/.usda/.usdc | .obj); side files go beside it (required)")
    s.add_argument("--resolution", type=int, default=0, metavar="N",
                   help="resample the maps to N x N texels (default 0: the run's own resolution)")
    s.add_argument("--sss", action="store_true",
                   help="also write sss_albedo.png, the single-scattering albedo for a random-walk subsurface "
                        "renderer (Chiang et al. 2016 inversion of the diffuse albedo); default off")
    s.add_argument("--gltf-specular", choices=GLTF_SPECULAR, default="weight",
                   help="glTF only: weight = the specular gain in KHR_materials_specular's specularTexture "
                        "(alpha; the glTF spec's form of polarface's k_s, F0 = 0.04 k_s and F90 = k_s); color = "
                        "in specularColorTexture (F0 only), the form Blender 3.x's importer reads "
                        "(docs/export.md) (default: weight)")
    s.set_defaults(func=_run)
