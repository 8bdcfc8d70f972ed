"""The two steps of the paper as data: which frames they use, which variables they train, which
maps they resample per level. The fitting loop is the same for both."""

from __future__ import annotations

from dataclasses import dataclass

from polarface.config import FitConfig
from polarface.textures.texture_set import TEXTURE_NAMES


@dataclass(frozen=True)
class Phase:
    name: str
    polarizations: tuple[str, ...]  # frames used
    trainable: tuple[str, ...]  # variables optimized
    level_maps: tuple[str, ...]  # maps fitted coarse-to-fine (resampled to each level)


def phases_for(cfg: FitConfig) -> tuple[Phase, ...]:
    phases = _phases(cfg)
    if cfg.fit_diffuse_falloff:  # β trains where the diffuse is fitted: the cross step (or the joint one)
        phases = tuple(Phase(p.name, p.polarizations, p.trainable + ("diffuse_lambert_blend",), p.level_maps)
                       if "diffuse_albedo" in p.trainable else p for p in phases)
    if cfg.fit_exposure == "off":
        return phases
    # the per-frame exposure / white-balance gains train in every step (each step's own frames)
    return tuple(Phase(p.name, p.polarizations, p.trainable + ("frame_gain",), p.level_maps) for p in phases)


def _phases(cfg: FitConfig) -> tuple[Phase, ...]:
    if not cfg.two_step:
        maps = TEXTURE_NAMES
        return (Phase("joint", ("cross", "parallel"), maps + ("roughness_blend", "diffuse_scale_parallel"), maps),)
    return (
        # Step 1: cross-polarized frames, f_s = 0: albedo, an initial normal map, ambient.
        Phase("diffuse", ("cross",), ("diffuse_albedo", "normal", "ambient"), ("diffuse_albedo", "normal", "ambient")),
        # Step 2: diffuse fixed; parallel-polarized frames: gain, alpha, the final normals, diffuse scale.
        Phase("specular", ("parallel",), ("specular_gain", "normal", "roughness_blend", "diffuse_scale_parallel"),
              ("specular_gain", "normal")),
    )
