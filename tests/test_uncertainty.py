"""textures/uncertainty.exr (`polarface.optim.uncertainty`): u_p = sqrt(τ_p [(H + diag τ)⁻¹]_pp) per texel —
1 where no record constrains a value, small where many do, and near 1 along a direction the records leave
free even when every diagonal curvature is large (an albedo change and a tilt that explain the same pixels)."""

from __future__ import annotations

import math

import numpy as np
import torch

from polarface.io.images import read_image
from polarface.optim.gauss_newton import Layout
from polarface.optim.uncertainty import REFERENCE_PRIOR, uncertainty_from_sums


def _packed(H: torch.Tensor, layout: Layout) -> torch.Tensor:
    return H[layout.triu[0], layout.triu[1]]


def test_uncertainty_of_unseen_well_seen_and_ambiguous_texels():
    layout = Layout(("diffuse_albedo", "normal", "ambient"))  # P = 9: k_d 0-2, normal 3-5, k_a 6-8
    P, r = layout.P, 2
    tex = torch.zeros(r * r, layout.channels, dtype=torch.float64)
    eye = torch.eye(P, dtype=torch.float64)
    tex[1, :layout.n_sym] = _packed(4.0 * eye, layout)  # well seen: the median texel
    tex[2, :layout.n_sym] = _packed(400.0 * eye, layout)  # seen 100x as much
    v = torch.zeros(P, dtype=torch.float64)
    v[0], v[3] = 1.0, 1.0  # k_d red and the normal's x move together: that direction unseen
    v /= v.norm()
    tex[3, :layout.n_sym] = _packed(4000.0 * (eye - torch.outer(v, v)), layout)
    seen = torch.tensor([False, True, True, True])
    u = uncertainty_from_sums(tex, layout, seen, ["diffuse_albedo", "normal"], r * r, r)
    tau = REFERENCE_PRIOR * 400.0  # median over the seen texels of H_pp: (4, 400, 4000 (1 - 1/2) or 4000)
    assert u["diffuse_albedo"].shape == (r, r)
    assert u["diffuse_albedo"][0, 0] == 1.0 and u["normal"][0, 0] == 1.0  # no curvature: the prior's spread
    assert abs(u["diffuse_albedo"][0, 1] - math.sqrt(tau / (4.0 + tau))) < 1e-6
    assert abs(u["diffuse_albedo"][1, 0] - math.sqrt(tau / (400.0 + tau))) < 1e-6
    # the free direction: each diagonal is 2000-4000, yet k_d red and normal x stay ~ as uncertain as the prior
    inv = torch.linalg.inv(4000.0 * (eye - torch.outer(v, v)) + tau * eye)
    assert abs(u["diffuse_albedo"][1, 1] - math.sqrt(tau * float(inv[0, 0]))) < 1e-6
    assert u["diffuse_albedo"][1, 1] > 0.7 and u["normal"][1, 1] > 0.7
    assert math.sqrt(tau / (2000.0 + tau)) < 0.1  # what the diagonal alone would have said


def test_a_run_writes_uncertainty_that_falls_with_the_views(smoke_run):
    """The smoke run of the tiny capture: u in [0, 1] for the three maps; texels seen by six or more
    frames are far surer than those seen by one or two, and texels no frame sees are ~1."""
    u = read_image(smoke_run / "textures" / "uncertainty.exr").pixels
    views = read_image(smoke_run / "textures" / "views.exr").pixels[..., 0]
    assert u.shape[:2] == views.shape and u.shape[2] == 3
    assert float(u.min()) >= 0.0 and float(u.max()) <= 1.0
    many, few, none = views >= 6, (views >= 1) & (views <= 2), views == 0
    assert many.sum() > 100 and few.sum() > 100 and none.sum() > 100
    for c, name in enumerate(("albedo", "normal", "gain")):
        assert np.median(u[..., c][many]) < 0.5 * np.median(u[..., c][few]), name
        assert np.median(u[..., c][none]) > 0.99, name


def test_auto_computes_the_map_up_to_2048_and_off_writes_none(synthetic_tiny_capture, tmp_path):
    from dataclasses import replace

    from polarface.config import make_config
    from polarface.jobs.reconstruct import reconstruct
    from polarface.optim.uncertainty import wanted

    cfg = make_config("smoke")
    assert wanted(replace(cfg, resolution=2048)) and not wanted(replace(cfg, resolution=4096))
    assert wanted(replace(cfg, resolution=4096, uncertainty="on"))
    assert not wanted(replace(cfg, uncertainty="off"))
    run = tmp_path / "run"
    reconstruct(synthetic_tiny_capture, run, make_config("smoke", resolution=32, levels=(16, 32), max_iterations=2,
                                                         uncertainty="off"), progress=False)
    assert (run / "textures" / "views.exr").is_file() and not (run / "textures" / "uncertainty.exr").exists()


def test_the_uncertainty_vs_error_benchmark_reads_a_run(smoke_run, synthetic_tiny_capture):
    """benchmarks.uncertainty_vs_error on the smoke run: a row per map with rank correlations in [-1, 1]."""
    from benchmarks.uncertainty_vs_error import analyse

    lines = analyse(smoke_run, synthetic_tiny_capture, "seen")
    rows = [ln for ln in lines if ln.startswith("| albedo") or ln.startswith("| normal")]
    assert len(rows) == 2
    for row in rows:
        rho_u, rho_v = (float(c) for c in row.split("|")[2:4])
        assert -1.0 <= rho_u <= 1.0 and -1.0 <= rho_v <= 1.0
