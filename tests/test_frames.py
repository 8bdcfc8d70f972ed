"""`polarface frames` on videos encoded by FFmpeg's own encoders (libx264, libx265 via PyAV) and on
photos written by Pillow / pillow-heif with EXIF: the right frames, the right way up, the sharpest of
each window, 16-bit from 10-bit, EXIF exposure and orientation."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

av = pytest.importorskip("av")

from polarface.cli import main
from polarface.ingest.frames_sidecar import (
    came_from_frames,
    came_from_video,
    sidecar_entry,
)
from polarface.ingest.photo_exif import read_exposure, relative_exposures
from polarface.ingest.sharpness import laplacian_variance, sharpness
from polarface.io.images import read_image

H, W = 96, 128  # stored (coded) frame size
N_FRAMES = 12
WINDOW = 4
SHARP = {0: 2, 1: 5, 2: 11}  # window -> the only sharp frame in it; all others blurred (sigma 2.5 px)
# (file, encoder, display rotation in degrees counter-clockwise as PyAV writes it, mirrored)
ROTATED = [("portrait.mov", "libx264", 90, False), ("portrait_hevc.mp4", "libx265", 270, False),
           ("upside_down.mp4", "libx264", 180, False), ("mirrored.mp4", "libx264", 90, True)]


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A detailed, asymmetric RGB test image in [0, 1] (smooth blobs + fine noise + a bright corner)."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 6.0)
    base = (base - base.min()) / (base.max() - base.min())
    fine = rng.random((h, w, 1)).astype(np.float32)
    img = 0.15 + 0.5 * base + 0.3 * fine
    img[: h // 5, : w // 5] = (1.0, 0.2, 0.1)  # a red block at the top-left: shows which way is up
    return np.clip(img, 0, 1)


def _sequence(h: int, w: int) -> list[np.ndarray]:
    """N_FRAMES distinct frames (each its own texture) with all but SHARP blurred."""
    sharp = set(SHARP.values())
    frames = []
    for i in range(N_FRAMES):
        img = _texture(h, w, seed=i)
        if i not in sharp:
            img = cv2.GaussianBlur(img, (0, 0), 2.5)
        frames.append(img)
    return frames


def _encode(path, frames, codec: str, pix_fmt: str, rotation=None, rate: int = 30) -> None:
    """Encode float RGB frames with a real encoder; rotation: a callable setting the stream's display matrix."""
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=rate)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        s.options = {"crf": "12", **({"x265-params": "log-level=error"} if codec == "libx265" else {})}
        if rotation is not None:
            rotation(s)
        deep = "10" in pix_fmt
        for img in frames:
            if deep:
                f = av.VideoFrame.from_ndarray(np.rint(img * 65535).astype(np.uint16), format="rgb48le")
            else:
                f = av.VideoFrame.from_ndarray(np.rint(img * 255).astype(np.uint8), format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _which(img: np.ndarray, originals: list[np.ndarray]) -> int:
    """Index of the original (upright) frame a decoded image is, by least mean absolute difference."""
    errs = [np.abs(img - o).mean() if o.shape == img.shape else np.inf for o in originals]
    return int(np.argmin(errs))


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("videos")
    seq = _sequence(H, W)
    (root / "cross").mkdir()
    (root / "parallel").mkdir()
    _encode(root / "cross" / "clip.mp4", seq, "libx264", "yuv420p")
    _encode(root / "parallel" / "clip.mp4", seq, "libx265", "yuv420p10le")
    _encode(root / "parallel" / "clip_h264_10bit.mp4", seq, "libx264", "yuv420p10le")  # High 10
    # portrait: the upright picture is W x H (rows x columns); the file stores it so that PyAV's
    # set_display_rotation(deg counter-clockwise, hflip) shows it upright
    upright = _sequence(W, H)
    for name, codec, deg, hflip in ROTATED:
        pics = [u[:, ::-1] if hflip else u for u in upright]
        stored = [np.ascontiguousarray(np.rot90(u, k=-deg // 90)) for u in pics]
        def with_rot(s, d=deg, f=hflip):
            return (s.set_display_rotation(d, hflip=f))
        _encode(root / name, stored, codec, "yuv420p", rotation=with_rot)
    return root, seq, upright


def _run_frames(args) -> int:
    return main(["frames", *map(str, args), "--quiet"])


def test_sharpest_per_window_h264_and_hevc10(videos, tmp_path):
    root, seq, _ = videos
    out = tmp_path / "frames"
    assert _run_frames([root / "cross" / "clip.mp4", root / "parallel" / "clip.mp4",
                        root / "parallel" / "clip_h264_10bit.mp4", "--out", out, "--every", WINDOW, "--sharpest"]) == 0
    side = json.loads((out / "frames.json").read_text())
    assert side["format"] == "polarface-frames/1"
    by_source = {}
    for e in side["frames"]:
        by_source.setdefault(e["source"], []).append(e)
    assert len(by_source) == 3
    for src, entries in by_source.items():
        assert [e["frame_index"] for e in entries] == [SHARP[w] for w in range(3)], src
        for e in entries:
            img = read_image(out / e["file"])
            assert _which(img.pixels, seq) == e["frame_index"]
            assert e["timestamp"] == pytest.approx(e["frame_index"] / 30.0, abs=1e-6)
            assert e["kind"] == "video" and e["exposure"] == 1.0
            if "parallel" in src:  # HEVC Main 10, H.264 High 10
                assert e["source_bits"] == 10 and e["bit_depth"] == 16 and img.bit_depth == 16
                # the 10-bit levels survive: more distinct values than 8 bits could hold in a channel
                assert np.unique(np.rint(img.pixels[..., 1] * 65535)).size > 256
            else:
                assert e["source_bits"] == 8 and img.bit_depth == 8
            assert np.abs(img.pixels - seq[e["frame_index"]]).mean() < 0.03
    # names keep the folder a pass was in, so the importers' default polarization still works
    names = [e["file"] for e in side["frames"]]
    assert all(n.startswith(("cross_clip_", "parallel_clip_")) for n in names)
    assert {e["source_bits"] for e in side["frames"]} == {8, 10}
    assert came_from_frames(out / names[0]) and came_from_video(out / names[0])
    assert not came_from_frames(root / "cross" / "clip.mp4")


def test_first_of_window_and_fps(videos, tmp_path):
    root, seq, _ = videos
    out = tmp_path / "every"
    assert _run_frames([root / "cross" / "clip.mp4", "--out", out, "--every", WINDOW]) == 0
    side = json.loads((out / "frames.json").read_text())
    assert [e["frame_index"] for e in side["frames"]] == [0, 4, 8]
    out = tmp_path / "fps"
    assert _run_frames([root / "cross" / "clip.mp4", "--out", out, "--fps", 10]) == 0  # windows of 0.1 s = 3 frames
    side = json.loads((out / "frames.json").read_text())
    assert [e["frame_index"] for e in side["frames"]] == [0, 3, 6, 9]
    for e in side["frames"]:
        assert _which(read_image(out / e["file"]).pixels, seq) == e["frame_index"]


@pytest.mark.parametrize(("name", "codec", "deg", "hflip"), ROTATED)
def test_rotation_metadata_gives_upright_frames(videos, tmp_path, name, codec, deg, hflip):
    root, _, upright = videos
    out = tmp_path / "rot"
    assert _run_frames([root / name, "--out", out, "--every", WINDOW, "--sharpest"]) == 0
    side = json.loads((out / "frames.json").read_text())
    assert [e["frame_index"] for e in side["frames"]] == [2, 5, 11]
    for e in side["frames"]:
        img = read_image(out / e["file"]).pixels
        assert img.shape[:2] == (W, H)  # portrait, as the phone showed it
        assert e["rotation"] == (-deg) % 360 and e["mirrored"] == hflip  # clockwise, FFmpeg's convention
        assert _which(img, upright) == e["frame_index"]
        assert np.abs(img - upright[e["frame_index"]]).mean() < 0.03
        red = img[: W // 5, : H // 5]
        assert red[..., 0].mean() > 0.8 and red[..., 2].mean() < 0.3  # the red block is top-left


def _jpeg_with_exif(path, pixels, exposure_time, iso, f_number=None, orientation=1, fmt="JPEG"):
    from PIL import Image

    im = Image.fromarray(np.rint(pixels * 255).astype(np.uint8))
    exif = Image.Exif()
    exif[0x0112] = orientation
    sub = {0x829A: exposure_time, 0x8827: iso}
    if f_number is not None:
        sub[0x829D] = f_number
    exif.get_ifd(0x8769).update(sub)
    im.save(path, format=fmt, exif=exif.tobytes(), quality=95)


def test_photos_exif_exposure_and_orientation(tmp_path):
    pytest.importorskip("pillow_heif")
    import pillow_heif

    pillow_heif.register_heif_opener()
    src = tmp_path / "photos"
    src.mkdir()
    up = _texture(60, 80, seed=3)  # upright, landscape
    stored = np.ascontiguousarray(np.rot90(up, k=1))  # EXIF 6: show turned 90 deg clockwise
    _jpeg_with_exif(src / "a.jpg", stored, 1 / 60, 100, 1.8, orientation=6)
    _jpeg_with_exif(src / "b.jpg", up, 1 / 30, 400, 1.8)  # 8x the exposure of a
    _jpeg_with_exif(src / "c.heic", up, 1 / 120, 100, 2.4, fmt="HEIF")
    cv2.imwrite(str(src / "d.png"), np.rint(up[..., ::-1] * 255).astype(np.uint8))  # no EXIF
    h = [1 / 60 * 100 / 1.8**2, 1 / 30 * 400 / 1.8**2, 1 / 120 * 100 / 2.4**2]
    e = read_exposure(src / "c.heic")
    assert e.exposure_time == pytest.approx(1 / 120) and e.iso == 100 and e.f_number == pytest.approx(2.4)
    assert read_exposure(src / "a.jpg").orientation == 6

    out = tmp_path / "frames"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from polarface.ingest.extract_frames import extract_frames

        entries = extract_frames(sorted(src.iterdir()), out, log=lambda _: None)
    missing = [w for w in caught if "no EXIF" in str(w.message)]
    assert len(missing) == 1 and "d.png" in str(missing[0].message)
    by = {e["file"]: e for e in entries}
    med = float(np.median(h))
    assert by["a.png"]["exposure"] == pytest.approx(h[0] / med, rel=1e-6)
    assert by["b.png"]["exposure"] / by["a.png"]["exposure"] == pytest.approx(8.0, rel=1e-6)
    assert by["c.png"]["exposure"] == pytest.approx(h[2] / med, rel=1e-6)
    assert by["d.png"]["exposure"] == 1.0 and by["d.png"]["exposure_value"] is None
    a = read_image(out / "a.png").pixels
    assert a.shape[:2] == (60, 80) and np.abs(a - up).mean() < 0.03  # upright
    assert np.abs(read_image(out / "c.png").pixels - up).mean() < 0.03
    # the function the importers call gives the same numbers from the sidecar and from the originals
    via_sidecar = relative_exposures([out / n for n in ("a.png", "b.png", "c.png")])
    via_exif = relative_exposures([src / n for n in ("a.jpg", "b.jpg", "c.heic")])
    assert via_sidecar == pytest.approx(via_exif, rel=1e-9)
    assert via_exif[1] / via_exif[0] == pytest.approx(8.0, rel=1e-6)
    assert sidecar_entry(out / "a.png")["exif_orientation"] == 6
    # a 10-bit HEIC (libheif's encoder) is read as 16-bit and written as a 16-bit PNG
    ramp = np.repeat(np.repeat(np.linspace(0.05, 0.95, 200)[None, :, None], 16, axis=0), 3, axis=2)
    deep = pillow_heif.from_bytes(mode="RGB;16", size=(200, 16), data=np.rint(ramp * 65535).astype(np.uint16).tobytes())
    deep.save(src / "deep.heic", quality=-1)
    assert pillow_heif.open_heif(src / "deep.heic").info["bit_depth"] == 10
    d = read_image(src / "deep.heic")
    assert d.bit_depth == 16 and np.unique(np.rint(d.pixels[..., 1] * 65535)).size > 150
    assert np.abs(d.pixels - ramp).max() < 0.01
    from polarface.ingest.extract_frames import extract_frames as _extract

    with pytest.warns(UserWarning, match="no EXIF exposure"):
        (e,) = _extract([src / "deep.heic"], tmp_path / "deep", log=lambda _: None)
    assert e["bit_depth"] == 16 and read_image(tmp_path / "deep" / "deep.png").bit_depth == 16
    # PNG with an EXIF orientation is read upright as well
    from PIL import Image

    ex = Image.Exif()
    ex[0x0112] = 8  # show turned 90 deg counter-clockwise
    Image.fromarray(np.rint(np.rot90(up, k=-1) * 255).astype(np.uint8)).save(src / "e.png", exif=ex.tobytes())
    assert np.abs(read_image(src / "e.png").pixels - up).max() < 1 / 255 + 1e-6


def test_heic_exif_orientation_and_mixed_f_numbers(tmp_path):
    """HEICs written by pillow-heif with EXIF orientation 6: one with the rotation pillow-heif writes
    (irot) and one that has it only in EXIF (written upright-tagged, then the tag set to 6, as tools that
    copy EXIF but not the transform leave it) both come out upright, and the sidecar says 6. JPEGs by
    Pillow, one with an f-number and one without (same phone, fixed aperture): exposures from time and
    ISO only, 2x apart, one warning."""
    pillow_heif = pytest.importorskip("pillow_heif")
    pillow_heif.register_heif_opener()
    from polarface.ingest.extract_frames import extract_frames

    src = tmp_path / "photos"
    src.mkdir()
    up = _texture(60, 80, seed=4)
    stored = np.ascontiguousarray(np.rot90(up, k=1))  # EXIF 6: show turned 90 deg clockwise
    _jpeg_with_exif(src / "irot.heic", stored, 1 / 60, 100, 1.8, orientation=6, fmt="HEIF")
    only = src / "exif_only.heic"
    _jpeg_with_exif(only, stored, 1 / 60, 100, 1.8, orientation=1, fmt="HEIF")
    data = only.read_bytes()
    tags = [(b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x01", b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x06"),
            (b"\x12\x01\x03\x00\x01\x00\x00\x00\x01\x00", b"\x12\x01\x03\x00\x01\x00\x00\x00\x06\x00")]
    (old, new), = [(o, n) for o, n in tags if data.count(o) == 1]  # orientation = 1, big- or little-endian
    only.write_bytes(data.replace(old, new))
    assert b"irot" not in only.read_bytes() and b"irot" in (src / "irot.heic").read_bytes()
    assert read_exposure(only).orientation == 6 and read_exposure(src / "irot.heic").orientation == 6
    for heic in (only, src / "irot.heic"):  # the header check (a manifest's w, h) sees the upright size too
        assert np.abs(read_image(heic, expected_size=(80, 60)).pixels - up).mean() < 0.03
    _jpeg_with_exif(src / "a.jpg", up, 1 / 60, 100, 1.8)
    _jpeg_with_exif(src / "b.jpg", up, 1 / 30, 100)  # no FNumber tag: twice a's light at a fixed aperture
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        entries = extract_frames(sorted(src.iterdir()), tmp_path / "frames", log=lambda _: None)
        via_exif = relative_exposures([src / "a.jpg", src / "b.jpg"])
    assert len([w for w in caught if "f-number" in str(w.message)]) == 2  # once per set
    by = {e["file"]: e for e in entries}
    for name in ("irot.png", "exif_only.png"):
        img = read_image(tmp_path / "frames" / name).pixels
        assert img.shape[:2] == (60, 80) and np.abs(img - up).mean() < 0.03, name  # upright
        assert by[name]["exif_orientation"] == 6
    assert by["b.png"]["exposure"] / by["a.png"]["exposure"] == pytest.approx(2.0, rel=1e-6)
    assert via_exif[1] / via_exif[0] == pytest.approx(2.0, rel=1e-6)
    with pytest.warns(UserWarning, match="no EXIF f-number"):
        via_sidecar = relative_exposures([tmp_path / "frames" / "a.png", tmp_path / "frames" / "b.png"])
    assert via_sidecar == pytest.approx(via_exif, rel=1e-9)


def test_sharpness_measure_ranks_blur_under_noise():
    """The LoG measure keeps sharp > blurred (sigma 1 px) at a noise level (sigma 0.08 of full scale)
    where the plain Laplacian variance fails, on the project's synthetic skin texture (fine pores, smooth
    otherwise, like a face)."""
    from polarface.io.colour import linear_to_srgb
    from polarface.jobs.synth.skin import skin_textures

    rng = np.random.default_rng(1)
    img = linear_to_srgb(np.clip(skin_textures(512, seed=0)["diffuse_albedo"][..., :3], 0, 1)).astype(np.float32)
    wins_log, wins_plain = 0, 0
    for _ in range(6):
        def noisy(x):
            return np.clip(x + rng.normal(0, 0.08, x.shape), 0, 1).astype(np.float32)
        sharp, blur = noisy(img), noisy(cv2.GaussianBlur(img, (0, 0), 1.0))
        wins_log += sharpness(sharp) > sharpness(blur)
        wins_plain += laplacian_variance(sharp) > laplacian_variance(blur)
    assert wins_log == 6
    assert wins_plain <= 3  # why the plain variance of the Laplacian was not chosen


def test_input_errors_are_one_line(tmp_path, capsys, videos):
    root, _, _ = videos
    assert _run_frames([tmp_path / "nope.mp4", "--out", tmp_path / "o1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "nope.mp4" in err and "not found" in err and len(err.splitlines()) == 1
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x01not a video" * 50)
    assert _run_frames([bad, "--out", tmp_path / "o2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "broken.mp4" in err and len(err.splitlines()) == 1
    full = tmp_path / "full"
    full.mkdir()
    (full / "x.txt").write_text("x")
    assert _run_frames([root / "cross" / "clip.mp4", "--out", full]) == 2
    err = capsys.readouterr().err.strip()
    assert "not empty" in err and "--out" in err
    assert _run_frames([root / "cross" / "clip.mp4", "--out", root / "cross"]) == 2
    assert "nothing is written into them" in capsys.readouterr().err
    assert sorted(p.name for p in (root / "cross").iterdir()) == ["clip.mp4"]
    (tmp_path / "a.txt").write_text("x")
    assert _run_frames([tmp_path / "a.txt", "--out", tmp_path / "o3"]) == 2
    assert "unsupported file extension" in capsys.readouterr().err


def _write_dng(path, raw: np.ndarray, orientation: int, exposure_time: tuple[int, int], iso: int) -> None:
    """A 16-bit RGGB DNG written by PiDNG (an independent DNG writer), identity colour matrix."""
    from pidng.core import RAW2DNG, DNGTags, Tag
    from pidng.defs import (
        CalibrationIlluminant,
        CFAPattern,
        DNGVersion,
        PhotometricInterpretation,
    )

    h, w = raw.shape
    t = DNGTags()
    for tag, v in ((Tag.ImageWidth, w), (Tag.ImageLength, h), (Tag.TileWidth, w), (Tag.TileLength, h),
                   (Tag.Orientation, orientation), (Tag.SamplesPerPixel, 1), (Tag.BitsPerSample, 16),
                   (Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array),
                   (Tag.CFARepeatPatternDim, [2, 2]), (Tag.CFAPattern, CFAPattern.RGGB), (Tag.BlackLevel, 0),
                   (Tag.WhiteLevel, 65535), (Tag.CalibrationIlluminant1, CalibrationIlluminant.D65),
                   (Tag.ColorMatrix1, [[1, 1], [0, 1], [0, 1], [0, 1], [1, 1], [0, 1], [0, 1], [0, 1], [1, 1]]),
                   (Tag.AsShotNeutral, [[1, 1], [1, 1], [1, 1]]), (Tag.Make, "polarface"), (Tag.Model, "test"),
                   (Tag.DNGVersion, DNGVersion.V1_4), (Tag.DNGBackwardVersion, DNGVersion.V1_2),
                   (Tag.ExposureTime, [list(exposure_time)]), (Tag.PhotographicSensitivity, [iso]),
                   (Tag.FNumber, [[18, 10]])):
        t.set(tag, v)
    r = RAW2DNG()
    r.options(t, path=str(path.parent), compress=False)
    r.convert(raw, filename=path.stem)


def test_dng_linear_upright_with_exposure(tmp_path):
    pytest.importorskip("rawpy")
    pytest.importorskip("pidng")
    src = tmp_path / "raw"
    src.mkdir()
    raw = np.full((64, 96), 8000, np.uint16)
    raw[:16, :16] = 30000  # a bright block at the top-left of the stored image
    _write_dng(src / "a.dng", raw, 1, (1, 60), 100)
    _write_dng(src / "b.dng", raw * 2, 6, (1, 30), 100)  # twice the signal, twice the exposure; EXIF 6
    a, b = read_image(src / "a.dng"), read_image(src / "b.dng")
    assert a.is_float and b.is_float
    flat_a = a.pixels[40:60, 40:90]
    assert np.allclose(flat_a, 8000 / 65535, rtol=1e-3)  # linear, scaled by the white level
    assert b.pixels.shape[:2] == (96, 64)  # turned upright
    turned = np.rot90(a.pixels, k=-1)
    flat = (np.abs(turned - 8000 / 65535) < 1e-3) | (np.abs(turned - 30000 / 65535) < 1e-3)  # off the demosaic edges
    assert flat.all(axis=-1).mean() > 0.8 and np.rot90(a.pixels[:12, :12], k=-1).mean() > 0.45
    np.testing.assert_allclose(b.pixels[flat], turned[flat] * 2, rtol=2e-3)  # linear: twice the signal stays twice
    assert b.pixels[:12, -12:].mean() == pytest.approx(2 * 30000 / 65535, rel=2e-3)  # the block is now top-right
    ea, eb = read_exposure(src / "a.dng"), read_exposure(src / "b.dng")
    assert (ea.exposure_time, ea.iso, ea.f_number) == pytest.approx((1 / 60, 100, 1.8))
    assert eb.orientation == 6
    out = tmp_path / "frames"
    assert _run_frames([src / "a.dng", src / "b.dng", "--out", out]) == 0
    side = {e["file"]: e for e in json.loads((out / "frames.json").read_text())["frames"]}
    assert set(side) == {"a.exr", "b.exr"}
    assert side["b.exr"]["exposure"] / side["a.exr"]["exposure"] == pytest.approx(2.0, rel=1e-6)
    np.testing.assert_allclose(read_image(out / "b.exr").pixels, b.pixels, rtol=0, atol=1e-7)
