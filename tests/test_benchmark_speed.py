"""benchmarks/speed.py on a one-point grid: it fits in its own process and writes JSON, markdown and
(with matplotlib) plots, with per-phase and per-level figures that add up."""

from __future__ import annotations

import json

import pytest

from benchmarks.speed import Point, grid, run  # noqa: E402


def test_grids():
    quick = grid(quick=True, paper=False)
    assert quick[0].axis == "base" and {p.axis for p in quick} == {"base", "texture", "frames", "frame size"}
    full = grid(quick=False, paper=True)
    assert {p.texture for p in full} == {256, 512, 1024, 2048, 4096} and full[-1].axis == "paper"
    assert all(p.photos + p.videos == p.frames for p in full if p.axis != "paper")


@pytest.mark.slow
def test_one_point(tmp_path):
    res = run(True, False, "cpu", 2, tmp_path, points=[Point("base", 64, 3, (192, 108))], progress=False)
    (r,) = res["points"]
    assert [ph["phase"] for ph in r["phases"]] == ["diffuse", "specular"]
    assert r["levels_fitted"] == [8, 16, 32, 64] and len(r["levels"]) == 8
    assert all(lv["iterations"] == 2 and lv["records_kept"] > 0 for lv in r["levels"])
    assert 0 < r["ray_cast_fraction"] < 1 and 0 < r["fit_fraction"] < 1
    assert abs(r["ray_cast_seconds"] + r["fit_seconds"] + r["other_seconds"] - r["total_seconds"]) < 1e-6
    assert r["peak_rss_mb"] > 100 and r["cuda_peak_mb"] is None
    saved = json.loads((tmp_path / "speed-quick.json").read_text())
    assert saved["points"][0]["records_total"] == r["records_total"] > 0
    md = (tmp_path / "speed-quick.md").read_text()
    assert "| base | 64 |" in md and "records kept" in md


def test_compare_refuses_an_unknown_variant(capsys):
    """`--compare --variants` names whole-run variants of benchmarks.speed_compare.RUN_VARIANTS only."""
    from benchmarks.speed import main

    with pytest.raises(SystemExit) as e:
        main(["--compare", "--variants", "fast,turbo"])
    assert e.value.code == 2
    assert "--variants" in capsys.readouterr().err
