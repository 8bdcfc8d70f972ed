"""One method's scores on one scene as types: the schema of RUN/scores.json (and of results.json's methods).

`MethodScores` (the file) holds the held-out evaluation (`EvalMeans`, one `FrameScore` a val frame, as
in the eval report), the texture measures against the ground truth (`TextureMeasures`: `TextureScores`,
`LeakageSet`, `SharpnessSet`, `ThinEvidenceScores`, from `scoring.score_textures`) and what the fit cost.
`to_json()` writes exactly the layout scores.json has always had (same keys, order, values; a
non-finite number — an infinite PSNR, a correlation with a constant signal — is written null);
`from_json()` / `read()` accept those files (null reads back as nan where the value is a number, as
None where None is a value) and raise `InputError` naming the file and the key on a malformed one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from polarface.errors import InputError
from polarface.eval.textures import LeakageScores, SharpnessScores, TextureScores
from polarface.io.eval_scores import EvalMeans, FrameScore
from polarface.io.json_file import read_json_object
from polarface.io.json_reader import DICT, FLOAT, INT, LIST, STR, JsonReader


def finite_json(x):
    """x with every non-finite float replaced by None (how the benchmark's JSON files write them)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite_json(v) for v in x]
    return x


def _num(r: JsonReader, k: str) -> float:
    """A number that may have been non-finite (written null): null reads as nan."""
    v = r.get(k, FLOAT, nullable=True)
    return math.nan if v is None else v


def _texture_scores(r: JsonReader) -> TextureScores:
    return TextureScores(covered_fraction=_num(r, "covered_fraction"), albedo_psnr=_num(r, "albedo_psnr"),
                         albedo_mean_rel_error=_num(r, "albedo_mean_rel_error"),
                         normal_mean_deg=_num(r, "normal_mean_deg"), normal_median_deg=_num(r, "normal_median_deg"),
                         gain_rel_error=_num(r, "gain_rel_error"), gain_correlation=_num(r, "gain_correlation"),
                         roughness_blend_error=r.get("roughness_blend_error", FLOAT, nullable=True))


def _leakage(r: JsonReader) -> LeakageScores:
    return LeakageScores(correlation=_num(r, "correlation"), slope=_num(r, "slope"), texels=r.get("texels", INT))


def _sharpness(r: JsonReader) -> SharpnessScores:
    return SharpnessScores(energy_ratio=_num(r, "energy_ratio"), band_rel_error=_num(r, "band_rel_error"),
                           texels=r.get("texels", INT))


@dataclass(frozen=True)
class LeakageSet:
    """How much of three ground-truth signals shows up in the albedo's error (`eval.textures.leakage`)."""

    gain: LeakageScores  # the specular gain k_s, all frequencies
    gain_detail: LeakageScores  # k_s, detail band (σ = scoring.LEAK_SIGMA texels), the truth's own albedo detail controlled
    normal_detail: LeakageScores  # the true normal map's n_z, detail band, controlled likewise

    def to_json(self) -> dict:
        return {"gain": self.gain.to_json(), "gain_detail": self.gain_detail.to_json(),
                "normal_detail": self.normal_detail.to_json()}

    @classmethod
    def _read(cls, r: JsonReader) -> LeakageSet:
        return cls(**{k: _leakage(r.sub(k)) for k in ("gain", "gain_detail", "normal_detail") if r.get(k, DICT) is not None})


@dataclass(frozen=True)
class SharpnessSet:
    """The finest band of three recovered maps against the truth's (`eval.textures.sharpness`)."""

    albedo: SharpnessScores  # the diffuse albedo
    normal: SharpnessScores  # the normal map's tangent x, y
    gain: SharpnessScores  # the specular gain

    def to_json(self) -> dict:
        return {"albedo": self.albedo.to_json(), "normal": self.normal.to_json(), "gain": self.gain.to_json()}

    @classmethod
    def _read(cls, r: JsonReader) -> SharpnessSet:
        return cls(**{k: _sharpness(r.sub(k)) for k in ("albedo", "normal", "gain") if r.get(k, DICT) is not None})


@dataclass(frozen=True)
class ThinEvidenceScores:
    """The texels the full method had too little evidence for (filled from their chart)."""

    texels: int  # texels at the run's resolution
    albedo_psnr: float  # dB, linear albedo, peak 1
    normal_mean_deg: float  # degrees, mean angle to the true normal

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def _read(cls, r: JsonReader) -> ThinEvidenceScores:
        return cls(texels=r.get("texels", INT), albedo_psnr=_num(r, "albedo_psnr"),
                   normal_mean_deg=_num(r, "normal_mean_deg"))


@dataclass(frozen=True)
class TextureMeasures:
    """A run's maps against the scene's ground truth over the shared coverage mask (`scoring.score_textures`);
    its keys are written at the top level of scores.json."""

    textures: TextureScores  # `eval.textures.compare_textures`
    albedo_psnr_scaled: float  # dB, albedo PSNR after the best per-channel gain
    leakage: LeakageSet
    sharpness: SharpnessSet
    own_covered_fraction: float | None  # 0..1, of the run's own coverage.png; None: it has none
    thin_evidence: ThinEvidenceScores | None  # None: no thin-evidence texels (or no mask given)

    def to_json(self) -> dict:
        return {"textures": self.textures.to_json(), "albedo_psnr_scaled": self.albedo_psnr_scaled,
                "leakage": self.leakage.to_json(), "sharpness": self.sharpness.to_json(),
                "own_covered_fraction": self.own_covered_fraction,
                "thin_evidence": None if self.thin_evidence is None else self.thin_evidence.to_json()}

    @classmethod
    def _read(cls, r: JsonReader) -> TextureMeasures:
        for k in ("textures", "leakage", "sharpness"):
            r.get(k, DICT)
        thin = r.get("thin_evidence", DICT, nullable=True)
        return cls(textures=_texture_scores(r.sub("textures")), albedo_psnr_scaled=_num(r, "albedo_psnr_scaled"),
                   leakage=LeakageSet._read(r.sub("leakage")), sharpness=SharpnessSet._read(r.sub("sharpness")),
                   own_covered_fraction=r.get("own_covered_fraction", FLOAT, nullable=True),
                   thin_evidence=None if thin is None else ThinEvidenceScores._read(r.sub("thin_evidence")))


@dataclass(frozen=True)
class MethodScores:
    """RUN/scores.json: one method (variant or baseline) on one scene, as the runner measured it."""

    key: dict  # what identifies the method's run (runner._method_key); the scores are reused while it is unchanged
    scoring: int  # scoring.SCORING when measured (another version is recomputed)
    method: str  # the method's name (suites: a variant or a baseline)
    kind: str  # "variant" | "baseline"
    description: str  # one line: what the method is
    held_out: EvalMeans  # the eval report's means over the val frames
    lpips_reason: str | None  # why LPIPS is null (None: computed)
    frames: list[FrameScore]  # the eval report's frames
    measures: TextureMeasures  # the maps against the ground truth
    eval_seconds: float  # s, evaluation and texture scoring
    fit_seconds: float | None  # s, the reconstruction's last session (metrics.json) or the baseline's projection
    peak_rss_mb: float | None  # MB, the reconstruction's peak RSS (metrics.json); None for a baseline
    roughness_blend: float | None  # the fitted α (metrics.json); None for a baseline
    records: list[int] = field(default_factory=list)  # records of each step (metrics.json); [] for a baseline

    def to_json(self) -> dict:
        return finite_json({
            "key": self.key, "scoring": self.scoring, "method": self.method, "kind": self.kind,
            "description": self.description, "held_out": self.held_out.to_json(nonfinite_null=True),
            "lpips_reason": self.lpips_reason, "frames": [f.to_json(nonfinite_null=True) for f in self.frames],
            **self.measures.to_json(), "eval_seconds": self.eval_seconds, "fit_seconds": self.fit_seconds,
            "peak_rss_mb": self.peak_rss_mb, "roughness_blend": self.roughness_blend, "records": list(self.records)})

    @classmethod
    def from_json(cls, d: Any, path: str | Path = "<scores>") -> MethodScores:
        """From the JSON object of a scores.json (or a method of results.json); `path` names it in errors."""
        r = JsonReader(d, path, "")
        records = r.get("records", LIST)
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in records):
            raise InputError(path, "holds something other than integers", key="records", expected="a list of integers")
        r.get("held_out", DICT)
        return cls(key=r.get("key", DICT), scoring=r.get("scoring", INT), method=r.get("method", STR),
                   kind=r.get("kind", STR), description=r.get("description", STR),
                   held_out=EvalMeans.from_json(r.d["held_out"], path, "held_out", nonfinite_null=True),
                   lpips_reason=r.get("lpips_reason", STR, nullable=True),
                   frames=[FrameScore.from_json(f.d, path, f.where, nonfinite_null=True) for f in r.items("frames")],
                   measures=TextureMeasures._read(r), eval_seconds=r.get("eval_seconds", FLOAT),
                   fit_seconds=r.get("fit_seconds", FLOAT, nullable=True),
                   peak_rss_mb=r.get("peak_rss_mb", FLOAT, nullable=True),
                   roughness_blend=r.get("roughness_blend", FLOAT, nullable=True), records=records)

    @classmethod
    def read(cls, path: str | Path) -> MethodScores:
        """RUN/scores.json; InputError if missing, not JSON or malformed."""
        path = Path(path)
        return cls.from_json(read_json_object(path, "a method's scores.json (python -m benchmarks.quality)"), path)

