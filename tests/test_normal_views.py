"""`normal_min_views` (issue 10, finding 3): a texel that fewer than N of a step's frames see keeps the
normal its level started from. The Gauss-Newton step with such texels is the step of the system without
their normal rows; a whole run (either solver) with N larger than any texel's views writes the flat map."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from polarface.optim import gauss_newton as gn
from polarface.optim.phases import Phase
from tests.test_gauss_newton import _problem


@pytest.mark.parametrize("step", ["diffuse", "specular", "diffuse-falloff"])
def test_fixed_normals_step_is_the_reduced_systems(step):
    """float64: where the normal is fixed its step is exactly 0; with every texel fixed, the other maps'
    and the globals' steps equal those of the phase without "normal" (1e-9 of the largest); with half the
    texels fixed, the free ones' normals move."""
    cfg, phase, v, gb, light, res = _problem(step, seed=11)
    reduced = Phase(phase.name, phase.polarizations, tuple(k for k in phase.trainable if k != "normal"),
                    phase.level_maps)
    cover = torch.ones(res, res, dtype=torch.bool)
    lay, lay_r = gn.Layout(phase.trainable), gn.Layout(reduced.trainable)
    eq = gn.normal_equations(v, phase, lambda: [gb], light, cfg, res, irls_floor=None)
    eq_r = gn.normal_equations(v, reduced, lambda: [gb], light, cfg, res, irls_floor=None)
    st, sg = gn.solve_step(eq, lay, 1e-2, cover, normal_free=torch.zeros(res, res, dtype=torch.bool))
    st_r, sg_r = gn.solve_step(eq_r, lay_r, 1e-2, cover)
    assert torch.count_nonzero(st[lay.map_slices["normal"]]) == 0
    for k, sl in lay_r.map_slices.items():
        want = st_r[sl]
        assert torch.allclose(st[lay.map_slices[k]], want, rtol=0, atol=1e-9 * float(want.abs().max())), k
    for k, sl in lay_r.global_slices.items():
        assert torch.allclose(sg[lay.global_slices[k]], sg_r[sl], rtol=1e-9, atol=1e-15), k
    half = torch.zeros(res, res, dtype=torch.bool)
    half[:, : res // 2] = True
    st_h, _ = gn.solve_step(eq, lay, 1e-2, cover, normal_free=half)
    n = st_h[lay.map_slices["normal"]]
    assert torch.count_nonzero(n[:, ~half]) == 0
    assert float(n[:, half].abs().mean()) > 1e-3


@pytest.mark.parametrize("solver", ["adam", "gn"])
def test_a_run_whose_texels_all_have_too_few_views_keeps_the_flat_normal_map(synthetic_tiny_capture, tmp_path,
                                                                           solver):
    """normal_min_views above the capture's frame count: no texel's normal trains in either step, so the
    written normal map is (0, 0, 1) everywhere (1e-6); with 0 (the default) the same run's map is not flat."""
    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct
    from polarface.rundir import read_run_dir

    base = dict(resolution=64, levels=(16, 32, 64), solver=solver, gn_iterations=3, max_iterations=12,
                min_iterations=12)
    for views, flat in ((10**6, True), (0, False)):
        out = tmp_path / f"{solver}-{views}"
        reconstruct(synthetic_tiny_capture, out, make_config("smoke", normal_min_views=views, **base), progress=False)
        n = read_run_dir(out).textures["normal"]
        err = float(np.abs(n - np.array([0.0, 0.0, 1.0], dtype=n.dtype)).max())
        assert (err < 1e-6) == flat, (views, err)


def test_a_two_frame_capture_with_normal_min_views_keeps_flat_normals_and_says_so(synthetic_tiny_capture, tmp_path):
    """Two training frames per polarization and --normal-min-views 3: every seen texel has too few views,
    so metrics.json gives share_normal_fixed 1, the warning names the option instead of warning of a bad
    normal map, and the map is flat (1e-6); textures/views.exr counts at most the two frames a texel."""
    from polarface.config import make_config
    from polarface.io.run_metrics import RunMetrics
    from polarface.jobs.reconstruct import reconstruct
    from polarface.rundir import read_run_dir
    from tests.test_fill_and_clipping import _short_capture

    cap_dir = _short_capture(synthetic_tiny_capture, tmp_path, 2)
    cfg = make_config("smoke", resolution=64, levels=(16, 32, 64), max_iterations=10, min_iterations=10,
                      normal_min_views=3)
    reconstruct(cap_dir, tmp_path / "run", cfg, progress=False, report=False)
    m = RunMetrics.read(tmp_path / "run" / "metrics.json")
    assert [s.views.share_normal_fixed for s in m.steps] == [1.0, 1.0]
    assert any("--normal-min-views" in w and "may be worse" not in w for w in m.warnings), m.warnings
    n = read_run_dir(tmp_path / "run").textures["normal"]
    assert float(np.abs(n - np.array([0.0, 0.0, 1.0], dtype=n.dtype)).max()) < 1e-6
    from polarface.io.images import read_image

    views = read_image(tmp_path / "run" / "textures" / "views.exr").pixels[..., 0]  # frames per texel
    assert views.shape == (64, 64) and views.max() <= 2 and (views > 0).any()
