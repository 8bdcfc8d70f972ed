"""Atomic file writes: write to a temporary name beside the target, then rename over it.

A reader (or a later `evaluate`) therefore sees either the previous file or the complete new one,
never a half-written file under the final name — whatever stops the writer (SIGKILL, a full disk,
a permission error). On failure the temporary file is removed where that is still possible; one
left behind by a SIGKILL has a hidden `.<name>.<pid>.partial` name that no reader looks for.
"""

from __future__ import annotations

import json
import os
import re
from contextlib import contextmanager
from pathlib import Path

from polarface.io.run_lock import pid_alive


def partial_name(path: Path) -> Path:
    """The temporary name `path` is written under before the rename."""
    return path.with_name(f".{path.name}.{os.getpid()}.partial")


@contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path to write; on success it is renamed to `path`, on failure removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if isinstance(e, OSError) and e.errno is not None:  # name the file meant, not the temporary one
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


@contextmanager
def atomic_files():
    """Several files written as one: yields `stage(path, keep_suffix=False)`, which returns the temporary
    name to write `path` under; when the block succeeds every staged file is renamed to its name, in the
    order staged (stage the main file last: it then appears only once its side files are complete). On
    failure every temporary file is removed and each final name keeps its previous file; an `OSError`
    names the file meant (the one being written when it came). `keep_suffix`: the temporary name ends in
    `path`'s suffix too (for writers that pick the format from it)."""
    staged: list[tuple[Path, Path]] = []

    def stage(path: str | Path, keep_suffix: bool = False) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = partial_name(path)
        tmp = tmp.with_name(tmp.name + path.suffix) if keep_suffix else tmp
        staged.append((tmp, path))
        return tmp

    try:
        yield stage
        for tmp, path in staged:
            os.replace(tmp, path)
    except BaseException as e:
        for tmp, _ in staged:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
        if isinstance(e, OSError) and e.errno is not None and staged:
            meant = {str(t): p for t, p in staged}.get(str(e.filename), staged[-1][1])
            raise OSError(e.errno, e.strerror, str(meant)) from e
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically (temporary file + rename)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj) -> None:
    """Write `obj` as indented JSON (with a final newline) to `path` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


_PARTIAL = re.compile(r"^\..+\.(\d+)\.partial$")


def is_stale_partial(name: str) -> bool:
    """Whether `name` is a temporary name (`.<name>.<pid>.partial`) of a writer that is no longer alive."""
    m = _PARTIAL.match(name)
    return m is not None and int(m.group(1)) != os.getpid() and not pid_alive(int(m.group(1)))


def remove_stale_partials(folder: str | Path) -> list[Path]:
    """Remove the temporary files that writers now dead left below `folder` (`is_stale_partial`: a SIGKILL
    leaves them; no reader looks for them); links are not followed. Returns those removed."""
    removed = []
    for root, _dirs, files in os.walk(folder):
        for name in filter(is_stale_partial, files):
            p = Path(root, name)
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed
