"""benchmarks/scenes.py: the real-head capture (Lee Perry-Smith scan) is a valid capture whose ground
truth reproduces its own frames up to the noise and 8-bit quantization it was given.

Data: "Infinite, 3D Head Scan by Lee Perry-Smith, Infinite-Realities, CC BY 3.0" — read from
shared/data/lee-perry-smith-head only when present; nothing of it is copied into the repository.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.scenes import (  # noqa: E402
    HEAD_CREDIT,
    HeadPreset,
    head_available,
    load_head_mesh,
    phone_flash_attenuation,
    scene_parameters,
    write_head_capture,
)
from polarface.geometry.capture_geometry import load_capture  # noqa: E402
from polarface.io.images import read_image  # noqa: E402
from polarface.jobs.evaluate import evaluate_run  # noqa: E402

needs_head = pytest.mark.skipif(not head_available(), reason="Lee Perry-Smith head scan not present")


def test_attenuation_map_is_not_trivial():
    m = phone_flash_attenuation()
    assert m.shape == (36, 64) and np.isfinite(m).all()
    assert m.max() / m.min() > 2.5  # strong fall-off to the corners
    y, x = np.unravel_index(np.argmax(m), m.shape)
    assert x > 32 and y < 18  # hot spot off-centre (right of and above the image centre)


def test_scene_parameters():
    assert scene_parameters("synthetic-noisy")["bits"] == 8
    with pytest.raises(ValueError):
        scene_parameters("nope")


@needs_head
def test_head_mesh_is_centred_like_the_synthetic_head():
    p = load_head_mesh().positions
    nose = p[np.argmax(p[:, 2])]
    assert abs(nose[0]) < 0.01 and 0.09 < nose[2] < 0.15  # the face looks down +z, 9-15 cm in front


@needs_head
@pytest.mark.slow
def test_head_capture(tmp_path):
    preset = HeadPreset("test", photos=2, videos=2, photo_size=(320, 180), video_size=(160, 90), val_views=1,
                        novel_light_views=1)
    cap = write_head_capture(tmp_path / "head", preset, progress=False)
    c = load_capture(cap)
    assert len(c.frames) == 2 * (2 + 2 + 1 + 1)
    assert {f.polarization for f in c.frames} == {"cross", "parallel"}
    exposures = [f.exposure for f in c.frames]
    assert len(set(np.round(exposures, 6))) > 4  # per-frame auto exposure
    assert np.linalg.norm(c.manifest.light.offset) > 0  # the flash sits beside the lens
    img = read_image(cap / c.frames[0].name)
    assert img.bit_depth == 8
    assert HEAD_CREDIT in (cap / "ground_truth" / "CREDIT.txt").read_text()
    assert read_image(cap / "ground_truth" / "textures" / "diffuse_albedo.exr").pixels.shape == (1024, 1024, 3)
    rep = evaluate_run(cap / "ground_truth", cap, out_dir=tmp_path / "eval", progress=False)
    for group in ("cross", "parallel", "co-located", "novel"):
        assert rep.means.get(group).psnr > 30.0, (group, rep.means.get(group))  # noise + 8 bits, not a model error
    m = json.loads((cap / "capture.json").read_text())
    assert m["light"]["attenuation_map"] == "flash_attenuation.exr"
