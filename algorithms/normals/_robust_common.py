"""Kernels shared by the robust solvers (``l1``, ``sbl``, ``rpca``, ``robust``).

Everything here assumes validated input: intensities ``(k, n)`` float32,
lights ``(k, 3)`` (shared, distant) or ``(n, k, 3)`` (per pixel, near-field).

Exposure invariance
-------------------
Every per-pixel solver works on intensities divided by the pixel's RMS
intensity ``s`` (:func:`normalise`), so its thresholds and variances are
relative and the result scales exactly with the exposure; ``g`` is scaled
back by ``s`` at the end.

Threads
-------
:func:`solve_blocks` runs the per-block kernel on a few threads (numpy and
small BLAS calls release the GIL) and limits BLAS to one thread meanwhile:
for the small ``(k, 3)`` products of these solvers that is several times
faster than letting OpenBLAS split each call.
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, TypeVar

import numpy as np
from threadpoolctl import threadpool_limits

from algorithms.normals._common import Block, ResultBuilder, iter_blocks
from algorithms.normals._linalg import outer6, solve_sym3
from algorithms.normals._registry import NormalResult
from algorithms.stack import ImageStack

T = TypeVar("T")
R = TypeVar("R")

#: pixels per block of the robust solvers (k x 16384 float32 = 1.5 MB for k = 24)
ROBUST_CHUNK = 1 << 14


def default_workers() -> int:
    """Threads for the block loop: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


class BlockPool:
    """Threads for block loops, with BLAS limited to one thread while open.

    ``with BlockPool(workers) as pool: for r in pool.imap(fn, items): ...``
    maps ``fn`` in order with at most ``2 * workers`` items in flight, so
    lazily produced items (blocks with their light vectors) never all exist
    at once. One pool serves all the passes of an iterative solver.
    """

    def __init__(self, workers: int):
        self.workers = workers
        self._pool: ThreadPoolExecutor | None = None
        self._limit = None

    def __enter__(self) -> "BlockPool":
        self._limit = threadpool_limits(limits=1, user_api="blas")
        if self.workers > 1:
            self._pool = ThreadPoolExecutor(self.workers)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        self._limit.restore_original_limits()

    def imap(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
        if self._pool is None:
            for it in items:
                yield fn(it)
            return
        pending: deque = deque()
        for it in items:
            pending.append(self._pool.submit(fn, it))
            if len(pending) >= 2 * self.workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


@dataclass
class BlockOut:
    """What a per-block kernel returns (``n`` = pixels of the block)."""

    g: np.ndarray  # (n, 3) albedo-scaled normals, intensity units
    confidence: np.ndarray  # (n,) inlier fraction in [0, 1]
    residual: np.ndarray  # (n,) RMS residual over inliers, intensity units
    iterations: np.ndarray  # (n,) iterations used per pixel
    converged: np.ndarray  # (n,) bool


def check_common(stack: ImageStack, *, chunk_pixels: int, workers: int | None, max_iter: int, tol: float) -> int:
    """Validate the parameters every robust solver shares; return the worker count."""
    if stack.k < 3:
        raise ValueError(f"photometric stereo needs >= 3 images, got {stack.k}")
    if chunk_pixels < 1:
        raise ValueError(f"chunk_pixels must be >= 1, got {chunk_pixels}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol}")
    if workers is None:
        return default_workers()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return int(workers)


def solve_blocks(
    stack: ImageStack,
    kernel: Callable[[Block], BlockOut],
    *,
    chunk_pixels: int,
    workers: int,
    spans: list[np.ndarray] | None = None,
) -> tuple[NormalResult, dict]:
    """Run ``kernel`` on every pixel block and assemble the result.

    Blocks run on ``workers`` threads (:class:`BlockPool`). The blocks are
    those of :func:`~algorithms.normals._common.iter_blocks`, or one per
    array of flat pixel indices in ``spans`` (e.g. image tiles).

    Returns
    -------
    result : NormalResult
        With empty ``stats``; the caller fills them.
    summary : dict
        ``iterations`` (max over pixels), ``mean_iterations`` and
        ``converged_fraction`` over the solved pixels.
    """
    out = ResultBuilder(stack.shape)
    gather = stack.mask is not None and stack.mask.mean() < 0.6
    n_pix = 0
    it_sum = 0.0
    it_max = 0
    n_conv = 0

    def collect(blk: Block, res: BlockOut) -> None:
        nonlocal n_pix, it_sum, it_max, n_conv
        out.put(blk.index, res.g, res.confidence, res.residual)
        keep = stack.mask.ravel()[blk.index] if stack.mask is not None else slice(None)
        its = res.iterations[keep]
        n_pix += its.size
        it_sum += float(its.sum())
        it_max = max(it_max, int(its.max(initial=0)))
        n_conv += int(res.converged[keep].sum())

    blocks = iter_blocks(stack, chunk_pixels, masked=gather) if spans is None else (
        _index_block(stack, idx) for idx in spans)
    with BlockPool(workers) as pool:
        for blk, res in pool.imap(lambda b: (b, kernel(b)), blocks):
            collect(blk, res)
    summary = {
        "iterations": it_max,
        "mean_iterations": it_sum / n_pix if n_pix else 0.0,
        "converged_fraction": n_conv / n_pix if n_pix else 1.0,
    }
    return out.finish({}, stack.mask), summary


def _index_block(stack: ImageStack, idx: np.ndarray) -> Block:
    """The :class:`Block` of flat pixel indices ``idx``."""
    h, w = stack.shape
    flat = stack.grey().reshape(stack.k, h * w)
    lights = stack.lights
    lv = lights.matrix() if lights.is_distant else lights.pixel_vectors(idx // w, idx % w, (h, w))
    return Block(idx, flat[:, idx], lv)


def normalise(i: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Divide each pixel's ``(k,)`` observations by their RMS.

    Returns
    -------
    y : (k, n) float32
        Normalised intensities (RMS 1 per valid pixel).
    s : (n,) float32
        The RMS intensity per pixel (1 where the pixel is all zero).
    valid : (n,) bool
        Pixels with any light.
    """
    s = np.sqrt(np.einsum("kn,kn->n", i, i, dtype=np.float32) / np.float32(i.shape[0]))
    valid = s > 0
    s = np.where(valid, s, np.float32(1)).astype(np.float32, copy=False)
    return i * (np.float32(1) / s), s, valid


class PixelLights:
    """The light vectors of one block, with their ``l l^T`` terms cached.

    Works in the "pixels last" layout: scaled normals are ``gT (3, n)``,
    normal equations ``(6, n)`` / ``(3, n)``; for a shared ``(k, 3)`` light
    matrix every product is then one BLAS call on contiguous rows, and the
    3x3 solves of :func:`~algorithms.normals._linalg.solve_sym3` read
    contiguous columns.

    Parameters
    ----------
    l : (k, 3) shared or (n, k, 3) per-pixel float32 light vectors
    """

    def __init__(self, l: np.ndarray, _o6: np.ndarray | None = None):
        self.l = l
        self.shared = l.ndim == 2
        self._m9 = None
        if _o6 is not None:
            self.o6 = _o6
        elif self.shared:
            self.o6 = np.ascontiguousarray(outer6(l).T)  # (6, k)
        else:
            self.o6 = outer6(l)  # (n, k, 6)

    def take(self, keep: np.ndarray) -> "PixelLights":
        """The lights of the pixels selected by ``keep`` (index or bool mask)."""
        if self.shared:
            return self
        return PixelLights(self.l[keep], self.o6[keep])

    def predict(self, gT: np.ndarray) -> np.ndarray:
        """``(k, n)`` float32 ``l_j . g`` for ``gT (3, n)``."""
        if self.shared:
            return self.l @ gT
        return np.einsum("nkc,cn->kn", self.l, gT, optimize=True)

    def normal_equations(self, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A (6, n)`` (upper triangles of ``sum_j w l l^T``) and ``b (3, n) = sum_j w y l``."""
        if self.shared:
            k = self.l.shape[0]
            if self._m9 is None:  # [A; b] = blockdiag(O6, L^T) @ [w; w y]: one BLAS call
                m9 = np.zeros((9, 2 * k), np.float32)
                m9[:6, :k] = self.o6
                m9[6:, k:] = self.l.T
                self._m9 = m9
            wwy = np.empty((2 * k, w.shape[1]), np.float32)
            wwy[:k] = w
            np.multiply(w, y, out=wwy[k:])
            ab = self._m9 @ wwy
            return ab[:6], ab[6:]
        return (np.einsum("kn,nkc->cn", w, self.o6, optimize=True),
                np.einsum("kn,nkc->cn", w * y, self.l, optimize=True))

    def solve(self, w: np.ndarray | None, y: np.ndarray, *, double: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Weighted least squares ``min_g sum_j w_j (y_j - l_j . g)^2`` for every pixel.

        Parameters
        ----------
        w : (k, n) float32 weights, or None for unit weights
        y : (k, n) float32 intensities
        double : bool
            Solve the 3x3 systems in float64 (for weights spanning many
            decades, as in IRLS); the products stay float32.

        Returns
        -------
        gT : (3, n) float32, zero where singular
        ok : (n,) bool
        a : (6, n), the normal matrices (float64 when ``double``; None for
            unit weights on shared lights, where one pseudo-inverse serves all)
        """
        if w is None and self.shared:
            a = self.o6.sum(axis=1, dtype=np.float64)[None, :]
            pinv_t, ok = solve_sym3(a.repeat(self.l.shape[0], 0), self.l.astype(np.float64))
            if not ok.all():
                raise ValueError("the light matrix is singular (lights are coplanar)")
            g = pinv_t.T.astype(np.float32) @ y  # (L^T L)^-1 L^T y
            return g, np.ones(y.shape[1], bool), None
        if w is None:
            w = np.ones_like(y)
        a, b = self.normal_equations(w, y)
        if double:
            a, b = a.astype(np.float64), b.astype(np.float64)
        x, ok = solve_sym3(a.T, b.T)
        return np.ascontiguousarray(x.T, dtype=np.float32), ok, a

    def mean_norm(self) -> np.ndarray | np.float32:
        """Mean light-vector length: a scalar (shared) or ``(n,)`` (per pixel)."""
        if self.shared:
            return np.float32(np.sqrt((self.l * self.l).sum(axis=1)).mean())
        return np.sqrt(np.einsum("nkc,nkc->nk", self.l, self.l)).mean(axis=1)


def sym3_inverse(a: np.ndarray) -> np.ndarray:
    """``(6, n)`` upper triangles of the inverses of symmetric 3x3 ``a (6, n)`` (zero where singular)."""
    a00, a01, a02, a11, a12, a22 = a
    c = np.stack([
        a11 * a22 - a12 * a12,
        a02 * a12 - a01 * a22,
        a01 * a12 - a02 * a11,
        a00 * a22 - a02 * a02,
        a01 * a02 - a00 * a12,
        a00 * a11 - a01 * a01,
    ])
    det = a00 * c[0] + a01 * c[1] + a02 * c[2]
    tr = a00 + a11 + a22
    ok = np.abs(det) > 1e-12 * np.maximum(tr, 1e-300) ** 3
    return c * np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)


def leverage(lights: PixelLights, inv6: np.ndarray) -> np.ndarray:
    """``(k, n)`` float32 quadratic forms ``l_j^T P^{-1} l_j`` for inverses ``inv6 (6, n)``.

    ``l l^T`` is stored as its upper triangle, so the off-diagonal terms of
    ``P^{-1}`` count twice.
    """
    twice = np.array([1, 2, 2, 1, 2, 1], inv6.dtype)[:, None]
    m = inv6 * twice
    if lights.shared:
        return (lights.o6.T.astype(m.dtype) @ m).astype(np.float32)
    return np.einsum("nkc,cn->kn", lights.o6, m.astype(np.float32), optimize=True)


def inlier_summary(
    y: np.ndarray, pred: np.ndarray, s: np.ndarray, valid: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inlier fraction and RMS inlier residual (intensity units) per pixel.

    An observation is an inlier when ``|y - pred| <= threshold`` (normalised
    units, i.e. a fraction of the pixel's RMS intensity).
    """
    r = y - pred
    inl = np.abs(r) <= np.float32(threshold)
    cnt = inl.sum(axis=0)
    rr = np.where(inl, r, np.float32(0))
    rms = np.sqrt(np.einsum("kn,kn->n", rr, rr) / np.maximum(cnt, 1)) * s
    conf = np.where(valid, cnt / np.float32(y.shape[0]), np.float32(0))
    return conf.astype(np.float32), np.where(valid, rms, 0).astype(np.float32)


def finish_g(gT: np.ndarray, s: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(n, 3)`` intensity-unit ``g`` from normalised ``gT (3, n)``: times ``s``, zero where invalid."""
    g = gT.T * s[:, None]
    g[~valid] = 0
    return g


def relative_step(g_new: np.ndarray, g_old: np.ndarray) -> np.ndarray:
    """``|g_new - g_old| / |g_new|`` per pixel for ``(3, n)`` solutions."""
    d = g_new - g_old
    num = np.einsum("cn,cn->n", d, d)
    den = np.einsum("cn,cn->n", g_new, g_new)
    return np.sqrt(num / np.maximum(den, 1e-30))
