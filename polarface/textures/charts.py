"""UV charts in texture space: which texels lie inside the mesh's UV triangles, and dilation of a
texture past the chart borders so bilinear lookups and mip-mapping at seams don't pick up background."""

from __future__ import annotations

import cv2
import numpy as np

_SHIFT = 4  # cv2 sub-pixel bits


def chart_mask(corner_uvs: np.ndarray, resolution: int) -> np.ndarray:
    """(R,R) bool: texels whose centre lies inside some UV triangle, plus a one-texel conservative
    border (row 0 = v = 1). corner_uvs: (F,3,2)."""
    r = resolution
    pts = np.empty_like(corner_uvs)
    pts[..., 0] = corner_uvs[..., 0] * r - 0.5
    pts[..., 1] = (1.0 - corner_uvs[..., 1]) * r - 0.5
    pts = np.rint(pts * (1 << _SHIFT)).astype(np.int32)
    mask = np.zeros((r, r), np.uint8)
    cv2.fillPoly(mask, list(pts), 1, lineType=cv2.LINE_8, shift=_SHIFT)
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    return mask.astype(bool)


def dilate_texture(image: np.ndarray, valid: np.ndarray, texels: int) -> np.ndarray:
    """Extend `image` (H,W,C) from the `valid` texels outward by `texels` rings, each new texel the
    mean of its valid 3x3 neighbours. Texels already valid are unchanged."""
    img = image.astype(np.float32).copy()
    ok = valid.astype(np.float32)
    for _ in range(texels):
        if ok.all():
            break
        s = cv2.boxFilter(img * ok[..., None], -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        c = cv2.boxFilter(ok, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        if s.ndim == 2:
            s = s[..., None]
        grow = (c > 0) & (ok == 0)
        img[grow] = s[grow] / c[grow][:, None]
        ok = np.where(grow, 1.0, ok).astype(np.float32)
    return img
