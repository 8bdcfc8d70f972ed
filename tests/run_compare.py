"""Test helper: two run directories hold the same result, bit for bit (maps, material, evidence, coverage, views, uncertainty)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polarface.rundir import read_run_dir


def assert_same_textures(a: Path, b: Path) -> None:
    ra, rb = read_run_dir(a), read_run_dir(b)
    for k in ra.textures:
        np.testing.assert_array_equal(ra.textures[k], rb.textures[k], err_msg=k)
    assert ra.material == rb.material
    for name in ("evidence.exr", "coverage.png", "views.exr", "uncertainty.exr"):
        fa, fb = a / "textures" / name, b / "textures" / name
        assert fa.is_file() == fb.is_file(), name
        if fa.is_file():
            assert fa.read_bytes() == fb.read_bytes(), name
