"""`--solver auto` (the CLI's default): the paper's Adam, or — on a capture whose texels are seen by few
frames — damped Gauss-Newton with the settings measured best for such captures.

The choice is made once a run, after the first step's ray cast, from the median number of that step's
frames that see a texel at its last level (the figure `metrics.json` reports as `median_views`, counted
the same way: `optim.fit.level_data(..., count_views=True)`). Below `FEW_VIEWS` it is `gn` with
`--fit-diffuse-falloff --normal-min-views 3 --evidence-prior auto` on the fast backend where that runs.
Measured (docs/benchmarks.md, "`--solver auto`"): on issue 10's head captures (median 1-2 views) this
configuration meets every criterion there — maps at or above the delighting baselines and the flat normal
map, held-out views better — where Adam's normal maps are worse than flat; on the tiny synthetic capture
(median 4) Adam's normals and specular gain are the better ones (0.32° against gn's 0.65°, gain
correlation 0.96 against 0.64), so Adam stays there.

Options given beside `--solver auto` are kept: a nonzero `--normal-min-views` or an `--evidence-prior`
other than the default replace the few-views settings' own. `--fit-exposure` needs Adam (gn fits no
per-frame gains), so with it auto is always Adam.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from polarface.config import FitConfig
from polarface.optim.prior_choice import AUTO_CHOICES

FEW_VIEWS = 3  # median views per texel below this: gn with the few-views settings
FEW_VIEWS_NORMAL_MIN_VIEWS = 3
_DEFAULT = FitConfig()


@dataclass(frozen=True)
class SolverChoice:
    """What `--solver auto` chose, and from what (metrics.json `solver_choice`)."""

    solver: str  # "adam" | "gn"
    median_views: float | None  # the first step's, at its last level (None: not needed, see `reason`)
    reason: str

    def to_json(self) -> dict:
        return {"solver": self.solver, "median_views": self.median_views, "few_views_below": FEW_VIEWS,
                "reason": self.reason}

    @classmethod
    def from_json(cls, d: dict) -> "SolverChoice":
        if not isinstance(d, dict) or d.get("solver") not in ("adam", "gn"):
            raise ValueError(f"solver_choice: expected {{'solver': 'adam' or 'gn', ...}}, got {d!r}")
        mv = d.get("median_views")
        return cls(str(d["solver"]), None if mv is None else float(mv), str(d.get("reason", "")))


def needs_views(cfg: FitConfig) -> bool:
    """Whether `cfg`'s solver is still to be chosen from the capture's views."""
    return cfg.solver == "auto" and cfg.fit_exposure == "off"


def choose(cfg: FitConfig, median_views: float | None) -> SolverChoice:
    """The choice for `cfg` (solver "auto"), given the first step's median views per texel at its last level."""
    if cfg.fit_exposure != "off":
        return SolverChoice("adam", None, f"--fit-exposure {cfg.fit_exposure} needs adam")
    if median_views is None:
        return SolverChoice("adam", None, "no texel seen at the last level")
    if median_views < FEW_VIEWS:
        return SolverChoice("gn", median_views, f"the median texel is seen by {median_views:g} frame(s), fewer than "
                            f"{FEW_VIEWS}: gn with the few-views settings")
    return SolverChoice("adam", median_views, f"the median texel is seen by {median_views:g} frames "
                        f"(at least {FEW_VIEWS}): the paper's adam")


def few_views_config(cfg: FitConfig) -> FitConfig:
    """`cfg` with gn and the few-views settings (those `cfg` sets itself kept, see the module docstring)."""
    prior_default = (cfg.evidence_prior == _DEFAULT.evidence_prior and cfg.evidence_prior_normal is None
                     and not cfg.evidence_prior_choices)
    return replace(cfg, solver="gn", fit_diffuse_falloff=True,
                   normal_min_views=cfg.normal_min_views or FEW_VIEWS_NORMAL_MIN_VIEWS,
                   evidence_prior_choices=AUTO_CHOICES if prior_default else cfg.evidence_prior_choices,
                   backend="fast")  # numba's kernels on the CPU; the reference elsewhere (`batch_loss.resolve_backend`)


def is_few_views_config(cfg: FitConfig) -> bool:
    """Whether `cfg` fits with gn and (at least) the few-views settings' kinds of help: the fall-off, held normals
    and a chosen prior weight."""
    return (cfg.solver == "gn" and cfg.fit_diffuse_falloff and cfg.normal_min_views > 0
            and bool(cfg.evidence_prior_choices))


def resolved(cfg: FitConfig, choice: SolverChoice) -> FitConfig:
    """The configuration the run fits with: `cfg` as given where its solver is not auto."""
    if cfg.solver != "auto":
        return cfg
    return few_views_config(cfg) if choice.solver == "gn" else replace(cfg, solver="adam")
