"""`polarface import colmap`: a COLMAP sparse model (text or binary, including the `rigs`/`frames` files
of COLMAP ≥ 3.12), read with pycolmap.

COLMAP's poses are world-to-camera in OpenCV camera axes (x right, y down, z forward); the capture
format's are OpenGL camera-to-world. COLMAP's image coordinates put the image's top-left corner at 0 and
pixel centres at +0.5, as the capture format does, so the principal point is copied unchanged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polarface.capture.cameras import c2w_opencv_to_opengl
from polarface.errors import InputError, require_optional
from polarface.ingest.common import (
    ImportOptions,
    ToolCamera,
    list_images,
    name_list,
    warn,
    write_capture,
)

# COLMAP camera model -> (capture-format intrinsics from COLMAP's parameter vector)
MODELS = {
    "SIMPLE_PINHOLE": lambda p: {"fl_x": p[0], "fl_y": p[0], "cx": p[1], "cy": p[2]},
    "PINHOLE": lambda p: {"fl_x": p[0], "fl_y": p[1], "cx": p[2], "cy": p[3]},
    "SIMPLE_RADIAL": lambda p: {"fl_x": p[0], "fl_y": p[0], "cx": p[1], "cy": p[2], "k1": p[3]},
    "RADIAL": lambda p: {"fl_x": p[0], "fl_y": p[0], "cx": p[1], "cy": p[2], "k1": p[3], "k2": p[4]},
    "OPENCV": lambda p: {"fl_x": p[0], "fl_y": p[1], "cx": p[2], "cy": p[3], "k1": p[4], "k2": p[5], "p1": p[6], "p2": p[7]},
}


def _pycolmap():
    return require_optional("pycolmap", "colmap", "polarface import colmap")


def model_files(model_dir: Path) -> str:
    """'bin' or 'txt': which kind of model the folder holds (error if neither)."""
    for ext in ("bin", "txt"):
        if all((model_dir / f"{n}.{ext}").is_file() for n in ("cameras", "images", "points3D")):
            return ext
    if not model_dir.is_dir():
        raise InputError(model_dir, "model folder not found", expected="a COLMAP sparse model folder (e.g. sparse/0)")
    raise InputError(model_dir, "no COLMAP model here: cameras, images and points3D files missing",
                     expected="cameras.bin images.bin points3D.bin (or .txt), e.g. in sparse/0")


def read_reconstruction(model_dir: Path):
    model_dir = Path(model_dir)
    ext = model_files(model_dir)
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction()
    try:
        rec.read_binary(model_dir) if ext == "bin" else rec.read_text(model_dir)
    except Exception as e:  # pycolmap raises its own error types for malformed files
        raise InputError(model_dir, f"pycolmap could not read the {ext} model: {str(e).splitlines()[0][:200]}",
                         expected="a COLMAP sparse model written by COLMAP or pycolmap") from e
    return rec


def _intrinsics(model_dir: Path, camera, image_name: str) -> dict:
    name = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    if name not in MODELS:
        raise InputError(model_dir, f"camera {camera.camera_id} (used by image {image_name!r}) has camera model "
                                    f"{name}, which the capture format cannot express",
                         expected=", ".join(MODELS) + " (undistort with `colmap image_undistorter` first)")
    p = [float(v) for v in camera.params]
    return {**MODELS[name](p), "w": int(camera.width), "h": int(camera.height)}


def _cam_from_world(image):
    cfw = image.cam_from_world
    return cfw() if callable(cfw) else cfw  # a method since pycolmap 3.12 (poses live on frames)


def colmap_cameras(model_dir: Path, images_dir: Path) -> tuple[list[ToolCamera], list[str]]:
    """The registered images of a COLMAP model as `ToolCamera`s, in image-id order, and the names of
    the images in the model without a pose (not registered)."""
    model_dir, images_dir = Path(model_dir), Path(images_dir)
    rec = read_reconstruction(model_dir)
    cams, unposed = [], []
    for image_id in sorted(rec.images):
        image = rec.images[image_id]
        if not image.has_pose:
            unposed.append(image.name)
            continue
        m = np.eye(4)
        m[:3, :] = _cam_from_world(image).matrix()
        c2w_cv = np.linalg.inv(m)
        c2w_cv[3] = (0.0, 0.0, 0.0, 1.0)
        intr = _intrinsics(model_dir, rec.cameras[image.camera_id], image.name)
        cams.append(ToolCamera(name=Path(image.name).as_posix(), where=f"image_id {image_id}",
                               image=images_dir / image.name, c2w_gl=c2w_opencv_to_opengl(c2w_cv), intrinsics=intr))
    return cams, unposed


def import_colmap(model_dir: Path, images_dir: Path, opts: ImportOptions) -> dict:
    model_dir, images_dir = Path(model_dir), Path(images_dir)
    if not images_dir.is_dir():
        raise InputError(images_dir, "images folder not found", expected="the folder COLMAP was run on")
    cams, unposed = colmap_cameras(model_dir, images_dir)
    if unposed:
        warn(f"{model_dir}: {len(unposed)} image(s) in the model are not registered (no pose) and are skipped: "
             f"{name_list(unposed)}")
    known = {c.name for c in cams} | {Path(n).as_posix() for n in unposed}
    orphans = [n for n in (p.relative_to(images_dir).as_posix() for p in list_images(images_dir)) if n not in known]
    if orphans:
        warn(f"{images_dir}: {len(orphans)} image(s) have no camera in {model_dir} and are not used: "
             f"{name_list(orphans)}")
    return write_capture(model_dir, cams, opts, images_root=images_dir, input_dirs=[model_dir])
