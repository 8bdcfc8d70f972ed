"""Does textures/uncertainty.exr say where the maps are wrong? For a run of a capture with ground truth:
per texel the albedo's relative error and the normal's angular error against the truth, their Spearman
rank correlation with the uncertainty u (and, for comparison, with the number of views), and the error by
quartile of u.

    python -m benchmarks.uncertainty_vs_error RUN_DIR CAPTURE [--texels covered|seen]

`covered`: the texels coverage.png marks constrained; `seen`: every texel some training frame sees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def analyse(run: Path, capture: Path, texels: str = "covered") -> list[str]:
    from scipy.stats import spearmanr

    from polarface.io.images import read_image
    from polarface.rundir import read_run_dir
    from polarface.textures.resize import resize_texture_image

    r, g = read_run_dir(run), read_run_dir(capture / "ground_truth")
    res = r.textures["diffuse_albedo"].shape[0]
    gt = {k: resize_texture_image(v, res) for k, v in g.textures.items()}
    u = read_image(run / "textures" / "uncertainty.exr").pixels
    views = read_image(run / "textures" / "views.exr").pixels[..., 0]
    mask = (read_image(run / "textures" / "coverage.png").pixels[..., 0] > 0.9) if texels == "covered" else views > 0
    kd, kdt = r.textures["diffuse_albedo"], gt["diffuse_albedo"]
    albedo_err = np.abs(kd - kdt).mean(-1) / np.maximum(kdt.mean(-1), 1e-3)
    n, nt = r.textures["normal"], gt["normal"]
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    nt = nt / np.linalg.norm(nt, axis=-1, keepdims=True)
    normal_err = np.degrees(np.arccos(np.clip((n * nt).sum(-1), -1.0, 1.0)))
    lines = [f"{run}: {int(mask.sum()):,} {texels} texels at {res}²", "",
             "| map | Spearman(u, error) | Spearman(−views, error) | median error by quartile of u (low → high) |",
             "|---|---|---|---|"]
    for name, err, uc, unit in (("albedo (relative error)", albedo_err, u[..., 0], ""),
                                ("normal (angular error)", normal_err, u[..., 1], "°")):
        e, uu, vv = err[mask], uc[mask], views[mask]
        qs = np.quantile(uu, [0.0, 0.25, 0.5, 0.75, 1.0])
        meds = []
        for a, b in zip(qs[:-1], qs[1:]):
            sel = (uu >= a) & (uu <= b)
            meds.append(f"{np.median(e[sel]):.3g}{unit} (u {a:.2f}–{b:.2f})")
        lines.append(f"| {name} | {spearmanr(uu, e)[0]:.3f} | {spearmanr(-vv, e)[0]:.3f} | {'; '.join(meds)} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("capture", type=Path)
    ap.add_argument("--texels", choices=("covered", "seen"), default="covered")
    a = ap.parse_args(argv)
    print("\n".join(analyse(a.run, a.capture, a.texels)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
