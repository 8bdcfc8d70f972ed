"""The plan of a reconstruction before any work: the automatic choices (`--device auto`, `--preset
auto`, `--resolution auto`) with their reasons, the frames and records of every step and level, the
estimated time and peak memory (`polarface.jobs.cost_model`) and what the run will write.

The records and footprints come from a sparse survey of the training frames
(`polarface.geometry.survey`, a few seconds even for a full-scale capture); which records a level
keeps is the fit's own rule (`usable_at_level`: mip level l < 1 at that resolution).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from polarface.config import PRESETS, FitConfig, make_config
from polarface.device import choose_device
from polarface.errors import InputError
from polarface.geometry.capture_geometry import Capture
from polarface.geometry.survey import FrameSurvey, survey_frames
from polarface.jobs import cost_model
from polarface.jobs.reconstruct import train_frames
from polarface.optim.phases import phases_for
from polarface.optim.prior_choice import AUTO_CHOICES, as_weights, split_frames, weight_key
from polarface.optim.solver_choice import FEW_VIEWS, few_views_config, needs_views
from polarface.optim.uncertainty import wanted as uncertainty_wanted
from polarface.optim.weights import usable_at_level

CPU_PRESET = "fast"  # --preset auto without a GPU
GPU_PRESET = "paper"  # --preset auto on a CUDA device
MIN_KEPT_FRACTION = 0.10  # --resolution auto: a level is supported when this share of a step's records ...
# ... and at least batch_frames frames (or all, if fewer) keep a weight (l < 1) there
#: an explicit --resolution is refused when the finest level of a step keeps less than this share of its
#: records: the fit there has next to nothing to go on (hours and GBs for a texture upsampled from below)
REFUSE_KEPT_FRACTION = 0.01
MEMORY_HEADROOM = 0.9  # refuse when the estimate exceeds this share of the free memory
CHUNK_STEP = 16384  # the memory lever's batch chunks: a multiple of this many records, at least one


@dataclass(frozen=True)
class Plan:
    cfg: FitConfig
    steps: tuple[cost_model.StepWork, ...]
    estimate: cost_model.Estimate
    choices: tuple[tuple[str, str, str], ...]  # (what, value, why)
    capture: Capture
    out: Path
    free_mb: float | None
    val_frames: int
    surveys: dict[int, FrameSurvey]  # every training frame
    levers: tuple[str, ...] = ()  # the memory levers the plan set to fit the limit, in words
    # --solver auto: the estimate were it to choose gn (`estimate` is adam's, its peak the larger of the two)
    estimate_gn: cost_model.Estimate | None = None

    @property
    def limit_mb(self) -> float | None:
        """The memory the run must fit in: --memory-budget, and MEMORY_HEADROOM of the free memory."""
        return memory_limit_mb(self.cfg.memory_budget_mb, self.free_mb)

    @property
    def fits_memory(self) -> bool:
        return self.limit_mb is None or self.estimate.peak_mb <= self.limit_mb

    def over_memory(self) -> str:
        """What the estimate exceeds, in words (for the refusal)."""
        free = None if self.free_mb is None else MEMORY_HEADROOM * self.free_mb
        where = "GPU" if self.estimate.device == "cuda" else "machine"
        if self.cfg.memory_budget_mb > 0 and (free is None or self.cfg.memory_budget_mb <= free):
            return f"--memory-budget {self.cfg.memory_budget_mb:,.0f} MB"
        return f"the free memory ({self.free_mb:,.0f} MB) of this {where}"


def memory_limit_mb(budget_mb: float, free_mb: float | None) -> float | None:
    limits = [x for x in (budget_mb if budget_mb > 0 else None,
                          None if free_mb is None else MEMORY_HEADROOM * free_mb) if x is not None]
    return min(limits) if limits else None


def cost(steps, cfg: FitConfig, device: str) -> cost_model.Estimate:
    """The cost model's estimate for `cfg` (its uncertainty pass and memory levers included)."""
    return cost_model.estimate(steps, cfg.resolution, device, uncertainty=uncertainty_wanted(cfg),
                               levers=cost_model.MemoryLevers.of(cfg))


def fit_memory(cfg: FitConfig, steps, device: str, limit_mb: float | None
               ) -> tuple[FitConfig, cost_model.Estimate, tuple[str, ...]]:
    """Set the memory levers, in this order, until the estimate fits `limit_mb` (or none is left): the
    decoded-record cache off; Adam's batches through the loss in chunks; on a GPU the records kept in host
    memory; no uncertainty pass (where it is `auto`). Each lever leaves the fit's results as they are
    (chunks: up to rounding) and costs time. Returns the config, its estimate and the levers set, in words."""
    est = cost(steps, cfg, device)
    said: list[str] = []
    if limit_mb is None or est.peak_mb <= limit_mb:
        return cfg, est, ()
    trials = []
    if cost_model.cached(max((lv.records for s in steps for lv in s.levels), default=0.0), cfg.gbuffer_cache_mb):
        trials.append(("the decoded-record cache off (each batch decoded again)", {"gbuffer_cache_mb": 0.0}))
    if cfg.solver != "gn" and cfg.batch_chunk_records == 0:
        trials.append(("chunk", {}))
    if device == "cuda" and cfg.records_on == "device":
        trials.append(("the records in host memory (copied to the GPU a batch at a time)", {"records_on": "host"}))
    if cfg.uncertainty == "auto" and uncertainty_wanted(cfg):
        trials.append(("no uncertainty.exr (--uncertainty on to insist)", {"uncertainty": "off"}))
    for _ in range(2):  # a lever that lowers nothing yet (another term is the peak) may after the next ones
        for what, change in list(trials):
            if what == "chunk":
                batch = max((lv.batch_records for s in steps for lv in s.levels), default=0.0)
                per = cost_model.CHUNK_SAVED_B_PER_RECORD / 2**20
                chunk = max(int((batch * per - (est.peak_mb - limit_mb)) / per) // CHUNK_STEP * CHUNK_STEP, CHUNK_STEP)
                if chunk >= batch:
                    continue
                what, change = f"batches through the loss in chunks of {chunk:,} records", {"batch_chunk_records": chunk}
            trial = replace(cfg, **change)
            trial_est = cost(steps, trial, device)
            if trial_est.peak_mb >= est.peak_mb:
                continue
            trials = [t for t in trials if t[1] != change and not (t[0] == "chunk" and "batch_chunk_records" in change)]
            cfg, est = trial, trial_est
            said.append(what)
            if est.peak_mb <= limit_mb:
                return cfg, est, tuple(said)
    return cfg, est, tuple(said)


def free_memory_mb(device: str) -> float | None:
    """Free memory where the run's tensors live: the GPU's, or the machine's available RAM (the
    smaller of /proc/meminfo's MemAvailable and a cgroup limit); None where it cannot be read."""
    if device.startswith("cuda"):
        try:
            return torch.cuda.mem_get_info(torch.device(device))[0] / 2**20
        except Exception:  # noqa: BLE001 - no CUDA: no figure
            return None
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = float(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = float(Path("/sys/fs/cgroup/memory.current").read_text())
        if limit != "max":
            free = (float(limit) - used) / 2**20
            avail = free if avail is None else min(avail, free)
    except (OSError, ValueError):
        pass
    return avail


def _kept(s: FrameSurvey, resolution: int, mip_selection: bool) -> float:
    if len(s.log2_footprint) == 0:
        return 0.0
    keep = usable_at_level(torch.from_numpy(s.log2_footprint), resolution, mip_selection)
    return float(keep.sum()) * s.weight


def choosing_share(cfg: FitConfig, frames: int) -> float:
    """--evidence-prior auto: the passes a level spends choosing, as a share of its own fit's — one fit per
    candidate on the training frames' share of the records (`optim.prior_choice`); 0 where nothing is chosen.
    (Each choice also takes one pass over all the records, which the estimate adds.)"""
    split = split_frames(frames) if cfg.solver == "gn" and cfg.evidence_prior_choices else None
    return 0.0 if split is None else len({as_weights(c) for c in cfg.evidence_prior_choices}) * len(split[0]) / frames


def steps_for(capture: Capture, cfg: FitConfig, surveys: dict[int, FrameSurvey]) -> tuple[cost_model.StepWork, ...]:
    """The frames and records of every step and level of `cfg` (records per level: the fit's rule)."""
    sched = cfg.schedule
    it_min = min(sched.max_iterations, max(sched.min_iterations, 2 * sched.window))
    steps = []
    for phase in phases_for(cfg):
        ids = train_frames(capture, cfg, phase.polarizations)
        total = sum(surveys[i].records for i in ids)
        levels = []
        for r in cfg.levels():
            kept = [k for k in (_kept(surveys[i], r, cfg.coarse_to_fine) for i in ids) if k > 0]
            n = len(kept)
            if cfg.solver == "gn":  # an iteration is a full pass; at least 3 (two accepted steps in a row)
                lo, hi = min(3, sched.gn_iterations), sched.gn_iterations
                share = choosing_share(cfg, n)  # + the choosing's fits and its one pass over all records
                lo, hi = (lo + math.ceil(share * lo) + 1, hi + math.ceil(share * hi) + 1) if share else (lo, hi)
                levels.append(cost_model.LevelWork(r, sum(kept), n, sum(kept), lo, hi, "gn"))
                continue
            batch = sum(kept) / n * min(sched.batch_frames, n) if n else 0.0
            levels.append(cost_model.LevelWork(r, sum(kept), n, batch, it_min, sched.max_iterations))
        steps.append(cost_model.StepWork(phase.name, len(ids), total, tuple(levels)))
    return tuple(steps)


def supported(steps: tuple[cost_model.StepWork, ...], batch_frames: int) -> bool:
    """Whether the finest level of every step keeps enough records (MIN_KEPT_FRACTION, batch_frames)."""
    for s in steps:
        top = s.levels[-1]
        if s.records <= 0 or top.records < MIN_KEPT_FRACTION * s.records or top.frames < min(batch_frames, s.frames):
            return False
    return True


def _share(steps, r: int | None = None) -> str:
    """How much of every step's records and frames keep a weight at the finest level (at r, if given)."""
    text = "; ".join(f"{s.name}: {100 * s.levels[-1].records / max(s.records, 1):.0f} % of the records, "
                     f"{s.levels[-1].frames} of {s.frames} frames" for s in steps)
    return text + (f" keep a weight at {r}" if r is not None else "")


def choose_resolution(capture: Capture, cfg: FitConfig, surveys: dict[int, FrameSurvey]) -> tuple[int, str]:
    """--resolution auto: the finest of the preset's resolution, /2, /4 ... that the pixel footprints
    support (see `supported`); also says how far finer they would go."""
    top = cfg.resolution
    floor = min(64, top)
    cands = []
    r = top
    while r >= floor:
        cands.append(r)
        r //= 2
    for r in cands:
        steps = steps_for(capture, replace(cfg, resolution=r), surveys)
        if supported(steps, cfg.schedule.batch_frames):
            finer = _finest_above(capture, cfg, surveys, r)
            why = f"auto: the capture's pixel footprints support it ({_share(steps, r)})"
            if r < top:
                coarser = steps_for(capture, replace(cfg, resolution=r * 2), surveys)
                why += f"; at {r * 2}: {_share(coarser)}"
                why += f" — too few (needs {100 * MIN_KEPT_FRACTION:.0f} % and {cfg.schedule.batch_frames} frames)"
            elif finer:
                why += (f"; the {cfg.preset} preset ends here, the footprints would support up to {finer} "
                        f"(--resolution {finer})")
            return r, why
    r = cands[-1]
    return r, (f"auto: no level from {top} down to {r} keeps {100 * MIN_KEPT_FRACTION:.0f} % of the records "
               f"({_share(steps_for(capture, replace(cfg, resolution=r), surveys), r)}); the frames see the mesh "
               f"from too far for a finer texture")


def _finest_above(capture: Capture, cfg: FitConfig, surveys: dict[int, FrameSurvey], r: int) -> int | None:
    """The finest of 2r, 4r ... (up to 16384) the footprints support, each level below it too; None if not 2r."""
    finer, up = None, r * 2
    while up <= 16384 and supported(steps_for(capture, replace(cfg, resolution=up), surveys), cfg.schedule.batch_frames):
        finer, up = up, up * 2
    return finer


def check_asked_resolution(plan: Plan) -> None:
    """An explicit --resolution whose finest level keeps fewer than REFUSE_KEPT_FRACTION of a step's records:
    one InputError saying what the capture supports (the preset's resolution, /2 ... or x2 ..., as auto)."""
    r = plan.cfg.resolution
    if all(s.records <= 0 or s.levels[-1].records >= REFUSE_KEPT_FRACTION * s.records for s in plan.steps):
        return
    base = replace(plan.cfg, resolution=PRESETS[plan.cfg.preset].resolution)
    best, _ = choose_resolution(plan.capture, base, plan.surveys)
    if supported(steps_for(plan.capture, replace(base, resolution=best), plan.surveys), base.schedule.batch_frames):
        best = _finest_above(plan.capture, base, plan.surveys, best) or best
        hint = f"--resolution {best}, the finest this capture supports, or auto"
    else:
        hint = f"--resolution auto ({best}; no level keeps {100 * MIN_KEPT_FRACTION:.0f} % of the records)"
    raise InputError("--resolution", f"{r} is finer than the frames can fill ({_share(plan.steps, r)}; "
                     f"under {100 * REFUSE_KEPT_FRACTION:.0f} %)", expected=hint)


def solver_auto(capture: Capture, cfg: FitConfig, steps, surveys: dict[int, FrameSurvey], device: str,
                limit_mb: float | None
                ) -> tuple[FitConfig, cost_model.Estimate, tuple[str, ...], str, cost_model.Estimate | None]:
    """--solver auto: the memory levers that fit either solver it may choose (after the ray cast,
    `optim.solver_choice`; each lever leaves the maps as they are), adam's estimate with the larger of the
    two peaks, what it will choose from, with gn's time, and gn's estimate."""
    cfg_a, est_a, said_a = fit_memory(cfg, steps, device, limit_mb)
    if not needs_views(cfg):
        return cfg_a, est_a, said_a, f"adam: --fit-exposure {cfg.fit_exposure} needs it", None
    g = few_views_config(cfg)
    cfg_g, _, said_g = fit_memory(g, steps_for(capture, g, surveys), device, limit_mb)
    cfg = replace(cfg_a, gbuffer_cache_mb=min(cfg_a.gbuffer_cache_mb, cfg_g.gbuffer_cache_mb),
                  records_on="host" if "host" in (cfg_a.records_on, cfg_g.records_on) else cfg_a.records_on,
                  uncertainty="off" if "off" in (cfg_a.uncertainty, cfg_g.uncertainty) else cfg_a.uncertainty)
    est = cost(steps, cfg, device)
    g = few_views_config(cfg)
    est_g = cost(steps_for(capture, g, surveys), g, device)
    why = (f"chosen after the ray cast: gn with --fit-diffuse-falloff --normal-min-views {g.normal_min_views} "
           f"--evidence-prior {'auto' if g.evidence_prior_choices == AUTO_CHOICES else 'as given'} where the median "
           f"texel is seen by fewer than {FEW_VIEWS} frames, else adam; the times below are adam's, gn's "
           f"~{span(est_g.seconds_min, est_g.seconds_max)}")
    if est_g.peak_mb > est.peak_mb:
        why += f"; the memory is gn's (adam's ~{_mb(est.peak_mb)})"
        est = replace(est, peak_mb=est_g.peak_mb)
    return cfg, est, tuple(dict.fromkeys(said_a + said_g)), why, est_g


def make_plan(capture: Capture, out: Path, *, preset: str = "auto", resolution: int | str = "auto",
              device: str = "auto", overrides: dict | None = None) -> Plan:
    """Resolve the auto choices, survey the capture, estimate the cost."""
    overrides = dict(overrides or {})
    dev, dev_why = choose_device(device)
    choices = [("device", dev, dev_why)]
    is_gpu = dev.startswith("cuda")
    if preset == "auto":
        preset = GPU_PRESET if is_gpu else CPU_PRESET
        p = PRESETS[preset]
        lv = ", ".join(str(x) for x in p.schedule.levels)
        pre_why = (f"auto: {'a GPU: the paper schedule' if is_gpu else 'no GPU: the CPU schedule'} "
                   f"(levels {lv}, {p.schedule.min_iterations}-{p.schedule.max_iterations} iterations a level)")
    else:
        pre_why = "as asked"
    cfg = make_config(preset, device=dev, **overrides)
    cams = {f.index: f.camera for f in capture.frames if f.split == "train"}
    surveys = {s.frame: s for s in survey_frames(capture.mesh, cams, silhouette_band=cfg.silhouette_band)}
    if preset != GPU_PRESET and not is_gpu and pre_why.startswith("auto"):
        paper = make_config(GPU_PRESET, device=dev, **overrides)
        r_paper, _ = choose_resolution(capture, paper, surveys) if resolution == "auto" else (int(resolution), "")
        paper = replace(paper, resolution=r_paper)
        est = cost_model.estimate(steps_for(capture, paper, surveys), paper.resolution, "cpu",
                                  uncertainty=uncertainty_wanted(paper))
        pre_why += f"; the paper schedule at {r_paper} would take ~{_dur(est.seconds_min)} to {_dur(est.seconds_max)} here"
    choices.append(("preset", preset, pre_why))
    if resolution == "auto":
        r, why = choose_resolution(capture, cfg, surveys)
    else:
        r, why = int(resolution), "as asked"
    cfg = replace(cfg, resolution=r)
    steps = steps_for(capture, cfg, surveys)
    if why == "as asked" and not supported(steps, cfg.schedule.batch_frames):
        why += (f"; note: too few records keep a weight at {r} ({_share(steps, r)}; needs "
                f"{100 * MIN_KEPT_FRACTION:.0f} % and {cfg.schedule.batch_frames} frames): --resolution auto picks "
                f"the finest level the capture supports")
    choices.append(("resolution", str(r), why))
    free = free_memory_mb(dev)
    kind, limit = "cuda" if is_gpu else "cpu", memory_limit_mb(cfg.memory_budget_mb, free)
    est_gn = None
    if cfg.solver == "auto":
        cfg, est, levers, why, est_gn = solver_auto(capture, cfg, steps, surveys, kind, limit)
        choices.append(("solver", "auto", why))
    else:
        cfg, est, levers = fit_memory(cfg, steps, kind, limit)
    val = sum(1 for f in capture.frames if f.split == "val")
    return Plan(cfg, steps, est, tuple(choices), capture, Path(out), free, val, surveys, levers, est_gn)


def memory_alternatives(plan: Plan) -> list[str]:
    """Options that would bring the estimate under the memory limit (`Plan.limit_mb`), each with its estimate
    (the memory levers set as they would be)."""
    limit = plan.limit_mb
    if limit is None:
        return []
    out = []
    r = plan.cfg.resolution // 2
    trials = []
    while r >= 64:
        trials.append((f"--resolution {r}", replace(plan.cfg, resolution=r)))
        r //= 2
    trials += [("--ablate video_only", replace(plan.cfg, frame_kinds="video")),
               ("--ablate photo_only", replace(plan.cfg, frame_kinds="photo"))]
    resolution_found = False
    for flag, cfg in trials:
        if resolution_found and flag.startswith("--resolution"):
            continue  # the finest resolution that fits is the one to name
        steps = steps_for(plan.capture, cfg, plan.surveys)
        if any(s.frames == 0 for s in steps):
            continue
        _, est, _ = fit_memory(cfg, steps, plan.estimate.device, limit)
        if est.peak_mb <= limit:
            out.append(f"{flag} (~{_mb(est.peak_mb)})")
            resolution_found = resolution_found or flag.startswith("--resolution")
    return out


def _dur(s: float) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def span(a: float, b: float) -> str:
    return _dur(a) if _dur(a) == _dur(b) else f"{_dur(a)} to {_dur(b)}"


def _mb(mb: float) -> str:
    return f"{mb / 1024:.1f} GB" if mb >= 1024 else f"{mb:.0f} MB"


def _its(cfg: FitConfig) -> str:
    s = cfg.schedule
    if cfg.solver == "gn":
        choose = (f"; --evidence-prior auto: each level first fits once per candidate weight "
                  f"({', '.join(weight_key(w) for w in cfg.evidence_prior_choices)}) on 4/5 of its frames"
                  if cfg.evidence_prior_choices else "")
        return (f"solver gn: 3-{s.gn_iterations} full passes a level (a level stops when an undamped step gains "
                f"less than {s.gn_rel_tol:g} of its loss){choose}")
    lo = min(s.max_iterations, max(s.min_iterations, 2 * s.window))
    return f"{lo} iterations a level" if lo == s.max_iterations else \
        f"{lo}-{s.max_iterations} iterations a level (a level stops when its loss settles)"


def format_plan(plan: Plan) -> str:
    cfg, est = plan.cfg, plan.estimate
    m = plan.capture.manifest
    sched = cfg.schedule
    lines = ["plan (an estimate: nothing has run yet)",
             (f"  capture     {m.path}: {len(m.frames)} frames ({plan.val_frames} held out), "
              f"mesh {plan.capture.mesh.n_faces:,} triangles")]
    for what, value, why in plan.choices:
        lines.append(f"  {what:<11s} {value} ({why})")
    batches = "" if cfg.solver == "gn" else f", batches of {sched.batch_frames} frames"
    lines.append(f"  levels      {' -> '.join(str(r) for r in cfg.levels())}, {_its(cfg)}{batches}")
    cost_of = {(name, c.resolution): c for name, c in est.levels}
    for s in plan.steps:
        lines.append(f"  step {s.name}: {s.frames} frames, ~{s.records:,.0f} records ({s.records * 24 / 2**20:.0f} MB)")
        for lv in s.levels:
            c = cost_of.get((s.name, lv.resolution))
            if c is None:
                lines.append(f"    {lv.resolution:>5d}²: no record keeps a weight (skipped)")
                continue
            lines.append(f"    {lv.resolution:>5d}²: {lv.frames} frames, ~{lv.records:,.0f} records, "
                         f"~{lv.batch_records:,.0f} {'a pass' if lv.solver == 'gn' else 'a batch'}, "
                         f"~{c.seconds_per_iteration:.2g} s/it: "
                         f"{span(c.seconds_min, c.seconds_max)}")
    lines.append(f"  time        ~{span(est.seconds_min, est.seconds_max)} on {est.device} "
                 f"(ray casting {_dur(est.ray_cast_s)}, setup {_dur(est.setup_s)}, fitting "
                 f"{span(est.fit_s_min, est.fit_s_max)})")
    free = "free: unknown" if plan.free_mb is None else f"free: {_mb(plan.free_mb)}"
    if cfg.memory_budget_mb > 0:
        free = f"budget {_mb(cfg.memory_budget_mb)}, {free}"
    what = "GPU memory" if est.device == "cuda" else "resident memory"
    lines.append(f"  memory      ~{_mb(est.peak_mb)} peak {what} ({free})")
    if plan.levers:
        lines.append(f"  to fit      {'; '.join(plan.levers)}")
    lines.append(f"  estimates   {cost_model.MODEL_SOURCE}")
    rec_mb = sum(s.records for s in plan.steps) * 24 / 2**20
    lines.append(f"  writes      {plan.out}/: textures/, material.json, mesh.obj, config.json, metrics.json, "
                 f"reconstruct.log, checkpoints/, cache/records/ (~{rec_mb:.0f} MB)")
    return "\n".join(lines)

