"""Compiled (numba) linear algebra of the streaming solver: the damped normal equations solved by
eliminating the per-person blocks onto the core (shared) columns, then back-substituting.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def eliminate_blocks(A, g, damp, core, block_start, block_size, group_blocks, S, rhs, chol, X, w, cols, count):
    """Block elimination of one person's damped system (A (n, n) + diag(damp (n,))) x = g (n,):
    the small diagonal blocks of block_size columns from block_start (Nb,) (the fingers) are
    factored (Cholesky, chol (Nb, bs, bs) lower) and eliminated into the Schur complement on the
    core columns core (nc,): S (nc, nc), rhs (nc,). The blocks come in groups of group_blocks
    (a hand) that share the core columns they couple with: per group, count (Ng,) such columns at
    positions cols (Ng, nc) in core, X (Ng, group_blocks * bs, nc) = L^-1 C on them; per block
    w (Nb, bs) = L^-1 g_block. -> 1 done, 0 a block is not positive definite, -1 two blocks are
    coupled (no elimination)."""
    nc = core.shape[0]
    nb = block_start.shape[0]
    lo = block_start[0]
    hi = block_start[nb - 1] + block_size
    coupling = 0.0  # the blocks must not couple with one another
    for r in range(lo, hi):
        r0 = lo + ((r - lo) // block_size) * block_size
        for c in range(lo, r0):
            coupling += abs(A[r, c])
        for c in range(r0 + block_size, hi):
            coupling += abs(A[r, c])
    if coupling != 0.0:
        return -1
    for i in range(nc):
        ci = core[i]
        rhs[i] = g[ci]
        for j in range(nc):
            S[i, j] = A[ci, core[j]]
        S[i, i] += damp[ci]
    touched = np.zeros(nc, dtype=np.bool_)
    rows = group_blocks * block_size
    for grp in range(nb // group_blocks):
        touched[:] = False
        for f in range(grp * group_blocks, (grp + 1) * group_blocks):
            for i in range(block_size):
                for j in range(nc):
                    if A[block_start[f] + i, core[j]] != 0.0:
                        touched[j] = True
        m = 0
        for j in range(nc):
            if touched[j]:
                cols[grp, m] = j
                m += 1
        count[grp] = m
        Xg = np.empty((rows, m))  # contiguous for the product below
        wg = np.empty(rows)
        for fb in range(group_blocks):
            f = grp * group_blocks + fb
            s0 = block_start[f]
            L = chol[f]
            for i in range(block_size):  # Cholesky, row by row
                for j in range(i + 1):
                    acc = A[s0 + i, s0 + j] + (damp[s0 + i] if i == j else 0.0)
                    for k in range(j):
                        acc -= L[i, k] * L[j, k]
                    if i == j:
                        if not acc > 0.0:
                            return 0
                        L[i, i] = np.sqrt(acc)
                    else:
                        L[i, j] = acc / L[j, j]
            r0 = fb * block_size
            for i in range(block_size):  # forward substitution: X = L^-1 C, w = L^-1 g
                wi = g[s0 + i]
                for k in range(i):
                    wi -= L[i, k] * wg[r0 + k]
                wg[r0 + i] = wi / L[i, i]
                w[f, i] = wg[r0 + i]
                for u in range(m):
                    acc = A[s0 + i, core[cols[grp, u]]]
                    for k in range(i):
                        acc -= L[i, k] * Xg[r0 + k, u]
                    Xg[r0 + i, u] = acc / L[i, i]
        for i in range(rows):
            for u in range(m):
                X[grp, i, u] = Xg[i, u]
        # Schur complement: S -= X^T X, rhs -= X^T w
        U = np.dot(Xg.T, Xg)
        t = np.dot(Xg.T, wg)
        for u in range(m):
            cu = cols[grp, u]
            rhs[cu] -= t[u]
            for v in range(m):
                S[cu, cols[grp, v]] -= U[u, v]
    return 1


@numba.njit(cache=True, nogil=True)
def back_substitute_blocks(x_core, block_start, block_size, group_blocks, chol, X, w, cols, count, x):
    """The eliminated blocks' part of the solution (see eliminate_blocks): per block,
    x_block = L^-T (w - X x_core[cols]), written into x (n,)."""
    y = np.empty(block_size)
    for f in range(block_start.shape[0]):
        grp = f // group_blocks
        r0 = (f % group_blocks) * block_size
        s0 = block_start[f]
        L = chol[f]
        for i in range(block_size):
            acc = w[f, i]
            for u in range(count[grp]):
                acc -= X[grp, r0 + i, u] * x_core[cols[grp, u]]
            y[i] = acc
        for i in range(block_size - 1, -1, -1):
            acc = y[i]
            for k in range(i + 1, block_size):
                acc -= L[k, i] * x[s0 + k]
            x[s0 + i] = acc / L[i, i]


@numba.njit(cache=True, nogil=True)
def _cholesky_solve(M, b, x):
    """M (n, n) symmetric, b (n,) -> x (n,) = M^-1 b and True; False (x untouched) where M is not
    positive definite. LAPACK's Cholesky (numba's np.linalg.cholesky, ~4x a plain-loop one here),
    then the two triangular solves."""
    try:
        L = np.linalg.cholesky(M)  # C-ordered lower factor
    except Exception:  # numba raises LinAlgError where potrf reports a non-positive pivot
        return False
    n = M.shape[0]
    y = b.copy()
    for i in range(n):  # L y = b
        acc = y[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    for k in range(n - 1, -1, -1):  # L^T x = y, along L's rows
        y[k] /= L[k, k]
        yk = y[k]
        for i in range(k):
            y[i] -= L[k, i] * yk
    x[:] = y
    return True


@numba.njit(cache=True, nogil=True)
def damped_solve(A, g, lam, core, block_start, block_size, group_blocks, dx):
    """One person's LM step: dx (n,) = -(A + lam (diag A + 1e-6) + 1e-9)^-1 g for A (n, n) symmetric,
    g (n,); dx untouched if that is not positive definite. The blocks of block_size columns from
    block_start (the fingers, in groups of group_blocks) are eliminated into the core columns core
    (nc,) (`eliminate_blocks`), whose Schur complement one Cholesky solves; if two blocks couple,
    one Cholesky of the whole system."""
    n = A.shape[0]
    damp = np.empty(n)
    for i in range(n):
        damp[i] = lam * (A[i, i] + 1e-6) + 1e-9
    nc, nb = core.shape[0], block_start.shape[0]
    ng = nb // group_blocks
    S, rhs = np.empty((nc, nc)), np.empty(nc)
    chol, X = np.zeros((nb, block_size, block_size)), np.empty((ng, group_blocks * block_size, nc))
    w, cols, count = np.empty((nb, block_size)), np.empty((ng, nc), dtype=np.int64), np.empty(ng, dtype=np.int64)
    state = eliminate_blocks(A, g, damp, core, block_start, block_size, group_blocks, S, rhs, chol, X, w, cols, count)
    if state == 0:
        return
    x = np.zeros(n)
    if state < 0:
        M = A.copy()
        for i in range(n):
            M[i, i] += damp[i]
        if not _cholesky_solve(M, g, x):
            return
    else:
        x_core = np.empty(nc)
        if not _cholesky_solve(S, rhs, x_core):
            return
        for i in range(nc):
            x[core[i]] = x_core[i]
        back_substitute_blocks(x_core, block_start, block_size, group_blocks, chol, X, w, cols, count, x)
    for i in range(n):
        dx[i] = -x[i]
