"""The sum-of-lobes refit of ``gloss`` and ``auto`` as a compiled per-pixel kernel (numba).

One call fits a block of pixels: a loop over the pixels inside compiled
code, each pixel's variable-projection Levenberg-Marquardt fit of

    I_j = e_j [n.u_j > 0] ( rho n.u_j + sum_q c_q (n.h_j)^p_q (n.u_j)^c_q ) (+ an ambient constant)

run as scalar code over its ``k`` observations and ``a = 1 + m (+ 1)``
coefficients (the model, the damping rule, the stopping rules, the shadow,
clipping and outlier rules of :func:`algorithms.normals.gloss.refine`,
which validates, allocates and calls it). Distant lights share one ``(k,
3)`` matrix; near-field lights are built per pixel inside the kernel from
the LED geometry (``q_j - p`` over ``|q_j - p|^3``, times the LED's
``cos^mu`` lobe: :meth:`algorithms.lights.NearFieldLights.planar_vectors`
in float64), so no ``(9, k, n)`` light planes are formed.

Every function is ``@njit(cache=True, nogil=True, error_model="numpy")``: the first call
compiles (cached next to the module, see :func:`warm_up`), and the kernel
runs without the GIL on the solvers' block threads.

References
----------
.. [1] G. Golub, V. Pereyra, "The differentiation of pseudo-inverses and
   nonlinear least squares problems whose variables separate", SIAM J.
   Numer. Anal. 10(2), 1973 (variable projection).
.. [2] D. W. Marquardt, "An algorithm for least-squares estimation of
   nonlinear parameters", J. SIAM 11(2), 1963.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from algorithms.normals._kernels import (
    _solve_support,
    factor_support,
    nnls_from,
    outer_sums,
    solve_factored,
    sym3_apply,
    sym3_inverse,
    sym3_min_eigenvalue,
)

#: basis values below this are 0: ``(n.h)^256`` of a light far from the normal would otherwise reach the
#: subnormal range, where every product costs a microcode assist (the basis took 2.8 us per pixel and evaluation
#: instead of about 0.3); float32 (the numpy refit's precision) could not hold them either
TINY = 1e-100

#: floating-point freedoms of the loops over a pixel's observations: sums may be reassociated and multiply-adds
#: fused, so they vectorise (as ``_kernels.jit``); no assumption about NaN or infinities
FAST = {"reassoc", "contract"}

#: a pixel's ``outcome``: the start kept (too few usable observations for the lobes), the lobe model fitted, or the
#: fit replaced by a Lambertian normal (the censored-lobe rule of :func:`_refine_pixel`)
KEPT, FITTED, CENSORED = 0, 1, 2

#: the per-pixel steps called from one place (the fit, its rules, the light vectors): inlined into the block kernel
#: at numba's IR level, so they are neither compiled alone nor their code generated again at every level of calls
#: (a compiled callee's code is linked into, optimised and generated again with, every caller); the vectorised
#: loops (``_evaluate``, ``_basis``, ``_step_system``, with their ``FAST`` flags) stay functions
inline = njit(cache=True, nogil=True, error_model="numpy", inline="always")

#: layout of the ``opts`` float64 vector of the kernels
OPTS = ("max_iter", "shadow_threshold", "outlier_band", "saturation", "inlier_threshold", "tol", "damping_start",
        "damping_grow", "damping_shrink", "exact", "sweeps", "ridge", "ambient_spread", "per_unknown", "misfit",
        "iso_exponent", "share")


@njit(cache=True, nogil=True, error_model="numpy", fastmath=FAST)
def _basis(n, u, h, e, m, tp, tc, ip, lg, amb, B, cl, x, V):
    """Basis images ``B (a, k)`` (first ``m`` observations) of the unit normal ``n (3,)`` for planar unit light
    directions ``u`` and half vectors ``h`` ``(3, k)``; ``cl``, ``x``: ``n.u``, ``n.h`` clipped to ``[1e-6, 1]``.

    Loops over the observations innermost (they vectorise). Integer lobe
    exponents (``ip >= 0``) are products of the squarings ``x^(2^b)``
    (rows ``1 ..`` of the scratch ``V``; ``lg``: log2 of the power-of-two
    ones, else -1), others ``exp(p log x)``; values below :data:`TINY` are 0.
    """
    a = tp.shape[0]
    n0, n1, n2 = n[0], n[1], n[2]
    lit = V[0]
    for j in range(m):
        c = n0 * u[0, j] + n1 * u[1, j] + n2 * u[2, j]
        xx = n0 * h[0, j] + n1 * h[1, j] + n2 * h[2, j]
        lit[j] = e[j] if c > 0 else 0.0
        cl[j] = min(max(c, 1e-6), 1.0)
        x[j] = min(max(xx, 1e-6), 1.0)
    top = 0
    for q in range(a):
        top = max(top, ip[q])
    nsq = 0
    while (1 << nsq) <= top:
        nsq += 1
    for j in range(m):
        V[1, j] = x[j]
    for b in range(1, nsq):  # V[1 + b] = x^(2^b)
        for j in range(m):
            v = V[b, j] * V[b, j]
            V[b + 1, j] = v if v >= TINY else 0.0
    for q in range(a):
        Bq = B[q]
        if tp[q] == 0:
            if tc[q] != 0:
                for j in range(m):
                    Bq[j] = lit[j] * cl[j]
            else:
                for j in range(m):
                    Bq[j] = amb
            continue
        if lg[q] >= 0:
            row = V[1 + lg[q]]
            for j in range(m):
                Bq[j] = lit[j] * row[j]
        elif ip[q] >= 0:
            for j in range(m):
                Bq[j] = lit[j]
            bits, b = ip[q], 0
            while bits > 0:
                if bits & 1:
                    for j in range(m):
                        Bq[j] *= V[1 + b, j]
                bits >>= 1
                b += 1
        else:
            for j in range(m):
                Bq[j] = lit[j] * math.exp(tp[q] * math.log(x[j]))
        if tc[q] != 0:
            for j in range(m):
                Bq[j] *= cl[j]
        for j in range(m):
            Bq[j] = Bq[j] if Bq[j] >= TINY else 0.0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=FAST)
def _evaluate(st, ns, ths, Bs, cls, xs, Gs, rs, w, y, u, h, e, m, tp, tc, ip, lg, amb, ridge, exact, sweeps, cold,
              c, act, bad, z, L, V):
    """State ``st`` at its normal ``ns[st]``: basis ``Bs[st]``, Gram matrix ``Gs[st]`` (with the lobes' ridge),
    coefficients ``ths[st]`` (warm-started, in place) and residuals ``rs[st]`` over the first ``m``
    observations; returns the weighted cost. ``exact``: Lawson-Hanson NNLS (from the full support when
    ``cold``), else one solve on the support and ``sweeps`` sweeps of projected coordinate descent."""
    a = tp.shape[0]
    B, G, theta, r = Bs[st], Gs[st], ths[st], rs[st]
    _basis(ns[st], u, h, e, m, tp, tc, ip, lg, amb, B, cls[st], xs[st], V)
    WB = V[0]
    for p in range(a):  # G = B W B^T, c = B W y
        for j in range(m):
            WB[j] = w[j] * B[p, j]
        for q in range(p, a):
            t = 0.0
            for j in range(m):
                t += WB[j] * B[q, j]
            G[p, q] = G[q, p] = t
        t = 0.0
        for j in range(m):
            t += WB[j] * y[j]
        c[p] = t
    rd = ridge * G[0, 0]
    for q in range(1, a):
        G[q, q] += rd
    if exact:
        for q in range(a):  # warm start: the previous support (all coefficients when cold)
            act[q] = cold or theta[q] > 0 or q == 0
        nnls_from(G, c, theta, act, bad, z, L)
    else:
        _nnls_sweeps(G, c, theta, sweeps, act, z, L)
    for j in range(m):
        r[j] = y[j]
    for q in range(a):
        tq = theta[q]
        for j in range(m):
            r[j] -= B[q, j] * tq
    cost = 0.0
    for j in range(m):
        cost += w[j] * r[j] * r[j]
    return cost


@njit(cache=True, nogil=True, error_model="numpy")
def _nnls_sweeps(G, c, x, sweeps, act, z, L):
    """Inexact NNLS of ``gloss``: one solve on the support of ``x`` (kept if feasible), then ``sweeps`` sweeps of
    projected coordinate descent, in place on ``x``."""
    a = x.shape[0]
    for q in range(a):
        act[q] = x[q] > 0 or q == 0
    _solve_support(G, c, act, z, L)
    ok = True
    for q in range(a):
        if not (z[q] >= 0 and math.isfinite(z[q])):
            ok = False
    if ok:
        for q in range(a):
            x[q] = z[q]
    for _ in range(sweeps):
        for q in range(a):
            d = 1.0 / max(G[q, q], 1e-30)
            grad = -c[q] * d
            for p in range(a):
                grad += G[q, p] * d * x[p]
            x[q] = max(x[q] - grad, 0.0)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=FAST)
def _step_system(st, ths, Bs, cls, xs, Gs, rs, w, u, h, m, tp, tc, C, X, act, cv, z, L, sys, V):
    """The reduced normal equations of the Gauss-Newton step from state ``st`` into ``sys[st] (9,)``.

    ``J_j = a_j u_j + b_j h_j`` is the model's derivative at observation
    ``j``; with the coefficients eliminated (variable projection: ``A = J^T W
    J - C G^-1 C^T``, ``C = J^T W B`` over the coefficients' support) ``sys``
    holds ``A``'s upper triangle and ``g = J^T W r``. A rejected step retries
    with the same system and more damping. ``C (3, a)``, ``X (a, 3)``, ``cv``, ``z (a,)``, ``V``: scratch.
    The weights are 0 or 1, so ``w J`` serves as ``J`` in every product.
    """
    a = tp.shape[0]
    B, theta, cl, x, r = Bs[st], ths[st], cls[st], xs[st], rs[st]
    aa, bb, j0, j1, j2 = V[0], V[1], V[2], V[3], V[4]
    for j in range(m):
        aa[j] = 0.0
        bb[j] = 0.0
    for q in range(a):  # J_j = a_j u_j + b_j h_j: a = d(model)/d(n.u), b = d(model)/d(n.h)
        ca, cb = theta[q] * tc[q], theta[q] * tp[q]
        for j in range(m):
            aa[j] += B[q, j] * ca
            bb[j] += B[q, j] * cb
    for j in range(m):
        av, bv = w[j] * aa[j] / cl[j], w[j] * bb[j] / x[j]  # weights 0 / 1: w J
        j0[j] = av * u[0, j] + bv * h[0, j]
        j1[j] = av * u[1, j] + bv * h[1, j]
        j2[j] = av * u[2, j] + bv * h[2, j]
    A00, A01, A02, A11, A12, A22 = outer_sums(j0, j1, j2, m)
    g0 = g1 = g2 = 0.0
    for j in range(m):
        g0 += r[j] * j0[j]
        g1 += r[j] * j1[j]
        g2 += r[j] * j2[j]
    for q in range(a):
        t0 = t1 = t2 = 0.0
        for j in range(m):
            t0 += B[q, j] * j0[j]
            t1 += B[q, j] * j1[j]
            t2 += B[q, j] * j2[j]
        C[0, q], C[1, q], C[2, q] = t0, t1, t2
    for q in range(a):
        act[q] = theta[q] > 0 or q == 0
        if not act[q]:
            C[0, q] = C[1, q] = C[2, q] = 0.0
    factor_support(Gs[st], act, L)
    for d in range(3):  # X = G^-1 C^T on the support
        for q in range(a):
            cv[q] = C[d, q]
        solve_factored(L, cv, act, z)
        for q in range(a):
            X[q, d] = z[q]
    for q in range(a):  # A -= C G^-1 C^T
        A00 -= C[0, q] * X[q, 0]
        A01 -= C[0, q] * X[q, 1]
        A02 -= C[0, q] * X[q, 2]
        A11 -= C[1, q] * X[q, 1]
        A12 -= C[1, q] * X[q, 2]
        A22 -= C[2, q] * X[q, 2]
    sys[st, 0], sys[st, 1], sys[st, 2], sys[st, 3], sys[st, 4], sys[st, 5] = A00, A01, A02, A11, A12, A22
    sys[st, 6], sys[st, 7], sys[st, 8] = g0, g1, g2


@inline
def _damped_step(st, nxt, ns, sys, lam):
    """The damped step from the normal ``ns[st]`` on the system ``sys[st]``: the new unit normal into ``ns[nxt]``.

    The damping is ``lam`` times the mean eigenvalue of ``A``; the normal
    direction is penalised (``+ tr(A) n n^T``) so the step stays tangent.
    """
    A00, A01, A02, A11, A12, A22 = sys[st, 0], sys[st, 1], sys[st, 2], sys[st, 3], sys[st, 4], sys[st, 5]
    tr = max(A00 + A11 + A22, 1e-30)
    damp = lam * tr / 3 + 1e-12 * tr
    n0, n1, n2 = ns[st, 0], ns[st, 1], ns[st, 2]
    inv = sym3_inverse(A00 + tr * n0 * n0 + damp, A01 + tr * n0 * n1, A02 + tr * n0 * n2,
                       A11 + tr * n1 * n1 + damp, A12 + tr * n1 * n2, A22 + tr * n2 * n2 + damp)  # 0 if singular
    d0, d1, d2 = sym3_apply(inv[1:], sys[st, 6], sys[st, 7], sys[st, 8])
    dn = d0 * n0 + d1 * n1 + d2 * n2
    o0, o1, o2 = n0 + d0 - dn * n0, n1 + d1 - dn * n1, n2 + d2 - dn * n2
    norm = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    ns[nxt, 0], ns[nxt, 1], ns[nxt, 2] = o0 / norm, o1 / norm, o2 / norm


@inline
def _fit(y, u, h, e, m, tp, tc, ip, lg, amb, opts, ns, ths, Bs, cls, xs, Gs, rs, sys, w, c, act, bad, z, L, C, X, cv,
         V):
    """Levenberg-Marquardt over one pixel's ``m`` usable observations from the unit normal in ``ns[0]``.

    Two state buffers (``ns (2, 3)``, ``ths (2, a)``, ``Bs (2, a, k)`` ...)
    hold the current and the candidate state. Returns ``(cur, cost,
    iterations, converged)``: ``cur`` is the buffer of the final state,
    ``w`` holds the final weights.
    """
    a = tp.shape[0]
    max_iter, band, tol = int(opts[0]), opts[2], opts[5]
    lam, grow, shrink = opts[6], opts[7], opts[8]
    exact, sweeps, ridge = opts[9] != 0, int(opts[10]), opts[11]
    for j in range(m):  # (loops, not slice assignments: those compile shape checks with string formatting)
        w[j] = 1.0
    for q in range(a):
        ths[0, q] = 0.0
    ths[0, 0] = 1.0
    # no literal arguments: numba would compile every callee once for the literal and once for the plain type
    cur, cold, warm = np.int64(0), np.bool_(True), np.bool_(False)
    cost = _evaluate(cur, ns, ths, Bs, cls, xs, Gs, rs, w, y, u, h, e, m, tp, tc, ip, lg, amb, ridge, exact,
                     4 * sweeps, cold, c, act, bad, z, L, V)
    its, conv, fresh = 0, False, False  # fresh: sys[cur] holds the current state's step system
    for it in range(max_iter):
        if it == 2 and band > 0:  # from here on, gross outliers of the model leave the fit
            cost = 0.0
            for j in range(m):
                w[j] = 1.0 if abs(rs[cur, j]) <= band else 0.0
                cost += w[j] * rs[cur, j] * rs[cur, j]
            fresh = False
        nxt = 1 - cur
        if not fresh:
            _step_system(cur, ths, Bs, cls, xs, Gs, rs, w, u, h, m, tp, tc, C, X, act, cv, z, L, sys, V)
            fresh = True
        _damped_step(cur, nxt, ns, sys, lam)
        if exact:  # the exact NNLS stops on any step below tol: take it without evaluating it
            dot = ns[nxt, 0] * ns[cur, 0] + ns[nxt, 1] * ns[cur, 1] + ns[nxt, 2] * ns[cur, 2]
            if 1 - dot * dot < tol * tol:
                for d in range(3):  # the coefficients and residuals stay the current state's
                    ns[cur, d] = ns[nxt, d]
                its += 1
                conv = True
                break
        for q in range(a):
            ths[nxt, q] = ths[cur, q]
        cand = _evaluate(nxt, ns, ths, Bs, cls, xs, Gs, rs, w, y, u, h, e, m, tp, tc, ip, lg, amb, ridge, exact,
                         sweeps, warm, c, act, bad, z, L, V)
        better = cand < cost
        dot = ns[nxt, 0] * ns[cur, 0] + ns[nxt, 1] * ns[cur, 1] + ns[nxt, 2] * ns[cur, 2]
        step = math.sqrt(max(1 - dot * dot, 0.0))
        if better:
            cur, cost, fresh = nxt, cand, False
            lam = max(lam * shrink, 1e-7)
        else:
            lam = min(lam * grow, 1e7)
        its += 1
        if ((better or exact) and step < tol) or lam >= 1e7:
            conv = True
            break
    if not exact:  # the coefficients' sweeps are inexact: the summary comes from one more evaluation
        nxt = 1 - cur
        for d in range(3):
            ns[nxt, d] = ns[cur, d]
        for q in range(a):
            ths[nxt, q] = ths[cur, q]
        cost = _evaluate(nxt, ns, ths, Bs, cls, xs, Gs, rs, w, y, u, h, e, m, tp, tc, ip, lg, amb, ridge, exact,
                         sweeps, warm, c, act, bad, z, L, V)
        cur = nxt
    return cur, cost, its, conv


@inline
def _ambient_spread(u, m):
    """The smallest eigenvalue of the covariance of the planar unit light directions ``u[:, :m]`` (the usable ones)."""
    m0 = m1 = m2 = 0.0
    for j in range(m):
        m0 += u[0, j]
        m1 += u[1, j]
        m2 += u[2, j]
    s00, s01, s02, s11, s12, s22 = outer_sums(u[0], u[1], u[2], m)
    cnt = max(float(m), 1.0)
    m0, m1, m2 = m0 / cnt, m1 / cnt, m2 / cnt
    return sym3_min_eigenvalue(s00 / cnt - m0 * m0, s01 / cnt - m0 * m1, s02 / cnt - m0 * m2,
                               s11 / cnt - m1 * m1, s12 / cnt - m1 * m2, s22 / cnt - m2 * m2)


@inline
def _directions(l, u, h, e):
    """Planar ``(3, k)`` unit directions ``u``, half vectors ``h`` (view ``+z``) and lengths ``e`` of light vectors
    ``l (k, 3)``."""
    for j in range(l.shape[0]):
        ej = math.sqrt(l[j, 0] ** 2 + l[j, 1] ** 2 + l[j, 2] ** 2)
        e[j] = ej
        s = 1.0 / max(ej, 1e-30)
        u0, u1, u2 = l[j, 0] * s, l[j, 1] * s, l[j, 2] * s
        u[0, j], u[1, j], u[2, j] = u0, u1, u2
        hn = 1.0 / max(math.sqrt(u0 * u0 + u1 * u1 + (u2 + 1) ** 2), 1e-30)
        h[0, j], h[1, j], h[2, j] = u0 * hn, u1 * hn, (u2 + 1) * hn


@inline
def _near_lights(pos, scale, mu, axes, px, py, wd, l):
    """Near-field light vectors ``l (k, 3)`` of the part point ``(px, py, -wd)`` (mm): ``scale_j (q_j - p) /
    |q_j - p|^3`` times ``max(0, cos)^mu_j`` of the LED's axis."""
    for j in range(pos.shape[0]):
        v0, v1, v2 = pos[j, 0] - px, pos[j, 1] - py, pos[j, 2] + wd
        inv_d = 1.0 / math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        f = scale[j] * inv_d * inv_d * inv_d
        if mu[j] != 0:
            cos = -(axes[j, 0] * v0 + axes[j, 1] * v1 + axes[j, 2] * v2) * inv_d
            f *= max(cos, 0.0) ** mu[j]
        l[j, 0], l[j, 1], l[j, 2] = v0 * f, v1 * f, v2 * f


@inline
def _censored(col, i, isc, sat, band, B, theta, k, a):
    """Whether pixel ``col`` has a clipped observation (``i >= sat``) that the fitted model ``theta`` of the basis
    ``B (a, k)`` (every observation) leaves more than ``band`` (fraction of the RMS) above: a clipped lobe the
    isotropic model does not reach."""
    for j in range(k):
        if i[j, col] >= sat:
            model = 0.0
            for q in range(a):
                model += B[q, j] * theta[q]
            if i[j, col] * isc - model > band:
                return True
    return False


@inline
def _excess_spread(col, i, isc, l, u, h, e, gx, gy, gz, p):
    """``(E1, E1_iso)``: how one-sided the excess over the start ``g`` is around the optical axis, and the least an
    isotropic lobe at the start's normal can be.

    ``E1 = |sum_j x_j u_j,xy| / sum_j x_j |u_j,xy|`` for the excess ``x_j = max(y_j - l_j . g / s, 0)`` (1: from
    one side, as an isotropic lobe of a tilted normal; near 0: spread around the optical axis). ``E1_iso`` is the
    same for the weights ``e_j [n.u_j > 0] (n.h_j)^p`` of the broadest lobe ``p`` of the dictionary at the start's
    unit normal ``n``: every non-negative sum of the dictionary's lobes there is at least as one-sided (their
    planar sums point the same way), so an excess below it is no isotropic lobe.
    """
    rho = math.sqrt(gx * gx + gy * gy + gz * gz)
    n0, n1, n2 = gx / rho, gy / rho, gz / rho
    sx = sy = den = ix = iy = iden = 0.0
    for j in range(l.shape[0]):
        ex = max((i[j, col] - (l[j, 0] * gx + l[j, 1] * gy + l[j, 2] * gz)) * isc, 0.0)
        rxy = math.sqrt(u[0, j] * u[0, j] + u[1, j] * u[1, j])
        sx += ex * u[0, j]
        sy += ex * u[1, j]
        den += ex * rxy
        if n0 * u[0, j] + n1 * u[1, j] + n2 * u[2, j] > 0:
            wv = e[j] * max(n0 * h[0, j] + n1 * h[1, j] + n2 * h[2, j], 0.0) ** p
            ix += wv * u[0, j]
            iy += wv * u[1, j]
            iden += wv * rxy
    return math.sqrt(sx * sx + sy * sy) / max(den, 1e-30), math.sqrt(ix * ix + iy * iy) / max(iden, 1e-30)


@inline
def _plain_fit(col, i, l, gx, gy, gz):
    """The plain least-squares ``g`` of pixel ``col`` over all its observations (``(gx, gy, gz)`` if singular)."""
    a0 = a1 = a2 = a3 = a4 = a5 = b0 = b1 = b2 = 0.0
    for j in range(l.shape[0]):
        l0, l1, l2, yj = l[j, 0], l[j, 1], l[j, 2], np.float64(i[j, col])
        a0 += l0 * l0
        a1 += l0 * l1
        a2 += l0 * l2
        a3 += l1 * l1
        a4 += l1 * l2
        a5 += l2 * l2
        b0 += l0 * yj
        b1 += l1 * yj
        b2 += l2 * yj
    inv = sym3_inverse(a0, a1, a2, a3, a4, a5)
    if not inv[0]:
        return gx, gy, gz
    return sym3_apply(inv[1:], b0, b1, b2)


@inline
def _scratch(k, a):
    """The per-pixel scratch arrays of a block call (allocated once, reused for every pixel)."""
    return (np.empty(k), np.empty(k, np.bool_), np.empty((3, k)), np.empty((3, k)), np.empty(k), np.empty((2, 3)),
            np.empty((2, a)), np.empty((2, a, k)), np.empty((2, k)), np.empty((2, k)), np.empty((2, a, a)),
            np.empty((2, k)), np.empty((2, 9)), np.empty(k), np.empty(a), np.empty(a, np.bool_), np.empty(a, np.bool_),
            np.empty(a), np.zeros((a, a)), np.empty((3, a)), np.empty((a, 3)), np.empty(a), np.empty((14, k)))


@inline
def _refine_pixel(col, i, s, g0, valid, l, u, h, e, tp, tc, ip, lg, has_amb, opts, ws, out_g, conf, resid, iters,
                  conv, share, outcome):
    """:func:`algorithms.normals.gloss.refine` of the pixel ``col``: the start's Lambertian score, then the lobe
    fit on the pixel's usable observations (gathered first) where it has enough of them; writes its outputs.

    The censored-lobe rule (``opts`` ``misfit`` > 0): a fit whose kept residuals' RMS exceeds ``misfit`` and that
    leaves a clipped observation more than ``outlier_band`` above the model (:func:`_censored`) is replaced by a
    Lambertian normal: the plain fit of every observation (:func:`_plain_fit`) where the excess over the start
    is spread around the axis beyond what an isotropic lobe could be (:func:`_excess_spread`), else the start;
    ``outcome`` :data:`CENSORED`.
    """
    y, usable, uc, hc, ec, ns, ths, Bs, cls, xs, Gs, rs, sys, w, c, act, bad, z, L, C, X, cv, V = ws
    k, a = i.shape[0], tp.shape[0]
    shadow, sat, thr, spread, per = opts[1], opts[3], opts[4], opts[12], opts[13]
    iters[col], share[col], outcome[col] = 0, 0.0, KEPT
    if not valid[col]:
        out_g[col, 0] = out_g[col, 1] = out_g[col, 2] = 0.0
        conf[col], resid[col], conv[col] = 0.0, 0.0, False
        return
    sc = np.float64(s[col])
    isc = 1.0 / sc
    gx, gy, gz = np.float64(g0[0, col]), np.float64(g0[1, col]), np.float64(g0[2, col])
    m, inl, rr = np.int64(0), 0, 0.0  # m not a literal 0 (see _fit)
    for j in range(k):
        yj = i[j, col] * isc
        usable[j] = yj >= shadow and i[j, col] < sat
        if usable[j]:  # gathered: the fit runs on the usable observations only
            y[m], ec[m] = yj, e[j]
            for d in range(3):
                uc[d, m], hc[d, m] = u[d, j], h[d, j]
            m += 1
            rj = yj - (l[j, 0] * gx + l[j, 1] * gy + l[j, 2] * gz) * isc  # the start, scored as a Lambertian fit
            inl += abs(rj) <= thr
            rr += rj * rj
    out_g[col, 0], out_g[col, 1], out_g[col, 2] = gx, gy, gz
    conf[col], resid[col], conv[col] = inl / k, math.sqrt(rr / max(m, 1)) * sc, True
    rho = math.sqrt(gx * gx + gy * gy + gz * gz)
    if m < per * (a + 2 - has_amb) or not rho > 0:  # too few observations for the lobes: the start stays
        return
    amb = 0.0
    if has_amb and m >= per * (a + 2) and _ambient_spread(uc, m) >= spread:
        amb = 1.0
    ns[0, 0], ns[0, 1], ns[0, 2] = gx / rho, gy / rho, gz / rho  # the start
    cur, cost, its, done = _fit(y, uc, hc, ec, m, tp, tc, ip, lg, amb, opts, ns, ths, Bs, cls, xs, Gs, rs, sys, w,
                                c, act, bad, z, L, C, X, cv, V)
    inl, wsum = 0, 0.0
    for j in range(m):
        inl += abs(rs[cur, j]) <= thr
        wsum += w[j]
    theta0 = ths[cur, 0]
    scale = max(theta0, 1e-6) * sc  # a pure lobe keeps its normal
    for d in range(3):
        out_g[col, d] = ns[cur, d] * scale
    conf[col], resid[col] = inl / k, math.sqrt(cost / max(wsum, 1.0)) * sc
    iters[col], conv[col], outcome[col] = its, done, FITTED
    misfit = opts[14]
    rule = misfit > 0 and math.sqrt(cost / max(wsum, 1.0)) > misfit
    if not (rule or opts[16] != 0):  # neither the lobe share nor the rule asked for: done
        return
    _basis(ns[cur], u, h, e, k, tp, tc, ip, lg, amb, Bs[1 - cur], cls[1 - cur], xs[1 - cur], V)  # every observation
    if opts[16] != 0:
        b0sum, total = 0.0, 0.0
        for j in range(k):
            b0sum += Bs[1 - cur, 0, j]
            for q in range(a):
                total += Bs[1 - cur, q, j] * ths[cur, q]
        share[col] = 1 - b0sum * theta0 / max(total, 1e-30) if total > 0 else 0.0
    if rule and _censored(col, i, isc, sat, opts[2], Bs[1 - cur], ths[cur], k, a):
        # a clipped lobe the isotropic model neither fits nor reaches: Lambertian, from the start or plain
        e1, e1_iso = _excess_spread(col, i, isc, l, u, h, e, gx, gy, gz, opts[15])
        if e1 < e1_iso:  # spread around the axis (an anisotropic lobe): the plain fit of every observation
            gx, gy, gz = _plain_fit(col, i, l, gx, gy, gz)
        inl, rr = 0, 0.0
        for j in range(k):
            if usable[j]:
                rj = (i[j, col] - (l[j, 0] * gx + l[j, 1] * gy + l[j, 2] * gz)) * isc
                inl += abs(rj) <= thr
                rr += rj * rj
        out_g[col, 0], out_g[col, 1], out_g[col, 2] = gx, gy, gz
        conf[col], resid[col], share[col], outcome[col] = inl / k, math.sqrt(rr / max(m, 1)) * sc, 0.0, CENSORED


@njit(cache=True, nogil=True, error_model="numpy")
def refit_block(i, s, g0, valid, lv, pos, scale, mu, axes, px, py, wd, tp, tc, ip, lg, has_amb, opts, out_g, conf,
                resid, iters, conv, share, outcome):
    """The refit of a block: ``i (k, n)`` intensities, ``s (n,)`` their RMS, ``g0 (3, n)`` the start's scaled normals,
    ``valid (n,)``; the outputs are ``(n, ...)``.

    Distant lights (``pos`` empty): ``lv (k, 3)``, shared by the pixels. Near-field LEDs (``lv`` empty): positions
    ``pos (k, 3)`` mm from the optical centre, ``scale`` = intensity x working distance^2, ``mu``, ``axes``; pixel
    ``col`` sees the part point ``(px[col], py[col], -wd)`` mm and gets its own light vectors. One entry point for
    both (one compilation of the per-pixel fit, not two).
    """
    k, a = i.shape[0], tp.shape[0]
    near = pos.shape[0] > 0
    l, u, h, e = np.empty((k, 3)), np.empty((3, k)), np.empty((3, k)), np.empty(k)
    if not near:
        for j in range(k):
            for d in range(3):
                l[j, d] = lv[j, d]
        _directions(l, u, h, e)
    ws = _scratch(k, a)
    for col in range(i.shape[1]):
        if near:
            _near_lights(pos, scale, mu, axes, px[col], py[col], wd, l)
            _directions(l, u, h, e)
        _refine_pixel(col, i, s, g0, valid, l, u, h, e, tp, tc, ip, lg, has_amb, opts, ws, out_g, conf, resid,
                      iters, conv, share, outcome)


def integer_powers(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a,)`` int64 exponents for the kernels' lobe powers ``x^p``: ``p`` where it is an integer up to 4096 (a
    product of squarings of ``x``), else -1 (``exp(p log x)``); and their log2 where they are powers of two (one
    squaring), else -1."""
    p = np.asarray(p, np.float64)
    ip = np.where((p == np.round(p)) & (p >= 0) & (p <= 4096), np.round(p), -1).astype(np.int64)
    pow2 = (ip > 0) & ((ip & (ip - 1)) == 0)
    return ip, np.where(pow2, np.log2(np.maximum(ip, 1)).round(), -1).astype(np.int64)
