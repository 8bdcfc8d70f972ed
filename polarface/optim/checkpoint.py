"""Checkpoints: one file, written atomically (temporary file + rename), so an interrupted write
never leaves a broken checkpoint behind.

A checkpoint holds only tensors, numbers, strings, booleans, None, lists, tuples and dicts, and is
read with `torch.load(weights_only=True)`: a checkpoint carrying any other pickled object (which
could run code when unpickled, e.g. in a run directory received from someone else) is refused with
an `InputError` and its payload never runs. numpy arrays are stored as tensors (see `to_storable`).
"""

from __future__ import annotations

import errno
import os
import pickle
from pathlib import Path

import numpy as np
import torch

from polarface.errors import InputError

_REFUSED = ("refused: it holds pickled objects other than tensors, numbers, strings, lists and dicts "
            "(loading it could run code)")


def to_storable(value):
    """`value` with numpy arrays turned into tensors (recursively through dicts, lists and tuples)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: to_storable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_storable(v) for v in value)
    return value


def _write_failure(exc: RuntimeError, path: Path) -> OSError:
    """The OSError behind torch's writer failing (its RuntimeError "[enforce fail at inline_container.cc:...]
    ... file write failed" hides the write's own OSError in its context), naming `path`."""
    cause, seen = exc, set()
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, OSError) and cause.errno is not None:
            return OSError(cause.errno, cause.strerror, str(path))
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return OSError(errno.EIO, f"writing the checkpoint failed (is the disk full? torch: {first[:160]})", str(path))


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write the checkpoint atomically. A failed write (a full disk, no permission) is an OSError naming
    `path`, as every other failed write is (the CLI's one line, exit 3); the previous checkpoint stays."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    try:
        with open(tmp, "wb") as f:  # a file object: a failed write raises the OSError, with its errno
            torch.save(to_storable(payload), f)
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError) and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        if isinstance(e, RuntimeError) and not isinstance(e, NotImplementedError):
            raise _write_failure(e, path) from e
        raise


def load_checkpoint(path: Path) -> dict:
    """The checkpoint's payload; every failure (truncated, foreign, pickle-bearing) is an `InputError`."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"checkpoint {_REFUSED}; {first}",
                         expected="a polarface checkpoint (tensors, numbers, strings, lists, dicts)") from None
    except Exception as e:  # noqa: BLE001  # a truncated or foreign file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"cannot read the checkpoint: {first}", expected="a polarface checkpoint") from None
    if not isinstance(state, dict):
        raise InputError(path, f"checkpoint holds a {type(state).__name__}", expected="a polarface checkpoint (a dict)")
    return state
