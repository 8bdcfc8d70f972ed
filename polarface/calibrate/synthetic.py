"""Synthetic calibration photos with known answers (tests, the quality benchmark):

- `chart_photo`: a ColorChecker Classic (reference values) seen in perspective on a textured
  background, taken through a camera whose linear response is the inverse of a known 3x4 colour
  correction, with sensor noise, sRGB-encoded and quantized.
- `flat_target_photo`: a flat matte (Lambertian) target lit by a flash with a known image-space
  attenuation map M, at a given distance and tilt, through the capture's pinhole camera.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polarface.calibrate.reference import COLS, ROWS, reference_linear_rgb
from polarface.io.colour import linear_to_srgb

PATCH_SIDE = 0.8  # a patch's side over its cell's side (the rest is the chart's black body)
BODY_REFLECTANCE = 0.03


def _quantize(x: np.ndarray, bits: int) -> np.ndarray:
    q = float(2**bits - 1)
    return (np.round(np.clip(x, 0.0, 1.0) * q) / q).astype(np.float32)


def chart_photo(size: tuple[int, int], corners: np.ndarray, correction: np.ndarray, *, exposure: float = 1.0,
                noise: float = 0.004, bits: int = 8, seed: int = 0, with_chart: bool = True) -> np.ndarray:
    """An sRGB-encoded (H,W,3) photo in [0,1]. `corners`: the image pixels of the chart's corners at
    dark skin, bluish green, black, white. `correction`: the 3x4 A that maps the photo's linear
    camera RGB back to exposure * reference. `noise`: std of Gaussian noise on linear values (plus
    a signal-dependent part)."""
    import cv2

    w, h = size
    rng = np.random.default_rng(seed)
    # background: a smooth random scene, linear values ~0.05-0.6
    bg = rng.uniform(0.05, 0.6, (max(2, h // 40), max(2, w // 40), 3)).astype(np.float32)
    lin = cv2.resize(bg, (w, h), interpolation=cv2.INTER_CUBIC).clip(0.02, 0.8)
    if with_chart:
        src = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
        hom = cv2.getPerspectiveTransform(np.asarray(corners, np.float32), src).astype(np.float64)
        ss = 2  # supersampling per axis
        acc = np.zeros((h, w, 3), np.float64)
        cover = np.zeros((h, w), np.float64)
        ref = reference_linear_rgb().clip(0.0, None)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        for i in range(ss):
            for j in range(ss):
                px, py = xs + (j + 0.5) / ss, ys + (i + 0.5) / ss
                q = np.stack([px, py, np.ones_like(px)], -1) @ hom.T
                u, v = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
                inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
                cu, cv_ = u * COLS, v * ROWS
                col, row = np.floor(cu).clip(0, COLS - 1).astype(int), np.floor(cv_).clip(0, ROWS - 1).astype(int)
                in_patch = (np.abs(cu - col - 0.5) < PATCH_SIDE / 2) & (np.abs(cv_ - row - 0.5) < PATCH_SIDE / 2)
                val = np.where(in_patch[..., None], ref[row * COLS + col], BODY_REFLECTANCE)
                acc += np.where(inside[..., None], val, 0.0)
                cover += inside
        cover /= ss * ss
        chart = acc / (ss * ss) / np.maximum(cover, 1e-9)[..., None]
        lin = (lin * (1 - cover[..., None]) + chart * cover[..., None]).astype(np.float32)
    target = lin * exposure
    a = np.asarray(correction, np.float64)
    camera = (target - a[:, 3]) @ np.linalg.inv(a[:, :3]).T
    sigma = np.sqrt(noise**2 + 0.05 * noise * np.clip(camera, 0, None))
    camera = camera + rng.standard_normal(camera.shape) * sigma
    return _quantize(linear_to_srgb(np.clip(camera, 0.0, 1.0)), bits)


def flat_target_photo(intr, attenuation: np.ndarray, *, distance: float, yaw: float = 0.0, pitch: float = 0.0,
                      flash_cv=(0.0, 0.0, 0.0), level: float = 0.6, noise: float = 0.003, bits: int = 8,
                      seed: int = 0, dust: int = 0) -> np.ndarray:
    """An sRGB-encoded photo of a flat grey Lambertian plane lit by the flash: value = k · M(p) · cos / d²,
    k chosen so that the brightest pixel is `level` (linear). `attenuation`: M at the photo's size.
    `dust`: that many dark spots on the target (outliers the fit must ignore)."""
    from polarface.calibrate.flash import TargetPose
    from polarface.capture.cameras import pixel_directions_camera

    w, h = intr.width, intr.height
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    r = pixel_directions_camera(intr, xs + 0.5, ys + 0.5)
    normal = TargetPose(distance, yaw, pitch).normal()
    p0 = distance * normal  # the plane's point nearest the camera
    hit = r * ((p0 @ normal) / (r @ normal))[..., None]
    light = np.asarray(flash_cv, np.float64) - hit
    dist = np.linalg.norm(light, axis=-1)
    cos = np.clip(-(light @ normal) / dist, 0, None)
    value = attenuation * cos / dist**2
    value = value / value.max() * level
    for _ in range(dust):
        cx, cy, rad = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(2, 6)
        value = np.where((xs - cx) ** 2 + (ys - cy) ** 2 < rad**2, value * 0.5, value)
    value = value + rng.standard_normal(value.shape) * np.sqrt(noise**2 + 0.05 * noise * value)
    rgb = np.repeat(value[..., None], 3, axis=-1)
    return _quantize(linear_to_srgb(np.clip(rgb, 0.0, 1.0)), bits)


def jitter_exposures(capture: str | Path, *, stops: float = 1.0 / 3.0, wb_every: int = 3,
                     wb: tuple[float, float, float] = (1.15, 1.0, 0.8), seed: int = 0) -> np.ndarray:
    """Make a (synthetic, 16-bit PNG) capture look like a phone that could not lock exposure and white
    balance, IN PLACE: every training frame gets a true gain G (F,3) = 2^U(-stops, stops), times `wb`
    on every `wb_every`-th training frame, normalized to mean 1 per channel over each polarization's
    training frames (the normalization `fit_exposure` imposes, so the albedo scale stays the truth's).
    The manifest's `exposure` keeps the old value divided by max(G) and the image is multiplied by
    G / max(G) <= 1 (nothing clips), so the model, which trusts `exposure`, is off by G. Val frames are
    not touched (G = 1). Returns G (frames, 3); also written to ground_truth/frame_gain.json."""
    import json

    from polarface.io.colour import srgb_to_linear
    from polarface.io.images import read_image, write_png

    capture = Path(capture)
    m = json.loads((capture / "capture.json").read_text())
    rng = np.random.default_rng(seed)
    frames = m["frames"]
    g = np.ones((len(frames), 3))
    for pol in ("cross", "parallel"):
        idx = [i for i, f in enumerate(frames) if f["polarization"] == pol and f.get("split", "train") == "train"]
        gi = 2.0 ** rng.uniform(-stops, stops, len(idx))[:, None] * np.ones(3)
        gi[::wb_every] *= np.asarray(wb)
        g[idx] = gi / gi.mean(axis=0)
    for i, f in enumerate(frames):
        if np.allclose(g[i], 1.0):
            continue
        top = g[i].max()
        path = capture / f["file_path"]
        img = read_image(path)
        lin = srgb_to_linear(img.pixels[..., :3].astype(np.float64)) * (g[i] / top)
        write_png(path, linear_to_srgb(lin).astype(np.float32), bits=img.bit_depth)
        f["exposure"] = float(f.get("exposure", 1.0)) / top
    (capture / "capture.json").write_text(json.dumps(m, indent=1))
    (capture / "ground_truth").mkdir(exist_ok=True)
    (capture / "ground_truth" / "frame_gain.json").write_text(json.dumps(g.tolist()) + "\n")
    return g
