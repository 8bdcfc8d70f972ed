"""`polarface demo`: the built-in example end to end — make the synthetic capture, reconstruct it,
evaluate it on its held-out frames and against its ground truth, print a short table."""

from __future__ import annotations

import json
import time
from pathlib import Path

from polarface.config import make_config
from polarface.eval.textures import compare_textures
from polarface.io.images import read_image
from polarface.jobs.evaluate import evaluate_run
from polarface.jobs.reconstruct import reconstruct
from polarface.jobs.synth.synth import write_synthetic_capture
from polarface.report.page import write_report
from polarface.rundir import read_run_dir

DEMO_HEAD = "lee-perry-smith"  # the shipped downsized scan (CC BY 3.0); "procedural": the generated head


def run_demo(out: str | Path = "polarface-demo", *, preset: str = "smoke", synth_preset: str = "tiny",
             device: str = "cpu", progress: bool = True, head: str = DEMO_HEAD) -> dict:
    out = Path(out)
    t0 = time.perf_counter()
    capture = out / "capture"
    if not (capture / "capture.json").is_file():
        write_synthetic_capture(capture, synth_preset, progress=progress, head=head)
    t_synth = time.perf_counter() - t0
    run = out / "run"
    cfg = make_config(preset, device=device, solver="auto")  # as `polarface reconstruct` (adam on this capture)
    resume = (run / "checkpoints" / "latest.pt").is_file() and not (run / "metrics.json").is_file()
    if not (run / "metrics.json").is_file():
        reconstruct(capture, run, cfg, resume=resume, progress=progress, report=False)
    t_fit = time.perf_counter() - t0 - t_synth
    report = evaluate_run(run, capture, device=device, progress=progress)
    r, g = read_run_dir(run), read_run_dir(capture / "ground_truth")
    cov = read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5
    tex = compare_textures(r.textures, g.textures, cov)
    summary = {
        "held_out": report.means, "textures": tex.to_json(),
        "roughness_blend": {"recovered": r.material.roughness_blend, "truth": g.material.roughness_blend},
        "diffuse_scale_parallel": {"recovered": r.material.diffuse_scale_parallel,
                                   "truth": g.material.diffuse_scale_parallel},
        "seconds": {"synth": t_synth, "reconstruct": t_fit, "total": time.perf_counter() - t0},
    }
    (out / "demo.json").write_text(json.dumps({**summary, "held_out": report.means.to_json()}, indent=2, default=str) + "\n")
    write_report(run, capture, extra_sections=[("Textures against the synthetic ground truth",
                                                 truth_section(summary))])
    return summary


def truth_section(s: dict) -> str:
    """The demo's comparison with its ground truth, as an HTML table for the report."""
    import html

    t = s["textures"]
    rows = [("albedo PSNR", f"{t['albedo_psnr']:.2f} dB"),
            ("albedo mean relative error", f"{100 * t['albedo_mean_rel_error']:.1f} %"),
            ("normal angular error, mean / median", f"{t['normal_mean_deg']:.2f}° / {t['normal_median_deg']:.2f}°"),
            ("specular gain error (gain > 0.2)", f"{100 * t['gain_rel_error']:.1f} %"),
            ("specular gain correlation", f"{t['gain_correlation']:.3f}"),
            ("roughness blend α", f"{s['roughness_blend']['recovered']:.3f} (truth {s['roughness_blend']['truth']:.3f})"),
            ("wall time", f"synth {s['seconds']['synth']:.0f} s, reconstruct {s['seconds']['reconstruct']:.0f} s, "
                          f"total {s['seconds']['total']:.0f} s")]
    body = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in rows)
    return f"<table><tr><th>measure (covered texels)</th><th>value</th></tr>{body}</table>"


def format_summary(s: dict) -> str:
    def f(v, spec=".2f"):
        return "n/a" if v is None else format(v, spec)

    lines = ["held-out frames (masked; sRGB display values)", "  group       frames   PSNR dB   SSIM     FLIP"]
    for k in ("cross", "parallel", "co-located", "novel", "all"):
        m = s["held_out"].get(k)
        if m is not None and m.frames:
            lines.append(f"  {k:10s}  {m.frames:6d}   {f(m.psnr)}     {f(m.ssim, '.4f')}   {f(m.flip, '.4f')}")
    t = s["textures"]
    lines += ["textures against the synthetic ground truth (covered texels)",
              f"  albedo PSNR            {t['albedo_psnr']:.2f} dB (mean relative error {100 * t['albedo_mean_rel_error']:.1f} %)",
              f"  normal angular error   mean {t['normal_mean_deg']:.2f} deg, median {t['normal_median_deg']:.2f} deg",
              f"  specular gain error    {100 * t['gain_rel_error']:.1f} % (where gain > 0.2), correlation {t['gain_correlation']:.3f}",
              f"  roughness blend        {s['roughness_blend']['recovered']:.3f} (truth {s['roughness_blend']['truth']:.3f})",
              "  diffuse scale (par.)   " + ", ".join(f"{v:.3f}" for v in s["diffuse_scale_parallel"]["recovered"])
              + " (truth " + ", ".join(f"{v:.3f}" for v in s["diffuse_scale_parallel"]["truth"]) + ")",
              f"wall time: synth {s['seconds']['synth']:.0f} s, reconstruct {s['seconds']['reconstruct']:.0f} s, "
              f"total {s['seconds']['total']:.0f} s"]
    return "\n".join(lines)
