"""A ColorChecker Classic in a photo -> the capture's 3x4 affine `color_correction` (linear RGB).

Steps: decode the photo to linear camera RGB (the capture's `color_space` rule: sRGB curve for 8/16-bit
images, EXR linear); find the chart's four outer corners (colour-checker-detection's segmentation, or
the user's `--corners`); sample the centre of each of the 24 patches through the chart's homography
(all four rotations tried, the one that fits the reference best kept); fit `rgb' = A[:, :3] @ rgb +
A[:, 3]` by least squares against the reference (`reference.py`) scaled to the photo's exposure; check
that what was found really is a chart (uniform patches, a small residual) before returning anything.

Exposure: the reference is scaled per photo so that the neutral patches 8 ... 3.5 keep the brightness
they have in the photo. The correction therefore fixes colour, not exposure: a chart photographed
nearer or farther than the face gives the same matrix (the flash intensity and per-frame `exposure`
keep the brightness).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from polarface.calibrate.reference import COLS, ROWS, SCALE_PATCHES, colour_science, delta_e2000, reference_linear_rgb
from polarface.capture.frame_images import decode_colour
from polarface.errors import InputError, require_optional
from polarface.io.colour import linear_to_srgb
from polarface.io.images import read_image

PATCH_FILL = 0.5  # fraction of a patch cell's side sampled (its centre), away from edges and blur
MAX_PATCH_CV = 0.12  # a patch whose pixels vary more than this (std / mean, median over patches) is no patch
MAX_MEAN_DE_AFTER = 6.0  # a fit worse than this (mean ΔE2000 after correction) is not a ColorChecker
MAX_CANDIDATES = 3  # detected quadrilaterals tried per photo
CLIP_LEVEL = 0.985  # encoded value: patches with a channel above this are clipped and left out of the fit


@dataclass
class ChartSample:
    """The 24 patches as found in one photo."""

    path: str
    corners: np.ndarray  # (4,2) image pixels: chart corners at dark skin, bluish green, black, white
    rgb: np.ndarray  # (24,3) linear camera RGB (median of each patch's centre)
    variation: np.ndarray  # (24,) std/mean of each patch's centre pixels
    clipped: np.ndarray  # (24,) bool
    detector: str  # "colour-checker-detection" or "corners"


@dataclass
class ChartFit:
    matrix: np.ndarray  # (3,4)
    samples: list[ChartSample]
    delta_e_before: np.ndarray  # (photos, 24): camera RGB (exposure-scaled) vs reference
    delta_e_after: np.ndarray  # (photos, 24)
    used: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (photos, 24) patches in the fit
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (photo, why) where no chart was found

    def to_json(self) -> dict:
        from polarface.calibrate.reference import patch_names

        names = patch_names()
        return {
            "format": "polarface-color-chart/1",
            "color_correction": np.round(self.matrix, 6).tolist(),
            "reference": "ColorChecker24 - After November 2014 (X-Rite, D50), Bradford-adapted to D65, linear sRGB",
            "illuminant_assumption": "the flash is ~D65",
            "mean_delta_e2000_before": float(self.delta_e_before.mean()),
            "mean_delta_e2000_after": float(self.delta_e_after.mean()),
            "photos": [{"image": s.path, "detector": s.detector, "corners": np.round(s.corners, 2).tolist(),
                        "patches": [{"name": n, "delta_e2000_before": round(float(b), 3),
                                     "delta_e2000_after": round(float(a), 3), "clipped": bool(c)}
                                    for n, b, a, c in zip(names, db, da, s.clipped)]}
                       for s, db, da in zip(self.samples, self.delta_e_before, self.delta_e_after)],
            "skipped": [{"image": p, "reason": why} for p, why in self.skipped],
        }


def linear_photo(path: str | Path, color_space: str = "srgb") -> tuple[np.ndarray, np.ndarray]:
    """(linear camera RGB, encoded RGB) of a photo, both (H,W,3) float32; no colour correction."""
    img = read_image(path)
    linear = decode_colour(img.pixels, img.is_float, color_space, None)
    if img.is_float:
        return linear, linear_to_srgb(linear).astype(np.float32)
    enc = img.pixels[..., :3] if img.pixels.shape[-1] >= 3 else np.repeat(img.pixels[..., :1], 3, axis=-1)
    return linear, enc.astype(np.float32)


def chart_homography(corners: np.ndarray) -> np.ndarray:
    """3x3 map from chart coordinates (u right over COLS cells, v down over ROWS cells, both [0,1])
    to image pixels, given the image positions of chart corners (0,0), (1,0), (1,1), (0,1)."""
    import cv2

    src = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    return cv2.getPerspectiveTransform(src, np.asarray(corners, np.float32)).astype(np.float64)


def _patch_pixels(h: np.ndarray, r: int, c: int, n: int = 9) -> np.ndarray:
    """(n*n, 2) image points covering the centre PATCH_FILL of cell (r, c)."""
    t = (np.arange(n) + 0.5) / n - 0.5
    u = (c + 0.5 + t * PATCH_FILL) / COLS
    v = (r + 0.5 + t * PATCH_FILL) / ROWS
    uu, vv = np.meshgrid(u, v)
    p = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=-1) @ h.T
    return p[:, :2] / p[:, 2:3]


def sample_patches(linear: np.ndarray, encoded: np.ndarray, corners: np.ndarray, path: str,
                   detector: str) -> ChartSample:
    """Median linear RGB of each patch's centre (nearest pixels of a 9x9 lattice per patch)."""
    hgt, wid = linear.shape[:2]
    hom = chart_homography(corners)
    rgb, var, clip = np.zeros((24, 3)), np.zeros(24), np.zeros(24, bool)
    for r in range(ROWS):
        for c in range(COLS):
            p = _patch_pixels(hom, r, c)
            x = np.floor(p[:, 0]).astype(int)
            y = np.floor(p[:, 1]).astype(int)
            if x.min() < 0 or y.min() < 0 or x.max() >= wid or y.max() >= hgt:
                raise InputError(path, f"chart patch {r * COLS + c + 1} lies outside the {wid}x{hgt} image",
                                 key="--corners", expected="the chart's four corners inside the image")
            px = linear[y, x].astype(np.float64)
            k = r * COLS + c
            rgb[k] = np.median(px, axis=0)
            lum = px.mean(axis=1)
            var[k] = lum.std() / max(abs(lum.mean()), 1e-4)
            clip[k] = bool((encoded[y, x] >= CLIP_LEVEL).any())
    return ChartSample(path, np.asarray(corners, np.float64), rgb, var, clip, detector)


def exposure_scale(camera_rgb: np.ndarray) -> float:
    """Photo brightness / reference brightness over the mid neutral patches."""
    ref = reference_linear_rgb()
    idx = list(SCALE_PATCHES)
    return float(camera_rgb[idx].mean() / ref[idx].mean())


def fit_affine(samples: list[ChartSample]) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares 3x4 A with A[:, :3] @ camera + A[:, 3] = exposure_k * reference, over every
    unclipped patch of every photo. Returns (A, used patches (photos, 24))."""
    ref = reference_linear_rgb()
    xs, ys, used = [], [], []
    for s in samples:
        ok = ~s.clipped
        used.append(ok)
        k = exposure_scale(s.rgb)
        xs.append(np.hstack([s.rgb[ok], np.ones((ok.sum(), 1))]))
        ys.append(ref[ok] * k)
    x, y = np.vstack(xs), np.vstack(ys)
    if len(x) < 8:
        raise InputError(samples[0].path, f"only {len(x)} unclipped chart patches", key="image",
                         expected="a chart exposed so that at most a few patches clip")
    sol, *_ = np.linalg.lstsq(x, y, rcond=None)
    return sol.T, np.array(used)


def apply_affine(a: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    return rgb @ a[:, :3].T + a[:, 3]


def evaluate(a: np.ndarray, samples: list[ChartSample]) -> tuple[np.ndarray, np.ndarray]:
    """ΔE2000 per patch (photos, 24) before (camera RGB) and after the correction, each photo's values
    brought to the reference's scale by its exposure."""
    ref = reference_linear_rgb()
    before, after = [], []
    for s in samples:
        k = exposure_scale(s.rgb)
        before.append(delta_e2000(s.rgb / k, ref))
        after.append(delta_e2000(apply_affine(a, s.rgb) / k, ref))
    return np.array(before), np.array(after)


def _sample_bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    import cv2

    m = pts.astype(np.float32).reshape(-1, 1, 2) - 0.5  # pixel centres at integer + 0.5
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(len(pts), -1)


def refine_corners(encoded: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Move the 4 corners (Nelder-Mead, a few % of the chart's size at most) to make the patches
    uniform and distinct: minimize within-patch over between-patch variance of the encoded values
    sampled (bilinearly) over 70 % of each cell. Corrects the detector's loose rectangles and
    roughly clicked --corners."""
    from scipy.optimize import minimize

    corners = np.asarray(corners, np.float64)
    size = float(np.linalg.norm(corners[2] - corners[0]))
    img = np.ascontiguousarray(encoded, np.float32)
    n = 7
    t = (np.arange(n) + 0.5) / n - 0.5
    uu, vv = np.meshgrid(t * 0.7, t * 0.7)
    cells = [(r, c) for r in range(ROWS) for c in range(COLS)]
    uv = np.concatenate([np.stack([(c + 0.5 + uu.ravel()) / COLS, (r + 0.5 + vv.ravel()) / ROWS], -1)
                         for r, c in cells])
    uv1 = np.hstack([uv, np.ones((len(uv), 1))])

    def cost(x):
        q = corners + x.reshape(4, 2) * size
        hom = chart_homography(q)
        p = uv1 @ hom.T
        vals = _sample_bilinear(img, p[:, :2] / p[:, 2:3]).reshape(24, n * n, 3)
        within = vals.var(axis=1).sum()
        between = vals.mean(axis=1).var(axis=0).sum() * n * n
        return within / max(between, 1e-12) + 10.0 * max(0.0, np.abs(x).max() - 0.08) ** 2

    best = np.zeros(8)
    for step in (0.02, 0.005):
        simplex = np.vstack([best] + [best + step * np.eye(8)[i] for i in range(8)])
        res = minimize(cost, best, method="Nelder-Mead", options={"initial_simplex": simplex, "maxiter": 1500,
                                                                      "xatol": 1e-4, "fatol": 1e-7})
        best = res.x
    return corners + best.reshape(4, 2) * size


def _oriented(linear, encoded, corners, path, detector) -> ChartSample:
    """The rotation of the corner order (0, 90, 180, 270 degrees) whose patches an affine map takes
    closest to the reference."""
    best, best_err = None, np.inf
    corners = refine_corners(encoded, corners)
    for k in range(4):
        s = sample_patches(linear, encoded, np.roll(corners, -k, axis=0), path, detector)
        a, _ = fit_affine([s])
        err = float(evaluate(a, [s])[1].mean())
        if err < best_err:
            best, best_err = s, err
    return best


def detect_corners(encoded: np.ndarray, path: str) -> list[np.ndarray]:
    """Candidate chart quadrilaterals (4,2) in image pixels from colour-checker-detection's
    segmentation (run on the encoded image, as the library expects); [] if it finds none."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        colour_science()  # the detector's own dependency, from the calibrate extra
        segmenter_default = require_optional(
            "colour_checker_detection", "calibrate", "polarface calibrate color (chart detection)",
            package="colour-checker-detection",
            install="pip install --no-deps colour-checker-detection==0.2.3 (see README), or give --corners",
        ).segmenter_default

        h, w = encoded.shape[:2]
        data = segmenter_default(np.clip(encoded, 0, 1).astype(np.float32), apply_cctf_encoding=False,
                                 additional_data=True)
    quads = []
    portrait = h > w  # the library turns portrait images 90 degrees clockwise, then resizes to 1440 wide
    scale = max(w, h) / 1440.0
    for q in data.rectangles:
        q = np.asarray(q, np.float64) * scale
        if portrait:  # rotated (x', y') = (h - y, x)  ->  (x, y) = (y', h - x')
            q = np.stack([q[:, 1], h - q[:, 0]], axis=-1)
        quads.append(_canonical_order(q))
    # the largest few (a chart is usually the biggest grid of patches in view)
    def area(q):
        a, b = q[2] - q[0], q[3] - q[1]
        return abs(float(a[0] * b[1] - a[1] * b[0])) / 2

    area = [area(q) for q in quads]
    return [quads[i] for i in np.argsort(area)[::-1][:MAX_CANDIDATES]]


def _canonical_order(q: np.ndarray) -> np.ndarray:
    """Order 4 points clockwise (image y down) starting from the one nearest the top-left, with the
    long side first (a chart is wider than tall), so that rotation search starts upright."""
    c = q.mean(axis=0)
    ang = np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0])
    q = q[np.argsort(ang)]  # clockwise in image coordinates (y down)
    start = int(np.argmin(q[:, 0] + q[:, 1]))
    q = np.roll(q, -start, axis=0)
    if np.linalg.norm(q[1] - q[0]) < np.linalg.norm(q[3] - q[0]):
        q = np.roll(q, -1, axis=0)
    return q


def find_chart(path: str | Path, *, corners: np.ndarray | None = None, color_space: str = "srgb") -> ChartSample:
    """The chart's 24 patches in one photo, by detection or from the given corners; `InputError` when
    no ColorChecker is there."""
    path = str(path)
    linear, encoded = linear_photo(path, color_space)
    if corners is not None:
        cands, detector = [np.asarray(corners, np.float64)], "corners"
    else:
        cands, detector = detect_corners(encoded, path), "colour-checker-detection"
        if not cands:
            raise InputError(path, "no ColorChecker Classic found in the photo", key="image",
                             expected="a photo with the whole 24-patch chart in view, or --corners x,y x,y x,y x,y")
    best, best_err = None, np.inf
    for q in cands:
        try:
            s = _oriented(linear, encoded, q, path, detector)
        except InputError:
            continue
        a, _ = fit_affine([s])
        err = float(evaluate(a, [s])[1].mean())
        if err < best_err:
            best, best_err = s, err
    if best is None:
        raise InputError(path, "no ColorChecker Classic found in the photo", key="image",
                         expected="a photo with the whole 24-patch chart in view, or --corners x,y x,y x,y x,y")
    cv = float(np.median(best.variation))
    if cv > MAX_PATCH_CV or best_err > MAX_MEAN_DE_AFTER:
        raise InputError(path, f"what was found is not a ColorChecker Classic (patch variation {cv:.2f}, "
                         f"best affine fit mean ΔE2000 {best_err:.1f})", key="--corners" if corners is not None
                         else "image", expected=f"24 uniform patches (variation ≤ {MAX_PATCH_CV}) that an affine "
                         f"colour map brings within ΔE2000 {MAX_MEAN_DE_AFTER} of the reference")
    return best


def calibrate_color(paths: list[str | Path], *, corners: list[np.ndarray | None] | None = None,
                    color_space: str = "srgb") -> ChartFit:
    """Fit the capture's colour correction to the ColorChecker in each photo. Of several photos, those
    where no chart is found are left out (`ChartFit.skipped`, with the reason); none found, or a
    single photo without one, is the `InputError` of the first."""
    corners = corners or [None] * len(paths)
    samples, skipped, first = [], [], None
    for p, c in zip(paths, corners):
        try:
            samples.append(find_chart(p, corners=c, color_space=color_space))
        except InputError as e:
            if len(paths) == 1:
                raise
            first = first or e
            skipped.append((str(p), e.detail))
    if not samples:
        raise first
    a, used = fit_affine(samples)
    before, after = evaluate(a, samples)
    return ChartFit(a, samples, before, after, used, skipped)
