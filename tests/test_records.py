"""Compact per-pixel records: layout (24 bytes), barycentric quantization, target colours, frame ids,
attenuation, and which pixels are dropped (masks, back-facing, n.omega <= min_cos, shadows)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from polarface.capture.cameras import (
    Camera,
    Intrinsics,
    c2w_opengl_to_opencv,
    look_at_c2w_opengl,
)
from polarface.geometry.gbuffer import FrameTable, MeshTensors, decode
from polarface.geometry.mesh import build_mesh
from polarface.geometry.raycast import EmbreeCaster
from polarface.geometry.records import (
    BARY_SCALE,
    RECORD_DTYPE,
    CastOptions,
    Records,
    build_frame_records,
    cast_frame,
)
from polarface.io.meshes import RawMesh

W, H = 64, 48
BAND0 = CastOptions(silhouette_band=0)


def _camera(c2w_gl, f=60.0):
    return Camera(Intrinsics(f, f, W / 2, H / 2, W, H), c2w_opengl_to_opencv(c2w_gl))


def _camera_at_z(z, f=60.0):
    m = np.eye(4)
    m[2, 3] = z
    return _camera(m, f)


def _quad(size, z=0.0, flip=False):
    """Square of side `size` in the plane z, facing +z (or -z when flipped), uv = xy / size + 0.5."""
    s = size / 2
    pos = np.array([[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    if flip:
        faces = faces[:, ::-1]
    return pos, faces


def _raw(*quads):
    pos, faces, off = [], [], 0
    for p, f in quads:
        pos.append(p)
        faces.append(f + off)
        off += len(p)
    pos, faces = np.concatenate(pos), np.concatenate(faces)
    uv = pos[:, :2] / np.ptp(pos[:, :2], axis=0).max() + 0.5
    return RawMesh(pos, faces, uv[faces], None, "<quads>")


def _sphere(r=1.0, n_lon=96, n_lat=48):
    lon = np.linspace(-np.pi, np.pi, n_lon + 1)
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    lo, la = np.meshgrid(lon, lat)
    pos = r * np.stack([np.cos(la) * np.sin(lo), np.sin(la), np.cos(la) * np.cos(lo)], -1).reshape(-1, 3)
    uv = np.stack([(lo + np.pi) / (2 * np.pi), la / np.pi + 0.5], -1).reshape(-1, 2)
    idx = np.arange(pos.shape[0]).reshape(n_lat + 1, n_lon + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return RawMesh(pos, faces, uv[faces], None, "<sphere>")


def _setup(raw):
    mesh = build_mesh(raw)
    return mesh, EmbreeCaster(mesh.positions, mesh.faces)


def _xy(rec):
    return rec["pixel"] % W, rec["pixel"] // W


def _table(n, centre, light, exposure=None, parallel=None):
    return FrameTable(
        centre=torch.as_tensor(np.broadcast_to(centre, (n, 3)).copy(), dtype=torch.float64),
        light_position=torch.as_tensor(np.broadcast_to(light, (n, 3)).copy(), dtype=torch.float64),
        exposure=torch.as_tensor(np.ones(n) if exposure is None else exposure, dtype=torch.float64),
        parallel=torch.as_tensor(np.zeros(n, bool) if parallel is None else parallel),
    )


@pytest.fixture(scope="module")
def plane():
    """A plane larger than the view (every pixel hits), camera 2 above it."""
    mesh, caster = _setup(_raw(_quad(10.0)))
    return mesh, caster, _camera_at_z(2.0)


# ---------------------------------------------------------------------------------------- layout


def test_record_is_24_bytes(plane):
    assert RECORD_DTYPE.itemsize == 24
    mesh, caster, cam = plane
    rec = build_frame_records(caster, mesh, cam, cam.centre, 0, options=BAND0)
    assert len(rec) == W * H
    assert rec.nbytes == 24 * len(rec)
    r = Records.from_numpy(rec)
    assert len(r) == W * H and r.nbytes == 24 * W * H
    assert Records.cat([r, r.select(torch.arange(10))]).nbytes == 24 * (W * H + 10)


def test_barycentric_quantization_error(plane):
    mesh, caster, cam = plane
    hits = cast_frame(caster, cam)
    rec = build_frame_records(caster, mesh, cam, cam.centre, 0, options=BAND0, hits=hits)
    px, py = _xy(rec)
    np.testing.assert_array_equal(rec["tri"], hits.tri[py, px])
    b1, b2 = Records.from_numpy(rec).barycentrics(torch.float64)
    err = np.maximum(np.abs(b1.numpy() - hits.b1[py, px]), np.abs(b2.numpy() - hits.b2[py, px]))
    # Rounded to the nearest of 65535 steps: at most half a step (plus 2^-8 of a step for b * 65535
    # evaluated in float32, whose ulp near 65535 is 2^-8), so certainly <= 1/65535.
    assert err.max() <= 1.0 / BARY_SCALE
    assert err.max() <= (0.5 + 2.0**-8) / BARY_SCALE
    # The values span the full range, including the upper half of uint16 (stored in int16 bits).
    assert (rec["bary"] > 32767).any()


def test_barycentrics_decode_upper_half_of_uint16():
    rec = np.zeros(4, RECORD_DTYPE)
    rec["bary"] = [[0, 65535], [32767, 32768], [40000, 1], [65535, 0]]
    b1, b2 = Records.from_numpy(rec).barycentrics(torch.float64)
    np.testing.assert_allclose(b1.numpy(), np.array([0, 32767, 40000, 65535]) / 65535.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b2.numpy(), np.array([65535, 32768, 1, 0]) / 65535.0, rtol=0, atol=1e-15)


def test_target_rgb_frame_and_attenuation_come_from_the_pixel(plane):
    mesh, caster, cam = plane
    rng = np.random.default_rng(0)
    # Multiples of 1/1024 in [0, 2) are exact in float16, so the stored target must equal the pixel.
    image = (rng.integers(0, 2048, (H, W, 3)) / 1024).astype(np.float32)
    atten = (rng.integers(256, 1024, (H, W)) / 1024).astype(np.float32)
    rec = build_frame_records(caster, mesh, cam, cam.centre, 7, image=image, attenuation=atten, options=BAND0)
    px, py = _xy(rec)
    assert len(rec) == W * H
    np.testing.assert_array_equal(rec["rgb"].astype(np.float32), image[py, px])
    np.testing.assert_array_equal(rec["atten"].astype(np.float32), atten[py, px])
    assert np.all(rec["frame"] == 7)
    # Without an image the target is 0 and without a map M = 1.
    rec = build_frame_records(caster, mesh, cam, cam.centre, 2, options=BAND0)
    assert np.all(rec["rgb"] == 0) and np.all(rec["atten"] == 1) and np.all(rec["frame"] == 2)


def test_decoded_gbuffer_uses_frame_table(plane):
    mesh, caster, cam = plane
    light = cam.centre + np.array([0.3, 0.0, 0.0])
    image = np.full((H, W, 3), 0.25, np.float32)
    atten = np.full((H, W), 0.5, np.float32)
    rec = build_frame_records(caster, mesh, cam, light, 1, image=image, attenuation=atten, options=BAND0)
    table = _table(3, np.zeros(3), np.zeros(3), exposure=[1.0, 4.0, 1.0], parallel=[False, True, False])
    table.centre[1] = torch.as_tensor(cam.centre)
    table.light_position[1] = torch.as_tensor(light)
    gb = decode(Records.from_numpy(rec), MeshTensors.from_mesh(mesh, dtype=torch.float64), table)
    x = gb.position.numpy()
    np.testing.assert_allclose(x[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(gb.light_dist.numpy()[:, 0], np.linalg.norm(light - x, axis=1), atol=1e-12)
    np.testing.assert_allclose(gb.w_i.numpy(), (light - x) / np.linalg.norm(light - x, axis=1, keepdims=True),
                               atol=1e-12)
    np.testing.assert_allclose(gb.exposure_atten.numpy(), 4.0 * 0.5)  # exposure of frame 1 times M(p)
    assert gb.parallel.all() and np.all(gb.target.numpy() == 0.25)
    np.testing.assert_allclose(gb.uv.numpy(), x[:, :2] / 10.0 + 0.5, atol=1e-6)
    np.testing.assert_array_equal(gb.pixel.numpy(), rec["pixel"])


def test_frame_ids_above_int16_decode_correctly(plane):
    # RECORD_DTYPE stores the frame as uint16; Records keeps the bits in an int16 tensor, so ids
    # >= 32768 must not come back negative (indexing the frame table from the end).
    mesh, caster, cam = plane
    n_frames = 40001
    rec = build_frame_records(caster, mesh, cam, cam.centre, 40000, options=BAND0)
    assert np.all(rec["frame"] == 40000)
    table = _table(n_frames, np.zeros(3), np.zeros(3), exposure=np.ones(n_frames))
    table.centre[40000] = torch.as_tensor(cam.centre)
    table.light_position[40000] = torch.as_tensor(cam.centre)
    table.exposure[40000] = 3.0
    gb = decode(Records.from_numpy(rec), MeshTensors.from_mesh(mesh, dtype=torch.float64), table)
    assert torch.all(gb.frame == 40000)
    np.testing.assert_allclose(gb.exposure_atten.numpy(), 3.0)
    np.testing.assert_allclose(gb.light_dist.numpy()[:, 0], np.linalg.norm(cam.centre - gb.position.numpy(), axis=1))


# ------------------------------------------------------------------------------------ dropping


def test_mask_drops_masked_pixels(plane):
    mesh, caster, cam = plane
    mask = np.ones((H, W), bool)
    mask[10:20, 5:40] = False
    mask[::7, ::3] = False
    rec = build_frame_records(caster, mesh, cam, cam.centre, 0, mask=mask, options=BAND0)
    px, py = _xy(rec)
    assert np.all(mask[py, px])
    # Exactly the usable pixels remain (every pixel hits the plane).
    np.testing.assert_array_equal(np.sort(rec["pixel"]), np.flatnonzero(mask.reshape(-1)))


def test_back_facing_surface_gives_no_records():
    mesh, caster = _setup(_raw(_quad(10.0, flip=True)))  # normals -z, camera above at +z
    cam = _camera_at_z(2.0)
    hits = cast_frame(caster, cam)
    assert hits.hit.all()  # Embree does not cull back faces; the records must
    assert np.allclose(mesh.normals, [0, 0, -1])
    assert len(build_frame_records(caster, mesh, cam, cam.centre, 0, options=BAND0, hits=hits)) == 0
    # Seen from below the same surface faces the camera.
    below = np.diag([1.0, -1.0, -1.0, 1.0])  # GL camera at (0, 0, -2) looking up +z
    below[2, 3] = -2.0
    cam_b = _camera(below)
    assert len(build_frame_records(caster, mesh, cam_b, cam_b.centre, 0, options=BAND0)) == W * H


def test_pixels_lit_from_behind_are_dropped():
    mesh, caster = _setup(_sphere())
    cam = _camera(look_at_c2w_opengl([0.0, 0.0, 4.0], [0.0, 0.0, 0.0]))
    light = np.array([6.0, 0.0, 0.0])  # from the camera's right: the left half is unlit
    no_shadow = CastOptions(silhouette_band=0, drop_shadowed=False)
    hits = cast_frame(caster, cam)
    all_rec = build_frame_records(caster, mesh, cam, cam.centre, 0, options=no_shadow, hits=hits)
    lit = build_frame_records(caster, mesh, cam, light, 0, options=no_shadow, hits=hits)
    assert 0.3 * len(all_rec) < len(lit) < 0.8 * len(all_rec)
    assert set(lit["pixel"]) <= set(all_rec["pixel"])
    mt = MeshTensors.from_mesh(mesh, dtype=torch.float64)
    gb_all = decode(Records.from_numpy(all_rec), mt, _table(1, cam.centre, light))
    n_wi = torch.sum(gb_all.normal * gb_all.w_i, 1).numpy()
    n_wo = torch.sum(gb_all.normal * gb_all.w_o, 1).numpy()
    # 1e-4 slack: the records' barycentrics are quantized to 1/65535 and the decode here starts from
    # those, while the drop test used the unquantized hits (a ~1e-5 change in n.omega).
    assert np.all(n_wo > -1e-4)
    kept = np.isin(all_rec["pixel"], lit["pixel"])
    # Kept iff n.omega_i > 0 (min_cos = 0).
    assert np.all(n_wi[kept] > -1e-4) and np.all(n_wi[~kept] < 1e-4)
    assert (n_wi < -0.1).sum() > 100  # many pixels are clearly lit from behind
    # min_cos: only n.omega_o > 0.5 and n.omega_i > 0.5 survive (co-located light: the same test).
    strict = build_frame_records(caster, mesh, cam, cam.centre, 0, hits=hits,
                                 options=CastOptions(silhouette_band=0, min_cos=0.5))
    assert 0 < len(strict) < len(all_rec)
    keep_s = np.isin(all_rec["pixel"], strict["pixel"])
    assert np.all(n_wo[keep_s] > 0.5 - 1e-4) and np.all(n_wo[~keep_s] <= 0.5 + 1e-4)


def test_shadowed_pixels_are_dropped():
    # Plane z = 0 (10 x 10) and an occluder [-0.1, 0.1]^2 at z = 0.5, both facing +z; camera at z = 2,
    # light on the axis at z = 1. The occluder's shadow on the plane is [-0.2, 0.2]^2 (projected
    # from z = 1 through z = 0.5: twice its size). From the camera it hides |x|, |y| < 0.1 * 2 / 1.5.
    mesh, caster = _setup(_raw(_quad(10.0), _quad(0.2, z=0.5)))
    cam = _camera_at_z(2.0, f=150.0)
    light = np.array([0.0, 0.0, 1.0])
    hits = cast_frame(caster, cam)
    rec = build_frame_records(caster, mesh, cam, light, 0, options=BAND0, hits=hits)
    rec_all = build_frame_records(caster, mesh, cam, light, 0, options=CastOptions(silhouette_band=0,
                                                                                     drop_shadowed=False), hits=hits)
    mt = MeshTensors.from_mesh(mesh, dtype=torch.float64)
    tab = _table(1, cam.centre, light)

    def plane_points(r):
        on_plane = r["tri"] < 2
        x = decode(Records.from_numpy(r[on_plane]), mt, tab).position.numpy()
        return np.abs(x[:, :2]).max(1)

    cheb = plane_points(rec)
    cheb_all = plane_points(rec_all)
    # Half a pixel on the plane is 0.5 * 2 / 150 ~ 0.007: points within a pixel of the shadow's edge
    # are not tested.
    assert np.all(cheb > 0.2 - 0.01)
    in_shadow = (cheb_all > 0.1 * 2 / 1.5 + 0.01) & (cheb_all < 0.2 - 0.01)
    assert in_shadow.sum() > 50  # the visible part of the shadow exists without shadow dropping
    assert len(rec_all) - len(rec) >= in_shadow.sum()
    # The occluder itself is lit (records on it survive) and nothing is dropped with a co-located light.
    assert np.any(rec["tri"] >= 2)
    assert len(build_frame_records(caster, mesh, cam, cam.centre, 0, options=BAND0, hits=hits)) == W * H


def test_frames_cast_by_worker_processes_give_the_same_records(synthetic_tiny_capture, tmp_path):
    """`build_capture_records(..., workers=2)`: the frames cast in two forkserver processes give the serial
    records byte for byte, in the order asked (a frame listed twice, an unsorted list); what the workers
    cast is cached, and the cache is read back."""
    from polarface.geometry.capture_geometry import load_capture
    from polarface.geometry.capture_records import MIN_FRAMES_PER_WORKER, build_capture_records

    cap = load_capture(synthetic_tiny_capture)
    ids = [f.index for f in cap.frames if f.split == "train"][: 2 * MIN_FRAMES_PER_WORKER + 1]
    ids = ids[::-1] + ids[:1]
    serial_clipped, par_clipped = {}, {}
    serial = build_capture_records(cap, ids, progress=False, clipped=serial_clipped)
    par = build_capture_records(cap, ids, progress=False, workers=2, cache_dir=tmp_path / "cache",
                                clipped=par_clipped)
    for k, v in serial.fields().items():
        assert torch.equal(v, getattr(par, k)), k
    assert par_clipped == serial_clipped
    assert len(list((tmp_path / "cache").glob("*.npy"))) == len(set(ids))
    again = build_capture_records(cap, ids, progress=False, workers=2, cache_dir=tmp_path / "cache")
    assert all(torch.equal(v, getattr(again, k)) for k, v in serial.fields().items())
