"""The held-out evaluation's results as types: the schema of `polarface evaluate`'s report.json.

`EvalReport` (the file, RUN_DIR/eval/report.json by default) holds one `FrameScore` per val frame and
`EvalMeans`: one `GroupMeans` per group of frames ("all", "cross", "parallel", "co-located", "novel";
a group without frames is left out of the file and reads as None). `to_json()` writes exactly the
layout the report has always had (same keys, order and values); `from_json()` / `read()` accept
every report written so far and raise `InputError` naming the file and the key on a malformed one.

A score that is not finite (the PSNR of identical images is +inf) is written as the string "inf"
("-inf", "nan") in the report; the quality benchmark's scores.json writes it as null instead
(`nonfinite_null=True`, read back as nan). LPIPS is null where its weights are not on the machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from polarface.errors import InputError
from polarface.io.json_file import read_json_object
from polarface.io.json_reader import DICT, INT, STR, JsonReader, is_number

REPORT_FORMAT = "polarface-eval/1"
GROUPS = ("all", "cross", "parallel", "co-located", "novel")  # the groups of EvalMeans, in the file's order
_NONFINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def score_json(v: float | None, nonfinite_null: bool = False) -> float | str | None:
    """A score as JSON writes it: a non-finite one as "inf" / "-inf" / "nan", or (nonfinite_null) null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None if nonfinite_null else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))
    return v


def _score(r: JsonReader, k: str, nonfinite_null: bool, *, nullable: bool = False) -> float | None:
    """A score written by `score_json`. nullable: null is a value (None: not computed), else null reads
    as nan where non-finite scores are written null."""
    expected = ("a number" + (" or null" if nullable or nonfinite_null else "")
                + ("" if nonfinite_null else ' or "inf"'))
    if k not in r.d:
        raise InputError(r.path, "missing", key=r.key(k), expected=expected)
    v = r.d[k]
    if is_number(v):
        return v
    if v is None and (nullable or nonfinite_null):
        return None if nullable else math.nan
    if isinstance(v, str) and v in _NONFINITE and not nonfinite_null:
        return _NONFINITE[v]
    raise InputError(r.path, f"is {type(v).__name__} {v!r:.40}", key=r.key(k), expected=expected)


@dataclass(frozen=True)
class FrameScore:
    """One held-out (val) frame: the metrics of its render against its image (`polarface.eval.metrics`), on
    display images sRGB(clip(linear, 0, 1)) over the pixels that see the mesh and lie in its mask."""

    name: str  # file_path as written in the manifest
    polarization: str  # "cross" | "parallel"
    kind: str  # "photo" | "video"
    light: str  # "co-located" | "novel"
    psnr: float  # dB, peak 1 (+inf: identical images)
    ssim: float  # 0..1, higher is better
    flip: float  # 0..1, lower is better
    lpips: float | None  # LPIPS-AlexNet, lower is better; None: its weights are not on the machine
    pixels: int = 0  # pixels compared

    def to_json(self, *, nonfinite_null: bool = False) -> dict:
        return {"name": self.name, "polarization": self.polarization, "kind": self.kind, "light": self.light,
                "psnr": score_json(self.psnr, nonfinite_null), "ssim": score_json(self.ssim, nonfinite_null),
                "flip": score_json(self.flip, nonfinite_null), "lpips": score_json(self.lpips, nonfinite_null),
                "pixels": self.pixels}

    @classmethod
    def from_json(cls, d: Any, path: str | Path, where: str, *, nonfinite_null: bool = False) -> FrameScore:
        r = JsonReader(d, path, where)
        return cls(name=r.get("name", STR), polarization=r.get("polarization", STR), kind=r.get("kind", STR),
                   light=r.get("light", STR), psnr=_score(r, "psnr", nonfinite_null),
                   ssim=_score(r, "ssim", nonfinite_null), flip=_score(r, "flip", nonfinite_null),
                   lpips=_score(r, "lpips", nonfinite_null, nullable=True), pixels=r.get("pixels", INT))


@dataclass(frozen=True)
class GroupMeans:
    """The means of the scores over the frames of one group (`FrameScore`'s units)."""

    frames: int  # frames in the group (at least 1)
    psnr: float  # dB
    ssim: float
    flip: float
    lpips: float | None  # None: one of the frames has none (no LPIPS weights)

    def to_json(self, *, nonfinite_null: bool = False) -> dict:
        return {"frames": self.frames, "psnr": score_json(self.psnr, nonfinite_null),
                "ssim": score_json(self.ssim, nonfinite_null), "flip": score_json(self.flip, nonfinite_null),
                "lpips": score_json(self.lpips, nonfinite_null)}

    @classmethod
    def _read(cls, r: JsonReader, nonfinite_null: bool) -> GroupMeans:
        return cls(frames=r.get("frames", INT), psnr=_score(r, "psnr", nonfinite_null),
                   ssim=_score(r, "ssim", nonfinite_null), flip=_score(r, "flip", nonfinite_null),
                   lpips=_score(r, "lpips", nonfinite_null, nullable=True))


@dataclass(frozen=True)
class EvalMeans:
    """Means over the val frames: all of them, per polarization and per light. None: no frame in the group."""

    all: GroupMeans | None = None  # every val frame
    cross: GroupMeans | None = None  # the cross-polarized ones
    parallel: GroupMeans | None = None  # the parallel-polarized ones
    co_located: GroupMeans | None = None  # key "co-located": lit by the capture's flash
    novel: GroupMeans | None = None  # lit from elsewhere (the frame's own light_position)

    def get(self, group: str) -> GroupMeans | None:
        """A group by its name in the file ("all", "cross", "parallel", "co-located", "novel")."""
        if group not in GROUPS:
            raise KeyError(group)
        return getattr(self, group.replace("-", "_"))

    def groups(self) -> list[tuple[str, GroupMeans]]:
        """(name in the file, means) of the groups with frames, in the file's order."""
        return [(g, m) for g in GROUPS if (m := self.get(g)) is not None]

    def to_json(self, *, nonfinite_null: bool = False) -> dict:
        return {g: m.to_json(nonfinite_null=nonfinite_null) for g, m in self.groups()}

    @classmethod
    def from_json(cls, d: Any, path: str | Path, where: str, *, nonfinite_null: bool = False) -> EvalMeans:
        r = JsonReader(d, path, where)
        unknown = sorted(set(r.d) - set(GROUPS))
        if unknown:
            raise InputError(path, "is not a group of frames", key=r.key(unknown[0]),
                             expected="one of " + ", ".join(GROUPS))
        return cls(**{g.replace("-", "_"): GroupMeans._read(r.sub(g), nonfinite_null) for g in GROUPS if g in r.d})


@dataclass(frozen=True)
class EvalReport:
    """The JSON report of `polarface evaluate` (default RUN_DIR/eval/report.json), key "format" polarface-eval/1."""

    frames: list[FrameScore]  # one per val frame evaluated, in the capture's order
    means: EvalMeans
    lpips_reason: str | None  # why LPIPS is null (None: computed)
    convention: str  # how the metrics were computed (one line, `jobs.evaluate.CONVENTION` when written)
    run_dir: str = ""  # the run directory evaluated (absolute)
    capture: str = ""  # its capture.json
    renders: list[str] = field(default_factory=list)  # files written for render requests
    notes: list[str] = field(default_factory=list)  # one line each (a scene_scale conversion, ...)

    def to_json(self) -> dict:
        """A JSON-ready dict; an infinite PSNR (identical images) is written as the string "inf"."""
        return {"format": REPORT_FORMAT, "run_dir": self.run_dir, "capture": self.capture,
                "convention": self.convention, "means": self.means.to_json(), "lpips_reason": self.lpips_reason,
                "frames": [f.to_json() for f in self.frames], "renders": list(self.renders), "notes": list(self.notes)}

    @classmethod
    def from_json(cls, d: Any, path: str | Path = "<report>") -> EvalReport:
        """From the JSON object of a report; `path` names it in errors."""
        r = JsonReader(d, path, "")
        if r.get("format", STR) != REPORT_FORMAT:
            raise InputError(path, f"is {r.d['format']!r:.40}", key="format", expected=repr(REPORT_FORMAT))
        r.get("means", DICT)
        return cls(frames=[FrameScore.from_json(f.d, path, f.where) for f in r.items("frames")],
                   means=EvalMeans.from_json(r.d["means"], path, "means"),
                   lpips_reason=r.get("lpips_reason", STR, nullable=True), convention=r.get("convention", STR),
                   run_dir=r.get("run_dir", STR), capture=r.get("capture", STR),
                   renders=r.strings("renders"), notes=r.strings("notes"))

    @classmethod
    def read(cls, path: str | Path) -> EvalReport:
        """A report file; InputError if missing, not JSON or malformed."""
        path = Path(path)
        return cls.from_json(read_json_object(path, "an evaluation report (polarface evaluate)"), path)
