"""The paper's claims (Figs. 8-10) and the baselines' as data, and how each is checked."""

from __future__ import annotations

import math

from benchmarks.quality.scores import MethodScores

# (method, reference, measure, the paper's statement). Every measure here is oriented: see MEASURES.
CLAIMS = [
    ("no_attenuation", "full", "albedo_psnr", "Fig. 8: ignoring the flash attenuation gives a wrong diffuse map"),
    ("no_attenuation", "full", "heldout_psnr", "Fig. 8: ... that cannot reproduce the shading from all views"),
    ("no_attenuation", "calibrated_attenuation", "albedo_psnr", "calibration: M = 1 is worse than the M that "
                                                                "`calibrate flash` recovers (diffuse map)"),
    ("full", "fit_exposure_wb", "albedo_psnr", "calibration: with exposure / WB jitter, not fitting the per-frame "
                                               "gains gives a worse diffuse map"),
    ("no_fresnel", "full", "albedo_psnr", "Fig. 8: ignoring Fresnel gives a wrong diffuse map"),
    ("no_fresnel", "full", "heldout_psnr", "Fig. 8: ... that cannot reproduce the shading from all views"),
    ("joint", "full", "leak_gain", "Fig. 9: a joint optimization leaks specular into the diffuse map"),
    ("joint", "full", "leak_gain_raw", "Fig. 9: ... (all frequencies)"),
    ("joint", "full", "leak_normal", "Fig. 9: ... and normal detail"),
    ("joint_parallel_only", "full", "leak_gain", "Fig. 9: without cross-polarization, specular leaks into the "
                                                 "diffuse map"),
    ("joint_parallel_only", "full", "leak_gain_raw", "Fig. 9: ... (all frequencies)"),
    ("joint_parallel_only", "full", "albedo_psnr", "Fig. 9: ... (the diffuse map is wrong)"),
    ("finest_only", "full", "albedo_hf_error", "Fig. 10: the finest level directly (no coarse-to-fine, no mip "
                                               "selection) is blurrier"),
    ("finest_only", "full", "normal_hf_error", "Fig. 10: ... (normal map)"),
    ("video_only", "full", "albedo_hf_error", "Fig. 10: video frames alone are blurrier"),
    ("video_only", "full", "normal_hf_error", "Fig. 10: ... (normal map)"),
    ("finest_only_trilinear", "full", "albedo_hf_error", "Fig. 10, with trilinear lookups at the finest level: "
                                                         "blurrier"),
    ("finest_only_trilinear", "full", "normal_hf_error", "... (normal map)"),
    ("video_only", "finest_only", "albedo_hf_error", "Fig. 10: video frames alone are blurrier still"),
    ("stitched", "full", "albedo_psnr", "the method beats a stitched texture (diffuse map)"),
    ("stitched", "full", "heldout_psnr", "... and on held-out frames"),
    ("delit", "full", "albedo_psnr", "the method beats Lambertian delit stitching (diffuse map)"),
    ("delit", "full", "heldout_psnr", "... and on held-out frames"),
    ("delit_as", "full", "albedo_psnr", "the method beats delit stitching through eq. (4) (diffuse map)"),
    ("delit_as", "full", "heldout_psnr", "... and on held-out frames"),
]
# measure -> (label, higher is better, resolution: differences smaller than this are within noise)
MEASURES = {
    "albedo_psnr": ("albedo PSNR dB", True, 0.2),
    "heldout_psnr": ("held-out PSNR dB (all val frames)", True, 0.2),
    "leak_gain": ("corr(albedo error, GT k_s), detail band, own detail controlled", False, 0.05),
    "leak_gain_raw": ("corr(albedo error, GT k_s)", False, 0.05),
    "leak_normal": ("corr(albedo error, GT normal n_z), detail band, own detail controlled", False, 0.05),
    "albedo_hf_error": ("albedo highest-band rel. error", False, 0.02),
    "normal_hf_error": ("normal highest-band rel. error", False, 0.02),
}


def measure(scores: MethodScores, key: str) -> float | None:
    """A claim's measure (MEASURES) of one method's scores; None if it was not measured or is not finite."""
    m = scores.measures
    held_all = scores.held_out.all
    v = {
        "albedo_psnr": m.textures.albedo_psnr,
        "heldout_psnr": None if held_all is None else held_all.psnr,
        "leak_gain": m.leakage.gain_detail.correlation,
        "leak_gain_raw": m.leakage.gain.correlation,
        "leak_normal": m.leakage.normal_detail.correlation,
        "albedo_hf_error": m.sharpness.albedo.band_rel_error,
        "normal_hf_error": m.sharpness.normal.band_rel_error,
    }[key]
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)


def check_claims(methods: dict[str, MethodScores]) -> list[dict]:
    out = []
    for method, ref, key, text in CLAIMS:
        if method not in methods or ref not in methods:
            continue
        label, higher, tol = MEASURES[key]
        a, b = measure(methods[ref], key), measure(methods[method], key)
        if a is None or b is None:
            holds, margin, verdict = None, None, "not measured"
        else:
            margin = (a - b) if higher else (b - a)  # > 0: the method is worse than the reference, as claimed
            holds = True if margin > tol else (False if margin < -tol else None)
            verdict = {True: "yes", False: "no", None: "within noise"}[holds]
        out.append({"method": method, "reference": ref, "measure": key, "label": label, "higher_is_better": higher,
                    "claim": text, "reference_value": a, "method_value": b, "margin": margin, "tolerance": tol,
                    "holds": holds, "verdict": verdict})
    return out
