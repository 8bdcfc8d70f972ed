"""Writing inside a run directory without following links: a run directory from someone else must not
be able to aim polarface's writes elsewhere (`RUN/textures -> /anywhere`).

`run_output(run_dir, rel)` is the one helper every writer into a run directory uses: each existing
component of `RUN/rel` below `RUN` must be a real folder (the last one, a real file or folder), never
a symbolic link; folders are created on the way. A link, or a file where a folder belongs, is refused
with one line naming the path. (`RUN` itself may be a link: the user named it.)
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from polarface.errors import InputError


def _refuse(path: Path, what: str) -> None:
    raise InputError(path, f"is {what} inside the run directory; polarface does not write through it",
                     expected="a real folder or file (a run directory whose folders lead elsewhere is refused)")


def refuse_links(run_dir: str | Path, rel: str | Path) -> Path:
    """`RUN/rel`, refused (InputError) where a component of it below RUN that exists is a symbolic link or
    (short of the last) not a folder. Creates nothing."""
    p = Path(run_dir)
    parts = Path(rel).parts
    for i, part in enumerate(parts):
        p = p / part
        try:
            mode = os.lstat(p).st_mode
        except FileNotFoundError:
            return Path(run_dir, rel)
        if stat.S_ISLNK(mode):
            _refuse(p, "a symbolic link")
        if i < len(parts) - 1 and not stat.S_ISDIR(mode):
            _refuse(p, "not a folder")
    return p


def run_output(run_dir: str | Path, rel: str | Path, *, folder: bool = False) -> Path:
    """`RUN/rel`, safe to write: no link on the way (`refuse_links`); its parent folders (and itself, with
    `folder`) created."""
    path = refuse_links(run_dir, rel)
    parent = path if folder else path.parent
    p = Path(run_dir)
    for part in parent.relative_to(run_dir).parts:
        p = p / part
        p.mkdir(exist_ok=True)
        refuse_links(run_dir, p.relative_to(run_dir))  # made meanwhile by someone else: look again
    return path
