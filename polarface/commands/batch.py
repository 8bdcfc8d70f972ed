"""`polarface batch`: many captures as Ray tasks, on this machine or a Ray cluster (docs/scale.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from polarface.commands.options import add_allow_outside_paths, add_device, count_arg, resolution_arg
from polarface.config import PRESETS

EXAMPLE = "polarface batch 'captures/*' --out runs"


def _gpus(text: str):
    if text == "auto":
        return "auto"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number of GPUs, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected 0 or more GPUs, got {v}")
    return v


def _cpus(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of CPUs, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected more than 0 CPUs, got {v}")
    return v


def run(a) -> None:
    from polarface.failures import Failure
    from polarface.jobs.batch import BatchOptions, run_batch

    overrides = {"seed": a.seed, "solver": a.solver}
    if a.max_iterations:
        overrides["max_iterations"] = a.max_iterations
    if a.min_iterations is not None:
        overrides["min_iterations"] = a.min_iterations
    if a.checkpoint_minutes is not None:
        overrides["checkpoint_minutes"] = a.checkpoint_minutes
    opts = BatchOptions(preset=a.preset, resolution=a.resolution, device=a.device, overrides=overrides,
                        allow_outside_paths=a.allow_outside_paths, address=a.address, gpus_per_run=a.gpus_per_run,
                        cpus_per_run=a.cpus_per_run, max_retries=a.max_retries, num_cpus=a.num_cpus)
    try:
        doc = run_batch(a.captures, a.out, opts, echo=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        print(f"polarface batch: stopped; run the same command again to do what is left ({a.out})", flush=True)
        raise
    failed = [e for e in doc["runs"] if e.get("status") != "done"]
    if failed:
        raise Failure(f"{len(failed)} of {len(doc['runs'])} captures did not finish ({', '.join(e['name'] for e in failed)})",
                      f"the reasons above and in {a.out / 'batch.json'}; fix them and run the same command again "
                      "(finished runs are kept)")


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "batch", help="many captures as Ray tasks (inspect -> reconstruct -> evaluate -> report), here or on a cluster",
        description="Run every capture as one Ray task (inspect, reconstruct, evaluate, report) into ROOT/<capture "
                    "name>/, on a local Ray instance or, with --address, on an existing Ray cluster (docs/scale.md). "
                    "One line per capture and stage, a table at the end, ROOT/batch.json with every run's metrics. "
                    "A task whose worker dies is retried and resumes from its checkpoint; bad input is reported, not "
                    "retried; run the same command again to do only what is left.")
    s.add_argument("captures", nargs="+", metavar="CAPTURES_GLOB_OR_LIST",
                   help="capture folders (or capture.json files), glob patterns (quote them: 'captures/*') or .txt "
                        "files listing one per line (required)")
    s.add_argument("--out", type=Path, required=True, metavar="ROOT",
                   help="folder for the run directories, batch-state/ and batch.json; on a cluster a path every node "
                        "sees (required)")
    s.add_argument("--preset", choices=("auto",) + tuple(PRESETS), default="auto",
                   help="schedule, as polarface reconstruct --preset; auto is resolved on the node running the task "
                        "(paper on a GPU, fast on a CPU) (default: auto)")
    s.add_argument("--resolution", type=resolution_arg, default="auto", metavar="auto|TEXELS",
                   help="final texture resolution, as polarface reconstruct --resolution (default: auto)")
    s.add_argument("--max-iterations", type=count_arg, default=0, metavar="N",
                   help="iterations per level at most (0: the preset's) (default: 0)")
    s.add_argument("--min-iterations", type=count_arg, default=None, metavar="N",
                   help="iterations per level before the convergence rule may stop it (default: the preset's)")
    s.add_argument("--checkpoint-minutes", type=float, default=None, metavar="MIN",
                   help="checkpoint within a level every MIN minutes: what a lost worker loses at most "
                        "(default: the preset's, 10)")
    s.add_argument("--seed", type=int, default=0, help="the random seed of every run (default: 0)")
    s.add_argument("--solver", choices=("auto", "adam", "gn"), default="auto",
                   help="as polarface reconstruct --solver; auto chooses per capture, after its ray cast, from its "
                        "views per texel (default: auto)")
    add_device(s)
    s.add_argument("--address", default=None, metavar="auto|HOST:PORT|ray://HOST:PORT",
                   help="the Ray cluster to join (auto: the one `ray start` runs on this machine) (default: none, "
                        "start a local Ray instance on this machine)")
    s.add_argument("--gpus-per-run", type=_gpus, default="auto", metavar="auto|G",
                   help="GPUs each task asks Ray for; runs with G > 0 are placed on GPU nodes (auto: 1 if the cluster "
                        "has GPUs, else 0) (default: auto)")
    s.add_argument("--cpus-per-run", type=_cpus, default=1.0, metavar="C",
                   help="CPUs each task asks Ray for (and its torch threads) (default: 1)")
    s.add_argument("--max-retries", type=count_arg, default=3, metavar="N",
                   help="times a task whose worker died is retried, from its checkpoint (default: 3)")
    s.add_argument("--num-cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray instance, without --address (default: all of this machine's)")
    add_allow_outside_paths(s)
    s.set_defaults(func=run)
