"""`polarface import colmap|metashape|nerfstudio`: a photogrammetry tool's cameras, the user's images
and mesh -> a capture folder (capture.json)."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path


def _common(p: argparse.ArgumentParser, images: bool) -> None:
    if images:
        p.add_argument("--images", type=Path, required=True, metavar="DIR",
                       help="folder with the images the tool was run on (image names in the model are relative to it) (required)")
    p.add_argument("--mesh", type=Path, required=True, metavar="MESH",
                   help="mesh with UVs (.obj/.ply/.glb) in the tool's own frame and units (required)")
    p.add_argument("--out", type=Path, required=True, metavar="CAPTURE",
                   help="capture folder to write (capture.json); must not exist inside an input folder (required)")
    p.add_argument("--cross", metavar="PATTERN", action="append", default=None,
                   help="images filtered crossed: a glob on the relative path or file name (case-insensitive), or "
                        "N-M: the file name's last number in N..M (nerfstudio's frame_00001.png); repeatable, any "
                        "one matching counts (default: the path contains 'cross')")
    p.add_argument("--parallel", metavar="PATTERN", action="append", default=None,
                   help="images filtered parallel, as --cross; repeatable (default: the path contains 'parallel')")
    p.add_argument("--video", metavar="GLOB", default=None,
                   help="images that are video frames (default: the path contains 'video', or the folder has the "
                        "frames.json sidecar of `polarface frames`); the others are photos")
    p.add_argument("--val-every", type=int, default=None, metavar="N",
                   help="hold out every N-th photo of each polarization for evaluation (0: none; default: about one "
                        "in eight, 1 to 3 per polarization)")
    p.add_argument("--copy", action="store_true",
                   help="copy the images and the mesh into CAPTURE (default: reference them in place by relative path)")
    p.add_argument("--skip-unpolarized", action="store_true",
                   help="skip images that match neither polarization (default: an error)")


def _options(a):
    from polarface.ingest.common import ImportOptions

    return ImportOptions(mesh=a.mesh, out=a.out, cross=a.cross, parallel=a.parallel, video=a.video,
                         val_every=a.val_every, copy=a.copy, skip_unpolarized=a.skip_unpolarized)


def _run(a) -> None:
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"polarface: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        if a.tool == "colmap":
            from polarface.ingest.colmap import import_colmap

            summary = import_colmap(a.model, a.images, _options(a))
        elif a.tool == "metashape":
            from polarface.ingest.metashape import import_metashape

            summary = import_metashape(a.cameras, a.images, _options(a))
        else:
            from polarface.ingest.nerfstudio import import_nerfstudio

            summary = import_nerfstudio(a.transforms, _options(a), undo_applied_transform=a.undo_applied_transform)
    c = summary["counts"]
    print(f"capture: {summary['capture']} ({summary['frames']} frames, {summary['videos']} from video; "
          f"cross {c['cross train']} train + {c['cross val']} val, parallel {c['parallel train']} train + "
          f"{c['parallel val']} val; camera model {summary['camera_model']})\n"
          + (f"the images and the mesh are referenced in place, outside the capture folder: give inspect / "
             f"reconstruct / evaluate --allow-outside-paths (or import with --copy for a self-contained capture)\n"
             f"next: polarface inspect {summary['capture'].parent} --allow-outside-paths"
             if summary.get("in_place") else f"next: polarface inspect {summary['capture'].parent}"))


EXAMPLE = "polarface import colmap sparse/0 --images photos --mesh head.obj --out my_capture"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "import", help="make a capture from a photogrammetry tool's cameras, the images and a mesh",
        description="Write a capture (capture.json, capture format v1) from a COLMAP sparse model, an Agisoft "
                    "Metashape camera XML or a nerfstudio transforms.json, the images and the tool's mesh (in the "
                    "tool's own frame and units). Polarization and kind come from the image paths; nothing is "
                    "written into your folders (docs/capture.md, section 3).")
    tools = p.add_subparsers(dest="tool", required=True, metavar="TOOL",
                             help="the photogrammetry tool that wrote the cameras: colmap, metashape or nerfstudio")

    s = tools.add_parser("colmap", help="a COLMAP sparse model (text or binary, read with pycolmap)")
    s.add_argument("model", type=Path, metavar="MODEL_DIR",
                   help="the sparse model folder (cameras, images, points3D .bin or .txt; e.g. sparse/0)")
    _common(s, images=True)
    s.set_defaults(func=_run)

    s = tools.add_parser("metashape", help="Agisoft Metashape's camera export (XML)")
    s.add_argument("cameras", type=Path, metavar="CAMERAS.xml", help="File > Export > Export Cameras (Agisoft XML)")
    _common(s, images=True)
    s.set_defaults(func=_run)

    s = tools.add_parser("nerfstudio", help="a nerfstudio transforms.json (e.g. from ns-process-data)")
    s.add_argument("transforms", type=Path, metavar="TRANSFORMS.json",
                   help="the transforms.json; image paths in it are relative to its folder")
    _common(s, images=False)
    s.add_argument("--undo-applied-transform", action="store_true",
                   help="take the cameras back through ns-process-data's applied_transform, for a mesh made in the "
                        "original COLMAP frame (default: the mesh is in the frame of the file's poses)")
    s.set_defaults(func=_run)
