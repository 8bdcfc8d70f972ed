"""Records of a whole capture: the per-frame records of `geometry.records` for every frame asked for,
each frame ray-cast once, its pixels decoded to linear colour (optionally cached on disk, one .npy a
frame)."""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path

import numpy as np

from polarface.capture.frame_images import clipped_pixels, load_attenuation, load_frame_image, load_mask
from polarface.geometry.capture_geometry import Capture
from polarface.geometry.raycast import EmbreeCaster
from polarface.geometry.records import (
    RECORD_DTYPE,
    CastOptions,
    Records,
    TriangleTables,
    build_frame_records,
)
from polarface.io.atomic import atomic_path, write_text_atomic
from polarface.progress import progress as progress_bar

log = logging.getLogger(__name__)


def _cache_key(capture: Capture, index: int, options: CastOptions, use_attenuation: bool) -> str:
    f = capture.frames[index]
    payload = json.dumps({
        "file": str(f.file_path), "mtime": f.file_path.stat().st_mtime_ns if f.file_path.exists() else 0,
        "c2w": np.round(f.camera.c2w, 10).tolist(), "light": np.round(f.light_position, 10).tolist(),
        "opts": asdict(options), "atten": use_attenuation, "mask": str(f.mask_path),
        "mesh": [capture.mesh.n_vertices, capture.mesh.n_faces, float(capture.mesh.positions.sum())],
        "version": RECORD_DTYPE.descr.__repr__(),
    }, sort_keys=True)
    return hashlib.sha1(payload.encode()).hexdigest()[:16]


def frame_records(capture: Capture, caster: EmbreeCaster, index: int, options: CastOptions,
                  use_attenuation: bool = True, counts: dict | None = None,
                  tables: TriangleTables | None = None) -> np.ndarray:
    """Records of one frame of the capture (structured array). `counts`, when given, receives
    "clipped": the frame's clipped pixels inside its mask (the whole frame without one), dropped from
    the records when options.drop_clipped."""
    f = capture.frames[index]
    image, mask = load_frame_image(capture.manifest, f), load_mask(f)
    clipped = clipped_pixels(image, f, capture.manifest.color_correction)
    if counts is not None:
        counts["clipped"] = int((clipped if mask is None else clipped & mask).sum())
    if options.drop_clipped and clipped.any():
        mask = ~clipped if mask is None else mask & ~clipped
    return build_frame_records(
        caster, capture.mesh, f.camera, f.light_position, index, image=image, mask=mask,
        attenuation=load_attenuation(f) if use_attenuation else None, options=options, tables=tables)


# --- frames cast in worker processes (frames are independent; the record building is single-threaded numpy)
MIN_FRAMES_PER_WORKER = 4  # fewer frames to cast than this per worker: in this process (a worker starts in ~2 s)
_worker: dict = {}


def cast_workers() -> int:
    """The worker processes `build_capture_records` uses by default: the CPUs this process may run on
    (at most 16); 1 casts in this process."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(n, 16))


def _worker_context():
    """`forkserver` processes: forked from a clean server (none of this process's threads, whose torch,
    Embree and numba pools make a plain fork unsafe), with nothing preloaded — a preload would make the
    server run the caller's main script, as `spawn` does for every worker, and a script without a
    `__main__` guard would start over. Each worker imports what it unpickles (~1-2 s, in parallel). None
    where the platform has no forkserver (Windows): the frames are cast in this process."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return None
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([])
    return ctx


def _init_worker(capture: Capture, options: CastOptions, use_attenuation: bool) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop, and stops its workers
    _worker.update(capture=capture, options=options, atten=use_attenuation,
                   caster=EmbreeCaster(capture.mesh.positions, capture.mesh.faces, threads=1),
                   tables=TriangleTables.from_mesh(capture.mesh))


def _cast_in_worker(index: int) -> tuple[int, np.ndarray, dict]:
    w, counts = _worker, {}
    rec = frame_records(w["capture"], w["caster"], index, w["options"], w["atten"], counts, w["tables"])
    return index, rec, counts


def _header_fits(cf: Path, max_records: int) -> bool:
    """Whether the .npy header of `cf` describes what a frame's cache holds, read before any array is
    allocated: RECORD_DTYPE, one axis, at most `max_records` (one a pixel) and the file's own size."""
    with open(cf, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f, max_header_size=10000)
        start = f.tell()
    return (dtype == RECORD_DTYPE and len(shape) == 1 and 0 <= shape[0] <= max_records
            and start + shape[0] * RECORD_DTYPE.itemsize == cf.stat().st_size)


def _cached(cf: Path, max_records: int) -> tuple[np.ndarray | None, dict]:
    """A frame's cached records and counts, or (None, {}) where there are none or they are damaged (a
    header claiming more than `max_records`, the frame's pixel count, included: it is never allocated)."""
    if not cf.exists():
        return None, {}
    try:  # never pickle; a damaged or foreign cache file is cast again
        if not _header_fits(cf, max_records):
            return None, {}
        rec = np.load(cf, allow_pickle=False)
        rec = rec if rec.dtype == RECORD_DTYPE and rec.ndim == 1 else None
        counts = json.loads(cf.with_suffix(".json").read_text())
        rec = rec if isinstance(counts, dict) and isinstance(counts.get("clipped"), int) else None
    except (OSError, ValueError, EOFError):
        return None, {}
    return (rec, counts) if rec is not None else (None, {})


def _store(cf: Path, rec: np.ndarray, counts: dict) -> None:
    """The frame's counts, then its records (the .npy last: it marks a complete entry), each written
    atomically: a failed write (a full disk) leaves no temporary file behind."""
    write_text_atomic(cf.with_suffix(".json"), json.dumps(counts))
    with atomic_path(cf) as tmp, open(tmp, "wb") as f:
        np.save(f, rec)


def build_capture_records(capture: Capture, frame_ids: list[int], options: CastOptions = CastOptions(), *,
                       use_attenuation: bool = True, cache_dir: Path | None = None, progress: bool = True,
                       caster: EmbreeCaster | None = None, clipped: dict[int, int] | None = None,
                       workers: int = 1) -> Records:
    """Records of the given frames, concatenated in the order given. With `cache_dir`, each frame's
    records are kept as `<cache_dir>/<frame>-<key>.npy` (and its counts as `.json` beside it) and
    reused when nothing that produced them has changed. `clipped`, when given, receives each frame's
    clipped pixel count (`frame_records`). `workers` > 1: the frames not in the cache are cast by that
    many worker processes (each with its own Embree scene, one thread) when there are at least
    `MIN_FRAMES_PER_WORKER` a worker — the same records, byte for byte (tests/test_records.py)."""
    keys: dict[int, Path | None] = {}
    if cache_dir is not None:
        cache_dir = Path(cache_dir)
        cache_dir.mkdir(parents=True, exist_ok=True)
    found: dict[int, tuple[np.ndarray, dict]] = {}
    for i in frame_ids:
        keys[i] = cache_dir / f"{i:05d}-{_cache_key(capture, i, options, use_attenuation)}.npy" if cache_dir else None
        k = capture.frames[i].camera.intrinsics
        rec, counts = _cached(keys[i], k.width * k.height) if keys[i] is not None else (None, {})
        if rec is not None:
            found[i] = (rec, counts)
    todo = [i for i in dict.fromkeys(frame_ids) if i not in found]
    ctx = _worker_context()
    n_workers = min(workers, len(todo) // MIN_FRAMES_PER_WORKER) if ctx is not None else 1
    bar = progress_bar(total=len(frame_ids), desc="ray-casting frames", unit="frame", enabled=progress, leave=False)
    bar.update(len(frame_ids) - len(todo))

    def done(i: int, rec: np.ndarray, counts: dict) -> None:
        if keys[i] is not None:
            _store(keys[i], rec, counts)
        found[i] = (rec, counts)
        bar.update(1)

    if n_workers > 1:
        pool = ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(capture, options, use_attenuation))
        try:
            for i, rec, counts in pool.map(_cast_in_worker, todo):
                done(i, rec, counts)
        except (BrokenProcessPool, BrokenPipeError, EOFError) as e:  # a worker that could not start or died
            log.warning("ray casting in %d worker processes failed (%s: %s); casting the remaining frames here "
                        "(a script that starts polarface with workers needs `if __name__ == \"__main__\":`)",
                        n_workers, type(e).__name__, e)
        finally:  # an error or a stop here: no frame more is started, the running ones end with their workers
            pool.shutdown(wait=True, cancel_futures=True)
    todo = [i for i in todo if i not in found]
    if todo:
        caster = caster or EmbreeCaster(capture.mesh.positions, capture.mesh.faces)
        tables = TriangleTables.from_mesh(capture.mesh)
        for i in todo:
            counts: dict = {}
            done(i, frame_records(capture, caster, i, options, use_attenuation, counts, tables), counts)
    bar.close()
    if clipped is not None:
        for i in frame_ids:
            clipped[i] = found[i][1]["clipped"]
    parts = [found[i][0] for i in frame_ids]
    return Records.from_numpy(np.concatenate(parts) if parts else np.zeros(0, RECORD_DTYPE))
