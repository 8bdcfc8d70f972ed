"""Running a suite: scenes, each method's run (resumable), evaluation, scores, results.json."""

from __future__ import annotations

import datetime
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

from benchmarks.quality.claims import check_claims
from benchmarks.quality.figures import make_figures
from benchmarks.quality.scores import MethodScores, finite_json
from benchmarks.quality.scoring import SCORING, coverage_mask, filled_mask, score_textures
from benchmarks.quality.suites import (
    DEFAULT_OUT,
    DERIVED,
    DERIVED_DESCRIPTIONS,
    OPTION_DESCRIPTIONS,
    SUITES,
    VARIANTS,
    Suite,
    variant_config,
)
from benchmarks.quality.tables import fmt, format_markdown
from benchmarks.scenes import head_available, scene_parameters, write_scene
from polarface.config import ABLATIONS, FitConfig, with_overrides
from polarface.io.run_metrics import RunMetrics
from polarface.jobs.baselines import BASELINES, DESCRIPTIONS, write_baseline_run
from polarface.jobs.baselines import VERSION as BASELINE_VERSION
from polarface.jobs.evaluate import evaluate_run

BAKE_TIME = "bake_seconds.json"  # a baseline run's projection time, {"seconds": s} (the runner's, not polarface's)


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(f"[quality {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _json_load(p: Path):
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _ensure_scene(name: str, suite: Suite, root: Path, progress: bool) -> Path:
    """The scene's capture under ROOT/capture, written unless it is there already with the same parameters
    (a rewritten capture invalidates the scene's runs: they are removed)."""
    cap = root / "capture"
    params = scene_parameters(name, synth_preset=suite.synth_preset, head_preset=suite.head_preset)
    if _json_load(cap / "scene.json") == json.loads(json.dumps(params)) and (cap / "capture.json").is_file():
        return cap
    for d in (cap, root / "runs"):
        if d.exists():
            shutil.rmtree(d)
    _log(f"{name}: writing the capture", progress)
    t = time.perf_counter()
    write_scene(name, cap, synth_preset=suite.synth_preset, head_preset=suite.head_preset, progress=progress)
    _log(f"{name}: capture written in {time.perf_counter() - t:.0f} s", progress)
    return cap


def _training_capture(method: str, capture: Path) -> Path:
    """The capture a method trains on: the scene's, or (DERIVED) a capture.json beside it that keeps only
    one polarization's training frames (and every val frame), pointing at the same files."""
    if method == "calibrated_attenuation":
        from benchmarks.scenes import calibrated_attenuation_capture

        out = capture.parent / "capture-calibrated-attenuation"
        if not (out / "capture.json").is_file():
            calibrated_attenuation_capture(capture, out)
        return out
    if method not in DERIVED:
        return capture
    keep = DERIVED[method][1]
    out = capture.parent / f"capture-{keep}-only"
    m = json.loads((capture / "capture.json").read_text())
    rel = os.path.relpath(capture, out)

    def fix(d: dict, key: str) -> None:
        if key in d:
            d[key] = f"{rel}/{d[key]}"

    frames = []
    for f in m["frames"]:
        if f.get("split", "train") == "train" and f["polarization"] != keep:
            continue
        f = dict(f)
        for k in ("file_path", "mask_path", "attenuation_map"):
            fix(f, k)
        frames.append(f)
    fix(m, "mesh")
    m["light"] = dict(m.get("light", {}))
    fix(m["light"], "attenuation_map")
    m["frames"] = frames
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(m, indent=1)
    if not (out / "capture.json").is_file() or (out / "capture.json").read_text() != text:
        (out / "capture.json").write_text(text)
    return out


def _method_key(method: str, cfg_full: FitConfig) -> dict:
    """What identifies a method's run (its scores are reused only while this is unchanged)."""
    if method in BASELINES:
        return {"baseline": method, "resolution": cfg_full.resolution, "version": BASELINE_VERSION}
    key = {"config": variant_config(cfg_full, method).to_json()}
    if method == "calibrated_attenuation":
        key["attenuation_map"] = "calibrate flash"
    if method in DERIVED:
        key["trained_on"] = DERIVED[method][1]
    return json.loads(json.dumps(key))


def _fit_costs(method: str, run: Path) -> dict:
    """MethodScores' fit_seconds, peak_rss_mb, roughness_blend and records: from the run's metrics.json, or
    for a baseline the projection's time (BAKE_TIME)."""
    if method in BASELINES:
        bake = _json_load(run / BAKE_TIME) or {}
        return {"fit_seconds": bake.get("seconds"), "peak_rss_mb": None, "roughness_blend": None, "records": []}
    m = RunMetrics.read(run / "metrics.json")
    return {"fit_seconds": m.seconds_this_session, "peak_rss_mb": m.peak_rss_mb, "roughness_blend": m.roughness_blend,
            "records": [s.records for s in m.steps]}


def score_method(method: str, key: dict, run: Path, capture: Path, mask, thin, device: str) -> MethodScores:
    """Evaluate RUN on the capture's val frames (RUN/eval/), score its maps against the ground truth over
    `mask` (and `thin`: scoring.score_textures), and write RUN/scores.json."""
    t1 = time.perf_counter()
    report = evaluate_run(run, capture, out_dir=run / "eval", device=device, progress=False)
    measures = score_textures(run, capture / "ground_truth", mask, thin=thin)
    scores = MethodScores(
        key=key, scoring=SCORING, method=method, kind="baseline" if method in BASELINES else "variant",
        description=DESCRIPTIONS.get(method) or DERIVED_DESCRIPTIONS.get(method)
        or OPTION_DESCRIPTIONS.get(method) or f"config.ABLATIONS[{method!r}] = {ABLATIONS.get(method)}",
        held_out=report.means, lpips_reason=report.lpips_reason, frames=report.frames, measures=measures,
        eval_seconds=time.perf_counter() - t1, **_fit_costs(method, run))
    (run / "scores.json").write_text(json.dumps(scores.to_json(), indent=2) + "\n")
    return scores


def _cached_scores(path: Path, key: dict) -> MethodScores | None:
    """RUN/scores.json if it was measured for this key and scoring version (InputError if it is malformed)."""
    d = _json_load(path)
    if not d or not isinstance(d, dict) or d.get("key") != key or d.get("scoring") != SCORING:
        return None
    return MethodScores.from_json(d, path)


def _run_method(method: str, cfg_full: FitConfig, capture: Path, run: Path, device: str, progress: bool) -> dict:
    """Reconstruct (or bake a baseline into) RUN, resuming where possible; returns what identifies it."""
    from polarface.jobs.reconstruct import reconstruct

    key = _method_key(method, cfg_full)
    if method in BASELINES:
        if _json_load(run / "baseline.json") and _json_load(run / "key.json") == key and _json_load(run / BAKE_TIME):
            return key
        if run.exists():
            shutil.rmtree(run)
        t = time.perf_counter()
        write_baseline_run(capture, run, method, cfg_full.resolution, device=device,
                           coverage_min_evidence=cfg_full.coverage_min_evidence)
        (run / "key.json").write_text(json.dumps(key) + "\n")
        # not a metrics.json: a baseline is no reconstruction, and RunMetrics.read would (rightly) refuse one
        (run / BAKE_TIME).write_text(json.dumps({"seconds": time.perf_counter() - t}) + "\n")
        return key
    cfg = variant_config(cfg_full, method)
    saved = _json_load(run / "config.json")
    same = saved is not None and _config_or_none(saved) == cfg
    if same and (run / "metrics.json").is_file():
        return key
    resume = same and (run / "checkpoints" / "latest.pt").is_file()
    if not resume and run.exists():
        shutil.rmtree(run)
    reconstruct(_training_capture(method, capture), run, cfg, resume=resume, progress=progress)
    return key


def _config_or_none(d: dict) -> FitConfig | None:
    """A run's saved config.json, None where this version cannot take it (a key it does not know): redo the run."""
    try:
        return FitConfig.from_json(d)
    except (KeyError, TypeError, ValueError):
        return None


def run_suite(suite_name: str, out: Path = DEFAULT_OUT, *, device: str = "cpu", scenes=None, methods=None,
              figures: bool = True, force: bool = False, progress: bool = True,
              config_overrides: dict | None = None) -> dict:
    """Run a suite (module docstring); returns the results (each scene's "methods": name -> `MethodScores`),
    written to results.json as `results_json` gives them.
    config_overrides: fields of the full method's configuration to change (e.g. for a smaller trial run);
    they are recorded in the results."""
    suite = SUITES[suite_name]
    root = Path(out) / f"quality-{suite.name}"
    root.mkdir(parents=True, exist_ok=True)
    scenes = list(scenes or suite.scenes)
    methods = list(methods or suite.methods)
    if "full" in methods:
        methods.remove("full")
    methods.insert(0, "full")  # its coverage is every method's texture mask
    results = {"suite": suite.name, "description": suite.description, "machine": machine(device),
               "date": datetime.date.today().isoformat(), "scenes": {}, "skipped": []}
    if config_overrides:
        results["config_overrides"] = {k: list(v) if isinstance(v, tuple) else v for k, v in config_overrides.items()}
    for scene in scenes:
        if scene.startswith("lee-perry-smith") and not head_available():
            results["skipped"].append(f"{scene}: the head scan is not present (../shared/data/lee-perry-smith-head/)")
            _log(results["skipped"][-1], progress)
            continue
        sroot = root / "scenes" / scene
        capture = _ensure_scene(scene, suite, sroot, progress)
        cfg_full = with_overrides(suite.config(scene, device), config_overrides)
        entry = {"capture": str(capture), "full_config": cfg_full.to_json(), "methods": {}, "claims": []}
        results["scenes"][scene] = entry
        mask = thin = None
        for method in methods:
            if suite.only and scene not in suite.only.get(method, (scene,)):
                continue
            run = sroot / "runs" / method
            scores_path = run / "scores.json"
            t0 = time.perf_counter()
            _log(f"{scene}: {method}", progress)
            if force and run.exists():
                shutil.rmtree(run)
            key = _run_method(method, cfg_full, capture, run, device, progress)
            t_fit = time.perf_counter() - t0
            if mask is None:
                mask, thin = coverage_mask(run), filled_mask(run)  # the full method's
            scores = _cached_scores(scores_path, key)
            if scores is None:
                scores = score_method(method, key, run, capture, mask, thin, device)
            entry["methods"][method] = scores
            held_all = scores.held_out.all
            _log(f"{scene}: {method} done ({time.perf_counter() - t0:.0f} s, fit {t_fit:.0f} s): "
                 f"held-out PSNR {fmt(held_all.psnr if held_all else None, 2)} dB, "
                 f"albedo PSNR {fmt(scores.measures.textures.albedo_psnr, 2)} dB", progress)
            entry["claims"] = check_claims(entry["methods"])
            _write(root, results)
        # methods not asked for this time whose results are still current are reported too
        for method in VARIANTS + BASELINES:
            if method not in entry["methods"]:
                cached = _cached_scores(sroot / "runs" / method / "scores.json", _method_key(method, cfg_full))
                if cached is not None:
                    entry["methods"][method] = cached
        entry["claims"] = check_claims(entry["methods"])
        if figures:
            try:
                make_figures(root / "figures", scene, entry, capture)
            except ImportError as e:
                results.setdefault("notes", []).append(f"figures skipped: {e} (pip install -e '.[bench]')")
                _log(results["notes"][-1], progress)
        _write(root, results)
    return results


def machine(device: str) -> dict:
    import torch

    d = {"platform": platform.platform(), "machine": platform.machine(), "processor": platform.processor(),
         "cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__, "device": device}
    if device.startswith("cuda") and torch.cuda.is_available():
        d["gpu"] = torch.cuda.get_device_name(0)
    return d


def results_json(results: dict) -> dict:
    """The results as results.json writes them: every method's scores in scores.json's layout."""
    scenes = {name: {**entry, "methods": {m: s.to_json() for m, s in entry["methods"].items()}}
              for name, entry in results["scenes"].items()}
    return finite_json({**results, "scenes": scenes})


def _write(root: Path, results: dict) -> None:
    (root / "results.json").write_text(json.dumps(results_json(results), indent=2) + "\n")
    (root / "results.md").write_text(format_markdown(results) + "\n")
