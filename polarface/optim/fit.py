"""The fitting loop for one coarse-to-fine level: gather a batch of frames' records, decode, render,
weighted L1 against the targets, Adam step, projection. Both phases and every level run this loop;
they differ only in data (records, trainable variables, resolution)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from polarface.config import FitConfig
from polarface.geometry.gbuffer import (
    GBUFFER_BYTES_PER_RECORD,
    FrameTable,
    GBuffer,
    MeshTensors,
    decode,
)
from polarface.geometry.records import Records
from polarface.optim.batch_loss import batch_loss, resolve_backend
from polarface.optim.losses import l1_toward_zero, total_variation
from polarface.optim.lowpass import penalty as normal_lowpass
from polarface.optim.params import FitVariables
from polarface.optim.phases import Phase
from polarface.optim.weights import observation_weight, usable_at_level
from polarface.progress import progress as progress_bar
from polarface.textures.splat import nearest_texel, texel_weights
from polarface.textures.texture_set import TEXTURE_NAMES


class FitInterrupted(Exception):
    """Raised when `stop_after_iterations` is reached (used to test resuming)."""


@dataclass
class LevelData:
    """The records a level uses (weight can be > 0), grouped by frame, and the texels they touch."""

    records: Records
    frame_ids: torch.Tensor  # (K,) frames with records at this level
    starts: torch.Tensor  # (K,) first record of each frame
    counts: torch.Tensor  # (K,)
    evidence: torch.Tensor  # (R,R) float: sum of W over the records' bilinear taps on each texel
    views: torch.Tensor | None = None  # (R,R) int32: frames with a record whose nearest texel it is (count_views)
    gbuffer: GBuffer | None = None  # all records decoded, when they fit cfg.gbuffer_cache_mb

    @property
    def touched(self) -> torch.Tensor:
        """(R,R) bool: texels some record's lookup reaches with non-zero weight."""
        return self.evidence > 0

    def normal_free(self, min_views: int) -> torch.Tensor | None:
        """(R,R) bool: the texels whose normal trains at this level — seen by at least `min_views` of its
        frames (`FitConfig.normal_min_views`); None when every texel's may (`min_views` 0). With a
        co-located flash, a frame gives a texel one shading value per channel: albedo and a tilt toward
        the light trade against each other exactly, and only three or more view directions separate them."""
        if min_views <= 0:
            return None
        if self.views is None:
            raise ValueError("normal_min_views needs the level's views: level_data(..., count_views=True)")
        return self.views >= min_views

    def batch(self, which: torch.Tensor, mesh: MeshTensors, frames: FrameTable) -> GBuffer:
        """The decoded records of the frames at positions `which` (from the cache, or decoded now). A
        frame's records are contiguous, so records kept on the host (`FitConfig.records_on`) are copied
        to the mesh's device frame by frame, slices of pinned memory, without a gather on the host."""
        spans = [(int(s), int(s) + int(c)) for s, c in zip(self.starts[which], self.counts[which])]
        if self.gbuffer is not None:
            dev = self.gbuffer.uv.device
            return self.gbuffer.select(torch.cat([torch.arange(a, b, device=dev) for a, b in spans]))
        dev = mesh.positions.device
        parts = [self.records.slice(a, b).to(dev, non_blocking=True) for a, b in spans]
        return decode(Records.cat(parts) if len(parts) != 1 else parts[0], mesh, frames)

    def decoded_range(self, start: int, stop: int, mesh: MeshTensors, frames: FrameTable) -> GBuffer:
        """The decoded records start … stop − 1 (from the cache, or copied to the mesh's device and decoded)."""
        if self.gbuffer is not None:
            return self.gbuffer.select(torch.arange(start, stop, device=self.gbuffer.uv.device))
        return decode(self.records.slice(start, stop).to(mesh.positions.device, non_blocking=True), mesh, frames)


LEVEL_CHUNK_RECORDS = 1 << 19  # level_data decodes this many records at a time: its transient memory
# (the G-buffer and the decoding's intermediates, ~0.5 kB a record) is a level's setup peak


def texel_tile_key(records: Records, mesh: MeshTensors, resolution: int, tile: int = 16) -> torch.Tensor:
    """(N,) int64: the texel a record's uv falls in at `resolution`, numbered tile by tile (tile x tile
    texels, tiles row-major). Sorting a frame's records by it makes consecutive records read and write
    neighbouring texels (cache-friendly gathers and scatters); sums over a batch are unchanged up to
    rounding."""
    r = resolution
    keys = []
    for s in range(0, len(records), LEVEL_CHUNK_RECORDS):
        part = records.slice(s, min(len(records), s + LEVEL_CHUNK_RECORDS)).to(mesh.uvs.device)
        b1, b2 = part.barycentrics(mesh.uvs.dtype)
        f = mesh.faces[part.tri.long()]
        uv = mesh.uvs[f[:, 0]] * (1.0 - b1 - b2)[:, None] + mesh.uvs[f[:, 1]] * b1[:, None] + mesh.uvs[f[:, 2]] * b2[:, None]
        keys.append(uv_tile_key(uv, r, tile).to(records.device))
    return torch.cat(keys) if keys else torch.zeros(0, dtype=torch.long, device=records.device)


def uv_tile_key(uv: torch.Tensor, resolution: int, tile: int = 16) -> torch.Tensor:
    """`texel_tile_key` of texture coordinates uv (N, 2)."""
    r = resolution
    x = (uv[:, 0] * r).long().clamp(0, r - 1)
    y = ((1.0 - uv[:, 1]) * r).long().clamp(0, r - 1)
    tiles_x = (r + tile - 1) // tile
    return ((y // tile) * tiles_x + x // tile) * (tile * tile) + (y % tile) * tile + x % tile


def level_data(records: Records, resolution: int, mip_selection: bool, mesh: MeshTensors,
               frames: FrameTable, cache_mb: float = 0.0, count_views: bool = False) -> LevelData:
    """The level's records (weight can be > 0) sorted by frame and, within a frame, by texel tile
    (`texel_tile_key`), their per-texel evidence, and — when they fit in `cache_mb` — their decoded
    G-buffer, so iterations skip decoding. `count_views`: also the frames that see each texel (`views`).
    The records stay where they are (`FitConfig.records_on`: on the host they are pinned when the mesh
    is on a GPU); decoding, the evidence, the views and the cache are on the mesh's device."""
    dev = mesh.positions.device
    keep = usable_at_level(records.log2_footprint, resolution, mip_selection)
    rec = records.select(torch.nonzero(keep, as_tuple=True)[0])
    frame = rec.frame_ids()
    key = texel_tile_key(rec, mesh, resolution)
    order = torch.argsort(frame * (int(key.max()) + 1 if len(key) else 1) + key, stable=True)
    rec = rec.select(order)
    if rec.device.type == "cpu" and dev.type == "cuda":
        rec = rec.pin_memory()
    ids, counts = torch.unique_consecutive(frame[order], return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    evidence = torch.zeros(resolution, resolution, dtype=torch.float32, device=dev)
    pairs_seen = []  # count_views: each chunk's distinct (frame, nearest texel) pairs
    keep_decoded = len(rec) * GBUFFER_BYTES_PER_RECORD <= cache_mb * 2**20
    parts = []
    chunk = LEVEL_CHUNK_RECORDS
    for s in range(0, len(rec), chunk):
        part = rec.slice(s, min(len(rec), s + chunk)).to(dev, non_blocking=True)
        gb = decode(part, mesh, frames)
        w = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, resolution, mip_selection)
        evidence += texel_weights(gb.uv, w, resolution)
        if count_views:
            tex = nearest_texel(gb.uv, resolution)[w.reshape(-1) > 0]
            fr = part.frame_ids()[w.reshape(-1) > 0]
            pairs_seen.append(torch.unique(fr * (resolution * resolution) + tex))
        if keep_decoded:
            parts.append(gb)
    views = None
    if count_views:  # views: the distinct (frame, texel) pairs of the whole level, so a texel counts a frame once
        views = torch.zeros(resolution * resolution, dtype=torch.int32, device=dev)
        if pairs_seen:
            pairs = torch.unique(torch.cat(pairs_seen))
            views.index_add_(0, pairs % (resolution * resolution), torch.ones_like(pairs, dtype=torch.int32))
    cached = (GBuffer.cat(parts) if len(parts) > 1 else parts[0]) if keep_decoded and parts else None
    return LevelData(rec, ids, starts, counts, evidence,
                     views.view(resolution, resolution) if count_views else None, cached)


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
    final_loss: float  # mean loss of the last convergence window
    first_loss: float  # mean loss of the first convergence window
    converged: bool
    records: int
    frames: int
    touched_texels: int
    loss_history: list[float] = field(default_factory=list)  # the loss of every iteration (report's curves)
    # solver gn, --evidence-prior auto: the level's weight chosen (`prior_choice.PriorChoice.to_json`)
    evidence_prior: dict | None = None


def converged(history: list[float], cfg: FitConfig) -> bool:
    s = cfg.schedule
    t = len(history)
    if t < max(s.min_iterations, 2 * s.window):
        return False
    last = sum(history[-s.window:]) / s.window
    prev = sum(history[-2 * s.window:-s.window]) / s.window
    return (prev - last) < s.rel_tol * abs(prev)


def batch_backward(variables: FitVariables, gb: GBuffer, light_rgb: torch.Tensor, cfg: FitConfig, resolution: int,
                   backend: str, ambient_trains: bool) -> torch.Tensor:
    """One batch's loss (eq. 6; plus the ambient map's TV and L1 when it trains), its gradients added to the
    variables' `.grad`; returns the loss, detached. With `FitConfig.batch_chunk_records` > 0 the batch goes
    through the loss and backward in chunks of that many records, each chunk's mean weighted by its share
    of the batch's records: the same loss and gradients up to rounding, with one chunk's autograd graph
    alive at a time instead of the whole batch's (measured on the CPU: ~254 B saved a record chunked away,
    docs/benchmarks.md "Memory budget")."""
    n = len(gb)
    step = cfg.batch_chunk_records if 0 < cfg.batch_chunk_records < n else max(n, 1)
    total = None
    for s in range(0, max(n, 1), step):  # the variables' derived tensors afresh for each chunk's graph
        part = gb if step >= n else gb.slice(s, min(n, s + step))
        material = variables.material(cfg.lobe_exponents, cfg.lobes_normalized, cfg.f0, cfg.use_fresnel)
        loss = batch_loss(variables.textures(), part, material, variables.lighting(light_rgb), resolution,
                          mip_selection=cfg.coarse_to_fine, filtering=cfg.filtering, backend=backend,
                          gain=variables.frame_gain(part.frame))
        if step < n:
            loss = loss * (len(part) / n)
        if ambient_trains and s == 0:
            ka = variables.tensors["ambient"]
            loss = loss + cfg.ambient_tv_weight * total_variation(ka) + cfg.ambient_l1_weight * l1_toward_zero(ka)
        loss.backward()
        total = loss.detach() if total is None else total + loss.detach()
    return total


def fit_level(variables: FitVariables, phase: Phase, data: LevelData, mesh: MeshTensors, frames: FrameTable,
              light_rgb: torch.Tensor, cfg: FitConfig, resolution: int, *, state: LevelState, seed: int,
              checkpoint=None, stop_check=None, stop_requested=None, progress: bool = True,
              desc: str = "") -> LevelResult:
    """Optimize the phase's variables at one level until convergence or max_iterations.

    checkpoint(state) is called every cfg.checkpoint_minutes; stop_check() is called after every
    iteration and may raise FitInterrupted. stop_requested() is asked after every iteration: when it
    returns True, a checkpoint is written and FitInterrupted raised (a clean stop)."""
    sched = cfg.schedule
    params = variables.set_trainable(phase.trainable)
    opt = torch.optim.Adam(params, lr=sched.lr0)
    if state.optimizer is not None:
        opt.load_state_dict(state.optimizer)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(seed)
    if state.generator is not None:
        gen.set_state(state.generator)
    cover = data.touched.to(variables.tensors["diffuse_albedo"].dtype)
    free = data.normal_free(cfg.normal_min_views) if "normal" in phase.trainable else None
    normal_cover = cover if free is None else cover * free.to(cover.dtype)
    backend = resolve_backend(cfg.backend, cover.device)
    n_frames = len(data.frame_ids)
    t0 = time.perf_counter()
    last_ckpt = time.monotonic()
    bar = progress_bar(total=sched.max_iterations, initial=state.iteration, desc=desc, unit="it", enabled=progress)
    done = converged(state.history, cfg)
    while not done and state.iteration < sched.max_iterations and n_frames > 0:
        t = state.iteration
        for g in opt.param_groups:
            g["lr"] = sched.lr0 * 10.0 ** (-sched.lr_decay * t)
        which = torch.randperm(n_frames, generator=gen)[: sched.batch_frames]
        gb = data.batch(which.to(data.starts.device), mesh, frames)
        opt.zero_grad(set_to_none=True)
        loss = batch_backward(variables, gb, light_rgb, cfg, resolution, backend, "ambient" in phase.trainable)
        if cfg.normal_lowpass > 0 and "normal" in phase.trainable:  # the normal map's low-pass penalty (lowpass.py)
            penalty = normal_lowpass(variables.tensors["normal"], cover, cfg.normal_lowpass)
            penalty.backward()
            loss = loss + penalty.detach()
        with torch.no_grad():
            for k in phase.trainable:  # texels no record touches keep their value (normals: too few views)
                if k in TEXTURE_NAMES and variables.tensors[k].grad is not None:
                    variables.tensors[k].grad.mul_(normal_cover if k == "normal" else cover)
        opt.step()
        variables.project()
        if "frame_gain" in phase.trainable:
            variables.fix_gain_mean(data.frame_ids)
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(f"loss became {value} at iteration {t} of level {resolution}")
        state.history.append(value)
        state.iteration += 1
        bar.update(1)
        if t % 10 == 0:
            bar.set_postfix(loss=f"{value:.5f}")
        done = converged(state.history, cfg)
        if stop_check is not None:  # may raise FitInterrupted, as if killed before the next checkpoint
            stop_check()
        state.optimizer, state.generator = None, None
        if stop_requested is not None and stop_requested():
            if checkpoint is not None:
                state.optimizer, state.generator = opt.state_dict(), gen.get_state()
                checkpoint(state)
            bar.close()
            raise FitInterrupted(f"stop requested after iteration {state.iteration} of level {resolution}")
        if checkpoint is not None and time.monotonic() - last_ckpt >= 60.0 * cfg.checkpoint_minutes:
            state.optimizer, state.generator = opt.state_dict(), gen.get_state()
            checkpoint(state)
            last_ckpt = time.monotonic()
    if state.history:
        bar.set_postfix_str(f"loss {state.history[-1]:.5f}, {'converged' if done else 'at max iterations'}")
    bar.close()
    last = state.history[-sched.window:] or [float("nan")]
    first = state.history[:sched.window] or [float("nan")]
    return LevelResult(resolution, state.iteration, time.perf_counter() - t0, sum(last) / len(last),
                       sum(first) / len(first), done, len(data.records), n_frames, int(data.touched.sum()),
                       [round(v, 7) for v in state.history])
