"""`RUN_DIR/report.html`: one self-contained page about a run (every picture inlined as base64 PNG,
no script, no link outside the page): the capture, loss curves per step and level, the maps, the
held-out comparisons with their error maps and metrics, time and memory, and the data's credit."""

from __future__ import annotations

import base64
import html
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

from polarface.capture.frame_images import load_frame_image
from polarface.errors import InputError
from polarface.geometry.capture_geometry import load_capture
from polarface.io.atomic import write_text_atomic
from polarface.io.colour import linear_to_srgb
from polarface.io.eval_scores import EvalReport
from polarface.io.images import read_image
from polarface.io.run_metrics import RunMetrics
from polarface.io.run_paths import run_output
from polarface.report import figures
from polarface.rundir import read_run_dir

CSS = """body{font:14px/1.45 system-ui,sans-serif;margin:24px auto;max-width:1180px;color:#222;padding:0 16px}
h1{font-size:22px}h2{font-size:17px;border-bottom:1px solid #ddd;padding-bottom:3px;margin-top:28px}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ddd;padding:3px 8px;text-align:right}
th{background:#f4f4f4}td:first-child,th:first-child{text-align:left}.grid{display:flex;flex-wrap:wrap;gap:12px}
figure{margin:0}figcaption{font-size:12px;color:#555;max-width:520px}img{max-width:100%;image-rendering:auto}
.note{color:#666;font-size:13px}.credit{background:#f7f3ea;padding:8px 12px;border-left:3px solid #c9a86a}"""


def _img(png: bytes, caption: str = "", width: int | None = None) -> str:
    w = f' width="{width}"' if width else ""
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return f'<figure><img alt="{html.escape(caption)}"{w} src="data:image/png;base64,{base64.b64encode(png).decode()}">{cap}</figure>'


def _table(header: list[str], rows: list[list]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return html.escape("n/a" if v is None else str(v))

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(path, f"is not valid JSON ({e.msg}, line {e.lineno})") from None


def find_credit(*folders: Path | None) -> str | None:
    """The text of the first CREDIT.txt in the given folders or their ground_truth/ (data licences)."""
    for d in folders:
        if d is None:
            continue
        for f in (Path(d) / "CREDIT.txt", Path(d) / "ground_truth" / "CREDIT.txt"):
            if f.is_file():
                return f.read_text().strip()
    return None


def _capture_section(capture_path: Path) -> str:
    cap = load_capture(capture_path)
    m = cap.manifest
    groups = Counter((f.polarization, f.kind, f.split) for f in m.frames)
    rows = [[p, k, s, n] for (p, k, s), n in sorted(groups.items())]
    out = [(f"<p>{html.escape(str(m.path))}: {len(m.frames)} frames, mesh {cap.mesh.n_faces} triangles, "
            f"colour {m.color_space}, camera model {m.camera_model}.</p>"),
           _table(["polarization", "kind", "split", "frames"], rows)]
    thumbs = []
    for (pol, kind) in sorted({(f.polarization, f.kind) for f in m.frames}):
        sel = [f for f in m.frames if f.polarization == pol and f.kind == kind and f.split == "train"]
        for f in sel[:: max(1, len(sel) // 2)][:2]:
            img = linear_to_srgb(np.clip(load_frame_image(m, f), 0, 1))
            thumbs.append(_img(figures.image_png(img, 220), f"{pol} {kind}: {f.name}"))
    out.append('<div class="grid">' + "".join(thumbs) + "</div>")
    counts, _ = figures.view_counts(cap)
    n_train = sum(1 for f in m.frames if f.split == "train")
    out.append('<div class="grid">' + _img(figures.view_count_figure(counts, n_train),
               "per texel: training frames whose camera sees it (vertex visibility, shadow ray to the camera)") + "</div>")
    return "\n".join(out)


def _eval_section(run_dir: Path, report: EvalReport | None) -> str:
    if report is None:
        return ('<p class="note">No held-out evaluation in this run directory yet: run '
                "<code>polarface evaluate RUN_DIR CAPTURE</code> or <code>polarface report RUN_DIR --capture CAPTURE</code>.</p>")
    rows = [[k, v.frames, v.psnr, v.ssim, v.flip, v.lpips] for k, v in report.means.groups() if v.frames]
    out = [_table(["frames", "count", "PSNR dB", "SSIM", "FLIP", "LPIPS"], rows),
           f'<p class="note">{html.escape(report.convention)}'
           + (f"; LPIPS: {html.escape(report.lpips_reason)}" if report.lpips_reason else "") + "</p>"]
    frows = [[f.name, f.polarization, f.kind, f.light, f.psnr, f.ssim, f.flip] for f in report.frames]
    out.append(_table(["frame", "polarization", "kind", "light", "PSNR dB", "SSIM", "FLIP"], frows))
    figs = []
    for f in report.frames:
        p = run_dir / "eval" / f"{Path(f.name).stem}_compare.png"
        if p.is_file():
            figs.append(_img(figures.image_png(read_image(p).pixels, 1100),
                             f"{f.name}: capture | render | error (mean |Δ| over channels, 0 to 0.1 display units)"))
    out.append("".join(figs))
    return "\n".join(out)


def _time_section(metrics: RunMetrics | None) -> str:
    if metrics is None:
        return '<p class="note">No metrics.json (the run has not finished).</p>'
    rows = []
    for p in metrics.steps:
        rows.append([f"step {p.name}", p.frames, p.records, p.record_bytes / 2**20, p.ray_cast_seconds, p.seconds,
                     None, None])
        for lv in p.levels:
            rows.append([f"  level {lv.resolution}²", lv.frames, lv.records, None, None, lv.seconds, lv.iterations,
                         lv.peak_rss_mb])
    out = [_table(["", "frames", "records", "record MB", "ray cast s", "seconds", "iterations", "peak RSS MB"], rows),
           f"<p>total {metrics.seconds_this_session:.1f} s this session on {html.escape(metrics.device)}, "
           f"peak RSS {metrics.peak_rss_mb:.0f} MB"
           + (f", CUDA peak {metrics.cuda_peak_mb:.0f} MB" if metrics.cuda_peak_mb else "")
           + f", {metrics.total_iterations} iterations.</p>"]
    ev = metrics.evidence
    if ev is not None and ev.seen_share is not None:
        out.append(f"<p>evidence: {100 * ev.seen_share:.0f}% of the {ev.chart_texels} texels inside the UV charts "
                   f"were seen enough (median summed weight {ev.median_evidence:.2g}); {ev.filled_texels} "
                   "filled from around them (grey in the coverage map).</p>")
    out.extend(f'<p class="note">warning: {html.escape(w)}</p>' for w in metrics.warnings or [])
    t = figures.time_per_level(metrics.steps)
    if t:
        out.append(_img(t))
    return "\n".join(out)


def write_report(run_dir, capture=None, *, extra_sections: list[tuple[str, str]] | None = None,
                 out: Path | None = None) -> Path:
    """Write RUN_DIR/report.html (or `out`). `capture`: the capture folder, for its section (frames,
    view counts); `extra_sections`: (title, HTML) pairs added before the timing (the demo's truth table)."""
    run_dir = Path(run_dir)
    run = read_run_dir(run_dir)
    metrics = RunMetrics.read(run_dir / "metrics.json") if (run_dir / "metrics.json").is_file() else None
    config = _read_json(run_dir / "config.json") or {}
    report = EvalReport.read(run_dir / "eval" / "report.json") if (run_dir / "eval" / "report.json").is_file() else None
    capture = Path(capture) if capture is not None else None
    if capture is None and report and report.capture and Path(report.capture).exists():
        capture = Path(report.capture)
    m = run.material
    parts = [f"<h1>polarface run: {html.escape(run_dir.name)}</h1>",
             (f'<p class="note">{html.escape(str(run_dir.resolve()))} · written {time.strftime("%Y-%m-%d %H:%M:%S %Z")}'
              f" · preset {html.escape(str(config.get('preset', '?')))} · textures {m.texture_resolution}²</p>"),
             _table(["material", "value"], [
                 ["roughness blend α (D = α D_12 + (1 − α) D_48)", m.roughness_blend],
                 ["lobe exponents", ", ".join(f"{p:g}" for p in m.lobe_exponents)],
                 ["diffuse Lambert blend β (f_d = (1 − β) eq. (4) + β k_d/π)", m.diffuse_lambert_blend],
                 ["F0", m.f0], ["diffuse scale of the parallel filter s", ", ".join(f"{v:.4f}" for v in m.diffuse_scale_parallel)],
                 ["light intensity", m.light_intensity], ["scene scale", m.scene_scale]])]
    cap_dir = None if capture is None else (capture if capture.is_dir() else capture.parent)
    credit = find_credit(cap_dir, run_dir, cap_dir.parent if cap_dir else None)
    if credit:
        parts.append(f'<p class="credit">Data: {html.escape(credit)}</p>')
    if capture is not None:
        parts += ["<h2>Capture</h2>", _capture_section(capture)]
    parts.append("<h2>Loss curves</h2>")
    curves = figures.loss_curves(metrics.steps if metrics else [])
    parts.append(_img(curves) if curves else '<p class="note">No per-iteration losses in metrics.json.</p>')
    parts.append("<h2>Maps</h2>")
    shown = figures.map_displays(run.textures)
    cov = run_dir / "textures" / "coverage.png"
    if cov.is_file():
        shown["coverage"] = (figures.image_png(read_image(cov).pixels[..., 0]),
                             "white: texels seen enough; grey: too little evidence, filled from around them")
    parts.append('<div class="grid">' + "".join(_img(png, f"{k}: {how}", 260) for k, (png, how) in shown.items()) + "</div>")
    parts += ["<h2>Held-out frames</h2>", _eval_section(run_dir, report)]
    for title, body in extra_sections or []:
        parts += [f"<h2>{html.escape(title)}</h2>", body]
    parts += ["<h2>Time and memory</h2>", _time_section(metrics)]
    page = f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>polarface report: {html.escape(run_dir.name)}</title>' \
           f"<style>{CSS}</style></head><body>{''.join(parts)}</body></html>\n"
    out = Path(out) if out is not None else run_output(run_dir, "report.html")
    write_text_atomic(out, page)  # never a truncated page under its name (a full disk keeps the previous one)
    return out
