"""Cost benchmark: time and memory of a reconstruction as textures, frames and frame size grow.

What a reconstruction costs as the work grows — texture resolution, number of frames, frame
resolution — per phase: wall time, time per iteration, records processed per second, peak memory,
records kept per level, and the split between ray casting and fitting.

    python -m benchmarks.speed [--quick] [--paper] [--device cpu|cuda] [--iterations N] [--out DIR]

The grid varies one factor at a time around a base point (`--quick`: a grid that finishes in a few
minutes on 2 CPU cores; default: textures 256 … 4096, 12 … 96 frames, 960x540 … 3840x2160 photos;
`--paper` adds the synthetic `paper` preset: 4096² textures, 35 photos at 3840x2160 + 210 video
frames at 1920x1080 per polarization). Each point is a synthetic capture (`polarface synth`
machinery; a third of the training frames are photos, the rest video at half the photo size) fitted
by `polarface.jobs.reconstruct` with the `paper` preset's four levels scaled to the point's texture
resolution and a fixed number of iterations per level (time per iteration is the figure, not
convergence). Every fit runs in its own process, so its peak RSS is its own.

`--kernels`: instead, the fused kernels serial and in parallel on 1 … T numba threads
(benchmarks/kernel_threads.py; `--resolution`, `--records`, `--threads`; `--iterations` the repeats).

Outputs (OUT, default benchmarks/results/): speed[-quick].json, speed[-quick].md (also printed) and
speed[-quick]-time.png / -memory.png (log-log; matplotlib, `pip install -e '.[bench]'`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from polarface.io.run_metrics import RunMetrics
from polarface.peak_memory import peak_rss_mb

DEFAULT_OUT = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Point:
    axis: str  # which factor this point varies: "base", "texture", "frames", "frame size", "paper"
    texture: int  # final texture resolution
    frames: int  # training frames per polarization
    photo_size: tuple[int, int]  # video frames are half of it

    @property
    def photos(self) -> int:
        return max(1, round(self.frames / 3)) if self.axis != "paper" else 35

    @property
    def videos(self) -> int:
        return self.frames - self.photos if self.axis != "paper" else 210

    @property
    def video_size(self) -> tuple[int, int]:
        return (self.photo_size[0] // 2, self.photo_size[1] // 2)

    def capture_key(self) -> tuple:
        return (self.photos, self.videos, self.photo_size, self.axis == "paper")

    def label(self) -> str:
        return f"{self.texture}² tex, {self.frames} frames, {self.photo_size[0]}x{self.photo_size[1]}"


def grid(quick: bool, paper: bool) -> list[Point]:
    # Frames fine enough that records survive mip selection at the larger textures of the texture axis
    # (synthetic head: ~0.34 mm of skin a texel at 1024²; a 1920-px photo at 20-26 cm: ~0.17 mm a pixel).
    if quick:
        base, textures, frames, sizes = (256, 12, (768, 432)), (256, 512, 1024), (6, 12, 24), ((384, 216), (768, 432))
    else:
        base = (1024, 24, (1920, 1080))
        textures, frames, sizes = (256, 512, 1024, 2048, 4096), (12, 24, 48, 96), ((960, 540), (1920, 1080),
                                                                                  (3840, 2160))
    pts = [Point("base", *base)]
    pts += [Point("texture", t, base[1], base[2]) for t in textures if t != base[0]]
    pts += [Point("frames", base[0], f, base[2]) for f in frames if f != base[1]]
    pts += [Point("frame size", base[0], base[1], s) for s in sizes if s != base[2]]
    if paper:
        pts.append(Point("paper", 4096, 245, (3840, 2160)))
    return pts


def write_capture(p: Point, out: Path) -> Path:
    from polarface.jobs.synth.synth import PRESETS, SynthPreset, write_synthetic_capture

    if p.axis == "paper":
        return write_synthetic_capture(out, "paper", progress=False)
    preset = SynthPreset(f"speed-{p.photos}p{p.videos}v-{p.photo_size[0]}", 512, PRESETS["small"].mesh_resolution,
                         p.photos, p.videos, p.photo_size, p.video_size, 1, 0)
    return write_synthetic_capture(out, preset, progress=False)


# --- one fit, in its own process --------------------------------------------------------------------------


def fit_point(capture: str, texture: int, iterations: int, device: str, memory_budget_mb: float = 0.0) -> dict:
    """Reconstruct CAPTURE into a temporary run directory; returns the run's metrics.json plus timings.
    `memory_budget_mb` > 0: the plan's memory levers for that budget (`polarface.jobs.plan.fit_memory`)."""
    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct

    rss0 = peak_rss_mb()
    cfg = make_config("paper", resolution=texture, max_iterations=iterations, min_iterations=iterations,
                      device=device, checkpoint_minutes=1e9, memory_budget_mb=memory_budget_mb)
    levers: tuple[str, ...] = ()
    if memory_budget_mb > 0:
        from polarface.geometry.capture_geometry import load_capture
        from polarface.jobs.plan import make_plan

        plan = make_plan(load_capture(capture), Path("unused"), preset="paper", resolution=texture, device=device,
                         overrides={"max_iterations": iterations, "min_iterations": iterations,
                                    "checkpoint_minutes": 1e9, "memory_budget_mb": memory_budget_mb})
        cfg, levers = plan.cfg, plan.levers
    with tempfile.TemporaryDirectory(prefix="pf-speed-") as tmp:
        t = time.perf_counter()
        m = reconstruct(capture, Path(tmp) / "run", cfg, progress=False)
        wall = time.perf_counter() - t
    return {"metrics": m.to_json(), "wall_seconds": wall, "rss_before_mb": rss0, "peak_rss_mb": peak_rss_mb(),
            "levels": list(cfg.levels()), "batch_frames": cfg.schedule.batch_frames, "memory_levers": list(levers)}


def _run_subprocess(capture: Path, p: Point, iterations: int, device: str, memory_budget_mb: float = 0.0) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    cmd = [sys.executable, "-m", "benchmarks.speed", "--fit-point", json.dumps(
        {"capture": str(capture), "texture": p.texture, "iterations": iterations, "device": device,
         "memory_budget_mb": memory_budget_mb})]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"fit of {p.label()} failed:\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def summarize(p: Point, fit: dict) -> dict:
    m = RunMetrics.from_json(fit["metrics"], "metrics.json of the fit")
    batch = fit["batch_frames"]
    phases, levels = [], []
    for ph in m.steps:
        fit_s = sum(lv.seconds for lv in ph.levels)
        its = sum(lv.iterations for lv in ph.levels)
        processed = 0.0
        for lv in ph.levels:
            per_batch = lv.records / max(lv.frames, 1) * min(batch, lv.frames)
            processed += per_batch * lv.iterations
            levels.append({"phase": ph.name, "resolution": lv.resolution, "records_kept": lv.records,
                           "frames_kept": lv.frames, "records_per_iteration": per_batch,
                           "iterations": lv.iterations, "seconds_per_iteration": lv.seconds / max(lv.iterations, 1),
                           "records_per_second": per_batch * lv.iterations / max(lv.seconds, 1e-9),
                           "touched_texels": lv.touched_texels, "peak_rss_mb": lv.peak_rss_mb})
        phases.append({"phase": ph.name, "frames": ph.frames, "records": ph.records,
                       "record_mb": ph.record_bytes / 2**20, "wall_seconds": ph.seconds,
                       "ray_cast_seconds": ph.ray_cast_seconds, "fit_seconds": fit_s,
                       "setup_seconds": ph.seconds - ph.ray_cast_seconds - fit_s, "iterations": its,
                       "seconds_per_iteration": fit_s / max(its, 1), "records_per_second": processed / max(fit_s, 1e-9)})
    total = m.seconds_this_session
    ray = sum(ph["ray_cast_seconds"] for ph in phases)
    fit_s = sum(ph["fit_seconds"] for ph in phases)
    return {"point": {**asdict(p), "photos": p.photos, "videos": p.videos, "video_size": list(p.video_size)},
            "levels_fitted": fit["levels"], "total_seconds": total, "ray_cast_seconds": ray, "fit_seconds": fit_s,
            "other_seconds": total - ray - fit_s, "ray_cast_fraction": ray / total, "fit_fraction": fit_s / total,
            "records_total": sum(ph["records"] for ph in phases), "texels": p.texture ** 2,
            "peak_rss_mb": fit["peak_rss_mb"], "rss_before_mb": fit["rss_before_mb"],
            "cuda_peak_mb": m.cuda_peak_mb, "phases": phases, "levels": levels,
            "memory_budget_mb": m.memory_budget_mb, "memory_levers": fit.get("memory_levers", [])}


# --- tables and plots ------------------------------------------------------------------------------------


def format_markdown(res: dict) -> str:
    mc = res["machine"]
    lines = [f"## Cost benchmark{' (quick grid)' if res['quick'] else ''}", "",
             f"Measured {res['date']} on {mc['machine']} ({mc['cpus']} CPUs), device {mc['device']}"
             f"{' (' + mc['gpu'] + ')' if mc.get('gpu') else ''}, torch {mc['torch']}; `paper` preset levels scaled "
             f"to the texture resolution, {res['iterations']} iterations a level, batches of 4 frames.", "",
             "| varied | texture | frames (photo+video) | photo size | records | ray cast s | fit s | other s | total s "
             "| ray cast % | fit % | s/it (diffuse, mean) | finest level kept: res, s/it | Mrec/s (diffuse) "
             "| peak RSS MB | CUDA peak MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["points"]:
        p = r["point"]
        kept = [lv for lv in r["levels"] if lv["phase"] == r["phases"][0]["phase"] and lv["iterations"] > 0]
        fin = f"{kept[-1]['resolution']}, {kept[-1]['seconds_per_iteration']:.3f}" if kept else "—"
        cuda = "—" if r["cuda_peak_mb"] is None else f"{r['cuda_peak_mb']:.0f}"
        lines.append(
            f"| {p['axis']} | {p['texture']} | {p['frames']} ({p['photos']}+{p['videos']}) | {p['photo_size'][0]}x{p['photo_size'][1]} "
            f"| {r['records_total']:,} | {r['ray_cast_seconds']:.1f} | {r['fit_seconds']:.1f} | {r['other_seconds']:.1f} "
            f"| {r['total_seconds']:.1f} | {100 * r['ray_cast_fraction']:.0f} | {100 * r['fit_fraction']:.0f} "
            f"| {r['phases'][0]['seconds_per_iteration']:.3f} | {fin} | {r['phases'][0]['records_per_second'] / 1e6:.2f} "
            f"| {r['peak_rss_mb']:.0f} | {cuda} |")
    lines += ["", "Per phase and level (records kept: weight can be > 0 at that level):", "",
              "| point | phase | level | records kept | frames | records/it | s/it | Mrec/s | texels touched |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in res["points"]:
        p = r["point"]
        name = _point_name(p)
        for lv in r["levels"]:
            lines.append(f"| {name} | {lv['phase']} | {lv['resolution']} | {lv['records_kept']:,} | {lv['frames_kept']} "
                         f"| {lv['records_per_iteration']:,.0f} | {lv['seconds_per_iteration']:.3f} "
                         f"| {lv['records_per_second'] / 1e6:.2f} | {lv['touched_texels']:,} |")
    lines += ["", "Per phase:", "", "| point | phase | frames | records | records MB | ray cast s | setup s | fit s "
              "| wall s | s/it | Mrec/s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["points"]:
        p = r["point"]
        name = _point_name(p)
        for ph in r["phases"]:
            lines.append(f"| {name} | {ph['phase']} | {ph['frames']} | {ph['records']:,} | {ph['record_mb']:.1f} "
                         f"| {ph['ray_cast_seconds']:.2f} | {ph['setup_seconds']:.2f} | {ph['fit_seconds']:.2f} "
                         f"| {ph['wall_seconds']:.2f} | {ph['seconds_per_iteration']:.3f} "
                         f"| {ph['records_per_second'] / 1e6:.2f} |")
    budgets = [r for r in res["points"] if r.get("memory_budget_mb")]
    if budgets:
        lines += ["", "Memory budget (`--memory-budget`; the plan's levers for it):", "",
                  "| point | budget MB | levers | peak RSS MB | CUDA peak MB |", "|---|---|---|---|---|"]
        for r in budgets:
            cuda = "—" if r["cuda_peak_mb"] is None else f"{r['cuda_peak_mb']:.0f}"
            lines.append(f"| {_point_name(r['point'])} | {r['memory_budget_mb']:.0f} | "
                         f"{'; '.join(r['memory_levers']) or 'none needed'} | {r['peak_rss_mb']:.0f} | {cuda} |")
    return "\n".join(lines)


def _point_name(p: dict) -> str:
    return f"{p['axis']}: {p['texture']}², {p['frames']} fr, {p['photo_size'][0]}x{p['photo_size'][1]}"


def make_plots(res: dict, out: Path, stem: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    pts = res["points"]
    base = [r for r in pts if r["point"]["axis"] == "base"]
    by_axis: dict[str, list[dict]] = {}
    for r in pts:  # every series runs through the base point
        if r["point"]["axis"] != "base":
            by_axis.setdefault(f"varying {r['point']['axis']}", list(base)).append(r)
    if not by_axis:
        by_axis["base"] = base
    paths = []

    def series(ax, xkey, ykey, xlabel, ylabel):
        order = {"varying texture": lambda r: r["point"]["texture"], "varying frames": lambda r: r["point"]["frames"],
                 "varying frame size": lambda r: r["point"]["photo_size"][0]}
        for axis, rs in by_axis.items():
            rs = sorted(rs, key=order.get(axis, xkey))  # along the factor varied
            ax.loglog([xkey(r) for r in rs], [ykey(r) for r in rs], "o-" if len(rs) > 1 else "o", label=axis)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        for axis, values in ((ax.xaxis, [xkey(r) for r in pts]), (ax.yaxis, [ykey(r) for r in pts])):
            v = [x for x in values if x]
            if v and max(v) / min(v) >= 10:  # more than a decade: label the decades only
                axis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    def per_it(r):
        return r["phases"][0]["seconds_per_iteration"]

    def rec_it(r):
        lv = [x for x in r["levels"] if x["phase"] == r["phases"][0]["phase"]]
        return sum(x["records_per_iteration"] * x["iterations"] for x in lv) / max(sum(x["iterations"] for x in lv), 1)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    series(axes[0], rec_it, per_it, "records per iteration (diffuse step, mean over levels)", "s / iteration")
    series(axes[1], lambda r: r["texels"], per_it, "texels (final level)", "s / iteration")
    series(axes[2], lambda r: r["records_total"], lambda r: r["total_seconds"], "records (both steps)", "total s")
    mc = res["machine"]
    fig.suptitle(f"time — {mc['device']} on {mc['machine']} ({mc['cpus']} CPUs), {res['iterations']} it/level")
    fig.tight_layout()
    p = out / f"{stem}-time.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    mem = (lambda r: r["cuda_peak_mb"]) if all(r["cuda_peak_mb"] for r in pts) else (lambda r: r["peak_rss_mb"])
    label = "CUDA peak MB" if all(r["cuda_peak_mb"] for r in pts) else "peak RSS MB"
    series(axes[0], lambda r: r["records_total"], mem, "records (both steps)", label)
    series(axes[1], lambda r: r["texels"], mem, "texels (final level)", label)
    fig.suptitle(f"memory — {mc['device']} on {mc['machine']}")
    fig.tight_layout()
    p = out / f"{stem}-memory.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def run(quick: bool, paper: bool, device: str, iterations: int, out: Path, points: list[Point] | None = None,
        progress: bool = True, memory_budget_mb: float = 0.0) -> dict:
    from benchmarks.quality import machine

    out.mkdir(parents=True, exist_ok=True)
    stem = "speed-quick" if quick else "speed"
    pts = points if points is not None else grid(quick, paper)
    res = {"quick": quick, "iterations": iterations, "machine": machine(device),
           "date": datetime.date.today().isoformat(), "points": [], "notes": []}
    with tempfile.TemporaryDirectory(prefix="pf-speed-captures-") as tmp:
        captures: dict[tuple, Path] = {}
        for p in pts:
            key = p.capture_key()
            if key not in captures:
                t = time.perf_counter()
                captures[key] = write_capture(p, Path(tmp) / f"capture{len(captures)}")
                if progress:
                    print(f"[speed] capture {p.photos}+{p.videos} frames at {p.photo_size} written in "
                          f"{time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
            t = time.perf_counter()
            r = summarize(p, _run_subprocess(captures[key], p, iterations, device, memory_budget_mb))
            res["points"].append(r)
            if progress:
                print(f"[speed] {p.label()}: {r['total_seconds']:.1f} s (ray cast {100 * r['ray_cast_fraction']:.0f} %), "
                      f"peak RSS {r['peak_rss_mb']:.0f} MB", file=sys.stderr, flush=True)
            (out / f"{stem}.json").write_text(json.dumps(res, indent=2) + "\n")
    try:
        make_plots(res, out, stem)
    except ImportError as e:
        res["notes"].append(f"plots skipped: {e} (pip install -e '.[bench]')")
    (out / f"{stem}.json").write_text(json.dumps(res, indent=2) + "\n")
    md = format_markdown(res) + "".join(f"\n\nNote: {n}." for n in res["notes"])
    (out / f"{stem}.md").write_text(md + "\n")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small grid (a few minutes on 2 CPU cores)")
    ap.add_argument("--paper", action="store_true", help="add the synthetic `paper` preset point (very large)")
    ap.add_argument("--paper-only", action="store_true", help="only the synthetic `paper` preset point (no grid)")
    ap.add_argument("--device", default="cpu", help="torch device of the fits: cpu (default) or cuda")
    ap.add_argument("--iterations", type=int, default=0, help="iterations per level (default 5 quick, 10 otherwise)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--compare", action="store_true",
                    help="instead of the grid: reference vs fast backend side by side on one capture "
                         "(iteration rates and whole runs with quality; benchmarks/speed_compare.py)")
    ap.add_argument("--capture", type=Path, default=None,
                    help="--compare: a synthetic capture with ground_truth/ (default: a `--synth` capture written "
                         "to a temporary folder)")
    ap.add_argument("--synth", default="tiny", help="--compare: synthetic preset when no --capture (default tiny)")
    ap.add_argument("--preset", default="smoke", help="--compare: reconstruction preset (default smoke, the demo's)")
    ap.add_argument("--no-runs", action="store_true", help="--compare: iteration rates only, no whole runs")
    ap.add_argument("--max-iterations", type=int, default=0,
                    help="--compare: cap on iterations a level in the whole runs (default 0: the preset's schedule)")
    ap.add_argument("--concurrent", action="store_true",
                    help="--compare: run the two whole runs at once (two cores; CPU seconds stay per run)")
    ap.add_argument("--variants", default=None, metavar="A,B",
                    help="--compare: the whole runs to make, comma-separated, from "
                         "reference, fast, gn, gn_fast (default: all)")
    ap.add_argument("--memory-budget", type=float, default=0.0, metavar="MB",
                    help="grid: fit each point under this budget, the plan's memory levers set for it "
                         "(polarface reconstruct --memory-budget; default 0: none)")
    ap.add_argument("--kernels", action="store_true",
                    help="instead of the grid: the fused kernels serial vs parallel on 1 … T numba threads "
                         "(benchmarks/kernel_threads.py)")
    ap.add_argument("--resolution", type=int, default=1024, help="--kernels: texture resolution (default 1024)")
    ap.add_argument("--records", type=int, default=1 << 20, help="--kernels: records a call (default 2^20)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="--kernels: numba thread counts")
    ap.add_argument("--fit-point", default=None, help=argparse.SUPPRESS)  # internal: one fit, JSON on stdout
    a = ap.parse_args(argv)
    if a.fit_point:
        d = json.loads(a.fit_point)
        print(json.dumps(fit_point(d["capture"], d["texture"], d["iterations"], d["device"],
                                   d.get("memory_budget_mb", 0.0))))
        return 0
    iterations = a.iterations or (5 if a.quick else 10)
    if a.kernels:
        from benchmarks.kernel_threads import format_markdown as kernels_markdown
        from benchmarks.kernel_threads import run as kernels_run

        res = kernels_run(a.resolution, a.records, a.threads, a.iterations or 3)
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "speed-kernels.json").write_text(json.dumps(res, indent=2) + "\n")
        (a.out / "speed-kernels.md").write_text(kernels_markdown(res) + "\n")
        print(kernels_markdown(res))
        return 0
    if a.compare:
        from benchmarks.speed_compare import RUN_VARIANTS, compare
        from benchmarks.speed_compare import format_markdown as compare_markdown

        variants = tuple(RUN_VARIANTS) if a.variants is None else tuple(v.strip() for v in a.variants.split(","))
        unknown = [v for v in variants if v not in RUN_VARIANTS]
        if unknown or not variants:
            ap.error(f"--variants: expected a comma-separated list of {', '.join(RUN_VARIANTS)}, got {a.variants!r}")

        with tempfile.TemporaryDirectory(prefix="pf-speed-cmp-cap-") as tmp:
            capture = a.capture
            if capture is None:
                from polarface.jobs.synth.synth import write_synthetic_capture

                capture = write_synthetic_capture(Path(tmp) / "capture", a.synth, progress=False)
            res = compare(Path(capture), a.preset, a.device, iterations, a.out, whole=not a.no_runs,
                          progress=not a.quiet, max_iterations=a.max_iterations, concurrent=a.concurrent,
                          variants=variants)
        print(compare_markdown(res))
        return 0
    points = [Point("paper", 4096, 245, (3840, 2160))] if a.paper_only else None
    res = run(a.quick, a.paper, a.device, iterations, a.out, points=points, progress=not a.quiet,
              memory_budget_mb=a.memory_budget)
    print(format_markdown(res))
    for n in res["notes"]:
        print(f"\nNote: {n}.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
