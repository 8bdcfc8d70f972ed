"""Texture scores of a run against a scene's ground truth, over a shared coverage mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.quality.scores import LeakageSet, SharpnessSet, TextureMeasures, ThinEvidenceScores
from polarface.eval.metrics import psnr_from_mse
from polarface.eval.textures import compare_textures, leakage, sharpness
from polarface.io.images import read_image
from polarface.rundir import read_run_dir

MARGIN = 2  # texels the shared coverage mask is eroded by (as compare_textures' default)
HF_SIGMA = 1.0  # the highest band: x - Gaussian_1(x)
LEAK_SIGMA = 2.0  # the detail-only leakage: both signals minus their Gaussian_2 blur
SCORING = 3  # version of score_textures: cached scores of another version are recomputed

def coverage_mask(run: Path) -> np.ndarray:
    return read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5


def filled_mask(run: Path) -> np.ndarray:
    """Texels the run filled from their UV chart (coverage.png's FILLED_CODE: too little evidence)."""
    from polarface.rundir import FILLED_CODE

    code = np.rint(read_image(run / "textures" / "coverage.png").pixels[..., 0] * 255.0)
    return code == FILLED_CODE


def _thin_scores(r: dict, g: dict, thin: np.ndarray) -> ThinEvidenceScores:
    """Albedo PSNR and normal error on the texels the full method had too little evidence for."""
    from polarface.textures.resize import resize_texture_image

    res = r["diffuse_albedo"].shape[0]
    if thin.shape[0] != res:
        thin = resize_texture_image(thin.astype(np.float32)[..., None], res)[..., 0] > 0.5
    ga, gn = resize_texture_image(g["diffuse_albedo"], res)[thin], resize_texture_image(g["normal"], res)[thin]
    a, n = r["diffuse_albedo"][thin].astype(np.float64), r["normal"][thin].astype(np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    gn = gn / np.maximum(np.linalg.norm(gn, axis=-1, keepdims=True), 1e-12)
    ang = np.degrees(np.arccos(np.clip((n * gn).sum(-1), -1.0, 1.0)))
    return ThinEvidenceScores(texels=int(thin.sum()), albedo_psnr=psnr_from_mse(max(float(np.mean((a - ga) ** 2)), 1e-20)),
                              normal_mean_deg=float(ang.mean()))


def _scaled_psnr(a: np.ndarray, g: np.ndarray) -> float:
    """Albedo PSNR after the best per-channel gain (least squares): detail and shading, not overall scale."""
    s = np.sum(a * g, axis=0) / np.maximum(np.sum(a * a, axis=0), 1e-20)
    mse = float(np.mean((a * s - g) ** 2))
    return psnr_from_mse(max(mse, 1e-20))


def score_textures(run: Path, gt: Path, mask: np.ndarray, thin: np.ndarray | None = None) -> TextureMeasures:
    """Scores over the shared coverage `mask`; with `thin` (the full method's filled texels, where it
    had too little evidence), also "thin_evidence": the albedo and normals there."""
    from scipy import ndimage

    from polarface.textures.resize import resize_texture_image

    r, g = read_run_dir(run).textures, read_run_dir(gt).textures
    res = r["diffuse_albedo"].shape[0]
    if mask.shape[0] != res:
        mask = resize_texture_image(mask.astype(np.float32)[..., None], res)[..., 0] > 0.5
    tex = compare_textures(r, g, mask, margin=MARGIN)
    m = ndimage.binary_erosion(mask, iterations=MARGIN)
    ga = resize_texture_image(g["diffuse_albedo"], res)
    n_gt = resize_texture_image(g["normal"], res)
    # what a slightly blurred albedo gets wrong regardless of any leak, and skin's gain shares (pores)
    own_detail = np.log(np.maximum(ga.mean(axis=-1), 1e-3))
    return TextureMeasures(
        textures=tex,
        albedo_psnr_scaled=_scaled_psnr(r["diffuse_albedo"][m].astype(np.float64), ga[m].astype(np.float64)),
        leakage=LeakageSet(
            gain=leakage(r["diffuse_albedo"], g["diffuse_albedo"], g["specular_gain"], m),
            gain_detail=leakage(r["diffuse_albedo"], g["diffuse_albedo"], g["specular_gain"], m,
                                highpass_sigma=LEAK_SIGMA, control=own_detail),
            # shading that normal detail leaves in a diffuse map: darker where the true normal tilts away
            normal_detail=leakage(r["diffuse_albedo"], g["diffuse_albedo"], n_gt[..., 2:3], m,
                                  highpass_sigma=LEAK_SIGMA, control=own_detail),
        ),
        sharpness=SharpnessSet(
            albedo=sharpness(r["diffuse_albedo"], g["diffuse_albedo"], m, HF_SIGMA),
            normal=sharpness(r["normal"][..., :2], g["normal"][..., :2], m, HF_SIGMA),
            gain=sharpness(r["specular_gain"], g["specular_gain"], m, HF_SIGMA),
        ),
        own_covered_fraction=float(coverage_mask(run).mean()) if (run / "textures" / "coverage.png").is_file() else None,
        thin_evidence=_thin_scores(r, g, thin) if thin is not None and thin.any() else None,
    )
