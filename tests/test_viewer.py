"""`polarface view`: the three.js viewer with the project's BRDF in a shader, driven by headless Chromium
(Debian's `chromium`, software WebGL) to a fixed camera and light and compared with `polarface render`
of the same camera and light. Skips only where no Chromium is installed (CI installs it in .ci/run)."""

from __future__ import annotations

import hashlib
import json
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from polarface.capture.cameras import look_at_c2w_opengl
from polarface.cli import main
from polarface.eval.metrics import psnr
from polarface.io.images import read_image
from polarface.rundir import read_run_dir
from polarface.viewer.command import view_url
from polarface.viewer.data import ViewerData
from polarface.viewer.headless import find_chromium, screenshot
from polarface.viewer.server import STATIC, ViewerServer

W, H, FOV = 320, 240, 30.0
needs_chromium = pytest.mark.skipif(find_chromium() is None, reason="no chromium on PATH (CI installs Debian's chromium)")


def _pose(run):
    """A camera 38 cm from the head, 25° to its left and 8° up (capture units: metres)."""
    mesh = ViewerData.from_run(run).scene["mesh"]
    s = run.material.scene_scale
    centre = (np.array(mesh["bbox_min"]) + np.array(mesh["bbox_max"])) / 2.0 / s
    y, p = np.deg2rad(-25.0), np.deg2rad(8.0)
    eye = centre + 0.38 * np.array([np.cos(p) * np.sin(y), np.sin(p), np.cos(p) * np.cos(y)])
    return eye, centre


def _request(path: Path, eye, target, *, exposure: float, polarization: str, light=None) -> Path:
    f = H / (2.0 * np.tan(np.deg2rad(FOV) / 2.0))
    frame = {"file_path": "view.png", "transform_matrix": look_at_c2w_opengl(eye, target).tolist(),
             "polarization": polarization, "exposure": exposure}
    if light is not None:
        frame["light_position"] = list(map(float, light))
    path.write_text(json.dumps({"format": "polarface-capture/1", "camera_model": "PINHOLE", "fl_x": f, "fl_y": f,
                                "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": [frame]}))
    return path


def _compare(run_dir: Path, tmp: Path, *, exposure=2.0, polarization="parallel", light=None, **toggles):
    run = read_run_dir(run_dir)
    eye, target = _pose(run)
    tmp.mkdir(parents=True, exist_ok=True)
    req = _request(tmp / "request.json", eye, target, exposure=exposure, polarization=polarization, light=light)
    assert main(["render", str(run_dir), "--cameras", str(req), "--out", str(tmp / "render"), "--quiet"]) == 0
    ref = read_image(tmp / "render" / "view.png").pixels[..., :3]
    mask = read_image(tmp / "render" / "view_mask.png").pixels[..., 0] > 0.5
    with ViewerServer(ViewerData.from_run(run)) as server:
        url = view_url(server.url, w=W, h=H, ui=0, eye=list(eye), target=list(target), fov=FOV, exposure=exposure,
                       polarization=polarization, light=list(light) if light is not None else "camera", **toggles)
        state = screenshot(url, tmp / "viewer.png", W, H)
    assert state["ready"] and state["webgl2"], state
    assert not [c for c in state["console"] if c.startswith(("error", "exception"))], state["console"]
    shot = read_image(tmp / "viewer.png").pixels[..., :3]
    assert shot.shape == ref.shape
    # Silhouette pixels differ by coverage (a raster against a ray per pixel centre): 2 px eroded.
    inner = ndimage.binary_erosion(mask, iterations=2)
    seen = shot.max(-1) > 1.5 / 255
    return shot, ref, mask, inner, seen


@needs_chromium
@pytest.mark.slow
def test_viewer_matches_polarface_render_colocated(synthetic_tiny_capture, tmp_path):
    shot, ref, mask, inner, seen = _compare(synthetic_tiny_capture / "ground_truth", tmp_path)
    # The head covers the same pixels (outline within the 2-px band).
    assert (seen & ~ndimage.binary_dilation(mask, iterations=2)).sum() == 0
    assert (~seen & inner).sum() < 0.002 * inner.sum()
    value = psnr(shot, ref, inner)
    print(f"viewer vs render, co-located flash: masked PSNR {value:.2f} dB over {inner.sum()} px")
    assert value > 38.0
    assert np.abs(shot[inner] - ref[inner]).mean() < 2.0 / 255


@needs_chromium
@pytest.mark.slow
def test_viewer_uses_the_fitted_diffuse_falloff(synthetic_tiny_capture, tmp_path):
    """A run whose material.json has β = 1 (`--fit-diffuse-falloff`, a Lambertian diffuse): the viewer's
    cross-polarized image still matches `polarface render`, which differs from the β = 0 one."""
    import shutil

    run_dir = tmp_path / "beta1"
    shutil.copytree(synthetic_tiny_capture / "ground_truth", run_dir)
    m = json.loads((run_dir / "material.json").read_text())
    m["diffuse_lambert_blend"] = 1.0
    (run_dir / "material.json").write_text(json.dumps(m))
    shot, ref, _, inner, _ = _compare(run_dir, tmp_path / "cmp", polarization="cross")
    value = psnr(shot, ref, inner)
    print(f"viewer vs render, beta = 1, cross-polarized: masked PSNR {value:.2f} dB")
    assert value > 38.0
    _, ref0, _, _, _ = _compare(synthetic_tiny_capture / "ground_truth", tmp_path / "cmp0", polarization="cross")
    assert psnr(ref0, ref, inner) < 35.0  # β is not a no-op: the two renders differ well beyond the tolerance


@needs_chromium
@pytest.mark.slow
def test_viewer_terms_cross_polarized_and_moved_light(synthetic_tiny_capture, tmp_path):
    run_dir = synthetic_tiny_capture / "ground_truth"
    shot, ref, _, inner, _ = _compare(run_dir, tmp_path / "cross", polarization="cross")
    value = psnr(shot, ref, inner)
    print(f"viewer vs render, cross-polarized: masked PSNR {value:.2f} dB")
    assert value > 38.0
    # A light up and to the right: the viewer draws no cast shadows, `polarface render` traces them
    # (shadowed pixels are exactly 0 there), so the comparison is over the pixels the render lights,
    # 1 px away from a shadow's edge; the shadow itself is checked to be where the viewer is lit.
    _, target = _pose(read_run_dir(run_dir))
    light = target + np.array([0.25, 0.15, 0.3])
    shot, ref, _, inner, _ = _compare(run_dir, tmp_path / "moved", light=light, exposure=1.5)
    lit = ndimage.binary_erosion(ref.max(-1) > 0, iterations=1) & inner
    shadow = inner & (ref.max(-1) == 0) & (shot.max(-1) > 10 / 255)  # cast shadow: dark only in the render
    value = psnr(shot, ref, lit)
    print(f"viewer vs render, moved light: masked PSNR {value:.2f} dB over the {lit.sum()} lit px "
          f"({shadow.sum()} px in cast shadow)")
    assert value > 38.0
    assert shadow.sum() > 200
    # The specular switch only removes light (f_s >= 0; but for a few depth-edge pixels inside the
    # mask), and visibly so on the oily nose and forehead.
    off, full, _, inner, _ = _compare(run_dir, tmp_path / "nospec", specular=0)
    drop = (full - off)[inner].mean(-1)
    print(f"specular off: mean drop {255 * drop.mean():.2f}/255, 99th percentile {255 * np.percentile(drop, 99):.1f}/255")
    assert np.percentile(drop, 0.5) > -2.5 / 255 and np.percentile(drop, 99) > 4 / 255 and drop.max() > 15 / 255


def test_viewer_serves_shipped_files_only_on_loopback(synthetic_tiny_capture):
    with ViewerServer(ViewerData.from_run(read_run_dir(synthetic_tiny_capture / "ground_truth"))) as server:
        assert server.url.startswith("http://127.0.0.1:")
        page = urllib.request.urlopen(server.url).read().decode()
        assert "importmap" in page and "http" not in page.replace("http-equiv", "")  # no network at all
        scene = json.loads(urllib.request.urlopen(server.url + "data/scene.json").read())
        n = scene["mesh"]["corners"] * scene["mesh"]["floats_per_corner"] * 4
        assert len(urllib.request.urlopen(server.url + "data/mesh.bin").read()) == n
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(server.url + "../pyproject.toml")
        js = urllib.request.urlopen(server.url + "viewer.js").read().decode()
        assert "https://" not in js and "http://" not in js
    sums = (STATIC / "vendor" / "three" / "SHA256SUMS").read_text().split("\n")
    for line in filter(None, sums):
        digest, name = line.split()
        assert hashlib.sha256((STATIC / "vendor" / "three" / name).read_bytes()).hexdigest() == digest


def test_viewer_texture_levels_are_the_renderers_pyramid():
    from polarface.viewer.data import texture_bytes

    img = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    data, sizes = texture_bytes(img)
    assert sizes == [[8, 8], [4, 4], [2, 2], [1, 1]]
    level0 = np.frombuffer(data[: 8 * 8 * 8], "<f2").reshape(8, 8, 4).astype(np.float32)
    np.testing.assert_allclose(level0[::-1, :, :3], img, atol=1e-3)  # rows flipped: row 0 is v = 0
    level1 = np.frombuffer(data[8 * 8 * 8: 8 * 8 * 8 + 4 * 4 * 8], "<f2").reshape(4, 4, 4).astype(np.float32)
    box = img.reshape(4, 2, 4, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(level1[::-1, :, :3], box, atol=1e-3)
