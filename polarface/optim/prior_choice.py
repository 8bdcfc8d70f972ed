"""Choosing the evidence prior's weight from the capture itself (``--evidence-prior auto``, solver gn).

The weight that serves a capture depends on its noise (docs/benchmarks.md, "The evidence prior's weight"):
on noisy 8-bit frames a texel seen once fits that frame's noise and a strong prior (0.1) helps every
map, on noise-free renders the same prior only biases the detail and 0.01 is best. Nothing in the
records tells noise from texture detail beforehand (an image high-pass does not: strong pores read as
noise), but held-out frames do: noise is independent from frame to frame, detail is not.

At every level (before its own fit), every `HELD_EVERY`-th of the level's frames is held out; the level is
fitted on the others with each candidate weight in turn, each from the level's start, and the weight
whose maps predict the held-out frames' records best (the level's weighted L1, eq. (6)) is the one the
level then fits all its frames with, from its start again.
A texel seen only by held-out frames stays at its starting value under every candidate and does not
tell them apart; texels seen by a held-out frame and one or two others are the ones that decide.
Every level chooses: on the benchmark heads the strong prior helps at the coarse levels too (W = 0.1 at
every level against a choice at the last level only; docs/benchmarks.md).

A candidate is one weight for every map or a pair (`W/Wn`): the normal map's own weight. auto's path
(`AUTO_CHOICES`) raises the normal map's first: one look at a texel cannot tell an albedo change from a tilt,
and on the noise-free head holding the tilt (0.01/0.1) beats both 0.01 and 0.1 on the held-out frames, while a
strong prior on the albedo and gain there blurs their true detail and pushes α off the truth.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import torch

from polarface.geometry.gbuffer import FrameTable, GBuffer, MeshTensors
from polarface.optim.fit import LevelData

Weights = tuple[float, float]  # (the weight of the albedo, ambient and gain maps' prior, the normal map's)
# --evidence-prior auto: a path from weak to strong — all maps at 0.01 (best on the noise-free synthetic capture),
# the normal map alone at 0.1 (best on the noise-free head: a strong prior on the albedo and gain pushes α off), all
# at 0.1 (best on the noisiest and shortest captures); docs/benchmarks.md
AUTO_CHOICES: tuple[float | Weights, ...] = (0.01, (0.01, 0.1), 0.1)
HELD_EVERY = 5  # one frame in this many is held out while choosing
MIN_FRAMES = HELD_EVERY  # fewer of a level's frames: nothing to hold out, the strongest candidate is taken
# (a capture that short has every texel seen a few times at most: the case the strong prior is for)


@dataclass
class PriorChoice:
    """What a level chose: the weight it fitted all its frames with and, per candidate, the held-out loss
    (empty where the level had too few frames to hold any out: then the strongest candidate)."""

    weight: float  # the albedo, ambient and gain maps'
    held_out_loss: dict[str, float] = field(default_factory=dict)  # candidate (`weight_key`) -> loss
    held_frames: int = 0
    passes: int = 0  # Gauss-Newton passes spent choosing (each over the training frames' records)
    normal_weight: float | None = None  # the normal map's (None: `weight`)

    def __post_init__(self):
        if self.normal_weight is None:
            self.normal_weight = self.weight

    @property
    def key(self) -> str:
        return weight_key((self.weight, self.normal_weight))

    def to_json(self) -> dict:
        return {"weight": self.weight, "normal_weight": self.normal_weight, "held_out_loss": dict(self.held_out_loss),
                "held_frames": self.held_frames, "passes": self.passes}

    @classmethod
    def from_json(cls, d: dict) -> "PriorChoice":
        return cls(float(d["weight"]), {str(k): float(v) for k, v in d["held_out_loss"].items()},
                   int(d["held_frames"]), int(d["passes"]), float(d.get("normal_weight", d["weight"])))


def as_weights(c: float | Sequence[float]) -> Weights:
    """A candidate as (maps, normal): one number is both."""
    if isinstance(c, (int, float)):
        return float(c), float(c)
    a, n = c
    return float(a), float(n)


def parse_weights(text: str) -> float | Weights:
    """`W` (every map) or `W/Wn` (the normal map's Wn, the others' W); ValueError otherwise."""
    parts = text.strip().split("/")
    if len(parts) > 2 or not all(p.strip() for p in parts):
        raise ValueError(f"expected W or W/Wn, got {text!r}")
    vals = [float(p) for p in parts]
    if any(not v >= 0.0 or v == float("inf") for v in vals):
        raise ValueError(f"expected weights >= 0, got {text!r}")
    return vals[0] if len(vals) == 1 or vals[0] == vals[1] else (vals[0], vals[1])


def split_frames(n_frames: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Positions (in `LevelData.frame_ids`) of the training and the held-out frames: every `HELD_EVERY`-th
    from the middle of the first group of `HELD_EVERY`, so held frames lie between training ones in a
    video's order; None for fewer than `MIN_FRAMES` frames (too few to spare any)."""
    if n_frames < MIN_FRAMES:
        return None
    pos = torch.arange(n_frames)
    held = pos % HELD_EVERY == HELD_EVERY // 2
    return pos[~held], pos[held]


def frame_chunks(data: LevelData, positions: torch.Tensor, mesh: MeshTensors, frames: FrameTable,
                 chunk: int) -> Iterator[GBuffer]:
    """The decoded records of the frames at `positions`, in pieces of at most `chunk` records (a frame's
    records are contiguous in `data`)."""
    for p in positions.tolist():
        s, c = int(data.starts[p]), int(data.counts[p])
        for a in range(s, s + c, chunk):
            yield data.decoded_range(a, min(s + c, a + chunk), mesh, frames)


def record_count(data: LevelData, positions: torch.Tensor) -> int:
    return int(data.counts[positions].sum())


def weight_key(c: float | Sequence[float]) -> str:
    """How a candidate is written: `0.1`, or `0.01/0.1` where the normal map's weight differs."""
    a, n = as_weights(c)
    return f"{a:g}" if a == n else f"{a:g}/{n:g}"
