"""Side-by-side speed comparison on one capture: the reference and the fast batch-loss backend of the
Adam solver, and the Gauss-Newton solver (`--solver gn`).

Two measurements, both on the same synthetic capture (with ground truth), in one run:

1. **One iteration** (forward + backward + Adam step + projection) of the diffuse and the specular
   step at the final texture resolution, per backend: ms per iteration (wall and CPU time — on a
   shared machine CPU time is the steadier figure), records per iteration, records per CPU-second,
   and the bytes a record costs (24 B compact + the decoded G-buffer kept per level); and one
   Gauss-Newton iteration (a full pass: normal equations over every record of the level + the
   per-texel solve).
2. **Whole runs** of `polarface reconstruct` with each variant (`RUN_VARIANTS`), each in its own
   process: wall and CPU seconds, peak RSS (and CUDA peak), iterations, held-out PSNR
   (`polarface evaluate`) and the texture errors against the ground truth (covered texels).

    python -m benchmarks.speed --compare [--capture DIR | --synth tiny] [--preset smoke] [--device cpu]

Outputs (OUT, default benchmarks/results/): speed-compare.json and speed-compare.md (also printed).
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from polarface.geometry.gbuffer import FrameTable
from polarface.peak_memory import peak_rss_mb
from polarface.shading.light import light_rgb

REPO = Path(__file__).resolve().parents[1]
BACKENDS = ("reference", "fast")
RUN_VARIANTS = {"reference": {}, "fast": {"backend": "fast"}, "gn": {"solver": "gn"},
                "gn_fast": {"solver": "gn", "backend": "fast"},
                # the coarse levels stopped at a 10x looser tolerance (ScheduleConfig.gn_coarse_rel_tol)
                "gn_fast_coarse": {"solver": "gn", "backend": "fast", "gn_coarse_rel_tol": 1e-2}}  # whole runs


def _cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def iteration_rates(capture: str, preset: str, device: str, iterations: int, cache_dir: str | None = None) -> list[dict]:
    """ms/iteration of each backend on the diffuse and specular step at the final level: the median
    over `iterations` single iterations (from the initial maps), the backends interleaved."""
    import torch

    from polarface.config import make_config
    from polarface.geometry.capture_geometry import load_capture
    from polarface.geometry.capture_records import build_capture_records
    from polarface.geometry.gbuffer import GBUFFER_BYTES_PER_RECORD, MeshTensors
    from polarface.geometry.records import RECORD_DTYPE, CastOptions
    from polarface.jobs.reconstruct import train_frames
    from polarface.optim.batch_loss import resolve_backend
    from polarface.optim.fit import LevelState, fit_level, level_data
    from polarface.optim.params import FitVariables
    from polarface.optim.phases import phases_for

    cap = load_capture(capture)
    cfg0 = make_config(preset, device=device)
    res = cfg0.resolution
    mesh = MeshTensors.from_mesh(cap.mesh, device)
    frames = FrameTable.from_frames(cap.frames, device)
    light = light_rgb(cap.manifest.light.color, cap.manifest.light_intensity(), device)
    rows = []
    for phase in phases_for(cfg0):
        ids = train_frames(cap, cfg0, phase.polarizations)
        rec = build_capture_records(cap, ids, CastOptions(silhouette_band=cfg0.silhouette_band), progress=False,
                                 cache_dir=cache_dir).to(device)
        data = level_data(rec, res, cfg0.coarse_to_fine, mesh, frames, cfg0.gbuffer_cache_mb)
        per_it = len(data.records) / max(len(data.frame_ids), 1) * min(cfg0.schedule.batch_frames, len(data.frame_ids))

        def fresh(cfg):
            return FitVariables.initial(res, albedo=cfg.init_albedo, gain=cfg.init_gain,
                                        roughness_blend=cfg.init_roughness_blend, device=device)

        one = {b: make_config(preset, device=device, backend=b, max_iterations=1, min_iterations=1) for b in BACKENDS}
        for b in BACKENDS:  # warm-up: compiles the fused kernel (cached on disk afterwards)
            fit_level(fresh(one[b]), phase, data, mesh, frames, light, one[b], res, state=LevelState(), seed=0,
                      progress=False)
        times = {b: [] for b in BACKENDS}
        losses = {b: [] for b in BACKENDS}
        for k in range(iterations):  # one iteration at a time, the backends interleaved: same machine load
            for b in BACKENDS:
                v = fresh(one[b])
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                t, c = time.perf_counter(), _cpu_seconds()
                r = fit_level(v, phase, data, mesh, frames, light, one[b], res, state=LevelState(), seed=k,
                              progress=False)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                times[b].append((time.perf_counter() - t, _cpu_seconds() - c))
                losses[b].append(r.final_loss)
        for b in BACKENDS:
            wall = statistics.median(w for w, _ in times[b])
            cpu = statistics.median(c for _, c in times[b])
            rows.append({"phase": phase.name, "resolution": res, "backend": b,
                         "backend_run": resolve_backend(b, device), "iterations": iterations,
                         "records_kept": len(data.records), "frames_kept": len(data.frame_ids),
                         "records_per_iteration": per_it, "ms_per_iteration_wall": 1e3 * wall,
                         "ms_per_iteration_cpu": 1e3 * cpu, "ms_per_iteration_cpu_min": 1e3 * min(c for _, c in times[b]),
                         "records_per_cpu_second": per_it / max(cpu, 1e-9),
                         "records_per_wall_second": per_it / max(wall, 1e-9),
                         "bytes_per_record_compact": RECORD_DTYPE.itemsize,
                         "bytes_per_record_decoded": GBUFFER_BYTES_PER_RECORD,
                         "touched_texels": int(data.touched.sum()), "texels": res * res,
                         "first_losses": losses[b]})
        for b in BACKENDS:
            rows.append(_gn_pass_rate(phase, data, mesh, frames, light, cfg0, res, fresh, iterations, b))
        del data, rec
    return rows


def _gn_pass_rate(phase, data, mesh, frames, light, cfg0, res, fresh, iterations: int, backend: str) -> dict:
    """One Gauss-Newton iteration from the initial maps: the normal equations over every record of the
    level (by `backend`: autograd, or the fused kernel) and the per-texel solve (median of min(iterations,
    3), after one warm-up pass that compiles the kernel)."""
    from dataclasses import replace

    from polarface.geometry.gbuffer import GBUFFER_BYTES_PER_RECORD
    from polarface.geometry.records import RECORD_DTYPE
    from polarface.optim import gauss_newton as gn
    from polarface.optim.batch_loss import resolve_backend

    cfg = replace(cfg0, solver="gn", backend=backend)
    layout = gn.Layout(phase.trainable)
    times, losses = [], []
    gn.normal_equations(fresh(cfg), phase, lambda: gn._record_chunks(data, mesh, frames), light, cfg, res, None)
    for _ in range(min(iterations, 3)):
        v = fresh(cfg)
        t, c = time.perf_counter(), _cpu_seconds()
        eq = gn.normal_equations(v, phase, lambda: gn._record_chunks(data, mesh, frames), light, cfg, res, None)
        gn.solve_step(eq, layout, gn.LAMBDA0, data.touched, fused=gn.uses_fused(cfg, cfg.device))
        times.append((time.perf_counter() - t, _cpu_seconds() - c))
        losses.append(eq.loss)
    wall = statistics.median(w for w, _ in times)
    cpu = statistics.median(c for _, c in times)
    n = len(data.records)
    name = "gn" if backend == "reference" else "gn_" + backend
    return {"phase": phase.name, "resolution": res, "backend": name,
            "backend_run": name if resolve_backend(backend, cfg.device) == backend else "gn",
            "iterations": len(times), "records_kept": n, "frames_kept": len(data.frame_ids),
            "records_per_iteration": n, "ms_per_iteration_wall": 1e3 * wall, "ms_per_iteration_cpu": 1e3 * cpu,
            "ms_per_iteration_cpu_min": 1e3 * min(c for _, c in times), "records_per_cpu_second": n / max(cpu, 1e-9),
            "records_per_wall_second": n / max(wall, 1e-9), "bytes_per_record_compact": RECORD_DTYPE.itemsize,
            "bytes_per_record_decoded": GBUFFER_BYTES_PER_RECORD, "touched_texels": int(data.touched.sum()),
            "texels": res * res, "first_losses": losses}


def whole_run(capture: str, preset: str, device: str, backend: str, max_iterations: int = 0) -> dict:
    """reconstruct + evaluate + texture comparison; run in its own process (peak RSS is its own)."""
    import numpy as np

    from polarface.config import make_config
    from polarface.eval.textures import compare_textures
    from polarface.io.images import read_image
    from polarface.jobs.evaluate import evaluate_run
    from polarface.jobs.reconstruct import reconstruct
    from polarface.rundir import read_run_dir

    extra = {"max_iterations": max_iterations} if max_iterations else {}
    cfg = make_config(preset, device=device, checkpoint_minutes=1e9, **RUN_VARIANTS[backend], **extra)
    with tempfile.TemporaryDirectory(prefix="pf-speed-cmp-") as tmp:
        run = Path(tmp) / "run"
        t, c = time.perf_counter(), _cpu_seconds()
        m = reconstruct(capture, run, cfg, progress=False)
        wall, cpu = time.perf_counter() - t, _cpu_seconds() - c
        peak = peak_rss_mb()
        report = evaluate_run(run, capture, device=device, progress=False)
        r, g = read_run_dir(run), read_run_dir(Path(capture) / "ground_truth")
        cov = read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.5
        tex = compare_textures(r.textures, g.textures, cov).to_json()
        tex["roughness_blend"] = r.material.roughness_blend
        tex["roughness_blend_truth"] = g.material.roughness_blend
        maps = {k: np.asarray(v) for k, v in r.textures.items()}
    its = [lv.iterations for ph in m.steps for lv in ph.levels]
    return {"backend": backend, "preset": preset, "wall_seconds": wall, "cpu_seconds": cpu, "peak_rss_mb": peak,
            "cuda_peak_mb": m.cuda_peak_mb, "iterations": its, "held_out": report.means.to_json(), "textures": tex,
            "ray_cast_seconds": sum(ph.ray_cast_seconds for ph in m.steps),
            "albedo_mean": float(maps["diffuse_albedo"].mean())}


def _start(kind: str, payload: dict) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    cmd = [sys.executable, "-m", "benchmarks.speed_compare", kind, json.dumps(payload)]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen, what: str) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed:\n{err[-4000:]}")
    return json.loads(out.strip().splitlines()[-1])


def _subprocess(kind: str, payload: dict) -> dict:
    return _result(_start(kind, payload), f"{kind} {payload}")


def compare(capture: Path, preset: str, device: str, iterations: int, out: Path, whole: bool = True,
            progress: bool = True, max_iterations: int = 0, concurrent: bool = False,
            variants: tuple[str, ...] = tuple(RUN_VARIANTS)) -> dict:
    """Iteration rates, then whole runs of `variants` (one process each; `concurrent`: all at once, e.g.
    to use two cores — CPU seconds stay per run; wall times then include the other run's contention)."""
    from benchmarks.quality import machine

    out.mkdir(parents=True, exist_ok=True)
    res = {"capture": str(capture), "preset": preset, "machine": machine(device), "date": time.strftime("%Y-%m-%d"),
           "iterations": iterations, "max_iterations": max_iterations, "concurrent": concurrent,
           "rates": [], "runs": []}
    res["rates"] = _subprocess("--rates", {"capture": str(capture), "preset": preset, "device": device,
                                           "iterations": iterations, "cache_dir": str(out / "records-cache")})
    if progress:
        print(format_markdown(res), file=sys.stderr, flush=True)
    (out / "speed-compare.json").write_text(json.dumps(res, indent=2) + "\n")
    if whole:
        def payload(b):
            return {"capture": str(capture), "preset": preset, "device": device, "backend": b,
                    "max_iterations": max_iterations}

        procs = {b: _start("--run", payload(b)) for b in variants} if concurrent else {}
        for backend in variants:
            proc = procs.get(backend) or _start("--run", payload(backend))
            res["runs"].append(_result(proc, f"whole run {backend}"))
            if progress:
                print(f"[speed] whole run {backend}: {res['runs'][-1]['wall_seconds']:.0f} s", file=sys.stderr, flush=True)
            (out / "speed-compare.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "speed-compare.md").write_text(format_markdown(res) + "\n")
    return res


def format_markdown(res: dict) -> str:
    mc = res["machine"]
    lines = [f"## Reference vs fast backend vs Gauss-Newton on `{Path(res['capture']).name}` (preset `{res['preset']}`)", "",
             f"Measured {res['date']} on {mc['machine']} ({mc['cpus']} CPUs), device {mc['device']}"
             f"{' (' + mc['gpu'] + ')' if mc.get('gpu') else ''}, torch {mc['torch']}.", "",
             "One iteration (Adam: forward + backward + Adam + projection on a batch; gn: a full pass of normal "
             "equations + the per-texel solve) at the final level from the initial maps: "
             f"median of {res['iterations']} single iterations, the two backends interleaved, after a warm-up:", "",
             "| step | level | backend | records/it | ms/it wall | ms/it CPU | Mrec per CPU-s | B/record (24 + decoded) "
             "| texels touched |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rates"]:
        lines.append(f"| {r['phase']} | {r['resolution']} | {r['backend']}"
                     f"{'' if r['backend_run'] == r['backend'] else ' (ran ' + r['backend_run'] + ')'} "
                     f"| {r['records_per_iteration']:,.0f} | {r['ms_per_iteration_wall']:.1f} "
                     f"| {r['ms_per_iteration_cpu']:.1f} | {r['records_per_cpu_second'] / 1e6:.2f} "
                     f"| {r['bytes_per_record_compact']} + {r['bytes_per_record_decoded']} "
                     f"| {r['touched_texels']:,} / {r['texels']:,} |")
    if res["runs"]:
        lim = f", at most {res['max_iterations']} iterations a level" if res.get("max_iterations") else ""
        conc = ", both at once (wall times include each other's load)" if res.get("concurrent") else ""
        lines += ["", f"Whole runs (each in its own process{lim}{conc}):", "",
                  "| variant | wall s | CPU s | ray cast s | peak RSS MB | iterations per level | held-out PSNR cross / "
                  "parallel dB | albedo PSNR dB | normal mean ° | gain rel. error | gain corr. | α |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in res["runs"]:
            h, t = r["held_out"], r["textures"]
            lines.append(
                f"| {r['backend']} | {r['wall_seconds']:.0f} | {r['cpu_seconds']:.0f} | {r['ray_cast_seconds']:.1f} "
                f"| {r['peak_rss_mb']:.0f} | {' / '.join(str(i) for i in r['iterations'])} "
                f"| {h['cross']['psnr']:.2f} / {h['parallel']['psnr']:.2f} | {t['albedo_psnr']:.2f} "
                f"| {t['normal_mean_deg']:.2f} | {100 * t['gain_rel_error']:.1f} % | {t['gain_correlation']:.3f} "
                f"| {t['roughness_blend']:.3f} (truth {t['roughness_blend_truth']:.3f}) |")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    kind, payload = argv[0], json.loads(argv[1])
    if kind == "--rates":
        out = iteration_rates(payload["capture"], payload["preset"], payload["device"], payload["iterations"],
                              payload.get("cache_dir"))
    elif kind == "--run":
        out = whole_run(payload["capture"], payload["preset"], payload["device"], payload["backend"],
                        payload.get("max_iterations", 0))
    else:
        raise SystemExit(f"unknown mode {kind}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
