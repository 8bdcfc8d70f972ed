"""The fitting loop for one coarse-to-fine level: gather a batch of frames' records, decode, render,
weighted L1 against the targets, Adam step, projection. Both phases and every level run this loop;
they differ only in data (records, trainable variables, resolution)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from tqdm import tqdm

from polarface.config import FitConfig
from polarface.geometry.gbuffer import FrameTable, MeshTensors, decode
from polarface.geometry.records import Records
from polarface.optim.losses import l1_toward_zero, total_variation, weighted_l1
from polarface.optim.params import TEXTURE_NAMES, FitVariables
from polarface.optim.phases import Phase
from polarface.optim.weights import observation_weight, usable_at_level
from polarface.render import render


class FitInterrupted(Exception):
    """Raised when `stop_after_iterations` is reached (used to test resuming)."""


@dataclass
class LevelData:
    """The records a level uses (weight can be > 0), grouped by frame, and the texels they touch."""

    records: Records
    frame_ids: torch.Tensor  # (K,) frames with records at this level
    starts: torch.Tensor  # (K,) first record of each frame
    counts: torch.Tensor  # (K,)
    coverage: torch.Tensor  # (R,R) bool: texels that a record's bilinear lookup touches

    def batch(self, which: torch.Tensor) -> Records:
        idx = torch.cat([torch.arange(int(s), int(s) + int(c), device=self.records.tri.device)
                         for s, c in zip(self.starts[which], self.counts[which])])
        return self.records.select(idx)


def texel_coverage(uv: torch.Tensor, resolution: int) -> torch.Tensor:
    """(R,R) bool of the texels the bilinear lookups at uv (N,2) touch (row 0 = v = 1)."""
    r = resolution
    cov = torch.zeros(r * r, dtype=torch.bool, device=uv.device)
    x = uv[:, 0] * r - 0.5
    y = (1.0 - uv[:, 1]) * r - 0.5
    x0, y0 = torch.floor(x).long(), torch.floor(y).long()
    for dx in (0, 1):
        for dy in (0, 1):
            xi = (x0 + dx).clamp(0, r - 1)
            yi = (y0 + dy).clamp(0, r - 1)
            cov[yi * r + xi] = True
    return cov.view(r, r)


def level_data(records: Records, resolution: int, mip_selection: bool, mesh: MeshTensors,
               frames: FrameTable) -> LevelData:
    keep = usable_at_level(records.log2_footprint, resolution, mip_selection)
    rec = records.select(torch.nonzero(keep, as_tuple=True)[0])
    frame = rec.frame.long() & 0xFFFF
    order = torch.argsort(frame, stable=True)
    rec = rec.select(order)
    ids, counts = torch.unique_consecutive(frame[order], return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    cov = torch.zeros(resolution, resolution, dtype=torch.bool, device=rec.tri.device)
    chunk = 1 << 21
    for s in range(0, len(rec), chunk):
        part = rec.select(torch.arange(s, min(len(rec), s + chunk), device=rec.tri.device))
        cov |= texel_coverage(decode(part, mesh, frames).uv, resolution)
    return LevelData(rec, ids, starts, counts, cov)


@dataclass
class LevelState:
    """Everything needed to continue a level exactly where it stopped."""

    iteration: int = 0
    history: list[float] = field(default_factory=list)
    optimizer: dict | None = None
    generator: torch.Tensor | None = None


@dataclass
class LevelResult:
    resolution: int
    iterations: int
    seconds: float
    final_loss: float
    converged: bool
    records: int
    frames: int
    covered_texels: int


def converged(history: list[float], cfg: FitConfig) -> bool:
    s = cfg.schedule
    t = len(history)
    if t < max(s.min_iterations, 2 * s.window):
        return False
    last = sum(history[-s.window:]) / s.window
    prev = sum(history[-2 * s.window:-s.window]) / s.window
    return (prev - last) < s.rel_tol * abs(prev)


def fit_level(variables: FitVariables, phase: Phase, data: LevelData, mesh: MeshTensors, frames: FrameTable,
              light_rgb: torch.Tensor, cfg: FitConfig, resolution: int, *, state: LevelState, seed: int,
              checkpoint=None, stop_check=None, progress: bool = True, desc: str = "") -> LevelResult:
    """Optimize the phase's variables at one level until convergence or max_iterations.

    checkpoint(state) is called every cfg.checkpoint_minutes; stop_check() is called after every
    iteration and may raise FitInterrupted."""
    sched = cfg.schedule
    params = variables.set_trainable(phase.trainable)
    opt = torch.optim.Adam(params, lr=sched.lr0)
    if state.optimizer is not None:
        opt.load_state_dict(state.optimizer)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(seed)
    if state.generator is not None:
        gen.set_state(state.generator)
    cover = data.coverage.to(variables.tensors["diffuse_albedo"].dtype)
    mip_sel = cfg.coarse_to_fine
    n_frames = len(data.frame_ids)
    t0 = time.perf_counter()
    last_ckpt = time.monotonic()
    bar = tqdm(total=sched.max_iterations, initial=state.iteration, desc=desc, unit="it", disable=not progress,
               leave=False, dynamic_ncols=True, mininterval=0.5)
    done = converged(state.history, cfg)
    while not done and state.iteration < sched.max_iterations and n_frames > 0:
        t = state.iteration
        for g in opt.param_groups:
            g["lr"] = sched.lr0 * 10.0 ** (-sched.lr_decay * t)
        which = torch.randperm(n_frames, generator=gen)[: sched.batch_frames]
        gb = decode(data.batch(which.to(data.starts.device)), mesh, frames)
        out = render(variables.textures(), gb,
                     variables.material(cfg.lobe_exponents, cfg.lobes_normalized, cfg.f0, cfg.use_fresnel),
                     variables.lighting(light_rgb), filtering=cfg.filtering)
        w = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, resolution, mip_sel)
        loss = weighted_l1(out.value, gb.target, w)
        if "ambient" in phase.trainable:
            ka = variables.tensors["ambient"]
            loss = loss + cfg.ambient_tv_weight * total_variation(ka) + cfg.ambient_l1_weight * l1_toward_zero(ka)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        with torch.no_grad():
            for k in phase.trainable:  # texels no record touches keep their value
                if k in TEXTURE_NAMES and variables.tensors[k].grad is not None:
                    variables.tensors[k].grad.mul_(cover)
        opt.step()
        variables.project()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(f"loss became {value} at iteration {t} of level {resolution}")
        state.history.append(value)
        state.iteration += 1
        bar.update(1)
        if t % 10 == 0:
            bar.set_postfix(loss=f"{value:.5f}")
        done = converged(state.history, cfg)
        state.optimizer, state.generator = None, None
        if checkpoint is not None and time.monotonic() - last_ckpt > 60.0 * cfg.checkpoint_minutes:
            state.optimizer, state.generator = opt.state_dict(), gen.get_state()
            checkpoint(state)
            last_ckpt = time.monotonic()
        if stop_check is not None:
            stop_check()
    bar.close()
    window = state.history[-sched.window:] or [float("nan")]
    return LevelResult(resolution, state.iteration, time.perf_counter() - t0, sum(window) / len(window),
                       done, len(data.records), n_frames, int(data.coverage.sum()))
