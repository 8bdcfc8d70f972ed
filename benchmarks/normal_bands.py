"""`python -m benchmarks.normal_bands SCENE RUN...`: how far each run's tangent-space normal map is from the
ground truth in its low-pass bands — mean over the covered texels (the `full` run's coverage.png) of
|B_σ * (n − n_true)_xy| for σ from 1/256 to 1/8 of the UV square (`polarface.optim.lowpass`'s blur),
beside the flat map's |B_σ * n_true,xy|. Where a run's figure is below the flat map's, its low frequencies
are closer to the truth than the mesh's: a low-pass penalty (`--normal-lowpass`) can only move them away.

SCENE: a quality-benchmark scene folder (capture/ground_truth and runs/ inside); RUN: names under runs/."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

FRACTIONS = (1 / 256, 1 / 128, 1 / 64, 1 / 32, 1 / 16, 1 / 8)


def _normal(run: Path) -> torch.Tensor:
    from polarface.rundir import read_textures

    return torch.from_numpy(np.ascontiguousarray(read_textures(run)["normal"])).double().permute(2, 0, 1)


def band_errors(scene: Path, runs: list[str]) -> dict[str, dict[str, float]]:
    """σ fraction (as "1/64") -> {"flat": ..., run: ...}."""
    from polarface.io.images import read_image
    from polarface.optim import lowpass

    truth = _normal(scene / "capture" / "ground_truth")
    c = read_image(scene / "runs" / "full" / "textures" / "coverage.png").pixels
    mask = torch.from_numpy(np.ascontiguousarray(c[..., 0] if c.ndim == 3 else c)) > 0.5
    maps = {r: _normal(scene / "runs" / r) - truth for r in runs}
    saved = lowpass.SIGMA_FRACTION
    out = {}
    try:
        for f in FRACTIONS:
            lowpass.SIGMA_FRACTION = f

            def mean_lp(x: torch.Tensor) -> float:
                return float(lowpass.blur(x[:2]).square().sum(0).sqrt()[mask].mean())

            out[f"1/{round(1 / f)}"] = {"flat": mean_lp(truth), **{r: mean_lp(d) for r, d in maps.items()}}
    finally:
        lowpass.SIGMA_FRACTION = saved
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.normal_bands", description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="a scene folder of a quality-benchmark results folder (required)")
    ap.add_argument("runs", nargs="+", help="run names under SCENE/runs (required)")
    a = ap.parse_args(argv)
    rows = band_errors(a.scene, a.runs)
    cols = ["flat"] + a.runs
    print("| σ (UV) | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for f, v in rows.items():
        print(f"| {f} | " + " | ".join(f"{v[c]:.4f}" for c in cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
