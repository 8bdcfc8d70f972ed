"""Photos of a flat matte target -> the flash's image-space attenuation map M (`light.attenuation_map`).

Each photo sees a plane at a known distance D (along its normal) and tilt. For pixel p with camera ray
r (the capture's camera model, distortion included), the plane point is x = r D / (n·r), the flash at
l (the capture's `light.offset`), ω = normalize(l − x), d = |l − x|, and a Lambertian target gives

    I(p) = k_i · M(p) · (n_s·ω)₊ / d²        (n_s the plane's normal facing the camera)

with k_i one unknown constant per photo (exposure × intensity × albedo / π). So
log(I d² / cos) = log k_i + log M(p): log M is fitted as a polynomial of total degree ≤ `degree` in
normalized image coordinates (x in [−1, 1], y scaled by h/w: an off-centre hot spot and elliptical
fall-off are within degree 2, asymmetries within 3-4), jointly over the photos with one offset each,
by iteratively reweighted least squares (Tukey biweight on the residuals: dust, texture, a missed
reflection do not pull the fit). Camera vignetting is part of M (it is in the capture's photos too).

M is written at the photos' resolution, normalized to a peak of 1 (the flash's `intensity` is then
its on-axis peak; the spec leaves the normalization to the writer: only M's shape matters next to a
fitted albedo, its scale trades against `light.intensity`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polarface.capture.cameras import Intrinsics, pixel_directions_camera
from polarface.errors import InputError

SAMPLE_WIDTH = 160  # photos are area-averaged to about this width for the fit
CLIP_LEVEL = 0.985  # encoded value: clipped pixels are not used
MIN_COS = 0.1


@dataclass(frozen=True)
class TargetPose:
    """A flat target: distance from the camera centre to the plane along its normal (the capture's
    world units, those of `light.offset`), and its tilt: the plane's normal turned from the optical
    axis by `yaw` degrees about the camera's y axis (positive: the target's right side farther) and
    `pitch` degrees about its x axis (positive: the top farther)."""

    distance: float
    yaw: float = 0.0
    pitch: float = 0.0

    def normal(self) -> np.ndarray:
        """Unit normal in camera coordinates (OpenCV: x right, y down, z forward), pointing away from the camera."""
        # plane n·x = distance: a point right of centre (x > 0) lies at depth (distance + x sin(yaw)) / cos(yaw),
        # farther for yaw > 0; one above centre (y < 0 in OpenCV axes) farther for pitch > 0
        a, b = np.deg2rad(self.yaw), np.deg2rad(self.pitch)
        n = np.array([-np.sin(a) * np.cos(b), np.sin(b), np.cos(a) * np.cos(b)])
        return n / np.linalg.norm(n)


def flash_position_cv(offset_gl) -> np.ndarray:
    """`light.offset` (camera frame of transform_matrix: OpenGL axes) in OpenCV camera axes."""
    o = np.asarray(offset_gl, np.float64)
    return np.array([o[0], -o[1], -o[2]])


def shading(intr: Intrinsics, pose: TargetPose, flash_cv: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """(n_s·ω)₊ / d² at pixel coordinates (px, py) for a flat target."""
    r = pixel_directions_camera(intr, px, py)
    n = pose.normal()
    t = pose.distance / np.maximum(r @ n, 1e-9)
    x = r * t[..., None]
    to_l = flash_cv - x
    d2 = (to_l * to_l).sum(-1)
    cos = (to_l @ (-n)) / np.sqrt(d2)
    return np.clip(cos, 0.0, None) / d2


def normalized_coords(px: np.ndarray, py: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates -> x in [-1, 1] across the width, y over the height scaled by h / w."""
    return px / w * 2 - 1, (py / h * 2 - 1) * h / w


def _basis(xn: np.ndarray, yn: np.ndarray, degree: int) -> np.ndarray:
    cols = [xn ** i * yn ** j for i in range(degree + 1) for j in range(degree + 1 - i) if i + j > 0]
    return np.stack(cols, axis=-1)


@dataclass
class FlashFit:
    coefficients: np.ndarray  # polynomial of log M (no constant)
    degree: int
    width: int
    height: int
    log_offsets: np.ndarray  # (photos,) log k_i
    residual_rms: np.ndarray  # (photos,) RMS relative residual of the used pixels
    repeatability: np.ndarray  # (photos,) RMS relative difference of that photo's own M from the joint M (NaN: one photo)
    repeatability_max: np.ndarray  # (photos,) max relative difference
    peak: float  # max of the unnormalized model over the image (the map is divided by it)

    def map(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """M at (height, width) pixels (default: the photos'), peak 1."""
        w, h = width or self.width, height or self.height
        return evaluate_map(self.coefficients, self.degree, w, h) / self.peak

    def to_json(self, paths: list[str]) -> dict:
        """The report; repeatability is null with one photo (there is no joint map to compare with)."""
        def num(v):
            return round(float(v), 5) if np.isfinite(v) else None

        return {"format": "polarface-flash-attenuation/1", "degree": self.degree, "size": [self.width, self.height],
                "normalization": "peak = 1",
                "photos": [{"image": p, "residual_rms": num(r), "repeatability_rms": num(a), "repeatability_max": num(b)}
                           for p, r, a, b in zip(paths, self.residual_rms, self.repeatability,
                                                 self.repeatability_max)]}


def evaluate_map(coef: np.ndarray, degree: int, w: int, h: int) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xn, yn = normalized_coords(xs + 0.5, ys + 0.5, w, h)
    return np.exp(_basis(xn, yn, degree) @ coef).astype(np.float32)


def _irls(a: np.ndarray, y: np.ndarray, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Tukey-biweight IRLS for a @ x ≈ y; returns (x, weights)."""
    w = np.ones(len(y))
    x = np.zeros(a.shape[1])
    for _ in range(iterations):
        sw = np.sqrt(w)
        x, *_ = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)
        r = y - a @ x
        s = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-6
        u = r / (4.685 * s)
        w = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
    return x, w


@dataclass
class FlatPhoto:
    """One photo's samples: pixel centres (px, py) at full resolution, linear luminance, usable."""

    px: np.ndarray
    py: np.ndarray
    value: np.ndarray
    ok: np.ndarray


def sample_photo(linear: np.ndarray, encoded: np.ndarray | None, path: str) -> FlatPhoto:
    """Area-average a photo to ~SAMPLE_WIDTH wide; blocks with a clipped or black pixel are not used."""
    h, w = linear.shape[:2]
    f = max(1, w // SAMPLE_WIDTH)
    hb, wb = h // f, w // f
    lum = linear[: hb * f, : wb * f].mean(axis=-1)
    blocks = lum.reshape(hb, f, wb, f).mean(axis=(1, 3))
    ok = blocks > 1e-4
    if encoded is not None:
        clipped = (encoded[: hb * f, : wb * f] >= CLIP_LEVEL).any(axis=-1).reshape(hb, f, wb, f).any(axis=(1, 3))
        ok &= ~clipped
    if ok.mean() < 0.5:
        raise InputError(path, f"only {100 * ok.mean():.0f} % of the photo is usable (not clipped, not black)",
                         key="image", expected="a flat target filling the frame, exposed below clipping")
    ys, xs = np.mgrid[0:hb, 0:wb].astype(np.float64)
    return FlatPhoto((xs + 0.5) * f, (ys + 0.5) * f, blocks, ok)


def fit_attenuation(photos: list[FlatPhoto], poses: list[TargetPose], intr: Intrinsics, flash_cv: np.ndarray,
                    *, degree: int = 4, paths: list[str] | None = None) -> FlashFit:
    """Joint robust fit of log M over the photos (module docstring)."""
    w, h = intr.width, intr.height
    paths = paths or [f"photo {i}" for i in range(len(photos))]
    rows, ys, which = [], [], []
    for i, (ph, pose) in enumerate(zip(photos, poses)):
        s = shading(intr, pose, flash_cv, ph.px, ph.py)
        ok = ph.ok & (s > 0)
        xn, yn = normalized_coords(ph.px[ok], ph.py[ok], w, h)
        rows.append(_basis(xn, yn, degree))
        ys.append(np.log(ph.value[ok]) - np.log(s[ok]))
        which.append(np.full(ok.sum(), i))
        if ok.sum() < 50:
            raise InputError(paths[i], "too few usable pixels on the target", key="image",
                             expected="a target that faces the camera and fills the frame")
    basis, y, which = np.vstack(rows), np.concatenate(ys), np.concatenate(which)
    n = len(photos)
    onehot = np.zeros((len(y), n))
    onehot[np.arange(len(y)), which] = 1.0
    a = np.hstack([basis, onehot])
    x, wts = _irls(a, y)
    coef, offs = x[: basis.shape[1]], x[basis.shape[1]:]
    res = y - a @ x
    resid = np.array([np.sqrt(np.mean(np.expm1(res[(which == i) & (wts > 0)]) ** 2)) for i in range(n)])
    full = evaluate_map(coef, degree, w, h)
    peak = float(full.max())
    rep, rep_max = np.full(n, np.nan), np.full(n, np.nan)
    if n > 1:
        joint = full / peak
        for i in range(n):
            sel = which == i
            xi, _ = _irls(np.hstack([basis[sel], np.ones((sel.sum(), 1))]), y[sel])
            own = evaluate_map(xi[:-1], degree, w, h)
            own /= own.max()
            rel = own / joint - 1
            rep[i], rep_max[i] = float(np.sqrt(np.mean(rel ** 2))), float(np.abs(rel).max())
    return FlashFit(coef, degree, w, h, offs, resid, rep, rep_max, peak)
