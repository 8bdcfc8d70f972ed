"""Calibration: colour chart -> color_correction, flat-target photos -> flash attenuation map M."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polarface.calibrate.color_chart import calibrate_color
from polarface.calibrate.flash import TargetPose, fit_attenuation, flash_position_cv, sample_photo
from polarface.calibrate.reference import delta_e2000, reference_linear_rgb
from polarface.calibrate.synthetic import chart_photo, flat_target_photo
from polarface.capture.cameras import Intrinsics
from polarface.cli import main
from polarface.errors import InputError
from polarface.io.colour import srgb_to_linear
from polarface.io.images import resize_bilinear, write_png
from polarface.jobs.synth.synth import DISTORTION, attenuation_map

# camera linear RGB -> exposure x reference: a plausible phone colour matrix with a small black offset
A_TRUE = np.array([[1.25, -0.18, 0.03, 0.004], [-0.10, 1.18, -0.05, 0.002], [0.02, -0.22, 1.30, 0.003]])
SIZE = (768, 512)
PERSPECTIVE_ROT180 = np.array([[940.0, 620.0], [280.0, 650.0], [250.0, 260.0], [880.0, 180.0]]) * 0.6
FRONT = np.array([[300.0, 200.0], [900.0, 210.0], [890.0, 610.0], [310.0, 600.0]]) * 0.6


def _scale_free(a: np.ndarray) -> np.ndarray:
    """A 3x4 correction divided by its mean diagonal: the fit keeps the photo's brightness, so the
    recovered matrix equals the true one up to one factor."""
    return a / np.mean(np.diag(a[:, :3]))


@pytest.fixture(scope="module")
def chart_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("charts")
    write_png(d / "rot180.png", chart_photo(SIZE, PERSPECTIVE_ROT180, A_TRUE, exposure=0.8, seed=1), bits=8)
    write_png(d / "front.png", chart_photo(SIZE, FRONT, A_TRUE, exposure=0.5, seed=2), bits=8)
    write_png(d / "none.png", chart_photo(SIZE, FRONT, A_TRUE, with_chart=False, seed=3), bits=8)
    return d


def test_reference_values_are_the_colour_science_chart():
    ref = reference_linear_rgb()
    assert ref.shape == (24, 3)
    # white 9.5 and the neutrals are neutral; dark skin is reddish; ΔE of a value to itself is 0
    assert np.allclose(ref[18:], ref[18:].mean(axis=1, keepdims=True), rtol=0.06, atol=0.002)
    assert ref[0, 0] > ref[0, 1] > ref[0, 2]
    assert np.allclose(delta_e2000(ref, ref), 0.0, atol=1e-9)


@pytest.mark.slow
def test_detected_chart_gives_the_transform(chart_dir):
    """8-bit, noisy, perspective, upside-down chart found by colour-checker-detection: the 3x4 matrix
    is recovered to 0.03 (entries, up to the exposure factor) and mean ΔE2000 after < 1."""
    fit = calibrate_color([chart_dir / "rot180.png"])
    s = fit.samples[0]
    assert s.detector == "colour-checker-detection"
    assert np.abs(s.corners - PERSPECTIVE_ROT180).max() < 8.0  # the corner at dark skin comes first
    err = np.abs(_scale_free(fit.matrix) - _scale_free(A_TRUE))
    assert err[:, :3].max() < 0.03 and err[:, 3].max() < 0.01, err
    assert fit.delta_e_after.mean() < 1.0
    assert fit.delta_e_before.mean() > 3.0  # the synthetic camera is visibly off before


def test_corners_fallback_and_two_photos(chart_dir):
    """--corners clicked 4 px off (1 % of the chart) are refined; two photos at different exposures fit one matrix."""
    rough = FRONT + np.array([[4, -3], [-4, 4], [3, 4], [-4, -3]])
    fit = calibrate_color([chart_dir / "front.png", chart_dir / "front.png"], corners=[rough, rough])
    assert fit.samples[0].detector == "corners"
    err = np.abs(_scale_free(fit.matrix) - _scale_free(A_TRUE))
    assert err[:, :3].max() < 0.03, err
    assert fit.delta_e_after.mean() < 1.0


def test_no_chart_is_a_clear_error(chart_dir):
    with pytest.raises(InputError, match="no ColorChecker"):
        calibrate_color([chart_dir / "none.png"])
    with pytest.raises(InputError, match="not a ColorChecker"):
        calibrate_color([chart_dir / "none.png"], corners=[FRONT])


def _tiny_capture(root, image):
    """A minimal valid capture (one triangle, one frame) to --apply to."""
    (root / "images").mkdir(parents=True)
    (root / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    write_png(root / "images" / "a.png", image, bits=8)
    h, w = image.shape[:2]
    m = {"format": "polarface-capture/1", "mesh": "mesh.obj", "scene_scale": 1.0, "fl_x": 500.0, "w": w, "h": h,
         "frames": [{"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist(), "polarization": "cross"}]}
    (root / "capture.json").write_text(json.dumps(m))
    return root


def test_cli_color_apply_writes_a_copy(chart_dir, tmp_path, capsys):
    from polarface.capture.manifest import load_manifest

    cap = _tiny_capture(tmp_path / "cap", np.full((36, 64, 3), 0.5, np.float32))
    before = (cap / "capture.json").read_text()
    out = tmp_path / "calibrated" / "capture.json"
    corners = [f"{x:.0f},{y:.0f}" for x, y in FRONT]
    rc = main(["calibrate", "color", str(chart_dir / "front.png"), "--corners", *corners, "--out",
               str(tmp_path / "chart.json"), "--apply", str(cap), "--apply-out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "dark skin" in text and "mean ΔE2000" in text
    assert (cap / "capture.json").read_text() == before  # the user's capture is not modified
    # paths rewritten to the capture's files, which lie outside the copy's folder: a valid capture once allowed
    m = load_manifest(out, allow_outside_paths=True)
    rep = json.loads((tmp_path / "chart.json").read_text())
    assert np.allclose(m.color_correction, rep["color_correction"])
    assert len(rep["photos"][0]["patches"]) == 24 and rep["mean_delta_e2000_after"] < 1.0
    # --apply without a destination is refused
    assert main(["calibrate", "color", str(chart_dir / "front.png"), "--corners", *corners,
                 "--apply", str(cap)]) == 2
    assert main(["calibrate", "color", str(chart_dir / "none.png")]) == 2
    assert "no ColorChecker" in capsys.readouterr().err


def test_color_photo_without_chart_left_out_table_aligned_apply_checked_first(chart_dir, tmp_path, capsys,
                                                                              monkeypatch):
    """Of several photos, one where no chart is found is left out and reported (the others fit); the
    per-patch table lines up for the long neutral names; --apply without a destination is refused
    before any chart is looked for."""
    import polarface.calibrate.color_chart as color_chart

    fit = calibrate_color([chart_dir / "front.png", chart_dir / "none.png"], corners=[FRONT, FRONT])
    assert len(fit.samples) == 1 and fit.delta_e_after.mean() < 1.0
    assert [p for p, _ in fit.skipped] == [str(chart_dir / "none.png")] and "not a ColorChecker" in fit.skipped[0][1]
    assert fit.to_json()["skipped"][0]["image"] == str(chart_dir / "none.png")
    corners = [f"{x:.0f},{y:.0f}" for x, y in FRONT]
    assert main(["calibrate", "color", str(chart_dir / "front.png"), "--corners", *corners]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if "ΔE2000" in ln and "->" in ln]
    assert len(rows) == 24 and len({ln.index("ΔE2000") for ln in rows}) == 1, rows
    cap = _tiny_capture(tmp_path / "cap", np.full((36, 64, 3), 0.5, np.float32))

    def no_detection(*args, **kwargs):
        raise AssertionError("the chart was looked for before --apply was checked")

    monkeypatch.setattr(color_chart, "find_chart", no_detection)
    assert main(["calibrate", "color", str(chart_dir / "front.png"), "--apply", str(cap)]) == 2
    assert "--apply-out" in capsys.readouterr().err


# --- flash attenuation -------------------------------------------------------------------------------

def _camera(w=384, h=216) -> Intrinsics:
    f = w / (2.0 * np.tan(np.deg2rad(69.0) / 2))
    d = DISTORTION
    return Intrinsics(f, f, w / 2 + 0.7, h / 2 - 0.4, w, h, "OPENCV", (d["k1"], d["k2"], d["k3"], d["p1"], d["p2"]))


def elliptical_hot_spot(w: int, h: int) -> np.ndarray:
    """Off-centre hot spot, elliptical fall-off to ~0.3 in the corners, a slight left-right tilt."""
    y, x = np.mgrid[0:h, 0:w]
    xn = (x + 0.5) / w * 2 - 1
    yn = ((y + 0.5) / h * 2 - 1) * h / w
    return (np.exp(-1.3 * (((xn - 0.15) / 1.1) ** 2 + ((yn + 0.07) / 0.8) ** 2)) * (1 - 0.06 * xn)).astype(np.float32)


POSES = [TargetPose(0.3), TargetPose(0.45, yaw=12.0), TargetPose(0.35, pitch=-10.0), TargetPose(0.6, -8.0, 5.0)]
FLASH_GL = (0.01, 0.008, 0.0)  # 1 cm right of and 8 mm above the lens


def _flat_photos(intr, m_true, poses=POSES, dust=5):
    out = []
    for i, p in enumerate(poses):
        enc = flat_target_photo(intr, m_true, distance=p.distance, yaw=p.yaw, pitch=p.pitch,
                                flash_cv=flash_position_cv(FLASH_GL), seed=i, dust=dust)
        out.append(enc)
    return out


@pytest.mark.parametrize("which", ["elliptical", "synthetic-capture"])
def test_flash_map_recovered(which):
    """8-bit noisy photos of a grey plane at 4 distances/tilts, with dust: M recovered (peak 1) to
    RMS < 1 % and max < 3 % (elliptical) / RMS < 1 %, max < 10 % in the far corners (the tiny capture's
    map, (1 - 0.45 r²)(1 + 0.07 x), whose log is not a polynomial)."""
    intr = _camera()
    if which == "elliptical":
        m_true = elliptical_hot_spot(intr.width, intr.height)
    else:
        m_true = resize_bilinear(attenuation_map()[..., None], intr.width, intr.height)[..., 0]
    photos = [sample_photo(srgb_to_linear(e), e, f"p{i}") for i, e in enumerate(_flat_photos(intr, m_true))]
    fit = fit_attenuation(photos, POSES, intr, flash_position_cv(FLASH_GL))
    m = fit.map()
    assert m.shape == (intr.height, intr.width) and np.isclose(m.max(), 1.0)
    rel = m / (m_true / m_true.max()) - 1
    rms, worst = float(np.sqrt(np.mean(rel ** 2))), float(np.abs(rel).max())
    assert rms < 0.01
    assert worst < (0.03 if which == "elliptical" else 0.10)
    assert np.all(fit.residual_rms < 0.03)  # noise + 8 bits + dust
    assert np.all(fit.repeatability < 0.01)


def test_flash_cli_and_bad_photo(tmp_path, capsys):
    from polarface.io.images import read_image

    intr = _camera(192, 108)
    f = intr.fx
    m_true = elliptical_hot_spot(192, 108)
    paths = []
    for i, enc in enumerate(_flat_photos(intr, m_true, POSES[:2], dust=0)):
        paths.append(tmp_path / f"wall{i}.png")
        write_png(paths[-1], enc, bits=8)
    out = tmp_path / "m" / "flash_attenuation.exr"
    hfov = float(np.rad2deg(2 * np.arctan(192 / (2 * f))))
    rc = main(["calibrate", "flash", *map(str, paths), "--out", str(out), "--distance", "0.3", "0.45",
               "--yaw", "0", "12", "--flash-offset", "0.01,0.008,0", "--hfov", f"{hfov:.4f}"])
    assert rc == 0
    m = read_image(out).pixels[..., 0]
    assert m.shape == (108, 192)
    rel = m / (m_true / m_true.max()) - 1  # a pinhole camera here (the photos have slight distortion)
    assert np.sqrt(np.mean(rel ** 2)) < 0.02
    rep = json.loads(out.with_suffix(".json").read_text())
    assert len(rep["photos"]) == 2 and rep["photos"][0]["residual_rms"] < 0.05  # 1 px blocks: noisier
    assert "repeatability" in capsys.readouterr().out
    black = tmp_path / "black.png"
    write_png(black, np.zeros((108, 192, 3), np.float32), bits=8)
    assert main(["calibrate", "flash", str(black), "--out", str(out), "--distance", "0.3", "--hfov", "69"]) == 2
    assert "usable" in capsys.readouterr().err


# --- a tilted target rendered from docs/calibration.md's convention, not from polarface's geometry ------------

def _hidden_map(w: int, h: int) -> np.ndarray:
    """A smooth hot spot (log M a quadratic) in x in [-1, 1] across the width, y scaled by h / w."""
    y, x = np.mgrid[0:h, 0:w]
    xn, yn = (x + 0.5) / w * 2 - 1, ((y + 0.5) / h * 2 - 1) * h / w
    return np.exp(-0.9 * (xn - 0.1) ** 2 - 1.4 * yn ** 2 + 0.08 * xn * yn)


def _tilted_wall(w: int, h: int, hfov: float, depth: float, yaw: float, pitch: float, m: np.ndarray) -> np.ndarray:
    """Linear photo of a flat Lambertian wall lit by a flash at the lens: the wall's point on the optical
    axis at `depth`; yaw turns it about the camera's vertical axis with its RIGHT side farther for
    yaw > 0, pitch about the horizontal axis with its TOP farther for pitch > 0 (one of the two non-zero).
    Pinhole camera (x right, y down, z forward), pixel centres at +0.5; value = M · cos(incidence) / d²."""
    f = w / (2 * np.tan(np.deg2rad(hfov) / 2))
    v, u = np.mgrid[0:h, 0:w] + 0.5
    ray = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones((h, w))], -1)
    a, b = np.deg2rad(yaw), np.deg2rad(pitch)
    # the wall spanned by its rightward and upward directions through (0, 0, depth)
    right = np.array([np.cos(a), 0.0, np.sin(a)])  # to the right, deeper for a > 0
    up = np.array([0.0, -np.cos(b), np.sin(b)])  # up (-y), deeper for b > 0
    normal = np.cross(up, right)
    normal /= np.linalg.norm(normal) * np.sign(normal[2])
    t = depth * normal[2] / (ray @ normal)  # ray * t on the wall: (ray * t - (0, 0, depth)) . normal = 0
    hit = ray * t[..., None]
    dist = np.linalg.norm(hit, axis=-1)
    cos = (hit @ normal) / dist  # the flash at the lens: incidence along the hit direction
    return m * cos / dist ** 2


@pytest.mark.parametrize("yaw,pitch", [(10.0, 0.0), (0.0, 10.0)])
def test_flash_tilt_follows_the_documented_sign(tmp_path, yaw, pitch):
    """One photo of a wall turned 10 degrees (right side / top farther, as the help says), rendered
    here from the documented convention: `calibrate flash --yaw/--pitch` recovers the hidden map to
    ~1 % RMS (with the sign flipped it was 30 % off)."""
    from polarface.io.images import read_image, write_exr

    w, h, hfov, depth = 192, 128, 70.0, 0.4
    m_true = _hidden_map(w, h)
    lin = _tilted_wall(w, h, hfov, depth, yaw, pitch, m_true)
    lin = (lin / lin.max() * 0.7).astype(np.float32)
    photo, out = tmp_path / "wall.exr", tmp_path / "m.exr"
    write_exr(photo, np.repeat(lin[..., None], 3, axis=-1))
    tilt = ["--yaw", str(yaw)] if yaw else ["--pitch", str(pitch)]
    normal_distance = depth * np.cos(np.deg2rad(yaw or pitch))  # --distance is along the wall's normal
    assert main(["calibrate", "flash", str(photo), "--out", str(out), "--distance", f"{normal_distance:.6f}",
                 *tilt, "--hfov", str(hfov)]) == 0
    m = read_image(out).pixels[..., 0]
    rel = m / (m_true / m_true.max()) - 1
    assert np.sqrt(np.mean(rel ** 2)) < 0.01


def test_flash_one_photo_capture_without_scene_scale_and_bad_flags(tmp_path, capsys):
    """--capture takes a capture `inspect` accepts that has a mesh but no scene_scale; one photo gives a
    valid JSON report (repeatability null, printed n/a); --out not .exr, --hfov outside (0, 180) and a
    distance <= 0 are one line naming the flag."""
    from polarface.io.images import write_exr

    w, h = 192, 128
    cap = _tiny_capture(tmp_path / "cap", np.full((h, w, 3), 0.5, np.float32))
    m = json.loads((cap / "capture.json").read_text())
    del m["scene_scale"]  # derived from mesh.obj, as inspect does
    (cap / "capture.json").write_text(json.dumps(m))
    hfov = float(np.rad2deg(2 * np.arctan(w / (2 * 500.0))))  # the capture's fl_x
    lin = _tilted_wall(w, h, hfov, 0.4, 0.0, 0.0, _hidden_map(w, h))
    photo, out = tmp_path / "wall.exr", tmp_path / "m.exr"
    write_exr(photo, np.repeat((lin / lin.max() * 0.7).astype(np.float32)[..., None], 3, axis=-1))
    assert main(["calibrate", "flash", str(photo), "--out", str(out), "--distance", "0.4", "--capture", str(cap)]) == 0
    assert "repeatability n/a" in capsys.readouterr().out

    def no_nan(token):
        raise AssertionError(f"{token} in the JSON report")

    rep = json.loads(out.with_suffix(".json").read_text(), parse_constant=no_nan)
    assert rep["photos"][0]["repeatability_rms"] is None and rep["photos"][0]["residual_rms"] < 0.01
    for flags, named in [(["--out", str(tmp_path / "m.png"), "--distance", "0.4", "--hfov", "60"], "--out"),
                         (["--out", str(out), "--distance", "0.4", "--hfov", "200"], "--hfov"),
                         (["--out", str(out), "--distance", "-0.4", "--hfov", "60"], "--distance")]:
        assert main(["calibrate", "flash", str(photo), *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert named in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "m.png").exists()
