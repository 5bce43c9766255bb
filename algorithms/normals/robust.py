"""Fast robust photometric stereo: annealed inlier trimming ("robust").

A few least-squares solves, each on the observations that the previous
solution explains: an observation ``j`` of a pixel is an inlier when

    |i_j - l_j . g| <= tau_t * rho    and    i_j > shadow_threshold * rho,

with ``rho = |g| * mean_j |l_j|`` the pixel's brightest Lambertian intensity
and ``tau_t`` an annealed schedule (default 0.5, 0.2, 0.1, 0.05): the first
wide pass drops gross outliers (strong highlights, cast shadows) that bias
the least-squares start, the later narrow passes drop the weak ones. This is
a hard-redescending (L0-like) M-estimator computed by a fixed number of
weighted least-squares passes: no per-pixel sorting, no per-pixel loop, the
cost of about five L2 solves. A pass that would leave a pixel with fewer than
``min_observations`` inliers keeps the pixel's previous solution.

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

import numpy as np

from algorithms.normals._common import Block
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    ROBUST_CHUNK,
    BlockOut,
    PixelLights,
    check_common,
    finish_g,
    normalise,
    relative_step,
    solve_blocks,
)
from algorithms.stack import ImageStack

DEFAULT_SCHEDULE = (0.5, 0.2, 0.1, 0.05)

#: a pixel whose last pass moved its normal by less than this (radians) counts as converged
STABLE_STEP = 1.7e-3


def trimmed_block(
    y: np.ndarray,
    lights: PixelLights,
    *,
    schedule: tuple[float, ...],
    shadow_threshold: float,
    min_observations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Annealed trimming on normalised intensities ``y (k, n)``.

    Returns ``gT (3, n)``, final inlier weights ``w (k, n)`` float32,
    ``ok (n,)`` and ``stable (n,)`` (last pass moved ``g`` by less than
    :data:`STABLE_STEP`).
    """
    w = np.ones_like(y)
    g, ok, _ = lights.solve(None, y)
    lbar = lights.mean_norm()
    step = np.full(y.shape[1], np.inf, np.float32)
    ts = np.float32(shadow_threshold)
    r = np.empty_like(y)
    for tau in schedule:
        rho = np.sqrt(np.einsum("cn,cn->n", g, g)) * lbar
        np.subtract(y, lights.predict(g), out=r)
        np.abs(r, out=r)
        inl = r <= np.float32(tau) * rho
        inl &= y > ts * rho
        w_new = inl.astype(np.float32)
        g_new, ok_new, _ = lights.solve(w_new, y)
        ok_new &= inl.sum(axis=0) >= min_observations
        bad = ~ok_new
        if bad.any():  # too few inliers left: keep the previous solution
            g_new[:, bad] = g[:, bad]
            w_new[:, bad] = w[:, bad]
        step = relative_step(g_new, g)
        g, w = g_new, w_new
        ok |= ok_new
    return g, w, ok, step < STABLE_STEP


@register("robust")
def solve_robust(
    stack: ImageStack,
    *,
    schedule: tuple[float, ...] = DEFAULT_SCHEDULE,
    shadow_threshold: float = 0.05,
    min_observations: int = 4,
    chunk_pixels: int = ROBUST_CHUNK,
    workers: int | None = None,
) -> NormalResult:
    """Fast robust normals by annealed inlier trimming.

    Parameters
    ----------
    stack : ImageStack
        Grey or colour stack; distant or near-field lights (per-pixel light
        vectors).
    schedule : tuple of float
        Residual thresholds of the successive passes, as fractions of the
        pixel's brightest Lambertian intensity ``|g| mean|l|`` (relative, so
        exposure-invariant). Its length is the number of passes after the
        least-squares start.
    shadow_threshold : float
        Observations darker than this fraction of ``|g| mean|l|`` are shadows.
    min_observations : int
        A pass that leaves fewer inliers keeps the pixel's previous solution.
    chunk_pixels : int
        Pixels per block.
    workers : int, optional
        Threads over blocks (default: the CPUs available).

    Returns
    -------
    NormalResult
        ``confidence`` = final inlier fraction; ``residual`` = RMS inlier
        residual (intensity units); ``stats['iterations']`` = passes,
        ``converged_fraction`` = pixels whose last pass moved the normal by
        less than 0.1 degree.
    """
    schedule = tuple(float(t) for t in schedule)
    if not schedule or not all(np.isfinite(t) and t > 0 for t in schedule):
        raise ValueError(f"schedule must be a non-empty sequence of positive thresholds, got {schedule!r}")
    if not (0 <= shadow_threshold < 1):
        raise ValueError(f"shadow_threshold must be in [0, 1), got {shadow_threshold}")
    if min_observations < 3:
        raise ValueError(f"min_observations must be >= 3, got {min_observations}")
    nw = check_common(stack, chunk_pixels=chunk_pixels, workers=workers, max_iter=len(schedule), tol=1.0)
    passes = np.int32(len(schedule))

    def kernel(blk: Block) -> BlockOut:
        y, s, valid = normalise(blk.intensities)
        lights = PixelLights(blk.lights)
        g, w, ok, stable = trimmed_block(
            y, lights, schedule=schedule, shadow_threshold=shadow_threshold, min_observations=min_observations
        )
        valid &= ok
        cnt = w.sum(axis=0)
        r = (y - lights.predict(g)) * w
        resid = np.where(valid, np.sqrt(np.einsum("kn,kn->n", r, r) / np.maximum(cnt, 1)) * s, 0)
        conf = np.where(valid, cnt / np.float32(y.shape[0]), 0)
        return BlockOut(finish_g(g, s, valid), conf.astype(np.float32), resid.astype(np.float32),
                        np.full(y.shape[1], passes), stable & valid)

    res, summary = solve_blocks(stack, kernel, chunk_pixels=chunk_pixels, workers=nw)
    res.stats.update(
        method="robust",
        params={"schedule": list(schedule), "shadow_threshold": shadow_threshold,
                "min_observations": min_observations, "chunk_pixels": chunk_pixels, "workers": nw},
        light_model=stack.lights.kind,
        **summary,
    )
    return res
