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
   intensity and ``tau_t`` an annealed schedule (default 0.2, 0.1, 0.05).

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

import numpy as np

from algorithms.normals._common import Block
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    ROBUST_CHUNK,
    BlockOut,
    PixelLights,
    check_common,
    relative_step,
    sym3_apply,
    sym3_inverse,
    solve_blocks,
)
from algorithms.stack import ImageStack

DEFAULT_SCHEDULE = (0.2, 0.1, 0.05)

#: a pixel whose last pass moved its normal by less than this (radians) counts as converged
STABLE_STEP = 1.7e-3


class _Fit:
    """Per-pixel weighted least-squares state: ``g (3, n)``, ``A (6, n)``, ``b (3, n)``, counts, ``sum w i^2``."""

    __slots__ = ("g", "a", "b", "count", "wii", "ok")

    def __init__(self, lights: PixelLights, w: np.ndarray, i: np.ndarray, wi: np.ndarray):
        np.multiply(w, i, out=wi)
        self.a, self.b, self.count = lights.moments(w, wi)
        self.wii = np.einsum("kn,kn->n", wi, i)
        inv, self.ok = sym3_inverse(self.a)
        self.g = sym3_apply(inv, self.b)

    def put(self, pixels: np.ndarray, other: "_Fit", cols: np.ndarray | slice = slice(None)) -> None:
        """Take ``other``'s values ``[..., cols]`` for the pixels ``pixels`` (index or mask)."""
        for name in self.__slots__:
            getattr(self, name)[..., pixels] = getattr(other, name)[..., cols]

    def residual_sq(self) -> np.ndarray:
        """``sum_j w_j (i_j - l_j . g)^2 = sum w i^2 - g . b`` (``A g = b``), float64, >= 0."""
        gb = np.einsum("cn,cn->n", self.g.astype(np.float64), self.b.astype(np.float64))
        return np.maximum(self.wii - gb, 0.0)


class Workspace:
    """Reusable ``(k, n)`` scratch arrays of one thread (fresh large arrays cost page faults every pass)."""

    def __init__(self):
        self._f32 = np.empty(0, np.float32)
        self._bool = np.empty(0, bool)

    def arrays(self, k: int, n: int) -> tuple[np.ndarray, ...]:
        """Contiguous ``(k, n)`` views: three float32 and two bool arrays."""
        size = k * n
        if self._f32.size < 3 * size:
            self._f32 = np.empty(3 * size, np.float32)
            self._bool = np.empty(2 * size, bool)
        f, b = self._f32, self._bool
        return (f[:size].reshape(k, n), f[size:2 * size].reshape(k, n), f[2 * size:3 * size].reshape(k, n),
                b[:size].reshape(k, n), b[size:2 * size].reshape(k, n))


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
    w, wi, r, lit, inl = ws.arrays(*i.shape)
    np.greater(i, np.float32(shadow_threshold) * s, out=lit)
    np.less(i, np.float32(highlight_threshold) * s, out=inl)
    inl &= lit  # lit, and not a highlight
    np.copyto(w, inl)
    fit = _Fit(lights, w, i, wi)
    few = np.flatnonzero(~fit.ok | (fit.count < min_observations))
    if few.size:  # too few observations in the band: start from all of them
        ones = np.ones((i.shape[0], few.size), np.float32)
        fit.put(few, _Fit(lights.take(few), ones, i[:, few], np.empty_like(ones)))
    lbar = lights.mean_norm()
    stable = np.zeros(i.shape[1], bool)
    for t, tau in enumerate(schedule):
        band = np.float32(tau) * np.sqrt(np.einsum("cn,cn->n", fit.g, fit.g)) * lbar
        lights.predict(fit.g, out=r)
        np.subtract(i, r, out=r)
        np.abs(r, out=r)
        np.less_equal(r, band, out=inl)
        inl &= lit
        np.copyto(w, inl)
        new = _Fit(lights, w, i, wi)
        bad = ~new.ok | (new.count < min_observations)
        if t == len(schedule) - 1:
            stable = relative_step(new.g, fit.g) < STABLE_STEP
        if bad.any():  # too few inliers left (or singular): keep the previous solution
            new.put(bad, fit, bad)
            stable |= bad
        fit = new
    return fit, stable


@register("robust")
def solve_robust(
    stack: ImageStack,
    *,
    schedule: tuple[float, ...] = DEFAULT_SCHEDULE,
    shadow_threshold: float = 0.05,
    highlight_threshold: float = 1.3,
    min_observations: int = 4,
    chunk_pixels: int = ROBUST_CHUNK,
    workers: int | None = None,
) -> NormalResult:
    """Fast robust normals: trimmed least-squares start, then annealed inlier trimming.

    Parameters
    ----------
    stack : ImageStack
        Grey or colour stack; distant or near-field lights (per-pixel light
        vectors).
    schedule : tuple of float
        Residual thresholds of the successive passes, as fractions of the
        pixel's brightest Lambertian intensity ``|g| mean|l|`` (relative, so
        exposure-invariant). Its length is the number of passes after the
        trimmed start.
    shadow_threshold : float
        Observations darker than this fraction of the pixel's RMS intensity
        are shadows, excluded from every fit.
    highlight_threshold : float
        Observations brighter than this multiple of the pixel's RMS intensity
        are excluded from the start (> 1; a Lambertian pixel under lights
        spread over the hemisphere peaks near 1.3-1.5 x its RMS).
    min_observations : int
        A fit on fewer observations keeps the pixel's previous solution (the
        start then uses all observations).
    chunk_pixels : int
        Pixels per block.
    workers : int, optional
        Threads over blocks (default: the CPUs available).

    Returns
    -------
    NormalResult
        ``confidence`` = final inlier fraction; ``residual`` = RMS inlier
        residual (intensity units); ``stats['iterations']`` = passes after
        the start, ``converged_fraction`` = pixels whose last pass moved the
        normal by less than 0.1 degree.
    """
    schedule = tuple(float(t) for t in schedule)
    if not schedule or not all(np.isfinite(t) and t > 0 for t in schedule):
        raise ValueError(f"schedule must be a non-empty sequence of positive thresholds, got {schedule!r}")
    if not (0 <= shadow_threshold < 1):
        raise ValueError(f"shadow_threshold must be in [0, 1), got {shadow_threshold}")
    if not (np.isfinite(highlight_threshold) and highlight_threshold > 1):
        raise ValueError(f"highlight_threshold must be a number > 1, got {highlight_threshold}")
    if min_observations < 3:
        raise ValueError(f"min_observations must be >= 3, got {min_observations}")
    nw = check_common(stack, chunk_pixels=chunk_pixels, workers=workers, max_iter=len(schedule), tol=1.0)
    passes = np.int32(len(schedule))
    opts = dict(schedule=schedule, shadow_threshold=shadow_threshold, highlight_threshold=highlight_threshold,
                min_observations=min_observations)

    local = threading.local()

    def kernel(blk: Block, lights: PixelLights) -> BlockOut:
        i = blk.intensities
        k = np.float32(i.shape[0])
        s = np.sqrt(np.einsum("kn,kn->n", i, i) / k)  # RMS intensity per pixel
        if not hasattr(local, "ws"):
            local.ws = Workspace()
        fit, stable = trimmed_block(i, s, lights, local.ws, **opts)
        valid = (s > 0) & fit.ok
        resid = np.sqrt(fit.residual_sq() / np.maximum(fit.count, 1))
        g = fit.g.T.copy()
        g[~valid] = 0
        return BlockOut(g, np.where(valid, fit.count / k, 0).astype(np.float32),
                        np.where(valid, resid, 0).astype(np.float32), np.full(i.shape[1], passes), stable & valid)

    res, summary = solve_blocks(stack, kernel, chunk_pixels=chunk_pixels, workers=nw)
    res.stats.update(
        method="robust",
        params={"schedule": list(schedule), "shadow_threshold": shadow_threshold,
                "highlight_threshold": highlight_threshold, "min_observations": min_observations,
                "chunk_pixels": chunk_pixels, "workers": nw},
        light_model=stack.lights.kind,
        **summary,
    )
    return res
