"""What a reconstruction will cost: time and peak memory from the work it does (records, frames,
texels, iterations), with constants fitted to the speed benchmark's measured figures.

Where the constants come from: `python -m benchmarks.cost_fit` fits them (and prints these ranges)
to the figures of `python -m benchmarks.speed` (docs/benchmarks.md, "Cost", transcribed in
benchmarks/data/speed-2026-12-13.csv; a new speed.json can be given instead): the
default grid (10 points, 2.8 M … 48 M records, 256² … 4096², 960x540 … 3840x2160 photos) and the
quick grid (6 points, 0.19 M … 1.8 M records), both measured 2026-12-13 on cpu-2c (one thread,
`OMP_NUM_THREADS=1`, the machine shared with other jobs). Each constant is a least-squares fit
(relative error) of one column of those tables against the work of its point:

- ray casting (column "ray cast s"): `RAY_S_PER_FRAME` × frames + `RAY_S_PER_RECORD` × records;
  fitted figures within 0.75-1.36× of the measured ones.
- per-level setup and writing the run directory ("other s"): `SETUP_S_PER_RECORD` × the step's
  records, at every level of every step (record selection, decoding, evidence), +
  `OUTPUT_S_PER_TEXEL` × final texels; within 0.4-1.6× (least sure of the three: it is the
  remainder of the other columns).
- one iteration ("s/it", every level): `IT_S_PER_RECORD` × records in the batch + `IT_S_PER_TEXEL`
  × texels of the level (the mean over the levels that kept records); within 0.70-1.32× over the 16 points.
- peak memory ("peak RSS MB"): `RSS_BASE_MB` + `RSS_B_PER_RECORD` × records of the larger step
  (24-byte records, the decoded G-buffer cache, casting buffers) + `RSS_B_PER_BATCH_RECORD` × records of
  the largest batch (one iteration's autograd graph) + `RSS_B_PER_TEXEL` × final texels (variables,
  Adam's moments, mip pyramids, outputs); within 0.86-1.26×.

The per-texel uncertainty pass (`FitConfig.uncertainty`) is costed as one `gn` iteration a step at its
last level, its memory as the `gn` solver's chunk and per-texel sums (no fit of its own).

These are figures of a contended single core: an idle machine with more threads runs faster (the
`fast` run of docs/benchmarks.md went ~2× faster per record than the model says), so the time is an
estimate, mostly on the high side.

On a GPU nothing was measured by this project (no GPU was lent to it when this was written). The
GPU estimate divides the fitting and setup time by `GPU_SPEEDUP`, chosen so that the `paper` preset
on the paper's capture (35 photos 3840x2160 + 210 video frames 1920x1080 per polarization, 4096²,
the model's ~170 M records per step) at its maximum iterations comes to the 90 minutes the paper
reports on an RTX A6000; ray casting stays on the CPU. GPU memory is the CPU model less the
interpreter's base (the paper reports 30 GB for its capture). Both are labelled as such where
printed.
"""

from __future__ import annotations

from dataclasses import dataclass

# --- constants (see the module docstring for the fits) -------------------------------------------------
RAY_S_PER_FRAME = 0.0237  # s per frame ray-cast (image decoding, directions, record building)
RAY_S_PER_RECORD = 2.63e-6  # s per record built
SETUP_S_PER_RECORD = 1.32e-6  # s per record of the step, per level (selection, decode, evidence)
OUTPUT_S_PER_TEXEL = 2.77e-6  # s per final texel (dilation, coverage, EXR/PNG writing)
IT_S_PER_RECORD = 1.93e-6  # s per record in an iteration's batch (decode, render, loss, backward)
IT_S_PER_TEXEL = 0.92e-6  # s per texel of the level, per iteration (mip pyramid, Adam over the maps)
RSS_BASE_MB = 424.0  # interpreter, torch, numpy, the mesh
RSS_B_PER_RECORD = 215.0  # bytes per record of the larger step
RSS_B_PER_BATCH_RECORD = 1490.0  # bytes per record of the largest batch
RSS_B_PER_TEXEL = 122.0  # bytes per final texel
# The paper's capture under this model: ~23 % of each frame's pixels see the face (the benchmark's 4K point),
# so ~167 M records a step, batches of 2.7 M records (7.6 M at 4096², where only the 35 4K photos keep
# records), s/it 5.5 / 6.2 / 9.1 / 30.1 at 512 … 4096: 3000 iterations at each of 4 levels x 2 steps =
# 305,700 s of fitting + 1,760 s setup on the CPU; ray casting (CPU, unchanged) 890 s.
# (305,700 + 1,760) / GPU_SPEEDUP + 890 = 5,400 s (90 min) gives:
GPU_SPEEDUP = 68.0  # fitting and setup on a GPU against the model's CPU (paper: 90 min on an RTX A6000)
# --solver gn: one iteration is a full pass over the level's records (normal equations: shading, the
# batched Jacobian, the per-texel sums) + one small system per texel. Measured on the tiny synthetic
# capture (benchmarks.speed --compare and the convergence suite, docs/benchmarks.md, cpu-2c, 2 threads,
# shared): 1.5-2.5 s for 0.31-0.38 M records at 64²-256²
GN_IT_S_PER_RECORD = 4.5e-6  # s per record of the level, per pass
GN_IT_S_PER_TEXEL = 5.0e-6  # s per texel of the level, per pass (per-texel solve, accumulators, prior)
GN_RSS_B_PER_TEXEL = 720.0  # bytes per texel of the finest level: per-level sums (54 float32 channels in
# the diffuse step), their total, the accepted point's copy
GN_RSS_CHUNK_MB = 400.0  # one chunk of 131,072 records: G-buffer, Jacobians, the batched backward's graph
# Memory levers (`FitConfig.memory_budget_mb`; docs/reconstruction.md, "Memory budget"). The fitted
# RSS_B_PER_RECORD holds the decoded G-buffer cache where the default cache (DEFAULT_CACHE_MB) kept it; the
# levers subtract what they save from it:
GBUFFER_B_PER_RECORD = 113  # a decoded record (geometry.gbuffer.GBUFFER_BYTES_PER_RECORD), the level's cache
DEFAULT_CACHE_MB = 2048.0  # FitConfig.gbuffer_cache_mb's default, with which the RSS constants were fitted
RECORD_B = 24  # a compact record (geometry.records.RECORD_DTYPE)
DECODE_CHUNK_RECORDS = 2**19  # records kept on the host: level_data copies and decodes this many at a time ...
DECODE_CHUNK_B_PER_RECORD = 600  # ... each with its G-buffer and the decoding's intermediates (about; not measured
# on a GPU)
# measured 2026-12-18 on cpu-2c (docs/benchmarks.md, "Memory budget"): chunks of 229,376 records instead of
# 802,816 of the 24-frame 1024² capture's ~0.94 M-record batches lowered the peak by 139 MB, 254 B a record
# chunked away — far less than RSS_B_PER_BATCH_RECORD, a fit over points where batch and step records grow
# together, so most of it is not one batch's autograd graph
CHUNK_SAVED_B_PER_RECORD = 254
# measured 2026-12-18 on cpu-2c, one thread (the 24-frame 1024² point): decoding 1 M records 0.40 CPU-s;
# a batch of 62,864 records in 4 chunks against 1: +0.27 CPU-s at 1024² (the maps and their pyramids again
# for each further chunk, with their backward)
DECODE_S_PER_RECORD = 0.40e-6  # s per batch record, each iteration, where the G-buffer cache is off
CHUNK_S_PER_TEXEL = 0.09e-6  # s per texel of the level for every chunk of a batch after the first
MODEL_SOURCE = ("fitted to benchmarks.speed on one contended core of cpu-2c (docs/benchmarks.md): an idle "
                "machine with more threads is up to ~2-3x faster; GPU: scaled to the paper's reported 90 min, "
                "not measured")


@dataclass(frozen=True)
class LevelWork:
    resolution: int
    records: float  # records kept at this level (weight can be > 0)
    frames: int  # frames with records at this level
    batch_records: float  # records in one iteration's batch
    min_iterations: int
    max_iterations: int
    solver: str = "adam"  # "gn": an iteration is a full pass (batch_records = records)


@dataclass(frozen=True)
class StepWork:
    name: str
    frames: int
    records: float
    levels: tuple[LevelWork, ...]


@dataclass(frozen=True)
class LevelCost:
    resolution: int
    seconds_per_iteration: float
    seconds_min: float
    seconds_max: float


@dataclass(frozen=True)
class Estimate:
    ray_cast_s: float
    setup_s: float
    fit_s_min: float  # every level stops at its min_iterations
    fit_s_max: float  # every level runs max_iterations
    peak_mb: float  # peak resident memory (CPU) or peak allocated device memory (GPU)
    levels: tuple[tuple[str, LevelCost], ...]  # (step, cost) for every level that keeps records
    device: str  # "cpu" or "cuda"

    @property
    def seconds_min(self) -> float:
        return self.ray_cast_s + self.setup_s + self.fit_s_min

    @property
    def seconds_max(self) -> float:
        return self.ray_cast_s + self.setup_s + self.fit_s_max


@dataclass(frozen=True)
class MemoryLevers:
    """The run's memory settings (`FitConfig.gbuffer_cache_mb`, `batch_chunk_records`, `records_on`)."""

    gbuffer_cache_mb: float = DEFAULT_CACHE_MB
    batch_chunk_records: int = 0
    records_on: str = "device"

    @classmethod
    def of(cls, cfg) -> "MemoryLevers":
        return cls(cfg.gbuffer_cache_mb, cfg.batch_chunk_records, cfg.records_on)


def cached(records: float, cache_mb: float) -> bool:
    """Whether a level of `records` keeps its decoded G-buffer (`optim.fit.level_data`'s rule)."""
    return records * GBUFFER_B_PER_RECORD <= cache_mb * 2**20


def seconds_per_iteration(batch_records: float, resolution: int, device: str = "cpu", solver: str = "adam",
                          levers: MemoryLevers = MemoryLevers(), level_records: float = 0.0) -> float:
    if solver == "gn":
        s = GN_IT_S_PER_RECORD * batch_records + GN_IT_S_PER_TEXEL * resolution * resolution
    else:
        s = IT_S_PER_RECORD * batch_records + IT_S_PER_TEXEL * resolution * resolution
        if levers.batch_chunk_records > 0 and batch_records > levers.batch_chunk_records:
            chunks = -(-batch_records // levers.batch_chunk_records)
            s += (chunks - 1) * CHUNK_S_PER_TEXEL * resolution * resolution
    if not cached(level_records, levers.gbuffer_cache_mb) and cached(level_records, DEFAULT_CACHE_MB):
        s += DECODE_S_PER_RECORD * batch_records  # the fitted constants include decoding where the cache was off
    return s / GPU_SPEEDUP if device == "cuda" else s


def estimate(steps: list[StepWork] | tuple[StepWork, ...], final_resolution: int, device: str = "cpu",
             uncertainty: bool = False, levers: MemoryLevers = MemoryLevers()) -> Estimate:
    """Time and peak memory of fitting `steps` (device "cpu" or "cuda"). `uncertainty`: each step ends with
    one Gauss-Newton pass over its last level's records (textures/uncertainty.exr), costed as a `gn`
    iteration; its memory (a record chunk's Jacobians, the per-texel sums) comes after the step's Adam
    batches are freed, so the peak is the larger of the two. `levers`: the memory settings — the G-buffer
    cache off saves its 113 B a record of the largest level where the default cache would have kept it
    (and costs decoding each batch); batches in chunks save CHUNK_SAVED_B_PER_RECORD a record chunked away
    (and cost the maps' pyramids again per chunk); records on the host (GPU) leave the device the cache and
    one decoding chunk."""
    gpu = device == "cuda"
    ray = sum(RAY_S_PER_FRAME * s.frames + RAY_S_PER_RECORD * s.records for s in steps)
    setup = sum(SETUP_S_PER_RECORD * s.records * len(s.levels) for s in steps)
    setup += OUTPUT_S_PER_TEXEL * final_resolution ** 2
    if gpu:
        setup /= GPU_SPEEDUP
    levels, fit_min, fit_max = [], 0.0, 0.0
    for s in steps:
        for lv in s.levels:
            if lv.frames == 0:
                continue
            sit = seconds_per_iteration(lv.batch_records, lv.resolution, device, lv.solver, levers, lv.records)
            c = LevelCost(lv.resolution, sit, sit * lv.min_iterations, sit * lv.max_iterations)
            levels.append((s.name, c))
            fit_min += c.seconds_min
            fit_max += c.seconds_max
    step_records = max((s.records for s in steps), default=0.0)
    batch = max((lv.batch_records for s in steps for lv in s.levels if lv.solver != "gn"), default=0.0)
    chunked_away = max(0.0, batch - levers.batch_chunk_records) if levers.batch_chunk_records > 0 else 0.0
    level_records = max((lv.records for s in steps for lv in s.levels), default=0.0)
    cache_b = GBUFFER_B_PER_RECORD * level_records if cached(level_records, levers.gbuffer_cache_mb) else 0.0
    default_cache_b = GBUFFER_B_PER_RECORD * level_records if cached(level_records, DEFAULT_CACHE_MB) else 0.0
    records_b = RSS_B_PER_RECORD * step_records - default_cache_b + cache_b
    if gpu and levers.records_on == "host":  # the device keeps the cache and one decoding chunk at a time
        records_b = min(records_b, cache_b + min(level_records, DECODE_CHUNK_RECORDS) * DECODE_CHUNK_B_PER_RECORD)
    batch_b = RSS_B_PER_BATCH_RECORD * batch - CHUNK_SAVED_B_PER_RECORD * chunked_away
    peak = (records_b + batch_b + RSS_B_PER_TEXEL * final_resolution ** 2) / 2**20
    gn_extra = GN_RSS_CHUNK_MB + GN_RSS_B_PER_TEXEL * final_resolution ** 2 / 2**20
    if any(lv.solver == "gn" for s in steps for lv in s.levels):
        peak += gn_extra
    elif uncertainty:
        peak = max(peak, peak - batch_b / 2**20 + gn_extra)
    if uncertainty:
        for s in steps:
            top = s.levels[-1] if s.levels else None
            if top is not None and top.frames:
                sit = seconds_per_iteration(top.records, top.resolution, device, "gn", levers, top.records)
                fit_min += sit
                fit_max += sit
    if not gpu:
        peak += RSS_BASE_MB
    return Estimate(ray, setup, fit_min, fit_max, peak, tuple(levels), "cuda" if gpu else "cpu")
