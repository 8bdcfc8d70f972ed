"""Stated limits on the meshes polarface reads, checked before (or while) a file is parsed.

The paper's face meshes have ~10^5-10^6 triangles; the limits leave ample room (16x) and stop a crafted
file (a PLY header announcing 10^12 faces, a glTF accessor `count` without data behind it, a
multi-gigabyte OBJ) before it allocates. Every refusal is an `InputError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

from polarface.errors import InputError

MAX_MESH_FILE_BYTES = 4 << 30  # 4 GiB on disk
MAX_MESH_VERTICES = 1 << 24  # 16.8 M positions / UVs / normals (each)
MAX_MESH_FACES = 1 << 24  # 16.8 M polygons, and triangles once they are fan-triangulated
# What reading an OBJ takes at most (peak, measured by tests/test_hardening_inputs.py): per triangle (its
# corners' indices while parsing; faces, corner UVs and normals as the RawMesh holds them) and per v/vt/vn
# line. At the limits: 2^24 * 300 + 3 * 2^24 * 100 bytes = 9.4 GB at most, within MAX_MESH_READ_BYTES.
OBJ_BYTES_PER_FACE = 300
OBJ_BYTES_PER_VERTEX = 100
MAX_MESH_READ_BYTES = 10 << 30  # the memory a mesh within the limits may take to read (10 GiB)
_PLY_HEADER_BYTES = 1 << 16


def check_mesh_file_size(path: Path) -> None:
    size = Path(path).stat().st_size
    if size > MAX_MESH_FILE_BYTES:
        raise InputError(path, f"mesh file is {size} bytes", expected=f"at most {MAX_MESH_FILE_BYTES} bytes")


def check_count(path: Path | str, what: str, n: int, limit: int) -> None:
    """InputError if `n` (a count announced or reached while parsing) exceeds `limit`."""
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise InputError(path, f"{what} count {n!r} is not a non-negative integer", expected="a valid mesh")
    if n > limit:
        raise InputError(path, f"{what} count {n} exceeds the limit", expected=f"at most {limit} {what}s")


def check_ply_header(path: Path) -> None:
    """Read a PLY header (only) and check its vertex and face element counts."""
    with open(path, "rb") as f:
        head = f.read(_PLY_HEADER_BYTES)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return  # not a (readable) PLY header: plyfile reports it
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "element":
            try:
                n = int(parts[2])
            except ValueError:
                raise InputError(path, f"PLY header: element count {parts[2]!r} is not an integer",
                                 expected="a valid PLY header") from None
            limit = MAX_MESH_FACES if parts[1] == "face" else MAX_MESH_VERTICES
            check_count(path, f"PLY '{parts[1]}' element", n, limit)
