"""Wavefront OBJ reading (streamed line by line, with line-numbered errors)."""

from __future__ import annotations

from array import array
from pathlib import Path

import numpy as np

from polarface.errors import InputError
from polarface.io.mesh_limits import (
    MAX_MESH_FACES,
    MAX_MESH_VERTICES,
    check_count,
)
from polarface.io.meshes.raw import RawMesh, fan_triangulate, refuse_missing_uvs

_MISSING = -(2**31)  # marks an absent vt/vn reference in an OBJ face corner (the int32 minimum)
MAX_OBJ_LINE = 1 << 20  # bytes in a logical line (a face of ~100 000 corners)


def _resolve(token: str, count: int) -> int:
    """One OBJ index (1-based, or negative = relative to the elements read so far) -> 0-based."""
    idx = int(token)
    if abs(idx) > MAX_MESH_VERTICES:  # also keeps it within the int32 the corners are stored in
        raise ValueError(f"index {token[:20]}{'...' if len(token) > 20 else ''} exceeds the limit of "
                         f"{MAX_MESH_VERTICES} elements")
    if idx > 0:
        return idx - 1
    return count + idx if idx < 0 else -1


def _obj_lines(path: Path):
    """The file's logical lines (backslash continuations joined), streamed, each at most MAX_OBJ_LINE bytes.
    A line holding a NUL byte is not OBJ text (an InputError at once) — but for NULs alone after the last
    line (ZBrush ends its files with one)."""
    pending, n = b"", 0

    def refuse(why: str) -> InputError:
        return InputError(path, f"line {n + 1}: {why}", expected="an OBJ file (text)")

    with open(path, "rb") as f:
        while raw := f.readline(MAX_OBJ_LINE + 1):
            if b"\0" in raw:
                if raw.strip(b"\0") or f.read(1):
                    raise refuse("holds a NUL byte, not OBJ text")
                break
            if len(raw) > MAX_OBJ_LINE or len(pending) + len(raw) > MAX_OBJ_LINE:
                raise refuse(f"longer than {MAX_OBJ_LINE} bytes, not OBJ text")
            line = raw.rstrip(b"\r\n")
            if line.endswith(b"\\"):
                pending += line[:-1] + b" "
                continue
            n += 1
            yield (pending + line).decode("utf-8", errors="replace")
            pending = b""
    if pending:
        yield pending.decode("utf-8", errors="replace")


class _Table:
    """A growing table of float64 rows (v, vt, vn), stored compactly (8 bytes a value)."""

    def __init__(self, width: int) -> None:
        self.width, self.values, self.n = width, array("d"), 0

    def add(self, tokens: list[str]) -> None:
        self.values.extend(float(t) for t in tokens)
        self.n += 1

    def numpy(self) -> np.ndarray:
        return np.frombuffer(self.values, dtype=np.float64).reshape(-1, self.width) if self.n else \
            np.zeros((0, self.width))


def read_obj(path: Path, require_uvs: bool = True) -> RawMesh:
    """Parse a Wavefront OBJ: v, vt, vn, f (all index forms, negative indices, n-gons); others ignored.
    Parsed into typed arrays (4 bytes a corner index, 8 a coordinate): at most `OBJ_BYTES_PER_FACE` a
    triangle and `OBJ_BYTES_PER_VERTEX` a v/vt/vn line (`polarface.io.mesh_limits`)."""
    verts, uvs, normals = _Table(3), _Table(2), _Table(3)
    vi, ti, ni = array("i"), array("i"), array("i")
    sizes = array("i")
    face_lines = array("q")
    triangles = 0  # once fan-triangulated: at most MAX_MESH_FACES
    for lineno, line in enumerate(_obj_lines(path), start=1):
        parts = line.split()
        if not parts:
            continue
        key = parts[0]
        try:
            if key == "v":
                if len(parts) < 4:
                    raise ValueError("a vertex needs 3 coordinates")
                verts.add(parts[1:4])
                if verts.n > MAX_MESH_VERTICES:
                    check_count(path, "vertex", verts.n, MAX_MESH_VERTICES)
            elif key == "vt":
                if len(parts) < 2:
                    raise ValueError("a texture coordinate needs at least 1 value")
                uvs.add(parts[1:3] if len(parts) >= 3 else [parts[1], "0"])
                if uvs.n > MAX_MESH_VERTICES:
                    check_count(path, "texture coordinate", uvs.n, MAX_MESH_VERTICES)
            elif key == "vn":
                if len(parts) < 4:
                    raise ValueError("a normal needs 3 components")
                normals.add(parts[1:4])
                if normals.n > MAX_MESH_VERTICES:
                    check_count(path, "normal", normals.n, MAX_MESH_VERTICES)
            elif key == "f":
                if len(parts) < 4:
                    raise ValueError("a face needs at least 3 corners")
                nv, nt, nn = verts.n, uvs.n, normals.n
                for corner in parts[1:]:
                    refs = corner.split("/")
                    vi.append(_resolve(refs[0], nv))
                    ti.append(_resolve(refs[1], nt) if len(refs) > 1 and refs[1] else _MISSING)
                    ni.append(_resolve(refs[2], nn) if len(refs) > 2 and refs[2] else _MISSING)
                sizes.append(len(parts) - 1)
                triangles += len(parts) - 3
                if triangles > MAX_MESH_FACES:
                    check_count(path, "triangle", triangles, MAX_MESH_FACES)
                face_lines.append(lineno)
        except ValueError as exc:
            raise InputError(path, f"line {lineno}: cannot parse '{line.strip()[:80]}': {exc}",
                             expected="valid OBJ syntax") from None
    positions, uv_table, normal_table = verts.numpy(), uvs.numpy(), normals.numpy()
    has_uvs = uv_table.shape[0] > 0
    if not has_uvs:
        refuse_missing_uvs(path, "no 'vt' lines found", require_uvs)
    if not sizes:
        raise InputError(path, "mesh is empty: no 'f' lines found", expected="at least one face")
    vi_a, ti_a, ni_a = (np.frombuffer(a, dtype=np.int32) for a in (vi, ti, ni))
    lines = (np.frombuffer(face_lines, dtype=np.int64), np.cumsum(np.frombuffer(sizes, dtype=np.int32)))
    _check_obj_refs(path, vi_a, positions.shape[0], "vertex", lines, required=True)
    if has_uvs:
        _check_obj_refs(path, ti_a, uv_table.shape[0], "texture coordinate (vt)", lines, required=True)
    has_normals = normal_table.shape[0] > 0 and not (ni_a == _MISSING).any()
    if has_normals:
        _check_obj_refs(path, ni_a, normal_table.shape[0], "normal (vn)", lines, required=True)
    tri = fan_triangulate(np.frombuffer(sizes, dtype=np.int32))
    return RawMesh(
        positions=positions,
        faces=vi_a[tri].astype(np.int64),
        corner_uvs=uv_table[ti_a[tri]] if has_uvs else np.zeros((len(tri), 3, 2)),
        corner_normals=normal_table[ni_a[tri]] if has_normals else None,
        path=str(path),
        has_uvs=has_uvs,
    )


def _check_obj_refs(path: Path, refs: np.ndarray, count: int, what: str, lines: tuple[np.ndarray, np.ndarray],
                    required: bool) -> None:
    """Error on a face corner whose reference is missing (when required) or out of range. `lines`: each
    face's line number and the running count of corners up to it (to name the line)."""
    face_line, corner_end = lines
    missing = refs == _MISSING
    if required and missing.any():
        line = int(face_line[np.searchsorted(corner_end, np.argmax(missing), side="right")])
        raise InputError(path, f"line {line}: face corner has no {what} index although the file has them",
                         expected="every face written with a " + what + " index")
    bad = ~missing & ((refs < 0) | (refs >= count))
    if bad.any():
        line = int(face_line[np.searchsorted(corner_end, np.argmax(bad), side="right")])
        raise InputError(path, f"line {line}: face {what} index out of range", expected=f"1..{count} or -{count}..-1")
