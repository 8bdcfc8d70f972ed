"""`polarface reconstruct`: a capture -> a run directory of textures, following the paper's two-step,
coarse-to-fine texture-space optimization (docs/reconstruction.md)."""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from polarface.capture.capture_folder import refuse_output_inside_capture
from polarface.config import FitConfig
from polarface.errors import InputError, OutputError
from polarface.geometry.capture_geometry import Capture, load_capture
from polarface.geometry.capture_records import build_capture_records
from polarface.geometry.gbuffer import FrameTable, MeshTensors
from polarface.geometry.raycast import EmbreeCaster
from polarface.geometry.records import CastOptions
from polarface.io import run_state
from polarface.io.atomic import remove_stale_partials, write_json_atomic, write_text_atomic
from polarface.io.run_lock import LOCK_NAME, claim_run_dir
from polarface.io.run_metrics import EvidenceMetrics, LevelMetrics, RunMetrics, StepMetrics, ViewsMetrics
from polarface.io.run_paths import refuse_links, run_output
from polarface.optim.checkpoint import load_checkpoint, save_checkpoint
from polarface.optim.fit import FitInterrupted, LevelState, fit_level, level_data
from polarface.optim.gauss_newton import fit_level_gn
from polarface.optim.params import FitVariables
from polarface.optim.phases import phases_for
from polarface.optim.prior_choice import weight_key
from polarface.optim.solver_choice import FEW_VIEWS, SolverChoice, choose, is_few_views_config, needs_views, resolved
from polarface.optim.uncertainty import merge as merge_uncertainty
from polarface.optim.uncertainty import texel_uncertainty
from polarface.optim.uncertainty import wanted as uncertainty_wanted
from polarface.peak_memory import cuda_peak_mb, peak_rss_mb
from polarface.rundir import (
    MaterialFile,
    write_evidence,
    write_material,
    write_mesh,
    write_textures,
)
from polarface.shading.light import light_rgb
from polarface.stop_signals import Stopper, StopRequested, stop_in_chain, stop_on_signals
from polarface.textures.charts import chart_mask, dilate_texture
from polarface.textures.fill import chart_labels, fill_unseen
from polarface.textures.resize import normalize_normal_image
from polarface.textures.texture_set import TEXTURE_CHANNELS

CHECKPOINT = "checkpoints/latest.pt"
log = logging.getLogger("polarface.jobs.reconstruct")


def _logger(run_dir: Path) -> logging.Handler:
    h = logging.FileHandler(run_output(run_dir, "reconstruct.log"))
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(h)
    log.setLevel(logging.INFO)
    return h


def train_frames(capture: Capture, cfg: FitConfig, polarizations: tuple[str, ...]) -> list[int]:
    return [f.index for f in capture.frames if f.split == "train" and f.polarization in polarizations
            and (cfg.frame_kinds == "all" or f.kind == cfg.frame_kinds)]


# What a run leaves before its first checkpoint exists (killed that early, it simply starts again).
_EARLY_FILES = {LOCK_NAME, run_state.UNFINISHED, "config.json", "reconstruct.log", "cache", "checkpoints"}


def _started_without_checkpoint(out: Path) -> bool:
    """`out` holds only what a reconstruction writes before its first checkpoint (and no checkpoint)."""
    if not out.is_dir() or (out / CHECKPOINT).is_file():
        return False
    names = {p.name for p in out.iterdir()}
    return names <= _EARLY_FILES and bool(names & {LOCK_NAME, run_state.UNFINISHED})


# Every file and folder a reconstruction writes in its run directory: none may be a link (io.run_paths).
RUN_FILES = (LOCK_NAME, run_state.UNFINISHED, run_state.DONE, "config.json", "reconstruct.log", "metrics.json",
             "report.html", "material.json", "mesh.obj", "mesh.mtl", CHECKPOINT, "cache/records",
             *(f"textures/{n}.{e}" for n in TEXTURE_CHANNELS for e in ("exr", "png")),
             *(f"textures/{n}" for n in ("evidence.exr", "views.exr", "uncertainty.exr", "coverage.png")))


def check_run_dir(out: Path, cfg: FitConfig | None, resume: bool, load: bool = True) -> dict | None:
    """The checkpoint to continue (`resume`) or None (a new run); InputError where `out` cannot be that.
    --resume on a directory without a checkpoint that holds nothing or only a run's early files (killed
    before its first checkpoint, or before the directory was even made) starts from scratch."""
    ckpt = out / CHECKPOINT
    if out.is_dir():
        for rel in RUN_FILES:
            refuse_links(out, rel)
    if resume:
        if not ckpt.is_file():
            if not out.exists() or not any(out.iterdir()) or _started_without_checkpoint(out):
                return None  # killed before its first checkpoint: nothing to continue, start again
            raise InputError(ckpt, "no checkpoint to resume from", expected="a run started by polarface reconstruct")
        if not load:
            return None
        state = load_checkpoint(ckpt)
        try:
            saved = FitConfig.from_json(state["config"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InputError(ckpt, f"not a polarface checkpoint ({type(e).__name__}: {e})",
                             expected="a checkpoint written by polarface reconstruct") from None
        missing = {"phase", "level", "variables", "level_state", "metrics", "total_iterations"} - set(state)
        if missing:
            raise InputError(ckpt, f"not a polarface checkpoint (no {', '.join(sorted(missing))})",
                             expected="a checkpoint written by polarface reconstruct")
        if state.get("solver_choice") is not None:  # --solver auto's choice, read again below
            try:
                SolverChoice.from_json(state["solver_choice"])
            except ValueError as e:
                raise InputError(ckpt, str(e), key="solver_choice",
                                 expected="{'solver': 'adam' or 'gn', ...}, as polarface reconstruct writes it") from None
        # may differ on resume: where it runs, and the memory levers (the same results, up to rounding)
        same = {k: getattr(cfg, k) for k in ("device", "checkpoint_minutes", "memory_budget_mb", "gbuffer_cache_mb",
                                             "batch_chunk_records", "records_on")}
        if replace(saved, **same) != replace(cfg, **same):
            raise InputError(out / "config.json", "the run was started with a different configuration",
                             expected="the same preset and options as the interrupted run")
        return state
    if out.exists() and any(p.name != LOCK_NAME for p in out.iterdir()) and not _started_without_checkpoint(out):
        hint = " (use --resume to continue it)" if ckpt.is_file() else ""
        raise InputError(out, f"output directory is not empty{hint}", expected="a new or empty directory")
    return None


def reconstruct(capture_path, out, cfg: FitConfig, *, resume: bool = False, progress: bool = True,
                stop_after_iterations: int | None = None, plan_text: str | None = None,
                allow_outside_paths: bool = False, report: bool = True, on_stage=None,
                cast_workers: int = 1) -> RunMetrics:
    """Fit textures to a capture (a path, or a loaded Capture); writes the run directory and returns its
    metrics (`polarface.io.run_metrics.RunMetrics`, as written to RUN_DIR/metrics.json). `plan_text` (the
    CLI's plan) is written at the top of reconstruct.log; `report`: also
    RUN_DIR/report.html (`polarface.report`). `on_stage(text)`, if given, is called as the run enters a
    stage: "ray casting (<step>)", "level K of N (<step> <res>px)" (K counts the levels of both steps;
    `polarface batch` shows it). `cast_workers` > 1: the frames are ray-cast by that many worker processes
    (`geometry.capture_records.build_capture_records`; a script that calls this with it needs the usual
    `if __name__ == "__main__":` guard of multiprocessing).

    The run directory is claimed for this process (`polarface.io.run_lock`); a checkpoint is written
    before ray casting starts, so a run stopped at any moment can be continued with `resume=True`.
    SIGTERM/SIGINT stop cleanly (a checkpoint first) with `StopRequested`; a failed write (full disk,
    no permission) raises `OutputError` naming the path, the last checkpoint kept."""
    out = Path(out)
    refuse_output_inside_capture(out, capture_path.manifest.root if isinstance(capture_path, Capture) else capture_path,
                                 "run directory")
    check_run_dir(out, cfg, resume, load=False)  # before anything is created
    try:
        out.mkdir(parents=True, exist_ok=True)
        with claim_run_dir(out), stop_on_signals() as stopper:
            state = check_run_dir(out, cfg, resume)  # again, now that no one else can write it
            remove_stale_partials(out)  # what a killed writer left (`.<name>.<pid>.partial`, its pid gone)
            if resume and state is None:
                print(f"polarface: {out}: no checkpoint to resume yet (the run stopped before its first one): "
                      "starting it from scratch", file=sys.stderr)
            capture = (capture_path if isinstance(capture_path, Capture)
                       else load_capture(capture_path, allow_outside_paths=allow_outside_paths))
            handler = _logger(out)
            if plan_text:
                log.info("%s", plan_text, extra={"plan": True})
            try:
                metrics = _reconstruct(capture, out, cfg, state, progress, stop_after_iterations, stopper,
                                       on_stage or (lambda _text: None), cast_workers)
                if report:  # after DONE (the report reads the finished run), written atomically
                    from polarface.report.page import write_report

                    try:
                        write_report(out, capture_path if not isinstance(capture_path, Capture)
                                     else capture.manifest.path)
                    except OSError as e:
                        raise OutputError(e.filename or out / "report.html", f"{e.strerror or e}; the run itself "
                                          f"is finished: free space, then write the report with `polarface report "
                                          f"{out}`") from None
                return metrics
            finally:
                log.removeHandler(handler)
                handler.close()
    except Exception as e:
        stop = stop_in_chain(e)  # the stop itself, or one that C code wrapped (a SystemError, see stop_signals)
        if stop is not None:
            raise StopRequested(stop.signum, f"{out}: {stop}; the checkpoint {out / CHECKPOINT} is saved: continue "
                                f"with the same command plus --resume") from None
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            where = e.filename or out
            raise OutputError(where, f"{e.strerror or e}; the last checkpoint ({out / CHECKPOINT}) is kept: free "
                              "space or fix permissions, then run the same command with --resume") from None
        raise


def _reconstruct(capture: Capture, out: Path, cfg: FitConfig, state: dict | None, progress: bool,
                 stop_after: int | None, stopper: Stopper, on_stage, cast_workers: int = 1) -> RunMetrics:
    t_start = time.perf_counter()
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    run_state.begin(out)
    write_text_atomic(out / "config.json", cfg.dumps() + "\n")
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        if cfg.memory_budget_mb > 0:  # torch's allocator refuses past the budget: an out-of-memory error, not more
            total = torch.cuda.get_device_properties(device).total_memory / 2**20
            torch.cuda.set_per_process_memory_fraction(min(1.0, cfg.memory_budget_mb / total), device)
    log.info("capture %s: %d frames; config %s", capture.manifest.path, len(capture.frames), cfg.preset)
    mesh_t = MeshTensors.from_mesh(capture.mesh, device)
    frames_t = FrameTable.from_frames(capture.frames, device)
    light = light_rgb(capture.manifest.light.color, capture.manifest.light_intensity(), device)
    caster = EmbreeCaster(capture.mesh.positions, capture.mesh.faces)
    levels = cfg.levels()
    phases = phases_for(cfg)
    asked, choice = cfg, None  # cfg: what the run fits with (--solver auto resolved below); asked: as given
    # the steps so far; the checkpoint keeps them as metrics.json's {"phases": [...], "records": {}}
    steps = ([StepMetrics.from_json(s, out / CHECKPOINT, f"metrics.phases[{i}]")
              for i, s in enumerate(state["metrics"]["phases"])] if state else [])
    total_iters = state["total_iterations"] if state else 0

    if state is None:
        variables = FitVariables.initial(levels[0], albedo=cfg.init_albedo, gain=cfg.init_gain,
                                         roughness_blend=cfg.init_roughness_blend, device=device,
                                         frames=len(capture.frames), exposure=cfg.fit_exposure)
        start_phase, start_level, lstate = 0, 0, LevelState()
    else:
        variables = FitVariables.from_state_dict(state["variables"], device)
        start_phase, start_level = state["phase"], state["level"]
        ls = state["level_state"]
        lstate = LevelState(ls["iteration"], list(ls["history"]), ls["optimizer"], ls["generator"])
        log.info("resuming at phase %d, level %d, iteration %d", start_phase, start_level, lstate.iteration)

    def save(phase_i, level_i, ls: LevelState):
        save_checkpoint(run_output(out, CHECKPOINT), {
            "config": asked.to_json(), "solver_choice": choice.to_json() if choice is not None else None,
            "phase": phase_i, "level": level_i, "variables": variables.state_dict(),
            "level_state": {"iteration": ls.iteration, "history": ls.history, "optimizer": ls.optimizer,
                            "generator": ls.generator},
            "metrics": {"phases": [s.to_json() for s in steps], "records": {}}, "total_iterations": total_iters,
            "evidence": evidence, "views": views_map, "uncertainty": uncertainty_map})

    evidence = views_map = uncertainty_map = None
    if state is not None:
        evidence, views_map, uncertainty_map = state.get("evidence"), state.get("views"), state.get("uncertainty")
        if isinstance(evidence, torch.Tensor):
            evidence = evidence.numpy()
        if isinstance(views_map, torch.Tensor):
            views_map = views_map.numpy()
        if isinstance(uncertainty_map, torch.Tensor):
            uncertainty_map = uncertainty_map.numpy()
    else:  # the run's state from the start: killed during ray casting, it resumes (records cached per frame)
        save(0, 0, lstate)
    def step_frames(phase) -> list[int]:
        ids = train_frames(capture, cfg, phase.polarizations)
        if not ids:
            raise InputError(capture.manifest.path, f"no training frames for the {phase.name} step "
                             f"({'/'.join(phase.polarizations)}, kinds: {cfg.frame_kinds})", key="frames",
                             expected="frames with split 'train' of that polarization")
        return ids

    def cast(name: str, ids: list[int]):
        on_stage(f"ray casting ({name})")
        clipped: dict[int, int] = {}
        records = build_capture_records(capture, ids, CastOptions(silhouette_band=cfg.silhouette_band,
                                                                  drop_clipped=cfg.drop_clipped),
                                        use_attenuation=cfg.use_attenuation, cache_dir=run_output(out, "cache/records", folder=True),
                                        progress=progress, caster=caster, clipped=clipped, workers=cast_workers)
        if cfg.records_on == "device":  # else they stay on the host; each batch's are copied over (level_data)
            records = records.to(device)
        return records, clipped

    first_cast = None
    if asked.solver == "auto":  # chosen once, from the first step's views at its last level (optim.solver_choice)
        if state is not None and state.get("solver_choice") is not None:
            choice = SolverChoice.from_json(state["solver_choice"])
        elif needs_views(asked):
            t_rec = time.perf_counter()
            records, clipped = cast(phases[0].name, step_frames(phases[0]))
            first_cast = (records, clipped, t_rec)
            views = level_data(records, levels[-1], cfg.coarse_to_fine, mesh_t, frames_t, count_views=True).views
            choice = choose(asked, views_summary(views).median_views)
            del records, views
        else:
            choice = choose(asked, None)
        cfg = resolved(asked, choice)
        phases = phases_for(cfg)
        log.info("solver auto: %s (%s)", choice.solver, choice.reason)
    for pi, phase in enumerate(phases):
        if pi < start_phase:
            continue
        t_phase = time.perf_counter()
        ids = step_frames(phase)
        t_rec = time.perf_counter()
        if first_cast is not None and pi == 0:  # cast already, for --solver auto's choice
            records, clipped, t_rec = first_cast
            first_cast = None
        else:
            records, clipped = cast(phase.name, ids)
        if sum(clipped.values()):
            log.info("%s: %d clipped pixels in %d frames %s", phase.name, sum(clipped.values()),
                     sum(1 for v in clipped.values() if v), "not used" if cfg.drop_clipped else "used (drop_clipped off)")
        log.info("%s: %d frames, %d records (%.1f MB) in %.1f s", phase.name, len(ids), len(records),
                 records.nbytes / 2**20, time.perf_counter() - t_rec)
        if pi >= len(steps):
            steps.append(StepMetrics(name=phase.name, frames=len(ids), records=len(records),
                                     clipped_pixels=sum(clipped.values()), record_bytes=records.nbytes,
                                     ray_cast_seconds=time.perf_counter() - t_rec))
        for li, res in enumerate(levels):
            if pi == start_phase and li < start_level:
                continue
            resumed_mid = pi == start_phase and li == start_level and lstate.iteration > 0
            if not resumed_mid:
                variables.resize(phase.level_maps, res)
                lstate = LevelState()
            on_stage(f"level {pi * len(levels) + li + 1} of {len(phases) * len(levels)} ({phase.name} {res}px)")
            data = level_data(records, res, cfg.coarse_to_fine, mesh_t, frames_t, cfg.gbuffer_cache_mb,
                              # the last level's views go in metrics.json; every level's gate the normals
                              # (--normal-min-views) and scale the gn prior (--evidence-prior-views)
                              count_views=li == len(levels) - 1 or cfg.normal_min_views > 0
                              or (cfg.solver == "gn" and cfg.evidence_prior_views > 0))

            def stop_check():
                nonlocal total_iters
                total_iters += 1
                if stop_after is not None and total_iters >= stop_after:
                    raise FitInterrupted(f"stopped after {total_iters} iterations")

            with stopper.deferring():  # a signal stops at the next iteration, after a checkpoint
                try:
                    fit = fit_level_gn if cfg.solver == "gn" else fit_level
                    result = fit(variables, phase, data, mesh_t, frames_t, light, cfg, res, state=lstate,
                                 seed=cfg.seed * 1000 + pi * 100 + li,
                                 checkpoint=lambda ls, pi=pi, li=li: save(pi, li, ls), stop_check=stop_check,
                                 stop_requested=lambda: stopper.requested is not None,
                                 progress=progress, desc=f"{phase.name} {res}px")
                except FitInterrupted:
                    if stopper.requested is not None:
                        raise StopRequested(stopper.requested) from None
                    raise
                steps[pi].levels.append(LevelMetrics(**asdict(result), peak_rss_mb=peak_rss_mb()))
                log.info("%s level %d: %d iterations, loss %.6f, %s, %d records, %.1f s", phase.name, res,
                         result.iterations, result.final_loss, "converged" if result.converged else "max iterations",
                         result.records, result.seconds)
                if result.evidence_prior is not None:
                    ch = result.evidence_prior
                    log.info("%s level %d: evidence prior %s chosen by %d held-out frames (held-out loss %s; %d passes)",
                             phase.name, res, weight_key((ch["weight"], ch.get("normal_weight", ch["weight"]))), ch["held_frames"],
                             ", ".join(f"{k}: {v:.6f}" for k, v in ch["held_out_loss"].items()) or "none held out",
                             ch["passes"])
                lstate = LevelState()
                if li == len(levels) - 1:
                    ev = data.evidence.cpu().numpy()
                    evidence = ev if evidence is None else np.minimum(evidence, ev)
                    vw = data.views.cpu().numpy()
                    views_map = vw if views_map is None else np.minimum(views_map, vw)
                    steps[pi].views = views_summary(data.views, cfg.normal_min_views if "normal" in phase.trainable else 0)
                    if uncertainty_wanted(cfg):
                        on_stage(f"uncertainty ({phase.name})")
                        uncertainty_map = merge_uncertainty(uncertainty_map, texel_uncertainty(
                            variables, phase, data, mesh_t, frames_t, light, cfg, res), res)
                del data
                nxt = (pi, li + 1) if li + 1 < len(levels) else (pi + 1, 0)
                save(*nxt, lstate)
        steps[pi].seconds = time.perf_counter() - t_phase
        start_level = 0
        del records

    evidence_summary = _write_outputs(capture, out, cfg, variables, evidence, views_map, uncertainty_map)
    warns = [w for w in (views_warning(steps, hint=not is_few_views_config(cfg)), budget_warning(cfg, device)) if w]
    for w in warns:
        log.warning("%s", w)
    metrics = RunMetrics(
        steps=steps, evidence=evidence_summary, warnings=warns or None,
        seconds_this_session=time.perf_counter() - t_start,
        peak_rss_mb=peak_rss_mb(),
        cuda_peak_mb=cuda_peak_mb(device),
        device=str(device), texture_resolution=cfg.resolution, total_iterations=total_iters,
        roughness_blend=float(variables.tensors["roughness_blend"].detach()),
        diffuse_scale_parallel=variables.tensors["diffuse_scale_parallel"].detach().tolist(),
        # per frame index; 1 for frames no step used (val)
        frame_gain=(variables.tensors["frame_gain"].detach().cpu().tolist() if "frame_gain" in variables.tensors
                    else None),
        memory_budget_mb=cfg.memory_budget_mb or None,
        solver_choice=choice.to_json() if choice is not None else None)
    write_json_atomic(out / "metrics.json", metrics.to_json())
    run_state.finish(out)  # last: marks the run directory finished
    log.info("done: %s", out)
    return metrics


FEW_VIEWS_WARNING = FEW_VIEWS  # warn when the median texel seen at all was seen from fewer frames than this


def views_summary(views: torch.Tensor | None, normal_min_views: int = 0) -> ViewsMetrics:
    """Of the texels some frame sees at the last level: how many, the median number of frames that see
    each, the share seen by only one or two frames (`optim.fit.LevelData.views`) and, with
    `normal_min_views` > 0, the share whose normal was kept fixed (seen by fewer frames than that)."""
    if views is None:
        return ViewsMetrics()
    v = views.reshape(-1).cpu()
    v = v[v > 0].float()
    if len(v) == 0:
        return ViewsMetrics(texels_seen=0)
    return ViewsMetrics(texels_seen=int(len(v)), median_views=float(v.median()),
                        share_1_2_views=float((v <= 2).float().mean()),
                        share_normal_fixed=float((v < normal_min_views).float().mean()) if normal_min_views > 0
                        else None)


# measured on the benchmark's few-view head captures, noisy and noise-free (docs/benchmarks.md, "`--solver auto`"):
# every map at or above the delighting baselines and the flat normal map
FEW_VIEWS_PRIOR_HINT = ("; for captures this short, --solver auto (the default) fits with gn and --fit-diffuse-falloff "
                        "--normal-min-views 3 --evidence-prior auto, which hold texels seen once or twice near their "
                        "neighbourhood's")


def views_warning(steps: list[StepMetrics], hint: bool = True) -> str | None:
    """One line when the median texel was seen from fewer than FEW_VIEWS_WARNING frames in some step (a
    very short capture): with one or two views a normal map cannot be told from albedo and shading, and
    it can come out worse than the mesh's own normals. `hint`: name the settings measured best for such
    captures (left out where the run used them)."""
    more = FEW_VIEWS_PRIOR_HINT if hint else ""
    for p in steps:
        v = p.views
        if v is not None and v.median_views is not None and v.median_views < FEW_VIEWS_WARNING:
            head = (f"the {p.name} step saw the median texel from only {v.median_views:.0f} frame(s) "
                    f"({100 * v.share_1_2_views:.0f}% of the {v.texels_seen} texels seen by one or two): ")
            if v.share_normal_fixed:
                return (head + f"{100 * v.share_normal_fixed:.0f}% of them held the normal of the coarser level, "
                        "the mesh's at the first (--normal-min-views), so the map has little detail there; capture more views "
                        "(the paper had dozens per texel)" + more)
            return (head + "its normal map may be worse than the mesh's own normals; capture more views (the "
                    "paper had dozens per texel), or pass --normal-min-views 3" + more)
    return None


def budget_warning(cfg: FitConfig, device: torch.device) -> str | None:
    """One line when the measured peak (CUDA's allocated memory, or the process's resident memory) went past
    `--memory-budget`: the plan's estimate, which chose the memory levers, was low for this run."""
    if cfg.memory_budget_mb <= 0:
        return None
    peak = cuda_peak_mb(device) if device.type == "cuda" else peak_rss_mb()
    if peak is None or peak <= cfg.memory_budget_mb:
        return None
    return (f"the peak memory, {peak:,.0f} MB, went past --memory-budget {cfg.memory_budget_mb:,.0f} MB: the plan's "
            "estimate was low for this capture; set a smaller budget (the plan then chooses more of the memory levers, "
            "docs/reconstruction.md) or a lower --resolution")


def _write_outputs(capture: Capture, out: Path, cfg: FitConfig, variables: FitVariables,
                   evidence: np.ndarray, views: np.ndarray | None = None,
                   uncertainty: np.ndarray | None = None) -> EvidenceMetrics:
    """Textures (filled where evidence is thin, dilated past the UV charts), coverage, views, uncertainty,
    material, mesh. `evidence` is the per-texel sum of W at the final level (the minimum over the steps),
    `views` the frames that see each texel there (the minimum over the steps; textures/views.exr),
    `uncertainty` (R, R, 3) `optim.uncertainty`'s u of albedo, normal, gain (textures/uncertainty.exr); coverage.png
    marks texels with at least cfg.coverage_min_evidence of it (255) and, with cfg.fill_unseen, the
    texels below it that were filled from their chart (FILLED_CODE, `polarface.rundir`). Returns the
    evidence summary for metrics.json: texels inside the charts, the share of them with enough
    evidence, their median evidence, texels filled."""
    tex = variables.textures().to_images()
    charts = chart_mask(capture.mesh.uvs[capture.mesh.faces], cfg.resolution)
    filled = None
    summary = EvidenceMetrics(chart_texels=int(charts.sum()), filled_texels=0)
    if evidence is not None and evidence.shape == charts.shape and charts.any():
        inside = evidence[charts]
        summary.seen_share = float(np.mean(inside >= cfg.coverage_min_evidence))
        summary.median_evidence = float(np.median(inside))
    if cfg.fill_unseen and evidence is not None and evidence.shape == charts.shape:
        n, labels = chart_labels(charts)
        trust = np.clip(evidence / max(cfg.coverage_min_evidence, 1e-12), 0.0, 1.0)
        for k, v in tex.items():
            if v.shape[:2] == charts.shape:
                tex[k], changed = fill_unseen(v, trust, labels, n)
                filled = changed if filled is None else filled | changed
        if "normal" in tex and tex["normal"].shape[:2] == charts.shape:
            tex["normal"] = normalize_normal_image(tex["normal"])
        log.info("filled %d texels with too little evidence from their UV charts (pull-push)",
                 int(filled.sum()) if filled is not None else 0)
    tex = {k: dilate_texture(v, charts, cfg.dilation_texels) for k, v in tex.items()}
    write_textures(out, tex)

    write_evidence(out, evidence, cfg.coverage_min_evidence, filled=filled, views=views, uncertainty=uncertainty)
    m = capture.manifest
    write_material(run_output(out, "material.json"), MaterialFile(
        roughness_blend=float(variables.tensors["roughness_blend"].detach()), lobe_exponents=tuple(cfg.lobe_exponents),
        lobes_normalized=cfg.lobes_normalized, f0=cfg.f0,
        diffuse_scale_parallel=tuple(float(x) for x in variables.tensors["diffuse_scale_parallel"].detach()),
        light_intensity=m.light_intensity(), scene_scale=m.scene_scale, texture_resolution=cfg.resolution,
        diffuse_lambert_blend=float(variables.lambert_blend())))
    write_mesh(out, capture.mesh, m.scene_scale)
    summary.filled_texels = int(filled.sum()) if filled is not None else 0
    return summary
