"""Typed, frozen configuration of a reconstruction, with named presets. Building a config never
touches the disk; the resolved config is saved into every run directory (config.json)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace


class UnknownConfigKey(ValueError):
    """`FitConfig.from_json` met a key this version does not have (a newer polarface's option, a typo)."""

    def __init__(self, key: str):
        super().__init__(f"unknown key {key} (this polarface does not have that option; was the file written by a "
                         "newer version?)")
        self.key = key


class BadConfigValue(ValueError):
    """`FitConfig.from_json` met a value of the wrong kind under a key it checks."""

    def __init__(self, key: str, expected: str, got):
        super().__init__(f"got {got!r}")
        self.key, self.expected = key, expected


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _prior_candidate(c):
    """One entry of evidence_prior_choices: a number, or [W, Wn] (a JSON list, or a tuple from a
    checkpoint's config), read as a tuple."""
    if _is_number(c):
        return c
    if isinstance(c, (list, tuple)) and len(c) == 2 and all(_is_number(x) for x in c):
        return tuple(c)
    raise BadConfigValue("evidence_prior_choices", "a weight or a pair [W, Wn] of weights for each candidate", c)


@dataclass(frozen=True)
class ScheduleConfig:
    """Coarse-to-fine levels and the per-level stopping rule (shared by both phases)."""

    levels: tuple[int, ...] = (512, 1024, 2048, 4096)
    max_iterations: int = 3000  # per level
    min_iterations: int = 300  # per level, before the convergence rule may stop it
    window: int = 100  # convergence: compare the mean loss of the last two windows ...
    rel_tol: float = 2e-3  # ... stop when it fell by less than this fraction
    lr0: float = 1e-3  # Adam learning rate at the start of every level
    lr_decay: float = 1e-3  # lr = lr0 * 10^(-lr_decay * t), t the iteration within the level
    batch_frames: int = 4
    # --solver gn: full passes over the level's records (each one iteration), stopping when the level's
    # loss fell by less than gn_rel_tol over the last accepted step, or after gn_iterations
    gn_iterations: int = 40
    gn_rel_tol: float = 1e-3
    gn_coarse_rel_tol: float = 0.0  # the levels before the last stop at this instead (0: gn_rel_tol)
    # --evidence-prior auto: the candidates' fits while choosing stop at this (0: the level's own tolerance).
    # Only the choice comes of them (the level then fits again from its start): measured, 1e-2 made the same
    # choices on every benchmark capture in 25-37 % less time on the heads, but flipped one on the tests' tiny capture,
    # whose levels end after a few passes (docs/benchmarks.md), so it is not the default
    gn_choice_rel_tol: float = 0.0


@dataclass(frozen=True)
class FitConfig:
    preset: str = "paper"
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    resolution: int = 4096  # final texture resolution (the last level)
    seed: int = 0
    device: str = "cpu"
    filtering: str = "trilinear"  # texture lookups while fitting: "trilinear" (mip-mapped) or "bilinear"
    # "adam": the paper's stochastic Adam on 4-frame batches; "gn": damped Gauss-Newton, full passes
    # (polarface.optim.gauss_newton); "auto" (`polarface reconstruct`'s default): one of them chosen after the
    # ray cast from the capture's views per texel (polarface.optim.solver_choice), the choice in metrics.json
    solver: str = "adam"
    # solver gn: weight of the evidence prior (polarface.optim.gauss_newton.Prior), relative to the median
    # texel's curvature; 0 fits the paper's loss alone
    evidence_prior: float = 0.01
    # solver gn: the normal map's weight where it differs (`--evidence-prior W/Wn`); None: evidence_prior
    evidence_prior_normal: float | None = None
    # solver gn: a texel seen by V < this many of a level's frames has its evidence prior × this / max(V, 1)
    # (polarface.optim.gauss_newton.Prior.views_scale): one or two looks fit those frames' noise. 0: off
    evidence_prior_views: float = 0.0
    # solver gn: candidate weights of the evidence prior, each one number (every map) or a pair (the albedo,
    # ambient and gain maps', the normal map's); where given, every level chooses among them by held-out frames
    # (polarface.optim.prior_choice; `--evidence-prior auto`) and `evidence_prior[_normal]` are unused.
    # Empty: `evidence_prior` everywhere
    evidence_prior_choices: tuple[float | tuple[float, float], ...] = ()
    backend: str = "reference"  # batch loss: "reference" (render + autograd) or "fast" (fused numba kernel, CPU)
    gbuffer_cache_mb: float = 2048.0  # keep a level's records decoded (~113 B each) when they fit in this
    # Memory (docs/reconstruction.md, "Memory budget"): the peak the plan must fit in, MB (0: the free
    # memory alone); the plan sets the three levers below, in this order, until its estimate fits
    memory_budget_mb: float = 0.0
    # an Adam batch's loss and backward in chunks of at most this many records, the gradients summed
    # (the same gradient up to rounding; the autograd graph of one chunk at a time); 0: the whole batch
    batch_chunk_records: int = 0
    # where the records live while fitting: "device" (with the maps) or "host" (CPU memory, pinned on a
    # GPU; each batch's or pass chunk's records copied to the device as it is used). Same on the CPU
    records_on: str = "device"
    silhouette_band: int = 3  # pixels this close to the mesh outline are not used
    ambient_tv_weight: float = 0.05  # total variation on k_a (mean absolute finite difference)
    ambient_l1_weight: float = 0.01  # L1 of k_a toward zero
    init_albedo: float = 0.5
    init_gain: float = 0.3
    init_roughness_blend: float = 0.5
    lobe_exponents: tuple[float, float] = (12.0, 48.0)
    lobes_normalized: bool = True
    f0: float = 0.04
    checkpoint_minutes: float = 10.0
    dilation_texels: int = 8  # textures are extended this far past UV-chart borders
    coverage_min_evidence: float = 2.0  # coverage.png: texels with at least this sum of W at the last level
    drop_clipped: bool = True  # pixels with a channel at the top code value are not used (their truth is higher)
    fill_unseen: bool = True  # texels below coverage_min_evidence filled from their chart's seen texels (pull-push)
    # Per-frame exposure (and white balance) for phones that cannot lock them: "off" (the paper), "gain"
    # (one linear gain per training frame) or "gain_wb" (one per frame and channel); mean 1 per step.
    fit_exposure: str = "off"
    # Fit the diffuse angular fall-off: β in f_d = (1 − β)·eq. (4) + β·k_d/π, one global trained with the
    # diffuse maps (issue 10: a world whose diffuse is not eq. (4)'s); False keeps the paper's β = 0
    fit_diffuse_falloff: bool = False
    # A texel that fewer than this many of a step's frames see keeps the normal its level started from
    # (flat at the first level): with one co-located flash, one or two views cannot tell a tilt from
    # albedo (issue 10, finding 3). 0: every seen texel's normal trains (as before)
    normal_min_views: int = 0
    # Weight of the penalty ½·mean over covered texels of |B * n_xy|², B a Gaussian blur of σ = 1/64 of the
    # UV square (polarface.optim.lowpass; issue 10: the mesh carries the low frequencies, the normal map the
    # detail); 0: off (as before)
    normal_lowpass: float = 0.0
    # textures/uncertainty.exr (polarface.optim.uncertainty): one Gauss-Newton pass a step at its last
    # level. "auto": where the final resolution is at most 2048 (the pass holds R² × (P(P+1)/2 + P + PG)
    # floats × 4/3 for the pyramid: ~1.2 GB at 2048², ~5 GB at 4096²); "on"; "off"
    uncertainty: str = "auto"
    # Ablations (the paper's Figs. 8-10): all True/False/"all" = the full method.
    use_attenuation: bool = True  # False: M = 1
    use_fresnel: bool = True  # False: no Fresnel factors in any term
    two_step: bool = True  # False: one joint step over all maps and both polarizations
    coarse_to_fine: bool = True  # False: finest level only, W = n.w (no mip selection)
    frame_kinds: str = "all"  # "all" | "photo" | "video"

    def levels(self) -> tuple[int, ...]:
        """The texture resolutions actually fitted: the schedule's levels scaled so the last is
        `resolution` (or just `resolution` without coarse-to-fine)."""
        if not self.coarse_to_fine:
            return (self.resolution,)
        top = self.schedule.levels[-1]
        return tuple(max(4, r * self.resolution // top) for r in self.schedule.levels)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "FitConfig":
        """The configuration `to_json` wrote; keys added since read as their defaults. A key this version
        does not know (a newer polarface's, or a typo) is a ValueError naming it."""
        d = dict(d)
        for known, obj, where in ((cls, d, ""), (ScheduleConfig, d.get("schedule", {}), "schedule.")):
            unknown = sorted(set(obj) - {f.name for f in fields(known)}) if isinstance(obj, dict) else []
            if unknown:
                raise UnknownConfigKey(where + unknown[0])
        sched = ScheduleConfig(**{k: tuple(v) if k == "levels" else v for k, v in d.pop("schedule").items()})
        d["lobe_exponents"] = tuple(d["lobe_exponents"])
        if "evidence_prior_choices" in d:
            d["evidence_prior_choices"] = tuple(_prior_candidate(c) for c in d["evidence_prior_choices"])
        if d.get("evidence_prior_normal") is not None and not _is_number(d["evidence_prior_normal"]):
            raise BadConfigValue("evidence_prior_normal", "a weight or null", d["evidence_prior_normal"])
        return cls(schedule=sched, **d)

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2)


PRESETS: dict[str, FitConfig] = {
    # The paper's schedule: 512 -> 4096, Adam lr0 = 1e-3 restarted per level, batches of 4 frames.
    "paper": FitConfig(preset="paper"),
    # CPU work on small captures: three levels ending at 1024, faster learning rate, shorter levels.
    "fast": FitConfig(preset="fast", resolution=1024,
                      schedule=ScheduleConfig(levels=(256, 512, 1024), max_iterations=600, min_iterations=150,
                                              window=50, rel_tol=3e-3, lr0=5e-3, lr_decay=1e-3)),
    # Tests and the demo on the tiny synthetic capture.
    "smoke": FitConfig(preset="smoke", resolution=256,
                       schedule=ScheduleConfig(levels=(64, 128, 256), max_iterations=800, min_iterations=300,
                                               window=100, rel_tol=1e-3, lr0=1e-2, lr_decay=1.5e-3)),
}


ABLATIONS = {
    "full": {},
    "no_attenuation": {"use_attenuation": False},
    "no_fresnel": {"use_fresnel": False},
    "joint": {"two_step": False},
    # the paper's Fig. 10 ablation: the finest level directly, every record looked up there (bilinear)
    "finest_only": {"coarse_to_fine": False, "filtering": "bilinear"},
    # the same with this project's default trilinear lookups, which keep coarse-footprint records on the
    # coarse mip levels of the finest texture (a mip selection of their own)
    "finest_only_trilinear": {"coarse_to_fine": False},
    "video_only": {"frame_kinds": "video"},
    "photo_only": {"frame_kinds": "photo"},
}


def make_config(preset: str = "paper", **overrides) -> FitConfig:
    """A preset with overrides; schedule fields may be given flat (e.g. max_iterations=100)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return with_overrides(PRESETS[preset], overrides)


def with_overrides(cfg: FitConfig, overrides: dict | None) -> FitConfig:
    """cfg with FitConfig fields replaced; ScheduleConfig fields may be given flat (max_iterations=100)."""
    if not overrides:
        return cfg
    sched_names = {f.name for f in fields(ScheduleConfig)}
    sched = {k: v for k, v in overrides.items() if k in sched_names}
    rest = {k: v for k, v in overrides.items() if k not in sched_names}
    if sched:
        cfg = replace(cfg, schedule=replace(cfg.schedule, **sched))
    return replace(cfg, **rest)
