"""The benchmark's texture measures (polarface.eval.textures): leakage of a ground-truth signal into the
albedo's error (the joint ablation, paper Fig. 9) and the highest-frequency band of a map (sharpness,
the coarse-to-fine ablations, Fig. 10)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from polarface.eval.textures import highpass, leakage, sharpness

R = 96


def _fields(seed: int = 0):
    rng = np.random.default_rng(seed)
    albedo = 0.4 + 0.1 * ndimage.gaussian_filter(rng.standard_normal((R, R, 3)), (3, 3, 0))
    albedo += 0.03 * rng.standard_normal((R, R, 3))  # fine detail
    gain = np.clip(0.4 + 0.3 * ndimage.gaussian_filter(rng.standard_normal((R, R)), 2) * 3, 0, 1)
    mask = np.zeros((R, R), bool)
    mask[10:-10, 8:-12] = True
    return albedo.astype(np.float32), gain.astype(np.float32), mask


def test_leakage_finds_a_leaked_signal_and_not_noise():
    gt, gain, mask = _fields()
    leaked = gt * (1.0 + 0.3 * gain[..., None])
    s = leakage(leaked, gt, gain, mask)
    assert s.correlation == pytest.approx(1.0, abs=1e-6)
    assert s.slope == pytest.approx(0.3, rel=1e-4)
    assert s.texels == mask.sum()
    noisy = gt * (1.0 + 0.05 * np.random.default_rng(1).standard_normal(gt.shape[:2]))[..., None]
    n = leakage(noisy, gt, gain[..., None], mask)  # HxWx1 signals are accepted too
    assert abs(n.correlation) < 0.1 and abs(n.slope) < 0.02
    # a perfect albedo leaks nothing; a constant signal has no correlation to speak of
    assert leakage(gt, gt, gain, mask).correlation == 0.0
    assert np.isnan(leakage(leaked, gt, np.full_like(gain, 0.5), mask).correlation)


def test_leakage_only_counts_the_mask():
    gt, gain, mask = _fields()
    leaked = gt * (1.0 + 0.3 * gain[..., None])
    garbage = leaked.copy()
    garbage[~mask] = 5.0
    for sigma in (None, 1.5):
        a, b = leakage(leaked, gt, gain, mask, sigma), leakage(garbage, gt, gain, mask, sigma)
        assert a.correlation == pytest.approx(b.correlation, abs=1e-9), sigma


def test_leakage_highpass_ignores_slow_errors():
    """An error that follows only the smooth part of the signal (a fit biased over a whole region, say)
    correlates with the raw signal, but not with its detail."""
    gt, gain, mask = _fields()
    rng = np.random.default_rng(3)
    detail = 0.2 * rng.standard_normal((R, R))
    smooth = ndimage.gaussian_filter(gain, 6)
    signal = smooth + detail
    biased = gt * (1.0 + 0.5 * smooth[..., None])
    assert leakage(biased, gt, signal, mask).correlation > 0.1
    assert abs(leakage(biased, gt, signal, mask, highpass_sigma=1.0).correlation) < 0.1
    leaked = gt * (1.0 + 0.5 * signal[..., None])
    assert leakage(leaked, gt, signal, mask, highpass_sigma=1.0).correlation > 0.95


def test_highpass_is_the_finest_band():
    rng = np.random.default_rng(0)
    flat = np.full((32, 32, 3), 0.7)
    np.testing.assert_allclose(highpass(flat), 0.0, atol=1e-12)
    ramp = np.tile(np.linspace(0, 1, 32), (32, 1))
    assert np.abs(highpass(ramp)[4:-4, 4:-4]).max() < 1e-9  # linear trends carry no detail
    x = rng.standard_normal((32, 32))
    assert highpass(x).shape == x.shape
    smooth = ndimage.gaussian_filter(x, 4)
    assert np.mean(highpass(smooth) ** 2) < 0.01 * np.mean(highpass(x) ** 2)


def test_sharpness_of_truth_blur_and_noise():
    gt, _, mask = _fields()
    s = sharpness(gt, gt, mask)
    assert s.energy_ratio == pytest.approx(1.0) and s.band_rel_error == pytest.approx(0.0, abs=1e-12)
    blurred = ndimage.gaussian_filter(gt, (1.5, 1.5, 0))
    b = sharpness(blurred, gt, mask)
    assert b.energy_ratio < 0.3 and 0.7 < b.band_rel_error < 1.0
    noisy = gt + 0.03 * np.random.default_rng(5).standard_normal(gt.shape).astype(np.float32)
    n = sharpness(noisy, gt, mask)
    assert n.energy_ratio > 1.5 and n.band_rel_error > 0.5  # detail that is there but wrong
    # more blur, less detail: the measure orders blur levels
    scores = [sharpness(ndimage.gaussian_filter(gt, (s, s, 0)), gt, mask).band_rel_error for s in (0.5, 1.0, 2.0)]
    assert scores == sorted(scores)
    # a half-resolution map's detail is lost too, whichever resolution it is compared at
    half = gt.reshape(R // 2, 2, R // 2, 2, 3).mean(axis=(1, 3))
    up = np.repeat(np.repeat(half, 2, 0), 2, 1)
    assert sharpness(up, gt, mask).band_rel_error > 0.4


def test_sharpness_only_counts_the_mask_and_resamples_the_truth():
    gt, _, mask = _fields()
    blurred = ndimage.gaussian_filter(gt, (1.0, 1.0, 0))
    garbage = blurred.copy()
    garbage[~mask] = -3.0
    a, b = sharpness(blurred, gt, mask), sharpness(garbage, gt, mask)
    assert a.band_rel_error == pytest.approx(b.band_rel_error, abs=1e-12)
    assert a.texels == b.texels < mask.sum()
    # ground truth at twice the resolution is area-averaged to the map's first
    gt2 = np.repeat(np.repeat(gt, 2, 0), 2, 1)
    assert sharpness(gt, gt2, mask).band_rel_error == pytest.approx(0.0, abs=1e-6)
    # single-channel maps (the specular gain) work as HxW
    assert sharpness(gt[..., 0], gt[..., :1], mask).band_rel_error == pytest.approx(0.0, abs=1e-12)


def test_leakage_control_separates_blur_from_leakage():
    """Skin's specular gain shares the albedo's detail (pores are darker and less shiny). A blurred
    albedo is too bright exactly there, so its error correlates with the gain although nothing leaked;
    controlling for the truth's albedo detail removes that, and keeps a real leak."""
    rng = np.random.default_rng(7)
    pores = ndimage.gaussian_filter((rng.random((R, R)) < 0.05).astype(float), 0.8)
    pores /= pores.max()
    gt = (0.5 * (1.0 - 0.3 * pores))[..., None] * np.array([1.0, 0.7, 0.6])
    gain = 0.4 * (1.0 - 0.5 * pores) + 0.05 * ndimage.gaussian_filter(rng.standard_normal((R, R)), 1.0)
    mask = np.ones((R, R), bool)
    control = np.log(gt.mean(axis=-1))
    blurred = ndimage.gaussian_filter(gt, (1.0, 1.0, 0))
    confounded = leakage(blurred, gt, gain, mask, highpass_sigma=2.0)
    assert confounded.correlation < -0.5  # blur looks like (negative) leakage ...
    fair = leakage(blurred, gt, gain, mask, highpass_sigma=2.0, control=control)
    assert abs(fair.correlation) < 0.2  # ... until the albedo's own detail is controlled for
    leaked = blurred * (1.0 + 0.5 * gain[..., None])
    assert leakage(leaked, gt, gain, mask, highpass_sigma=2.0, control=control).correlation > 0.3
    # a signal that is all albedo detail has nothing left to follow
    assert np.isnan(leakage(leaked, gt, control, mask, control=control).correlation)
