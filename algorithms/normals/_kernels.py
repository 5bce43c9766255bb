"""Compiled per-pixel helpers shared by the solvers' kernels (numba, issue #10).

Small dense linear algebra in registers, called from the per-pixel loops of
the kernel modules (``_gate_kernel``: ``robust``'s gated fit and ``auto``'s
tests): the closed-form inverse of a symmetric 3 x 3 matrix (the Lambertian
normal equations), and an exact non-negative least-squares solve of a small
(``m <= 16``) positive definite system by the active-set method of Lawson &
Hanson. Everything is float64, one pixel per call: the callers loop over
the pixels of a block inside compiled code.

Imported only by the kernel modules (numba's import costs about 0.3 s): the
daemon's and the CLI's boot never import it until a solve runs
(:func:`algorithms.normals.warm_up` loads the compiled code in advance).

References
----------
.. [1] C. L. Lawson, R. J. Hanson, "Solving Least Squares Problems",
   Prentice-Hall 1974, ch. 23 (the NNLS algorithm).
"""

from __future__ import annotations

import math

import numba as nb

from algorithms.normals._linalg import sym3_cofactors

#: a symmetric 3 x 3 matrix with ``|det| <= SINGULAR * trace^3`` counts as singular (as ``sym3_inverse``)
SINGULAR = 1e-12

#: a coefficient outside the NNLS support joins it when its gradient exceeds this fraction of
#: ``sqrt(G_qq c . x)`` (as :data:`algorithms.normals.gloss.NNLS_KKT`)
NNLS_KKT = 1e-6

#: the kernels' entry points (called from Python on a block: the GIL is released) and their larger helpers
jit = nb.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})

#: their per-pixel helpers, inlined into the caller (a call with array arguments costs about 40 ns of reference
#: counting, more than most of these loops). Sums may be reassociated and multiply-adds fused, so loops over a
#: pixel's observations vectorise; no assumption about NaN, infinities or signed zeros
vjit = nb.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"}, inline="always")


_cofactors = nb.njit(inline="always")(sym3_cofactors)


@vjit
def sym3_inverse(a00, a01, a02, a11, a12, a22):
    """``(ok, i00, i01, i02, i11, i12, i22)``: the inverse's upper triangle by the adjugate (zero when singular)."""
    c, det, tr = _cofactors(a00, a01, a02, a11, a12, a22)
    tr = max(tr, 1e-30)
    if not abs(det) > SINGULAR * tr * tr * tr:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    r = 1.0 / det
    return True, c[0] * r, c[1] * r, c[2] * r, c[3] * r, c[4] * r, c[5] * r


@vjit
def sym3_apply(m, b0, b1, b2):
    """``M b`` for the upper triangle ``m`` (a 6-tuple or array) of a symmetric 3 x 3 matrix."""
    return (m[0] * b0 + m[1] * b1 + m[2] * b2,
            m[1] * b0 + m[3] * b1 + m[4] * b2,
            m[2] * b0 + m[4] * b1 + m[5] * b2)


@vjit
def angle_deg(a0, a1, a2, b0, b1, b2):
    """The angle (deg) between two 3-vectors (0 when either is zero)."""
    num = a0 * b0 + a1 * b1 + a2 * b2
    den = math.sqrt(max((a0 * a0 + a1 * a1 + a2 * a2) * (b0 * b0 + b1 * b1 + b2 * b2), 1e-300))
    return math.degrees(math.acos(min(max(num / den, -1.0), 1.0)))


@jit
def _solve_support(G, c, act, z, L):
    """``z`` = the solution of ``G z = c`` on the support ``act`` (0 elsewhere), by a Cholesky factorisation ``L``."""
    m = c.size
    for j in range(m):
        if not act[j]:
            continue
        d = G[j, j]
        for p in range(j):
            if act[p]:
                d -= L[j, p] * L[j, p]
        L[j, j] = 1.0 / math.sqrt(max(d, 1e-300))
        for i in range(j + 1, m):
            if act[i]:
                v = G[i, j]
                for p in range(j):
                    if act[p]:
                        v -= L[i, p] * L[j, p]
                L[i, j] = v * L[j, j]
    for i in range(m):  # forward: L y = c
        if act[i]:
            v = c[i]
            for p in range(i):
                if act[p]:
                    v -= L[i, p] * z[p]
            z[i] = v * L[i, i]
        else:
            z[i] = 0.0
    for i in range(m - 1, -1, -1):  # back: L^T z = y
        if act[i]:
            v = z[i]
            for p in range(i + 1, m):
                if act[p]:
                    v -= L[p, i] * z[p]
            z[i] = v * L[i, i]


@jit
def nnls(G, c, x, act, bad, z, L):
    """Exact ``min x^T G x - 2 c^T x, x >= 0`` for one pixel's ``G (m, m)`` (positive definite), in place on ``x``.

    Lawson & Hanson's active-set method from the full support (as
    ``gloss.nnls_active_set(..., full_start=True)``): solve on the support;
    if that is infeasible, step from ``x`` towards it up to the first
    coefficient that reaches zero, which leaves the support; if feasible,
    add the most violated coefficient (KKT gradient above
    :data:`NNLS_KKT`) or stop. At most ``3 m`` passes. ``act``, ``bad``
    (bool), ``z`` ``(m,)`` and ``L (m, m)`` are scratch.
    """
    m = c.size
    for q in range(m):
        act[q] = True
        x[q] = 0.0
    for _ in range(3 * m):
        _solve_support(G, c, act, z, L)
        infeasible = False
        alpha = 1.0
        for q in range(m):
            bad[q] = act[q] and not z[q] > 0
            if bad[q]:
                infeasible = True
                if not math.isfinite(z[q]):
                    z[q] = x[q]
                alpha = min(alpha, x[q] / max(x[q] - z[q], 1e-300))
        if infeasible:  # step back to the boundary: the coefficients that reach it leave the support
            alpha = max(alpha, 0.0)
            for q in range(m):
                if bad[q] and x[q] / max(x[q] - z[q], 1e-300) <= alpha:
                    act[q] = False
                    x[q] = 0.0
                else:
                    x[q] = max(x[q] + alpha * (z[q] - x[q]), 0.0)
            continue
        cx = 0.0
        for q in range(m):
            x[q] = z[q]
            cx += c[q] * x[q]
        best, top = -1, 0.0
        for q in range(m):  # the most violated coefficient outside the support
            if act[q]:
                continue
            grad = c[q]
            for p in range(m):
                grad -= G[q, p] * x[p]
            grad -= NNLS_KKT * math.sqrt(G[q, q] * max(cx, 0.0))
            if grad > top:
                best, top = q, grad
        if best < 0:
            return
        act[best] = True
