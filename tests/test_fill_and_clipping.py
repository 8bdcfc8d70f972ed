"""What no pixel saw (issue 10): clipped pixels are not used, and texels with too little evidence are
filled from their own UV chart by pull-push (`polarface.textures.fill`), marked in coverage.png."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from polarface.geometry.capture_geometry import load_capture
from polarface.geometry.capture_records import build_capture_records, frame_records
from polarface.geometry.raycast import EmbreeCaster
from polarface.geometry.records import CastOptions
from polarface.io.images import read_image, write_png
from polarface.textures.fill import chart_labels, fill_unseen


def _two_charts(r=128):
    """Two charts (rows 5-60 and 70-125 of 128, scaled to r) holding a smooth ramp, the second +4."""
    a, b, c, d, e = (r * k // 128 for k in (5, 60, 70, 125, 120))
    charts = np.zeros((r, r), bool)
    charts[a:b, a:e] = True
    charts[c:d, a:e] = True
    y, x = np.mgrid[0:r, 0:r] / r
    truth = np.stack([x, y, 0.5 * x + 0.25 * y], axis=-1).astype(np.float32)
    truth[c:d] += 4.0  # the other chart holds very different values: nothing may leak across
    return charts, truth


def test_fill_recovers_a_smooth_map_inside_its_chart_and_never_across_charts():
    charts, truth = _two_charts()
    seen = charts.copy()
    seen[20:40, 40:70] = False  # a hole inside chart 1
    seen[70:80, 5:120] = False  # a band at the edge of chart 2 (extrapolated, not interpolated)
    n, labels = chart_labels(charts)
    assert n == 2
    start = np.where(seen[..., None], truth, 0.0).astype(np.float32)  # unseen texels hold 0 (an init)
    out, changed = fill_unseen(start, seen.astype(np.float32), labels, n)
    assert np.array_equal(changed, charts & ~seen)
    assert np.array_equal(out[seen], truth[seen])  # seen texels untouched
    err_hole = np.abs(out - truth)[20:40, 40:70].max()
    err_band = np.abs(out - truth)[70:80, 5:120].max()
    # the ramp varies by 1.0 across the map and ~0.25 across the hole; pull-push interpolates to a
    # few % of that inside a hole, worse on a one-sided edge band, and never pulls in chart 1 (4 away)
    assert err_hole < 0.03, err_hole
    assert err_band < 0.15, err_band
    assert not changed[~charts].any() and np.array_equal(out[~charts], start[~charts])


def test_fill_blends_partly_seen_texels_by_their_trust():
    charts, truth = _two_charts(64)
    n, labels = chart_labels(charts)
    img = truth.copy()
    img[15, 20] += 1.0  # a texel seen a little, with a wrong value
    trust = charts.astype(np.float32)
    trust[15, 20] = 0.0
    unseen, _ = fill_unseen(img, trust, labels, n)
    trust[15, 20] = 0.25
    out, changed = fill_unseen(img, trust, labels, n)
    assert changed.sum() == 1 and changed[15, 20]
    # between its own value and the fill from its neighbours, nearer the fill (trust 0.25: a quarter
    # of its own value, plus its own small share in the coarse average)
    share = (out[15, 20] - unseen[15, 20]) / (img[15, 20] - unseen[15, 20])
    assert np.all((share > 0.25 - 1e-6) & (share < 0.35)), share
    assert np.abs(unseen[15, 20] - truth[15, 20]).max() < 0.02


def test_fill_leaves_a_chart_without_any_seen_texel_alone():
    charts, truth = _two_charts(64)
    n, labels = chart_labels(charts)
    seen = charts.copy()
    seen[32:] = False  # chart 2 (rows 35-62) entirely unseen
    out, changed = fill_unseen(truth, seen.astype(np.float32), labels, n)
    assert not changed[32:].any() and np.array_equal(out[32:], truth[32:])
    assert changed.sum() == 0  # chart 1 was seen everywhere


def test_clipped_pixels_are_dropped_from_the_records_and_counted(synthetic_tiny_capture, tmp_path):
    cap_dir = tmp_path / "capture"
    shutil.copytree(synthetic_tiny_capture, cap_dir, ignore=shutil.ignore_patterns("ground_truth"))
    cap = load_capture(cap_dir)
    caster = EmbreeCaster(cap.mesh.positions, cap.mesh.faces)
    i = next(f.index for f in cap.frames if f.polarization == "parallel")
    frame = cap.frames[i]
    before = frame_records(cap, caster, i, CastOptions())
    w = frame.camera.intrinsics.width
    # saturate a block of pixels the mesh covers (16-bit PNG: the top code in one channel)
    pix = before["pixel"]
    ys, xs = pix // w, pix % w
    cy, cx = int(np.median(ys)), int(np.median(xs))
    img = read_image(frame.file_path)
    px = img.pixels.copy()
    block = (slice(cy - 4, cy + 4), slice(cx - 4, cx + 4))
    px[block[0], block[1], 0] = 1.0
    write_png(frame.file_path, px, bits=16)
    cap = load_capture(cap_dir)
    counts_drop, counts_keep = {}, {}
    dropped = frame_records(cap, caster, i, CastOptions(), counts=counts_drop)
    kept = frame_records(cap, caster, i, CastOptions(drop_clipped=False), counts=counts_keep)
    assert counts_drop["clipped"] == counts_keep["clipped"] >= 64
    in_block = lambda r: ((r["pixel"] // w >= cy - 4) & (r["pixel"] // w < cy + 4)  # noqa: E731
                          & (r["pixel"] % w >= cx - 4) & (r["pixel"] % w < cx + 4))
    assert in_block(kept).sum() == 64 and not in_block(dropped).any()
    assert len(kept) - len(dropped) == 64
    # through the capture's record builder, with the cache: the count survives a cached re-read
    clipped, again = {}, {}
    build_capture_records(cap, [i], CastOptions(), cache_dir=tmp_path / "cache", progress=False, clipped=clipped)
    recs = build_capture_records(cap, [i], CastOptions(), cache_dir=tmp_path / "cache", progress=False, clipped=again)
    assert clipped == again == {i: counts_drop["clipped"]} and len(recs) == len(dropped)


def _short_capture(capture, tmp_path, per_polarization: int):
    """A copy of CAPTURE (no ground truth) whose first `per_polarization` training frames of each
    polarization stay training frames; the others become held-out."""
    import json

    cap_dir = tmp_path / "capture"
    shutil.copytree(capture, cap_dir, ignore=shutil.ignore_patterns("ground_truth"))
    m = json.loads((cap_dir / "capture.json").read_text())
    kept = {"cross": 0, "parallel": 0}
    for f in m["frames"]:
        if f.get("split", "train") == "train":
            kept[f["polarization"]] += 1
            if kept[f["polarization"]] > per_polarization:
                f["split"] = "val"
    (cap_dir / "capture.json").write_text(json.dumps(m))
    return cap_dir


@pytest.mark.slow
def test_reconstruct_reports_clipped_pixels_and_marks_filled_texels(synthetic_tiny_capture, tmp_path):
    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct
    from polarface.rundir import FILLED_CODE

    cap_dir = _short_capture(synthetic_tiny_capture, tmp_path, 3)  # some texels no level sees, to be filled
    cap = load_capture(cap_dir)
    frame = next(f for f in cap.frames if f.polarization == "cross" and f.split == "train")
    img = read_image(frame.file_path)
    px = img.pixels.copy()
    px[40:60, 80:110] = 1.0
    write_png(frame.file_path, px, bits=16)
    cfg = make_config("smoke", resolution=64, max_iterations=20, min_iterations=20)
    m = reconstruct(cap_dir, tmp_path / "run", cfg, progress=False, report=False)
    assert m.steps[0].clipped_pixels >= 20 * 30
    code = np.rint(read_image(tmp_path / "run" / "textures" / "coverage.png").pixels[..., 0] * 255)
    assert set(np.unique(code)) <= {0, FILLED_CODE, 255} and (code == FILLED_CODE).any()
    evidence = read_image(tmp_path / "run" / "textures" / "evidence.exr").pixels[..., 0]
    assert (evidence[code == 255] >= cfg.coverage_min_evidence).all()
    assert (evidence[code == FILLED_CODE] < cfg.coverage_min_evidence).all()


@pytest.mark.slow
def test_a_very_short_capture_says_its_maps_are_mostly_filled(synthetic_tiny_capture, tmp_path):
    """Two training frames per polarization: most texels are seen too little; metrics.json, the log and
    the report say so, and coverage.png marks the filled texels."""

    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct
    from polarface.report.page import write_report

    cap_dir = _short_capture(synthetic_tiny_capture, tmp_path, 2)
    cfg = make_config("smoke", resolution=128, max_iterations=10, min_iterations=10)
    metrics = reconstruct(cap_dir, tmp_path / "run", cfg, progress=False, report=False)
    assert metrics.evidence.filled_texels > 0
    views = [p.views for p in metrics.steps]
    assert all(v.median_views <= 2 for v in views), views  # two frames a step
    assert any("median texel from only" in w for w in metrics.warnings)
    assert "median texel from only" in (tmp_path / "run" / "reconstruct.log").read_text()
    page = write_report(tmp_path / "run", cap_dir).read_text()
    assert "warning: the diffuse step saw" in page and "filled from around them" in page


@pytest.mark.slow
def test_a_full_capture_counts_its_views_and_does_not_warn(smoke_run):
    import json

    m = json.loads((smoke_run / "metrics.json").read_text())
    assert "warnings" not in m
    for p in m["phases"]:
        assert p["views"]["median_views"] >= 3, p["views"]  # 30+ training frames a step
        assert p["views"]["median_views"] <= p["frames"]
