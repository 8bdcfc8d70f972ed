r"""The second-order solver of one coarse-to-fine level (``--solver gn``): damped Gauss-Newton on the
IRLS form of the weighted L1 loss (eq. (6)), with a separable per-texel bound on the texture block
and an exact Schur complement for the global values (α, the parallel diffuse scale).

Each iteration is one pass over *all* of the level's records, so the loss the stopping rule and the
step control compare is the level's whole objective (no batch noise):

1. look the maps up at every record (`sample_textures`), make the looked-up values ``p_r`` the
   variables and shade them with the renderer's own image formation (`shade`); the weighted residual
   ``e_r = W_r (value_r − target_r)`` and its Jacobian ``J_r = ∂e_r/∂(p_r, globals)`` (3 backward passes);
2. IRLS: ``|e| ≤ e²/(2 max(|e₀|, δ)) + |e₀|/2`` at the current residual ``e₀`` — weights ``ω = 1/max(|e₀|, δ)``,
   δ = ``IRLS_FLOOR`` × the mean ``|e₀|``;
3. per record ``A_r = J_rᵀ ω J_r``, ``b_r = J_rᵀ ω e_r``. A lookup ``p_r = Σ_k w_rk θ_k`` is a convex
   combination of texels (bilinear taps on one or two mip levels, ``Σ_k w_rk = 1``), so by Jensen
   ``(Σ_k w_rk δ_k)ᵀ A (Σ_k w_rk δ_k) ≤ Σ_k w_rk δ_kᵀ A δ_k``: ``H_k = Σ_r w_rk A_r`` (the lookup's
   adjoint applied to ``A_r``, `lookup_adjoint`) bounds the texture block from above and decouples the
   texels; the gradient ``g_k = Σ_r w_rk b_r`` and the texture–global coupling ``C_k = Σ_r w_rk J_rᵀ ω J_{g,r}``
   are exact. The ambient map's regularizers (TV, L1) enter with the same kind of bound;
4. Levenberg–Marquardt: ``(H + λ diag H + μ) δ = −g``, one small system per texel, the globals by the
   Schur complement ``S = H_gg − Σ_k C_kᵀ H_k⁻¹ C_k``; a step that does not lower the level's loss is
   undone and λ raised, an accepted one lowers λ; then the same projection as after an Adam step.

Without the bound (``H_k = Σ w_rk² A_r``, plain Jacobi) steps overshoot wherever neighbouring texels move
together; with it, smooth corrections take full steps and texel-scale ones shorter ones, which the
coarse-to-fine levels make up for.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import replace

import numpy as np
import torch

from polarface.config import FitConfig
from polarface.geometry.gbuffer import FrameTable, GBuffer, MeshTensors
from polarface.optim.fit import FitInterrupted, LevelData, LevelResult, LevelState
from polarface.optim.losses import l1_toward_zero, total_variation
from polarface.optim.lowpass import NormalLowpass
from polarface.optim.params import FitVariables
from polarface.optim.phases import Phase
from polarface.optim.prior_choice import PriorChoice, Weights, as_weights, frame_chunks, record_count, split_frames, weight_key
from polarface.optim.weights import observation_weight
from polarface.progress import progress as progress_bar
from polarface.render.renderer import Lighting, sample_textures, shade
from polarface.shading.brdf import Material
from polarface.textures.sampling import LookupAdjoint, mip_level
from polarface.textures.texture_set import TEXTURE_CHANNELS, TEXTURE_NAMES

GLOBAL_CHANNELS = {"roughness_blend": 1, "diffuse_scale_parallel": 3, "diffuse_lambert_blend": 1}
IRLS_FLOOR = 0.05  # δ of the IRLS weights, as a fraction of the mean |residual| of the previous pass
AMBIENT_FLOOR = 1e-3  # the same floor for the ambient regularizers' |k_a| and |Δk_a| (below it they act
# as a quadratic: with a smaller floor, IRLS pins k_a = 0 where it starts)
MAX_NORMAL_STEP = 0.2  # a texel's whole step is shortened so its normal-map change is at most this long
LAMBDA0, LAMBDA_MIN, LAMBDA_MAX = 1e-3, 1e-6, 1e6
# the per-texel bound over-estimates the curvature of texel-scale changes (up to the number of taps a
# record has), so steps that keep being accepted undamped are lengthened by up to MAX_BOOST
MAX_BOOST, BOOST_RATE = 3.0, 1.5
CHUNK_RECORDS = 1 << 17  # records shaded and differentiated at once (memory ~ 2 kB a record)
CHUNK_TEXELS = 1 << 17  # texels whose systems are solved at once


class Layout:
    """Where each trainable map and global sits in a texel's parameter vector (P) and the globals' (G)."""

    def __init__(self, trainable: tuple[str, ...]):
        unsupported = [k for k in trainable if k not in TEXTURE_CHANNELS and k not in GLOBAL_CHANNELS]
        if unsupported:
            raise ValueError(f"solver 'gn' cannot fit {', '.join(unsupported)} (use --solver adam)")
        self.maps = tuple(k for k in TEXTURE_NAMES if k in trainable)
        self.globals = tuple(k for k in GLOBAL_CHANNELS if k in trainable)
        self.map_slices, self.global_slices = {}, {}
        o = 0
        for k in self.maps:
            self.map_slices[k] = slice(o, o + TEXTURE_CHANNELS[k])
            o += TEXTURE_CHANNELS[k]
        self.P = o
        o = 0
        for k in self.globals:
            self.global_slices[k] = slice(o, o + GLOBAL_CHANNELS[k])
            o += GLOBAL_CHANNELS[k]
        self.G = o
        self.triu = torch.triu_indices(self.P, self.P)
        self.n_sym = self.triu.shape[1]
        self.diag = torch.nonzero(self.triu[0] == self.triu[1], as_tuple=True)[0]  # packed index of (i, i)

    def unpack(self, packed: torch.Tensor) -> torch.Tensor:
        """(M, P, P) symmetric matrices from their packed upper triangles (M, P(P+1)/2), in packed's dtype."""
        H = torch.zeros(len(packed), self.P, self.P, dtype=packed.dtype, device=packed.device)
        iu0, iu1 = self.triu[0].to(packed.device), self.triu[1].to(packed.device)
        H[:, iu0, iu1] = packed
        H[:, iu1, iu0] = packed
        return H

    @property
    def channels(self) -> int:
        """Channels of the per-texel accumulator: packed H (P(P+1)/2), g (P), C (P·G)."""
        return self.n_sym + self.P + self.P * self.G


class NormalEquations:
    """One pass's sums: per texel (R*R, channels; `Layout.channels`) and for the globals, scaled to the loss (mean over
    3 × records), and the level's loss at the point they were taken."""

    def __init__(self, tex: torch.Tensor, h_gg: torch.Tensor, g_g: torch.Tensor, loss: float, mean_abs: float,
                 floor: float | None):
        self.tex, self.h_gg, self.g_g, self.loss, self.mean_abs = tex, h_gg, g_g, loss, mean_abs
        self.floor = floor  # the IRLS floor δ they were taken with (None: each chunk's own)


def _record_chunks(data: LevelData, mesh: MeshTensors, frames: FrameTable):
    n = len(data.records)
    for s in range(0, n, CHUNK_RECORDS):
        yield data.decoded_range(s, min(n, s + CHUNK_RECORDS), mesh, frames)


def _residual(variables: FitVariables, layout: Layout, gb: GBuffer, samples: dict, light_rgb: torch.Tensor,
              cfg: FitConfig, resolution: int, with_leaves: bool):
    """Weighted residual (N,3) of the chunk and the leaves it is differentiated against (maps' looked-up
    values, then per-record copies of the globals)."""
    n = len(gb)
    t = variables.tensors
    leaves = []
    looked = dict(samples)
    if with_leaves:
        for k in layout.maps:
            looked[k] = samples[k].detach().requires_grad_(True)
            leaves.append(looked[k])
    alpha = t["roughness_blend"].detach()
    s_par = t["diffuse_scale_parallel"].detach()
    if with_leaves and "roughness_blend" in layout.globals:
        alpha = alpha.reshape(1, 1).expand(n, 1).clone().requires_grad_(True)
        leaves.append(alpha)
    if with_leaves and "diffuse_scale_parallel" in layout.globals:
        s_par = s_par.reshape(1, 3).expand(n, 3).clone().requires_grad_(True)
        leaves.append(s_par)
    beta = variables.lambert_blend()
    if with_leaves and "diffuse_lambert_blend" in layout.globals:
        beta = t["diffuse_lambert_blend"].detach().reshape(1, 1).expand(n, 1).clone().requires_grad_(True)
        leaves.append(beta)
    elif isinstance(beta, torch.Tensor):
        beta = beta.detach()
    material = Material(alpha, cfg.lobe_exponents, cfg.lobes_normalized, cfg.f0, cfg.use_fresnel, beta)
    out = shade(looked, gb, material, Lighting(light_rgb, s_par))
    value = out.value
    gain = variables.frame_gain(gb.frame)
    if gain is not None:
        value = value * gain
    w = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, resolution, cfg.coarse_to_fine)
    return w * (value - gb.target), leaves


class Prior:
    """The evidence prior of a level: ½ Σ_k Σ_p τ_p (θ_kp − c_kp)², c the maps the level started from (the
    coarser level's answer, upsampled; flat normals at the first), τ_p = `evidence_prior` × the median
    over seen texels of H_k,pp at the level's start. A texel with much evidence barely feels it; one whose
    records fix some direction poorly (seen once, grazing, at a chart border) stays near its neighbourhood's
    coarse value instead of taking whatever value those few records allow. The normal map may have its own
    weight (`evidence_prior_normal`, a `W/Wn` candidate of `--evidence-prior`). With `evidence_prior_views` = V0
    a texel's τ is also multiplied by `scale` = max(1, V0 / max(V, 1)), V the frames that see it
    (`views_scale`)."""

    def __init__(self, tau: torch.Tensor, center: dict[str, torch.Tensor], scale: torch.Tensor | None = None):
        self.tau, self.center = tau, center  # (P,), map -> (C,R,R)
        self.scale = 1.0 if scale is None else scale.reshape(-1).to(tau.dtype)  # (R*R,) or 1

    @staticmethod
    def views_scale(cfg: FitConfig, views: torch.Tensor | None) -> torch.Tensor | None:
        """(R,R): each texel's multiplier of τ, max(1, V0 / max(V, 1)) for V0 = `evidence_prior_views` and V its
        views (`LevelData.views`); None where V0 is 0. In a Gaussian picture the prior weight that balances a
        texel's data against the spread of its detail is σ² / (n σ_d²) for n independent looks: a texel seen
        by one frame has one shading value per channel, however many of that frame's pixels it holds, and fits
        that frame's noise."""
        v0 = cfg.evidence_prior_views
        if v0 <= 0:
            return None
        if views is None:
            raise ValueError("evidence_prior_views needs the level's views: level_data(..., count_views=True)")
        return (v0 / views.clamp_min(1).to(torch.float64)).clamp_min(1.0)

    @staticmethod
    def channel_weights(layout: Layout, weights: float | Weights) -> torch.Tensor:
        """(P,) float64: each map channel's weight — the normal map's its own, the other maps' the first."""
        a, n = as_weights(weights)
        w = torch.full((layout.P,), a, dtype=torch.float64)
        if "normal" in layout.map_slices:
            w[layout.map_slices["normal"]] = n
        return w

    @classmethod
    def at_start(cls, eq: "NormalEquations", layout: Layout, variables: FitVariables, weights: float | Weights,
                 cover: torch.Tensor, scale: torch.Tensor | None = None) -> "Prior":
        seen = cover.reshape(-1) > 0
        diag = eq.tex[:, layout.diag][seen]
        med = diag.median(dim=0).values if len(diag) else torch.zeros(layout.P, dtype=eq.tex.dtype)
        tau = cls.channel_weights(layout, weights).to(med.device, med.dtype) * med
        return cls(tau.to(eq.tex.dtype), {k: variables.tensors[k].detach().clone() for k in layout.maps}, scale)

    def weighted(self, layout: Layout, weights: float | Weights, share: float = 1.0) -> "Prior":
        """This prior (taken at weight 1) at `weights`, × `share`."""
        w = self.channel_weights(layout, weights).to(self.tau.device, self.tau.dtype) * share
        return Prior(self.tau * w, self.center, None if isinstance(self.scale, float) else self.scale)

    def add(self, acc: torch.Tensor, layout: Layout, variables: FitVariables) -> float:
        """Add the prior's gradient and curvature to the per-texel sums; returns its value."""
        value = 0.0
        for k, sl in layout.map_slices.items():
            d = (variables.tensors[k].detach() - self.center[k]).reshape(sl.stop - sl.start, -1)  # (C, R*R)
            tau = self.tau[sl][:, None] * self.scale  # (C, R*R) or (C, 1)
            for j, p in enumerate(range(sl.start, sl.stop)):
                acc[:, layout.diag[p]] += tau[j]
                acc[:, layout.n_sym + p] += tau[j] * d[j]
            value += 0.5 * float((tau * d.square()).sum())
        return value

    def value(self, layout: Layout, variables: FitVariables) -> float:
        return sum(0.5 * float((self.tau[sl][:, None] * self.scale * (variables.tensors[k].detach() - self.center[k])
                                .reshape(sl.stop - sl.start, -1).square()).sum()) for k, sl in layout.map_slices.items())


def data_loss(variables: FitVariables, phase: Phase, chunks: Callable[[], Iterable[GBuffer]],
              light_rgb: torch.Tensor, cfg: FitConfig, resolution: int) -> float:
    """Mean |W (value − target)| over every record and channel `chunks()` yields (eq. (6)'s data term)."""
    layout = Layout(phase.trainable)
    total, n = 0.0, 0
    tex = variables.textures()
    with torch.no_grad():
        for gb in chunks():
            e, _ = _residual(variables, layout, gb, sample_textures(tex, gb, cfg.filtering), light_rgb, cfg,
                             resolution, with_leaves=False)
            total += float(e.abs().sum(dtype=torch.float64))
            n += e.numel()
    return total / max(n, 1)


def level_loss(variables: FitVariables, phase: Phase, chunks: Callable[[], Iterable[GBuffer]],
               light_rgb: torch.Tensor, cfg: FitConfig, resolution: int, prior: Prior | None = None) -> float:
    """The level's whole objective at the current variables: the data term (`data_loss`), plus the
    ambient regularizers when the step trains k_a and the evidence prior's value."""
    extra = 0.0 if prior is None else prior.value(Layout(phase.trainable), variables)
    return data_loss(variables, phase, chunks, light_rgb, cfg, resolution) + _regularizer(variables, phase, cfg) + extra


def _regularizer(variables: FitVariables, phase: Phase, cfg: FitConfig) -> float:
    if "ambient" not in phase.trainable:
        return 0.0
    ka = variables.tensors["ambient"]
    return float((cfg.ambient_tv_weight * total_variation(ka) + cfg.ambient_l1_weight * l1_toward_zero(ka)).detach())


def normal_equations(variables: FitVariables, phase: Phase, chunks: Callable[[], Iterable[GBuffer]],
                     light_rgb: torch.Tensor, cfg: FitConfig, resolution: int, irls_floor: float | None,
                     prior: Prior | None = None) -> NormalEquations:
    """One pass over the level's records (`chunks()` yields them as G-buffers): the IRLS Gauss-Newton
    sums (module docstring, steps 1-3). `irls_floor`: δ of the IRLS weights (None: from each chunk's own
    mean |residual|)."""
    layout = Layout(phase.trainable)
    P, G = layout.P, layout.G
    dev = variables.tensors["diffuse_albedo"].device
    dtype = variables.tensors["diffuse_albedo"].dtype
    adjoint = LookupAdjoint(resolution, layout.channels, dtype, dev)
    h_gg = torch.zeros(G, G, dtype=torch.float64, device=dev)
    g_g = torch.zeros(G, dtype=torch.float64, device=dev)
    iu0, iu1 = layout.triu[0].to(dev), layout.triu[1].to(dev)
    tex = variables.textures()
    fused = _FusedSums.for_pass(variables, layout, cfg, resolution, adjoint, light_rgb)
    total, n_vals = 0.0, 0
    for gb in chunks():
        if fused is not None and fused.takes(gb):
            total += fused.add(gb, tex, irls_floor)
            n_vals += 3 * len(gb)
            continue
        with torch.no_grad():
            samples = sample_textures(tex, gb, cfg.filtering)
        with torch.enable_grad():
            e, leaves = _residual(variables, layout, gb, samples, light_rgb, cfg, resolution, with_leaves=True)
            go = torch.zeros((3,) + e.shape, dtype=e.dtype, device=e.device)
            for c in range(3):
                go[c, :, c] = 1.0
            grads = torch.autograd.grad(e, leaves, go, is_grads_batched=True, allow_unused=True)
            J = torch.cat([g if g is not None else torch.zeros((3,) + v.shape, dtype=v.dtype, device=v.device)
                           for g, v in zip(grads, leaves)], 2).transpose(0, 1)  # (N, 3, P + G)
        e = e.detach()
        del grads, leaves
        abs_e = e.abs()
        total += float(abs_e.sum(dtype=torch.float64))
        n_vals += e.numel()
        floor = irls_floor if irls_floor is not None else IRLS_FLOOR * float(abs_e.mean())
        omega = 1.0 / abs_e.clamp_min(max(floor, 1e-12))  # (N, 3)
        Jt, Jg = J[:, :, :P], J[:, :, P:]
        wJt = Jt * omega[:, :, None]
        per_record = [torch.einsum("ncp,ncq->npq", wJt, Jt)[:, iu0, iu1],  # packed A_r
                      (wJt * e[:, :, None]).sum(1)]  # b_r
        if G:
            per_record.append(torch.einsum("ncp,ncg->npg", wJt, Jg).reshape(len(e), P * G))  # C_r
            wJg = Jg * omega[:, :, None]
            h_gg += torch.einsum("ncg,nch->gh", wJg, Jg).double()
            g_g += (wJg * e[:, :, None]).sum((0, 1)).double()
        level = mip_level(gb.log2_footprint, resolution) if cfg.filtering == "trilinear" else None
        adjoint.add(torch.cat(per_record, 1), gb.uv, level)
    if fused is not None:
        fused.finish(h_gg, g_g)
    acc = adjoint.total()
    scale = 1.0 / max(n_vals, 1)
    acc *= scale
    h_gg *= scale
    g_g *= scale
    loss = total * scale
    if "ambient" in phase.trainable:
        loss += _add_ambient_regularizer(acc, layout, variables, cfg)
    if prior is not None:
        loss += prior.add(acc, layout, variables)
    return NormalEquations(acc, h_gg, g_g, loss, total / max(n_vals, 1), irls_floor)


def uses_fused(cfg: FitConfig, device: torch.device | str) -> bool:
    """`--backend fast` on the CPU with numba: the passes' sums (`_FusedSums`) and the texels' solves
    (`texel_solve`) by the numba kernels."""
    from polarface.optim.batch_loss import resolve_backend

    return resolve_backend(cfg.backend, device) == "fast"


class _FusedSums:
    """`normal_equations`' per-chunk sums by the fused kernel (`fused_kernel.gn_sums`, `--backend fast`):
    the same residual, Jacobian, IRLS weights, per-record sums and lookup adjoint as the autograd path,
    written straight onto the adjoint's pyramid levels (views of one buffer), one record at a time.
    Taken where the fast backend runs (CPU, numba) and the model is the kernel's (no per-frame gain: `gn`
    does not fit them); a chunk whose pyramid does not halve exactly takes the autograd path."""

    def __init__(self, layout: Layout, cfg: FitConfig, resolution: int, adjoint: LookupAdjoint,
                 variables: FitVariables, light_rgb: torch.Tensor):
        from polarface.optim.fused_kernel import JACOBIAN_COLUMNS

        self.layout, self.cfg, self.r = layout, cfg, resolution
        self.trilinear = cfg.filtering == "trilinear"
        self.depth = int(math.floor(math.log2(resolution))) + 1 if self.trilinear else 1
        sizes = [max(1, resolution >> k) for k in range(self.depth)]
        c = layout.channels
        self.off = np.cumsum([0] + [q * q for q in sizes[:-1]]).astype(np.int64)
        self.res = np.array(sizes, np.int64)
        buf = torch.zeros(int(sum(q * q for q in sizes)) * c, dtype=adjoint.dtype)
        adjoint.levels = [buf[int(o) * c:(int(o) + q * q) * c].view(q * q, c) for o, q in zip(self.off, sizes)]
        self.adjoint, self.buf, self.used = adjoint, buf.numpy(), 1
        self.cols = np.array([JACOBIAN_COLUMNS[k] + i for k in layout.maps + layout.globals
                              for i in range((TEXTURE_CHANNELS | GLOBAL_CHANNELS)[k])], np.int64)
        t = variables.tensors
        self.alpha = float(t["roughness_blend"])
        self.beta = float(variables.lambert_blend())
        self.s_par = t["diffuse_scale_parallel"].detach().cpu().double().numpy().reshape(3)
        self.light = light_rgb.detach().cpu().double().numpy().reshape(3)
        self.h_gg = np.zeros((layout.G, layout.G), np.float64)
        self.g_g = np.zeros(layout.G, np.float64)
        self.maps = None  # the maps' pyramids, built once a pass (the values do not change within it)

    @classmethod
    def for_pass(cls, variables: FitVariables, layout: Layout, cfg: FitConfig, resolution: int,
                 adjoint: LookupAdjoint, light_rgb: torch.Tensor) -> "_FusedSums | None":
        if not uses_fused(cfg, adjoint.device or "cpu") or cfg.filtering not in ("bilinear", "trilinear"):
            return None
        if variables.tensors.get("frame_gain") is not None:
            return None
        return cls(layout, cfg, resolution, adjoint, variables, light_rgb)

    def _levels(self, gb: GBuffer) -> int:
        """The pyramid depth `LookupAdjoint.add` uses for this chunk."""
        if not self.trilinear or len(gb) == 0:
            return 1
        return min(int(math.ceil(float(mip_level(gb.log2_footprint, self.r).max()))) + 1, self.depth)

    def takes(self, gb: GBuffer) -> bool:
        n = self._levels(gb)
        if self.r % (1 << (n - 1)):
            return False  # LookupAdjoint.add's autograd adjoint: level 0 only
        self.used = max(self.used, n)  # the levels written, by either path
        return True

    def add(self, gb: GBuffer, tex, irls_floor: float | None) -> float:
        """Add the chunk's sums; returns its Σ|e|."""
        from polarface.optim.batch_loss import map_pyramids, record_arrays
        from polarface.optim.fused_kernel import gn_sums

        n = self._levels(gb)
        cfg = self.cfg
        with torch.no_grad():
            w = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, self.r, cfg.coarse_to_fine)
            if self.maps is None:
                flats, layouts = map_pyramids(tex, None, self.trilinear)
                self.maps = []
                for flat, (off, hh, ww) in zip(flats, layouts):
                    self.maps += [flat.detach().cpu().numpy(), off, hh, ww]
        args = self.maps + list(record_arrays(gb, w))
        total, _ = gn_sums(tuple(args), self.light, self.s_par, self.alpha, float(cfg.lobe_exponents[0]),
                           float(cfg.lobe_exponents[1]), bool(cfg.lobes_normalized), float(cfg.f0),
                           bool(cfg.use_fresnel), self.beta, self.trilinear, self.cols, self.layout.P,
                           -1.0 if irls_floor is None else float(irls_floor), IRLS_FLOOR, self.buf,
                           self.layout.channels, self.off[:n], self.res[:n], self.h_gg, self.g_g)
        return total

    def finish(self, h_gg: torch.Tensor, g_g: torch.Tensor) -> None:
        """Add the globals' sums; drop the pyramid levels no chunk reached (all zero), as the autograd
        path never makes them."""
        h_gg += torch.from_numpy(self.h_gg).to(h_gg.device)
        g_g += torch.from_numpy(self.g_g).to(g_g.device)
        del self.adjoint.levels[self.used:]


def _add_ambient_regularizer(acc: torch.Tensor, layout: Layout, variables: FitVariables, cfg: FitConfig) -> float:
    """Add the ambient regularizers' gradient and a diagonal bound of their IRLS curvature to the
    per-texel sums; returns their value. TV: a pair (k, j) with weight c on |θ_k − θ_j| has IRLS
    curvature (c/|d₀|)·[[1, −1], [−1, 1]] ≤ (2c/|d₀|)·I; L1: c/|θ₀|."""
    ka = variables.tensors["ambient"].detach()
    tv, l1 = cfg.ambient_tv_weight, cfg.ambient_l1_weight
    dx = ka[:, :, 1:] - ka[:, :, :-1]
    dy = ka[:, 1:, :] - ka[:, :-1, :]
    # the gradient of total_variation and l1_toward_zero (means of |.|; sign(0) = 0 as autograd's)
    grad = l1 * torch.sign(ka) / ka.numel()
    gx = tv * torch.sign(dx) / dx.numel()
    gy = tv * torch.sign(dy) / dy.numel()
    grad[:, :, 1:] += gx
    grad[:, :, :-1] -= gx
    grad[:, 1:, :] += gy
    grad[:, :-1, :] -= gy
    value = float(tv * total_variation(ka) + l1 * l1_toward_zero(ka))
    curv = l1 / ka.numel() / ka.abs().clamp_min(AMBIENT_FLOOR)
    cx = 2.0 * tv / dx.numel() / dx.abs().clamp_min(AMBIENT_FLOOR)
    curv[:, :, 1:] += cx
    curv[:, :, :-1] += cx
    cy = 2.0 * tv / dy.numel() / dy.abs().clamp_min(AMBIENT_FLOOR)
    curv[:, 1:, :] += cy
    curv[:, :-1, :] += cy
    sl = layout.map_slices["ambient"]
    for j, p in enumerate(range(sl.start, sl.stop)):
        acc[:, layout.diag[p]] += curv[j].reshape(-1)
        acc[:, layout.n_sym + p] += grad[j].reshape(-1)
    return value


def solve_step(eq: NormalEquations, layout: Layout, lam: float, cover: torch.Tensor, boost: float = 1.0,
               normal_free: torch.Tensor | None = None, fused: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The damped step (module docstring, step 4): (P, R, R) for the maps (0 off `cover`) and (G,) for
    the globals; `boost` > 1 lengthens it (over-relaxation, for when the bound is loose). `normal_free`
    ((R,R) bool, `LevelData.normal_free`): where False the normal's step is 0 and the texel's other
    values take the step of the system without it (its rows and columns dropped). `fused`: the texels'
    systems by `texel_solve.solve_texels` (numba, CPU) instead of batched PyTorch calls."""
    P, G = layout.P, layout.G
    R = cover.shape[-1]
    dev = eq.tex.device
    flat = eq.tex
    texels = torch.nonzero(cover.reshape(-1) > 0, as_tuple=True)[0]
    step_t = torch.zeros(P, R * R, dtype=eq.tex.dtype, device=dev)
    eye = torch.eye(P, dtype=torch.float64, device=dev)
    pieces = []  # per texel chunk: texels, H⁻¹g (M,P), H⁻¹C (M,P,G)
    s_mat = eq.h_gg.clone()
    s_rhs = -eq.g_g.clone()
    for s in range(0, len(texels), CHUNK_TEXELS):
        idx = texels[s:s + CHUNK_TEXELS]
        cols = flat[idx].double()  # (M, channels)
        if fused:
            hg, hc = _solve_texels_fused(cols, layout, lam, normal_free, idx, s_mat, s_rhs)
            if G:
                pieces.append((idx, hg, hc))
            else:
                step_t[:, idx] = (-hg).T.to(step_t.dtype)
            continue
        H = layout.unpack(cols[:, :layout.n_sym])
        g = cols[:, layout.n_sym:layout.n_sym + P]  # cols is this chunk's own copy: _fix_rows may edit in place
        C = cols[:, layout.n_sym + P:].reshape(len(idx), P, G) if G else None
        d = torch.diagonal(H, dim1=1, dim2=2)
        free = None
        if normal_free is not None and "normal" in layout.map_slices:
            free = torch.ones_like(d, dtype=torch.bool)
            free[:, layout.map_slices["normal"]] = normal_free.reshape(-1)[idx, None]
            mu = 1e-6 * (d * free).sum(1, keepdim=True) / free.sum(1, keepdim=True) + 1e-12  # the free diagonal's
        else:
            mu = 1e-6 * d.mean(1, keepdim=True) + 1e-12
        H = H + torch.diag_embed(lam * d + mu)
        if free is not None and not bool(free.all()):
            _fix_rows(H, g, C, ~free)
        L, info = torch.linalg.cholesky_ex(H)
        if bool((info > 0).any()):  # not positive definite in rounding: more damping there
            bad = info > 0
            L[bad] = torch.linalg.cholesky(H[bad] + eye * (1e-3 * d[bad].mean(1, keepdim=True)[:, :, None] + 1e-9))
        rhs = g[:, :, None]
        if G:
            rhs = torch.cat([rhs, C], 2)
        X = torch.cholesky_solve(rhs, L)
        hg = X[:, :, 0]
        if G:
            hc = X[:, :, 1:]
            s_mat -= torch.einsum("mpg,mph->gh", C, hc)
            s_rhs += torch.einsum("mpg,mp->g", C, hg)
            pieces.append((idx, hg, hc))
        else:
            step_t[:, idx] = (-hg).T.to(step_t.dtype)
    step_g = torch.zeros(G, dtype=torch.float64, device=dev)
    if G:
        dg = torch.diagonal(eq.h_gg)
        s_mat = s_mat + torch.diag(lam * dg + 1e-9 * dg.mean() + 1e-15)
        step_g = torch.linalg.solve(s_mat, s_rhs)
        for idx, hg, hc in pieces:
            step_t[:, idx] = (-(hg + hc @ step_g)).T.to(step_t.dtype)
    if boost != 1.0:
        step_t *= boost
        step_g = step_g * boost
    if "normal" in layout.map_slices:  # per-texel trust region: the shading is far from linear in n
        length = step_t[layout.map_slices["normal"]].norm(dim=0)
        step_t *= (MAX_NORMAL_STEP / length.clamp_min(MAX_NORMAL_STEP))[None]
    return step_t.reshape(P, R, R), step_g


def _solve_texels_fused(cols: torch.Tensor, layout: Layout, lam: float, normal_free: torch.Tensor | None,
                        idx: torch.Tensor, s_mat: torch.Tensor, s_rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`solve_step`'s per-chunk solve by `texel_solve.solve_texels`: H̃⁻¹g (M,P) and H̃⁻¹C (M,P,G); s_mat
    and s_rhs (float64, CPU) updated in place."""
    from polarface.optim.texel_solve import solve_texels

    P, G, M = layout.P, layout.G, len(idx)
    use_free = normal_free is not None and "normal" in layout.map_slices
    free = np.ones((M if use_free else 1, P), np.bool_)
    if use_free:
        free[:, layout.map_slices["normal"]] = normal_free.reshape(-1)[idx, None].cpu().numpy()
    hg = np.empty((M, P), np.float64)
    hc = np.empty((M, P, G), np.float64)
    sm, sr = s_mat.numpy(), s_rhs.numpy()  # views: updated in place
    solve_texels(np.ascontiguousarray(cols.cpu().numpy()), P, G, float(lam), free, use_free, hg, hc, sm, sr)
    return torch.from_numpy(hg), torch.from_numpy(hc)


def _fix_rows(H: torch.Tensor, g: torch.Tensor, C: torch.Tensor | None, fixed: torch.Tensor) -> None:
    """In place, where `fixed` (M, P) is True: the system without those parameters — their rows and
    columns of H zero but a unit diagonal, their gradient and global coupling zero, so their step is
    exactly 0 and the texel's other values solve as if they were constants."""
    keep = (~fixed).to(H.dtype)
    H.mul_(keep[:, :, None] * keep[:, None, :])
    torch.diagonal(H, dim1=1, dim2=2).add_(fixed.to(H.dtype))
    g.mul_(keep)
    if C is not None:
        C.mul_(keep[:, :, None])


def _apply(variables: FitVariables, layout: Layout, step_t: torch.Tensor, step_g: torch.Tensor) -> None:
    t = variables.tensors
    with torch.no_grad():
        for k, sl in layout.map_slices.items():
            t[k] += step_t[sl]
        for k, sl in layout.global_slices.items():
            t[k] += step_g[sl].to(t[k].dtype).reshape(t[k].shape)
    variables.project()


def _snapshot(variables: FitVariables, layout: Layout) -> dict[str, torch.Tensor]:
    return {k: variables.tensors[k].detach().clone() for k in layout.maps + layout.globals}


def _restore(variables: FitVariables, snap: dict[str, torch.Tensor]) -> None:
    for k, v in snap.items():
        variables.tensors[k] = v.clone()


def _judge(trial: NormalEquations, eq: NormalEquations | None, lam: float, boost: float) -> tuple[bool, float, float]:
    """Levenberg–Marquardt's control: whether the trial point is accepted (the first always is), and the
    damping λ and step boost for the next step — an accepted step lowers λ (down to LAMBDA_MIN, then
    lengthens the steps), a rejected one drops the boost or raises λ."""
    if eq is None or trial.loss < eq.loss:
        if lam > LAMBDA_MIN:
            return True, max(lam / 3.0, LAMBDA_MIN), boost
        return True, lam, min(boost * BOOST_RATE, MAX_BOOST)
    if boost > 1.0:
        return False, lam, 1.0
    return False, min(lam * 4.0, LAMBDA_MAX), boost


def _fit_to_convergence(variables: FitVariables, layout: Layout, phase: Phase, chunks, light_rgb: torch.Tensor,
                        cfg: FitConfig, resolution: int, prior: Prior, cover: torch.Tensor, free, fused: bool,
                        lowpass, stop_check=None, rule: FitConfig | None = None) -> int:
    """`fit_level_gn`'s iteration on the records `chunks()` yields, from the current variables to the
    level's stopping rule (`converged_gn` with `rule`'s schedule, default cfg's), without checkpoints (a
    level interrupted here starts again); ends on the accepted point. Returns the passes it took."""
    rule = cfg if rule is None else rule
    lam, boost, floor, eq, best, hist = LAMBDA0, 1.0, None, None, None, []
    while len(hist) < cfg.schedule.gn_iterations:
        trial = normal_equations(variables, phase, chunks, light_rgb, cfg, resolution, floor, prior)
        if lowpass is not None:
            trial.loss += lowpass.add(trial.tex, layout, variables)
        if not math.isfinite(trial.loss):
            raise FloatingPointError(f"loss became {trial.loss} while choosing the evidence prior at level {resolution}")
        accepted, lam, boost = _judge(trial, eq, lam, boost)
        if accepted:
            eq, best = trial, _snapshot(variables, layout)
        else:
            _restore(variables, best)
        del trial
        floor = IRLS_FLOOR * eq.mean_abs
        hist.append(eq.loss)
        if stop_check is not None:
            stop_check()
        if converged_gn(hist, rule, resolution) or lam >= LAMBDA_MAX:
            break
        _apply(variables, layout, *solve_step(eq, layout, lam, cover, boost, free, fused))
    if best is not None:
        _restore(variables, best)
    return len(hist)


def choose_prior(variables: FitVariables, layout: Layout, phase: Phase, data: LevelData, mesh: MeshTensors,
                 frames: FrameTable, light_rgb: torch.Tensor, cfg: FitConfig, resolution: int, cover: torch.Tensor,
                 free, fused: bool, lowpass, stop_check=None) -> tuple[Prior, PriorChoice]:
    """The evidence prior of a level with its weight chosen among `cfg.evidence_prior_choices`
    by held-out frames (`polarface.optim.prior_choice`). Leaves the variables where the level started,
    to be fitted on all its frames with the chosen weight (continuing from a candidate's answer, fitted
    on the training frames, ends within the stopping rule's tolerance of that answer: measured on the
    noise-free head, α 0.45 against a fresh fit's 0.43; docs/benchmarks.md). τ per unit
    weight is taken at the level's start over all its records, and scaled by the training frames' share of
    the records while choosing, so each texel's prior-to-data balance is the one the final fit has."""
    scale = Prior.views_scale(cfg, data.views)
    first = normal_equations(variables, phase, lambda: _record_chunks(data, mesh, frames), light_rgb, cfg,
                             resolution, None, None)
    unit = Prior.at_start(first, layout, variables, 1.0, cover, scale)  # centre: the level's starting maps
    start = _snapshot(variables, layout)
    del first
    # ties: the strongest (the path weak -> strong, all maps' weight first, then the normal map's)
    candidates = sorted(set(as_weights(w) for w in cfg.evidence_prior_choices), reverse=True)
    split = split_frames(len(data.frame_ids))
    if split is None:
        a, n = candidates[0]
        return unit.weighted(layout, candidates[0]), PriorChoice(a, passes=1, normal_weight=n)
    train, held = split
    share = record_count(data, train) / max(len(data.records), 1)
    tol = cfg.schedule.gn_choice_rel_tol
    rule = cfg if tol <= 0 else replace(cfg, schedule=replace(cfg.schedule, gn_rel_tol=tol, gn_coarse_rel_tol=tol))
    losses: dict[str, float] = {}
    chosen, chosen_loss, passes = candidates[0], math.inf, 1
    for w in candidates:
        _restore(variables, start)
        passes += _fit_to_convergence(variables, layout, phase,
                                      lambda: frame_chunks(data, train, mesh, frames, CHUNK_RECORDS), light_rgb,
                                      cfg, resolution, unit.weighted(layout, w, share), cover,
                                      free, fused, lowpass, stop_check, rule)
        loss = data_loss(variables, phase, lambda: frame_chunks(data, held, mesh, frames, CHUNK_RECORDS),
                         light_rgb, cfg, resolution)
        losses[weight_key(w)] = loss
        if loss < chosen_loss:
            chosen, chosen_loss = w, loss
    _restore(variables, start)
    return unit.weighted(layout, chosen), PriorChoice(chosen[0], losses, len(held), passes, chosen[1])


def fixed_weights(cfg: FitConfig) -> Weights:
    """The evidence prior's weights without a choice: (`evidence_prior`, `evidence_prior_normal` or the same)."""
    n = cfg.evidence_prior if cfg.evidence_prior_normal is None else cfg.evidence_prior_normal
    return float(cfg.evidence_prior), float(n)


STALL_WINDOW = 4  # ... or the last STALL_WINDOW iterations together gained less than 2 gn_rel_tol


def converged_gn(history: list[float], cfg: FitConfig, resolution: int | None = None) -> bool:
    """Either the last two iterations' steps were both accepted (a rejected one repeats the loss before
    it) and the last lowered the level's loss by less than gn_rel_tol — a step not cut back by damping
    found little left to gain — or, from 2 STALL_WINDOW iterations on, the last STALL_WINDOW together
    lowered it by less than 2 gn_rel_tol (damped steps that keep being cut back: the linearization is the
    limit, not the data). At a level before the last (`resolution` given and not the final one) the
    tolerance is `gn_coarse_rel_tol` where that is set: a coarse level only starts the next one."""
    s = cfg.schedule
    coarse = resolution is not None and resolution != cfg.levels()[-1] and s.gn_coarse_rel_tol > 0
    tol = s.gn_coarse_rel_tol if coarse else s.gn_rel_tol
    if len(history) >= 2 * STALL_WINDOW and history[-1 - STALL_WINDOW] - history[-1] < 2 * tol * abs(history[-1 - STALL_WINDOW]):
        return True
    if len(history) < 3 or not history[-3] > history[-2] > history[-1]:
        return False
    return (history[-2] - history[-1]) < tol * abs(history[-2])


def fit_level_gn(variables: FitVariables, phase: Phase, data: LevelData, mesh: MeshTensors, frames: FrameTable,
                 light_rgb: torch.Tensor, cfg: FitConfig, resolution: int, *, state: LevelState, seed: int = 0,
                 checkpoint=None, stop_check=None, stop_requested=None, progress: bool = True,
                 desc: str = "") -> LevelResult:
    """`fit_level`'s contract with the Gauss-Newton iteration. `state.history` holds the level's loss at
    the accepted point after every iteration; `state.optimizer` the damping λ, the accepted point and
    its loss, so a resumed level continues exactly."""
    layout = Layout(phase.trainable)
    variables.set_trainable(())
    chunks = lambda: _record_chunks(data, mesh, frames)  # noqa: E731
    cover = data.touched
    free = data.normal_free(cfg.normal_min_views) if "normal" in phase.trainable else None
    fused = uses_fused(cfg, cover.device)
    lowpass = NormalLowpass(cfg.normal_lowpass, cover) if cfg.normal_lowpass > 0 and "normal" in layout.maps else None
    sched = cfg.schedule
    t0 = time.perf_counter()
    last_ckpt = time.monotonic()
    lam, boost, floor, prior = LAMBDA0, 1.0, None, None
    best: dict[str, torch.Tensor] | None = None
    eq: NormalEquations | None = None
    choice: PriorChoice | None = None
    if state.optimizer is not None:  # resumed: back to the accepted point, whose sums are taken again
        lam, boost = float(state.optimizer["gn_lambda"]), float(state.optimizer["gn_boost"])
        floor = state.optimizer["gn_floor"]
        if state.optimizer.get("gn_choice") is not None:
            choice = PriorChoice.from_json(state.optimizer["gn_choice"])
        if state.optimizer["gn_tau"] is not None:
            prior = Prior(state.optimizer["gn_tau"].to(variables.tensors["normal"].device),
                          {k: v.to(variables.tensors[k].device) for k, v in state.optimizer["gn_center"].items()},
                          Prior.views_scale(cfg, data.views))
        best = {k: v.to(variables.tensors[k].device) for k, v in state.optimizer["gn_accepted"].items()}
        _restore(variables, best)
    done = converged_gn(state.history, cfg, resolution) or len(data.records) == 0
    if (cfg.evidence_prior_choices and best is None and state.iteration == 0
            and not done):  # the prior's weight chosen by held-out frames first
        prior, choice = choose_prior(variables, layout, phase, data, mesh, frames, light_rgb, cfg, resolution, cover,
                                     free, fused, lowpass, stop_check)
    bar = progress_bar(total=sched.gn_iterations, initial=state.iteration, desc=desc, unit="it", enabled=progress)
    if best is not None and not done:
        eq = normal_equations(variables, phase, chunks, light_rgb, cfg, resolution, floor, prior)
        if lowpass is not None:
            eq.loss += lowpass.add(eq.tex, layout, variables)
        _apply(variables, layout, *solve_step(eq, layout, lam, cover, boost, free, fused))
        floor = IRLS_FLOOR * eq.mean_abs
    while not done and state.iteration < sched.gn_iterations:
        trial = normal_equations(variables, phase, chunks, light_rgb, cfg, resolution, floor, prior)
        if eq is None and prior is None and max(fixed_weights(cfg)) > 0:  # the level's first pass: θ = c, value 0
            prior = Prior.at_start(trial, layout, variables, fixed_weights(cfg), cover, Prior.views_scale(cfg, data.views))
            prior.add(trial.tex, layout, variables)
        if lowpass is not None:  # after the prior's τ, which is the data's curvature alone
            trial.loss += lowpass.add(trial.tex, layout, variables)
        if not math.isfinite(trial.loss):
            raise FloatingPointError(f"loss became {trial.loss} at iteration {state.iteration} of level {resolution}")
        accepted, lam, boost = _judge(trial, eq, lam, boost)
        if accepted:  # the point and its sums
            eq, best = trial, _snapshot(variables, layout)
        else:  # back to the accepted point
            _restore(variables, best)
        del trial
        floor = IRLS_FLOOR * eq.mean_abs
        state.history.append(eq.loss)
        state.iteration += 1
        bar.update(1)
        bar.set_postfix(loss=f"{eq.loss:.6f}", lam=f"{lam:.0e}")
        done = converged_gn(state.history, cfg, resolution) or lam >= LAMBDA_MAX
        if not done:
            _apply(variables, layout, *solve_step(eq, layout, lam, cover, boost, free, fused))
        if stop_check is not None:
            stop_check()
        state.optimizer = None
        wants_stop = stop_requested is not None and stop_requested()
        if checkpoint is not None and (wants_stop or time.monotonic() - last_ckpt >= 60.0 * cfg.checkpoint_minutes):
            state.optimizer = {"gn_lambda": lam, "gn_boost": boost, "gn_floor": eq.floor,
                               "gn_accepted": {k: v.cpu() for k, v in best.items()},
                               "gn_tau": None if prior is None else prior.tau.cpu(),
                               "gn_center": {} if prior is None else {k: v.cpu() for k, v in prior.center.items()},
                               "gn_choice": None if choice is None else choice.to_json()}
            checkpoint(state)
            last_ckpt = time.monotonic()
        if wants_stop:
            bar.close()
            raise FitInterrupted(f"stop requested after iteration {state.iteration} of level {resolution}")
    if best is not None:
        _restore(variables, best)  # the last proposal was not evaluated: end on the accepted point
    bar.close()
    hist = state.history
    return LevelResult(resolution, state.iteration, time.perf_counter() - t0, hist[-1] if hist else float("nan"),
                       hist[0] if hist else float("nan"), converged_gn(hist, cfg, resolution), len(data.records),
                       len(data.frame_ids), int(data.touched.sum()), [round(v, 7) for v in hist],
                       None if choice is None else choice.to_json())
