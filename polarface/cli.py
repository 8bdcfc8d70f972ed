"""The `polarface` command: parses arguments, seeds, calls the library. No math here."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from polarface.errors import InputError


def _device(name: str):
    import torch

    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", f"{name!r} was asked for but torch sees no CUDA device", expected="cpu")
    return torch.device(name)


def cmd_synth(a) -> None:
    from polarface.capture.synth.synth import write_synthetic_capture

    out = write_synthetic_capture(a.out, a.preset, seed=a.seed, noise=a.noise, bits=a.bits,
                                  image_format=a.format, progress=not a.quiet)
    print(f"synthetic capture: {out / 'capture.json'}\nground truth run directory: {out / 'ground_truth'}")


def cmd_inspect(a) -> None:
    from polarface.inspect import inspect_capture

    print(inspect_capture(a.capture, stride=a.stride))


def cmd_render(a) -> None:
    from polarface.render_request import render_request

    written = render_request(a.run_dir, a.cameras, a.out, device=_device(a.device), progress=not a.quiet,
                             filtering=a.filtering)
    print(f"rendered {len(written)} frame(s) to {a.out}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="polarface", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--version", action="version", version="polarface " + __import__("polarface").__version__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic capture (and its ground truth) made by the project itself")
    s.add_argument("out", type=Path, help="capture folder to write")
    s.add_argument("--preset", choices=("tiny", "small", "paper"), default="tiny")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", action="store_true", help="add signal-dependent sensor noise")
    s.add_argument("--bits", type=int, choices=(8, 16), default=16, help="PNG bit depth")
    s.add_argument("--format", choices=("png", "exr"), default="png", help="image format")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("inspect", help="validate a capture and print a summary")
    s.add_argument("capture", type=Path, help="capture folder or capture.json")
    s.add_argument("--stride", type=int, default=0,
                   help="cast every STRIDE-th pixel for the coverage counts (0: chosen per frame, 1: every pixel)")
    s.set_defaults(func=cmd_inspect)

    s = sub.add_parser("render", help="render the frames of a render request from a run directory")
    s.add_argument("run_dir", type=Path)
    s.add_argument("--cameras", type=Path, required=True, help="a render request (capture.json format)")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--device", default="cpu")
    s.add_argument("--filtering", choices=("trilinear", "bilinear"), default="trilinear")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_render)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except InputError as e:
        print(f"polarface: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("polarface: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
