"""The fused kernels on one or more cores: records per second of the fast backend's numba passes —
`fused_l1_loss` (an Adam batch's forward + backward) and `gn_sums` (a Gauss-Newton pass's normal
equations) — serial, and over bands of texture rows (`fused_kernel.PARALLEL`) on 1 … T numba threads,
side by side in one run.

    python -m benchmarks.speed --kernels [--resolution 1024] [--records 1048576] [--threads 1 2] [--repeats 3]

Random G-buffers (tests/test_fast_backend.py's) over the whole texture at the mip levels mip selection
picks for them (0 … 2), in FRAMES frames whose records are sorted by texel tile (as `level_data` sorts
a frame's), maps and sums in float32 as in a run. Each variant runs in its own process
(`NUMBA_NUM_THREADS` set there, so its peak RSS is its own): wall and CPU seconds (all threads) per
call (the whole call, and the time within the kernel's function alone), the median of `repeats` after a
warm-up call, records per wall- and per CPU-second, peak RSS.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FRAMES = 4  # a batch's frames (the records of each sorted by texel tile)


def _variants(threads: list[int]) -> list[tuple[str, bool, int]]:
    return [("serial", False, 1)] + [(f"bands, {t} thread{'s' if t > 1 else ''}", True, t) for t in threads]


def measure(resolution: int, records: int, repeats: int, parallel: bool) -> dict:
    """One variant in this process: the median wall and CPU seconds of each kernel's call."""
    from dataclasses import fields, replace

    import torch

    from polarface.config import make_config
    from polarface.geometry.gbuffer import GBuffer
    from polarface.optim import fused_kernel as fk
    from polarface.optim import gauss_newton as gn
    from polarface.optim.batch_loss import batch_loss
    from polarface.optim.fit import uv_tile_key
    from polarface.optim.params import FitVariables
    from polarface.optim.phases import phases_for
    from polarface.peak_memory import peak_rss_mb
    from polarface.render.renderer import Lighting
    from polarface.shading.brdf import Material
    from polarface.textures.texture_set import TextureSet
    from tests.test_fast_backend import random_gbuffer, random_maps

    fk.PARALLEL = parallel
    gen = torch.Generator().manual_seed(0)
    lo = -float(torch.log2(torch.tensor(float(resolution))))
    gb = random_gbuffer(records, gen, colocated=False, footprint_range=(lo, lo + 2.0))
    gb = GBuffer(**{f.name: (getattr(gb, f.name).float() if getattr(gb, f.name).is_floating_point()
                             else getattr(gb, f.name)) for f in fields(gb)})
    # FRAMES "frames" of a batch, each sorted by texel tile as `level_data` sorts a frame's records
    n_f = -(-records // FRAMES)
    gb = gb.select(torch.cat([s + torch.argsort(uv_tile_key(gb.uv[s:s + n_f], resolution), stable=True)
                              for s in range(0, records, n_f)]))
    maps = {k: v.float() for k, v in random_maps(resolution, gen).items()}
    light = Lighting(torch.tensor([3.0, 2.5, 2.0]), torch.tensor([0.93, 0.96, 1.0], requires_grad=True))

    def adam():
        leaves = {k: v.clone().requires_grad_(True) for k, v in maps.items()}
        loss = batch_loss(TextureSet(**leaves), gb, Material(torch.tensor(0.4, requires_grad=True)), light,
                          resolution, backend="fast")
        loss.backward()

    cfg = replace(make_config("smoke", solver="gn", backend="fast"), resolution=resolution)
    phase = {p.name: p for p in phases_for(cfg)}["diffuse"]
    v = FitVariables.initial(resolution, albedo=cfg.init_albedo, gain=cfg.init_gain,
                             roughness_blend=cfg.init_roughness_blend, device="cpu")
    v = FitVariables({**v.tensors, **maps})
    chunks = [gb.slice(s, min(s + gn.CHUNK_RECORDS, records)) for s in range(0, records, gn.CHUNK_RECORDS)]

    def gn_pass():
        gn.normal_equations(v, phase, lambda: iter(chunks), light.light_rgb, cfg, resolution, None)

    inside = [0.0, 0.0]  # wall and CPU seconds within the kernel's function (no PyTorch around it)

    def timed(f):
        def call(*a):
            t, c = time.perf_counter(), time.process_time()
            r = f(*a)
            inside[0] += time.perf_counter() - t
            inside[1] += time.process_time() - c
            return r
        return call

    fk.fused_l1_loss, fk.gn_sums = timed(fk.fused_l1_loss), timed(fk.gn_sums)
    out = {"threads": __import__("numba").get_num_threads(), "bands": fk.bands_used()}
    for name, fn in (("fused_l1_loss", adam), ("gn_sums", gn_pass)):
        fn()  # compiles (or loads the cache)
        times = []
        for _ in range(repeats):
            inside[:] = [0.0, 0.0]
            t, c = time.perf_counter(), time.process_time()
            fn()
            times.append((time.perf_counter() - t, time.process_time() - c, *inside))
        out[name] = {k: statistics.median(x[i] for x in times)
                     for i, k in enumerate(("wall_s", "cpu_s", "kernel_wall_s", "kernel_cpu_s"))}
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def run(resolution: int, records: int, threads: list[int], repeats: int) -> dict:
    from benchmarks.quality.runner import machine

    res = {"machine": machine("cpu"), "date": time.strftime("%Y-%m-%d %H:%M"), "resolution": resolution,
           "records": records, "repeats": repeats, "variants": []}
    for name, parallel, t in _variants(threads):
        env = dict(os.environ, NUMBA_NUM_THREADS=str(t), OMP_NUM_THREADS="1")
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        payload = json.dumps({"resolution": resolution, "records": records, "repeats": repeats, "parallel": parallel})
        p = subprocess.run([sys.executable, "-m", "benchmarks.kernel_threads", payload], cwd=REPO, env=env,
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"{name} failed:\n{p.stderr[-4000:]}")
        res["variants"].append({"variant": name, **json.loads(p.stdout.strip().splitlines()[-1])})
    return res


def format_markdown(res: dict) -> str:
    mc = res["machine"]
    lines = [f"Fused kernels, {res['records']:,} random records at {res['resolution']}² (float32), measured "
             f"{res['date']} on {mc['machine']} ({mc['cpus']} CPUs); median of {res['repeats']} calls after a "
             "warm-up, each variant in its own process:", "",
             "| variant | numba threads | bands | kernel | s/call wall | s/call CPU | kernel only: s wall / CPU "
             "| M records per wall-s (kernel only) | M records per CPU-s (kernel only) | peak RSS MB |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    n = res["records"]
    for v in res["variants"]:
        for k in ("fused_l1_loss", "gn_sums"):
            t = v[k]
            lines.append(f"| {v['variant']} | {v['threads']} | {v['bands']} | {k} | {t['wall_s']:.3f} | {t['cpu_s']:.3f} "
                         f"| {t['kernel_wall_s']:.3f} / {t['kernel_cpu_s']:.3f} "
                         f"| {n / t['wall_s'] / 1e6:.2f} ({n / t['kernel_wall_s'] / 1e6:.2f}) "
                         f"| {n / t['cpu_s'] / 1e6:.2f} ({n / t['kernel_cpu_s'] / 1e6:.2f}) | {v['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    d = json.loads(argv[0])
    print(json.dumps(measure(d["resolution"], d["records"], d["repeats"], d["parallel"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
