"""Per-pixel observation records: every frame is ray-cast once into these.

A record is 24 bytes (`RECORD_DTYPE`): pixel index, triangle id, quantized barycentrics, target
linear RGB, log2 of the uv footprint, the attenuation M(p) and the frame id. Everything else the
shading needs (uv, position, normal, tangent frame, omega, d, n.omega) is decoded from these plus the
mesh and the frame table by `polarface.geometry.gbuffer.decode`, on the device, per batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from polarface.capture.cameras import Camera, frame_directions
from polarface.geometry.mesh import Mesh
from polarface.geometry.raycast import EmbreeCaster

RECORD_DTYPE = np.dtype(
    [
        ("pixel", "<u4"),  # y * width + x
        ("tri", "<i4"),
        ("bary", "<u2", (2,)),  # b1, b2 quantized to [0, 65535]
        ("rgb", "<f2", (3,)),  # target, linear, colour corrected (0 when there is no target)
        ("log2_footprint", "<f2"),  # log2 of the uv footprint of the pixel (uv units per pixel)
        ("atten", "<f2"),  # flash attenuation M(p)
        ("frame", "<u2"),
    ]
)
BARY_SCALE = 65535.0


@dataclass(frozen=True)
class CastOptions:
    silhouette_band: int = 3  # pixels within this many pixels of the mesh outline are dropped
    min_cos: float = 0.0  # drop records with n.omega_i or n.omega_o <= this (interpolated normal)
    drop_shadowed: bool = True  # drop pixels whose shadow ray to the light is blocked
    drop_clipped: bool = True  # drop pixels with a channel at the top code value (capture.frame_images.clipped_pixels)
    rows_per_chunk: int = 0  # 0: chosen so that a chunk is ~1M rays


@dataclass(frozen=True)
class TriangleTables:
    """Per-triangle constants for record building (float32 where precision allows)."""

    normals: np.ndarray  # (F,3,3) corner normals
    uvs: np.ndarray  # (F,3,2) corner uvs
    ng: np.ndarray  # (F,3) geometric normal (unnormalized)
    p0: np.ndarray  # (F,3) first corner
    uv_jacobian: np.ndarray  # (F,2,3) d uv / d x for points in the triangle's plane

    @classmethod
    def from_mesh(cls, mesh: Mesh) -> "TriangleTables":
        p = mesh.positions[mesh.faces]
        t = mesh.uvs[mesh.faces]
        e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=2)  # (F,3,2)
        dt = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]], axis=2)  # (F,2,2)
        gram = np.einsum("fki,fkj->fij", e, e)
        det = gram[:, 0, 0] * gram[:, 1, 1] - gram[:, 0, 1] ** 2
        det = np.where(np.abs(det) < 1e-30, 1e-30, det)
        inv = np.stack([np.stack([gram[:, 1, 1], -gram[:, 0, 1]], -1),
                        np.stack([-gram[:, 0, 1], gram[:, 0, 0]], -1)], 1) / det[:, None, None]
        jac = np.einsum("fij,fjk,flk->fil", dt, inv, e)  # T (E^T E)^-1 E^T
        return cls(mesh.normals[mesh.faces].astype(np.float32), t.astype(np.float32),
                   np.cross(e[..., 0], e[..., 1]), p[:, 0].copy(), jac.astype(np.float32))


def uv_footprint(tables: TriangleTables, tri: np.ndarray, origin: np.ndarray, d_c: np.ndarray,
                 d_x: np.ndarray, d_y: np.ndarray) -> np.ndarray:
    """uv footprint of pixels from ray differentials: the pixel's ray d_c and its neighbours' (one
    pixel right, d_x; one down, d_y) are intersected with the plane of the hit triangle and the
    offsets mapped to uv by the triangle's uv Jacobian; returns max(|d uv/dx|, |d uv/dy|) in uv
    units per pixel."""
    ng = tables.ng[tri]
    q = np.einsum("ij,ij->i", tables.p0[tri] - origin, ng)

    def hit(d):
        dn = np.einsum("ij,ij->i", d, ng)
        return (q / np.where(np.abs(dn) < 1e-20, 1e-20, dn))[:, None] * d

    xc = hit(d_c.astype(np.float64))
    jac = tables.uv_jacobian[tri]
    out = []
    for d in (d_x, d_y):
        delta = (hit(d.astype(np.float64)) - xc).astype(np.float32)
        duv = np.einsum("fij,fj->fi", jac, delta)
        out.append(np.einsum("ij,ij->i", duv, duv))
    return np.sqrt(np.maximum(out[0], out[1]))


@dataclass(frozen=True)
class FrameHits:
    """What each pixel centre of a frame sees: (H,W) arrays; tri = -1 for background."""

    tri: np.ndarray  # int32
    b1: np.ndarray  # float32
    b2: np.ndarray  # float32
    t: np.ndarray  # float32, distance from the camera centre along the unit ray

    @property
    def hit(self) -> np.ndarray:
        return self.tri >= 0


def cast_frame(caster: EmbreeCaster, camera: Camera, rows_per_chunk: int = 0,
               directions: np.ndarray | None = None) -> FrameHits:
    """Ray-cast every pixel centre of a frame (distortion applied), in chunks of rows."""
    w, h = camera.intrinsics.width, camera.intrinsics.height
    dirs = frame_directions(camera) if directions is None else directions
    rpc = rows_per_chunk or max(1, (1 << 20) // max(w, 1))
    tri = np.full((h, w), -1, np.int32)
    b1 = np.zeros((h, w), np.float32)
    b2 = np.zeros((h, w), np.float32)
    t = np.full((h, w), np.inf, np.float32)
    centre = camera.centre.astype(np.float32)
    for y0 in range(0, h, rpc):
        rows = slice(y0, min(h, y0 + rpc))
        d = dirs[rows, :w].reshape(-1, 3)
        hits = caster.intersect(np.broadcast_to(centre, d.shape), d)
        tri[rows] = hits.tri.reshape(-1, w)
        b1[rows] = hits.b1.reshape(-1, w)
        b2[rows] = hits.b2.reshape(-1, w)
        t[rows] = hits.t.reshape(-1, w)
    return FrameHits(tri, b1, b2, t)


def build_frame_records(
    caster: EmbreeCaster,
    mesh: Mesh,
    camera: Camera,
    light_position: np.ndarray,
    frame_id: int,
    *,
    image: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    attenuation: np.ndarray | None = None,
    options: CastOptions = CastOptions(),
    hits: FrameHits | None = None,
    tables: TriangleTables | None = None,
) -> np.ndarray:
    """Ray-cast one frame (pixel centres, distortion applied) into a structured array of records.

    image: (H,W,3) linear target or None; mask: (H,W) bool, True = usable; attenuation: (H,W) M(p).
    Pixels are dropped when they miss the mesh, lie within `silhouette_band` pixels of its outline,
    are masked out, see the surface from behind or at n.omega <= min_cos, or (light away from the
    camera) are in shadow. `tables`: the mesh's `TriangleTables`, when the caller keeps them for many frames.
    """
    if not 0 <= frame_id <= 0xFFFF:
        raise ValueError(f"frame id {frame_id} does not fit a record (at most 65536 frames)")
    intr = camera.intrinsics
    w = intr.width
    rpc = options.rows_per_chunk or max(1, (1 << 20) // max(w, 1))
    dirs = frame_directions(camera)
    hits = hits if hits is not None else cast_frame(caster, camera, rpc, dirs)
    usable = hits.hit
    if options.silhouette_band > 0:
        usable = ndimage.binary_erosion(usable, iterations=options.silhouette_band, border_value=0)
    if mask is not None:
        usable = usable & mask
    light_position = np.asarray(light_position, dtype=np.float64)
    centre = camera.centre
    colocated = is_colocated(light_position, centre)
    tables = tables if tables is not None else TriangleTables.from_mesh(mesh)
    py_all, px_all = np.nonzero(usable)
    chunks = []
    step = 1 << 20
    for s in range(0, len(px_all), step):
        px, py = px_all[s:s + step], py_all[s:s + step]
        tri = hits.tri[py, px]
        b1 = hits.b1[py, px].clip(0, 1)
        b2 = hits.b2[py, px].clip(0, 1)
        b = np.stack([1.0 - b1 - b2, b1, b2], axis=1)[:, :, None]
        d = dirs[py, px]
        n = (tables.normals[tri] * b).sum(1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        keep = np.einsum("ij,ij->i", n, d) < -options.min_cos
        if not colocated:  # (co-located: n.w_i = n.w_o, tested above)
            x = centre + hits.t[py, px].astype(np.float64)[:, None] * d
            to_light = light_position - x
            keep &= np.einsum("ij,ij->i", n, to_light) > options.min_cos * np.linalg.norm(to_light, axis=1)
            if options.drop_shadowed and keep.any():
                k = np.flatnonzero(keep)
                keep[k[shadowed(caster, x[k], n[k], light_position)]] = False
        if not keep.any():
            continue
        tri, b1, b2, px, py = tri[keep], b1[keep], b2[keep], px[keep], py[keep]
        fp = uv_footprint(tables, tri, centre[None, :], dirs[py, px], dirs[py, px + 1], dirs[py + 1, px])
        rec = np.zeros(len(tri), RECORD_DTYPE)
        rec["pixel"] = py * w + px
        rec["tri"] = tri
        rec["bary"][:, 0] = np.rint(b1 * BARY_SCALE)
        rec["bary"][:, 1] = np.rint(b2 * BARY_SCALE)
        if image is not None:
            rec["rgb"] = image[py, px, :3]
        rec["log2_footprint"] = np.log2(np.maximum(fp, 1e-12))
        rec["atten"] = 1.0 if attenuation is None else attenuation[py, px]
        rec["frame"] = frame_id
        chunks.append(rec)
    if not chunks:
        return np.zeros(0, RECORD_DTYPE)
    return np.concatenate(chunks)


def is_colocated(light_position: np.ndarray, camera_centre: np.ndarray) -> bool:
    """The light sits at the camera centre (to 1e-9 world units): n·ω_i = n·ω_o and nothing the camera
    sees is in shadow."""
    return bool(np.linalg.norm(np.asarray(light_position, np.float64) - camera_centre) < 1e-9)


def shadowed(caster: EmbreeCaster, x: np.ndarray, n: np.ndarray, light_position: np.ndarray) -> np.ndarray:
    """True where the segment from surface point x (offset along its normal) to the light is blocked."""
    to_light = np.asarray(light_position, dtype=np.float64) - x
    dist = np.linalg.norm(to_light, axis=1)
    wi = to_light / np.maximum(dist, 1e-20)[:, None]
    eps = 1e-4
    return caster.occluded(x + eps * n, wi, np.maximum(dist - 2 * eps, 0.0))


@dataclass
class Records:
    """Records as torch tensors (SoA, 24 bytes a record) on any device."""

    pixel: torch.Tensor  # (N,) int32
    tri: torch.Tensor  # (N,) int32
    bary: torch.Tensor  # (N,2) int16 holding uint16 bits
    rgb: torch.Tensor  # (N,3) float16
    log2_footprint: torch.Tensor  # (N,) float16
    atten: torch.Tensor  # (N,) float16
    frame: torch.Tensor  # (N,) int16

    @classmethod
    def from_numpy(cls, rec: np.ndarray) -> "Records":
        return cls(
            pixel=torch.from_numpy(rec["pixel"].astype(np.int32)),
            tri=torch.from_numpy(rec["tri"].astype(np.int32)),
            bary=torch.from_numpy(np.ascontiguousarray(rec["bary"]).view(np.int16)),
            rgb=torch.from_numpy(np.ascontiguousarray(rec["rgb"])),
            log2_footprint=torch.from_numpy(np.ascontiguousarray(rec["log2_footprint"])),
            atten=torch.from_numpy(np.ascontiguousarray(rec["atten"])),
            frame=torch.from_numpy(rec["frame"].astype(np.int16)),
        )

    def fields(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def __len__(self) -> int:
        return int(self.tri.shape[0])

    def select(self, idx: torch.Tensor) -> "Records":
        return Records(**{k: v[idx] for k, v in self.fields().items()})

    def slice(self, start: int, stop: int) -> "Records":
        """Records start … stop − 1 (views, no copy)."""
        return Records(**{k: v[start:stop] for k, v in self.fields().items()})

    def to(self, device, non_blocking: bool = False) -> "Records":
        return Records(**{k: v.to(device, non_blocking=non_blocking) for k, v in self.fields().items()})

    def pin_memory(self) -> "Records":
        """A copy in page-locked host memory, from which copies to a GPU can run asynchronously."""
        return Records(**{k: v.pin_memory() for k, v in self.fields().items()})

    @property
    def device(self) -> torch.device:
        return self.tri.device

    @property
    def nbytes(self) -> int:
        return sum(v.element_size() * v.numel() for v in self.fields().values())

    @staticmethod
    def cat(parts: list["Records"]) -> "Records":
        keys = Records.__dataclass_fields__
        return Records(**{k: torch.cat([getattr(p, k) for p in parts]) for k in keys})

    def frame_ids(self) -> torch.Tensor:
        """(N,) int64 frame ids (uint16 values held in int16 bits, as `bary`)."""
        return self.frame.long() & 0xFFFF

    def barycentrics(self, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.bary.to(torch.int32) & 0xFFFF
        b = q.to(dtype) / BARY_SCALE
        return b[:, 0], b[:, 1]


def count_hits(caster: EmbreeCaster, camera: Camera, stride: int = 1) -> int:
    """How many pixels of the frame see the mesh; with stride > 1 every stride-th pixel centre in x and
    y is cast and the count scaled up (an estimate)."""
    w, h = camera.intrinsics.width, camera.intrinsics.height
    d = frame_directions(camera)[0:h:stride, 0:w:stride].reshape(-1, 3)
    hits = caster.intersect(np.broadcast_to(camera.centre, d.shape), d)
    return int(round(hits.hit.sum() * (w * h) / max(d.shape[0], 1)))
