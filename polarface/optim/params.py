"""The optimizer's variables, separate from the renderer's inputs: texture maps at the current level
plus the global roughness blend, the parallel-filter diffuse scale and the diffuse Lambert blend β. Values are kept in their valid
ranges by projection after every step (albedo, gain, ambient >= 0; unit normals with z > 0;
alpha and β in [0, 1]; diffuse scale >= 0)."""

from __future__ import annotations

import torch

from polarface.render.renderer import Lighting
from polarface.shading.brdf import Material
from polarface.textures.resize import normalize_normal_map, resize_texture
from polarface.textures.texture_set import TEXTURE_NAMES, TextureSet

GLOBAL_NAMES = ("roughness_blend", "diffuse_scale_parallel", "diffuse_lambert_blend")
EXPOSURE_MODES = {"off": 0, "gain": 1, "gain_wb": 3}  # channels of the per-frame gain


class FitVariables:
    """Named tensors; those listed in `trainable` are leaves with gradients."""

    def __init__(self, tensors: dict[str, torch.Tensor]) -> None:
        self.tensors = {k: v.detach().clone() for k, v in tensors.items()}
        self.trainable: tuple[str, ...] = ()

    @classmethod
    def initial(cls, resolution: int, *, albedo: float, gain: float, roughness_blend: float,
                device, dtype=torch.float32, frames: int = 0, exposure: str = "off") -> "FitVariables":
        """`frames`, `exposure`: with exposure "gain" / "gain_wb", a (frames, 1 or 3) `frame_gain`
        (ones) multiplies each frame's prediction, indexed by the records' frame id."""
        init = TextureSet.constant(resolution, albedo=albedo, gain=gain, ambient=0.0, device=device, dtype=dtype)
        t = dict(init.maps())
        t["roughness_blend"] = torch.tensor(roughness_blend, device=device, dtype=dtype)
        t["diffuse_scale_parallel"] = torch.ones(3, device=device, dtype=dtype)
        t["diffuse_lambert_blend"] = torch.zeros((), device=device, dtype=dtype)
        if EXPOSURE_MODES[exposure]:
            t["frame_gain"] = torch.ones(frames, EXPOSURE_MODES[exposure], device=device, dtype=dtype)
        return cls(t)

    def set_trainable(self, names: tuple[str, ...]) -> list[torch.Tensor]:
        self.trainable = names
        for k, v in self.tensors.items():
            v.requires_grad_(k in names)
        return [self.tensors[k] for k in names]

    def resize(self, names: tuple[str, ...], resolution: int) -> None:
        """Resample the named maps to the level's resolution (normals renormalized)."""
        for k in names:
            with torch.no_grad():
                t = resize_texture(self.tensors[k].detach(), resolution)
                if k == "normal":
                    t = normalize_normal_map(t)
            self.tensors[k] = t

    @torch.no_grad()
    def project(self) -> None:
        t = self.tensors
        for k in ("diffuse_albedo", "specular_gain", "ambient", "diffuse_scale_parallel"):
            t[k].clamp_(min=0.0)
        t["roughness_blend"].clamp_(0.0, 1.0)
        if "diffuse_lambert_blend" in t:
            t["diffuse_lambert_blend"].clamp_(0.0, 1.0)
        t["normal"].copy_(normalize_normal_map(t["normal"]))
        if "frame_gain" in t:
            t["frame_gain"].clamp_(min=1e-3)

    def frame_gain(self, frame: torch.Tensor) -> torch.Tensor | None:
        """(N, 1 or 3) per-record exposure / white-balance gain, or None when not fitted."""
        g = self.tensors.get("frame_gain")
        return None if g is None else g[frame]

    @torch.no_grad()
    def fix_gain_mean(self, frame_ids: torch.Tensor) -> None:
        """Rescale the gains of `frame_ids` (the step's frames) to mean 1 per channel, so that the albedo
        (cross step) and the diffuse scale and gain (parallel step) keep a defined scale."""
        g = self.tensors.get("frame_gain")
        if g is not None and len(frame_ids):
            ids = frame_ids.long().to(g.device)
            g[ids] = g[ids] / g[ids].mean(dim=0, keepdim=True)

    def textures(self) -> TextureSet:
        return TextureSet(**{k: self.tensors[k] for k in TEXTURE_NAMES})

    def material(self, lobe_exponents, lobes_normalized: bool, f0: float, use_fresnel: bool) -> Material:
        """β is passed as the tensor only while it trains (or once it is not 0), so that the paper's model runs
        the same operations as before β existed."""
        return Material(self.tensors["roughness_blend"], tuple(lobe_exponents), lobes_normalized, f0, use_fresnel,
                        self.lambert_blend())

    def lambert_blend(self) -> float | torch.Tensor:
        """β as the renderer takes it: the tensor while it trains or once fitted, else the number 0.0 (a
        checkpoint written before β existed has none: 0)."""
        b = self.tensors.get("diffuse_lambert_blend")
        if b is None or (not b.requires_grad and float(b) == 0.0):
            return 0.0
        return b

    def lighting(self, light_rgb: torch.Tensor) -> Lighting:
        return Lighting(light_rgb, self.tensors["diffuse_scale_parallel"])

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.tensors.items()}

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor], device) -> "FitVariables":
        return cls({k: v.to(device) for k, v in state.items()})
