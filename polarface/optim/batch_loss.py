"""The photometric loss of one batch (eq. 6), by one of two backends chosen by `FitConfig.backend`:

- ``reference``: `polarface.render.renderer.render` + `observation_weight` + `weighted_l1`, differentiated by
  PyTorch autograd — the equations as written, on any device;
- ``fast``: the same loss from `fused_kernel.fused_l1_loss` (numba; forward and analytic backward
  fused per record), wrapped as an autograd function whose inputs are the maps' mip pyramids, α and
  the parallel diffuse scale — so the pyramid, the regularizers and the optimizer stay PyTorch's.
  CPU tensors only; on another device the reference backend runs (`resolve_backend`).

Both return the same scalar (float64 tests: tests/test_fast_backend.py) and the same gradients.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from polarface.geometry.gbuffer import GBuffer
from polarface.optim.losses import weighted_l1
from polarface.optim.weights import observation_weight
from polarface.render.renderer import Lighting, render
from polarface.shading.brdf import Material
from polarface.textures.sampling import mip_level, mip_pyramid
from polarface.textures.texture_set import TextureSet

BACKENDS = ("reference", "fast")


def fast_available() -> bool:
    """True where numba imports (the fast backend's only extra dependency)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(backend: str, device: torch.device | str) -> str:
    """The backend that will run: ``fast`` needs CPU tensors and numba, else ``reference``."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, not {backend!r}")
    if backend == "fast" and (torch.device(device).type != "cpu" or not fast_available()):
        return "reference"
    return backend


def batch_loss(textures: TextureSet, gb: GBuffer, material: Material, lighting: Lighting, resolution: int,
               *, mip_selection: bool = True, filtering: str = "trilinear", backend: str = "reference",
               gain: torch.Tensor | None = None) -> torch.Tensor:
    """mean over records and channels of |W (gain · render(...) − target)|, W of eq. (6) at `resolution`.
    `gain` ((N,1) or (N,3)): a per-record factor on the prediction (`--fit-exposure`'s per-frame gains);
    the fused kernel has none, so a gain always takes the reference path; nor has it the diffuse Lambert blend
    β (`Material.diffuse_lambert_blend`): a material that `blends_lambert` does too."""
    w = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, resolution, mip_selection)
    if backend == "reference" or gain is not None or material.blends_lambert:
        out = render(textures, gb, material, lighting, filtering=filtering)
        return weighted_l1(out.value if gain is None else out.value * gain, gb.target, w)
    if backend != "fast":
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, not {backend!r}")
    if filtering not in ("bilinear", "trilinear"):
        raise ValueError(f"filtering must be 'bilinear' or 'trilinear', not {filtering!r}")
    trilinear = filtering == "trilinear"
    flats, layouts = map_pyramids(textures, gb, trilinear)
    alpha = material.roughness_blend
    alpha = alpha if isinstance(alpha, torch.Tensor) else torch.tensor(float(alpha), dtype=flats[0].dtype)
    ctx = _Batch(gb, w, material, lighting, layouts, trilinear)
    return _FusedL1.apply(ctx, *flats, alpha, lighting.diffuse_scale_parallel)


def map_pyramids(textures: TextureSet, gb: GBuffer | None, trilinear: bool) -> tuple[list[torch.Tensor], list[tuple]]:
    """Every map's mip pyramid flattened (level after level, each (C, h, w) row-major) as deep as the
    lookups of `gb` reach (as `sample_trilinear` builds it; `gb` None: every level, which looks up
    every record the same, a lookup never reaching past its batch's deepest level), and its layout
    (level offsets, heights, widths) — the form the fused kernels read maps in."""
    flats, layouts = [], []
    for tex in textures.maps().values():
        n_levels = 1
        if trilinear and gb is None:
            n_levels = int(math.floor(math.log2(max(tex.shape[-2:])))) + 1
        elif trilinear and len(gb):  # the depth sample_trilinear builds for this batch
            top_level = float(mip_level(gb.log2_footprint, int(max(tex.shape[-2:]))).max())
            n_levels = math.ceil(top_level) + 1
        pyr = mip_pyramid(tex, n_levels) if n_levels > 1 else [tex]
        sizes = [(int(p.shape[-2]), int(p.shape[-1])) for p in pyr]
        off = np.cumsum([0] + [tex.shape[0] * h * w_ for h, w_ in sizes[:-1]]).astype(np.int64)
        flats.append(torch.cat([p.reshape(-1) for p in pyr]) if len(pyr) > 1 else tex.reshape(-1))
        layouts.append((off, np.array([h for h, _ in sizes], np.int64), np.array([w_ for _, w_ in sizes], np.int64)))
    return flats, layouts


def record_arrays(gb: GBuffer, w: torch.Tensor) -> tuple[np.ndarray, ...]:
    """The G-buffer fields the fused kernels read, and the records' weights W, as contiguous numpy arrays."""
    def a(t, shape=None):
        x = t.detach().cpu()
        x = x.reshape(shape) if shape is not None else x
        return np.ascontiguousarray(x.numpy())

    return (a(gb.uv), a(gb.normal), a(gb.tangent), a(gb.tangent_sign, -1), a(gb.w_i), a(gb.w_o),
            a(gb.light_dist, -1), a(gb.log2_footprint), a(gb.exposure_atten, -1), a(gb.parallel),
            a(gb.target), a(w, -1))


class _Batch:
    """The non-differentiable inputs of one fused call, as numpy arrays."""

    def __init__(self, gb: GBuffer, w: torch.Tensor, material: Material, lighting: Lighting, layouts, trilinear):
        self.records = record_arrays(gb, w)
        self.light = np.ascontiguousarray(lighting.light_rgb.detach().cpu().numpy()).astype(np.float64)
        self.material = material
        self.layouts = layouts
        self.trilinear = trilinear
        self.n = len(gb)


class _FusedL1(torch.autograd.Function):
    @staticmethod
    def forward(ctx, batch: _Batch, kd, ks, nm, ka, alpha, s_par):
        from polarface.optim.fused_kernel import fused_l1_loss

        need = ctx.needs_input_grad
        maps = [t.detach().cpu().numpy() for t in (kd, ks, nm, ka)]
        grads = [np.zeros_like(m) if need[1 + i] else np.zeros(1, m.dtype) for i, m in enumerate(maps)]
        g_glob = np.zeros(4, np.float64)
        m = batch.material
        layout_args = []
        for flat, (off, hh, ww) in zip(maps, batch.layouts):
            layout_args += [flat, off, hh, ww]
        value = fused_l1_loss(
            *layout_args, *batch.records, batch.light,
            s_par.detach().cpu().numpy().astype(np.float64), float(alpha), float(m.lobe_exponents[0]),
            float(m.lobe_exponents[1]), bool(m.lobes_normalized), float(m.f0), bool(m.use_fresnel),
            batch.trilinear, float(max(3 * batch.n, 1)),
            grads[0], grads[1], grads[2], grads[3], g_glob, need[1], need[2], need[3], need[4])
        ctx.grads = [torch.from_numpy(g).to(t.device) if need[1 + i] else None
                     for i, (g, t) in enumerate(zip(grads, (kd, ks, nm, ka)))]
        ctx.g_alpha = torch.tensor(g_glob[0], dtype=alpha.dtype, device=alpha.device) if need[5] else None
        ctx.g_s = torch.from_numpy(g_glob[1:]).to(s_par.dtype).to(s_par.device) if need[6] else None
        return torch.tensor(value, dtype=kd.dtype, device=kd.device)

    @staticmethod
    def backward(ctx, grad_out):
        def scaled(g):
            return None if g is None else g * grad_out

        return (None, *(scaled(g) for g in ctx.grads), scaled(ctx.g_alpha), scaled(ctx.g_s))
