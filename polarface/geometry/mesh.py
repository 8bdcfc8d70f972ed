"""The render mesh: vertices split at UV seams (each triangle has its own UVs), vertex normals and a
MikkTSpace-style tangent frame.

Tangent convention (docs/conventions.md): per-vertex tangents from the UV gradients of the adjacent
triangles (area weighted, accumulated per render vertex, i.e. per unique (position, uv, normal)),
Gram-Schmidt against the vertex normal; bitangent = sign * (n x t), sign the handedness of the UV
mapping. +Y of a tangent-space normal map is +v.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from polarface.io.meshes import RawMesh


@dataclass(frozen=True)
class Mesh:
    positions: np.ndarray  # (V,3) float64, scaled world units
    uvs: np.ndarray  # (V,2) float64, v up (OBJ convention)
    normals: np.ndarray  # (V,3) float64, unit
    tangents: np.ndarray  # (V,4) float64, unit xyz + handedness sign in w
    faces: np.ndarray  # (F,3) int64 into the render vertices
    path: str = ""

    @property
    def n_vertices(self) -> int:
        return len(self.positions)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.positions.min(0), self.positions.max(0)

    def largest_side(self) -> float:
        lo, hi = self.bbox()
        return float((hi - lo).max())

    def scaled(self, scale: float) -> "Mesh":
        """The same mesh with positions multiplied by `scale` (normals and tangents unchanged)."""
        return replace(self, positions=self.positions * float(scale))

    def corner(self, attr: np.ndarray) -> np.ndarray:
        """Per-corner (F,3,C) view of a per-vertex attribute."""
        return attr[self.faces]


def face_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalized face normals (F,3) whose length is twice the triangle area."""
    p = positions[faces]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def _weld(positions: np.ndarray) -> np.ndarray:
    """Index of each position among the unique positions (exact equality)."""
    _, inverse = np.unique(positions, axis=0, return_inverse=True)
    return inverse.reshape(-1)


def _normalize(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = v / np.where(n > 1e-20, n, 1.0)
    if fallback is not None:
        out = np.where(n > 1e-20, out, fallback)
    return out


def build_mesh(raw: RawMesh) -> Mesh:
    """Split a raw mesh into render vertices (unique position/uv/normal) and compute its tangent frame."""
    faces = raw.faces.astype(np.int64)
    f = len(faces)
    weld = _weld(raw.positions)[faces]  # (F,3) welded position ids
    if raw.corner_normals is not None:
        corner_n = _normalize(raw.corner_normals.reshape(-1, 3))
    else:
        fn = face_normals(raw.positions, faces)
        acc = np.zeros((weld.max() + 1, 3))
        for k in range(3):
            np.add.at(acc, weld[:, k], fn)
        corner_n = _normalize(acc[weld.reshape(-1)])
    corner_uv = raw.corner_uvs.reshape(-1, 2).astype(np.float64)
    key = np.concatenate([weld.reshape(-1, 1).astype(np.float64), corner_uv, np.round(corner_n, 9)], axis=1)
    uniq, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    pos_ids = faces.reshape(-1)[first]
    positions = raw.positions[pos_ids].astype(np.float64)
    uvs = corner_uv[first]
    normals = corner_n[first]
    new_faces = inverse.reshape(f, 3)
    tangents = compute_tangents(positions, uvs, normals, new_faces)
    return Mesh(positions, uvs, normals, tangents, new_faces, raw.path)


def compute_tangents(positions, uvs, normals, faces) -> np.ndarray:
    """Per-vertex (V,4) tangents: xyz unit, w = handedness sign (+1 when (t, b, n) is right-handed)."""
    p = positions[faces]
    t = uvs[faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    du1, dv1 = t[:, 1, 0] - t[:, 0, 0], t[:, 1, 1] - t[:, 0, 1]
    du2, dv2 = t[:, 2, 0] - t[:, 0, 0], t[:, 2, 1] - t[:, 0, 1]
    det = du1 * dv2 - du2 * dv1
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    ft = (e1 * dv2[:, None] - e2 * dv1[:, None]) * inv
    fb = (e2 * du1[:, None] - e1 * du2[:, None]) * inv
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1, keepdims=True)
    ft = _normalize(ft) * area
    fb = _normalize(fb) * area
    acc_t = np.zeros_like(positions)
    acc_b = np.zeros_like(positions)
    for k in range(3):
        np.add.at(acc_t, faces[:, k], ft)
        np.add.at(acc_b, faces[:, k], fb)
    n = normals
    tt = acc_t - np.sum(acc_t * n, axis=1, keepdims=True) * n
    # Fallback for vertices without a usable UV gradient: any unit vector orthogonal to n.
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    ortho = _normalize(np.cross(np.cross(n, helper), n))
    tt = _normalize(tt, fallback=ortho)
    sign = np.where(np.sum(np.cross(n, tt) * acc_b, axis=1) < 0.0, -1.0, 1.0)
    return np.concatenate([tt, sign[:, None]], axis=1)
