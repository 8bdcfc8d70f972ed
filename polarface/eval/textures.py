"""Recovered textures against ground truth (synthetic captures): over the texels the fit covered."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from polarface.textures.resize import resize_texture


def _resample(img: np.ndarray, resolution: int) -> np.ndarray:
    if img.shape[0] == resolution:
        return img
    t = torch.as_tensor(np.ascontiguousarray(img.transpose(2, 0, 1)))
    return resize_texture(t, resolution).numpy().transpose(1, 2, 0)


@dataclass(frozen=True)
class TextureScores:
    covered_fraction: float
    albedo_psnr: float  # linear albedo, peak 1
    albedo_mean_rel_error: float
    normal_mean_deg: float
    normal_median_deg: float
    gain_rel_error: float  # mean |k_s - gt| / gt where gt > gain_threshold
    gain_correlation: float
    roughness_blend_error: float | None = None

    def to_json(self) -> dict:
        return asdict(self)


def compare_textures(run: dict[str, np.ndarray], gt: dict[str, np.ndarray], coverage: np.ndarray,
                     gain_threshold: float = 0.2, margin: int = 2) -> TextureScores:
    """run/gt: texture images (HxWxC, row 0 = v = 1). coverage: (R,R) bool texels the fit touched, eroded
    by `margin` texels so that chart borders and half-seen texels don't dominate."""
    from scipy import ndimage

    r = run["diffuse_albedo"].shape[0]
    g = {k: _resample(v, r) for k, v in gt.items()}
    cov = ndimage.binary_erosion(coverage, iterations=margin) if margin else coverage
    a, ag = run["diffuse_albedo"][cov], g["diffuse_albedo"][cov]
    mse = float(np.mean((a - ag) ** 2))
    n, ng = run["normal"][cov], g["normal"][cov]
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    ng = ng / np.linalg.norm(ng, axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(n * ng, -1), -1.0, 1.0)))
    s, sg = run["specular_gain"][cov][:, 0], g["specular_gain"][cov][:, 0]
    sig = sg > gain_threshold
    rel = float(np.mean(np.abs(s[sig] - sg[sig]) / sg[sig])) if sig.any() else float("nan")
    corr = float(np.corrcoef(s, sg)[0, 1]) if s.std() > 0 and sg.std() > 0 else float("nan")
    return TextureScores(
        covered_fraction=float(cov.mean()),
        albedo_psnr=float(10 * np.log10(1.0 / max(mse, 1e-20))),
        albedo_mean_rel_error=float(np.mean(np.abs(a - ag) / np.maximum(ag, 1e-3))),
        normal_mean_deg=float(ang.mean()), normal_median_deg=float(np.median(ang)),
        gain_rel_error=rel, gain_correlation=corr)
