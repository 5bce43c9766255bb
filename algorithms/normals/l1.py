"""L1 residual minimisation (Ikehata et al., CVPR 2012), vectorised IRLS.

For each pixel solve ``min_g sum_j |i_j - l_j . g|``: shadows and specular
highlights are sparse, large residuals that the L1 norm tolerates where L2
does not. The minimiser is found by iteratively reweighted least squares
(weights ``1 / max(|r_j|, delta)``), all pixels of a block at once: each
iteration is a batch of 3x3 weighted normal equations. Pixels whose solution
moves by less than ``tol`` (relative) are frozen and dropped from the active
set, so the cost falls as pixels converge; the budget is ``max_iter``.

References
----------
.. [1] S. Ikehata, D. Wipf, Y. Matsushita, K. Aizawa, "Robust photometric
   stereo using sparse regression", CVPR 2012, pp. 318-325.
.. [2] I. Daubechies, R. DeVore, M. Fornasier, C. S. Gunturk, "Iteratively
   reweighted least squares minimization for sparse recovery", Comm. Pure
   Appl. Math. 63(1), 2010.
"""

from __future__ import annotations

import numpy as np

from algorithms.normals._common import Block
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    ROBUST_CHUNK,
    COMPACT_BELOW,
    BlockOut,
    PixelLights,
    Scratch,
    check_common,
    finish_g,
    inlier_summary,
    normalise,
    relative_step,
    solve_blocks,
)
from algorithms.stack import ImageStack


def l1_block(
    y: np.ndarray, lights: PixelLights, *, max_iter: int, tol: float, delta: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """IRLS for ``min_g ||y - L g||_1`` on normalised intensities ``y (k, n)``.

    A pixel's result is frozen when it converges; the active columns are
    compacted once fewer than :data:`COMPACT_BELOW`
    of them still iterate (pixels are independent, so only the cost changes).

    Returns ``gT (3, n)``, ``ok (n,)`` (non-singular), ``iterations (n,)`` and
    ``converged (n,)``.
    """
    k, n = y.shape
    g, ok, _ = lights.solve(None, y)  # least-squares start
    iters = np.zeros(n, np.int32)
    conv = np.zeros(n, bool)
    act = np.flatnonzero(ok)
    live = np.ones(act.size, bool)
    ya, la, ga = y[:, act], lights.take(act), g[:, act]
    dlt = np.float32(delta)
    w_buf = Scratch(k, act.size)
    for _ in range(max_iter):
        if act.size == 0:
            break
        w = la.predict(ga, out=w_buf.view(act.size))
        np.subtract(ya, w, out=w)
        np.abs(w, out=w)
        np.maximum(w, dlt, out=w)
        np.reciprocal(w, out=w)
        gn, okn, _ = la.solve(w, ya, double=True)
        gn[:, ~okn] = ga[:, ~okn]
        step = relative_step(gn, ga)
        fin = act[live]
        iters[fin] += 1
        g[:, fin] = gn[:, live]
        done = live & ((step <= tol) | ~okn)
        conv[act[done & okn]] = True
        live &= ~done
        ga = gn
        n_live = int(live.sum())
        if n_live == 0:
            break
        if n_live < COMPACT_BELOW * act.size:
            act, ya, ga, la = act[live], ya[:, live], ga[:, live], la.take(live)
            live = np.ones(n_live, bool)
    return g, ok, iters, conv


@register("l1")
def solve_l1(
    stack: ImageStack,
    *,
    max_iter: int = 100,
    tol: float = 1e-5,
    delta: float = 1e-4,
    inlier_threshold: float = 0.05,
    chunk_pixels: int = ROBUST_CHUNK,
    workers: int | None = None,
) -> NormalResult:
    """Per-pixel L1 residual minimisation.

    Parameters
    ----------
    stack : ImageStack
        Grey or colour stack (colour averaged to grey); distant lights or
        near-field lights (then each pixel uses its own light vectors).
    max_iter : int
        IRLS iteration budget per pixel.
    tol : float
        A pixel has converged when ``|g_new - g| / |g| <= tol``.
    delta : float
        Residual floor of the IRLS weights ``1 / max(|r|, delta)``, as a
        fraction of the pixel's RMS intensity (smooths the L1 norm below it).
    inlier_threshold : float
        For ``confidence``: an observation is an inlier if its residual is at
        most this fraction of the pixel's RMS intensity.
    chunk_pixels : int
        Pixels per block (bounds the working memory).
    workers : int, optional
        Threads over blocks (default: the CPUs available).

    Returns
    -------
    NormalResult
        ``confidence`` = inlier fraction; ``residual`` = RMS inlier residual;
        ``stats`` hold ``iterations`` (max), ``mean_iterations`` and
        ``converged_fraction``.
    """
    nw = check_common(stack, chunk_pixels=chunk_pixels, workers=workers, max_iter=max_iter, tol=tol)
    if not (delta > 0):
        raise ValueError(f"delta must be > 0, got {delta}")

    def kernel(blk: Block, lights: PixelLights) -> BlockOut:
        y, s, valid = normalise(blk.intensities)
        g, ok, iters, conv = l1_block(y, lights, max_iter=max_iter, tol=tol, delta=delta)
        valid &= ok
        conf, resid = inlier_summary(y, lights.predict(g), s, valid, inlier_threshold)
        return BlockOut(finish_g(g, s, valid), conf, resid, iters, conv)

    res, summary = solve_blocks(stack, kernel, chunk_pixels=chunk_pixels, workers=nw)
    res.stats.update(
        method="l1",
        params={"max_iter": max_iter, "tol": tol, "delta": delta, "inlier_threshold": inlier_threshold,
                "chunk_pixels": chunk_pixels, "workers": nw},
        light_model=stack.lights.kind,
        **summary,
    )
    return res
