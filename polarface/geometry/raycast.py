"""Ray casting against the mesh: Embree (via embreex) as the fast path, a pure PyTorch
Moller-Trumbore reference for tests.

Barycentric convention everywhere: a hit point is (1 - b1 - b2) * v0 + b1 * v1 + b2 * v2.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Hits:
    tri: np.ndarray  # (N,) int64, -1 where the ray missed
    b1: np.ndarray  # (N,) float64
    b2: np.ndarray  # (N,) float64
    t: np.ndarray  # (N,) float64 distance along the (unit) ray; inf where missed

    @property
    def hit(self) -> np.ndarray:
        return self.tri >= 0


def _threads() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


class EmbreeCaster:
    """Embree BVH over the mesh triangles; calls are split over threads (embreex releases the GIL)."""

    chunk = 1 << 18

    def __init__(self, positions: np.ndarray, faces: np.ndarray, threads: int = 0) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, np.ascontiguousarray(positions[faces], dtype=np.float32))
        self.threads = threads or _threads()
        self._pool = ThreadPoolExecutor(self.threads)

    def _map(self, fn, n: int):
        starts = list(range(0, n, self.chunk))
        return list(self._pool.map(fn, starts))

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        n = len(o)

        def run(s):
            return self._scene.run(o[s : s + self.chunk], d[s : s + self.chunk], output=1)

        parts = self._map(run, n) if n else []
        if not parts:
            e = np.zeros(0)
            return Hits(np.zeros(0, np.int64), e, e, e)
        tri = np.concatenate([p["primID"] for p in parts]).astype(np.int64)
        b1 = np.concatenate([p["u"] for p in parts]).astype(np.float64)
        b2 = np.concatenate([p["v"] for p in parts]).astype(np.float64)
        t = np.concatenate([p["tfar"] for p in parts]).astype(np.float64)
        miss = tri < 0
        t[miss] = np.inf
        return Hits(tri, b1, b2, t)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """True where something lies on the segment origin + s*dir, 0 < s < tmax."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        tm = np.ascontiguousarray(tmax, dtype=np.float32)
        n = len(o)

        def run(s):
            sl = slice(s, s + self.chunk)
            return self._scene.run(o[sl], d[sl], dists=tm[sl].copy(), query="OCCLUDED")

        parts = self._map(run, n) if n else [np.zeros(0, np.int32)]
        return np.concatenate(parts) >= 0


def intersect_reference(
    positions: np.ndarray, faces: np.ndarray, origins: np.ndarray, dirs: np.ndarray, chunk: int = 2048
) -> Hits:
    """Brute-force Moller-Trumbore in float64 PyTorch (all rays x all triangles, chunked). For tests."""
    v = torch.as_tensor(positions[faces], dtype=torch.float64)
    v0, e1, e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    o_all = torch.as_tensor(origins, dtype=torch.float64)
    d_all = torch.as_tensor(dirs, dtype=torch.float64)
    tris, b1s, b2s, ts = [], [], [], []
    for s in range(0, len(o_all), chunk):
        o, d = o_all[s : s + chunk, None], d_all[s : s + chunk, None]
        p = torch.cross(d.expand(-1, len(v), -1), e2.expand(len(o), -1, -1), dim=-1)
        det = (e1 * p).sum(-1)
        ok = det.abs() > 1e-14
        inv = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
        tv = o - v0
        u = (tv * p).sum(-1) * inv
        q = torch.cross(tv, e1.expand(len(o), -1, -1), dim=-1)
        w = (d * q).sum(-1) * inv
        t = (e2 * q).sum(-1) * inv
        valid = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-9)
        t = torch.where(valid, t, torch.full_like(t, float("inf")))
        tmin, idx = t.min(dim=1)
        hit = torch.isfinite(tmin)
        rows = torch.arange(len(o))
        tris.append(torch.where(hit, idx, torch.full_like(idx, -1)))
        b1s.append(u[rows, idx])
        b2s.append(w[rows, idx])
        ts.append(tmin)
    return Hits(
        torch.cat(tris).numpy().astype(np.int64),
        torch.cat(b1s).numpy(),
        torch.cat(b2s).numpy(),
        torch.cat(ts).numpy(),
    )
