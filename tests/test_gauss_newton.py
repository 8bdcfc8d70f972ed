"""The Gauss-Newton solver (polarface.optim.gauss_newton) against autograd, in float64 on random G-buffers:
the lookup's adjoint, the gradient in the normal equations (maps and globals), the per-texel bound on
the texture block, and a step that lowers the loss; and a whole run that resumes exactly."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from polarface.config import make_config
from polarface.optim import gauss_newton as gn
from polarface.optim.losses import l1_toward_zero, total_variation
from polarface.optim.params import FitVariables
from polarface.optim.phases import phases_for
from polarface.optim.weights import observation_weight
from polarface.render.renderer import Lighting, render, sample_textures, shade
from polarface.shading.brdf import Material
from polarface.textures.sampling import LookupAdjoint, lookup_adjoint, sample_bilinear, sample_trilinear
from polarface.textures.texture_set import TextureSet
from tests.test_fast_backend import random_gbuffer, random_maps

DT = torch.float64


@pytest.mark.parametrize("resolution,top_level", [(16, 2.5), (64, 0.9), (48, 3.2)])
def test_lookup_adjoint_is_the_lookups_transpose(resolution, top_level):
    """<A* v, t> = <v, A t> for the trilinear and bilinear lookups (48: not halving exactly down the
    pyramid, the autograd path), and chunked sums equal one call; float64, 1e-12 relative."""
    gen = torch.Generator().manual_seed(1)
    n, c = 3000, 4
    uv = torch.rand(n, 2, generator=gen, dtype=DT) * 1.1 - 0.05  # some outside [0, 1]: border clamping
    level = torch.rand(n, generator=gen, dtype=DT) * top_level
    v = torch.randn(n, c, generator=gen, dtype=DT)
    t = torch.randn(c, resolution, resolution, generator=gen, dtype=DT)
    for lev, look in ((level, sample_trilinear(t, uv, level)), (None, sample_bilinear(t, uv))):
        adj = lookup_adjoint(v, uv, resolution, lev)  # (R*R, C)
        lhs = (adj * t.reshape(c, -1).T).sum()
        rhs = (v * look).sum()
        assert abs(float(lhs - rhs)) <= 1e-12 * float(rhs.abs() + 1)
        acc = LookupAdjoint(resolution, c, DT)
        for s in range(0, n, 700):
            acc.add(v[s:s + 700], uv[s:s + 700], None if lev is None else lev[s:s + 700])
        assert torch.allclose(acc.total(), adj, rtol=0, atol=1e-12)


# "-falloff": --fit-diffuse-falloff, β = 0.35 (trained in the diffuse step, fixed in the specular one)
STEPS = ["diffuse", "specular", "diffuse-falloff", "specular-falloff"]


def _problem(step: str, seed: int = 0):
    falloff = step.endswith("-falloff")
    step = step.removesuffix("-falloff")
    gen = torch.Generator().manual_seed(seed)
    res = 16
    gb = random_gbuffer(4000, gen, colocated=False, footprint_range=(-7.0, -3.5))
    if step == "specular":
        gb.parallel[:] = True
    cfg = make_config("smoke", solver="gn", resolution=res, fit_diffuse_falloff=falloff)
    phase = {p.name: p for p in phases_for(cfg)}[step]
    assert ("diffuse_lambert_blend" in phase.trainable) == (falloff and step == "diffuse")
    maps = random_maps(res, gen)
    v = FitVariables({**maps, "roughness_blend": torch.tensor(0.3, dtype=DT),
                      "diffuse_scale_parallel": torch.tensor([0.9, 1.0, 1.1], dtype=DT),
                      "diffuse_lambert_blend": torch.tensor(0.35 if falloff else 0.0, dtype=DT)})
    light = torch.tensor([3.0, 2.5, 2.0], dtype=DT)
    return cfg, phase, v, gb, light, res


def _data_loss(v: FitVariables, gb, light, cfg, res):
    mat = Material(v.tensors["roughness_blend"], cfg.lobe_exponents, cfg.lobes_normalized, cfg.f0, cfg.use_fresnel,
                   v.tensors["diffuse_lambert_blend"])
    out = render(v.textures(), gb, mat, Lighting(light, v.tensors["diffuse_scale_parallel"]), filtering=cfg.filtering)
    w = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, res, cfg.coarse_to_fine)
    return (w * (out.value - gb.target)).abs().mean()


@pytest.mark.parametrize("step", STEPS)
def test_normal_equations_gradient_is_the_losses(step):
    """With a vanishing IRLS floor, g of the normal equations is the gradient of the level's L1 loss
    (plus the ambient regularizers in the diffuse step) for every trained map and global; the loss is
    level_loss's. float64, 1e-9 relative."""
    cfg, phase, v, gb, light, res = _problem(step)
    eq = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, irls_floor=1e-300)
    layout = gn.Layout(phase.trainable)
    leaves = {k: v.tensors[k].clone().requires_grad_(True) for k in layout.maps + layout.globals}
    w = FitVariables({**v.tensors, **leaves})
    for k, t in leaves.items():
        w.tensors[k] = t
    loss = _data_loss(w, gb, light, cfg, res)
    if "ambient" in phase.trainable:
        ka = w.tensors["ambient"]
        loss = loss + cfg.ambient_tv_weight * total_variation(ka) + cfg.ambient_l1_weight * l1_toward_zero(ka)
    grads = dict(zip(leaves, torch.autograd.grad(loss, list(leaves.values()))))
    loss = loss.detach()
    assert abs(eq.loss - float(loss)) <= 1e-12 * abs(float(loss))
    assert abs(gn.level_loss(v, phase, lambda: [gb], light, cfg, res) - float(loss)) <= 1e-12 * abs(float(loss))
    g_tex = eq.tex[:, layout.n_sym:layout.n_sym + layout.P]  # (R*R, P)
    for k, sl in layout.map_slices.items():
        want = grads[k].reshape(grads[k].shape[0], -1).T
        assert torch.allclose(g_tex[:, sl], want, rtol=1e-9, atol=1e-9 * float(want.abs().max())), k
    for k, sl in layout.global_slices.items():
        assert torch.allclose(eq.g_g[sl], grads[k].reshape(-1), rtol=1e-9, atol=1e-15), k


@pytest.mark.parametrize("step", ["diffuse", "specular"])
def test_texel_bound_majorizes_the_gauss_newton_model(step):
    """For random map directions δ, the separable bound sum_k δ_kᵀ H_k δ_k is at least the exact
    Gauss-Newton curvature sum_r ω_r (J_r δ)² (forward-mode through lookup and shading), and is at most
    a few times it for smooth δ (a bound, not a wild over-estimate)."""
    cfg, phase, v, gb, light, res = _problem(step, seed=3)
    cfg = replace(cfg, ambient_tv_weight=0.0, ambient_l1_weight=0.0)  # the data term's curvature alone
    layout = gn.Layout(phase.trainable)
    eq = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, irls_floor=None)
    maps = {k: v.tensors[k] for k in layout.maps}

    samples = sample_textures(v.textures(), gb, cfg.filtering)

    def residual(*looked):  # the lookup is linear: forward-mode through the shading alone
        tex = {**samples, **dict(zip(maps, looked))}
        mat = Material(v.tensors["roughness_blend"], cfg.lobe_exponents, cfg.lobes_normalized, cfg.f0, cfg.use_fresnel)
        out = shade(tex, gb, mat, Lighting(light, v.tensors["diffuse_scale_parallel"]))
        wt = observation_weight(gb.normal, gb.w_o, gb.log2_footprint, res, cfg.coarse_to_fine)
        return wt * (out.value - gb.target)

    e0 = residual(*(samples[k] for k in maps)).detach()
    omega = 1.0 / e0.abs().clamp_min(gn.IRLS_FLOOR * float(e0.abs().mean()))
    gen = torch.Generator().manual_seed(5)
    iu0, iu1 = layout.triu
    H = torch.zeros(res * res, layout.P, layout.P, dtype=DT)
    H[:, iu0, iu1] = eq.tex[:, :layout.n_sym]
    H[:, iu1, iu0] = eq.tex[:, :layout.n_sym]
    ratios = []
    for smooth in (False, True):
        for _ in range(3):
            d = {k: torch.randn(t.shape, generator=gen, dtype=DT) for k, t in maps.items()}
            if smooth:
                d = {k: torch.nn.functional.interpolate(t[None, :, ::4, ::4], size=(res, res), mode="bilinear",
                                                        align_corners=False)[0] for k, t in d.items()}
            looked_d = sample_textures(TextureSet(**{**v.textures().maps(), **d}), gb, cfg.filtering)
            _, de = torch.func.jvp(residual, tuple(samples[k] for k in maps), tuple(looked_d[k] for k in maps))
            exact = float((omega * de.square()).sum()) / e0.numel()
            dv = torch.cat([d[k].reshape(d[k].shape[0], -1).T for k in layout.maps], 1)  # (R*R, P)
            bound = float(torch.einsum("kp,kpq,kq->", dv, H, dv))
            assert bound >= exact * (1 - 1e-9), (smooth, bound, exact)
            ratios.append((smooth, bound / exact))
    assert max(r for s, r in ratios if s) < 3.0, ratios


@pytest.mark.parametrize("step", STEPS)
def test_damped_step_lowers_the_loss(step):
    """From a perturbed truth (targets rendered from the maps), one solved step with modest damping lowers
    the level's loss, and a few accepted steps lower it by more than half."""
    cfg, phase, v, gb, light, res = _problem(step, seed=7)
    with torch.no_grad():
        mat = Material(v.tensors["roughness_blend"], cfg.lobe_exponents, cfg.lobes_normalized, cfg.f0, cfg.use_fresnel,
                       v.tensors["diffuse_lambert_blend"])
        gb.target.copy_(render(v.textures(), gb, mat, Lighting(light, v.tensors["diffuse_scale_parallel"])).value)
    layout = gn.Layout(phase.trainable)
    gen = torch.Generator().manual_seed(8)
    for k in layout.maps:
        v.tensors[k] = v.tensors[k] * (1 + 0.15 * torch.randn(v.tensors[k].shape, generator=gen, dtype=DT))
    v.tensors["roughness_blend"] = torch.tensor(0.5, dtype=DT)
    if "diffuse_lambert_blend" in layout.globals:
        v.tensors["diffuse_lambert_blend"] = torch.tensor(0.6, dtype=DT)  # the truth is 0.35
    v.project()
    cover = torch.ones(res, res, dtype=torch.bool)
    chunks = lambda: [gb]  # noqa: E731
    start = gn.level_loss(v, phase, chunks, light, cfg, res)
    losses = [start]
    lam = 1e-2
    for _ in range(4):
        eq = gn.normal_equations(v, phase, chunks, light, cfg, res, irls_floor=None)
        snap = gn._snapshot(v, layout)
        gn._apply(v, layout, *gn.solve_step(eq, layout, lam, cover))
        new = gn.level_loss(v, phase, chunks, light, cfg, res)
        if new >= losses[-1]:
            gn._restore(v, snap)
            lam *= 4
            continue
        losses.append(new)
    assert losses[1] < start, losses
    assert losses[-1] < 0.5 * start, losses


@pytest.mark.slow
@pytest.mark.parametrize("backend,prior_views,choices,stop_in", [
    ("reference", 0.0, (), "second"), ("fast", 0.0, (), "second"), ("fast", 8.0, (), "second"),
    ("fast", 0.0, (0.01, 0.3), "choosing"), ("fast", 0.0, (0.01, (0.01, 0.3)), "after choosing")])
def test_gn_run_resumes_exactly_from_a_mid_level_checkpoint(synthetic_tiny_capture, tmp_path, backend, prior_views,
                                                            choices, stop_in):
    """--solver gn on the tiny capture, with the autograd sums and with the fused kernels (and with the
    prior scaled by each texel's views, whose scale is rebuilt on resume; and with the last level's weight
    chosen by held-out frames, stopped while choosing or after): every level's loss only falls (rejected
    steps are undone), and a run killed mid-level after a checkpoint resumes to bit-identical maps and α."""
    import numpy as np

    if backend == "fast":
        pytest.importorskip("numba")

    from polarface.jobs.reconstruct import reconstruct
    from polarface.optim.fit import FitInterrupted
    from polarface.rundir import read_run_dir

    cfg = make_config("smoke", resolution=64, levels=(16, 32, 64), solver="gn", gn_iterations=6,
                      checkpoint_minutes=0.0, backend=backend, evidence_prior_views=prior_views,
                      evidence_prior_choices=choices)
    full = tmp_path / "full"
    m = reconstruct(synthetic_tiny_capture, full, cfg, progress=False)
    for step in m.steps:
        for lv in step.levels:
            h = lv.loss_history
            assert all(b <= a for a, b in zip(h, h[1:])), (step.name, lv.resolution, h)
            assert h[-1] < h[0], (step.name, lv.resolution, h)
    part = tmp_path / "part"
    first, second, last = m.steps[0].levels

    def chose(lv):  # the iterations a level counts while choosing its weight: every choosing pass but the first
        return (lv.evidence_prior or {"passes": 1})["passes"] - 1

    done2 = first.iterations + chose(first) + second.iterations + chose(second)
    stop = {"second": first.iterations + chose(first) + 3,  # the diffuse step's second level, its third pass
            # the last level: the third pass of choosing (nothing saved: the level starts again) or the main
            # loop's second iteration after it (checkpointed with the choice)
            "choosing": done2 + 3, "after choosing": done2 + chose(last) + 2}
    with pytest.raises(FitInterrupted):
        reconstruct(synthetic_tiny_capture, part, cfg, progress=False, stop_after_iterations=stop[stop_in])
    b_metrics = reconstruct(synthetic_tiny_capture, part, cfg, progress=False, resume=True)
    if choices:
        assert [lv.evidence_prior for lv in b_metrics.steps[0].levels] == [lv.evidence_prior for lv in m.steps[0].levels]
    a, b = read_run_dir(full), read_run_dir(part)
    for k in a.textures:
        np.testing.assert_array_equal(a.textures[k], b.textures[k], err_msg=k)
    assert a.material == b.material


def test_convergence_rule():
    """Two accepted steps in a row, the last gaining < gn_rel_tol: converged; a rejection (the loss
    repeated) is not convergence; a stall of damped steps over STALL_WINDOW iterations is."""
    cfg = make_config("smoke", solver="gn", gn_rel_tol=1e-3)
    assert not gn.converged_gn([1.0, 0.5], cfg)
    assert gn.converged_gn([1.0, 0.5, 0.49999], cfg)
    assert not gn.converged_gn([1.0, 0.5, 0.5], cfg)  # rejected
    assert not gn.converged_gn([1.0, 0.6, 0.5], cfg)
    w = gn.STALL_WINDOW
    stall = [1.0] + [0.5] * (2 * w - 2) + [0.4999]
    assert gn.converged_gn(stall, cfg)
    assert not gn.converged_gn([1.0] + [0.5] * (w - 1) + [0.4999], cfg)  # too early in the level for the stall rule
    # gn_coarse_rel_tol: the levels before the last stop at it; the last, and a call without a level, at gn_rel_tol
    coarse = replace(cfg, schedule=replace(cfg.schedule, gn_coarse_rel_tol=1e-2))
    first, last = coarse.levels()[0], coarse.levels()[-1]
    gain_5e3 = [1.0, 0.5, 0.4975]
    assert gn.converged_gn(gain_5e3, coarse, first) and not gn.converged_gn(gain_5e3, coarse, last)
    assert not gn.converged_gn(gain_5e3, coarse) and not gn.converged_gn(gain_5e3, cfg, first)


@pytest.mark.parametrize("bad", ["-0.1", "nan", "inf", "much", "0.1,x", ",", "0.1,-1", "automatic", "0.1/", "/0.1",
                                 "0.1/x", "0.1/0.2/0.3", "-1/0.1", "0.1/inf", "0.1/nan"])
def test_evidence_prior_must_be_a_finite_nonnegative_number(bad, capsys):  # or auto, or a list of them
    from polarface.cli import main

    with pytest.raises(SystemExit) as e:
        main(["reconstruct", "cap", "--out", "run", "--solver", "gn", "--evidence-prior", bad])
    assert e.value.code == 2 and "--evidence-prior" in capsys.readouterr().err


def test_the_normal_map_can_have_its_own_prior_weight():
    """`--evidence-prior W/Wn`: τ is W × the median seen texel's curvature on the albedo and ambient channels,
    Wn × it on the normal map's; a normal map pinned by a large Wn takes (almost) no step, and the other
    maps take the step of the system with the normals held (`normal_free` False everywhere), within 2 %."""
    cfg, phase, v, gb, light, res = _problem("diffuse", seed=3)
    layout = gn.Layout(phase.trainable)
    cover = torch.ones(res, res, dtype=torch.bool)
    eq0 = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, irls_floor=None)
    med = eq0.tex[:, layout.diag].median(dim=0).values
    n = layout.map_slices["normal"]
    prior = gn.Prior.at_start(eq0, layout, v, (0.01, 0.5), cover)
    expected = 0.01 * med
    expected[n] = 0.5 * med[n]
    torch.testing.assert_close(prior.tau, expected.to(prior.tau.dtype))
    torch.testing.assert_close(gn.Prior.at_start(eq0, layout, v, 0.01, cover).tau, (0.01 * med).to(prior.tau.dtype))
    steps = {}
    for w, held in (((0.01, 0.01), False), ((0.01, 1e4), False), ((0.01, 0.01), True)):
        eq = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, irls_floor=None)
        gn.Prior.at_start(eq, layout, v, w, cover).add(eq.tex, layout, v)
        free = torch.zeros(res, res, dtype=torch.bool) if held else None
        steps[w, held] = gn.solve_step(eq, layout, 1e-3, cover, normal_free=free)[0]
    free, pinned, held = steps[(0.01, 0.01), False], steps[(0.01, 1e4), False], steps[(0.01, 0.01), True]
    assert float(pinned[n].abs().max()) < 1e-3 * float(free[n].abs().max())
    others = [sl for k, sl in layout.map_slices.items() if k != "normal"]
    for sl in others:
        torch.testing.assert_close(pinned[sl], held[sl], rtol=0.02, atol=0.02 * float(held[sl].abs().max()))


def test_prior_scale_follows_each_texels_views():
    """`evidence_prior_views` = V0: τ × max(1, V0 / max(V, 1)) per texel (unseen and once-seen texels alike get
    V0), added to that texel's diagonal and gradient; 0 = no scale (and no views needed)."""
    cfg = make_config("smoke", solver="gn", evidence_prior_views=4.0)
    views = torch.tensor([[0, 1, 2], [3, 4, 9]], dtype=torch.int32)
    scale = gn.Prior.views_scale(cfg, views)
    torch.testing.assert_close(scale, torch.tensor([[4.0, 4.0, 2.0], [4 / 3, 1.0, 1.0]], dtype=torch.float64))
    assert gn.Prior.views_scale(replace(cfg, evidence_prior_views=0.0), None) is None
    with pytest.raises(ValueError, match="views"):
        gn.Prior.views_scale(cfg, None)
    # what the scale does to the per-texel sums: τ·s on the diagonal, τ·s·(θ − c) on the gradient
    layout = gn.Layout(("specular_gain",))
    r = 2
    variables = FitVariables.initial(r, albedo=0.5, gain=0.3, roughness_blend=0.5, device="cpu", dtype=torch.float64)
    c = {"specular_gain": variables.tensors["specular_gain"].detach().clone()}
    variables.tensors["specular_gain"] = c["specular_gain"] + 0.5
    s = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    prior = gn.Prior(torch.full((layout.P,), 0.1, dtype=torch.float64), c, s)
    acc = torch.zeros(r * r, layout.n_sym + layout.P, dtype=torch.float64)
    value = prior.add(acc, layout, variables)
    torch.testing.assert_close(acc[:, layout.diag[0]], 0.1 * s)
    torch.testing.assert_close(acc[:, layout.n_sym], 0.1 * s * 0.5)
    assert value == pytest.approx(0.5 * 0.1 * 0.25 * float(s.sum()))
    assert prior.value(layout, variables) == pytest.approx(value)


@pytest.mark.parametrize("bad", ["-1", "nan", "inf"])
def test_evidence_prior_views_must_be_a_finite_nonnegative_number(bad, capsys):
    from polarface.cli import main

    with pytest.raises(SystemExit) as e:
        main(["reconstruct", "cap", "--out", "run", "--solver", "gn", "--evidence-prior-views", bad])
    assert e.value.code == 2 and "--evidence-prior-views" in capsys.readouterr().err
