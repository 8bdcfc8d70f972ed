r"""How sure each texel's values are: textures/uncertainty.exr.

At the end of a step's last level, one Gauss-Newton pass (`gauss_newton.normal_equations`, either solver's
run) gives each texel k its P×P curvature ``H_k`` of the level's loss in the values it holds (the
per-texel bound of the IRLS form, with the coupling between its maps: an albedo change and a tilt toward
the camera that explain the same pixels show up as one direction of small curvature). Against a reference
prior of curvature ``τ_p = REFERENCE_PRIOR ×`` the median seen texel's ``H_pp`` (the scale of
`--evidence-prior`'s default, whatever the run used), the uncertainty of parameter p is

    u_p = sqrt(τ_p [(H_k + diag τ)⁻¹]_pp)   ∈ (0, 1]

— the share of the prior's spread that the data leave: 1 where no record constrains the value (unseen, or
a direction one or two views cannot fix), → 0 where many records pin it down (u ≈ sqrt(τ/H) for a
well-seen texel). Per map, the largest over its channels (the normal map: its x and y, the tilt; its
length is not seen, the shading normalizes it). A Laplace-style relative spread, not a calibrated
error in the map's units."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from polarface.optim.gauss_newton import CHUNK_TEXELS, Layout, _record_chunks, normal_equations
from polarface.optim.phases import Phase

UNCERTAINTY_MAPS = ("diffuse_albedo", "normal", "specular_gain")  # channels R, G, B of uncertainty.exr
AUTO_MAX_RESOLUTION = 2048  # FitConfig.uncertainty "auto": computed up to this texture resolution
UNCERTAINTY_CHOICES = ("auto", "on", "off")
REFERENCE_PRIOR = 0.01
_CHANNELS = {"diffuse_albedo": (0, 1, 2), "normal": (0, 1), "specular_gain": (0,)}


def wanted(cfg) -> bool:
    """Whether the run computes the map (`FitConfig.uncertainty`)."""
    if cfg.uncertainty not in UNCERTAINTY_CHOICES:
        raise ValueError(f"uncertainty must be one of {', '.join(UNCERTAINTY_CHOICES)}, not {cfg.uncertainty!r}")
    return cfg.uncertainty == "on" or (cfg.uncertainty == "auto" and cfg.resolution <= AUTO_MAX_RESOLUTION)


def texel_uncertainty(variables, phase: Phase, data, mesh, frames, light_rgb, cfg, resolution: int
                      ) -> dict[str, np.ndarray]:
    """{map: (R, R) float32 u} for the maps of UNCERTAINTY_MAPS that `phase` trains, at the current
    values (module docstring). Per-frame gains, if fitted, are held as they are."""
    trainable = tuple(k for k in phase.trainable if k != "frame_gain")
    phase = replace(phase, trainable=trainable)
    layout = Layout(trainable)
    maps = [k for k in UNCERTAINTY_MAPS if k in layout.map_slices]
    if not maps:
        return {}
    with torch.no_grad():
        eq = normal_equations(variables, phase, lambda: _record_chunks(data, mesh, frames), light_rgb, cfg,
                              resolution, None)
    return uncertainty_from_sums(eq.tex, layout, data.touched.reshape(-1) > 0, maps, resolution * resolution,
                                 resolution)


def uncertainty_from_sums(tex: torch.Tensor, layout: Layout, seen: torch.Tensor, wanted: list[str], r2: int,
                          resolution: int) -> dict[str, np.ndarray]:
    """The u maps of `wanted` from per-texel packed sums `tex` (R*R, channels; `Layout`), `seen` (R*R,)
    the texels any record reads (the median is taken over them)."""
    P = layout.P
    diag = tex[:, layout.diag].double()
    tau = REFERENCE_PRIOR * (diag[seen].median(dim=0).values if bool(seen.any())
                             else torch.zeros(P, dtype=torch.float64))
    tau = torch.where(tau > 0, tau, torch.ones_like(tau))  # no curvature anywhere: u = 1 everywhere
    u = torch.ones(r2, P, dtype=torch.float64)
    for s in range(0, r2, CHUNK_TEXELS):
        H = layout.unpack(tex[s:s + CHUNK_TEXELS, :layout.n_sym].double()) + torch.diag(tau)
        inv_diag = torch.diagonal(torch.linalg.inv(H), dim1=1, dim2=2)
        u[s:s + len(H)] = (tau * inv_diag).clamp(0.0, 1.0).sqrt()
    out = {}
    for k in wanted:
        sl = layout.map_slices[k]
        ch = [sl.start + c for c in _CHANNELS[k]]
        out[k] = u[:, ch].max(dim=1).values.reshape(resolution, resolution).float().numpy()
    return out


def merge(current: np.ndarray | None, step: dict[str, np.ndarray], resolution: int) -> np.ndarray:
    """(R, R, 3) uncertainty.exr after a step: each map's channel from the last step that trained it
    (1 until then)."""
    out = np.ones((resolution, resolution, 3), np.float32) if current is None else current.copy()
    for i, k in enumerate(UNCERTAINTY_MAPS):
        if k in step:
            out[..., i] = step[k]
    return out
