"""Arguments several commands share: --device, --quiet / --verbose, --allow-outside-paths, the console
logging they set, and the parsers of --resolution and of counts."""

from __future__ import annotations

import argparse
import logging
import sys

DEVICE_HELP = ("torch device: auto (a CUDA GPU when torch sees one, else the CPU), cpu, cuda, cuda:N "
               "(default: auto)")


def add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", metavar="DEVICE", help=DEVICE_HELP)


def add_verbosity(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bars or plan, only the result and errors (default: off)")
    g.add_argument("--verbose", "-v", action="store_true",
                   help="also print the library's log messages (reconstruct: what RUN_DIR/reconstruct.log gets) "
                        "and the full trace of a failure on stderr (default: off)")


def add_allow_outside_paths(p: argparse.ArgumentParser, folder: str = "the capture folder") -> None:
    p.add_argument("--allow-outside-paths", action="store_true",
                   help=f"accept manifest paths that lead outside {folder} (`../`, absolute paths, symlinks out) "
                        "(default: off, refused)")


def device(a: argparse.Namespace) -> str:
    """The resolved --device (raises polarface.failures.Failure when CUDA is asked for and absent)."""
    from polarface.device import choose_device

    return choose_device(a.device)[0]


def show_progress(a: argparse.Namespace) -> bool:
    return not getattr(a, "quiet", False)


def console_logging(a: argparse.Namespace) -> logging.Handler | None:
    """With --verbose, the library's log messages (logger 'polarface') also go to stderr."""
    if not getattr(a, "verbose", False):
        return None
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
    h.addFilter(lambda r: not getattr(r, "plan", False))  # the plan is printed already
    lg = logging.getLogger("polarface")
    lg.addHandler(h)
    lg.setLevel(logging.INFO)
    return h


def resolution_arg(text: str):
    """--resolution: 'auto' or a number of texels (at least 4)."""
    if text == "auto":
        return "auto"
    try:
        r = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number of texels, got {text!r}") from None
    if r < 4:
        raise argparse.ArgumentTypeError(f"a texture needs at least 4 texels a side, got {r}")
    return r


def count_arg(text: str) -> int:
    """A count of iterations, retries, ...: 0 or more."""
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected 0 or more, got {v}")
    return v


def nonnegative_float(text: str) -> float:
    """A weight, a length of time, ...: a finite number, 0 or more."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v >= 0.0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, 0 or more, got {text!r}")
    return v


SIZE_UNITS_MB = {"": 1.0, "m": 1.0, "mb": 1.0, "mib": 1.0, "g": 1024.0, "gb": 1024.0, "gib": 1024.0}


def size_mb(text: str) -> float:
    """A memory size in MB (2**20 bytes): `6GB`, `6G`, `800MB`, `1.5gib` or a plain number of MB."""
    t = text.strip().lower().replace(" ", "")
    num = t.rstrip("abcdefghijklmnopqrstuvwxyz")
    unit = t[len(num):]
    try:
        v = float(num)
    except ValueError:
        v = float("nan")
    if unit not in SIZE_UNITS_MB or not (0.0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a size such as 6GB, 800MB or a number of MB, more than 0, got {text!r}")
    return v * SIZE_UNITS_MB[unit]


def workers_arg(text: str):
    """`auto` or a count of worker processes, 1 or more."""
    if text == "auto":
        return text
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected auto or a number of processes, 1 or more, got {text!r}")
    return v
