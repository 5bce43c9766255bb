"""Compiled per-pixel helpers shared by the solvers' kernels (numba, issue #10).

Small dense linear algebra in registers, called from the per-pixel loops of
the kernel modules (``_gate_kernel``: ``robust``'s gated fit and ``auto``'s
tests; ``_refit_kernel``: the sum-of-lobes refit): the closed-form inverse
and smallest eigenvalue of a symmetric 3 x 3 matrix, and an exact
non-negative least-squares solve of a small (``m <= 16``) positive definite
system by the active-set method of Lawson & Hanson (cold or warm-started). Everything is float64, one pixel per call: the callers loop over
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
#: ``sqrt(G_qq c . x)``
NNLS_KKT = 1e-6

#: the kernels' entry points (called from Python on a block: the GIL is released) and their larger helpers
jit = nb.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})

#: helpers off the hot loops: strict floating point, so LLVM builds no vectorised versions of their loops (fewer
#: seconds of a fresh compile)
cjit = nb.njit(cache=True, nogil=True, error_model="numpy")



def entry(signature: str):
    """A kernel's entry point compiled for one explicit ``signature`` (``2-D f4[:, :]`` takes contiguous blocks and
    strided views alike: one compilation, at import or from numba's cache)."""
    return nb.njit(signature, cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})


#: the per-pixel helpers on every pixel's path, inlined into the caller by numba (a call with array arguments costs
#: about 40 ns of reference counting, more than most of these loops, and LLVM does not inline across numba's
#: functions). Each inlined call site is typed and compiled again (a fresh cache's compile time grows with them), so
#: helpers off that path (the linear correction, the NNLS, the tests' closed form) are plain calls. Sums may be
#: reassociated and multiply-adds fused, so loops over a pixel's observations vectorise; no assumption about NaN,
#: infinities or signed zeros
vjit = nb.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"}, inline="always")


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
def cos_angle(a0, a1, a2, b0, b1, b2):
    """The cosine of the angle between two 3-vectors, clipped to ``[-1, 1]`` (0 when either is zero)."""
    num = a0 * b0 + a1 * b1 + a2 * b2
    den = math.sqrt(max((a0 * a0 + a1 * a1 + a2 * a2) * (b0 * b0 + b1 * b1 + b2 * b2), 1e-300))
    return min(max(num / den, -1.0), 1.0)


@jit
def _solve_support(G, c, act, z, L):
    """``z`` = the solution of ``G z = c`` on the support ``act`` (0 elsewhere), by a Cholesky factorisation ``L``."""
    factor_support(G, act, L)
    solve_factored(L, c, act, z)


@jit
def factor_support(G, act, L):
    """The Cholesky factor ``L`` of ``G`` restricted to the support ``act`` (diagonal stored inverted)."""
    m = act.size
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


@jit
def solve_factored(L, c, act, z):
    """``z`` = the solution of ``G z = c`` on the support ``act`` (0 elsewhere) from the factor of
    :func:`factor_support`."""
    m = c.size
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
def nnls_from(G, c, x, act, bad, z, L):
    """Lawson & Hanson's active-set NNLS of one pixel from the feasible ``x`` and the support ``act``, in place.

    Each pass solves on the support; if that is infeasible, it steps from
    ``x`` towards the solution up to the first coefficient that reaches
    zero, which leaves the support; if feasible, it adds the most violated
    coefficient (KKT gradient above :data:`NNLS_KKT`) or stops. At most
    ``3 m`` passes. A warm start (the support of the previous solution, as
    the refit's iterations have) usually needs one pass.
    """
    m = c.size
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


@vjit
def outer_sums(x, y, z, m):
    """``(sum xx, sum xy, sum xz, sum yy, sum yz, sum zz)`` over the first ``m`` entries of three ``(k,)`` rows: the
    upper triangle of ``sum_j v_j v_j^T`` for the vectors ``v_j = (x_j, y_j, z_j)``."""
    a0 = a1 = a2 = a3 = a4 = a5 = 0.0
    for j in range(m):
        a0 += x[j] * x[j]
        a1 += x[j] * y[j]
        a2 += x[j] * z[j]
        a3 += y[j] * y[j]
        a4 += y[j] * z[j]
        a5 += z[j] * z[j]
    return a0, a1, a2, a3, a4, a5


@vjit
def sym3_min_eigenvalue(a00, a01, a02, a11, a12, a22):
    """The smallest eigenvalue of a symmetric 3 x 3 matrix, in closed form (trigonometric solution of the
    characteristic cubic; O. K. Smith, "Eigenvalues of a symmetric 3 x 3 matrix", CACM 4(4), 1961)."""
    off = a01 * a01 + a02 * a02 + a12 * a12
    if off == 0.0:
        return min(a00, min(a11, a22))
    q = (a00 + a11 + a22) / 3.0
    p = math.sqrt(((a00 - q) * (a00 - q) + (a11 - q) * (a11 - q) + (a22 - q) * (a22 - q) + 2.0 * off) / 6.0)
    if p == 0.0:
        return q
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = math.acos(min(max(r, -1.0), 1.0)) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
