"""Benchmark scenes: captures with known ground truth, made with polarface's own synthetic machinery.

- ``synthetic-clean`` / ``synthetic-noisy``: the built-in procedural head (`polarface synth`), noise
  free in 16-bit PNGs, or with signal-dependent sensor noise and 8-bit quantization.
- ``lee-perry-smith``: a capture of a real head scan — "Infinite, 3D Head Scan by Lee Perry-Smith,
  Infinite-Realities, CC BY 3.0" (read from ``../shared/data/lee-perry-smith-head/`` when it exists;
  nothing of it is copied into the repository). Its colour map (sRGB → linear) is the diffuse albedo,
  its specular map (grey, taken as linear) the specular gain, its tangent-space normal map the detail
  normals; a small constant ambient. The ground-truth run directory is written to
  ``OUT/ground_truth/`` beside the capture, as for the synthetic head. The frames: a phone-like
  trajectory (`polarface.jobs.synth.synth.shot_list`: ear to ear at three heights, video farther
  and blurrier than photos), the flash 1 cm beside the lens, a non-trivial flash attenuation map
  (`phone_flash_attenuation`: an off-centre hot spot, elliptical fall-off, a faint Fresnel-lens
  ring), per-frame auto exposure, sensor noise and 8-bit quantization, a colour chart masked out of
  each photo; rendered by the project's renderer (`polarface.render.frames.render_frame`).

    from benchmarks.scenes import write_scene
    write_scene("lee-perry-smith", "out/lps")       # or "synthetic-clean", "synthetic-noisy"
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from polarface.geometry.mesh import build_mesh
from polarface.io.colour import srgb_to_linear
from polarface.io.images import write_exr
from polarface.io.meshes import RawMesh
from polarface.jobs.synth import scan_head, synth
from polarface.jobs.synth.synth import write_synthetic_capture

REPO = Path(__file__).resolve().parents[1]
HEAD_DATA = REPO.parent / "shared" / "data" / "lee-perry-smith-head"
HEAD_CREDIT = "Infinite, 3D Head Scan by Lee Perry-Smith, Infinite-Realities, CC BY 3.0"
SCENES = ("synthetic-clean", "synthetic-noisy", "lee-perry-smith", "synthetic-jitter", "synthetic-clipped",
          "lee-perry-smith-exact", "lee-perry-smith-lambert", "lee-perry-smith-skin", "lee-perry-smith-short",
          "lee-perry-smith-skin-bounce")
# lee-perry-smith-exact: the head scan with few, small frames (HEAD_PRESETS["few"]: 8 photos + 16 video
# frames per polarization) rendered by eqs. (1)-(5) exactly — no noise, 16-bit PNGs: the data allow a
# near-exact answer, so what the fit gets wrong there is the optimizer's (issue 10, finding 1).
# lee-perry-smith-lambert / -skin: the same frames rendered by a world that is not the paper's model
# (benchmarks/world.py: Lambertian or Fresnel-transmission diffuse, GGX/Smith specular, constant ambient),
# with sensor noise and 8-bit PNGs (issue 10, finding 2). lee-perry-smith-short: a very short capture
# (6 photos per polarization, no video; 1-2 views per texel), the paper's model, noise, 8-bit (finding 3).
# lee-perry-smith-skin-bounce: -skin plus one bounce of diffuse interreflection (benchmarks/bounce.py,
# BOUNCE_SAMPLES directions a pixel).
BOUNCE_SAMPLES = 32
HEAD_SCENES = {"lee-perry-smith": ("small", True, 8, None), "lee-perry-smith-exact": ("few", False, 16, None),
               "lee-perry-smith-lambert": ("few", True, 8, "lambert-ggx"),
               "lee-perry-smith-skin": ("few", True, 8, "skin-ggx"),
               "lee-perry-smith-short": ("short", True, 8, None),  # preset, noise, bits, world (None: the model)
               "lee-perry-smith-skin-bounce": ("few", True, 8, "skin-ggx+bounce")}
# synthetic-clipped: synthetic-clean overexposed by OVEREXPOSE (every frame, its `exposure` raised to
# match, so the model is right and only the clipping is new): the brightest skin and the highlights
# clip at the top code value, as in a phone capture whose exposure was set too high (issue 10)
OVEREXPOSE = 1.3
# synthetic-jitter: synthetic-clean as a phone that cannot lock exposure / white balance would take it
# (polarface.calibrate.synthetic.jitter_exposures: +-1/3 stop per frame, a wrong white balance on every
# third training frame; the truth in ground_truth/frame_gain.json)
JITTER = {"stops": 1.0 / 3.0, "wb_every": 3, "wb": (1.15, 1.0, 0.8), "seed": 1}
CALIBRATION_POSES = ((0.3, 0.0, 0.0), (0.45, 12.0, 0.0), (0.35, 0.0, -10.0), (0.6, -8.0, 5.0))  # m, yaw, pitch


@dataclass(frozen=True)
class HeadPreset:
    name: str
    photos: int  # per polarization
    videos: int  # per polarization
    photo_size: tuple[int, int]
    video_size: tuple[int, int]
    val_views: int  # co-located held-out photos per polarization
    novel_light_views: int  # held-out photos per polarization lit from away from the camera
    flash_offset_m: tuple[float, float, float] = (0.01, 0.008, 0.0)  # flash beside the lens (camera frame)


# The scan's face has ~0.6 m of skin per unit of uv, i.e. ~0.6 mm a texel at 1024²: the `small` photos
# (640 px across ~0.3 m of face at 20-26 cm) land near 1 texel, the videos near 2-3 texels at 1024²
# (mip level ≥ 1, as 4K photos and 1080p video against 4096² textures in the paper).
HEAD_PRESETS = {
    "small": HeadPreset("small", 12, 36, (640, 360), (320, 180), 3, 1),
    "large": HeadPreset("large", 24, 96, (1280, 720), (640, 360), 3, 2),
    "few": HeadPreset("few", 8, 16, (640, 360), (320, 180), 3, 1),
    "short": HeadPreset("short", 6, 0, (640, 360), (320, 180), 3, 1),
}


def head_available(data: Path = HEAD_DATA) -> bool:
    return scan_head.head_available(data)


def load_head_mesh(data: Path = HEAD_DATA) -> RawMesh:
    """The scan's OBJ, head centred at the origin (`polarface.jobs.synth.scan_head.load_head_mesh`)."""
    return scan_head.load_head_mesh(data)


def head_textures(data: Path = HEAD_DATA, ambient: float = 0.004) -> dict[str, np.ndarray]:
    """Ground-truth maps (1024², row 0 = v = 1) from the scan's colour, specular and normal maps."""
    return scan_head.head_textures(data, ambient)


def phone_flash_attenuation(width: int = 64, height: int = 36) -> np.ndarray:
    """A phone flash's angular output over the image: an off-centre hot spot (the LED sits beside the
    lens), elliptical fall-off towards the corners, a faint ring from the flash's Fresnel lens and a
    slight left-right tilt. Values ~0.35-1.1 (not normalized: the fit and the truth share M)."""
    y, x = np.mgrid[0:height, 0:width]
    xn = (x + 0.5) / width * 2 - 1
    yn = ((y + 0.5) / height * 2 - 1) * height / width
    dx, dy = xn - 0.12, yn + 0.06
    r2 = (dx / 1.1) ** 2 + (dy / 0.85) ** 2
    r = np.sqrt(r2)
    m = np.exp(-1.1 * r2) * (1.0 + 0.05 * np.cos(2 * np.pi * r / 0.35)) * (1.0 - 0.06 * xn)
    return (m / m.max() * 1.08).astype(np.float32)


def write_head_capture(out: str | Path, preset: str | HeadPreset = "small", *, data: Path = HEAD_DATA, seed: int = 0,
                       noise: bool = True, bits: int = 8, world: str | None = None, progress: bool = True) -> Path:
    """Write the real-head capture (module docstring) to OUT and its ground truth to OUT/ground_truth/;
    `world`: render by `benchmarks.world.World(world)` instead of the paper's model."""
    from polarface.render.renderer import render

    p = HEAD_PRESETS[preset] if isinstance(preset, str) else preset
    if not head_available(data):
        raise FileNotFoundError(f"the Lee Perry-Smith head scan is not at {data}")
    mesh = build_mesh(load_head_mesh(data))
    shader = render
    if world is not None:
        from benchmarks.world import World

        name, _, extra = world.partition("+")
        bounce = None
        if extra == "bounce":  # one bounce of interreflection, traced against the mesh as rendered (scaled)
            from benchmarks.bounce import OneBounce

            bounce = OneBounce(mesh.scaled(1.0 / mesh.largest_side()), samples=BOUNCE_SAMPLES, seed=seed)
        elif extra:
            raise ValueError(f"unknown world option {extra!r} in {world!r}; the one option is '+bounce'")
        shader = World(name, bounce).render
    rng = np.random.default_rng(seed)
    out = synth.write_rendered_capture(
        out, mesh, head_textures(data),
        lambda: synth.shot_list(p, rng, photo_pitches=(-12.0, 8.0)), rng, photo_size=p.photo_size,
        video_size=p.video_size, attenuation=phone_flash_attenuation(), flash_offset=p.flash_offset_m,
        noise=noise, bits=bits, image_format="png", progress=progress, shader=shader)
    (out / "ground_truth" / "CREDIT.txt").write_text(
        HEAD_CREDIT + " (licensed under a Creative Commons Attribution 3.0 Unported License; based on a work at "
        "www.triplegangers.com). Textures and mesh derived from shared/data/lee-perry-smith-head.\n")
    return out


def _generator_fingerprint() -> str:
    """A hash of the code that makes the scenes (synthetic head, skin, trajectory, renderer inputs, this
    file), so that a capture made by older code is not mistaken for a current one."""
    import hashlib

    import polarface.jobs.synth as pkg

    h = hashlib.sha1()
    here = Path(__file__)
    for f in sorted(Path(pkg.__file__).parent.glob("*.py")) + [here, here.with_name("world.py"), here.with_name("bounce.py")]:
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def scene_parameters(name: str, *, synth_preset: str = "tiny", head_preset: str = "small", seed: int = 0) -> dict:
    """What a scene is made from (saved beside it; a scene is rebuilt when this changes)."""
    code = _generator_fingerprint()
    if name in ("synthetic-clean", "synthetic-noisy", "synthetic-jitter", "synthetic-clipped"):
        noisy = name == "synthetic-noisy"
        extra = {"jitter": JITTER} if name == "synthetic-jitter" else {}
        extra = {"overexpose": OVEREXPOSE} if name == "synthetic-clipped" else extra
        return {"scene": name, "synth_preset": asdict(synth.PRESETS[synth_preset]), "noise": noisy,
                "bits": 8 if noisy else 16, "seed": seed + int(noisy), "code": code, **extra}
    if name in HEAD_SCENES:
        preset, noise, bits, world = HEAD_SCENES[name]
        preset = head_preset if name == "lee-perry-smith" else preset
        extra = {"world": world} if world else {}
        return {"scene": name, "head_preset": asdict(HEAD_PRESETS[preset]), "noise": noise, "bits": bits,
                "seed": seed, "data": str(HEAD_DATA), "code": code, **extra}
    raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")


def write_scene(name: str, out: str | Path, *, synth_preset: str = "tiny", head_preset: str = "small", seed: int = 0,
                progress: bool = True) -> Path:
    """Write scene NAME's capture to OUT (+ OUT/ground_truth, OUT/scene.json); returns OUT."""
    params = scene_parameters(name, synth_preset=synth_preset, head_preset=head_preset, seed=seed)
    out = Path(out)
    if name in HEAD_SCENES:
        write_head_capture(out, params["head_preset"]["name"], seed=params["seed"], noise=params["noise"],
                           bits=params["bits"], world=params.get("world"), progress=progress)
    else:
        write_synthetic_capture(out, synth_preset, seed=params["seed"], noise=params["noise"], bits=params["bits"],
                                progress=progress)
        if "jitter" in params:
            from polarface.calibrate.synthetic import jitter_exposures

            jitter_exposures(out, **params["jitter"])
        if "overexpose" in params:
            overexpose(out, params["overexpose"])
    (out / "scene.json").write_text(json.dumps(params, indent=2) + "\n")
    return out


def overexpose(capture: str | Path, gain: float) -> float:
    """Multiply every frame of a (16-bit PNG) capture by `gain` in linear light, clipping at the top code
    value, IN PLACE; each frame's manifest `exposure` is multiplied by `gain` too, so only the clipping
    departs from the model. Returns the share of the frames' lit pixels (linear max > 0.02) now clipped."""
    from polarface.io.colour import linear_to_srgb
    from polarface.io.images import read_image, write_png

    capture = Path(capture)
    m = json.loads((capture / "capture.json").read_text())
    clipped = lit = 0
    for f in m["frames"]:
        path = capture / f["file_path"]
        img = read_image(path)
        lin = srgb_to_linear(img.pixels[..., :3].astype(np.float64)) * gain
        on = lin.max(axis=-1) > 0.02 * gain
        clipped += int(((lin >= 1.0).any(axis=-1) & on).sum())
        lit += int(on.sum())
        write_png(path, linear_to_srgb(np.clip(lin, 0.0, 1.0)).astype(np.float32), bits=img.bit_depth)
        f["exposure"] = float(f.get("exposure", 1.0)) * gain
    (capture / "capture.json").write_text(json.dumps(m, indent=1))
    return clipped / max(lit, 1)


def calibrated_attenuation_capture(capture: str | Path, out: str | Path) -> Path:
    """A copy of CAPTURE's manifest at OUT/capture.json whose flash attenuation map is the one
    `polarface calibrate flash` recovers from synthetic 8-bit, noisy flat-target photos (4 poses:
    CALIBRATION_POSES, dust on the target) rendered with the capture's true map, its photo camera and
    flash offset; the photos and the map (OUT/flat/, OUT/flash_attenuation.exr) are kept."""
    from polarface.calibrate.command import manifest_copy
    from polarface.calibrate.flash import TargetPose, fit_attenuation, flash_position_cv, sample_photo
    from polarface.calibrate.synthetic import flat_target_photo
    from polarface.capture.frame_images import load_attenuation
    from polarface.capture.manifest import load_manifest
    from polarface.io.images import write_png

    capture, out = Path(capture), Path(out)
    m = load_manifest(capture, scene_scale=1.0)  # only the camera and the true map are used
    frame = next(f for f in m.frames if f.kind == "photo")
    intr = frame.camera.intrinsics
    m_true = load_attenuation(frame)
    offset = json.loads((capture / "capture.json").read_text()).get("light", {}).get("offset", [0.0, 0.0, 0.0])
    flash = flash_position_cv(offset)  # metres: the scenes' world units
    (out / "flat").mkdir(parents=True, exist_ok=True)
    photos, poses = [], [TargetPose(*p) for p in CALIBRATION_POSES]
    for i, p in enumerate(poses):
        enc = flat_target_photo(intr, m_true, distance=p.distance, yaw=p.yaw, pitch=p.pitch, flash_cv=flash,
                                seed=i, dust=5)
        write_png(out / "flat" / f"wall_{i}.png", enc, bits=8)
        photos.append(sample_photo(srgb_to_linear(enc), enc, f"wall_{i}"))
    fit = fit_attenuation(photos, poses, intr, flash)
    write_exr(out / "flash_attenuation.exr", fit.map())
    (out / "flash_attenuation.json").write_text(json.dumps(fit.to_json([f"flat/wall_{i}.png" for i in range(4)]),
                                                           indent=1) + "\n")

    def edit(mj, rel):
        mj["light"]["attenuation_map"] = rel(out / "flash_attenuation.exr")

    manifest_copy(capture, out / "capture.json", False, edit)
    return out
