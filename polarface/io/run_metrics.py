"""RUN_DIR/metrics.json as types: what `polarface reconstruct` measured of a run (the schema of that file).

`RunMetrics` (the file) holds one `StepMetrics` per step of the fit (diffuse, then specular), each holding
one `LevelMetrics` per texture level, plus `ViewsMetrics` (frames per texel at the last level) and
`EvidenceMetrics` (evidence inside the UV charts). `to_json()` writes exactly the layout metrics.json has
always had (same keys, nesting and values; a key whose optional value is None is left out, as the
writer always did); `from_json()` / `read()` accept every file written so far (keys added later are
optional: missing, they read as None) and raise `InputError` naming the file and the key on a malformed one.
The reconstruction keeps the steps so far in its checkpoint in the same JSON form (`StepMetrics.to_json`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from polarface.errors import InputError
from polarface.io.json_file import read_json_object
from polarface.io.json_reader import BOOL, DICT, FLOAT, INT, LIST, STR, JsonReader


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


@dataclass
class LevelMetrics:
    """One texture level of one step (`optim.fit.LevelResult` plus the process's peak RSS)."""

    resolution: int  # texels along a side of the maps at this level
    iterations: int  # Adam iterations run at this level (this session and earlier ones)
    seconds: float  # s, wall time of the level's fit (this session)
    final_loss: float  # mean weighted L1 loss of the last convergence window
    first_loss: float  # mean weighted L1 loss of the first convergence window
    converged: bool  # stopped by the convergence test (else by max_iterations)
    records: int  # records (pixels) kept at this level
    frames: int  # frames with a record kept at this level
    touched_texels: int  # texels some record touches
    peak_rss_mb: float  # MB (2**20 bytes), peak RSS of the process when the level ended
    loss_history: list[float] | None = None  # loss of every iteration, rounded to 7 digits; None: written before 2026-12-16
    # solver gn with --evidence-prior auto: {"weight": chosen, "held_out_loss": {candidate:
    # loss}, "held_frames": n, "passes": n} (polarface.optim.prior_choice); None: no choice was made
    evidence_prior: dict | None = None

    def to_json(self) -> dict:
        d = {"resolution": self.resolution, "iterations": self.iterations, "seconds": self.seconds,
             "final_loss": self.final_loss, "first_loss": self.first_loss, "converged": self.converged,
             "records": self.records, "frames": self.frames, "touched_texels": self.touched_texels,
             "loss_history": self.loss_history, "peak_rss_mb": self.peak_rss_mb, "evidence_prior": self.evidence_prior}
        return _drop_none(d)

    @classmethod
    def _read(cls, r: JsonReader) -> LevelMetrics:
        return cls(resolution=r.get("resolution", INT), iterations=r.get("iterations", INT),
                   seconds=r.get("seconds", FLOAT), final_loss=r.get("final_loss", FLOAT),
                   first_loss=r.get("first_loss", FLOAT), converged=r.get("converged", BOOL),
                   records=r.get("records", INT), frames=r.get("frames", INT),
                   touched_texels=r.get("touched_texels", INT), peak_rss_mb=r.get("peak_rss_mb", FLOAT),
                   loss_history=r.numbers("loss_history", optional=True),
                   evidence_prior=_prior_choice(r))


def _prior_choice(r: JsonReader) -> dict | None:
    """A level's `evidence_prior` object, its values checked (None where it is missing)."""
    if r.get("evidence_prior", DICT, optional=True) is None:
        return None
    c = r.sub("evidence_prior")
    losses = c.sub("held_out_loss")
    for k in losses.d:
        losses.get(k, FLOAT)
    out = {"weight": c.get("weight", FLOAT)}
    if c.get("normal_weight", FLOAT, optional=True) is not None:  # written since the normal map has its own weight
        out["normal_weight"] = c.d["normal_weight"]
    return out | {"held_out_loss": dict(losses.d), "held_frames": c.get("held_frames", INT), "passes": c.get("passes", INT)}


def _solver_choice(r: JsonReader) -> dict | None:
    """`solver_choice` (--solver auto), its values checked (None where it is missing)."""
    if r.get("solver_choice", DICT, optional=True) is None:
        return None
    c = r.sub("solver_choice")
    if c.get("solver", STR) not in ("adam", "gn"):
        raise InputError(r.path, f"is {c.d['solver']!r:.40}", key=c.key("solver"), expected="'adam' or 'gn'")
    return {"solver": c.d["solver"], "median_views": c.get("median_views", FLOAT, nullable=True),
            "few_views_below": c.get("few_views_below", INT), "reason": c.get("reason", STR)}


@dataclass
class ViewsMetrics:
    """Of the texels some training frame sees at a step's last level (`optim.fit.LevelData.views`).
    All None (written `{}`): the level had no view counts; only `texels_seen` (0): no texel was seen."""

    texels_seen: int | None = None  # texels seen by at least one frame
    median_views: float | None = None  # median number of frames that see such a texel
    share_1_2_views: float | None = None  # 0..1, share of them seen by only one or two frames
    # 0..1, share of them seen by fewer than `normal_min_views` frames, whose normal kept its level's
    # starting value (None: the option was off)
    share_normal_fixed: float | None = None

    def to_json(self) -> dict:
        return _drop_none({"texels_seen": self.texels_seen, "median_views": self.median_views,
                           "share_1_2_views": self.share_1_2_views, "share_normal_fixed": self.share_normal_fixed})

    @classmethod
    def _read(cls, r: JsonReader) -> ViewsMetrics:
        return cls(texels_seen=r.get("texels_seen", INT, optional=True),
                   median_views=r.get("median_views", FLOAT, optional=True),
                   share_1_2_views=r.get("share_1_2_views", FLOAT, optional=True),
                   share_normal_fixed=r.get("share_normal_fixed", FLOAT, optional=True))


@dataclass
class StepMetrics:
    """One step of the fit (`optim.phases`: "diffuse" on the cross-polarized frames, then "specular")."""

    name: str  # the step: "diffuse" or "specular"
    frames: int  # training frames of the step
    records: int  # records (pixels) ray cast for the step
    record_bytes: int  # bytes, the records' size in memory
    ray_cast_seconds: float  # s, building the records (ray casting, or reading them from cache/records/)
    levels: list[LevelMetrics] = field(default_factory=list)  # the levels fitted so far, coarse to fine
    clipped_pixels: int | None = None  # pixels at the sensor's clip level (dropped unless drop_clipped is off); None: before 2026-12-17
    views: ViewsMetrics | None = None  # frames per texel at the last level; None: not fitted yet, or an older file
    seconds: float | None = None  # s, wall time of the step (this session); None while the step runs (checkpoints)

    def to_json(self) -> dict:
        d: dict = {"name": self.name, "frames": self.frames, "records": self.records}
        if self.clipped_pixels is not None:
            d["clipped_pixels"] = self.clipped_pixels
        d.update(record_bytes=self.record_bytes, ray_cast_seconds=self.ray_cast_seconds,
                 levels=[lv.to_json() for lv in self.levels])
        if self.views is not None:
            d["views"] = self.views.to_json()
        if self.seconds is not None:
            d["seconds"] = self.seconds
        return d

    @classmethod
    def from_json(cls, d: Any, path: str | Path = "<metrics>", where: str = "") -> StepMetrics:
        r = JsonReader(d, path, where)
        return cls(name=r.get("name", STR), frames=r.get("frames", INT), records=r.get("records", INT),
                   record_bytes=r.get("record_bytes", INT), ray_cast_seconds=r.get("ray_cast_seconds", FLOAT),
                   levels=[LevelMetrics._read(lv) for lv in r.items("levels")],
                   clipped_pixels=r.get("clipped_pixels", INT, optional=True),
                   views=ViewsMetrics._read(r.sub("views")) if r.get("views", DICT, optional=True) is not None else None,
                   seconds=r.get("seconds", FLOAT, optional=True))


@dataclass
class EvidenceMetrics:
    """The per-texel evidence (sum of W at the final level) inside the UV charts (docs/reconstruction.md)."""

    chart_texels: int  # texels inside the UV charts at the final resolution
    filled_texels: int  # texels filled from their chart (too little evidence, fill_unseen)
    seen_share: float | None = None  # 0..1, share of chart texels with at least coverage_min_evidence; None: no evidence map
    median_evidence: float | None = None  # median evidence of the chart texels; None: no evidence map

    def to_json(self) -> dict:
        return _drop_none({"chart_texels": self.chart_texels, "seen_share": self.seen_share,
                           "median_evidence": self.median_evidence, "filled_texels": self.filled_texels})

    @classmethod
    def _read(cls, r: JsonReader) -> EvidenceMetrics:
        return cls(chart_texels=r.get("chart_texels", INT), filled_texels=r.get("filled_texels", INT),
                   seen_share=r.get("seen_share", FLOAT, optional=True),
                   median_evidence=r.get("median_evidence", FLOAT, optional=True))


@dataclass
class RunMetrics:
    """RUN_DIR/metrics.json: written last by `polarface reconstruct`, before DONE."""

    steps: list[StepMetrics]  # key "phases": the steps, in the order they ran
    seconds_this_session: float  # s, wall time of the last reconstruct session (a resumed run: since the resume)
    peak_rss_mb: float  # MB (2**20 bytes), peak RSS of the process
    cuda_peak_mb: float | None  # MB, peak CUDA memory allocated; None (written null) on the CPU
    device: str  # the torch device, "cpu" or "cuda[:N]"
    texture_resolution: int  # texels along a side of the final maps
    total_iterations: int  # iterations of all steps and levels, all sessions
    roughness_blend: float  # the fitted α (D = α D_12 + (1 − α) D_48), as in material.json
    diffuse_scale_parallel: list[float]  # the fitted s per RGB channel, as in material.json
    evidence: EvidenceMetrics | None = None  # None: written before 2026-12-17
    warnings: list[str] | None = None  # one line each (a very short capture, ...); None (key left out): none
    # per frame index: [g] (fit_exposure "gain") or [r, g, b] ("gain_wb"), 1 for frames no step used; None: off
    frame_gain: list | None = None
    records: dict = field(default_factory=dict)  # always {} (a key kept for the format)
    memory_budget_mb: float | None = None  # MB, the run's --memory-budget; None (key left out): none given
    # --solver auto: what it chose and why (`optim.solver_choice.SolverChoice.to_json`); None (key left out): the
    # solver was given
    solver_choice: dict | None = None

    def to_json(self) -> dict:
        d: dict = {"phases": [s.to_json() for s in self.steps], "records": self.records}
        if self.evidence is not None:
            d["evidence"] = self.evidence.to_json()
        if self.warnings is not None:
            d["warnings"] = self.warnings
        d.update(seconds_this_session=self.seconds_this_session, peak_rss_mb=self.peak_rss_mb,
                 cuda_peak_mb=self.cuda_peak_mb, device=self.device, texture_resolution=self.texture_resolution,
                 total_iterations=self.total_iterations, roughness_blend=self.roughness_blend,
                 diffuse_scale_parallel=self.diffuse_scale_parallel)
        if self.frame_gain is not None:
            d["frame_gain"] = self.frame_gain
        if self.memory_budget_mb is not None:
            d["memory_budget_mb"] = self.memory_budget_mb
        if self.solver_choice is not None:
            d["solver_choice"] = self.solver_choice
        return d

    @classmethod
    def from_json(cls, d: Any, path: str | Path = "<metrics>") -> RunMetrics:
        """From the JSON object of a metrics.json; `path` names it in errors."""
        r = JsonReader(d, path, "")
        warnings = r.strings("warnings", optional=True)
        return cls(
            steps=[StepMetrics.from_json(s, path, f"phases[{i}]") for i, s in enumerate(r.get("phases", LIST))],
            seconds_this_session=r.get("seconds_this_session", FLOAT), peak_rss_mb=r.get("peak_rss_mb", FLOAT),
            cuda_peak_mb=r.get("cuda_peak_mb", FLOAT, nullable=True), device=r.get("device", STR),
            texture_resolution=r.get("texture_resolution", INT), total_iterations=r.get("total_iterations", INT),
            roughness_blend=r.get("roughness_blend", FLOAT),
            diffuse_scale_parallel=r.numbers("diffuse_scale_parallel"),
            evidence=EvidenceMetrics._read(r.sub("evidence")) if r.get("evidence", DICT, optional=True) is not None else None,
            warnings=warnings, frame_gain=r.get("frame_gain", LIST, optional=True),
            records=r.get("records", DICT, optional=True) or {},
            memory_budget_mb=r.get("memory_budget_mb", FLOAT, optional=True),
            solver_choice=_solver_choice(r))

    @classmethod
    def read(cls, path: str | Path) -> RunMetrics:
        """RUN_DIR/metrics.json (or any path to one); InputError if missing, not JSON or malformed."""
        path = Path(path)
        return cls.from_json(read_json_object(path, "a run's metrics.json (polarface reconstruct)"), path)
