"""Figures of a scene's results (matplotlib, `pip install -e '.[bench]'`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.quality.scores import MethodScores
from benchmarks.quality.scoring import coverage_mask
from benchmarks.scenes import HEAD_CREDIT
from polarface.eval.textures import highpass
from polarface.io.colour import linear_to_srgb
from polarface.io.images import read_image
from polarface.jobs.baselines import BASELINES
from polarface.rundir import read_run_dir
from polarface.textures.resize import resize_texture_image


def _crop_window(mask: np.ndarray, detail: np.ndarray, size: int) -> tuple[int, int]:
    """Top-left corner of the size x size window fully inside the mask with the most ground-truth detail."""
    import cv2

    m = mask.astype(np.float32)
    full = cv2.boxFilter(m, -1, (size, size), normalize=True, borderType=cv2.BORDER_CONSTANT)
    energy = cv2.boxFilter(detail.astype(np.float32), -1, (size, size), normalize=True, borderType=cv2.BORDER_CONSTANT)
    score = np.where(full > 0.999, energy, -1.0 + full)
    h = size // 2
    score[:h], score[-h:], score[:, :h], score[:, -h:] = -2, -2, -2, -2
    y, x = np.unravel_index(np.argmax(score), score.shape)
    return int(y - h), int(x - h)


def heldout_figure(meth: dict[str, MethodScores], names: list[str], scene: str):
    """Held-out PSNR and FLIP per method, co-located vs novel light."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    x = np.arange(len(names))
    for ax, value, label in ((axes[0], lambda g: g.psnr, "PSNR dB (higher is better)"),
                             (axes[1], lambda g: g.flip, "FLIP (lower is better)")):
        for _k, (group, off) in enumerate((("co-located", -0.2), ("novel", 0.2))):
            vals = [None if (g := meth[n].held_out.get(group)) is None else value(g) for n in names]
            ax.bar(x + off, [np.nan if v is None else v for v in vals], 0.4, label=group)
        ax.set_xticks(x, names, rotation=35, ha="right")
        ax.set_title(f"held-out frames: {label}")
        ax.legend(fontsize=8)
        if ax is axes[0]:
            vals = [a.psnr for n in names if (a := meth[n].held_out.all) is not None and np.isfinite(a.psnr)]
            if vals:
                ax.set_ylim(max(0, min(vals) - 5), max(vals) + 2)
    fig.suptitle(f"{scene}: held-out fidelity")
    fig.tight_layout()
    return fig


def textures_figure(meth: dict[str, MethodScores], names: list[str], scene: str):
    """The texture measures the claims use, per method."""
    plt = _pyplot()
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    panels = [("albedo PSNR dB ↑", lambda s: s.measures.textures.albedo_psnr),
              ("normal mean error ° ↓", lambda s: s.measures.textures.normal_mean_deg),
              ("leakage: corr(albedo err, k_s), detail ↓", lambda s: s.measures.leakage.gain_detail.correlation),
              ("highest-band rel. error ↓ (albedo, normal)", None)]
    for ax, (title, f) in zip(axes, panels):
        if f is None:
            for _k, (mp, off) in enumerate((("albedo", -0.2), ("normal", 0.2))):
                v = [(meth[n].measures.sharpness.albedo if mp == "albedo" else meth[n].measures.sharpness.normal)
                     .band_rel_error for n in names]
                ax.bar(x + off, [np.nan if a is None else a for a in v], 0.4, label=mp)
            ax.legend(fontsize=8)
        else:
            v = [f(meth[n]) for n in names]
            ax.bar(x, [np.nan if a is None else a for a in v], 0.6,
                   color=["C3" if n == "full" else ("C7" if n in BASELINES else "C0") for n in names])
        ax.set_xticks(x, names, rotation=35, ha="right")
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"{scene}: textures against the ground truth (covered texels)")
    fig.tight_layout()
    return fig


def crops_figure(entry: dict, capture: Path, names: list[str], scene: str):
    """Texture crops: ground truth, then every method (albedo sRGB; normal (n+1)/2)."""
    plt = _pyplot()
    runs = Path(entry["capture"]).parent / "runs"
    gt = read_run_dir(capture / "ground_truth").textures
    full_tex = read_run_dir(runs / "full").textures
    res = full_tex["diffuse_albedo"].shape[0]
    mask = coverage_mask(runs / "full")
    if mask.shape[0] != res:
        mask = resize_texture_image(mask.astype(np.float32)[..., None], res)[..., 0] > 0.5
    g_alb = resize_texture_image(gt["diffuse_albedo"], res)
    g_nrm = resize_texture_image(gt["normal"], res)
    size = max(16, res // 4)
    y0, x0 = _crop_window(mask, np.sum(highpass(g_alb, 1.0) ** 2, axis=-1), size)
    cols = [("ground truth", {"diffuse_albedo": g_alb, "normal": g_nrm})]
    cols += [(n, read_run_dir(runs / n).textures) for n in names]
    fig, axes = plt.subplots(2, len(cols), figsize=(1.9 * len(cols), 4.2))
    for j, (label, tex) in enumerate(cols):
        a = resize_texture_image(tex["diffuse_albedo"], res)[y0:y0 + size, x0:x0 + size]
        nm = resize_texture_image(tex["normal"], res)[y0:y0 + size, x0:x0 + size]
        axes[0, j].imshow(np.clip(linear_to_srgb(np.clip(a, 0, 1)), 0, 1), interpolation="nearest")
        axes[1, j].imshow(np.clip((nm + 1) / 2, 0, 1), interpolation="nearest")
        axes[0, j].set_title(label, fontsize=8)
        for i in range(2):
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
    axes[0, 0].set_ylabel("diffuse albedo", fontsize=8)
    axes[1, 0].set_ylabel("normal map", fontsize=8)
    fig.suptitle(f"{scene}: texture crops ({size}² texels at ({x0}, {y0}) of {res}²)", fontsize=10)
    fig.tight_layout()
    return fig


def renders_figure(entry: dict, names: list[str]):
    """One held-out frame (a novel-light one if there is one): target | render | error, every method."""
    plt = _pyplot()
    meth = entry["methods"]
    runs = Path(entry["capture"]).parent / "runs"
    frames = meth["full"].frames
    pick = next((f for f in frames if f.light == "novel"), frames[0] if frames else None)
    if pick is None:
        return None
    stem = Path(pick.name).stem
    imgs = [(n, runs / n / "eval" / f"{stem}_compare.png") for n in names]
    imgs = [(n, p) for n, p in imgs if p.is_file()]
    pix = [read_image(p).pixels[..., :3] for _, p in imgs]
    w = pix[0].shape[1] // 3
    seen = np.zeros((pix[0].shape[0], w), bool)
    for im in pix:
        seen |= im[:, :w].max(axis=-1) > 0.02  # the head in the target panel
    ys, xs = np.nonzero(seen) if seen.any() else (np.arange(pix[0].shape[0]), np.arange(w))
    y0, y1 = max(0, ys.min() - 8), min(pix[0].shape[0], ys.max() + 9)
    x0, x1 = max(0, xs.min() - 8), min(w, xs.max() + 9)
    crops = [[im[y0:y1, k * w + x0:k * w + x1] for k in range(3)] for im in pix]  # target, render, error
    aspect = (y1 - y0) / (x1 - x0)
    ncol = len(imgs) + 1
    fig, axes = plt.subplots(2, ncol, figsize=(1.6 * ncol, 2 * 1.6 * aspect + 0.7), squeeze=False)
    axes[0, 0].imshow(crops[0][0], interpolation="bilinear")
    axes[0, 0].set_title("target", fontsize=8)
    axes[1, 0].axis("off")
    for j, ((n, _), c) in enumerate(zip(imgs, crops), start=1):
        axes[0, j].imshow(c[1], interpolation="bilinear")
        axes[1, j].imshow(c[2], interpolation="bilinear")
        axes[0, j].set_title(n, fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0, 1].set_ylabel("render", fontsize=8)
    axes[1, 1].set_ylabel("|error| 0 … 0.1", fontsize=8)
    fig.suptitle(f"held-out frame {stem} ({pick.polarization}, {pick.light} light)", fontsize=9)
    fig.tight_layout()
    return fig


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def make_figures(fig_dir: Path, scene: str, entry: dict, capture: Path) -> list[Path]:
    """The scene's four figures as FIG_DIR/<scene>-{heldout,textures,crops,renders}.png (the real head's
    carry its credit line)."""
    plt = _pyplot()
    fig_dir.mkdir(parents=True, exist_ok=True)
    credit = f"Data: {HEAD_CREDIT}" if scene.startswith("lee-perry-smith") else None
    meth = entry["methods"]
    names = list(meth)
    figs = {"heldout": heldout_figure(meth, names, scene), "textures": textures_figure(meth, names, scene),
            "crops": crops_figure(entry, capture, names, scene), "renders": renders_figure(entry, names)}
    paths = []
    for name, fig in figs.items():
        if fig is None:
            continue
        if credit:
            fig.text(0.5, 0.003, credit, ha="center", va="bottom", fontsize=7, color="0.3")
        p = fig_dir / f"{scene}-{name}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)
    return paths
