r"""The fitting loss of one batch, forward and analytic backward fused per record (numba).

The same equations as the reference path — `render` (textures → shading normal → eqs. 2–5 →
irradiance) followed by `weighted_l1` — written out for one record at a time: gather the maps'
texels (bilinear at a mip level, trilinear between two), apply the normal map, evaluate the BRDF,
the weighted L1 residual, then the derivative of the loss with respect to every texel the record
read (scattered into gradient buffers laid out like the mip pyramids), the roughness blend α and
the parallel diffuse scale s. No intermediate (N, ...) tensor is written: a record costs its
~100 bytes of G-buffer plus a few hundred flops.

Tests (tests/test_fast_backend.py) compare values and gradients with the autograd reference in
float64 on random G-buffers. Arithmetic is float64 per record whatever the storage type.

Maps are passed as flattened pyramids: `data[off[k] + c*h[k]*w[k] + y*w[k] + x]` for level k,
channel c; their level-0 resolution `R = max(h[0], w[0])` sets the mip level
`l = max(0, log2_footprint + log2 R)` (method.md, as `polarface.textures.sampling.mip_level`).
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import numba
import numpy as np
from numba import njit, prange

_EPS = 1e-6  # as polarface.shading.specular._EPS
_AS_NORM = 28.0 / (23.0 * math.pi)  # as polarface.shading.diffuse.AS_DIFFUSE_NORM


@njit(cache=True, inline="always")
def _bilinear_taps(u, v, h, w, base, idx, wts, pl, m, j0, scale):
    """The four taps of a bilinear lookup at (u, v) of an (h, w) level (grid_sample, align_corners=False,
    border padding), their weights times `scale`, written at idx/wts[m, j0:j0+4]."""
    x = u * w - 0.5
    y = (1.0 - v) * h - 0.5
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = math.floor(x)
    y0 = math.floor(y)
    fx = x - x0
    fy = y - y0
    ix0 = int(x0)
    iy0 = int(y0)
    ix1 = min(ix0 + 1, w - 1)
    iy1 = min(iy0 + 1, h - 1)
    for j in range(4):
        pl[m, j0 + j] = h * w
    idx[m, j0] = base + iy0 * w + ix0
    wts[m, j0] = (1.0 - fx) * (1.0 - fy) * scale
    idx[m, j0 + 1] = base + iy0 * w + ix1
    wts[m, j0 + 1] = fx * (1.0 - fy) * scale
    idx[m, j0 + 2] = base + iy1 * w + ix0
    wts[m, j0 + 2] = (1.0 - fx) * fy * scale
    idx[m, j0 + 3] = base + iy1 * w + ix1
    wts[m, j0 + 3] = fx * fy * scale


@njit(cache=True, inline="always")
def _taps(u, v, l2f, off, hh, ww, trilinear, idx, wts, pl, m):
    """8 taps (two mip levels, trilinear) or 4 (bilinear at level 0) of map m into idx/wts[m]. Channel c
    of a tap is data[idx + c * plane], plane the size of the tap's level (in pl). Unused second-level
    taps get weight 0 (so the loops over taps have a fixed length)."""
    if not trilinear:
        _bilinear_taps(u, v, hh[0], ww[0], off[0], idx, wts, pl, m, 0, 1.0)
        return
    nlev = off.shape[0]
    lev = max(0.0, l2f + math.log2(max(hh[0], ww[0])))
    lev = min(lev, nlev - 1.0)
    k0 = math.floor(lev)
    f = lev - k0
    k1 = min(k0 + 1, nlev - 1)
    _bilinear_taps(u, v, hh[k0], ww[k0], off[k0], idx, wts, pl, m, 0, 1.0 - f)
    _bilinear_taps(u, v, hh[k1], ww[k1], off[k1], idx, wts, pl, m, 4, f if k1 > k0 else 0.0)


@njit(cache=True, inline="always")
def _as(c):
    """a(c) = 1 - (1 - c/2)^5 and a'(c)."""
    t = 1.0 - 0.5 * c
    t2 = t * t
    t4 = t2 * t2
    return 1.0 - t4 * t, 2.5 * t4


@njit(cache=True, inline="always")
def _pow(x, p, p_int):
    """x^p for x > 0: by squaring when p is a (small) integer (p_int >= 0), else exp(p log x)."""
    if p_int < 0:
        return math.exp(p * math.log(x))
    r = 1.0
    b = x
    k = p_int
    while k > 0:
        if k & 1:
            r *= b
        b *= b
        k >>= 1
    return r


@njit(cache=True)
def _normal_vjp(g_phd, g_pha, g_phs, g_irr, phd_i, phd_o, pha_i, pha_o, phs_i, phs_o, phs_h, e, dcpos,
                ix, iy, iz, ox, oy, oz, hx, hy, hz, sx, sy, sz, ilq, tx, ty, tz, bx, by, bz, nx, ny, nz,
                mh0, mh1, mh2, ilm):
    """The derivative with respect to the looked-up normal-map value m (3) of a function of the record's
    shading whose derivatives in phd, pha, phs and the irradiance are g_*: the chain rule through the
    cosines, s = q/|q|, q = mh0 t + mh1 b + mh2 n and mh = m/|m|."""
    g_ci = g_phd * phd_i + g_pha * pha_i + g_phs * phs_i + g_irr * e * dcpos
    g_co = g_phd * phd_o + g_pha * pha_o + g_phs * phs_o
    g_nh = g_phs * phs_h
    gsx = g_ci * ix + g_co * ox + g_nh * hx
    gsy = g_ci * iy + g_co * oy + g_nh * hy
    gsz = g_ci * iz + g_co * oz + g_nh * hz
    d = sx * gsx + sy * gsy + sz * gsz
    gqx, gqy, gqz = (gsx - sx * d) * ilq, (gsy - sy * d) * ilq, (gsz - sz * d) * ilq
    gm0 = gqx * tx + gqy * ty + gqz * tz
    gm1 = gqx * bx + gqy * by + gqz * bz
    gm2 = gqx * nx + gqy * ny + gqz * nz
    d = mh0 * gm0 + mh1 * gm1 + mh2 * gm2
    return (gm0 - mh0 * d) * ilm, (gm1 - mh1 * d) * ilm, (gm2 - mh2 * d) * ilm


def lobe_constants(p1: float, p2: float, normalized: bool) -> tuple[float, float, int, int]:
    """c1, c2 (the lobes' normalization) and p1, p2 as integers for `_pow` (-1: not a small integer)."""
    c1 = (p1 + 2.0) / (2.0 * math.pi) if normalized else 1.0
    c2 = (p2 + 2.0) / (2.0 * math.pi) if normalized else 1.0
    p1i = int(p1) if p1 == math.floor(p1) and 0.0 < p1 <= 1024.0 else -1
    p2i = int(p2) if p2 == math.floor(p2) and 0.0 < p2 <= 1024.0 else -1
    return c1, c2, p1i, p2i


# The columns of a record's full Jacobian (`gn_sums`): the looked-up k_d (3), k_s, m (3), k_a (3), then
# the globals α, the parallel diffuse scale (3) and the diffuse Lambert blend β.
JACOBIAN_COLUMNS = {"diffuse_albedo": 0, "specular_gain": 3, "normal": 4, "ambient": 7,
                    "roughness_blend": 10, "diffuse_scale_parallel": 11, "diffuse_lambert_blend": 14}
_K = 15

# --- Parallel passes over the records (numba `prange`), race-free without atomics.
#
# The records are grouped in BANDS horizontal bands of the texture (by s = 1 − v of their uv; every
# lookup's row coordinate is `_bilinear_taps`' y = s h − 0.5 at a level of h rows). A record reads and
# scatters onto rows floor(y) and floor(y) + 1 of each level it touches. At a level where a band spans
# h / BANDS ≥ _BAND_ROWS = 3 rows, band b's rows end at floor((b+1) h/B − 0.5) + 1 and band b + 2's begin
# at floor((b+2) h/B − 0.5) ≥ floor((b+1) h/B − 0.5) + 3: at least one row apart, so even a record put in
# the neighbouring band by the rounding of v at an edge cannot bring two bands of one parity onto one row
# (clamping at the borders keeps the order). So the even bands run at once, then the odd ones, each
# band's records in their own order, writing those levels in place (no atomics). The coarser levels (a
# pyramid's last ones; a level's channels and texels are one contiguous range of the flat buffer, so
# these are its tail) go to a private float64 copy per band, added in band order at the end, as are the
# bands' partial sums (loss, the globals' gradient, H_gg, g_g). Every sum has a fixed order for a given
# BANDS whatever the thread count or the scheduling: the same result on 1 or 16 threads and from run to
# run; one band (`PARALLEL` False, or one numba thread) is the serial order, record after record, in
# place (tests/test_fused_parallel.py).

BANDS = 16  # bands of texture rows (even: half of them run at once)
_BAND_ROWS = 3  # the rows a band must span at a level for that level to be written in place
PARALLEL: bool | None = None  # None: bands where numba has more than one thread; False: serial; True: bands


def bands_used() -> int:
    """BANDS where the passes run in parallel (`PARALLEL`, numba's thread count), else 1 (the serial order)."""
    on = numba.get_num_threads() > 1 if PARALLEL is None else PARALLEL
    return BANDS if on else 1


@njit(cache=True)
def record_bands(uv, nb):
    """The records in band order (each band's in their own order) and the bands' starts (nb + 1)."""
    n = uv.shape[0]
    band = np.empty(n, np.int64)
    starts = np.zeros(nb + 1, np.int64)
    for r in range(n):
        s = (1.0 - uv[r, 1]) * nb
        if not s > 0.0:  # NaN too
            b = 0
        elif s >= nb:
            b = nb - 1
        else:
            b = int(s)
        band[r] = b
        starts[b + 1] += 1
    for b in range(nb):
        starts[b + 1] += starts[b]
    order = np.empty(n, np.int64)
    fill = starts[:nb].copy()
    for r in range(n):
        order[fill[band[r]]] = r
        fill[band[r]] += 1
    return order, starts


@njit(cache=True)
def _bands_of(starts, parity):
    """The bands of one parity that hold records (a chunk of a level's records may fill only some)."""
    nb = starts.shape[0] - 1
    n = 0
    for b in range(parity, nb, 2):
        n += starts[b + 1] > starts[b]
    out = np.empty(n, np.int64)
    n = 0
    for b in range(parity, nb, 2):
        if starts[b + 1] > starts[b]:
            out[n] = b
            n += 1
    return out


def coarse_start(off: np.ndarray, hh: np.ndarray, nb: int, size: int, per_texel: int = 1) -> int:
    """Where the levels too coarse to be written in place by `nb` bands begin in a flat pyramid buffer of
    `size` elements (level k at off[k] · per_texel, hh[k] rows): `size` where every level is fine."""
    if nb == 1:
        return size
    for k in range(len(off)):
        if hh[k] < _BAND_ROWS * nb:
            return int(off[k]) * per_texel
    return size


@njit(cache=True, inline="always")
def _add(g, pg, cs, i, x):
    """g[i] += x, or onto the band's private copy pg of g's coarse levels (those from cs on)."""
    if i < cs:
        g[i] += x
    else:
        pg[i - cs] += x


@njit(cache=True, parallel=True)
def _reduce_private(g, priv, cs):
    """g[cs:] += Σ_b priv[b] (bands in order)."""
    for i in prange(priv.shape[1]):
        t = 0.0
        for b in range(priv.shape[0]):
            t += priv[b, i]
        g[cs + i] += t


def _private(g: np.ndarray, cs: int, nb: int) -> np.ndarray:
    """Per-band float64 copies of g's coarse levels (from cs on), zero."""
    return np.zeros((nb, max(g.shape[0] - cs, 0) if nb > 1 else 0), np.float64)


@njit(cache=True, parallel=True)
def _records_pass(
    mode, kd, kd_off, kd_h, kd_w, ks, ks_off, ks_h, ks_w, nm, nm_off, nm_h, nm_w, ka, ka_off, ka_h, ka_w,
    uv, geo_n, tangent, sign, w_i, w_o, dist, l2f, scale, parallel, target, weight,
    light, s_par, alpha, p1, p2, c1, c2, p1i, p2i, f0, use_fresnel, beta, trilinear, norm_count,
    g_kd, g_ks, g_nm, g_ka, g_glob, need_kd, need_ks, need_nm, need_ka, cols, E, J,
    order, starts, p_kd, c_kd, p_ks, c_ks, p_nm, c_nm, p_ka, c_ka,
):
    """One pass over the records, forward (textures → shading normal → eqs. 2–5 → irradiance → the
    weighted residual) written once for both uses: mode 0, the L1 loss's analytic backward
    (`fused_l1_loss`); mode 1, each record's residual into E (N,3) and its Jacobian in the columns
    `cols` (indices into `JACOBIAN_COLUMNS`' order) into J (N,3,len(cols)) (`gn_sums`). The records in
    the bands `order`, `starts` (`record_bands`; the even bands at once, then the odd ones), the coarse
    levels of each map (from c_* on) into the bands' p_* (nb, ·), added in band order by the caller.
    Returns Σ|res| / norm_count (float64)."""
    nb = starts.shape[0] - 1
    nt = 8 if trilinear else 4
    inv_n = 1.0 / norm_count
    nc = cols.shape[0]
    loss_b = np.zeros(nb, np.float64)
    glob_b = np.zeros((nb, 4), np.float64)
    for parity in range(2):
        todo = _bands_of(starts, parity)
        for bi in prange(todo.shape[0]):
            b = todo[bi]
            idx = np.empty((4, 8), np.int64)
            wts = np.empty((4, 8), np.float64)
            pl = np.empty((4, 8), np.int64)
            jf = np.zeros(_K, np.float64)
            glob = g_glob if nb == 1 else glob_b[b]  # one band: in place, the serial order
            b_kd, b_ks, b_nm, b_ka = p_kd[b], p_ks[b], p_nm[b], p_ka[b]
            lb = 0.0
            for rq in range(starts[b], starts[b + 1]):
                r = order[rq]
                u = uv[r, 0]
                v = uv[r, 1]
                lf = l2f[r]
                _taps(u, v, lf, kd_off, kd_h, kd_w, trilinear, idx, wts, pl, 0)
                _taps(u, v, lf, ks_off, ks_h, ks_w, trilinear, idx, wts, pl, 1)
                _taps(u, v, lf, nm_off, nm_h, nm_w, trilinear, idx, wts, pl, 2)
                _taps(u, v, lf, ka_off, ka_h, ka_w, trilinear, idx, wts, pl, 3)
                # --- gather
                kd0 = kd1 = kd2 = 0.0
                for j in range(nt):
                    i = idx[0, j]
                    p = pl[0, j]
                    kd0 += wts[0, j] * kd[i]
                    kd1 += wts[0, j] * kd[i + p]
                    kd2 += wts[0, j] * kd[i + 2 * p]
                ksv = 0.0
                for j in range(nt):
                    ksv += wts[1, j] * ks[idx[1, j]]
                m0 = m1 = m2 = 0.0
                for j in range(nt):
                    i = idx[2, j]
                    p = pl[2, j]
                    m0 += wts[2, j] * nm[i]
                    m1 += wts[2, j] * nm[i + p]
                    m2 += wts[2, j] * nm[i + 2 * p]
                ka0 = ka1 = ka2 = 0.0
                for j in range(nt):
                    i = idx[3, j]
                    p = pl[3, j]
                    ka0 += wts[3, j] * ka[i]
                    ka1 += wts[3, j] * ka[i + p]
                    ka2 += wts[3, j] * ka[i + 2 * p]
                # --- tangent frame (apply_normal_map): n = unit(geo), t = unit(t - (t.n) n), b = s n x t
                gx, gy, gz = geo_n[r, 0], geo_n[r, 1], geo_n[r, 2]
                il = 1.0 / math.sqrt(max(gx * gx + gy * gy + gz * gz, 1e-30))
                nx, ny, nz = gx * il, gy * il, gz * il
                tx, ty, tz = tangent[r, 0], tangent[r, 1], tangent[r, 2]
                d = tx * nx + ty * ny + tz * nz
                tx, ty, tz = tx - d * nx, ty - d * ny, tz - d * nz
                il = 1.0 / math.sqrt(max(tx * tx + ty * ty + tz * tz, 1e-30))
                tx, ty, tz = tx * il, ty * il, tz * il
                sg = sign[r]
                bx, by, bz = sg * (ny * tz - nz * ty), sg * (nz * tx - nx * tz), sg * (nx * ty - ny * tx)
                ilm = 1.0 / math.sqrt(max(m0 * m0 + m1 * m1 + m2 * m2, 1e-30))
                mh0, mh1, mh2 = m0 * ilm, m1 * ilm, m2 * ilm
                qx = mh0 * tx + mh1 * bx + mh2 * nx
                qy = mh0 * ty + mh1 * by + mh2 * ny
                qz = mh0 * tz + mh1 * bz + mh2 * nz
                ilq = 1.0 / math.sqrt(max(qx * qx + qy * qy + qz * qz, 1e-30))
                sx, sy, sz = qx * ilq, qy * ilq, qz * ilq
                # --- cosines
                ix, iy, iz = w_i[r, 0], w_i[r, 1], w_i[r, 2]
                ox, oy, oz = w_o[r, 0], w_o[r, 1], w_o[r, 2]
                hx, hy, hz = ix + ox, iy + oy, iz + oz
                il = 1.0 / math.sqrt(max(hx * hx + hy * hy + hz * hz, 1e-30))
                hx, hy, hz = hx * il, hy * il, hz * il
                ci = sx * ix + sy * iy + sz * iz
                co = sx * ox + sy * oy + sz * oz
                nh = sx * hx + sy * hy + sz * hz
                oh = ox * hx + oy * hy + oz * hz
                valid = ci > 0.0 and co > 0.0
                cci = min(ci, 1.0)
                cco = min(co, 1.0)
                dci = 1.0 if ci <= 1.0 else 0.0  # d clamp(ci, 0, 1) / d ci where valid
                dco = 1.0 if co <= 1.0 else 0.0
                par = parallel[r]
                # diffuse and ambient factors (eqs. 4, 5) and their derivatives in ci, co
                phd = 0.0
                phd_i = 0.0
                phd_o = 0.0
                phd_b = 0.0
                pha = 0.0
                pha_i = 0.0
                pha_o = 0.0
                if valid:
                    if use_fresnel:
                        ai, dai = _as(cci)
                        ao, dao = _as(cco)
                        k = _AS_NORM * (1.0 - f0)
                        # f_d = (1 − β) eq. (4) + β k_d/π (`Material.diffuse_lambert_blend`); phd_b = d phd / dβ
                        phd_b = 1.0 / math.pi - k * ai * ao
                        phd = (1.0 - beta) * k * ai * ao + beta / math.pi
                        phd_i = (1.0 - beta) * k * dai * ao * dci
                        phd_o = (1.0 - beta) * k * ai * dao * dco
                        pha = 1.0 - (1.0 - f0) * ai * ao
                        pha_i = -(1.0 - f0) * dai * ao * dci
                        pha_o = -(1.0 - f0) * ai * dao * dco
                    else:
                        phd = 1.0 / math.pi
                        pha = 1.0
                # specular factor (eqs. 2, 3): D G F / (4 ci co)
                phs = 0.0
                phs_i = 0.0
                phs_o = 0.0
                phs_h = 0.0
                phs_a = 0.0
                if valid and par:
                    x = max(nh, 0.0)
                    dx = 1.0 if nh >= 0.0 else 0.0
                    if x > 0.0:
                        x1 = _pow(x, p1, p1i)
                        x2 = _pow(x, p2, p2i)
                        l1 = c1 * x1
                        l2 = c2 * x2
                        dl1 = c1 * p1 * x1 / x * dx
                        dl2 = c2 * p2 * x2 / x * dx
                    else:
                        l1 = c1 * (1.0 if p1 == 0.0 else 0.0)
                        l2 = c2 * (1.0 if p2 == 0.0 else 0.0)
                        dl1 = 0.0
                        dl2 = 0.0
                    dd = alpha * l1 + (1.0 - alpha) * l2
                    dd_h = alpha * dl1 + (1.0 - alpha) * dl2
                    ohc = max(oh, _EPS)
                    g_o = 2.0 * x * cco / ohc
                    g_i = 2.0 * x * cci / ohc
                    # G = min(g_o, g_i, 1); derivative of the branch taken
                    if g_o <= g_i and g_o < 1.0:
                        gg = g_o
                        gg_h = 2.0 * dx * cco / ohc
                        gg_i = 0.0
                        gg_o = 2.0 * x * dco / ohc
                    elif g_i < g_o and g_i < 1.0:
                        gg = g_i
                        gg_h = 2.0 * dx * cci / ohc
                        gg_i = 2.0 * x * dci / ohc
                        gg_o = 0.0
                    else:
                        gg = 1.0
                        gg_h = 0.0
                        gg_i = 0.0
                        gg_o = 0.0
                    if use_fresnel:
                        t1 = 1.0 - cci
                        t2 = t1 * t1
                        t4 = t2 * t2
                        ff = f0 + (1.0 - f0) * t4 * t1
                        ff_i = -5.0 * (1.0 - f0) * t4 * dci
                    else:
                        ff = f0
                        ff_i = 0.0
                    den_i = max(cci, _EPS)
                    den_o = max(cco, _EPS)
                    dden_i = dci if cci > _EPS else 0.0
                    dden_o = dco if cco > _EPS else 0.0
                    inv = 1.0 / (4.0 * den_i * den_o)
                    phs = dd * gg * ff * inv
                    phs_h = (dd_h * gg + dd * gg_h) * ff * inv
                    phs_i = dd * (gg_i * ff + gg * ff_i) * inv - phs * dden_i / den_i
                    phs_o = dd * gg_o * ff * inv - phs * dden_o / den_o
                    phs_a = (l1 - l2) * gg * ff * inv
                # --- value = light * irradiance * f
                cpos = max(ci, 0.0)
                dcpos = 1.0 if ci >= 0.0 else 0.0
                e = scale[r] / (dist[r] * dist[r])
                irr = e * cpos
                ds0 = s_par[0] if par else 1.0
                ds1 = s_par[1] if par else 1.0
                ds2 = s_par[2] if par else 1.0
                spec = ksv * phs
                f_0 = kd0 * phd * ds0 + ka0 * pha + spec
                f_1 = kd1 * phd * ds1 + ka1 * pha + spec
                f_2 = kd2 * phd * ds2 + ka2 * pha + spec
                wr = weight[r]
                res0 = wr * (light[0] * irr * f_0 - target[r, 0])
                res1 = wr * (light[1] * irr * f_1 - target[r, 1])
                res2 = wr * (light[2] * irr * f_2 - target[r, 2])
                lb += abs(res0) + abs(res1) + abs(res2)
                if mode == 1:
                    for c in range(3):
                        fc = f_0 if c == 0 else (f_1 if c == 1 else f_2)
                        kdc = kd0 if c == 0 else (kd1 if c == 1 else kd2)
                        kac = ka0 if c == 0 else (ka1 if c == 1 else ka2)
                        dsc = ds0 if c == 0 else (ds1 if c == 1 else ds2)
                        E[r, c] = res0 if c == 0 else (res1 if c == 1 else res2)
                        a = wr * light[c] * irr  # d res_c / d f_c
                        for k in range(_K):
                            jf[k] = 0.0
                        jf[c] = a * dsc * phd
                        jf[3] = a * phs
                        jf[7 + c] = a * pha
                        if par:
                            jf[10] = a * ksv * phs_a
                            jf[11 + c] = a * kdc * phd
                        jf[14] = a * dsc * kdc * phd_b
                        jf[4], jf[5], jf[6] = _normal_vjp(
                            a * dsc * kdc, a * kac, a * ksv, wr * light[c] * fc, phd_i, phd_o, pha_i, pha_o, phs_i, phs_o,
                            phs_h, e, dcpos, ix, iy, iz, ox, oy, oz, hx, hy, hz, sx, sy, sz, ilq, tx, ty, tz, bx, by, bz,
                            nx, ny, nz, mh0, mh1, mh2, ilm)
                        for q in range(nc):
                            J[r, c, q] = jf[cols[q]]
                    continue
                # --- backward: dL/dvalue_c = W sign(res_c) / norm_count
                gv0 = wr * ((res0 > 0.0) - (res0 < 0.0)) * inv_n
                gv1 = wr * ((res1 > 0.0) - (res1 < 0.0)) * inv_n
                gv2 = wr * ((res2 > 0.0) - (res2 < 0.0)) * inv_n
                gf0 = gv0 * light[0] * irr
                gf1 = gv1 * light[1] * irr
                gf2 = gv2 * light[2] * irr
                g_irr = gv0 * light[0] * f_0 + gv1 * light[1] * f_1 + gv2 * light[2] * f_2
                gfs = gf0 + gf1 + gf2
                if par:
                    glob[1] += gf0 * kd0 * phd
                    glob[2] += gf1 * kd1 * phd
                    glob[3] += gf2 * kd2 * phd
                    glob[0] += gfs * ksv * phs_a
                if need_kd:
                    a0 = gf0 * ds0 * phd
                    a1 = gf1 * ds1 * phd
                    a2 = gf2 * ds2 * phd
                    for j in range(nt):
                        i = idx[0, j]
                        p = pl[0, j]
                        wj = wts[0, j]
                        _add(g_kd, b_kd, c_kd, i, wj * a0)
                        _add(g_kd, b_kd, c_kd, i + p, wj * a1)
                        _add(g_kd, b_kd, c_kd, i + 2 * p, wj * a2)
                if need_ks:
                    a0 = gfs * phs
                    for j in range(nt):
                        _add(g_ks, b_ks, c_ks, idx[1, j], wts[1, j] * a0)
                if need_ka:
                    a0 = gf0 * pha
                    a1 = gf1 * pha
                    a2 = gf2 * pha
                    for j in range(nt):
                        i = idx[3, j]
                        p = pl[3, j]
                        wj = wts[3, j]
                        _add(g_ka, b_ka, c_ka, i, wj * a0)
                        _add(g_ka, b_ka, c_ka, i + p, wj * a1)
                        _add(g_ka, b_ka, c_ka, i + 2 * p, wj * a2)
                if need_nm:
                    a0, a1, a2 = _normal_vjp(
                        gf0 * ds0 * kd0 + gf1 * ds1 * kd1 + gf2 * ds2 * kd2, gf0 * ka0 + gf1 * ka1 + gf2 * ka2, gfs * ksv,
                        g_irr, phd_i, phd_o, pha_i, pha_o, phs_i, phs_o, phs_h, e, dcpos, ix, iy, iz, ox, oy, oz, hx, hy,
                        hz, sx, sy, sz, ilq, tx, ty, tz, bx, by, bz, nx, ny, nz, mh0, mh1, mh2, ilm)
                    for j in range(nt):
                        i = idx[2, j]
                        p = pl[2, j]
                        wj = wts[2, j]
                        _add(g_nm, b_nm, c_nm, i, wj * a0)
                        _add(g_nm, b_nm, c_nm, i + p, wj * a1)
                        _add(g_nm, b_nm, c_nm, i + 2 * p, wj * a2)
            loss_b[b] = lb
    loss = 0.0
    for b in range(nb):
        loss += loss_b[b]
        for k in range(4):
            g_glob[k] += glob_b[b, k] if nb > 1 else 0.0
    return loss * inv_n


@contextmanager
def _a_band_at_a_time():
    """numba's parallel chunk size 1 inside the block (each band to a free thread: their sizes differ),
    the caller's restored after."""
    chunk = numba.set_parallel_chunksize(1)
    try:
        yield
    finally:
        numba.set_parallel_chunksize(chunk)


def _pass(mode, maps_and_records: tuple, consts: tuple, grads: tuple, g_glob, needs: tuple, cols, E, J,
          bands: tuple) -> float:
    """`_records_pass` over `bands` (`record_bands`' order and starts): each trainable map's private coarse
    levels, and their sum in band order afterwards."""
    order, starts = bands
    nb = starts.shape[0] - 1
    priv = []
    for m, (g, need) in enumerate(zip(grads, needs)):
        cs = coarse_start(maps_and_records[4 * m + 1], maps_and_records[4 * m + 2], nb, g.shape[0]) if need else g.shape[0]
        priv += [_private(g, cs, nb), cs]
    with _a_band_at_a_time():
        loss = _records_pass(mode, *maps_and_records, *consts, *grads, g_glob, *needs, cols, E, J, order, starts,
                             *priv)
    for m, g in enumerate(grads):
        if priv[2 * m].shape[1]:
            _reduce_private(g, priv[2 * m], priv[2 * m + 1])
    return loss


def fused_l1_loss(kd, kd_off, kd_h, kd_w, ks, ks_off, ks_h, ks_w, nm, nm_off, nm_h, nm_w, ka, ka_off, ka_h, ka_w,
                  uv, geo_n, tangent, sign, w_i, w_o, dist, l2f, scale, parallel, target, weight, light, s_par,
                  alpha, p1, p2, normalized, f0, use_fresnel, trilinear, norm_count,
                  g_kd, g_ks, g_nm, g_ka, g_glob, need_kd, need_ks, need_nm, need_ka):
    """Sum over records and channels of |W (value − target)| / norm_count (the reference's mean when
    norm_count = 3 N); gradients are added into g_kd, g_ks, g_nm, g_ka (pyramid layouts) and
    g_glob = [dL/dα, dL/ds_r, dL/ds_g, dL/ds_b]. Returns the loss (float64). In parallel over bands of
    texture rows where numba has threads (`bands_used`)."""
    maps_and_records = (kd, kd_off, kd_h, kd_w, ks, ks_off, ks_h, ks_w, nm, nm_off, nm_h, nm_w, ka, ka_off, ka_h,
                        ka_w, uv, geo_n, tangent, sign, w_i, w_o, dist, l2f, scale, parallel, target, weight)
    consts = (light, s_par, alpha, p1, p2, *lobe_constants(p1, p2, normalized), f0, use_fresnel, 0.0, trilinear,
              norm_count)
    return _pass(0, maps_and_records, consts, (g_kd, g_ks, g_nm, g_ka), g_glob, (need_kd, need_ks, need_nm, need_ka),
                 np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 0)), record_bands(uv, bands_used()))


def gn_sums(maps_and_records: tuple, light, s_par, alpha, p1, p2, normalized, f0, use_fresnel, beta, trilinear,
            cols: np.ndarray, n_maps: int, floor: float, floor_frac: float, acc: np.ndarray, n_channels: int,
            acc_off: np.ndarray, acc_res: np.ndarray, h_gg: np.ndarray, g_g: np.ndarray) -> tuple[float, float]:
    """The IRLS Gauss-Newton sums of a chunk of records (`gauss_newton.normal_equations`, steps 1-3).
    `maps_and_records`: the 16 map-layout and 12 record arrays of `fused_l1_loss`, in its order; β the
    diffuse Lambert blend (`Material.diffuse_lambert_blend`, which `fused_l1_loss` has not). Per record
    the weighted residual e (3) and its Jacobian J in the columns `cols` (the first `n_maps` the trainable
    maps' P looked-up values, the rest the G globals; `JACOBIAN_COLUMNS`), ω = 1/max(|e|, δ) (δ = `floor`,
    or `floor_frac` × the chunk's mean |e| when `floor` < 0), then [packed upper triangle of Jᵀ ω J over
    the map columns, Jᵀ ω e, Jᵀ ω J_g row-major] added onto the record's lookup taps in `acc`, a
    texel-major pyramid (channel c of texel t of level k at (acc_off[k] + t) · n_channels + c; level k
    is acc_res[k]²; trilinear between levels or bilinear at level 0, as the maps' lookups), and J_gᵀ ω J_g,
    J_gᵀ ω e into h_gg, g_g (float64). Returns (Σ|e|, the δ used). In parallel over bands of texture rows
    where numba has threads (`bands_used`)."""
    n = maps_and_records[16].shape[0]
    E = np.empty((n, 3), np.float64)
    J = np.empty((n, 3, len(cols)), np.float64)
    zero = np.zeros(1, np.float64)
    consts = (light, s_par, alpha, p1, p2, *lobe_constants(p1, p2, normalized), f0, use_fresnel, beta, trilinear, 1.0)
    uv, l2f = maps_and_records[16], maps_and_records[23]
    nb = bands_used()
    order, starts = record_bands(uv, nb)  # one sort for both passes over the chunk
    total = _pass(1, maps_and_records, consts, (zero,) * 4, zero, (False,) * 4, cols, E, J, (order, starts))
    delta = floor if floor >= 0.0 else floor_frac * total / max(3 * n, 1)
    delta = max(delta, 1e-12)
    end = (int(acc_off[-1]) + int(acc_res[-1]) ** 2) * n_channels  # the levels this chunk writes
    cs = coarse_start(acc_off, acc_res, nb, end, n_channels)
    priv = _private(acc[:end], cs, nb)
    with _a_band_at_a_time():
        _gn_accumulate(E, J, n_maps, delta, uv, l2f, trilinear, acc, n_channels, acc_off, acc_res, h_gg, g_g, order,
                       starts, priv, cs)
    if priv.shape[1]:
        _reduce_private(acc, priv, cs)
    return total, delta


@njit(cache=True, error_model="numpy", parallel=True)
def _gn_accumulate(E, J, P, delta, uv, l2f, trilinear, acc, C, acc_off, acc_res, h_gg, g_g, order, starts, priv, cs):
    """`gn_sums`' second half: the per-record sums and their scatter onto the taps, over the bands of
    `record_bands` as `_records_pass` (the levels from cs on into the bands' priv, added by the caller;
    h_gg, g_g per band, added here in band order)."""
    nb = starts.shape[0] - 1
    G = J.shape[2] - P
    nt = 8 if trilinear else 4
    hb = np.zeros((nb, G, G), np.float64)
    gb = np.zeros((nb, G), np.float64)
    for parity in range(2):
        todo = _bands_of(starts, parity)
        for bi in prange(todo.shape[0]):
            b = todo[bi]
            idx = np.empty((1, 8), np.int64)
            wts = np.empty((1, 8), np.float64)
            pl = np.empty((1, 8), np.int64)
            vals = np.empty(C, np.float64)
            hg = h_gg if nb == 1 else hb[b]  # one band: in place, the serial order
            gg = g_g if nb == 1 else gb[b]
            pb = priv[b]
            for rq in range(starts[b], starts[b + 1]):
                r = order[rq]
                for q in range(C):
                    vals[q] = 0.0
                for c in range(3):
                    ec = E[r, c]
                    om = 1.0 / max(abs(ec), delta)
                    o = 0
                    for p in range(P):
                        wp = om * J[r, c, p]
                        for q in range(p, P):
                            vals[o] += wp * J[r, c, q]
                            o += 1
                    for p in range(P):
                        vals[o + p] += om * J[r, c, p] * ec
                    o += P
                    for p in range(P):
                        wp = om * J[r, c, p]
                        for g in range(G):
                            vals[o + p * G + g] += wp * J[r, c, P + g]
                    for g in range(G):
                        wg = om * J[r, c, P + g]
                        for h in range(G):
                            hg[g, h] += wg * J[r, c, P + h]
                        gg[g] += wg * ec
                _taps(uv[r, 0], uv[r, 1], l2f[r], acc_off, acc_res, acc_res, trilinear, idx, wts, pl, 0)
                for j in range(nt):
                    wj = wts[0, j]
                    if wj == 0.0:
                        continue
                    base = idx[0, j] * C
                    for q in range(C):
                        _add(acc, pb, cs, base + q, wj * vals[q])
    for b in range(nb if nb > 1 else 0):
        for g in range(G):
            for k in range(G):
                h_gg[g, k] += hb[b, g, k]
            g_g[g] += gb[b, g]
