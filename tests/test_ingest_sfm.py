"""A real structure-from-motion run: pycolmap (CPU) registers a synthetic capture's own images (a textured
room behind the head, 640x360 photos), the mesh is moved into the model's frame by the similarity that
takes the true camera centres to COLMAP's (Umeyama), `polarface import colmap` makes the capture, and
`reconstruct` (the smoke preset, smaller) on it scores within a stated margin of the same fit with the true
cameras."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from sfm_scene import add_room, run_sfm, umeyama, write_moved_mesh

from polarface.capture.manifest import load_manifest
from polarface.cli import main
from polarface.config import make_config
from polarface.eval.textures import compare_textures
from polarface.ingest.colmap import colmap_cameras
from polarface.io.images import read_image
from polarface.io.meshes import load_mesh
from polarface.jobs.evaluate import evaluate_run
from polarface.jobs.reconstruct import reconstruct
from polarface.jobs.synth.synth import SynthPreset, write_synthetic_capture
from polarface.rundir import read_run_dir

pytest.importorskip("pycolmap")

# per polarization 12 photos (10 train + 2 held out) and 12 video frames, 640x360: the video frames make the
# sweep dense enough for SfM (photos alone, 40 degrees apart: 1-2.6 degrees of drift; with them: 0.15)
PRESET = SynthPreset("sfm", 256, 64, 10, 12, (640, 360), (640, 360), 2, 0)
# Margins for the fit with COLMAP's cameras against the fit with the true ones. Measured once (shared
# 2-core machine, pycolmap 4.2.1): held-out PSNR 31.17 / 31.47 dB (cross / parallel) with the true
# cameras, 25.49 / 26.93 dB with COLMAP's (-5.7 / -4.5 dB: the held-out views' own SfM poses are off by
# up to ~1 px too); albedo PSNR 29.97 dB against 28.54 dB (-1.4 dB). See docs/capture.md.
# Measured on cpu-2c: the fit with COLMAP's cameras scored 5.7 and 7.0 dB (cross, two runs) below the same fit
# with the true cameras on held-out views, and 1.4 dB below on albedo: the SfM cameras are ~1 px off, which
# held-out PSNR punishes hardest. The margins allow that with room for SfM's run-to-run variation.
PSNR_MARGIN_DB = 9.0  # held-out masked PSNR, per polarization
ALBEDO_MARGIN_DB = 4.0  # albedo PSNR against the ground-truth texture


def _scores(run: Path, capture: Path, gt: Path):
    report = evaluate_run(run, capture, progress=False, allow_outside_paths=True)
    r, g = read_run_dir(run), read_run_dir(gt)
    cov = read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5
    return report, compare_textures(r.textures, g.textures, cov)


@pytest.mark.slow
def test_sfm_cameras_import_and_fit(tmp_path):
    cap = write_synthetic_capture(tmp_path / "capture", PRESET, bits=8, progress=False)
    add_room(cap)
    truth = load_manifest(cap / "capture.json", scene_scale=1.0)
    model = run_sfm(cap / "images", tmp_path / "sfm", truth.frames[0].camera.intrinsics)

    cams, _ = colmap_cameras(model, cap / "images")
    print(f"registered {len(cams)} of {len(truth.frames)} frames")
    assert len(cams) >= 0.9 * len(truth.frames)
    by_name = {Path(f.name).name: f for f in truth.frames}
    true_c = np.stack([by_name[c.name].c2w_gl[:3, 3] for c in cams])
    sfm_c = np.stack([c.c2w_gl[:3, 3] for c in cams])
    s, r, t = umeyama(true_c, sfm_c)
    # the SfM cameras, brought back into the true frame, against the true ones
    pos = load_mesh(cap / "mesh.obj").positions
    size = float((pos.max(0) - pos.min(0)).max())
    centre_err = np.linalg.norm((sfm_c - t) @ r / s - true_c, axis=1).max() / size
    rot_err = max(np.degrees(np.arccos(np.clip((np.trace(c.c2w_gl[:3, :3].T @ r @ by_name[c.name].c2w_gl[:3, :3])
                                                 - 1) / 2, -1, 1))) for c in cams)
    print(f"after the similarity: camera centres within {centre_err:.2e} of the head size, rotations {rot_err:.3f} deg")
    assert centre_err < 0.05 and rot_err < 0.5  # measured 0.9-3.0 % and 0.15-0.29 deg over runs

    write_moved_mesh(cap / "mesh.obj", tmp_path / "mesh_in_model.obj", s, r, t)
    out = tmp_path / "imported"
    assert main(["import", "colmap", str(model), "--images", str(cap / "images"), "--mesh",
                 str(tmp_path / "mesh_in_model.obj"), "--out", str(out)]) == 0
    # the photometric side of the capture as the true one has it (exposure, colour correction, flash,
    # masks) and the same held-out frames, so the two fits differ in their cameras only
    doc, tdoc = json.loads((out / "capture.json").read_text()), json.loads((cap / "capture.json").read_text())
    rel = os.path.relpath(cap, out)
    doc["color_correction"] = tdoc["color_correction"]
    doc["light"] = {**tdoc["light"], "attenuation_map": f"{rel}/{tdoc['light']['attenuation_map']}"}
    tframes = {Path(f["file_path"]).name: f for f in tdoc["frames"]}
    for f in doc["frames"]:
        tf = tframes[Path(f["file_path"]).name]
        f["exposure"], f["split"] = tf["exposure"], tf["split"]
        if "mask_path" in tf:
            f["mask_path"] = f"{rel}/{tf['mask_path']}"
    # the fits use the photos (the video frames were there for SfM): the same frames, the same fit for
    # both camera sets, so the comparison isolates the cameras; the smoke preset at 128^2 (levels
    # 32-64-128), at most 60 iterations a level, to keep the test affordable
    doc["frames"] = [f for f in doc["frames"] if f["kind"] == "photo"]
    (out / "capture.json").write_text(json.dumps(doc))
    tdoc["frames"] = [f for f in tdoc["frames"] if f["kind"] == "photo"]
    (cap / "photos.json").write_text(json.dumps(tdoc))
    cfg = make_config("smoke", resolution=128, max_iterations=60, min_iterations=30)
    reconstruct(cap / "photos.json", tmp_path / "run_true", cfg, progress=False, report=False)
    # the imported capture refers to the images in place (outside its folder): allowed explicitly
    reconstruct(out, tmp_path / "run_sfm", cfg, progress=False, report=False, allow_outside_paths=True)
    rep_true, tex_true = _scores(tmp_path / "run_true", cap / "photos.json", cap / "ground_truth")
    rep_sfm, tex_sfm = _scores(tmp_path / "run_sfm", out, cap / "ground_truth")
    for group in ("cross", "parallel"):
        a, b = rep_true.means.get(group).psnr, rep_sfm.means.get(group).psnr
        print(f"{group}: held-out PSNR {a:.2f} dB with the true cameras, {b:.2f} dB with COLMAP's")
        assert b >= a - PSNR_MARGIN_DB, group
    print(f"albedo PSNR {tex_true.albedo_psnr:.2f} dB (true cameras), {tex_sfm.albedo_psnr:.2f} dB (COLMAP's)")
    assert tex_sfm.albedo_psnr >= tex_true.albedo_psnr - ALBEDO_MARGIN_DB
