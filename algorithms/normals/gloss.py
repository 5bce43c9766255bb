"""Photometric stereo that models the gloss: a sum-of-lobes isotropic reflectance ("gloss").

Robust solvers treat a specular lobe as outliers to reject; a broad lobe
(paint, varnish, coated board) lights up a large share of the observations
of every pixel, so rejecting it either keeps part of it (bias) or leaves too
few observations. This solver fits it instead, per pixel, with a reflectance
that is general for isotropic surfaces: for light ``j`` with unit direction
``u_j``, irradiance ``e_j`` and half vector ``h_j = (u_j + v) / |u_j + v|``
(orthographic camera, view ``v = +z``),

    I_j = e_j [n.u_j > 0] ( rho n.u_j + sum_q c_q (n.h_j) ** p_q ),   rho, c_q >= 0.

The first term is the diffuse (Lambertian) part; the lobes are a
non-negative combination of monotone basis functions of ``n.h`` (the
"sum-of-lobes" representation of isotropic reflectance [2]_, the variable
of every microfacet / Blinn-Phong / Ward specular term: ``D(n.h)`` times
factors that vary slowly with the light for a fixed view). The exponents
``p_q`` (default 4, 16, 64, 256: lobes from about 60 deg down to 6 deg wide,
microfacet roughness about 0.7 to 0.09) are a fixed dictionary, so the
lobe's shape is free: non-negativity and monotonicity are what is assumed,
as in the constrained regressions of Ikehata & Aizawa [1]_ (they use
bivariate Bernstein polynomials; these power lobes are a smaller basis of
the same kind of monotone functions of ``n.h``). The ``1 / (n.v)`` factor of
microfacet models is constant over the lights of a pixel, so it only scales
``c_q``. Optional ``cosine_exponents`` add lobes ``(n.h)^p (n.u)`` (a BRDF
lobe times the irradiance cosine, as in Phong-like models): the
reflectance is then a bivariate function of ``(n.h, n.u)``.

Per pixel, starting from the ``robust`` solver's normal:

1. **Coefficients** ``(rho, c)`` for the current normal: a non-negative
   least-squares fit of the ``1 + m`` basis images on the ``(1 + m) x (1 +
   m)`` Gram matrix: an exact (batched Cholesky) solve on the current
   support, kept where it is feasible, then a few sweeps of projected
   coordinate descent (warm-started from the previous iteration).
2. **Normal**: a Levenberg-Marquardt step on the two tangent directions of
   ``n`` with the coefficients eliminated (variable projection: the
   ``3 x 3`` system ``J^T W J - C G^-1 C^T`` with ``J_j = e_j (sum_q theta_q
   (c_q (n.h_j)^p_q (n.u_j)^(c_q - 1) u_j + p_q (n.h_j)^(p_q - 1) (n.u_j)^c_q
   h_j))``, ``C = J^T W B`` and ``G`` the Gram matrix over the support; the
   normal direction penalised), accepted only where the weighted residual
   falls, else the damping grows tenfold. A pixel stops once its accepted
   step is below 0.01 deg, and the iterated columns are compacted.
3. **Outliers**: observations darker than ``shadow_threshold`` x the pixel's
   RMS intensity are shadows and never used, nor are observations at the
   sensor's clipping level (detected as a plateau at the stack's maximum:
   a clipped highlight is not the lobe's value); after the first iterations an
   observation whose residual exceeds ``outlier_band`` x the pixel's RMS
   (cast shadows, inter-reflections, glints sharper than the dictionary)
   leaves the fit.

All pixels of a block iterate together (pixels-last ``(k, n)`` arrays, no
per-pixel Python); near-field stacks use each pixel's own light vectors.

References
----------
.. [1] S. Ikehata, K. Aizawa, "Photometric stereo using constrained
   bivariate regression for general isotropic surfaces", CVPR 2014,
   pp. 2187-2194.
.. [2] M. Chandraker, R. Ramamoorthi, "What an image reveals about material
   reflectance", ICCV 2011.
.. [3] B. Shi, P. Tan, Y. Matsushita, K. Ikeuchi, "Bi-polynomial modeling of
   low-frequency reflectances", IEEE TPAMI 36(6), 2014.
.. [4] D. W. Marquardt, "An algorithm for least-squares estimation of
   nonlinear parameters", J. SIAM 11(2), 1963.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from algorithms.normals._common import Block, default_workers
from algorithms.normals._params import CHUNK_PIXELS, INLIER_THRESHOLD, MAX_ITER, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    COMPACT_BELOW,
    BlockOut,
    PixelLights,
    matmul_cols,
    sym3_apply,
    sym3_inverse,
    solve_blocks,
)
from algorithms.normals.robust import robust_fit
from algorithms.stack import ImageStack

#: default lobe exponents of the ``n.h`` dictionary
DEFAULT_EXPONENTS = (4.0, 16.0, 64.0, 256.0)

#: pixels per block (the (1 + m, k, n) basis planes of a block stay a few tens of MB)
GLOSS_BLOCK = 1 << 13

#: a pixel whose last accepted step moved its normal by less than this (radians) has converged
STABLE_STEP = 1.7e-4

#: projected coordinate-descent sweeps per coefficient update (warm-started: few are needed)
NNLS_SWEEPS = 6

#: Levenberg-Marquardt damping of ``gloss``: start, growth after a rejected step, shrink after an accepted one
DAMPING = (1e-3, 10.0, 0.3)

#: a state copy of fewer than 1 / SCATTER_BELOW of the columns scatters them instead of a masked copy of every plane
SCATTER_BELOW = 8

#: Tikhonov weight of the lobe coefficients, relative to the diffuse basis' energy
RIDGE = 1e-6

_Z = np.array([0.0, 0.0, 1.0])

_TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class LobeGeometry:
    """Unit directions ``u``, irradiance ``e`` and half vectors ``h`` of a block's lights (view ``+z``).

    Shared (distant) lights: ``u``, ``h`` ``(k, 3)``, ``e`` ``(k, 1)``.
    Per-pixel (near-field) lights: ``u``, ``h`` ``(3, k, n)`` planes, ``e`` ``(k, n)``.
    ``ambient``: None, or ``(n,)`` float32 1 / 0, the pixels whose constant (ambient) basis image is 1 / 0
    (:func:`ambient_pixels`).
    """

    ambient: np.ndarray | None = None

    def __init__(self, lights: PixelLights):
        self.shared = lights.shared
        if self.shared:
            l = lights.l.astype(np.float64)
            e = np.linalg.norm(l, axis=1)
            u = l / e[:, None]
            h = u + _Z
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            self.u, self.h = u.astype(np.float32), h.astype(np.float32)
            self.e = e.astype(np.float32)[:, None]
            self.ut, self.ht = np.ascontiguousarray(self.u.T), np.ascontiguousarray(self.h.T)
            return
        l = lights.l
        e = np.sqrt(np.einsum("ckn,ckn->kn", l, l))
        self.e = e
        self.u = l / np.maximum(e, np.float32(1e-30))
        h = self.u.copy()
        h[2] += np.float32(1)
        h /= np.sqrt(np.einsum("ckn,ckn->kn", h, h))
        self.h = h

    def take(self, keep: np.ndarray) -> "LobeGeometry":
        """The geometry of the pixels ``keep`` (index array) of the block."""
        if self.shared and self.ambient is None:
            return self
        out = object.__new__(LobeGeometry)
        out.__dict__.update(self.__dict__)
        if self.ambient is not None:
            out.ambient = self.ambient[keep]
        if self.shared:
            return out
        out.shared = False
        out.u, out.h = np.take(self.u, keep, axis=2), np.take(self.h, keep, axis=2)
        out.e = np.take(self.e, keep, axis=1)
        return out

    def dots(self, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(k, n)`` float32 ``n.u_j`` and ``n.h_j`` for unit normals ``n (3, n)``."""
        if self.shared:
            return matmul_cols(self.u, n), matmul_cols(self.h, n)
        return np.einsum("ckn,cn->kn", self.u, n), np.einsum("ckn,cn->kn", self.h, n)

    def normal_equations(self, w: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A (6, n)`` and ``g (3, n)`` of the normal step for ``J_j = a_j u_j + b_j h_j``.

        ``A = sum_j w_j J_j J_j^T`` (upper triangles), ``g = sum_j w_j r_j J_j``;
        ``w, a, b, r`` are ``(k, n)``.
        """
        wa, wb = w * a, w * b
        waa, wab, wbb = wa * a, wa * b, wb * b
        if self.shared:
            u, h = self.u, self.h
            uu = np.stack([u[:, i] * u[:, j] for i, j in _TRIU])  # (6, k)
            hh = np.stack([h[:, i] * h[:, j] for i, j in _TRIU])
            uh = np.stack([u[:, i] * h[:, j] + h[:, i] * u[:, j] for i, j in _TRIU])
            A = matmul_cols(uu, waa) + matmul_cols(uh, wab) + matmul_cols(hh, wbb)
            g = matmul_cols(self.ut, wa * r) + matmul_cols(self.ht, wb * r)
            return A, g
        u, h = self.u, self.h
        A = np.empty((6,) + w.shape[1:], np.float32)
        for row, (i, j) in enumerate(_TRIU):
            A[row] = (np.einsum("kn,kn->n", waa, u[i] * u[j]) + np.einsum("kn,kn->n", wbb, h[i] * h[j])
                      + np.einsum("kn,kn->n", wab, u[i] * h[j] + h[i] * u[j]))
        g = np.einsum("kn,ckn->cn", wa * r, u) + np.einsum("kn,ckn->cn", wb * r, h)
        return A, g

    def cross_terms(self, w: np.ndarray, a: np.ndarray, b: np.ndarray, B: np.ndarray) -> np.ndarray:
        """``(3, a, n)`` float32 ``sum_j w_j B_qj J_j`` for ``J_j = a_j u_j + b_j h_j`` and basis ``B (a, k, n)``."""
        wa, wb = w * a, w * b
        out = np.empty((3, B.shape[0], B.shape[2]), np.float32)
        for q in range(B.shape[0]):
            if self.shared:
                out[:, q] = matmul_cols(self.ut, wa * B[q]) + matmul_cols(self.ht, wb * B[q])
            else:
                out[:, q] = np.einsum("kn,ckn->cn", wa * B[q], self.u) + np.einsum("kn,ckn->cn", wb * B[q], self.h)
        return out




def solve_spd(M: np.ndarray, b: np.ndarray, act: np.ndarray | None = None) -> np.ndarray:
    """Solve ``n`` symmetric positive definite systems ``M x = b`` by a Cholesky factorisation, planar.

    ``M (a, a, n)``, ``b (a, r, n)`` float64; returns ``x (a, r, n)``. With
    ``act (a, n)`` (bool) the system solved is :func:`masked_system` ``(M,
    act)`` (rows and columns outside the support replaced by the identity)
    without forming it. The loops run over the matrix entries (``a`` is
    small), unrolled into multiply-adds over all pixels: several times
    faster than ``numpy.linalg.solve`` on ``(n, a, a)`` stacks of tiny
    matrices, and 3x faster than the same loops with ``einsum`` over the
    entries' slices.
    """
    a = M.shape[0]
    on = None if act is None else act.astype(M.dtype)

    def entry(i: int, j: int) -> np.ndarray:
        if on is None:
            return M[i, j].copy()
        if i == j:
            return M[i, i] * on[i] + (1 - on[i])
        return M[i, j] * (on[i] * on[j])

    L: dict[tuple[int, int], np.ndarray] = {}
    inv = []
    for j in range(a):
        d = entry(j, j)
        for p in range(j):
            d -= L[j, p] * L[j, p]
        inv.append(1.0 / np.sqrt(np.maximum(d, 1e-300)))
        for i in range(j + 1, a):
            v = entry(i, j)
            for p in range(j):
                v -= L[i, p] * L[j, p]
            v *= inv[j]
            L[i, j] = v
    x = np.empty_like(b)
    for i in range(a):  # forward: L y = b (y kept in x)
        v = b[i].copy()
        for p in range(i):
            v -= L[i, p] * x[p]
        x[i] = v * inv[i]
    for i in reversed(range(a)):  # back: L^T x = y
        v = x[i].copy()
        for p in range(i + 1, a):
            v -= L[p, i] * x[p]
        x[i] = v * inv[i]
    return x


def masked_system(G: np.ndarray, act: np.ndarray) -> np.ndarray:
    """``G (a, a, n)`` restricted to the support ``act (a, n)``: other rows and columns become the identity."""
    M = G * (act[:, None] & act[None, :])
    for q in range(G.shape[0]):
        M[q, q] += ~act[q]
    return M


def lobe_terms(exponents, cosine_exponents=(), ambient: bool = False) -> np.ndarray:
    """``(a, 2)`` float64 ``(p, c)`` of the basis functions ``(n.h)^p (n.u)^c``: the diffuse ``(0, 1)`` first.

    Then one lobe ``(p, 0)`` per exponent and one ``(p, 1)`` per cosine
    exponent (a lobe of the BRDF times the cosine factor); with ``ambient``
    last a constant ``(0, 0)``: an offset added to every observation, lit or
    not (ambient light, a sensor's black level).
    """
    terms = [(0.0, 1.0)] + [(float(p), 0.0) for p in exponents] + [(float(p), 1.0) for p in cosine_exponents]
    return np.array(terms + [(0.0, 0.0)] * bool(ambient))


def basis_images(geom: LobeGeometry, n: np.ndarray, terms: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, k, n)`` float32 basis images ``e [n.u > 0] (n.h)^p (n.u)^c`` for unit normals ``n (3, n)`` (1 for ``(0, 0)``).

    Also returns ``n.u`` and ``n.h`` (``(k, n)``, clipped to ``[1e-6, 1]``)
    for the derivatives.
    """
    cl, x = geom.dots(n)
    k, npx = cl.shape
    lit = (cl > 0).astype(np.float32)
    lit *= geom.e
    np.clip(x, np.float32(1e-6), np.float32(1), out=x)
    np.clip(cl, np.float32(1e-6), np.float32(1), out=cl)
    B = np.empty((terms.shape[0], k, npx), np.float32)
    lx = np.log(x)
    for q, (p, c) in enumerate(terms):
        if p == 0:
            if c:
                np.multiply(lit, cl, out=B[q])
            else:  # the constant (ambient) term
                B[q] = 1 if geom.ambient is None else geom.ambient
            continue
        np.multiply(lx, np.float32(p), out=B[q])
        np.exp(B[q], out=B[q])
        B[q] *= lit
        if c:
            B[q] *= cl
    return B, cl, x


def gram(B: np.ndarray, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Gram matrices ``G (a, a, n)`` and right-hand sides ``c (a, n)`` (float64) of basis ``B (a, k, n)``.

    The lobes get a tiny ridge (:data:`RIDGE` times the diffuse energy), so a
    lobe that no observation sees stays at zero.
    """
    a = B.shape[0]
    WB = B * w
    G = np.empty((a, a, B.shape[2]))
    for p in range(a):
        for q in range(p, a):
            G[p, q] = G[q, p] = np.einsum("kn,kn->n", WB[p], B[q])
    c = np.empty((a, B.shape[2]))
    for p in range(a):
        c[p] = np.einsum("kn,kn->n", WB[p], y)
    ridge = RIDGE * G[0, 0]
    for q in range(1, a):
        G[q, q] += ridge
    return G, c


def nnls(G: np.ndarray, c: np.ndarray, x: np.ndarray, sweeps: int) -> np.ndarray:
    """Non-negative least squares ``min x^T G x - 2 c^T x, x >= 0`` per pixel, in place on ``x (a, n)``.

    One exact solve on the current support (the positive entries of ``x``,
    batched), kept where it is feasible, then ``sweeps`` sweeps of projected
    coordinate descent (which also grow and shrink the support).
    """
    a, npx = x.shape
    act = x > 0
    act[0] = True
    z = solve_spd(G, np.where(act, c, 0.0)[:, None], act)[:, 0]
    ok = np.all(z >= 0, axis=0) & np.all(np.isfinite(z), axis=0)
    np.copyto(x, z, where=ok)
    inv = 1.0 / np.maximum(np.einsum("aan->an", G), 1e-30)
    Gs, cs = G * inv[:, None], c * inv  # row q divided by G_qq: x_q <- max(x_q - (Gs_q . x - cs_q), 0)
    for _ in range(sweeps):
        for q in range(a):
            grad = np.einsum("an,an->n", Gs[q], x)
            grad -= cs[q]
            np.subtract(x[q], grad, out=x[q])
            np.maximum(x[q], 0.0, out=x[q])
    return x




#: a coefficient outside the support joins it when adding it would lower the NNLS objective by more than
#: this fraction of the fitted energy ``c . x`` (its gradient ``w_q > NNLS_KKT sqrt(G_qq c . x)``)
NNLS_KKT = 1e-6


def nnls_active_set(G: np.ndarray, c: np.ndarray, x: np.ndarray, max_passes: int | None = None, *,
                    full_start: bool = False) -> np.ndarray:
    """Exact non-negative least squares ``min x^T G x - 2 c^T x, x >= 0`` per pixel, in place on ``x (a, n)``.

    The active-set method of Lawson & Hanson (1974, ch. 23), all pixels at
    once, warm-started from the support of the feasible ``x`` (``x >= 0``;
    the diffuse coefficient ``x_0`` starts in the support; ``full_start``:
    every coefficient does, which takes a cold start to the solution in a
    few passes instead of one per coefficient). Each pass is one batched
    Cholesky solve on the current supports; a pixel whose solution is
    infeasible steps back towards it up to the boundary and drops the
    coefficients it reaches, a feasible one adds its most violated
    coefficient (KKT gradient above :data:`NNLS_KKT`) or stops. Pixels that
    stopped leave the batch, so a warm start close to the solution costs
    about one solve. After ``max_passes`` (default ``3 a``) the remaining
    pixels keep their last feasible iterate.
    """
    a, npx = x.shape
    passes = 3 * a if max_passes is None else max_passes
    act = np.ones_like(x, bool) if full_start else x > 0
    act[0] = True
    cols = np.arange(npx)
    Gw, cw, xw = G, c, x.copy()
    diag = np.stack([G[q, q] for q in range(a)])
    for it in range(passes):
        full = it == 0 and full_start  # every coefficient in the support: no masking
        z = solve_spd(Gw, (cw if full else cw * act)[:, None], None if full else act)[:, 0]
        z *= act
        bad = act & ~(z > 0)  # infeasible (or not finite) on the support
        infeasible = bad.any(axis=0)
        out = np.flatnonzero(infeasible)
        if out.size:  # move from x towards z until the first coefficient reaches 0; it leaves the support
            xo, zo, bo = xw[:, out], z[:, out], bad[:, out]
            zo = np.where(np.isfinite(zo), zo, xo)
            ratio = np.where(bo, xo / np.maximum(xo - zo, 1e-300), np.inf)
            alpha = np.clip(ratio.min(axis=0), 0, 1)
            hit = bo & (ratio <= alpha)
            z[:, out] = np.maximum(xo + alpha * (zo - xo), 0) * ~hit
            act[:, out] &= ~hit
        xw = z
        # feasible: add the most violated coefficient, or stop (gradient by multiply-adds, not a generic einsum)
        grad = cw.copy()
        for q in range(a):
            grad -= Gw[:, q] * xw[q]
        grad -= NNLS_KKT * np.sqrt(diag * np.maximum(np.einsum("an,an->n", cw, xw), 0))
        grad[act] = -np.inf
        best = grad.argmax(axis=0)
        grow = ~infeasible & (grad[best, np.arange(best.size)] > 0)
        act[best[grow], np.flatnonzero(grow)] = True
        done = ~infeasible & ~grow
        x[:, cols[done]] = xw[:, done]
        if done.all():
            return x
        keep = np.flatnonzero(~done)
        cols, Gw = cols[keep], np.take(Gw, keep, axis=2)
        cw, xw, act, diag = (np.take(v, keep, axis=1) for v in (cw, xw, act, diag))
    x[:, cols] = xw
    return x


def predict(B: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(k, n)`` model intensities ``sum_a theta_a B_a``."""
    out = B[0] * theta[0].astype(np.float32)
    for a in range(1, B.shape[0]):
        out += B[a] * theta[a].astype(np.float32)
    return out


class _State:
    """Per-pixel iterate: normals ``n (3, n)``, coefficients ``theta (a, n)``, basis and its derivatives, cost."""

    __slots__ = ("n", "theta", "B", "cl", "x", "G", "r", "cost")

    def __init__(self, **kw):
        for name in self.__slots__:
            setattr(self, name, kw[name])

    def keep(self, cols: np.ndarray, other: "_State") -> None:
        """Put ``other``'s values at the pixels ``cols`` (bool mask over the pixels) into this state.

        A few columns are scattered; many are one masked copy per plane
        (``copyto ... where`` streams the plane once, a scatter costs an
        indexed access per element).
        """
        count = int(np.count_nonzero(cols))
        if count == 0:
            return
        if count * SCATTER_BELOW < cols.size:
            idx = np.flatnonzero(cols)
            for name in self.__slots__:
                getattr(self, name)[..., idx] = getattr(other, name)[..., idx]
            return
        for name in self.__slots__:
            np.copyto(getattr(self, name), getattr(other, name), where=cols)

    @staticmethod
    def merge(st: "_State", cand: "_State", better: np.ndarray, live: np.ndarray) -> "_State":
        """The state after one step: ``cand`` where ``better``, ``st`` at the other ``live`` pixels.

        Copies into whichever of the two states needs fewer columns
        (early steps are mostly rejected, later ones mostly accepted); the
        columns of pixels no longer live are stale either way.
        """
        rejected = live & ~better
        if np.count_nonzero(better) < np.count_nonzero(rejected):
            st.keep(better, cand)
            return st
        cand.keep(rejected, st)
        return cand

    def subset(self, keep: np.ndarray) -> "_State":
        """The state of the pixels ``keep`` (index array)."""
        return _State(**{name: np.take(getattr(self, name), keep, axis=-1) for name in self.__slots__})


class FitSummary:
    """What :func:`refine` needs of a finished fit, per pixel: ``n (3, n)``, ``theta (a, n)``, residuals ``r (k, n)``,
    ``cost (n,)``, ``b0sum (n,)`` (the diffuse basis image summed over the lights) and ``total (n,)`` (the model
    summed over the lights)."""

    __slots__ = ("n", "theta", "r", "cost", "b0sum", "total")

    def __init__(self, st: _State, cols: np.ndarray | slice = slice(None)):
        self.n, self.theta, self.r, self.cost = st.n[:, cols], st.theta[:, cols], st.r[:, cols], st.cost[cols]
        self.b0sum = st.B[0][:, cols].sum(axis=0)
        self.total = np.einsum("akn,an->n", st.B[:, :, cols], st.theta[:, cols].astype(np.float32))

    def put(self, at: np.ndarray, st: _State, cols: np.ndarray) -> None:
        """Write the state ``st``'s columns ``cols`` at the pixels ``at``."""
        part = FitSummary(st, cols)
        for name in self.__slots__:
            getattr(self, name)[..., at] = getattr(part, name)


def _evaluate(geom: LobeGeometry, y, w, n, theta, terms, sweeps: int | None, cold: bool = False) -> _State:
    """Basis, NNLS coefficients (warm-started from ``theta``, in place) and residuals at normals ``n``.

    ``sweeps``: coordinate-descent sweeps of :func:`nnls`; None: the exact :func:`nnls_active_set`
    (from the full support when ``cold``).
    """
    B, cl, x = basis_images(geom, n, terms)
    G, c = gram(B, w, y)
    theta = nnls_active_set(G, c, theta, full_start=cold) if sweeps is None else nnls(G, c, theta, sweeps)
    r = y - predict(B, theta)
    cost = np.einsum("kn,kn->n", w * r, r, dtype=np.float64)
    return _State(n=n, theta=theta, B=B, cl=cl, x=x, G=G, r=r, cost=cost)


def _normal_step(geom: LobeGeometry, st: _State, w: np.ndarray, terms: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """The damped Gauss-Newton (variable projection) update of the unit normals, ``(3, n)``.

    ``J_j = a_j u_j + b_j h_j`` is the derivative of the model at observation
    ``j``; the coefficients are eliminated (Schur complement over their
    current support), so the step accounts for their re-fit.
    """
    a = np.zeros_like(st.r)
    b = np.zeros_like(st.r)
    inv_cl, inv_x = np.float32(1) / st.cl, np.float32(1) / st.x
    for q, (p, c) in enumerate(terms):
        tq = st.theta[q].astype(np.float32)
        if c:
            a += st.B[q] * (tq * np.float32(c))
        if p:
            b += st.B[q] * (tq * np.float32(p))
    a *= inv_cl
    b *= inv_x
    A, g = geom.normal_equations(w, a, b, st.r)
    A = A.astype(np.float64)
    cross = geom.cross_terms(w, a, b, st.B).astype(np.float64)  # (3, a, n): sum_j w J_j B_qj
    act = st.theta > 0
    act[0] = True
    cross *= act[None]
    X = solve_spd(st.G, cross.transpose(1, 0, 2), act)  # (a, 3, n): G^-1 C^T
    S = np.einsum("can,adn->cdn", cross, X)  # C G^-1 C^T
    for row, (i, j) in enumerate(_TRIU):
        A[row] -= S[i, j]
    n = st.n.astype(np.float64)
    tr = np.maximum(A[0] + A[3] + A[5], 1e-30)
    damp = lam * tr / 3 + 1e-12 * tr
    for row, (i, j) in enumerate(_TRIU):  # penalise the normal direction: steps stay tangent
        A[row] += tr * n[i] * n[j] + (damp if i == j else 0)
    inv, ok = sym3_inverse(A)
    d = sym3_apply(inv, g.astype(np.float64))
    d -= np.einsum("cn,cn->n", d, n) * n
    d[:, ~ok] = 0
    new = n + d
    new /= np.sqrt(np.einsum("cn,cn->n", new, new))
    return new.astype(np.float32)


def gloss_fit(
    y: np.ndarray,
    geom: LobeGeometry,
    n0: np.ndarray,
    usable: np.ndarray,
    *,
    terms: np.ndarray,
    max_iter: int,
    outlier_band: float,
    tol: float = STABLE_STEP,
    damping: tuple[float, float, float] = DAMPING,
    exact: bool = False,
) -> tuple[FitSummary, np.ndarray, np.ndarray, np.ndarray]:
    """Fit the sum-of-lobes model to normalised intensities ``y (k, n)`` from unit normals ``n0 (3, n)``.

    ``usable (k, n)`` marks the observations allowed in the fit (not
    shadows). ``damping = (start, grow, shrink)``: the Levenberg-Marquardt
    damping starts at ``start`` (relative to the mean eigenvalue of the
    normal step's system), is multiplied by ``grow`` after a rejected step
    and by ``shrink`` after an accepted one. Pixels stop when their accepted
    step is below ``tol`` (radians) or the damping saturates; the iterated columns are compacted
    once half of them have stopped. ``exact``: the coefficients come from the exact
    :func:`nnls_active_set` instead of :data:`NNLS_SWEEPS` coordinate-descent sweeps, so the
    reduced objective is the same function at every step (the sweeps' inexact minima made half
    the steps look like ascents); a pixel then also stops when a rejected step is below ``tol``, and each pixel's summary is taken from its
    state when it finishes (no last evaluation). Returns the final :class:`FitSummary` (all pixels),
    the weights used, the iterations per pixel and ``converged (n,)``.
    """
    npx = y.shape[1]
    W = usable.astype(np.float32)
    theta = np.zeros((terms.shape[0], npx))
    theta[0] = 1.0
    N = n0.astype(np.float32)
    iters = np.zeros(npx, np.int32)
    converged = np.zeros(npx, bool)
    idx = np.arange(npx)
    yw, gw, ww, uw = y, geom, W, usable
    sweeps = None if exact else NNLS_SWEEPS
    st = _evaluate(gw, yw, ww, N.copy(), theta, terms, None if exact else 4 * NNLS_SWEEPS, cold=True)
    # exact coefficients: a finished pixel's state is final (its last evaluation would repeat it), so it is kept
    final = FitSummary(st, np.arange(npx)) if exact else None  # an index: copies, not views of the state
    start, grow, shrink = damping
    lam = np.full(npx, start)
    live = np.ones(npx, bool)
    for it in range(max_iter):
        if it == 2 and outlier_band > 0:  # from here on, gross outliers of the model leave the fit
            ww = (uw & (np.abs(st.r) <= np.float32(outlier_band))).astype(np.float32)
            st.cost = np.einsum("kn,kn->n", ww * st.r, st.r, dtype=np.float64)
        cand = _evaluate(gw, yw, ww, _normal_step(gw, st, ww, terms, lam), st.theta.copy(), terms, sweeps)
        better = (cand.cost < st.cost) & live
        step = np.sqrt(np.maximum(1 - np.einsum("cn,cn->n", cand.n, st.n) ** 2, 0))
        st = _State.merge(st, cand, better, live)  # rejected steps keep their state
        lam = np.where(better, np.maximum(lam * shrink, 1e-7), np.minimum(lam * grow, 1e7))
        iters[idx[live]] += 1
        done = live & (((better | exact) & (step < tol)) | (lam >= 1e7))
        fin = np.flatnonzero(done)
        converged[idx[fin]] = True
        if final is not None:
            final.put(idx[fin], st, fin)
        N[:, idx[fin]], theta[:, idx[fin]], W[:, idx[fin]] = st.n[:, fin], st.theta[:, fin], ww[:, fin]
        live &= ~done
        if not live.any():
            break
        if live.sum() < COMPACT_BELOW * live.size:  # iterate only the pixels still moving
            keep = np.flatnonzero(live)
            idx, st, lam, live = idx[keep], st.subset(keep), lam[keep], live[keep]
            yw, gw, ww, uw = yw[:, keep], gw.take(keep), ww[:, keep], uw[:, keep]
    rest = np.flatnonzero(live)
    N[:, idx[rest]], theta[:, idx[rest]], W[:, idx[rest]] = st.n[:, rest], st.theta[:, rest], ww[:, rest]
    if final is not None:
        final.put(idx[rest], st, rest)
        return final, W, iters, converged
    return FitSummary(_evaluate(geom, y, W, N, theta, terms, sweeps)), W, iters, converged


@dataclass(frozen=True)
class GlossParams(SolverParams):
    """Parameters of ``gloss`` (sum-of-lobes reflectance fit)."""

    exponents: tuple[float, ...] = param(
        DEFAULT_EXPONENTS, "Exponents ``p`` of the lobe dictionary ``(n.h)^p`` (4: a lobe about 60 deg wide, "
                           "256: about 6 deg; microfacet roughness about 0.7 to 0.09).", ge=1, le=4096, max_len=8)
    cosine_exponents: tuple[float, ...] | None = param(
        None, "Exponents of extra lobes ``(n.h)^p (n.u)``, a BRDF lobe seen through the irradiance cosine "
              "(Phong-like and some measured BRDFs; microfacet models cancel it). With them the reflectance is "
              "a bivariate function of ``(n.h, n.u)``; each doubles the cost of a plain lobe. None: no such lobes.",
        ge=1, le=4096, max_len=8)
    max_iter: int = MAX_ITER(20, "Levenberg-Marquardt iterations per pixel (a pixel stops earlier once its "
                                 "accepted step is below 0.01 deg).")
    shadow_threshold: float = param(0.05, "Observations darker than this fraction of the pixel's RMS intensity "
                                          "are shadows and never enter the fit.", ge=0, lt=1)
    outlier_band: float = param(
        0.25, "From the third iteration on, observations whose residual exceeds this fraction of the pixel's "
              "RMS intensity leave the fit (cast shadows, inter-reflections, glints sharper than the "
              "dictionary); 0 keeps all.", ge=0, le=10)
    saturation: float | None = param(
        None, "Observations at or above this level (intensity units of the frames) are clipped by the sensor and "
              "never enter the fit. None: the stack's maximum when at least 0.01 % of the observations reach it "
              "(a clipping plateau), else no clipping.", gt=0)
    inlier_threshold: float = INLIER_THRESHOLD()
    chunk_pixels: int = CHUNK_PIXELS(GLOSS_BLOCK)
    workers: int | None = WORKERS()

    def terms(self) -> np.ndarray:
        """The ``(p, c)`` basis of this dictionary (:func:`lobe_terms`)."""
        return lobe_terms(self.exponents, self.cosine_exponents or ())


@register("gloss", params=GlossParams)
def solve_gloss(stack: ImageStack, p: GlossParams) -> NormalResult:
    """Normals with a fitted non-Lambertian (sum-of-lobes) reflectance per pixel.

    Grey or colour stack (colour averaged to grey); distant lights or
    near-field lights (each pixel uses its own light vectors). The camera is
    orthographic (view ``+z``), as everywhere in Relief.

    Returns
    -------
    NormalResult
        ``albedo`` = the diffuse albedo ``rho``; ``confidence`` = the fraction
        of all observations (shadows count as unexplained) that the model
        explains within ``inlier_threshold``; ``residual`` = RMS residual of
        the fitted observations (intensity units); ``stats`` hold the
        iterations, ``converged_fraction``, ``specular_fraction`` (the
        mean share of the fitted intensity that the lobes carry) and
        ``fitted_fraction``: the pixels with enough usable observations
        for the lobes (2 per unknown: 14 with the default dictionary); the
        others keep the ``robust`` normal (a 4-light rig never fits lobes).
    """
    nw = default_workers(p.workers)
    sat = clip_level(stack) if p.saturation is None else p.saturation
    opts = dict(terms=p.terms(), max_iter=p.max_iter, outlier_band=p.outlier_band, saturation=sat,
                shadow_threshold=p.shadow_threshold, inlier_threshold=p.inlier_threshold)
    shares: list[np.ndarray] = []

    def kernel(blk: Block, lights: PixelLights) -> BlockOut:
        out, share, fitted = gloss_block(blk.intensities, lights, **opts)
        shares.append((share, fitted))
        return out

    res, summary = solve_blocks(stack, kernel, chunk_pixels=p.chunk_pixels, workers=nw)
    share = np.concatenate([a for a, _ in shares]) if shares else np.zeros(0)
    fitted = np.concatenate([b for _, b in shares]) if shares else np.zeros(0, bool)
    res.stats.update(method="gloss", params={**p.as_dict(), "workers": nw}, light_model=stack.lights.kind,
                     saturation=None if not np.isfinite(sat) else float(sat),
                     specular_fraction=float(share.mean()) if share.size else 0.0,
                     fitted_fraction=float(fitted.mean()) if fitted.size else 0.0, **summary)
    return res


#: fewest observations at the stack's maximum, as a fraction of all, that make it a clipping plateau
PLATEAU_FRACTION = 1e-4


def clip_level(stack: ImageStack) -> float:
    """The sensor's clipping level seen in ``stack`` (grey, masked), or ``inf`` when nothing clipped.

    The maximum over the solved pixels counts as the clip level when at
    least :data:`PLATEAU_FRACTION` of the observations (and at least one per
    frame) sit within 1e-5 (relative) of it: unclipped data has one brightest
    value, a saturated sensor a plateau of them.
    """
    grey = stack.grey()
    obs = grey[:, stack.mask] if stack.mask is not None else grey.reshape(stack.k, -1)
    if obs.size == 0:
        return float("inf")
    top = float(obs.max())
    if top <= 0:
        return float("inf")
    level, need = np.float32(top * (1 - 1e-5)), max(stack.k, PLATEAU_FRACTION * obs.size)
    at_top = 0
    for frame in obs:  # frame by frame: no stack-sized temporary, and a plateau is seen after a frame or two
        at_top += int(np.count_nonzero(frame >= level))
        if at_top >= need:
            return top * (1 - 1e-5)
    return float("inf")


def robust_start(i: np.ndarray, lights: PixelLights, shadow_threshold: float):
    """The ``robust`` solver's fit of a block: ``s (n,)`` RMS intensities (1 where dark), ``g (3, n)``, ``valid (n,)``."""
    k = i.shape[0]
    s = np.sqrt(np.einsum("kn,kn->n", i, i) / np.float32(k))
    valid = s > 0
    s = np.where(valid, s, np.float32(1)).astype(np.float32)
    g = np.ascontiguousarray(robust_fit(i, lights, shadow_threshold=shadow_threshold)[0].T)
    valid &= np.einsum("cn,cn->n", g, g) > 0
    return s, g, valid


#: a pixel's constant (ambient) term is fitted only where its usable light directions tell it from the diffuse
#: term: the smallest eigenvalue of their covariance (unit directions) is at least this. Lights at one elevation
#: (a ring) see ``n.u_j`` vary only by azimuth, so a constant trades against the albedo times ``n_z`` and the slope
#: comes loose (print-checker@ring24 1.6 -> 3.1 deg with it); the zoo's ``distant24`` / ``distant50`` have 0.016,
#: ``ring24``, ``quad4`` and ``scanner4`` 0.0000; clipping the brightest observations narrows a pixel's spread
AMBIENT_SPREAD = 0.005


def ambient_pixels(geom: LobeGeometry, usable: np.ndarray) -> np.ndarray:
    """``(n,)`` float32 1 where the ``usable (k, n)`` light directions of a pixel spread by :data:`AMBIENT_SPREAD`."""
    w = usable.astype(np.float32)
    count = np.maximum(w.sum(axis=0), 1)
    u = geom.u
    mean = (matmul_cols(geom.ut, w) if geom.shared else np.einsum("ckn,kn->cn", u, w)) / count
    if geom.shared:
        second = matmul_cols(np.stack([u[:, i] * u[:, j] for i, j in _TRIU]), w)
    else:
        second = np.stack([np.einsum("kn,kn->n", u[i] * u[j], w) for i, j in _TRIU])
    cov = np.empty((w.shape[1], 3, 3))
    for row, (i, j) in enumerate(_TRIU):
        cov[:, i, j] = cov[:, j, i] = second[row] / count - mean[i] * mean[j]
    return (np.linalg.eigvalsh(cov)[:, 0] >= AMBIENT_SPREAD).astype(np.float32)


#: a pixel needs this many usable observations per unknown (normal 2 + coefficients) for the lobe fit
OBSERVATIONS_PER_UNKNOWN = 2


def refine(
    i: np.ndarray,
    s: np.ndarray,
    g0: np.ndarray,
    valid: np.ndarray,
    lights: PixelLights,
    *,
    terms: np.ndarray,
    max_iter: int,
    shadow_threshold: float,
    outlier_band: float,
    saturation: float,
    inlier_threshold: float,
    tol: float = STABLE_STEP,
    damping: tuple[float, float, float] = DAMPING,
    exact: bool = False,
) -> tuple[BlockOut, np.ndarray, np.ndarray]:
    """The sum-of-lobes fit of intensities ``i (k, n)`` (RMS ``s``) from scaled normals ``g0 (3, n)``.

    ``tol`` and ``damping`` are the Levenberg-Marquardt stop and damping
    rule of :func:`gloss_fit` (``auto`` passes its own).

    Pixels with fewer usable observations than :data:`OBSERVATIONS_PER_UNKNOWN`
    x the unknowns (2 for the normal + one per basis function: 14 for the
    default dictionary) cannot support the lobes: they keep ``g0``, scored as
    a Lambertian fit. Returns the :class:`BlockOut` (``valid`` pixels only;
    others zero), the per-pixel lobe share of the fitted intensity and
    ``fitted (n,)`` (the pixels the lobe model was fitted to).
    """
    k, npx = i.shape
    rho0 = np.sqrt(np.einsum("cn,cn->n", g0, g0))
    n0 = np.where(valid, g0 / np.where(valid, rho0, 1), np.float32([[0], [0], [1]]))
    y = i * (np.float32(1) / s)
    usable = (y >= np.float32(shadow_threshold)) & (i < np.float32(saturation))
    ambient = bool((terms == 0).all(axis=1).any())
    n_usable = usable.sum(axis=0)
    fitted = valid & (n_usable >= OBSERVATIONS_PER_UNKNOWN * (terms.shape[0] + 2 - ambient))
    g = np.where(valid, g0, 0).T.copy()
    r = y - lights.predict(g0) * (np.float32(1) / s)  # the Lambertian start's residuals, for the others
    r *= usable
    conf = ((np.abs(r) <= np.float32(inlier_threshold)) & usable).sum(axis=0) / np.float32(k)
    resid = np.sqrt(np.einsum("kn,kn->n", r, r) / np.maximum(usable.sum(axis=0), 1)) * s
    share = np.zeros(npx)
    iters = np.zeros(npx, np.int32)
    conv = np.zeros(npx, bool)
    cols = np.flatnonzero(fitted)
    if cols.size:
        geom = LobeGeometry(lights.take(cols))
        if ambient:  # the constant term is one more unknown: only where the pixel has the observations for it
            geom.ambient = ambient_pixels(geom, usable[:, cols]) * (n_usable[cols] >= OBSERVATIONS_PER_UNKNOWN
                                                                    * (terms.shape[0] + 2))
        st, w, it, cv = gloss_fit(np.ascontiguousarray(y[:, cols]), geom, n0[:, cols],
                                  np.ascontiguousarray(usable[:, cols]), terms=terms, max_iter=max_iter,
                                  outlier_band=outlier_band, tol=tol, damping=damping, exact=exact)
        inl = (np.abs(st.r) <= np.float32(inlier_threshold)) & usable[:, cols]
        conf[cols] = inl.sum(axis=0) / np.float32(k)
        resid[cols] = np.sqrt(st.cost / np.maximum(w.sum(axis=0), 1)) * s[cols]
        scale = (np.maximum(st.theta[0], 1e-6) * s[cols]).astype(np.float32)  # a pure lobe keeps its normal
        g[cols] = (st.n * scale).T
        share[cols] = np.where(st.total > 0, 1 - st.b0sum * st.theta[0] / np.maximum(st.total, 1e-30), 0)
        iters[cols], conv[cols] = it, cv
    conf = np.where(valid, conf, 0).astype(np.float32)
    return BlockOut(g, conf, np.where(valid, resid, 0).astype(np.float32), iters, conv | (valid & ~fitted)), share, fitted


def gloss_block(i: np.ndarray, lights: PixelLights, **opts) -> tuple[BlockOut, np.ndarray, np.ndarray]:
    """One block: robust start, then :func:`refine`; the :class:`BlockOut`, lobe share and ``fitted`` of valid pixels."""
    s, g, valid = robust_start(i, lights, opts["shadow_threshold"])
    out, share, fitted = refine(i, s, g, valid, lights, **opts)
    return out, share[valid], fitted[valid]
