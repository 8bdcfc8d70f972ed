"""`polarface reconstruct`: the automatic choices and the plan first, then the fit; failures end in one
line, the trace in RUN_DIR/reconstruct.log."""

from __future__ import annotations

import sys
import traceback
from pathlib import Path

from polarface.commands.options import (
    add_allow_outside_paths,
    add_device,
    add_verbosity,
    console_logging,
    count_arg,
    nonnegative_float,
    resolution_arg,
    show_progress,
    size_mb,
    workers_arg,
)
from polarface.config import ABLATIONS, PRESETS
from polarface.optim.prior_choice import AUTO_CHOICES, as_weights, parse_weights, weight_key
from polarface.optim.solver_choice import FEW_VIEWS

EXAMPLE = "polarface reconstruct my_capture --out my_run"


def _saved_choices(a) -> tuple[str, object, str]:
    """--resume with auto choices: take the interrupted run's preset, resolution and solver (a run begun before
    --solver auto was the default continues with the solver it began with)."""
    from polarface.io.config_file import read_config

    preset, res, solver = a.preset, a.resolution, a.solver
    cfg_file = a.out / "config.json"
    if a.resume and cfg_file.is_file() and "auto" in (preset, res, solver):
        saved = read_config(cfg_file)
        preset = saved.preset if preset == "auto" else preset
        res = saved.resolution if res == "auto" else res
        solver = saved.solver if solver == "auto" else solver
    return preset, res, solver


def prior_weights(text: str) -> tuple:
    """--evidence-prior: one candidate, `auto` or a comma-separated list of candidates to choose among; a candidate
    is W (every map) or W/Wn (the normal map's Wn, the other maps' W)."""
    import argparse

    if text.strip() == "auto":
        return AUTO_CHOICES
    parts = [t for t in text.split(",") if t.strip()]
    try:
        if not parts:
            raise ValueError("empty")
        return tuple(parse_weights(t) for t in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected W, W/Wn (weights >= 0), 'auto' or such candidates separated by "
                                         f"commas, got {text!r}") from None


def run(a) -> None:
    from polarface.errors import InputError
    from polarface.failures import Failure, append_trace, explain
    from polarface.geometry.capture_geometry import load_capture
    from polarface.geometry.capture_records import cast_workers
    from polarface.jobs.plan import check_asked_resolution, format_plan, make_plan, memory_alternatives, span
    from polarface.jobs.reconstruct import check_run_dir, reconstruct

    overrides = {"seed": a.seed, "backend": a.backend, "fit_exposure": a.fit_exposure, "solver": a.solver}
    if a.evidence_prior is not None:
        if len(a.evidence_prior) == 1:
            w, wn = as_weights(a.evidence_prior[0])
            overrides["evidence_prior"] = w
            overrides["evidence_prior_normal"] = None if wn == w else wn
        else:
            overrides["evidence_prior_choices"] = a.evidence_prior
    if a.fit_diffuse_falloff:
        overrides["fit_diffuse_falloff"] = True
    if a.evidence_prior_views is not None:
        overrides["evidence_prior_views"] = a.evidence_prior_views
    if a.normal_min_views is not None:
        overrides["normal_min_views"] = a.normal_min_views
    if a.normal_lowpass is not None:
        overrides["normal_lowpass"] = a.normal_lowpass
    if a.uncertainty is not None:
        overrides["uncertainty"] = a.uncertainty
    if a.memory_budget is not None:
        overrides["memory_budget_mb"] = a.memory_budget
    if a.solver == "gn" and a.fit_exposure != "off":
        raise InputError(a.capture, "--solver gn cannot fit per-frame exposure yet", key="--fit-exposure",
                         expected="--fit-exposure off with --solver gn, or --solver adam")
    if a.max_iterations:
        overrides["max_iterations"] = a.max_iterations
    if a.min_iterations is not None:
        overrides["min_iterations"] = a.min_iterations
    if a.silhouette_band is not None:
        overrides["silhouette_band"] = a.silhouette_band
    for flag in a.ablate or ():
        overrides.update(ABLATIONS[flag])
    if a.checkpoint_minutes is not None:
        overrides["checkpoint_minutes"] = a.checkpoint_minutes
    if not a.resume:
        check_run_dir(a.out, None, resume=False)  # a non-empty RUN_DIR: say so before any work
    preset, resolution, overrides["solver"] = _saved_choices(a)
    capture = load_capture(a.capture, allow_outside_paths=a.allow_outside_paths)
    plan = make_plan(capture, a.out, preset=preset, resolution=resolution, device=a.device, overrides=overrides)
    if resolution != "auto" and resolution == a.resolution:  # asked for now (a resumed run keeps its own)
        check_asked_resolution(plan)
    if preset != a.preset or resolution != a.resolution:
        plan = _mark_resumed(plan, a)
    text = format_plan(plan)
    if a.dry_run or not a.quiet:
        print(text, flush=True)
    if a.dry_run:
        return
    if not plan.fits_memory and not a.ignore_memory_estimate:
        alts = memory_alternatives(plan)
        levers = f" with {'; '.join(plan.levers)}" if plan.levers else ""
        raise Failure(f"the estimated peak memory ({plan.estimate.peak_mb:,.0f} MB{levers}) exceeds "
                      f"{plan.over_memory()}",
                      (("; ".join(alts) + "; or ") if alts else "fewer frames or a machine with more memory; or ")
                      + "--ignore-memory-estimate to run anyway (the estimate may be high)")
    handler = console_logging(a)
    try:
        metrics = reconstruct(capture, a.out, plan.cfg, resume=a.resume, progress=show_progress(a),
                              plan_text=text, allow_outside_paths=a.allow_outside_paths,
                              cast_workers=cast_workers() if a.cast_workers == "auto" else a.cast_workers)
    except Exception as e:
        from polarface.errors import OutputError
        from polarface.stop_signals import StopRequested

        if isinstance(e, InputError | OutputError | StopRequested):  # each says what to do in one line
            raise
        failure = explain(e, plan.cfg.device)
        failure.log = append_trace(a.out / "reconstruct.log", e)
        if a.verbose:
            traceback.print_exception(e, file=sys.stderr)
        raise failure from e
    finally:
        if handler is not None:
            import logging

            logging.getLogger("polarface").removeHandler(handler)
    cuda = f", CUDA peak {metrics.cuda_peak_mb:.0f} MB" if metrics.cuda_peak_mb else ""
    est, which = plan.estimate, ""
    if (metrics.solver_choice or {}).get("solver") == "gn" and plan.estimate_gn is not None:
        est, which = plan.estimate_gn, " for gn"  # --solver auto chose it
    print(f"run directory: {a.out} ({metrics.seconds_this_session:.1f} s, peak RSS {metrics.peak_rss_mb:.0f} MB"
          f"{cuda}; the plan's estimate{which}: {span(est.seconds_min, est.seconds_max)}, {est.peak_mb:.0f} MB)")
    for w in metrics.warnings or []:
        print(f"warning: {w}", file=sys.stderr)


def _mark_resumed(plan, a):
    from dataclasses import replace

    choices = tuple((w, v, "from the interrupted run" if w in ("preset", "resolution") and "auto" == getattr(a, w)
                     else why) for w, v, why in plan.choices)
    return replace(plan, choices=choices)


def add_parser(subparsers) -> None:
    presets = ", ".join(f"{k} ({' -> '.join(str(r) for r in p.schedule.levels)}, <= {p.schedule.max_iterations} "
                        f"it/level)" for k, p in PRESETS.items())
    s = subparsers.add_parser(
        "reconstruct", help="fit the textures to a capture (the paper's two steps, coarse to fine) into a run directory",
        description="Fit diffuse albedo, specular gain, a normal map, ambient and the roughness blend to a capture "
                    "(the paper's two-step, coarse-to-fine optimization; docs/reconstruction.md). Prints the "
                    "automatic choices and a plan (frames, records, levels, estimated time and memory) first; "
                    "--dry-run prints only that.")
    s.add_argument("capture", type=Path, metavar="CAPTURE", help="capture folder or its capture.json "
                   "(docs/capture-format.md)")
    s.add_argument("--out", type=Path, required=True, metavar="RUN_DIR",
                   help="run directory to write: new or empty (required; with --resume: the interrupted run)")
    s.add_argument("--preset", choices=("auto",) + tuple(PRESETS), default="auto",
                   help=f"schedule: auto (paper on a GPU, fast on the CPU), {presets} (default: auto)")
    s.add_argument("--resolution", type=resolution_arg, default="auto", metavar="auto|TEXELS",
                   help="final texture resolution in texels a side, the levels scale with it; auto: the finest of "
                        "the preset's resolution, /2, /4 … at which the capture's pixels are fine enough "
                        "(>= 10 %% of the records keep a weight) (default: auto)")
    s.add_argument("--max-iterations", type=count_arg, default=0, metavar="N",
                   help="iterations per level at most (0: the preset's: paper 3000, fast 600, smoke 800) (default: 0)")
    s.add_argument("--min-iterations", type=count_arg, default=None, metavar="N",
                   help="iterations per level before the convergence rule may stop it (default: the preset's: "
                        "paper 300, fast 150, smoke 300)")
    add_device(s)
    s.add_argument("--seed", type=int, default=0,
                   help="the one random seed (batch order at every level); recorded in config.json (default: 0)")
    s.add_argument("--silhouette-band", type=count_arg, default=None, metavar="PX",
                   help="drop pixels within this many pixels of the mesh outline (default: 3)")
    s.add_argument("--backend", choices=("reference", "fast"), default="reference",
                   help="batch loss: reference (PyTorch autograd, any device) or fast (a fused numba kernel with an "
                        "analytic backward, CPU; with --solver gn also its passes' sums and per-texel solves; the same "
                        "equations, docs/reconstruction.md) (default: reference)")
    s.add_argument("--solver", choices=("auto", "adam", "gn"), default="auto",
                   help="adam: the paper's Adam on 4-frame batches; gn: damped Gauss-Newton on full passes over each "
                        "level's records with an evidence prior (docs/reconstruction.md, \"Solvers\"); auto: chosen "
                        f"after the ray cast, gn with --fit-diffuse-falloff --normal-min-views 3 --evidence-prior auto "
                        f"where the median texel is seen by fewer than {FEW_VIEWS} frames (a short capture), else adam "
                        "(default: auto)")
    s.add_argument("--evidence-prior", type=prior_weights, default=None, metavar="W|W/Wn|auto|W1,W2/Wn2,...",
                   help="--solver gn: weight of the prior that holds thinly seen texels near the coarser level's "
                        "value, relative to the median texel's curvature; 0 fits the paper's loss alone; W/Wn: the "
                        "normal map's Wn, the other maps' W. auto (= "
                        f"{','.join(weight_key(w) for w in AUTO_CHOICES)}) or a list: every level chooses among these by "
                        "how well its maps predict held-out frames (one in 5; docs/reconstruction.md, \"Solvers\") "
                        "(default: 0.01)")
    s.add_argument("--evidence-prior-views", type=nonnegative_float, default=None, metavar="V",
                   help="--solver gn: a texel seen by fewer than V of a level's frames has its evidence prior multiplied "
                        "by V / (its views): one or two looks fit those frames' noise (docs/reconstruction.md, "
                        "\"Solvers\"); 0 = the same weight for every texel (default: 0)")
    s.add_argument("--fit-exposure", choices=("off", "gain", "gain_wb"), default="off",
                   help="fit one exposure gain per training frame (gain_wb: one per frame and RGB channel, white "
                        "balance), mean fixed to 1 per step, for phones that cannot lock exposure / white balance; "
                        "uses the reference backend (default: off, as in the paper)")
    s.add_argument("--fit-diffuse-falloff", action="store_true",
                   help="fit the diffuse angular fall-off from the data: one global β in f_d = (1 - β)·eq. (4) + "
                        "β·k_d/π, trained with the diffuse maps, written to material.json (docs/reconstruction.md); "
                        "uses the reference backend (default: off, β = 0 as in the paper)")
    s.add_argument("--normal-min-views", type=count_arg, default=None, metavar="N",
                   help="a texel that fewer than N of a step's frames see keeps the normal its level started from "
                        "(flat at the first level): one or two views under a co-located flash cannot tell a tilt "
                        "from albedo; 0 trains every seen texel's normal (default: 0)")
    s.add_argument("--normal-lowpass", type=nonnegative_float, default=None, metavar="W",
                   help="weight of a penalty on the normal map's x, y blurred by a Gaussian of 1/64 of the UV square "
                        "(mean over covered texels, beside the mean data term): tilts broader than that are left to "
                        "the mesh (docs/reconstruction.md, \"The normal map's low-pass\"; measured not to help on the "
                        "benchmark heads); 0 = off (default: 0)")
    s.add_argument("--uncertainty", choices=("auto", "on", "off"), default=None,
                   help="write textures/uncertainty.exr, how sure each texel's albedo, normal and gain are (one "
                        "Gauss-Newton pass a step; docs/reconstruction.md); auto: where the texture resolution is "
                        "at most 2048, the pass's memory growing with its square (default: auto)")
    s.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from RUN_DIR/checkpoints/latest.pt (same options) (default: off)")
    s.add_argument("--checkpoint-minutes", type=float, default=None, metavar="MIN",
                   help="write a checkpoint within a level every MIN minutes (0: after every iteration); "
                        "SIGTERM/SIGINT always write one before stopping (default: the preset's, 10)")
    add_allow_outside_paths(s)
    s.add_argument("--ablate", action="append", choices=tuple(k for k in ABLATIONS if k != "full"), metavar="NAME",
                   help="switch off a part of the method, repeatable: "
                        + ", ".join(k for k in ABLATIONS if k != "full") + " (docs/reconstruction.md) (default: none)")
    s.add_argument("--dry-run", action="store_true",
                   help="print the choices and the plan (estimated time and memory), then stop (default: off)")
    s.add_argument("--memory-budget", type=size_mb, default=None, metavar="SIZE",
                   help="the peak memory the run must fit in (GPU memory on a GPU, else resident memory), e.g. 6GB or "
                        "800MB: the plan sets the memory levers (no decoded-record cache, batches in chunks, records in "
                        "host memory, no uncertainty pass) until its estimate fits, or refuses; on a GPU the allocator "
                        "is held to it (docs/reconstruction.md, \"Memory budget\") (default: none, the free memory)")
    s.add_argument("--cast-workers", type=workers_arg, default=1, metavar="N|auto",
                   help="ray-cast the frames in N worker processes (auto: one a CPU, at most 16); the same records; "
                        "on cpu-2c it was slower (docs/benchmarks.md) (default: 1, in this process)")
    s.add_argument("--ignore-memory-estimate", action="store_true",
                   help="run even when the estimated peak memory exceeds the free memory (default: off)")
    add_verbosity(s)
    s.set_defaults(func=run)
