"""Fast robust photometric stereo: trimmed start, annealed inlier trimming ("robust").

A few least-squares solves, each on the observations that the previous
solution explains, per pixel (a compiled kernel over the pixels of a block):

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

0. **Gate** (before 1.): a plain least-squares fit of every pixel; where
   every observation is lit and within the narrowest band of the schedule of
   that fit, no pass would drop one, so the plain fit is the result (a fixed
   point of the passes) and only the other pixels (shadows, glints, lobes:
   18 % of the bench carton) get 1. and 2.

This is a hard-redescending (L0-like) M-estimator computed by a fixed number
of weighted least-squares passes; a pass that would leave a pixel with fewer
than ``min_observations`` inliers keeps the pixel's previous solution. The
whole gated fit is one compiled per-pixel kernel
(:func:`algorithms.normals._gate_kernel.gate_block`, numba): each pixel's
``k`` observations are read once and every pass runs on them in cache; the
residual of the final fit comes from the normal equations (``sum w (i -
l.g)^2 = sum w i^2 - g.b``).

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

from dataclasses import dataclass

import numpy as np

from algorithms.normals._common import Block, default_workers
from algorithms.normals._params import CHUNK_PIXELS, MIN_OBSERVATIONS, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import BlockOut, PixelLights, solve_blocks
from algorithms.stack import ImageStack

DEFAULT_SCHEDULE = (0.2, 0.05)

#: pixels per block of distant stacks (one kernel call each)
ROBUST_BLOCK = 1 << 16

#: largest block for near-field stacks (their (3, k, n) light planes are 3 x the block's intensities)
NEAR_FIELD_BLOCK = 1 << 14


def light_planes(lights: PixelLights | np.ndarray) -> tuple[np.ndarray, bool]:
    """The ``(3, k, m)`` float32 light planes the kernels read and whether they are shared (``m = 1``).

    ``lights``: a :class:`PixelLights`, a shared ``(k, 3)`` matrix or per-pixel ``(3, k, n)`` planes.
    """
    if isinstance(lights, PixelLights):
        lights = lights.l
    if lights.ndim == 2:
        return np.ascontiguousarray(lights.T[:, :, None], dtype=np.float32), True
    return np.ascontiguousarray(lights, dtype=np.float32), False


def robust_fit(i: np.ndarray, lights: PixelLights | np.ndarray, *, schedule: tuple[float, ...] = DEFAULT_SCHEDULE,
               shadow_threshold: float = 0.05, highlight_threshold: float = 1.3,
               min_observations: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``robust``'s gated fit of one block of intensities ``i (k, n)`` (float32) under ``lights`` (:func:`light_planes`).

    Returns ``g (n, 3)`` float32 scaled normals (zero where a pixel is dark
    or its fit singular), ``confidence (n,)`` (inlier fraction), ``residual
    (n,)`` (RMS inlier residual, intensity units) and ``stable (n,)`` (the
    last pass moved ``g`` by less than 0.1 deg, or the gate kept the plain
    fit).
    """
    from algorithms.normals._gate_kernel import gate_block  # numba: imported when a solve runs, not at boot

    planes, shared = light_planes(lights)
    k, n = i.shape
    g = np.empty((n, 3), np.float32)
    conf, resid, stable = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, bool)
    none = np.empty(0, np.float64)
    gate_block(i if i.dtype == np.float32 else i.astype(np.float32), planes, shared, np.asarray(schedule, np.float64),
               np.array([shadow_threshold, highlight_threshold, min_observations], np.float64), none, False, none,
               np.empty(0, np.int64), g, conf, resid, stable, np.empty(0, np.int8), np.empty((0, 3), np.float32))
    return g, conf, resid, stable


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
    passes = np.int32(len(p.schedule))
    opts = dict(schedule=p.schedule, shadow_threshold=p.shadow_threshold, highlight_threshold=p.highlight_threshold,
                min_observations=p.min_observations)

    def kernel(blk: Block, lights: np.ndarray) -> BlockOut:
        g, conf, resid, stable = robust_fit(blk.intensities, lights, **opts)
        return BlockOut(g, conf, resid, np.full(g.shape[0], passes), stable)

    block = p.chunk_pixels if stack.lights.is_distant else min(p.chunk_pixels, NEAR_FIELD_BLOCK)
    res, summary = solve_blocks(stack, kernel, chunk_pixels=block, workers=nw, raw_lights=True)
    res.stats.update(
        method="robust",
        params={**p.as_dict(), "chunk_pixels": block, "workers": nw},
        light_model=stack.lights.kind,
        **summary,
    )
    return res
