"""Robust PCA photometric stereo (Wu et al., ACCV 2010) by inexact ALM.

The ``(k, n)`` observation matrix ``D`` of a Lambertian object under shared
distant lights has rank 3; shadows and highlights are a sparse error. Robust
PCA splits ``D = A + E`` by ``min ||A||_* + lambda ||E||_1`` (principal
component pursuit), solved with the inexact augmented Lagrange multiplier
method of Lin, Chen and Ma; the normals are the least-squares solution on the
low-rank part ``A``.

Fast and memory-bounded
-----------------------
* The singular value thresholding works on the small side: the ``k x k``
  Gram matrix ``X X^T`` (accumulated in float64 over pixel chunks) gives
  ``U`` and ``sigma`` by an eigen-decomposition, and the thresholded matrix is
  ``A = U diag(max(sigma - 1/mu, 0) / sigma) U^T X`` — one ``k x k`` matrix
  applied chunk by chunk. No ``k x n`` SVD.
* The iteration keeps only two ``k x n`` float32 arrays: the SVT input ``X``
  and the scaled multiplier ``W = Y / mu`` (the multiplier satisfies
  ``Y_t = mu_t (X_t - A_t)``, so ``A``, ``E`` and ``Y`` are never stored),
  one pass over the chunks per iteration, on several threads.

Near-field lights
-----------------
The low-rank model needs lights shared by all pixels, which near-field LEDs
do not give. For a near-field stack the observations are first divided by
each light vector's length at the pixel (the inverse-square and ``cos^mu``
fall-off), and the decomposition runs independently on square tiles of
``tile`` pixels, where the light directions vary by a few degrees only; the
normals come from a per-pixel least-squares solve on ``A`` with each pixel's
own light vectors.

References
----------
.. [1] L. Wu, A. Ganesh, B. Shi, Y. Matsushita, Y. Wang, Y. Ma, "Robust
   photometric stereo via low-rank matrix completion and recovery", ACCV 2010.
.. [2] Z. Lin, M. Chen, Y. Ma, "The augmented Lagrange multiplier method for
   exact recovery of corrupted low-rank matrices", UIUC UILU-ENG-09-2215, 2009
   (arXiv:1009.5055).
.. [3] E. J. Candes, X. Li, Y. Ma, J. Wright, "Robust principal component
   analysis?", J. ACM 58(3), 2011 (``lambda = 1 / sqrt(max(k, n))``).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from algorithms.normals._common import ResultBuilder
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    ROBUST_CHUNK,
    BlockOut,
    PixelLights,
    check_common,
    finish_g,
    BlockPool,
    inlier_summary,
    normalise,
    solve_blocks,
)
from algorithms.stack import ImageStack

#: pixels per column chunk of the ALM passes (k x 65536 float32 = 6 MB for k = 24)
RPCA_CHUNK = 1 << 16


def _gram(x: np.ndarray) -> np.ndarray:
    return (x @ x.T).astype(np.float64)


def ialm(
    d: np.ndarray,
    emit: Callable[[slice, np.ndarray], None],
    *,
    lam: float | None,
    tol: float,
    max_iter: int,
    rho: float,
    chunk: int,
    workers: int,
) -> dict:
    """Inexact ALM for ``min ||A||_* + lam ||E||_1  s.t.  d = A + E``.

    Parameters
    ----------
    d : (k, n) float32
    emit : callable
        ``emit(columns, A_chunk)`` receives the low-rank part of every column
        chunk at every iteration; the last call per chunk is the result.
    lam : float, optional
        Default ``1 / sqrt(max(k, n))``.
    tol : float
        Stop when ``||d - A - E||_F / ||d||_F < tol``.

    Returns
    -------
    dict
        ``iterations``, ``converged``, ``rank`` (of the last ``A``),
        ``lambda``, ``stop_criterion``.
    """
    with BlockPool(workers) as pool:
        return _ialm(d, emit, pool, lam=lam, tol=tol, max_iter=max_iter, rho=rho, chunk=chunk)


def _ialm(d, emit, pool: BlockPool, *, lam, tol, max_iter, rho, chunk) -> dict:
    k, n = d.shape
    lam = 1.0 / np.sqrt(max(k, n)) if lam is None else float(lam)
    spans = [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]
    g0 = sum(pool.imap(lambda sl: _gram(d[:, sl]), spans))
    norm_two = float(np.sqrt(max(np.linalg.eigvalsh(g0)[-1], 0.0)))
    d_norm = float(np.sqrt(np.trace(g0)))
    if norm_two == 0:
        for sl in spans:
            emit(sl, np.zeros_like(d[:, sl]))
        return {"iterations": 0, "converged": True, "rank": 0, "lambda": lam, "stop_criterion": 0.0}
    norm_inf = float(np.abs(d).max()) / lam
    mu = 1.25 / norm_two
    mu_bar = mu * 1e7
    x = np.empty_like(d)
    w = np.empty_like(d)
    c0 = np.float32(1.0 / (max(norm_two, norm_inf) * mu))  # Y_0 / mu_1 = d / (J mu_1)

    def first(sl: slice) -> np.ndarray:  # A_0 = 0, E_1 = soft(d + W_1, lam / mu)
        ds = d[:, sl]
        wi = np.multiply(ds, c0, out=w[:, sl])
        t = ds + wi
        np.clip(t, -lam / mu, lam / mu, out=t)
        xs = x[:, sl]
        np.copyto(xs, t)  # X_1 = d - E_1 + W_1 = clip(d + W_1)
        return _gram(xs)

    gram = sum(pool.imap(first, spans))
    it = 0
    crit = np.inf
    rank = 0
    while it < max_iter:
        it += 1
        ev, u = np.linalg.eigh(gram)
        sig = np.sqrt(np.maximum(ev, 0.0))
        keep = sig > 1.0 / mu
        rank = int(keep.sum())
        f = np.where(keep, (sig - 1.0 / mu) / np.where(keep, sig, 1.0), 0.0)
        m = ((u * f) @ u.T).astype(np.float32)
        mu_next = min(mu * rho, mu_bar)
        scale = np.float32(mu / mu_next)
        clip = np.float32(lam / mu_next)

        def step(sl: slice) -> tuple[np.ndarray, float]:
            xs, ws, ds = x[:, sl], w[:, sl], d[:, sl]
            a = m @ xs
            emit(sl, a)
            xa = xs - a
            z = xa - ws  # d - A_t - E_t
            zz = float(np.einsum("kn,kn->", z, z, dtype=np.float64))
            np.multiply(xa, scale, out=ws)  # W_{t+1} = Y_t / mu_{t+1}
            t = ds - a
            t += ws
            np.clip(t, -clip, clip, out=t)  # d - A + W - E_{t+1}
            np.add(a, t, out=xs)  # X_{t+1} = d - E_{t+1} + W_{t+1}
            return _gram(xs), zz

        gram = np.zeros((k, k))
        zz = 0.0
        for gp, zp in pool.imap(step, spans):
            gram += gp
            zz += zp
        mu = mu_next
        crit = np.sqrt(zz) / d_norm
        if crit < tol:
            break
    return {"iterations": it, "converged": bool(crit < tol), "rank": rank, "lambda": lam,
            "stop_criterion": float(crit)}


@register("rpca")
def solve_rpca(
    stack: ImageStack,
    *,
    lam: float | None = None,
    tol: float = 1e-4,
    max_iter: int = 100,
    rho: float = 1.5,
    inlier_threshold: float = 0.05,
    tile: int = 64,
    chunk_pixels: int = RPCA_CHUNK,
    workers: int | None = None,
) -> NormalResult:
    """Normals from the low-rank part of a robust PCA of the stack.

    Parameters
    ----------
    stack : ImageStack
        Grey or colour stack; distant lights (one decomposition over all
        solved pixels) or near-field lights (per-tile decompositions, see the
        module notes).
    lam : float, optional
        Weight of ``||E||_1``; default ``1 / sqrt(max(k, n))`` with ``n`` the
        pixels of one decomposition (Candes et al.). Dimensionless: the
        objective is homogeneous, so exposure does not change the result.
    tol : float
        Relative constraint residual ``||D - A - E||_F / ||D||_F`` to stop at.
        1e-4 (Lin et al. use 1e-7 for exact recovery): the normals no longer
        change below it, and float32 storage floors the residual near 2e-5.
    max_iter : int
        ALM iteration budget.
    rho : float
        Growth factor of the penalty ``mu`` per iteration (> 1).
    inlier_threshold : float
        For ``confidence``: observations within this fraction of the pixel's
        RMS intensity of the Lambertian fit.
    tile : int
        Tile side (pixels) of the near-field decompositions.
    chunk_pixels : int
        Columns per chunk of the ALM passes.
    workers : int, optional
        Threads over chunks (default: the CPUs available).

    Returns
    -------
    NormalResult
        ``stats``: ``iterations``, ``converged_fraction`` (1 or 0 for distant
        stacks, the fraction of converged tiles for near-field ones),
        ``rank`` and ``lambda``.
    """
    nw = check_common(stack, chunk_pixels=chunk_pixels, workers=workers, max_iter=max_iter, tol=tol)
    if not rho > 1:
        raise ValueError(f"rho must be > 1, got {rho}")
    if lam is not None and not (np.isfinite(lam) and lam > 0):
        raise ValueError(f"lam must be a positive number, got {lam}")
    if tile < 4:
        raise ValueError(f"tile must be >= 4 pixels, got {tile}")
    params = {"lam": lam, "tol": tol, "max_iter": max_iter, "rho": rho, "inlier_threshold": inlier_threshold,
              "chunk_pixels": chunk_pixels, "workers": nw}
    opts = dict(lam=lam, tol=tol, max_iter=max_iter, rho=rho, chunk=chunk_pixels, workers=nw)
    if stack.lights.is_distant:
        res, info = _rpca_distant(stack, opts, inlier_threshold)
    else:
        params["tile"] = tile
        res, info = _rpca_near(stack, opts, inlier_threshold, tile)
    res.stats.update(method="rpca", params=params, light_model=stack.lights.kind, **info)
    return res


def _rpca_distant(stack: ImageStack, opts: dict, inlier_threshold: float) -> tuple[NormalResult, dict]:
    k = stack.k
    h, w = stack.shape
    flat = stack.grey().reshape(k, h * w)
    index = np.flatnonzero(stack.mask.ravel()) if stack.mask is not None else None
    d = flat if index is None else flat[:, index]
    lights = PixelLights(stack.lights.matrix())
    gt = np.zeros((3, d.shape[1]), np.float32)
    pinv = lights.solve(None, np.eye(k, dtype=np.float32))[0]  # (3, k) = (L^T L)^-1 L^T

    def emit(sl: slice, a: np.ndarray) -> None:
        gt[:, sl] = pinv @ a

    info = ialm(d, emit, **opts)
    out = ResultBuilder(stack.shape)
    cols = np.arange(d.shape[1])

    def finish(sl: slice):
        y, s, valid = normalise(d[:, sl])
        conf, resid = inlier_summary(y, lights.predict(gt[:, sl]) / s, s, valid, inlier_threshold)
        return sl, conf, resid

    spans = [slice(s, min(s + opts["chunk"], d.shape[1])) for s in range(0, d.shape[1], opts["chunk"])]
    with BlockPool(opts["workers"]) as pool:
        for sl, conf, resid in pool.imap(finish, spans):
            pix = cols[sl] if index is None else index[sl]
            out.put(pix, gt[:, sl].T, conf, resid)
    return out.finish({}, stack.mask), {
        "iterations": info["iterations"], "mean_iterations": float(info["iterations"]),
        "converged_fraction": 1.0 if info["converged"] else 0.0,
        "rank": info["rank"], "lambda": info["lambda"], "stop_criterion": info["stop_criterion"],
    }


def _rpca_near(stack: ImageStack, opts: dict, inlier_threshold: float, tile: int) -> tuple[NormalResult, dict]:
    h, w = stack.shape
    solve_mask = stack.solve_mask()
    tiles = []
    for r0 in range(0, h, tile):
        for c0 in range(0, w, tile):
            sub = solve_mask[r0 : r0 + tile, c0 : c0 + tile]
            rr, cc = np.nonzero(sub)
            if rr.size:
                tiles.append((rr + r0) * w + (cc + c0))
    tile_opts = dict(opts, workers=1)
    ranks, its, conv = [], [], []

    def kernel(blk) -> BlockOut:
        lights = PixelLights(blk.lights)
        mag = np.sqrt(np.einsum("nkc,nkc->kn", blk.lights, blk.lights))  # (k, n) fall-off
        d = blk.intensities / mag
        a_out = np.empty_like(d)

        def emit(sl: slice, a: np.ndarray) -> None:
            a_out[:, sl] = a

        info = ialm(np.ascontiguousarray(d), emit, **tile_opts)
        ranks.append(info["rank"])
        its.append(info["iterations"])
        conv.append(info["converged"])
        a_out *= mag
        y, s, valid = normalise(blk.intensities)
        g, ok, _ = lights.solve(None, a_out / s)
        valid &= ok
        conf, resid = inlier_summary(y, lights.predict(g), s, valid, inlier_threshold)
        n = d.shape[1]
        return BlockOut(finish_g(g, s, valid), conf, resid, np.full(n, info["iterations"], np.int32),
                        np.full(n, info["converged"]))

    res, summary = solve_blocks(stack, kernel, chunk_pixels=0, workers=opts["workers"], spans=tiles)
    summary.update(rank=int(np.median(ranks)) if ranks else 0, tiles=len(tiles))
    return res, summary
