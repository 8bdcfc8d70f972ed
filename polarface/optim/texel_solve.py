"""The per-texel systems of a Gauss-Newton step (`gauss_newton.solve_step`, step 4 of its module docstring)
solved one texel at a time in numba (`--solver gn --backend fast`): the same damping, the same fixed rows
(`--normal-min-views`), the same Cholesky fallback and the same Schur-complement sums as the batched
PyTorch code, which stays the reference (tests/test_gn_fused.py holds the two to 1e-9 in float64).
Batched LAPACK calls on 9×9 matrices spend most of their time outside the arithmetic; a loop does not."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _cholesky(A, n):
    """In place lower Cholesky factor of the leading n×n of A; False where A is not positive definite."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not s > 0.0:
            return False
        ljj = math.sqrt(s)
        A[j, j] = ljj
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= A[i, k] * A[j, k]
            A[i, j] = t / ljj
    return True


@njit(cache=True)
def solve_texels(cols, P, G, lam, free, use_free, hg, hc, s_mat, s_rhs):
    """cols (M, channels): each texel's packed H (upper triangle, row-major), g (P) and C (P×G, row-major),
    as `Layout` lays them out. Writes hg = H̃⁻¹ g (M, P) and hc = H̃⁻¹ C (M, P, G), H̃ = H + λ diag H + μ
    (μ = 1e-6 × the mean diagonal, of the free entries where `use_free`) with the rows and columns of
    parameters not `free` (M, P) replaced by the identity and their g, C by 0; adds −Cᵀ hc to s_mat and
    Cᵀ hg to s_rhs. Returns the number of texels whose H̃ needed the extra damping."""
    M = cols.shape[0]
    A = np.empty((P, P), np.float64)
    H0 = np.empty((P, P), np.float64)
    R = np.empty((P, 1 + G), np.float64)
    d = np.empty(P, np.float64)
    extra = 0
    for m in range(M):
        o = 0
        for i in range(P):
            for j in range(i, P):
                H0[i, j] = cols[m, o]
                H0[j, i] = cols[m, o]
                o += 1
        for i in range(P):
            d[i] = H0[i, i]
        dsum = 0.0
        nfree = 0
        for i in range(P):
            if not use_free or free[m, i]:
                dsum += d[i]
                nfree += 1
        mu = 1e-6 * dsum / nfree + 1e-12
        for i in range(P):
            H0[i, i] += lam * d[i] + mu
        for i in range(P):
            R[i, 0] = cols[m, o + i]
            for g in range(G):
                R[i, 1 + g] = cols[m, o + P + i * G + g]
        if use_free:
            for i in range(P):
                if not free[m, i]:
                    for j in range(P):
                        H0[i, j] = 0.0
                        H0[j, i] = 0.0
                    H0[i, i] = 1.0
                    for q in range(1 + G):
                        R[i, q] = 0.0
        for i in range(P):
            for j in range(P):
                A[i, j] = H0[i, j]
        if not _cholesky(A, P):
            extra += 1
            dm = 0.0
            for i in range(P):
                dm += d[i]
            add = 1e-3 * dm / P + 1e-9
            for i in range(P):
                for j in range(P):
                    A[i, j] = H0[i, j]
                A[i, i] += add
            if not _cholesky(A, P):
                raise ValueError("a texel's Gauss-Newton system is not positive definite")
        for q in range(1 + G):  # forward then back substitution, column q of R in place
            for i in range(P):
                t = R[i, q]
                for k in range(i):
                    t -= A[i, k] * R[k, q]
                R[i, q] = t / A[i, i]
            for i in range(P - 1, -1, -1):
                t = R[i, q]
                for k in range(i + 1, P):
                    t -= A[k, i] * R[k, q]
                R[i, q] = t / A[i, i]
        for i in range(P):
            hg[m, i] = R[i, 0]
            for g in range(G):
                hc[m, i, g] = R[i, 1 + g]
        for g in range(G):  # C and g as the system saw them (0 on fixed rows)
            for i in range(P):
                if use_free and not free[m, i]:
                    continue
                c_ig = cols[m, o + P + i * G + g]
                s_rhs[g] += c_ig * R[i, 0]
                for h in range(G):
                    s_mat[g, h] -= c_ig * R[i, 1 + h]
    return extra
