"""`polarface synth`: a synthetic capture made by the project itself, with its ground truth."""

from __future__ import annotations

from pathlib import Path

from polarface.commands.options import add_verbosity, show_progress

EXAMPLE = "polarface synth my_capture --preset tiny"


def run(a) -> None:
    from polarface.jobs.synth.synth import write_synthetic_capture

    out = write_synthetic_capture(a.out, a.preset, seed=a.seed, noise=a.noise, bits=a.bits,
                                  image_format=a.format, progress=show_progress(a), head=a.head)
    print(f"synthetic capture: {out / 'capture.json'}\nground truth run directory: {out / 'ground_truth'}")


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "synth", help="write a synthetic capture (and its ground truth) to try the pipeline on",
        description="Write a synthetic capture in the capture format (docs/capture-format.md): a head mesh with "
                    "UVs, cross- and parallel-polarized flash frames rendered from known textures, and those "
                    "textures as a run directory in OUT/ground_truth/.")
    s.add_argument("out", type=Path, metavar="OUT", help="capture folder to write (created; must not hold a capture)")
    from polarface.jobs.synth.presets import PRESETS

    s.add_argument("--preset", choices=tuple(PRESETS), default="tiny",
                   help="size: " + "; ".join(f"{name}: {p.describe()}" for name, p in PRESETS.items())
                        + " (default: tiny)")
    s.add_argument("--seed", type=int, default=0, help="random seed of the camera path and noise (default: 0)")
    s.add_argument("--noise", action="store_true", help="add signal-dependent sensor noise (default: noise-free)")
    s.add_argument("--bits", type=int, choices=(8, 16), default=16, help="PNG bit depth, bits per channel (default: 16)")
    s.add_argument("--format", choices=("png", "exr"), default="png",
                   help="frame image format: png (sRGB) or exr (linear float) (default: png)")
    s.add_argument("--head", choices=("procedural", "lee-perry-smith"), default="procedural",
                   help="the head: procedural, or the shipped Lee Perry-Smith scan (CC BY 3.0; credited in the "
                        "capture) (default: procedural)")
    add_verbosity(s)
    s.set_defaults(func=run)
