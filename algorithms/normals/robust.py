"""Fast robust photometric stereo: trimmed start, annealed inlier trimming ("robust").

A few least-squares solves, each on the observations that the previous
solution explains, all pixels of a block at once:

1. **Trimmed start.** Per pixel, observations darker than
   ``shadow_threshold * s`` (shadows) or brighter than
   ``highlight_threshold * s`` (specular highlights) are dropped, with ``s``
   the pixel's RMS intensity; a least-squares fit on the rest is a start that
   strong highlights no longer bias (a plain least-squares start needs a wide
   extra pass to recover from them). The band is a plain comparison per
   observation: no sorting along the lights.
2. **Annealed passes.** An observation ``j`` is an inlier when it is lit (as
   above) and

       |i_j - l_j . g| <= tau_t * rho,

   with ``rho = |g| * mean_j |l_j|`` the pixel's brightest Lambertian
   intensity and ``tau_t`` an annealed schedule (default 0.2, 0.05; a third
   pass, 0.2, 0.1, 0.05, gains 0.1-0.15 deg on scenes with strong highlights
   for 25 % more time).

0. **Gate** (before 1.): one sweep fits every pixel by plain least squares;
   where every observation is lit and within the narrowest band of the
   schedule of that fit, no pass would drop one, so the plain fit is the
   result (a fixed point of the passes) and only the other pixels (shadows,
   glints, lobes: 18 % of the bench carton) are gathered for 1. and 2.
   (:func:`gated_block`).

This is a hard-redescending (L0-like) M-estimator computed by a fixed number
of weighted least-squares passes; a pass that would leave a pixel with fewer
than ``min_observations`` inliers keeps the pixel's previous solution. Each
pass is one fused sweep over the block's ``(k, n)`` intensities (prediction,
residual band, weights, and the normal equations as two BLAS products); the
residual of the final fit comes from the normal equations
(``sum w (i - l.g)^2 = sum w i^2 - g.b``), not from another sweep.

Not in the published robust-PS code; it is iteratively reweighted least
squares [1] with the hard 0/1 weights of a trimmed (L0-like) estimator, the
ideal that L1 and SBL approximate [2].

References
----------
.. [1] P. W. Holland, R. E. Welsch, "Robust regression using iteratively
   reweighted least-squares", Comm. Statistics 6(9), 813-827, 1977.
.. [2] S. Ikehata, D. Wipf, Y. Matsushita, K. Aizawa, "Robust photometric
   stereo using sparse regression", CVPR 2012, pp. 318-325.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from algorithms.normals._common import Block, default_workers
from algorithms.normals._params import CHUNK_PIXELS, MIN_OBSERVATIONS, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    BlockOut,
    PixelLights,
    matmul_cols,
    relative_step,
    sym3_apply,
    sym3_inverse,
    solve_blocks,
)
from algorithms.stack import ImageStack

DEFAULT_SCHEDULE = (0.2, 0.05)

#: a pixel whose last pass moved its normal by less than this (radians) counts as converged
STABLE_STEP = 1.7e-3

#: pixels per piece of a sweep: bounds a thread's (k, piece) scratch arrays. L2-resident pieces of
#: 4096 cost 15 % less CPU, but their many short numpy calls make the two threads wait for the GIL
#: in turn (measured on 24 x 1500 x 1500: 0.65 s with 4096, 0.53 s with 32768)
PIECE = 1 << 15

#: pixels per block (the per-pixel 3x3 work runs on whole blocks, the (k, n) work in pieces)
ROBUST_BLOCK = 1 << 16

#: largest block for near-field stacks: their (9, k, n) light planes are 9 x the block's intensities, and
#: sweeps over smaller blocks stay in cache (ring24 1500 x 1500: 0.97 s with 16384, 1.35 s with 65536)
NEAR_FIELD_BLOCK = 1 << 14

#: stands in for shadowed observations: it fails every inlier test, and weight 0 times it is 0
_DARK = np.float32(1e30)


class _Fit:
    """Per-pixel weighted least squares from its moments: ``g (3, n)``, ``ok``, and what the residual needs."""

    __slots__ = ("g", "b", "count", "wii", "ok")

    def __init__(self, a: np.ndarray, b: np.ndarray, count: np.ndarray, wii: np.ndarray):
        inv, self.ok = sym3_inverse(a)
        self.g = sym3_apply(inv, b)
        self.b, self.count, self.wii = b, count, wii

    def put(self, pixels: np.ndarray, other: "_Fit") -> None:
        """Take ``other``'s values for the pixels ``pixels`` (bool mask)."""
        for name in self.__slots__:
            getattr(self, name)[..., pixels] = getattr(other, name)[..., pixels]

    def residual_sq(self) -> np.ndarray:
        """``sum_j w_j (i_j - l_j . g)^2 = sum w i^2 - g . b`` (``A g = b``), float64, >= 0."""
        gb = np.einsum("cn,cn->n", self.g.astype(np.float64), self.b.astype(np.float64))
        return np.maximum(self.wii - gb, 0.0)


class Workspace:
    """One thread's scratch arrays, reused by every block (fresh large arrays cost page faults)."""

    def __init__(self):
        self._shape = (0, 0)
        self._block = np.empty(0, np.float32)

    def pieces(self, k: int, n: int) -> tuple[np.ndarray, ...]:
        """``(k, min(n, PIECE))`` (at least) float32 weights, weighted intensities, residuals and a bool array."""
        width = min(n, PIECE)
        if self._shape[0] != k or self._shape[1] < width:
            self._shape = (k, width)
            self._pieces = tuple(np.empty((k, width), np.float32) for _ in range(3)) + (np.empty((k, width), bool),)
        return self._pieces

    def extra(self, k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """One more ``(k, min(n, PIECE))`` (at least) float32 and bool scratch pair (``auto``'s test sweep)."""
        width = min(n, PIECE)
        have = getattr(self, "_extra", None)
        if have is None or have[0].shape[0] != k or have[0].shape[1] < width:
            self._extra = (np.empty((k, width), np.float32), np.empty((k, width), bool))
        return self._extra

    def block(self, k: int, n: int) -> np.ndarray:
        """A contiguous ``(k, n)`` float32 array."""
        if self._block.size < k * n:
            self._block = np.empty(k * n, np.float32)
        return self._block[: k * n].reshape(k, n)


def _sweep(
    i: np.ndarray,
    lights: PixelLights,
    ws: Workspace,
    *,
    start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    g: np.ndarray | None = None,
    band: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """One pass over ``i (k, n)``, piece by piece: inlier weights and their moments.

    The start pass, ``start = (raw, shadow, upper)``, writes into ``i`` the
    raw intensities with shadows (at most ``shadow (n,)``) set to
    :data:`_DARK` and takes as inliers the observations below ``upper
    (n,)``; later passes take those within ``band (n,)`` of the prediction of
    ``g (3, n)``. Returns ``A (6, n)``, ``b (3, n)``, the inlier counts and
    ``sum_j w_j i_j^2`` (float64).
    """
    k, n = i.shape
    a7 = np.empty((7, n), np.float32)
    b = np.empty((3, n), np.float32)
    wii = np.empty(n, np.float64)
    w_, wi_, r_, inl_ = ws.pieces(k, n)
    for c in range(0, n, PIECE):
        sl = slice(c, min(c + PIECE, n))
        m = sl.stop - c
        ic, w, wi, r, inl = i[:, sl], w_[:, :m], wi_[:, :m], r_[:, :m], inl_[:, :m]
        lc = lights.take(sl)
        if start is not None:
            raw, shadow, upper = start
            np.less_equal(raw[:, sl], shadow[sl], out=inl)
            np.copyto(ic, raw[:, sl])
            np.copyto(ic, _DARK, where=inl)
            np.less(ic, upper[sl], out=w)  # 0/1 weights straight from the comparison
        else:
            lc.predict(g[:, sl], out=r)
            np.subtract(ic, r, out=r)
            np.abs(r, out=r)
            np.less_equal(r, band[sl], out=w)
        np.multiply(w, ic, out=wi)
        a7[:6, sl], b[:, sl], a7[6, sl] = lc.moments(w, wi)
        wii[sl] = np.einsum("kn,kn->n", wi, ic)
    return a7[:6], b, a7[6], wii


def trimmed_block(
    i: np.ndarray,
    s: np.ndarray,
    lights: PixelLights,
    ws: Workspace,
    *,
    schedule: tuple[float, ...],
    shadow_threshold: float,
    highlight_threshold: float,
    min_observations: int,
) -> tuple[_Fit, np.ndarray]:
    """Trimmed start and annealed passes on intensities ``i (k, n)`` with RMS ``s (n,)``.

    Returns the final :class:`_Fit` and ``stable (n,)`` (the last pass moved
    ``g`` by less than :data:`STABLE_STEP`).
    """
    k, n = i.shape
    iz = ws.block(k, n)  # i with the shadows set to _DARK, by the start pass
    band = (i, np.float32(shadow_threshold) * s, np.float32(highlight_threshold) * s)
    a, b, count, wii = _sweep(iz, lights, ws, start=band)
    few = count < min_observations
    if few.any():  # too few observations in the band: start from all of them
        idx = np.flatnonzero(few)
        ic = i[:, idx]
        a[:, idx], b[:, idx], count[idx] = lights.take(idx).moments(np.ones_like(ic), ic)
        wii[idx] = np.einsum("kn,kn->n", ic, ic)
    fit = _Fit(a, b, count, wii)
    lbar = lights.mean_norm()
    stable = np.zeros(n, bool)
    for t, tau in enumerate(schedule):
        band = np.float32(tau) * np.sqrt(np.einsum("cn,cn->n", fit.g, fit.g)) * lbar
        new = _Fit(*_sweep(iz, lights, ws, g=fit.g, band=band))
        bad = ~new.ok | (new.count < min_observations)
        if t == len(schedule) - 1:
            stable = relative_step(new.g, fit.g) < STABLE_STEP
        if bad.any():  # too few inliers left (or singular): keep the previous solution
            new.put(bad, fit)
            stable |= bad
        fit = new
    return fit, stable


def _plain_sweep(i: np.ndarray, s: np.ndarray, lights: PixelLights, ws: Workspace, *, shadow_threshold: float,
                 tau: float, extra: Callable | None = None) -> tuple[_Fit, np.ndarray]:
    """The plain least-squares fit of every pixel and the gate of :func:`gated_block`, in one sweep.

    Per piece of ``i (k, n)``: ``g = (L^T L)^-1 L^T i`` (one product for
    shared lights, the per-pixel 3 x 3 solve for near-field ones), the
    residuals ``r = i - l . g`` and their extremes, the darkest observation
    and the exact residual sum of squares. ``extra(sl, i, g, r, |r| max,
    i min)`` (``auto``'s lobe test; the arguments are the piece's) runs on
    the same piece while it is in cache. Returns the fit (``count`` = ``k``; ``wii`` set so that
    :meth:`_Fit.residual_sq` is the exact residual) and ``easy (n,)``: the
    pixels whose observations are all lit (above ``shadow_threshold`` x
    ``s``) and all within ``tau`` x ``|g| mean|l|`` of the fit, the
    narrowest band of the passes, so no pass of :func:`trimmed_block` would
    drop any: the plain fit is then a fixed point of the passes.
    """
    k, n = i.shape
    g = np.empty((3, n), np.float32)
    ok = np.ones(n, bool)
    rabs, imin, rr = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float64)
    r_ = ws.pieces(k, n)[2]
    b = None if lights.shared else np.empty((3, n), np.float64)
    if lights.shared:  # one pseudo-inverse for every pixel
        a6 = lights.o6.sum(axis=1, dtype=np.float64)[:, None]
        inv6, ok[:] = sym3_inverse(a6)  # coplanar lights: no pixel passes the gate (the passes flag them)
        pinv = sym3_apply(inv6, lights.l.T.astype(np.float64)).astype(np.float32)
    for c in range(0, n, PIECE):
        sl = slice(c, min(c + PIECE, n))
        ic, r, lc = i[:, sl], r_[:, : sl.stop - c], lights.take(sl)
        if lights.shared:
            matmul_cols(pinv, ic, g[:, sl])
        else:
            inv, ok[sl] = sym3_inverse(lc.o6.sum(axis=1))
            b[:, sl] = lc.weighted_sum(ic)
            g[:, sl] = sym3_apply(inv, b[:, sl])
        lc.predict(g[:, sl], out=r)
        np.subtract(ic, r, out=r)
        rabs[sl] = np.maximum(r.max(axis=0), -r.min(axis=0))
        imin[sl] = ic.min(axis=0)
        rr[sl] = np.einsum("kn,kn->n", r, r)
        if extra is not None:
            extra(sl, ic, g[:, sl], r, rabs[sl], imin[sl])
    fit = object.__new__(_Fit)
    fit.b = sym3_apply(np.broadcast_to(a6, (6, n)), g.astype(np.float64)) if lights.shared else b
    fit.g, fit.ok, fit.count = g, ok, np.full(n, np.float32(k))
    fit.wii = rr + np.einsum("cn,cn->n", g.astype(np.float64), fit.b)
    rho = np.sqrt(np.einsum("cn,cn->n", g, g)) * lights.mean_norm()
    easy = ok & (imin > np.float32(shadow_threshold) * s) & (rabs <= np.float32(tau) * rho)
    return fit, easy


def gated_block(i: np.ndarray, s: np.ndarray, lights: PixelLights, ws: Workspace, *, extra: Callable | None = None,
                **trim) -> tuple[_Fit, np.ndarray, np.ndarray]:
    """:func:`trimmed_block` (its keyword arguments ``trim``), run only where a plain fit does not explain every observation.

    One sweep (:func:`_plain_sweep`) fits every pixel by plain least squares
    and keeps that fit where all observations are lit and within the
    narrowest band of the schedule (most pixels of a board: Lambertian
    within noise, no shadow, no glint): there the trimmed passes would keep
    every observation, so they are skipped. The other pixels are gathered
    and get the trimmed start and the passes. Returns the fit, ``stable
    (n,)`` and ``easy (n,)`` (the pixels that kept the plain fit).
    """
    fit, easy = _plain_sweep(i, s, lights, ws, shadow_threshold=trim["shadow_threshold"], tau=trim["schedule"][-1],
                             extra=extra)
    stable = easy.copy()
    hard = np.flatnonzero(~easy)
    if hard.size:
        sub, stable[hard] = trimmed_block(np.take(i, hard, axis=1), s[hard], lights.take(hard), ws, **trim)
        for name in _Fit.__slots__:
            getattr(fit, name)[..., hard] = getattr(sub, name)
    return fit, stable, easy


@dataclass(frozen=True)
class RobustParams(SolverParams):
    """Parameters of ``robust`` (trimmed start, annealed inlier trimming)."""

    schedule: tuple[float, ...] = param(
        DEFAULT_SCHEDULE, "Residual thresholds of the successive passes, as fractions of the pixel's brightest "
                          "Lambertian intensity ``|g| mean|l|`` (relative, so exposure-invariant). Its length is "
                          "the number of passes after the trimmed start.", gt=0)
    shadow_threshold: float = param(0.05, "Observations darker than this fraction of the pixel's RMS intensity "
                                          "are shadows, excluded from every fit.", ge=0, lt=1)
    highlight_threshold: float = param(
        1.3, "Observations brighter than this multiple of the pixel's RMS intensity are excluded from the start "
             "(a Lambertian pixel under lights spread over the hemisphere peaks near 1.3-1.5 x its RMS).", gt=1)
    min_observations: int = MIN_OBSERVATIONS(4, "A fit on fewer observations keeps the pixel's previous solution "
                                                "(the start then uses all observations).")
    chunk_pixels: int = CHUNK_PIXELS(ROBUST_BLOCK)
    workers: int | None = WORKERS()


@register("robust", params=RobustParams)
def solve_robust(stack: ImageStack, p: RobustParams) -> NormalResult:
    """Fast robust normals: trimmed least-squares start, then annealed inlier trimming.

    Grey or colour stack; distant or near-field lights (per-pixel light
    vectors). Near-field stacks use blocks of at most
    :data:`NEAR_FIELD_BLOCK` pixels (``stats['params']`` hold the block used).

    Returns
    -------
    NormalResult
        ``confidence`` = final inlier fraction; ``residual`` = RMS inlier
        residual (intensity units); ``stats['iterations']`` = passes after
        the start, ``converged_fraction`` = pixels whose last pass moved the
        normal by less than 0.1 degree.
    """
    nw = default_workers(p.workers)
    schedule = p.schedule
    passes = np.int32(len(schedule))
    opts = dict(schedule=schedule, shadow_threshold=p.shadow_threshold, highlight_threshold=p.highlight_threshold,
                min_observations=p.min_observations)

    local = threading.local()  # one Workspace per worker thread

    def kernel(blk: Block, lights: PixelLights) -> BlockOut:
        i = blk.intensities
        k = np.float32(i.shape[0])
        s = np.sqrt(np.einsum("kn,kn->n", i, i) / k)  # RMS intensity per pixel
        if not hasattr(local, "ws"):
            local.ws = Workspace()
        fit, stable, _ = gated_block(i, s, lights, local.ws, **opts)
        valid = (s > 0) & fit.ok
        resid = np.sqrt(fit.residual_sq() / np.maximum(fit.count, 1))
        g = fit.g.T.copy()
        g[~valid] = 0
        return BlockOut(g, np.where(valid, fit.count / k, 0).astype(np.float32),
                        np.where(valid, resid, 0).astype(np.float32), np.full(i.shape[1], passes), stable & valid)

    block = p.chunk_pixels if stack.lights.is_distant else min(p.chunk_pixels, NEAR_FIELD_BLOCK)
    res, summary = solve_blocks(stack, kernel, chunk_pixels=block, workers=nw)
    res.stats.update(
        method="robust",
        params={**p.as_dict(), "chunk_pixels": block, "workers": nw},
        light_model=stack.lights.kind,
        **summary,
    )
    return res
