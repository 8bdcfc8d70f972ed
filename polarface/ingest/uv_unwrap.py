"""UVs for a mesh that has none: xatlas charts, packed into one square atlas with a gap (padding)
between charts chosen for the texture size.

xatlas runs in a child process with a time limit (`xatlas_worker`): on closed meshes it has been
seen to run for minutes or to crash the interpreter, and either must end in one clear line, not a
hung or dead `polarface`. The mesh's own positions, triangles (same order) and normals are kept;
exactly coincident vertices are welded first so the charts follow the surface, not the file's
vertex order.

Padding: `padding` texels at `texture_size` (default max(2, texture_size / 512): 8 at 4096, so the
coarsest level of the paper schedule, 1/8 of the final size, still has a texel between charts).
The charts are packed at about texture_size texels across and scaled uniformly into [0, 1]; the
padding actually reached at texture_size is reported (`UnwrapReport.padding_texels`).
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from polarface.errors import InputError, require_optional
from polarface.io.meshes import RawMesh

DEFAULT_TEXTURE_SIZE = 4096
DEFAULT_TIME_LIMIT = 300.0  # seconds
_FILL_GUESS = 0.6  # share of the atlas that xatlas's charts typically cover (measured 0.6 on the synthetic head)


def default_padding(texture_size: int) -> int:
    """Texels between charts at `texture_size`: max(2, texture_size // 512)."""
    return max(2, int(texture_size) // 512)


@dataclass(frozen=True)
class UnwrapReport:
    """What `unwrap` did: kept (the mesh had UVs), charts, atlas size xatlas packed at (texels),
    padding_texels (the gap between charts at texture_size), seconds."""

    kept: bool
    charts: int = 0
    atlas_size: int = 0
    padding_texels: float = 0.0
    seconds: float = 0.0


def _surface_area(positions: np.ndarray, faces: np.ndarray) -> float:
    p = positions[faces]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def _run_worker(path: str, positions, faces, texels_per_unit: float, padding: int, time_limit: float) -> dict:
    require_optional("xatlas", "capture", "polarface uv")  # here, or the worker's failure would blame the mesh
    with tempfile.TemporaryDirectory(prefix="polarface-uv-") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, positions=positions, faces=faces, texels_per_unit=texels_per_unit, padding=padding)
        cmd = [sys.executable, "-m", "polarface.ingest.xatlas_worker", str(src), str(dst)]
        try:
            done = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=time_limit)
        except subprocess.TimeoutExpired:
            raise InputError(path, f"xatlas did not finish within the time limit of {time_limit:g} s (it can hang on "
                             "closed meshes)", key="--time-limit",
                             expected="an open mesh (cut the back of the head or the neck open), a longer "
                             "--time-limit, or UVs from your photogrammetry tool") from None
        if done.returncode != 0 or not dst.is_file():
            last = (done.stderr or "").strip().splitlines()
            why = f"signal {-done.returncode}" if done.returncode < 0 else f"exit code {done.returncode}"
            raise InputError(path, f"xatlas failed ({why}" + (f": {last[-1][:200]}" if last else "") + ")",
                             expected="a mesh xatlas can unwrap: open, manifold, without degenerate triangles; "
                             "or UVs from your photogrammetry tool")
        with np.load(dst, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}


def unwrap(mesh: RawMesh, *, texture_size: int = DEFAULT_TEXTURE_SIZE, padding: int | None = None,
           time_limit: float = DEFAULT_TIME_LIMIT, force: bool = False) -> tuple[RawMesh, UnwrapReport]:
    """The mesh with UVs: its own if it has some (unless `force`), else xatlas's (see the module doc).
    Raises InputError naming the mesh when xatlas hangs past `time_limit` seconds or fails."""
    import time

    if mesh.has_uvs and not force:
        return mesh, UnwrapReport(kept=True)
    if texture_size < 16:
        raise InputError("--texture-size", f"{texture_size} is too small", expected="at least 16 texels")
    pad = default_padding(texture_size) if padding is None else int(padding)
    if pad < 0:
        raise InputError("--padding", f"{pad} is negative", expected="texels >= 0")
    t0 = time.perf_counter()
    welded, inverse = np.unique(mesh.positions, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[mesh.faces]
    area = _surface_area(welded, faces)
    if not area > 0:
        raise InputError(mesh.path, "mesh has zero surface area", expected="a mesh with non-degenerate triangles")
    # charts' area at tpu texels per unit ~ area * tpu^2 ~ fill * texture_size^2
    tpu = texture_size * math.sqrt(_FILL_GUESS / area)
    pad_atlas = math.ceil(pad * 1.25)  # margin for an atlas somewhat larger than texture_size
    out = _run_worker(mesh.path, welded, faces, tpu, pad_atlas, time_limit)
    side = max(int(out["width"]), int(out["height"]))
    reached = pad_atlas * texture_size / side
    if reached < pad:  # the atlas came out larger than guessed: pack again with the padding scaled up
        pad_atlas = math.ceil(pad * side / texture_size) + 1
        out = _run_worker(mesh.path, welded, faces, tpu, pad_atlas, time_limit)
        side = max(int(out["width"]), int(out["height"]))
        reached = pad_atlas * texture_size / side
    corner = out["corner_uvs"] / side  # uniform scale: charts keep their aspect
    corner[..., 1] = 1.0 - corner[..., 1]  # xatlas rows go down; the OBJ convention's v goes up
    report = UnwrapReport(kept=False, charts=int(out["charts"]), atlas_size=side, padding_texels=float(reached),
                          seconds=time.perf_counter() - t0)
    return replace(mesh, corner_uvs=corner, has_uvs=True), report
