"""A command whose optional dependency is missing ends in one line naming the package and the extra that
installs it (README's install section), exit code 2, before it reads or writes anything: the module is made
unimportable (sys.modules[name] = None, what Python does for a module that is not there)."""

from __future__ import annotations

import sys

import pytest

from polarface.cli import main


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _square_mesh(path):
    """Two triangles, no UVs."""
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    return path


def _colmap_model(folder):
    folder.mkdir()
    for name in ("cameras", "images", "points3D"):
        (folder / f"{name}.bin").write_bytes(b"")
    return folder


def _photo(path):
    """A small PNG written by Pillow (no chart in it: the command needs colour-science before it looks)."""
    from PIL import Image

    Image.new("RGB", (96, 64), (128, 110, 90)).save(path)
    return path


CASES = {  # command line (tmp_path-relative paths filled in), module hidden, package and extra named
    "export usd": (lambda t: ["export", str(t / "run"), "--format", "usd", "--out", str(t / "out" / "head.usda")],
                   "pxr", "usd-core", "polarface[export]"),
    "uv": (lambda t: ["uv", str(_square_mesh(t / "square.obj")), "--out", str(t / "uv.obj")],
           "xatlas", "xatlas", "polarface[capture]"),
    "import colmap": (lambda t: ["import", "colmap", str(_colmap_model(t / "sparse")), "--images", str(t),
                                 "--mesh", str(_square_mesh(t / "square.obj")), "--out", str(t / "capture")],
                      "pycolmap", "pycolmap", "polarface[colmap]"),
    "calibrate color": (lambda t: ["calibrate", "color", str(_photo(t / "chart.png")), "--out", str(t / "cc.json")],
                        "colour", "colour-science", "polarface[calibrate]"),
    "batch": (lambda t: ["batch", str(t / "captures" / "*"), "--out", str(t / "runs")], "ray", "ray",
              "polarface[batch]"),
}


@pytest.mark.parametrize("case", CASES)
def test_a_missing_optional_dependency_is_one_line_naming_the_extra(case, tmp_path, monkeypatch, capsys):
    argv, module, package, extra = CASES[case]
    argv = argv(tmp_path)
    monkeypatch.setitem(sys.modules, module, None)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == 2
    line = _one_line(capsys)
    assert package in line and f"pip install '{extra}'" in line, line
    assert "unexpected" not in line and "bug" not in line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written

