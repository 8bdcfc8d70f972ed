"""The capture folder is read-only to the tool: nothing polarface writes may land inside it.

(Paths *in* a manifest that lead outside the folder are refused by `polarface.capture.manifest`.)
"""

from __future__ import annotations

from pathlib import Path

from polarface.errors import InputError


def capture_root(capture: str | Path) -> Path:
    """The capture folder (resolved) of a capture folder or a capture.json path."""
    p = Path(capture)
    return (p if p.is_dir() or p.suffix.lower() != ".json" else p.parent).resolve()


def refuse_output_inside_capture(out: str | Path, capture: str | Path, what: str = "output folder") -> None:
    """InputError if `out` is the capture folder or lies inside it."""
    root = capture_root(capture)
    o = Path(out).resolve()
    if o == root or root in o.parents:
        raise InputError(out, f"the {what} lies inside the capture folder {root}",
                         expected="a folder outside the capture (polarface never writes into a capture)")


def enclosing_capture(path: str | Path) -> Path | None:
    """The nearest folder at or above `path` (resolved; it need not exist) that holds a capture.json: the
    capture folder `path` lies in, if any."""
    p = Path(path).resolve()
    return next((d for d in (p, *p.parents) if (d / "capture.json").is_file()), None)
