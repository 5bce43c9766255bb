"""Compiled per-pixel kernels of ``robust``'s gated fit and ``auto``'s tests (numba, issue #10).

Each kernel runs over one block of pixels inside compiled code. A tile of
:data:`TILE` pixels is first copied from the ``(k, n)`` block into a
``(TILE, k)`` float64 buffer (read pixel by pixel from the ``(k, n)`` rows,
a pixel's ``k`` addresses, multiples of 4 KiB apart, share one cache set and
each observation missed the caches); then each pixel's steps run on its
``k`` contiguous observations, in cache:

1. **plain least squares** ``g = (L^T L)^-1 L^T i`` (the pixel's 3 x 3
   normal equations; one inverse per block for distant lights), its
   residuals' largest magnitude, the darkest observation and the exact
   residual sum of squares;
2. **the gate**: where every observation is lit (above ``shadow_threshold``
   x the pixel's RMS ``s``) and within the narrowest band of the schedule
   (``tau_last |g| mean|l|``), no trimmed pass would drop one: the plain fit
   is the result;
3. otherwise the **trimmed start** (shadows and observations above
   ``highlight_threshold`` x ``s`` left out) and the **annealed passes**
   (inliers within ``tau_t |g| mean|l|`` of the previous fit; a pass left
   with fewer than ``min_observations`` inliers, or singular, keeps the
   previous fit);
4. (``auto``) **the tests** at the robust normal: the one-lobe fit
   ``i_j = l_j . g + c e_j (n.h_j)^8`` in closed form (Schur complement of
   the 3 x 3 Lambertian system) with its z-score, the clipping shift and the
   residual evidence; then the flags and, for the pixels that take it,
   **the linear dictionary correction** (the lobes ``e_j [n.u_j > 0]
   (n.h_j)^p_q`` held at the robust normal, NNLS on their coefficients).

Every loop over a pixel's observations is branch-free (0 / 1 weights), so
it vectorises; the kernels allow the compiler to reassociate sums and fuse
multiply-adds (``fastmath={"reassoc", "contract"}``: no assumption about
NaN or infinities), the only change from a strict evaluation order, at
float64 rounding. The algorithm is the one documented in ``robust.py`` and
``auto.py`` (docs/solvers.md); the sums are float64 where the numpy code
these kernels replace summed in float32, so the normals agree with it to
float32 rounding. Light vectors come as ``(3, k, m)`` planes: ``m = 1`` for
distant lights (shared), ``m = n`` for near-field ones (per pixel).
"""

from __future__ import annotations

import math

import numpy as np

from algorithms.normals._kernels import angle_deg, entry, jit, nnls, outer_sums, sym3_apply, sym3_inverse, vjit

#: stands in for shadowed observations in the trimmed passes: it fails every inlier test
DARK = 1e30

#: a pixel whose last pass moved its normal by less than this (radians) counts as converged
STABLE_STEP = 1.7e-3

#: residual level (fraction of the pixel's RMS) below which a positive residual is noise, for the residual test
EVIDENCE_FLOOR = 0.02

#: Tikhonov weight of the linear correction's lobe coefficients, relative to each lobe's energy (as ``gloss.RIDGE``)
RIDGE = 1e-6

#: the per-pixel outcome codes of :func:`auto_block`
ROBUST, MILD, LINEAR, REFIT = 0, 1, 2, 3

#: pixels per tile of the (TILE, k) copy
TILE = 64


@jit
def _load_tile(i, planes, shared, p0, m, Y, LT):
    """Pixels ``p0 .. p0 + m`` of ``i (k, n)`` into ``Y (TILE, k)``; near-field, their lights into rows 0-2 of the light
    packs ``LT (TILE, 6, k)``."""
    k = Y.shape[1]
    for j in range(k):
        src = i[j, p0:p0 + m]
        for t in range(m):
            Y[t, j] = src[t]
    if not shared:
        for c in range(3):
            for j in range(k):
                src = planes[c, j, p0:p0 + m]
                for t in range(m):
                    LT[t, c, j] = src[t]


@jit
def _light_terms(P):
    """Rows 3-5 of a pixel's light pack ``P (6, k)`` from its light vectors (rows 0-2): the lengths ``e`` and the
    half-vector factors ``al``, ``be`` with ``n.h_j = al_j (n . l_j) + be_j n_z`` (view ``+z``). Returns ``(ok,
    inverse of sum l l^T (6-tuple), mean length)``."""
    x, y, z, e, al, be = P[0], P[1], P[2], P[3], P[4], P[5]
    tot = 0.0
    for j in range(x.size):
        ej = math.sqrt(x[j] * x[j] + y[j] * y[j] + z[j] * z[j])
        h = 1.0 / math.sqrt(max(2.0 + 2.0 * z[j] / max(ej, 1e-30), 1e-30))
        e[j], be[j], al[j] = ej, h, h / max(ej, 1e-30)
        tot += ej
    a0, a1, a2, a3, a4, a5 = outer_sums(x, y, z, x.size)
    r = sym3_inverse(a0, a1, a2, a3, a4, a5)
    return r[0], (r[1], r[2], r[3], r[4], r[5], r[6]), tot / x.size


#: nine zero sums: the upper triangle of ``sum w l l^T`` and ``sum w y l``
_ZERO9 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@vjit
def _lsq_terms(m, wt, x, u, z, v):
    """The nine sums ``m`` (:data:`_ZERO9`) plus one observation ``v`` with light ``(x, u, z)`` and weight ``wt``."""
    wx, wu, wz, wv = wt * x, wt * u, wt * z, wt * v
    return (m[0] + wx * x, m[1] + wx * u, m[2] + wx * z, m[3] + wu * u, m[4] + wu * z, m[5] + wz * z,
            m[6] + wv * x, m[7] + wv * u, m[8] + wv * z)


@vjit
def _lsq_solve(m):
    """``ok, g0, g1, g2, A^-1 (6-tuple)`` of the nine sums ``m`` (zero where singular)."""
    r = sym3_inverse(m[0], m[1], m[2], m[3], m[4], m[5])
    inv = (r[1], r[2], r[3], r[4], r[5], r[6])
    g = sym3_apply(inv, m[6], m[7], m[8])
    return r[0], g[0], g[1], g[2], inv


@vjit
def _solved(m, wii, cnt):
    """``ok, g0, g1, g2, count, rsq`` of weighted sums: ``rsq = sum w (y - l.g)^2 = sum w y^2 - g.b`` (at least 0)."""
    ok, g0, g1, g2, _ = _lsq_solve(m)
    return ok, g0, g1, g2, cnt, max(wii - (g0 * m[6] + g1 * m[7] + g2 * m[8]), 0.0)


@vjit
def _band_fit(iz, l, g0, g1, g2, band):
    """Least squares of one pixel on its observations within ``band`` of ``l . g`` (:func:`_solved`'s tuple)."""
    x, u, z = l[0], l[1], l[2]
    m, wii, cnt = _ZERO9, 0.0, 0.0
    for j in range(iz.size):
        v = iz[j]
        wt = 1.0 if abs(v - (x[j] * g0 + u[j] * g1 + z[j] * g2)) <= band else 0.0
        m = _lsq_terms(m, wt, x[j], u[j], z[j], v)
        wii += wt * v * v  # (0 x the shadows' stand-in is 0)
        cnt += wt
    return _solved(m, wii, cnt)


@vjit
def _start_fit(y, l, lo, hi, iz):
    """The trimmed start of one pixel: ``iz`` = ``y`` with the shadows (``<= lo``) at :data:`DARK`, and the least
    squares on the observations below ``hi`` (:func:`_solved`'s tuple)."""
    x, u, z = l[0], l[1], l[2]
    m, wii, cnt = _ZERO9, 0.0, 0.0
    for j in range(y.size):
        v = DARK if y[j] <= lo else y[j]
        iz[j] = v
        wt = 1.0 if v < hi else 0.0
        m = _lsq_terms(m, wt, x[j], u[j], z[j], v)
        wii += wt * v * v
        cnt += wt
    return _solved(m, wii, cnt)


@jit
def _trimmed(y, l, s, lbar, sched, shadow, highlight, min_obs, iz):
    """The trimmed start and annealed passes of one pixel: ``ok, g0, g1, g2, count, rsq, stable``."""
    ok, g0, g1, g2, cnt, rsq = _start_fit(y, l, shadow * s, highlight * s, iz)
    if cnt < min_obs:  # too few observations in the band: start from all of them
        ok, g0, g1, g2, cnt, rsq = _band_fit(y, l, 0.0, 0.0, 0.0, np.inf)
    stable = False
    for t in range(sched.size):
        ok2, h0, h1, h2, cnt2, rsq2 = _band_fit(iz, l, g0, g1, g2, sched[t] * math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
                                                * lbar)
        bad = not ok2 or cnt2 < min_obs
        if t == sched.size - 1:
            d0, d1, d2 = h0 - g0, h1 - g1, h2 - g2
            step = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2) / max(h0 * h0 + h1 * h1 + h2 * h2, 1e-30))
            stable = bad or step < STABLE_STEP
        if not bad:
            ok, g0, g1, g2, cnt, rsq = ok2, h0, h1, h2, cnt2, rsq2
    return ok, g0, g1, g2, cnt, rsq, stable


@vjit
def _fit(y, l, s, lbar, inv, inv_ok, sched, shadow, highlight, min_obs, iz):
    """``robust``'s gated fit of one pixel: ``ok, g0, g1, g2, count, rsq, stable, easy, (b0, b1, b2)``.

    ``inv`` (the upper triangle of ``(L^T L)^-1``, ``inv_ok``) is the
    block's for distant lights, the pixel's for near-field ones; ``easy``:
    the gate kept the plain fit, whose ``b = L^T y`` is returned.
    """
    x, u, z = l[0], l[1], l[2]
    b0 = b1 = b2 = 0.0
    for j in range(y.size):
        b0 += y[j] * x[j]
        b1 += y[j] * u[j]
        b2 += y[j] * z[j]
    g0, g1, g2 = sym3_apply(inv, b0, b1, b2)
    rabs, imin, rr = 0.0, np.inf, 0.0
    for j in range(y.size):
        r = y[j] - (x[j] * g0 + u[j] * g1 + z[j] * g2)
        rabs = max(rabs, abs(r))
        imin = min(imin, y[j])
        rr += r * r
    rho = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) * lbar
    if inv_ok and imin > shadow * s and rabs <= sched[sched.size - 1] * rho:
        # the gate: every pass would keep every observation
        return True, g0, g1, g2, float(y.size), rr, True, True, (b0, b1, b2)
    ok, g0, g1, g2, cnt, rsq, stable = _trimmed(y, l, s, lbar, sched, shadow, highlight, min_obs, iz)
    return ok, g0, g1, g2, cnt, rsq, stable, False, (b0, b1, b2)


@vjit
def _rms(y):
    ss = 0.0
    for j in range(y.size):
        ss += y[j] * y[j]
    return math.sqrt(ss / y.size)


@jit
def _buffers(planes, k, n):
    """Per-block scratch: the tiles ``Y (TILE, k)`` and ``LT (TILE, 6, k)``, the shared lights' pack ``P (6, k)``
    (rows ``x, y, z, e, al, be``: :func:`_light_terms`) with its inverse and mean length, and ``iz``."""
    m = max(1, min(n, TILE))
    Y, LT, P = np.empty((m, k)), np.empty((m, 6, k)), np.empty((6, k))
    for c in range(3):
        for j in range(k):
            P[c, j] = planes[c, j, 0]
    inv_ok, inv, lbar = _light_terms(P)
    return Y, LT, P, np.empty(k), inv_ok, inv, lbar


@vjit
def _next(i, planes, shared, p, Y, LT, l, inv_ok, inv, lbar):
    """Pixel ``p`` of the block (a new tile is loaded at every :data:`TILE`-th): its observations ``y``, its light
    pack ``l`` with ``inv_ok``, ``inv``, ``lbar`` (near-field: its own; distant: those given) and its RMS ``s``."""
    t = p % TILE
    if t == 0:
        _load_tile(i, planes, shared, p, min(TILE, i.shape[1] - p), Y, LT)
    y = Y[t]
    if not shared:
        l = LT[t]
        inv_ok, inv, lbar = _light_terms(l)
    return y, l, inv_ok, inv, lbar, _rms(y)


#: the entry points' signatures: one compilation each, for contiguous blocks and strided views of the stack alike
_ROBUST_SIG = "void(f4[:, :], f4[:, :, ::1], b1, f8[::1], f8, f8, f8, f4[:, ::1], f4[::1], f4[::1], b1[::1])"
_AUTO_SIG = ("void(f4[:, :], f4[:, :, ::1], b1, f8, f8, f8, f8, f8, f8, f8[::1], b1, f8[::1], f4[:, ::1], f4[::1], "
             "f4[::1], i1[::1], f4[:, ::1])")


@entry(_ROBUST_SIG)
def robust_block(i, planes, shared, sched, shadow, highlight, min_obs, g_out, conf, resid, stable_out):
    """``robust`` on one block: ``i (k, n)`` float32 intensities, ``planes (3, k, 1 or n)`` lights (``shared``: 1).

    Writes ``g_out (n, 3)`` (zero where the pixel is dark or its fit
    singular), ``conf`` (inlier fraction), ``resid`` (RMS inlier residual)
    and ``stable_out`` (the last pass moved ``g`` by less than
    :data:`STABLE_STEP`, or the gate kept the plain fit).
    """
    k, n = i.shape
    Y, LT, l, iz, inv_ok, inv, lbar = _buffers(planes, k, n)
    for p in range(n):
        y, l, inv_ok, inv, lbar, s = _next(i, planes, shared, p, Y, LT, l, inv_ok, inv, lbar)
        ok, g0, g1, g2, cnt, rsq, stable, _, _ = _fit(y, l, s, lbar, inv, inv_ok, sched, shadow, highlight, min_obs,
                                                      iz)
        valid = s > 0 and ok
        g_out[p, 0], g_out[p, 1], g_out[p, 2] = (g0, g1, g2) if valid else (0.0, 0.0, 0.0)
        conf[p] = cnt / k if valid else 0.0
        resid[p] = math.sqrt(rsq / max(cnt, 1.0)) if valid else 0.0
        stable_out[p] = stable and valid


@vjit
def _lobe(al, be, e, f, irho, nz):
    """``e max(n.h, 0)^8`` of one light from ``f = l . g``, ``1 / |g|`` and ``n_z`` (:func:`_light_terms`)."""
    nh = max(al * f * irho + be * nz, 0.0)
    nh *= nh
    nh *= nh
    nh *= nh
    return nh * e


@jit
def _lobe_test(y, l, s, g0, g1, g2, shadow, sat, band, z_min, min_count, lobe_obs):
    """``auto``'s tests at the robust fit ``g`` of one pixel (light pack ``l``): ``lobe, clip, evidence, c0, c1, c2``.

    The weights keep the lit (at least ``shadow`` x ``s``), unclipped (below
    ``sat``) observations within ``band`` x ``s`` of the fit and predicted
    lit; the lobe image is ``B_j = e_j max(n.h_j, 0)^8``; then
    :func:`_shifts`.
    """
    x, u, z, e, al, be = l[0], l[1], l[2], l[3], l[4], l[5]
    rho = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-30)
    nz, irho = g2 / rho, 1.0 / rho
    lo, floor, wide = shadow * s, EVIDENCE_FLOOR * s, band * s
    m, c0, c1, c2 = _ZERO9, 0.0, 0.0, 0.0
    d = ee = wii = cnt = clipped = num = den = above = 0.0
    for j in range(y.size):
        v = y[j]
        f = x[j] * g0 + u[j] * g1 + z[j] * g2
        lit = 1.0 if (v >= lo) & (v < sat) else 0.0  # (& not and: no branch, the loop vectorises)
        r = v - f
        top = max(r - floor, 0.0) * lit
        clipped += 1.0 if v >= sat else 0.0
        num += top
        above += 1.0 if top > 0 else 0.0
        den += v * lit
        wt = lit if (abs(r) <= wide) & (f > 0) else 0.0
        B = _lobe(al[j], be[j], e[j], f, irho, nz) * wt
        m = _lsq_terms(m, wt, x[j], u[j], z[j], v)
        c0 += B * x[j]
        c1 += B * u[j]
        c2 += B * z[j]
        d += B * B
        ee += B * v
        wii += wt * v * v
        cnt += wt
    ok, h0, h1, h2, inv = _lsq_solve(m)  # the Lambertian fit on the test's observations
    return _shifts(ok, inv, (m[6], m[7], m[8]), (h0, h1, h2), (c0, c1, c2), d, ee, wii, cnt, clipped, num, den,
                   above, (g0, g1, g2), z_min, min_count, lobe_obs)


@vjit
def _unit_test(y, l, s, g0, g1, g2, inv, b, sat, band, z_min, min_count, lobe_obs):
    """:func:`_lobe_test` of a pixel the gate kept (``b = L^T y``, ``inv = (L^T L)^-1``), or None.

    Where in addition every observation is within ``band`` x ``s`` of the
    fit, predicted lit and unclipped, every weight of the test is 1: its
    ``A`` and ``b`` are the plain fit's, ``A^-1 b = g``, and only the lobe's
    moments are summed. Returns ``(False, ...)`` where a weight is not 1.
    """
    x, u, z, e, al, be = l[0], l[1], l[2], l[3], l[4], l[5]
    rho = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-30)
    nz, irho = g2 / rho, 1.0 / rho
    floor, wide = EVIDENCE_FLOOR * s, band * s
    c0 = c1 = c2 = d = ee = wii = num = den = above = out = 0.0
    for j in range(y.size):
        v = y[j]
        f = x[j] * g0 + u[j] * g1 + z[j] * g2
        r = v - f
        out += 1.0 if (abs(r) > wide) | (f <= 0) | (v >= sat) else 0.0
        top = max(r - floor, 0.0)
        num += top
        above += 1.0 if top > 0 else 0.0
        den += v
        B = _lobe(al[j], be[j], e[j], f, irho, nz)
        c0 += B * x[j]
        c1 += B * u[j]
        c2 += B * z[j]
        d += B * B
        ee += B * v
        wii += v * v
    tests = _shifts(True, inv, b, (g0, g1, g2), (c0, c1, c2), d, ee, wii, float(y.size), 0.0, num, den, above,
                    (g0, g1, g2), z_min, min_count, lobe_obs)
    return out == 0, tests


@vjit
def _shifts(ok, inv, b, h, c, d, ee, wii, cnt, clipped, num, den, above, g, z_min, min_count, lobe_obs):
    """The tests' closed form from the moments: ``lobe, clip, evidence, c0, c1, c2``.

    ``inv = A^-1``, ``h = A^-1 b``, ``c = C = sum w B l``, ``d = sum w B^2``,
    ``ee = sum w B i``: the least-squares fit of ``i_j = l_j . g' + c B_j``
    is ``q = A^-1 C``, ``c = (e - C . h) / (d - C . q)``, ``g' = h - c q``.
    The lobe shift is the angle between ``g'`` and ``h`` where ``c > 0``
    exceeds ``z_min`` standard errors (``sigma^2`` from the pixel's own
    residuals) on at least ``min_count`` observations; the clipping shift
    the angle between ``g`` and ``h`` on pixels with clipped observations;
    the evidence ``num / den`` on pixels with at least ``lobe_obs``
    observations above the floor. The corrected ``c`` is ``g'`` where the
    lobe is significant, else ``g``.
    """
    q0, q1, q2 = sym3_apply(inv, c[0], c[1], c[2])
    schur = d - (c[0] * q0 + c[1] * q1 + c[2] * q2)
    good = ok and schur > 1e-12 * max(d, 1e-300) and cnt >= min_count
    if not good:
        schur = 1.0
    coef = (ee - (c[0] * h[0] + c[1] * h[1] + c[2] * h[2])) / schur
    k0, k1, k2 = h[0] - coef * q0, h[1] - coef * q1, h[2] - coef * q2
    rss = max(wii - (k0 * b[0] + k1 * b[1] + k2 * b[2]) - coef * ee, 0.0)
    se = math.sqrt(rss / max(cnt - 4.0, 1.0) / schur)
    good = good and coef > 0 and coef > z_min * se
    lobe = angle_deg(h[0], h[1], h[2], k0, k1, k2) if good else 0.0
    clip = angle_deg(g[0], g[1], g[2], h[0], h[1], h[2]) if ok and cnt >= min_count and clipped > 0 else 0.0
    evidence = num / max(den, 1e-30) if above >= lobe_obs else 0.0
    if good:
        return lobe, clip, evidence, k0, k1, k2
    return lobe, clip, evidence, g[0], g[1], g[2]


@jit
def _linear(y, l, s, g0, g1, g2, shadow, sat, band, exps, B, G, c, x, act, bad, z, L, Q, C):
    """The linear dictionary correction of one pixel (light pack ``l``): ``ok, g'0, g'1, g'2``.

    The least-squares fit of ``i_j = l_j . g' + sum_q c_q B_qj``, ``c >= 0``,
    with the lobe images ``B_q = e_j [n.u_j > 0] (n.h_j)^p_q`` (``p_q =
    exps``) at the robust normal ``n = g / |g|``, on the test's observations
    (:func:`_lobe_test`'s weights). ``g'`` is solved out (Schur complement
    of the 3 x 3 Lambertian system), the coefficients by :func:`nnls` on the
    Schur complement (a tiny ridge of :data:`RIDGE` x each lobe's energy).
    ``B (m, k)``, ``G (m, m)``, ``c``, ``x``, ``act``, ``bad``, ``z`` ``(m,)``,
    ``L (m, m)``, ``Q`` and ``C`` ``(m, 3)`` are scratch.
    """
    k, m = y.size, exps.size
    lx, ly, lz, e, al, be = l[0], l[1], l[2], l[3], l[4], l[5]
    rho = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-30)
    nz, irho = g2 / rho, 1.0 / rho
    lo, wide = shadow * s, band * s
    mm = _ZERO9
    for j in range(k):
        v = y[j]
        f = lx[j] * g0 + ly[j] * g1 + lz[j] * g2
        wt = 1.0 if (v >= lo) & (v < sat) & (f > 0) & (abs(v - f) <= wide) else 0.0
        lnh = math.log(min(max(al[j] * f * irho + be[j] * nz, 1e-6), 1.0))
        for q in range(m):
            B[q, j] = e[j] * math.exp(exps[q] * lnh) * wt
        mm = _lsq_terms(mm, wt, lx[j], ly[j], lz[j], v)
    ok, h0, h1, h2, inv = _lsq_solve(mm)
    for q in range(m):
        bq = B[q]
        s0 = s1 = s2 = t = 0.0
        for j in range(k):
            s0 += bq[j] * lx[j]
            s1 += bq[j] * ly[j]
            s2 += bq[j] * lz[j]
            t += bq[j] * y[j]
        C[q, 0], C[q, 1], C[q, 2] = s0, s1, s2
        Q[q, 0], Q[q, 1], Q[q, 2] = sym3_apply(inv, s0, s1, s2)
        c[q] = t - (s0 * h0 + s1 * h1 + s2 * h2)
    for p_ in range(m):
        bp = B[p_]
        for q in range(p_, m):
            bq = B[q]
            t = 0.0
            for j in range(k):
                t += bp[j] * bq[j]
            G[p_, q] = t - (C[p_, 0] * Q[q, 0] + C[p_, 1] * Q[q, 1] + C[p_, 2] * Q[q, 2])
            if q == p_:
                G[q, q] = max(G[q, q], 0.0) + RIDGE * t + 1e-30
            G[q, p_] = G[p_, q]
    nnls(G, c, x, act, bad, z, L)
    for q in range(m):
        h0 -= Q[q, 0] * x[q]
        h1 -= Q[q, 1] * x[q]
        h2 -= Q[q, 2] * x[q]
    good = ok and math.isfinite(h0) and math.isfinite(h1) and math.isfinite(h2) and h0 * h0 + h1 * h1 + h2 * h2 > 0
    return good, h0, h1, h2


@vjit
def _flag(lobe, clip, ev, thresholds, linear):
    """The outcome code of a pixel from its tests (:func:`auto_block`'s ``thresholds``, ``linear``)."""
    shift_t, refit_t, lin_t, clip_t, gloss_t = thresholds[0], thresholds[1], thresholds[2], thresholds[3], thresholds[4]
    residual_hit = gloss_t < 1 and ev > gloss_t
    if not (lobe > max(shift_t, refit_t) or clip > clip_t or residual_hit):
        return MILD if lobe > shift_t else ROBUST  # MILD: the one-lobe fit's correction suffices
    if linear and lobe <= lin_t and not residual_hit:
        return LINEAR
    return REFIT


@entry(_AUTO_SIG)
def auto_block(i, planes, shared, shadow, sat, band, z_min, min_count, lobe_obs, thresholds, linear, exps,
               g_out, conf, resid, code, tests):
    """``auto``'s robust fit, tests, flags and linear correction on one block.

    ``i (k, n)``, ``planes (3, k, 1 or n)`` as :func:`robust_block` (the
    robust fit uses the default schedule (0.2, 0.05), highlight level 1.3,
    4 observations). ``thresholds = (shift, refit, linear, clip, gloss)``
    (deg, deg, deg, deg, evidence; ``gloss >= 1``: the residual test is
    off); ``linear``: the linear correction is on (the lights separate the
    lobes). Writes ``g_out (n, 3)`` (the robust fit, the one-lobe corrected
    fit of the pixels coded :data:`MILD`, the linear correction of those
    coded :data:`LINEAR`; zero where invalid), ``conf``, ``resid`` (the
    robust fit's), ``code (n,)`` (:data:`ROBUST`, :data:`MILD`,
    :data:`LINEAR`, or :data:`REFIT`: the pixel needs the sum-of-lobes
    refit) and ``tests (n, 3)`` (lobe shift, clipping shift, evidence).
    """
    k, n = i.shape
    sched = np.array([0.2, 0.05])
    Y, LT, l, iz, inv_ok, inv, lbar = _buffers(planes, k, n)
    nq = exps.size
    B, G, L, Q, C = np.empty((nq, k)), np.empty((nq, nq)), np.empty((nq, nq)), np.empty((nq, 3)), np.empty((nq, 3))
    cq, xq, zq, act, bad = np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq, np.bool_), np.empty(nq, np.bool_)
    for p in range(n):
        y, l, inv_ok, inv, lbar, s = _next(i, planes, shared, p, Y, LT, l, inv_ok, inv, lbar)
        lit = s > 0
        if not lit:
            s = 1.0
        ok, g0, g1, g2, cnt, rsq, _, easy, b = _fit(y, l, s, lbar, inv, inv_ok, sched, shadow, 1.3, 4.0, iz)
        code[p] = ROBUST
        tests[p, 0] = tests[p, 1] = tests[p, 2] = 0.0
        if not (lit and ok and g0 * g0 + g1 * g1 + g2 * g2 > 0):
            g_out[p, 0] = g_out[p, 1] = g_out[p, 2] = conf[p] = resid[p] = 0.0
            continue
        conf[p] = cnt / k
        resid[p] = math.sqrt(rsq / max(cnt, 1.0))
        if easy:  # every weight of the test may be 1: the short form
            unit, found = _unit_test(y, l, s, g0, g1, g2, inv, b, sat, band, z_min, min_count, lobe_obs)
            if not unit:
                found = _lobe_test(y, l, s, g0, g1, g2, shadow, sat, band, z_min, min_count, lobe_obs)
        else:
            found = _lobe_test(y, l, s, g0, g1, g2, shadow, sat, band, z_min, min_count, lobe_obs)
        lobe, clip, ev, k0, k1, k2 = found
        tests[p, 0], tests[p, 1], tests[p, 2] = lobe, clip, ev
        code[p] = _flag(lobe, clip, ev, thresholds, linear)
        if code[p] == MILD:
            g0, g1, g2 = k0, k1, k2
        elif code[p] == LINEAR:
            good, h0, h1, h2 = _linear(y, l, s, g0, g1, g2, shadow, sat, band, exps, B, G, cq, xq, act, bad, zq, L,
                                       Q, C)
            if good:
                g0, g1, g2 = h0, h1, h2
        g_out[p, 0], g_out[p, 1], g_out[p, 2] = g0, g1, g2
