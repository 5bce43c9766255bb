"""Compiled per-pixel kernels of ``robust``'s gated fit and ``auto``'s tests (numba, issue #10).

Each kernel runs over one block of pixels inside compiled code. A tile of
:data:`TILE` pixels is first copied from the ``(k, n)`` block into a
``(TILE, k)`` float64 buffer (read pixel by pixel from the ``(k, n)`` rows,
a pixel's ``k`` addresses, multiples of 4 KiB apart, share one cache set and
each observation missed the caches); then each pixel's steps run on its
``k`` contiguous observations, in cache:

1. **plain least squares** ``g = (L^T L)^-1 L^T i`` (the pixel's 3 x 3
   normal equations; one inverse per block for distant lights), the count
   of its observations in shadow or beyond the narrowest band, the exact
   residual sum of squares and (``auto``) the tests' sums at the plain fit,
   in the same loop;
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

from algorithms.normals._kernels import cjit, cos_angle, entry, jit, nnls_from, outer_sums, sym3_apply, sym3_inverse, vjit

#: stands in for shadowed observations in the trimmed passes: it fails every inlier test
DARK = 1e30

#: a pixel whose last pass moved its normal by less than this (radians) counts as converged
STABLE_STEP = 1.7e-3

#: residual level (fraction of the pixel's RMS) below which a positive residual is noise, for the residual test
EVIDENCE_FLOOR = 0.02

#: Tikhonov weight of the linear correction's lobe coefficients, relative to each lobe's energy (as ``gloss.RIDGE``)
RIDGE = 1e-6

#: the per-pixel outcome codes of :func:`gate_block`
ROBUST, MILD, LINEAR, REFIT = 0, 1, 2, 3

#: pixels per tile of the (TILE, k) copy
TILE = 64

#: the linear correction's lobe values below this are 0 (as the refit's ``TINY``): ``(n.h)^256`` would otherwise reach
#: the subnormal range, where every product costs a microcode assist
TINY = 1e-100


@jit
def _load_tile(i, planes, shared, p0, m, Y, LT):
    """Pixels ``p0 .. p0 + m`` of ``i (k, n)`` into ``Y (TILE, k)``; near-field, their lights into rows 0-2 of the light
    packs ``LT (TILE, 6, k)``."""
    k = Y.shape[1]
    j = 0
    while j + 4 <= k:  # four rows at a time: four neighbouring stores per pixel (a plain row at a time: 1.3x slower)
        s0, s1, s2, s3 = i[j, p0:p0 + m], i[j + 1, p0:p0 + m], i[j + 2, p0:p0 + m], i[j + 3, p0:p0 + m]
        for t in range(m):
            Y[t, j], Y[t, j + 1], Y[t, j + 2], Y[t, j + 3] = s0[t], s1[t], s2[t], s3[t]
        j += 4
    for j in range(j, k):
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


@jit
def _lsq_solve(m, wii, cnt):
    """``ok, g0, g1, g2, count, rsq, A^-1 (6-tuple)`` of weighted sums ``m`` (zero where singular): ``rsq = sum w (y
    - l.g)^2 = sum w y^2 - g.b`` (at least 0)."""
    r = sym3_inverse(m[0], m[1], m[2], m[3], m[4], m[5])
    inv = (r[1], r[2], r[3], r[4], r[5], r[6])
    g0, g1, g2 = sym3_apply(inv, m[6], m[7], m[8])
    return r[0], g0, g1, g2, cnt, max(wii - (g0 * m[6] + g1 * m[7] + g2 * m[8]), 0.0), inv


@vjit
def _pass(y, l, g0, g1, g2, band, lo, hi):
    """One least-squares pass of a pixel's trimmed fit (:func:`_lsq_solve`'s tuple): on the observations ``v_j``
    (``y_j``, or :data:`DARK` for the shadows ``y_j <= lo``) below ``hi`` and within ``band`` of ``l_j . g``.

    The trimmed start is ``g = 0``, ``band = inf``, ``hi`` the highlight
    level; the annealed passes have ``hi = inf`` (the shadows' stand-in
    fails every band).
    """
    x, u, z = l[0], l[1], l[2]
    m, wii, cnt = _ZERO9, 0.0, 0.0
    for j in range(y.size):
        v = DARK if y[j] <= lo else y[j]
        wt = 1.0 if (abs(v - (x[j] * g0 + u[j] * g1 + z[j] * g2)) <= band) & (v < hi) else 0.0
        m = _lsq_terms(m, wt, x[j], u[j], z[j], v)
        wii += wt * v * v  # (0 x the shadows' stand-in is 0)
        cnt += wt
    return _lsq_solve(m, wii, cnt)


@vjit
def _fit(y, l, lbar, inv, inv_ok, sched, shadow, highlight, min_obs, tests, sat, band):
    """``robust``'s gated fit of one pixel: ``ok, g0, g1, g2, count, rsq, stable, easy, (b0, b1, b2), s, ss, mo``
    (``s``: the RMS of its observations ``y``, ``ss = sum y^2``).

    ``inv`` (the upper triangle of ``(L^T L)^-1``, ``inv_ok``) is the
    block's for distant lights, the pixel's for near-field ones; ``easy``:
    the gate kept the plain fit, whose ``b = L^T y`` is returned. Otherwise
    the trimmed start and the annealed passes (a pass left with fewer than
    ``min_obs`` inliers, or singular, keeps the previous fit; a start on
    too few observations starts from the plain fit). With ``tests``
    (``auto``), the plain fit's residual loop also sums ``auto``'s tests at
    the plain fit (:func:`_tests`' short form, saturation ``sat``, ``band``
    x ``s``): ``mo = (c0, c1, c2, d, ee, num, den, above, out)``.
    """
    x, u, z = l[0], l[1], l[2]
    b0 = b1 = b2 = ss = den = 0.0
    for j in range(y.size):
        b0 += y[j] * x[j]
        b1 += y[j] * u[j]
        b2 += y[j] * z[j]
        ss += y[j] * y[j]
        den += y[j]
    s = math.sqrt(ss / y.size)
    p0, p1, p2 = sym3_apply(inv, b0, b1, b2)
    lo, tau = shadow * s, sched[sched.size - 1] * math.sqrt(p0 * p0 + p1 * p1 + p2 * p2) * lbar
    # the gate counts the observations in shadow or beyond the narrowest band: a count vectorises, a running min or
    # max does not (LLVM needs "no NaN" for that; the loops ran 2.8x slower)
    off, rr = 0.0, 0.0
    c0 = c1 = c2 = d = ee = num = above = out = 0.0
    if tests:  # one pass over y: the residuals and the tests' short-form sums (used where the gate keeps this fit)
        e, al, be = l[3], l[4], l[5]
        rho = max(math.sqrt(p0 * p0 + p1 * p1 + p2 * p2), 1e-30)
        nz, irho = p2 / rho, 1.0 / rho
        floor, wide = EVIDENCE_FLOOR * s, band * s
        for j in range(y.size):
            v = y[j]
            f = x[j] * p0 + u[j] * p1 + z[j] * p2
            r = v - f
            off += 1.0 if (abs(r) > tau) | (v <= lo) else 0.0
            rr += r * r
            out += 1.0 if (abs(r) > wide) | (f <= 0) | (v >= sat) else 0.0  # (| not or: no branch, it vectorises)
            top = max(r - floor, 0.0)
            num += top
            above += 1.0 if top > 0 else 0.0
            B = _lobe(al[j], be[j], e[j], f, irho, nz)
            c0 += B * x[j]
            c1 += B * u[j]
            c2 += B * z[j]
            d += B * B
            ee += B * v
    else:
        for j in range(y.size):
            r = y[j] - (x[j] * p0 + u[j] * p1 + z[j] * p2)
            off += 1.0 if (abs(r) > tau) | (y[j] <= lo) else 0.0
            rr += r * r
    b, mo = (b0, b1, b2), (c0, c1, c2, d, ee, num, den, above, out)
    if inv_ok and off == 0:
        # the gate: every pass would keep every observation
        return True, p0, p1, p2, float(y.size), rr, True, True, b, s, ss, mo
    ok, g0, g1, g2, cnt, rsq, _ = _pass(y, l, 0.0, 0.0, 0.0, np.inf, lo, highlight * s)
    if cnt < min_obs:  # too few observations in the band: start from all of them (the plain fit)
        ok, g0, g1, g2, cnt, rsq = inv_ok, p0, p1, p2, float(y.size), rr
    stable = False
    for t in range(sched.size):
        band = sched[t] * math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) * lbar
        ok2, h0, h1, h2, cnt2, rsq2, _ = _pass(y, l, g0, g1, g2, band, lo, np.inf)
        bad = not ok2 or cnt2 < min_obs
        if t == sched.size - 1:
            d0, d1, d2 = h0 - g0, h1 - g1, h2 - g2
            step = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2) / max(h0 * h0 + h1 * h1 + h2 * h2, 1e-30))
            stable = bad or step < STABLE_STEP
        if not bad:
            ok, g0, g1, g2, cnt, rsq = ok2, h0, h1, h2, cnt2, rsq2
    return ok, g0, g1, g2, cnt, rsq, stable, False, b, s, ss, mo


@jit
def _buffers(planes, k, n):
    """Per-block scratch: the tiles ``Y (TILE, k)`` and ``LT (TILE, 6, k)``, the shared lights' pack ``P (6, k)``
    (rows ``x, y, z, e, al, be``: :func:`_light_terms`) with its inverse and mean length."""
    m = max(1, min(n, TILE))
    Y, LT, P = np.empty((m, k)), np.empty((m, 6, k)), np.empty((6, k))
    for c in range(3):
        for j in range(k):
            P[c, j] = planes[c, j, 0]
    inv_ok, inv, lbar = _light_terms(P)
    return Y, LT, P, inv_ok, inv, lbar


@vjit
def _next(i, planes, shared, p, Y, LT, l, inv_ok, inv, lbar):
    """Pixel ``p`` of the block (a new tile is loaded at every :data:`TILE`-th): its observations ``y`` and its light
    pack ``l`` with ``inv_ok``, ``inv``, ``lbar`` (near-field: its own; distant: those given)."""
    t = p % TILE
    if t == 0:
        _load_tile(i, planes, shared, p, min(TILE, i.shape[1] - p), Y, LT)
    y = Y[t]
    if not shared:
        l = LT[t]
        inv_ok, inv, lbar = _light_terms(l)
    return y, l, inv_ok, inv, lbar


@vjit
def _lobe(al, be, e, f, irho, nz):
    """``e max(n.h, 0)^8`` of one light from ``f = l . g``, ``1 / |g|`` and ``n_z`` (:func:`_light_terms`)."""
    nh = max(al * f * irho + be * nz, 0.0)
    nh *= nh
    nh *= nh
    nh *= nh
    return nh * e


@vjit
def _tests(y, l, s, g0, g1, g2, easy, inv, b, ss, mo, shadow, sat, band, z_min, min_count, lobe_obs):
    """``auto``'s tests at the robust fit ``g`` of one pixel (light pack ``l``): ``lobe, clip, evidence, c0, c1, c2``
    (:func:`_shifts`: the shifts as cosines).

    The weights keep the lit (at least ``shadow`` x ``s``), unclipped (below
    ``sat``) observations within ``band`` x ``s`` of the fit and predicted
    lit; the lobe image is ``B_j = e_j max(n.h_j, 0)^8``. The short form
    first where the gate kept the plain fit (``easy``: ``b = L^T y``, ``inv
    = (L^T L)^-1``): where in addition every observation is within the band,
    predicted lit and unclipped, every weight is 1, so ``A`` and ``b`` are
    the plain fit's, ``A^-1 b = g``, and only the lobe's moments are needed:
    ``mo`` and ``ss = sum y^2``, summed by :func:`_fit` at the plain fit.
    """
    x, u, z, e, al, be = l[0], l[1], l[2], l[3], l[4], l[5]
    rho = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-30)
    nz, irho = g2 / rho, 1.0 / rho
    lo, floor, wide = shadow * s, EVIDENCE_FLOOR * s, band * s
    g = (g0, g1, g2)
    if easy and mo[8] == 0:
        return _shifts(easy, inv, b, g, (mo[0], mo[1], mo[2]), mo[3], mo[4], ss, float(y.size), 0.0, mo[5], mo[6],
                       mo[7], g, z_min, min_count, lobe_obs)  # (easy, not a literal True: one signature)
    m, c0, c1, c2 = _ZERO9, 0.0, 0.0, 0.0
    d = ee = wii = cnt = clipped = num = den = above = 0.0
    for j in range(y.size):
        v = y[j]
        f = x[j] * g0 + u[j] * g1 + z[j] * g2
        lit = 1.0 if (v >= lo) & (v < sat) else 0.0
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
    ok, h0, h1, h2, _, _, inv_w = _lsq_solve(m, wii, cnt)  # the Lambertian fit on the test's observations
    return _shifts(ok, inv_w, (m[6], m[7], m[8]), (h0, h1, h2), (c0, c1, c2), d, ee, wii, cnt, clipped, num, den,
                   above, g, z_min, min_count, lobe_obs)


@jit
def _shifts(ok, inv, b, h, c, d, ee, wii, cnt, clipped, num, den, above, g, z_min, min_count, lobe_obs):
    """The tests' closed form from the moments: ``lobe, clip, evidence, c0, c1, c2``, the shifts as cosines.

    ``inv = A^-1``, ``h = A^-1 b``, ``c = C = sum w B l``, ``d = sum w B^2``,
    ``ee = sum w B i``: the least-squares fit of ``i_j = l_j . g' + c B_j``
    is ``q = A^-1 C``, ``c = (e - C . h) / (d - C . q)``, ``g' = h - c q``.
    The lobe shift is the angle between ``g'`` and ``h`` where ``c > 0``
    exceeds ``z_min`` standard errors (``sigma^2`` from the pixel's own
    residuals) on at least ``min_count`` observations; the clipping shift
    the angle between ``g`` and ``h`` on pixels with clipped observations
    (both as the cosine of the angle: 1 where there is none); the evidence
    ``num / den`` on pixels with at least ``lobe_obs`` observations above
    the floor. The corrected ``c`` is ``g'`` where the lobe is significant,
    else ``g``.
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
    lobe = cos_angle(h[0], h[1], h[2], k0, k1, k2) if good else 1.0
    clip = cos_angle(g[0], g[1], g[2], h[0], h[1], h[2]) if ok and cnt >= min_count and clipped > 0 else 1.0
    evidence = num / max(den, 1e-30) if above >= lobe_obs else 0.0
    if good:
        return lobe, clip, evidence, k0, k1, k2
    return lobe, clip, evidence, g[0], g[1], g[2]


@cjit
def _linear(y, l, s, g0, g1, g2, shadow, sat, band, exps, bits, B, G, c, x, act, bad, z, L, Q, C, V):
    """The linear dictionary correction of one pixel (light pack ``l``): ``ok, g'0, g'1, g'2``.

    The least-squares fit of ``i_j = l_j . g' + sum_q c_q B_qj``, ``c >= 0``,
    with the lobe images ``B_q = e_j [n.u_j > 0] (n.h_j)^p_q`` (``p_q =
    exps``, ``n.h`` clipped to ``[1e-6, 1]``) at the robust normal ``n = g /
    |g|``, on the test's observations (:func:`_tests`' weights). The powers
    of integer exponents (``bits[q] >= 0``: the highest bit of ``p_q``) are
    products of the squarings ``(n.h)^(2^b)`` (rows of ``V``, values below
    :data:`TINY` 0), others ``exp(p log n.h)``. ``g'`` is solved out (Schur
    complement of the 3 x 3 Lambertian system), the coefficients by
    Lawson-Hanson NNLS (:func:`nnls_from` from the full support) on the Schur
    complement (a tiny ridge of :data:`RIDGE` x each lobe's energy). ``B (m,
    k)``, ``G (m, m)``, ``c``, ``x``, ``act``, ``bad``, ``z`` ``(m,)``, ``L
    (m, m)``, ``Q`` and ``C`` ``(m, 3)``, ``V (13, k)`` are scratch.
    """
    k, m = y.size, exps.size
    lx, ly, lz, e, al, be = l[0], l[1], l[2], l[3], l[4], l[5]
    rho = max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-30)
    nz, irho = g2 / rho, 1.0 / rho
    lo, wide = shadow * s, band * s
    top = 0
    for q in range(m):
        top = max(top, bits[q])
    mm = _ZERO9
    for j in range(k):  # the squarings (n.h)^(2^b) and the weights
        v = y[j]
        f = lx[j] * g0 + ly[j] * g1 + lz[j] * g2
        wt = 1.0 if (v >= lo) & (v < sat) & (f > 0) & (abs(v - f) <= wide) else 0.0
        V[0, j] = min(max(al[j] * f * irho + be[j] * nz, 1e-6), 1.0)
        for b in range(top):
            sq = V[b, j] * V[b, j]
            V[b + 1, j] = sq if sq >= TINY else 0.0
        mm = _lsq_terms(mm, wt, lx[j], ly[j], lz[j], v)
        for q in range(m):
            B[q, j] = e[j] * wt
    for q in range(m):
        bq, p = B[q], exps[q]
        if bits[q] < 0:
            for j in range(k):
                bq[j] *= math.exp(p * math.log(V[0, j]))
            continue
        ip = int(p)
        for b in range(bits[q] + 1):
            if (ip >> b) & 1:
                for j in range(k):
                    bq[j] *= V[b, j]
    ok, h0, h1, h2, _, _, inv = _lsq_solve(mm, 0.0, 0.0)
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
    for q in range(m):  # Lawson-Hanson from the full support and x = 0
        act[q] = True
        x[q] = 0.0
    nnls_from(G, c, x, act, bad, z, L)
    for q in range(m):
        h0 -= Q[q, 0] * x[q]
        h1 -= Q[q, 1] * x[q]
        h2 -= Q[q, 2] * x[q]
    good = ok and math.isfinite(h0) and math.isfinite(h1) and math.isfinite(h2) and h0 * h0 + h1 * h1 + h2 * h2 > 0
    return good, h0, h1, h2


def exponent_bits(exps: np.ndarray) -> np.ndarray:
    """``(m,)`` int64: the highest bit of each integer exponent up to 4096 (:func:`_linear`'s squarings), -1 for
    the others (``exp(p log x)``)."""
    bits = np.full(exps.size, -1, np.int64)
    whole = (exps == np.round(exps)) & (exps >= 1) & (exps <= 4096)
    bits[whole] = np.floor(np.log2(exps[whole])).astype(np.int64)
    return bits


#: the entry point's signature: one compilation, for contiguous blocks and strided views of the stack alike
_GATE_SIG = ("void(f4[:, :], f4[:, :, ::1], b1, f8[::1], f8[::1], f8[::1], b1, f8[::1], i8[::1], f4[:, ::1], f4[::1], "
             "f4[::1], b1[::1], i1[::1], f4[:, ::1])")


@entry(_GATE_SIG)
def gate_block(i, planes, shared, sched, fit, opts, linear, exps, bits, g_out, conf, resid, stable_out, code, tests):
    """``robust``, or ``auto``'s robust fit, tests, flags and linear correction, on one block.

    ``i (k, n)`` float32 intensities, ``planes (3, k, 1 or n)`` lights
    (``shared``: 1), ``sched`` the robust passes' bands and ``fit =
    (shadow, highlight, min_observations)``. Writes ``g_out (n, 3)`` (zero
    where the pixel is dark or its fit singular), ``conf`` (inlier fraction)
    and ``resid`` (RMS inlier residual) of the robust fit, and where
    ``stable_out`` has rows, whether its last pass moved ``g`` by less than
    :data:`STABLE_STEP` (or the gate kept the plain fit).

    ``auto`` where ``code`` has rows: ``opts = (sat, band, z_min,
    min_count, lobe_obs, shift, refit, linear, clip, gloss)`` (the last five
    in deg, deg, deg, deg, evidence; ``gloss >= 1``: the residual test is
    off); ``linear``: the linear correction is on (the lights separate the
    lobes); ``exps`` and ``bits`` (:func:`exponent_bits`): its lobes. Then
    ``g_out`` holds the one-lobe corrected fit of the pixels coded
    :data:`MILD` and the linear correction of those coded :data:`LINEAR`;
    ``code (n,)`` is :data:`ROBUST`, :data:`MILD`, :data:`LINEAR` or
    :data:`REFIT` (the pixel needs the sum-of-lobes refit) and, unless it
    has no rows, ``tests (n, 3)`` the lobe shift, clipping shift (deg) and
    evidence.

    A pixel's code: a hit is a lobe shift above ``max(shift, refit)``, a
    clipping shift above ``clip`` or (``gloss < 1``) evidence above
    ``gloss``; a hit is :data:`LINEAR` where ``linear``, without evidence,
    with a lobe shift of at most ``linear``, else :data:`REFIT`; no hit but
    a lobe shift above ``shift``: :data:`MILD`. The shifts are compared as
    cosines (``angle > t`` is ``cos < cos t``): no arccos unless ``tests``
    are written. (One entry for both solvers: each compiled kernel costs
    seconds of CPU on a fresh cache.)
    """
    k, n = i.shape
    shadow, highlight, min_obs = fit[0], fit[1], fit[2]
    is_auto, want, want_stable = code.shape[0] > 0, tests.shape[0] > 0, stable_out.shape[0] > 0
    sat = band = z_min = min_count = lobe_obs = gloss_t = 0.0
    shift_c = hit_c = lin_c = clip_c = 1.0
    if is_auto:
        sat, band, z_min, min_count, lobe_obs = opts[0], opts[1], opts[2], opts[3], opts[4]
        rad = math.pi / 180.0
        shift_c = math.cos(opts[5] * rad)
        hit_c = math.cos(max(opts[5], opts[6]) * rad)
        lin_c = math.cos(opts[7] * rad)
        clip_c = math.cos(opts[8] * rad)
        gloss_t = opts[9]
    Y, LT, l, inv_ok, inv, lbar = _buffers(planes, k, n)
    nq = exps.size
    B, G, L, Q, C = np.empty((nq, k)), np.empty((nq, nq)), np.empty((nq, nq)), np.empty((nq, 3)), np.empty((nq, 3))
    cq, xq, zq, act, bad = np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq, np.bool_), np.empty(nq, np.bool_)
    V = np.empty((13, k))
    for p in range(n):
        y, l, inv_ok, inv, lbar = _next(i, planes, shared, p, Y, LT, l, inv_ok, inv, lbar)
        if is_auto:
            code[p] = ROBUST
        if want:
            tests[p, 0] = tests[p, 1] = tests[p, 2] = 0.0
        ok, g0, g1, g2, cnt, rsq, stable, easy, b, s, ss, mo = _fit(y, l, lbar, inv, inv_ok, sched, shadow,
                                                                    highlight, min_obs, is_auto, sat, band)
        valid = s > 0 and ok and (g0 * g0 + g1 * g1 + g2 * g2 > 0 or not is_auto)
        if want_stable:
            stable_out[p] = stable and valid
        if not valid:
            g_out[p, 0] = g_out[p, 1] = g_out[p, 2] = conf[p] = resid[p] = 0.0
            continue
        conf[p] = cnt / k
        resid[p] = math.sqrt(rsq / max(cnt, 1.0))
        if is_auto:
            lobe, clip, ev, k0, k1, k2 = _tests(y, l, s, g0, g1, g2, easy, inv, b, ss, mo, shadow, sat, band, z_min,
                                                min_count, lobe_obs)
            if want:
                tests[p, 0] = math.degrees(math.acos(lobe)) if lobe < 1.0 else 0.0
                tests[p, 1] = math.degrees(math.acos(clip)) if clip < 1.0 else 0.0
                tests[p, 2] = ev
            residual_hit = gloss_t < 1 and ev > gloss_t
            if lobe < hit_c or clip < clip_c or residual_hit:
                code[p] = LINEAR if linear and lobe >= lin_c and not residual_hit else REFIT
            elif lobe < shift_c:
                code[p] = MILD  # the one-lobe fit's correction suffices
                g0, g1, g2 = k0, k1, k2
            if code[p] == LINEAR:
                good, h0, h1, h2 = _linear(y, l, s, g0, g1, g2, shadow, sat, band, exps, bits, B, G, cq, xq, act,
                                           bad, zq, L, Q, C, V)
                if good:
                    g0, g1, g2 = h0, h1, h2
        g_out[p, 0], g_out[p, 1], g_out[p, 2] = g0, g1, g2
