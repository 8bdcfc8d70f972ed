"""`polarface synth`: a synthetic capture in the spec's format, made by the project itself.

The ground-truth run directory (textures, material.json, mesh) is written to OUT/ground_truth/ and
every frame is rendered from it with the project's own renderer (`polarface.render.frames.render_frame`, i.e. the
same image formation the fit inverts), then exposed, optionally given sensor noise, colour-encoded
through the inverse of the capture's colour correction, and quantized.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from polarface.capture.manifest import load_manifest
from polarface.geometry.mesh import Mesh, build_mesh
from polarface.io.colour import linear_to_srgb
from polarface.io.images import write_exr, write_png
from polarface.io.meshes import write_obj
from polarface.jobs.synth.head import head_mesh
from polarface.jobs.synth.presets import PRESETS, SynthPreset  # noqa: F401 - re-exported (tests, benchmarks)
from polarface.jobs.synth.skin import skin_textures
from polarface.jobs.synth.trajectory import Shot, sweep
from polarface.progress import progress as progress_bar
from polarface.render.frames import render_frame, scene_from_run
from polarface.render.renderer import render
from polarface.rundir import (
    MaterialFile,
    read_run_dir,
    write_material,
    write_mesh,
    write_textures,
)

GT_MATERIAL = dict(roughness_blend=0.4, diffuse_scale_parallel=(0.93, 0.96, 1.0), light_intensity=10.0)
COLOR_CORRECTION = np.array([[1.04, 0.02, 0.0, 0.0], [0.01, 1.0, 0.01, 0.0], [0.0, 0.03, 0.95, 0.0]])
DISTORTION = {"k1": -0.02, "k2": 0.006, "k3": 0.0, "p1": 0.0005, "p2": -0.0003}
HFOV_DEG = 69.0  # a phone main camera (26 mm equivalent)


def attenuation_map(width: int = 64, height: int = 36) -> np.ndarray:
    """A flash's uneven angular output: radial fall-off, slightly off-centre and asymmetric."""
    y, x = np.mgrid[0:height, 0:width]
    xn = (x + 0.5) / width * 2 - 1
    yn = ((y + 0.5) / height * 2 - 1) * height / width
    r2 = (xn - 0.08) ** 2 + (yn + 0.04) ** 2
    return ((1.0 - 0.45 * r2) * (1.0 + 0.07 * xn)).astype(np.float32)


def _intrinsics(size: tuple[int, int]) -> dict:
    w, h = size
    f = w / (2.0 * np.tan(np.deg2rad(HFOV_DEG) / 2))
    return {"fl_x": f, "fl_y": f, "cx": w / 2 + 0.7, "cy": h / 2 - 0.4, "w": w, "h": h, **DISTORTION}


def shot_list(p, rng, *, photo_pitches: tuple[float, ...] = (-14.0, 0.0, 12.0)
              ) -> list[tuple[Shot, str, np.ndarray | None]]:
    """(shot, split, light offset in metres or None) for one polarization: `p.videos` video frames
    (farther), `p.photos` photos at `photo_pitches`, `p.val_views` co-located held-out photos and
    `p.novel_light_views` held-out photos lit from away from the camera. `p`: a SynthPreset or any
    object with those four counts (the benchmark's real-head preset)."""
    out = [(s, "train", None) for s in sweep(p.videos, "video", (0.38, 0.5), rng)]
    out += [(s, "train", None) for s in sweep(p.photos, "photo", (0.3, 0.36), rng, pitches=photo_pitches)]
    out += [(s, "val", None) for s in sweep(p.val_views, "photo", (0.32, 0.34), rng, pitches=(-4.0,), yaw_max=40)]
    out += [(s, "val", np.array([0.22, 0.12, 0.0])) for s in
            sweep(p.novel_light_views, "photo", (0.33, 0.35), rng, pitches=(2.0,), yaw_max=25)]
    return out


HEADS = ("procedural", "lee-perry-smith")


def write_synthetic_capture(out: str | Path, preset: str | SynthPreset = "tiny", *, seed: int = 0,
                            noise: bool = False, bits: int = 16, image_format: str = "png",
                            progress: bool = True, head: str = "procedural") -> Path:
    """Write a synthetic capture to OUT (capture.json, mesh.obj, images/, masks/, flash_attenuation.exr)
    and its ground truth to OUT/ground_truth/. `preset`: a name in PRESETS or a SynthPreset of one's
    own (the speed benchmark's grid). `head`: the procedural head, or the shipped Lee Perry-Smith scan
    (`scan_head`; its credit is written to OUT/CREDIT.txt and OUT/ground_truth/CREDIT.txt). Returns
    the capture folder."""
    if head not in HEADS:
        raise ValueError(f"unknown head {head!r}; choose one of {', '.join(HEADS)}")
    if isinstance(preset, SynthPreset):
        p = preset
    elif preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    else:
        p = PRESETS[preset]
    rng = np.random.default_rng(seed)
    if head == "lee-perry-smith":
        from polarface.jobs.synth import scan_head

        mesh = build_mesh(scan_head.load_head_mesh())
        textures = scan_head.head_textures(resolution=p.texture_resolution)
    else:
        mesh = build_mesh(head_mesh(p.mesh_resolution))
        textures = skin_textures(p.texture_resolution, seed)
    out = write_rendered_capture(
        out, mesh, textures, lambda: shot_list(p, rng), rng, photo_size=p.photo_size, video_size=p.video_size,
        attenuation=attenuation_map(), noise=noise, bits=bits, image_format=image_format, progress=progress)
    if head == "lee-perry-smith":
        for folder in (out, out / "ground_truth"):
            (folder / "CREDIT.txt").write_text(scan_head.credit_text() + "\n")
    return out


def write_rendered_capture(out: str | Path, mesh: Mesh, textures: dict[str, np.ndarray], make_shots, rng, *,
                           photo_size: tuple[int, int], video_size: tuple[int, int], attenuation: np.ndarray,
                           flash_offset: tuple[float, float, float] | None = None, noise: bool = False,
                           bits: int = 16, image_format: str = "png", progress: bool = True,
                           shader=render) -> Path:
    """Write a capture of `mesh` (metres) wearing ground-truth `textures` (row 0 = v = 1) to OUT: the
    ground-truth run directory (OUT/ground_truth/, material GT_MATERIAL), mesh.obj, the flash
    attenuation map, capture.json with the frames of `make_shots()` (see `frame_entries`) and every
    image rendered by `render_capture_images` (with `shader`, see `render_frame`). Returns OUT."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    scene_scale = 1.0 / mesh.largest_side()
    res = int(textures["diffuse_albedo"].shape[0])
    gt = out / "ground_truth"
    gt.mkdir(exist_ok=True)
    write_textures(gt, textures)
    write_material(gt / "material.json", MaterialFile(**GT_MATERIAL, scene_scale=scene_scale, texture_resolution=res))
    write_mesh(gt, mesh, 1.0)
    write_obj(out / "mesh.obj", mesh.positions, mesh.faces, mesh.uvs[mesh.faces], mesh.normals[mesh.faces])
    write_exr(out / "flash_attenuation.exr", attenuation)

    ext = "exr" if image_format == "exr" else "png"
    frames = frame_entries(make_shots, ext, photo_size, video_size)
    light = {"intensity": GT_MATERIAL["light_intensity"], "color": [1.0, 1.0, 1.0]}
    if flash_offset is not None:
        light["offset"] = list(flash_offset)
    light["attenuation_map"] = "flash_attenuation.exr"
    manifest = {
        "format": "polarface-capture/1", "mesh": "mesh.obj", "color_space": "srgb",
        "color_correction": COLOR_CORRECTION.tolist(), "camera_model": "OPENCV",
        "light": light, "frames": frames,
    }
    render_capture_images(out, manifest, rng, noise=noise, bits=bits, image_format=image_format, progress=progress,
                          shader=shader)
    return out


def frame_entries(make_shots, ext: str, photo_size: tuple[int, int], video_size: tuple[int, int]) -> list[dict]:
    """Manifest frames for a cross and a parallel sequence; `make_shots()` gives one sequence's
    (shot, split, light offset or None). Training photos get a mask (a colour chart held in a corner)."""
    frames = []
    for pol in ("cross", "parallel"):
        for k, (shot, split, offset) in enumerate(make_shots()):
            name = f"{pol}_{shot.kind}_{k:04d}"
            fr = {"file_path": f"images/{name}.{ext}", "transform_matrix": shot.c2w_gl.tolist(),
                  "polarization": pol, "kind": shot.kind, "split": split,
                  **_intrinsics(photo_size if shot.kind == "photo" else video_size)}
            if offset is not None:
                fr["light_position"] = (shot.c2w_gl[:3, 3] + shot.c2w_gl[:3, :3] @ offset).tolist()
            if shot.kind == "photo" and split == "train":
                fr["mask_path"] = f"masks/{name}.png"
            frames.append(fr)
    return frames


def _encode(linear: np.ndarray) -> np.ndarray:
    """Camera values before the capture's colour correction: inverse of rgb' = A rgb + b."""
    a, b = COLOR_CORRECTION[:, :3], COLOR_CORRECTION[:, 3]
    return (linear - b) @ np.linalg.inv(a).T


def render_capture_images(out: Path, manifest: dict, rng, *, noise: bool, bits: int, image_format: str,
                          progress: bool, shader=render) -> None:
    """Render every frame of `manifest` from OUT/ground_truth and write its image (and mask) under OUT;
    sets each frame's `exposure` and writes OUT/capture.json."""
    # Render with exposure 1, then expose each frame so that its brightest encoded value sits at 0.9
    # (phone auto exposure, nothing clips); exposure is linear in the model, so writing it afterwards
    # is exact.
    for fr in manifest["frames"]:
        fr["exposure"] = 1.0
    (out / "capture.json").write_text(json.dumps(manifest, indent=1))
    run = read_run_dir(out / "ground_truth")
    scale = run.material.scene_scale
    loaded = load_manifest(out / "capture.json", require_files=False, scene_scale=scale)
    scene = scene_from_run(run)
    for fr_d, frame in progress_bar(list(zip(manifest["frames"], loaded.frames)), desc="rendering synthetic frames",
                                    unit="frame", enabled=progress):
        r = render_frame(scene, frame, light_intensity=run.material.light_intensity,
                         light_color=np.ones(3), shader=shader)
        img = r.image
        peak = float(_encode(img).max()) if r.mask.any() else 1.0
        e = float(min(1.0, 0.9 / max(peak, 1e-6)))
        img = img * e
        fr_d["exposure"] = e
        if noise:
            sigma = np.sqrt(2e-4 * np.clip(img, 0, None) + 4e-6)
            img = img + rng.standard_normal(img.shape).astype(np.float32) * sigma
        cam = _encode(img)
        path = out / fr_d["file_path"]
        if image_format == "exr":
            write_exr(path, cam.astype(np.float32))
        else:
            write_png(path, linear_to_srgb(np.clip(cam, 0.0, 1.0)), bits=bits)
        if "mask_path" in fr_d:
            h, w = img.shape[:2]
            m = np.ones((h, w), np.float32)
            m[int(h * 0.92):, : int(w * 0.3)] = 0.0  # a colour chart held in the lower-left corner
            write_png(out / fr_d["mask_path"], m, bits=8)
    (out / "capture.json").write_text(json.dumps(manifest, indent=1))
