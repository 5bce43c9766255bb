"""Kernels shared by the robust solvers (``l1``, ``sbl``, ``rpca``, ``robust``).

Everything here assumes validated input: intensities ``(k, n)`` float32,
lights ``(k, 3)`` (shared, distant) or ``(n, k, 3)`` (per pixel, near-field).

Exposure invariance
-------------------
``l1`` and ``sbl`` work on intensities divided by the pixel's RMS intensity
``s`` (:func:`normalise`) and scale ``g`` back by ``s`` at the end;
``robust`` sets its levels from ``s`` and ``|g|``. Either way thresholds and
variances are relative and the result scales exactly with the exposure.

Threads
-------
:func:`solve_blocks` runs the per-block kernel on a few threads
(:class:`~algorithms.normals._common.BlockPool`; numpy and BLAS calls
release the GIL) and limits BLAS to one thread meanwhile: for
the small ``(k, 3)`` products of these solvers that is several times faster
than letting OpenBLAS split each call. Each GIL hand-over is expensive on
the 2-vCPU VM (calls under ~0.1 ms do not overlap), so kernels prefer few
large numpy calls, in place, into reused buffers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from algorithms.normals._common import Block, BlockPool, ResultBuilder, block_spans, make_block
from algorithms.normals._linalg import _TRIU, outer6
from algorithms.normals._registry import NormalResult
from algorithms.stack import ImageStack

#: iterative solvers compact their active set once fewer than this fraction of its pixels still iterate
COMPACT_BELOW = 0.75

#: pixels per block of the robust solvers (k x 16384 float32 = 1.5 MB for k = 24)
ROBUST_CHUNK = 1 << 14


@dataclass
class BlockOut:
    """What a per-block kernel returns (``n`` = pixels of the block)."""

    g: np.ndarray  # (n, 3) albedo-scaled normals, intensity units
    confidence: np.ndarray  # (n,) inlier fraction in [0, 1]
    residual: np.ndarray  # (n,) RMS residual over inliers, intensity units
    iterations: np.ndarray  # (n,) iterations used per pixel
    converged: np.ndarray  # (n,) bool


def solve_blocks(
    stack: ImageStack,
    kernel: Callable[[Block, "PixelLights"], BlockOut],
    *,
    chunk_pixels: int,
    workers: int,
    spans: list[np.ndarray] | None = None,
    raw_lights: bool = False,
) -> tuple[NormalResult, dict]:
    """Run ``kernel(block, lights)`` on every pixel block and assemble the result.

    Blocks run on ``workers`` threads (:class:`BlockPool`); each worker cuts
    its block (and its near-field light vectors, planar ``(3, k, n)``: see
    :func:`planar_block`) and writes its outputs itself, so the calling thread only hands out block descriptors. The
    blocks are those of :func:`~algorithms.normals._common.block_spans`, or
    one per array of flat pixel indices in ``spans`` (e.g. image tiles).
    Distant lights are wrapped in one :class:`PixelLights` shared by all
    blocks; with ``raw_lights`` the kernel gets the block's light array as
    it is instead (the ``(k, 3)`` matrix, or near-field ``(3, k, n)``
    planes: the compiled kernels need no ``l l^T`` planes).

    Returns
    -------
    result : NormalResult
        With empty ``stats``; the caller fills them.
    summary : dict
        ``iterations`` (max over pixels), ``mean_iterations`` and
        ``converged_fraction`` over the solved pixels.
    """
    out = ResultBuilder(stack.shape, mask=stack.mask, eager=True)
    gather = stack.mask is not None and stack.mask.mean() < 0.6
    grey = stack.grey()
    mask = stack.mask.ravel() if stack.mask is not None else None
    shared = None
    if stack.lights.is_distant:
        shared = stack.lights.matrix() if raw_lights else PixelLights(stack.lights.matrix())

    def run(span) -> tuple[int, float, int, int]:
        blk = make_block(stack, span, grey) if shared is not None else planar_block(stack, span, grey)
        lights = shared if shared is not None else blk.lights if raw_lights else PixelLights(blk.lights)
        res = kernel(blk, lights)
        idx = blk.index
        out.put(span if isinstance(span, slice) else idx, res.g, res.confidence, res.residual)
        keep = mask[idx] if mask is not None else slice(None)
        its = res.iterations[keep]
        return its.size, float(its.sum()), int(its.max(initial=0)), int(res.converged[keep].sum())

    n_pix, it_sum, it_max, n_conv = 0, 0.0, 0, 0
    with BlockPool(workers) as pool:
        for n, i_sum, i_max, conv in pool.imap(run, block_spans(stack, chunk_pixels, masked=gather) if spans is None
                                               else spans):
            n_pix += n
            it_sum += i_sum
            it_max = max(it_max, i_max)
            n_conv += conv
    summary = {
        "iterations": it_max,
        "mean_iterations": it_sum / n_pix if n_pix else 0.0,
        "converged_fraction": n_conv / n_pix if n_pix else 1.0,
    }
    return out.finish({}, stack.mask), summary


def planar_block(stack: ImageStack, span: np.ndarray | slice, grey: np.ndarray) -> Block:
    """The near-field :class:`Block` of one block descriptor, with ``(3, k, n)`` planar light vectors.

    :func:`~algorithms.normals._common.make_block` gives ``(n, k, 3)``
    vectors, transposed from the planar ones the lights compute;
    :class:`PixelLights` wants the planar layout, so this skips both copies.
    """
    h, w = stack.shape
    idx = np.arange(span.start, span.stop) if isinstance(span, slice) else span
    inten = grey.reshape(stack.k, h * w)[:, span]
    return Block(idx, inten, stack.lights.planar_vectors(idx // w, idx % w, (h, w)))


def solve_normalised(
    stack: ImageStack,
    method: str,
    block_fn: Callable[[np.ndarray, "PixelLights"], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    params: dict,
    *,
    inlier_threshold: float,
    chunk_pixels: int,
    workers: int,
) -> NormalResult:
    """Run an iterative solver on RMS-normalised blocks (``l1``, ``sbl``) and fill its stats.

    ``block_fn(y, lights)`` solves normalised intensities ``y (k, n)``
    (:func:`normalise`) and returns ``gT (3, n)``, ``ok (n,)``,
    ``iterations (n,)`` and ``converged (n,)``; ``g`` is scaled back to
    intensity units, ``confidence`` / ``residual`` come from
    :func:`inlier_summary`. ``params`` go to ``stats['params']`` as given.
    """

    def kernel(blk: Block, lights: PixelLights) -> BlockOut:
        y, s, valid = normalise(blk.intensities)
        g, ok, iters, conv = block_fn(y, lights)
        valid &= ok
        conf, resid = inlier_summary(y, lights.predict(g), s, valid, inlier_threshold)
        return BlockOut(finish_g(g, s, valid), conf, resid, iters, conv)

    res, summary = solve_blocks(stack, kernel, chunk_pixels=chunk_pixels, workers=workers)
    res.stats.update(method=method, params=params, light_model=stack.lights.kind, **summary)
    return res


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


#: columns per BLAS call of :func:`matmul_cols`: operands of a (k, 4096) float32 product stay in L2
GEMM_COLS = 4096


def matmul_cols(m: np.ndarray, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``m @ x`` for a small ``m (r, k)`` and wide ``x (k, n)``, in column pieces of :data:`GEMM_COLS`.

    OpenBLAS runs these skinny products about twice as fast on L2-resident
    pieces as on a whole ``(k, 32768)`` block (measured 0.46 vs 0.92 ns per
    element of ``x`` for ``r = 7, k = 24``).
    """
    n = x.shape[1]
    if out is None:
        out = np.empty((m.shape[0], n), np.result_type(m, x))
    for c in range(0, n, GEMM_COLS):
        np.matmul(m, x[:, c : c + GEMM_COLS], out=out[:, c : c + GEMM_COLS])
    return out


class PixelLights:
    """The light vectors of one block, with their ``l l^T`` terms cached.

    Works in the "pixels last" layout: scaled normals are ``gT (3, n)``,
    normal equations ``(6, n)`` / ``(3, n)``. For a shared ``(k, 3)`` light
    matrix every product is then one BLAS call on contiguous rows. Per-pixel
    (near-field) lights are stored component-major, ``(3, k, n)`` planes, with
    the six ``l l^T`` planes before them in one ``(9, k, n)`` array: every
    product is then a sum over ``k`` of contiguous ``(k, n)`` planes (one
    ``einsum`` each, several times faster than the batched ``(n, k, 3)``
    products), and a block's terms are computed once and serve all passes.

    Parameters
    ----------
    l : (k, 3) shared or (3, k, n) per-pixel (component-major) float32 light vectors
    """

    def __init__(self, l: np.ndarray | None, _o9: np.ndarray | None = None):
        self.shared = l is not None and l.ndim == 2
        if self.shared:
            self.l = l
            self.o6 = np.ascontiguousarray(outer6(l).T)  # (6, k)
            self.o6t = np.ascontiguousarray(self.o6.T, dtype=np.float32)  # (k, 6)
            # [o6; 1]: the weight sum comes with A from one product
            self._o7 = np.vstack([self.o6, np.ones((1, l.shape[0]), np.float32)]).astype(np.float32)
            self._lt = np.ascontiguousarray(l.T, dtype=np.float32)
            return
        if _o9 is None:
            _o9 = np.empty((9,) + l.shape[1:], np.float32)
            for row, (c, d) in enumerate(_TRIU):
                np.multiply(l[c], l[d], out=_o9[row])
            _o9[6:] = l
        self._o9 = _o9
        self.o6 = _o9[:6]  # (6, k, n) planes of l l^T
        self.l = _o9[6:]  # (3, k, n)

    def take(self, keep: np.ndarray | slice) -> "PixelLights":
        """The lights of the pixels selected by ``keep`` (slice: a view; index or bool mask: a copy)."""
        if self.shared:
            return self
        if isinstance(keep, slice):
            return PixelLights(None, self._o9[:, :, keep])
        # take / compress keep the copy component-major (o9[:, :, idx] would put the pixels first)
        if keep.dtype == bool:
            return PixelLights(None, np.compress(keep, self._o9, axis=2))
        return PixelLights(None, np.take(self._o9, keep, axis=2))

    def predict(self, gT: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``(k, n)`` float32 ``l_j . g`` for ``gT (3, n)`` (into ``out`` if given)."""
        if self.shared:
            return matmul_cols(self.l, gT, out)
        return np.einsum("ckn,cn->kn", self.l, gT, out=out)

    def moments(self, w: np.ndarray, wy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``A (6, n)`` (upper triangles of ``sum_j w l l^T``), ``b (3, n) = sum_j wy l`` and ``sum_j w (n,)``.

        ``wy`` is ``w * y``, which callers often have at hand. For shared
        lights these are two BLAS products, ``[O6; 1] @ w`` and ``L^T @ wy``.
        """
        if self.shared:
            a7 = matmul_cols(self._o7, w)
            return a7[:6], self.weighted_sum(wy), a7[6]
        return np.einsum("kn,ckn->cn", w, self.o6), self.weighted_sum(wy), w.sum(axis=0)

    def weighted_sum(self, wy: np.ndarray) -> np.ndarray:
        """``(3, n)`` ``sum_j wy_j l_j`` (one BLAS product for shared lights)."""
        if self.shared:
            return matmul_cols(self._lt, wy)
        return np.einsum("kn,ckn->cn", wy, self.l)

    def normal_equations(self, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A (6, n)`` (upper triangles of ``sum_j w l l^T``) and ``b (3, n) = sum_j w y l``."""
        a, b, _ = self.moments(w, w * y)
        return a, b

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
        inv : (6, n), inverses of the normal matrices (float64 when ``double``;
            None for unit weights on shared lights, where one pseudo-inverse
            serves all)
        """
        if w is None and self.shared:
            inv, ok = sym3_inverse(self.o6.sum(axis=1, dtype=np.float64)[:, None])
            if not ok.all():
                raise ValueError("the light matrix is singular (lights are coplanar)")
            g = sym3_apply(inv, self.l.T.astype(np.float64)).astype(np.float32) @ y  # (L^T L)^-1 L^T y
            return g, np.ones(y.shape[1], bool), None
        if w is None:
            w = np.ones_like(y)
        a, b = self.normal_equations(w, y)
        if double:
            a, b = a.astype(np.float64), b.astype(np.float64)
        inv, ok = sym3_inverse(a)
        return sym3_apply(inv, b).astype(np.float32, copy=False), ok, inv

    def norms(self) -> np.ndarray:
        """Light-vector lengths: ``(k,)`` (shared) or ``(k, n)`` (per pixel)."""
        if self.shared:
            return np.sqrt((self.l * self.l).sum(axis=1))
        return np.sqrt(self.o6[0] + self.o6[3] + self.o6[5])  # the diagonal of l l^T

    def mean_norm(self) -> np.ndarray | np.float32:
        """Mean light-vector length: a scalar (shared) or ``(n,)`` (per pixel)."""
        return np.float32(self.norms().mean()) if self.shared else self.norms().mean(axis=0)


#: full symmetric 3x3 rows from the upper triangle
_FULL = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def sym3_inverse(a: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of ``n`` symmetric 3x3 matrices in closed form (adjugate / determinant).

    Parameters
    ----------
    a : (6, n) array
        Upper triangles ``(a00, a01, a02, a11, a12, a22)``, one column per pixel.
    eps : float
        Matrices with ``|det| <= eps * trace**3`` count as singular.

    Returns
    -------
    inv : (6, n) array
        Upper triangles of the inverses, zero where singular.
    ok : (n,) bool
    """
    a00, a01, a02, a11, a12, a22 = a
    c = np.empty_like(a)  # cofactors, in place into preallocated rows: few temporaries
    tmp = np.empty_like(a00)
    for row, (p, q, r, t) in enumerate(((a11, a22, a12, a12), (a02, a12, a01, a22), (a01, a12, a02, a11),
                                        (a00, a22, a02, a02), (a01, a02, a00, a12), (a00, a11, a01, a01))):
        np.multiply(p, q, out=c[row])
        np.multiply(r, t, out=tmp)
        c[row] -= tmp
    det = np.multiply(a00, c[0])  # a[:3] . c[:3], summed in this order
    for row in (1, 2):
        np.multiply(a[row], c[row], out=tmp)
        det += tmp
    np.add(a00, a11, out=tmp)
    tmp += a22  # the trace
    np.maximum(tmp, 1e-30, out=tmp)
    ok = np.abs(det) > eps * tmp**3
    c *= np.divide(1, det, out=np.zeros_like(det), where=ok)
    return c, ok


def sym3_apply(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(3, n)`` products ``M b`` of symmetric ``m (6, n)`` (upper triangles) and ``b (3, n)``.

    Nine multiply-adds over the pixels (as ``einsum("ijn,jn->in")`` on the
    full matrices, same order of the sums, without its copy and its slow
    generic loop).
    """
    out = np.empty((3, b.shape[1]), np.result_type(m, b))
    tmp = np.empty_like(out[0])
    for i in range(3):
        np.multiply(m[_FULL[3 * i]], b[0], out=out[i])
        for j in (1, 2):
            np.multiply(m[_FULL[3 * i + j]], b[j], out=tmp)
            out[i] += tmp
    return out


def leverage(lights: PixelLights, inv6: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``(k, n)`` float32 quadratic forms ``l_j^T P^{-1} l_j`` for inverses ``inv6 (6, n)`` (into ``out``).

    ``l l^T`` is stored as its upper triangle, so the off-diagonal terms of
    ``P^{-1}`` count twice. The product is float32 (the forms are sums of
    six well-scaled terms).
    """
    m = (inv6 * np.array([1, 2, 2, 1, 2, 1], inv6.dtype)[:, None]).astype(np.float32)
    if lights.shared:
        return matmul_cols(lights.o6t, m, out)
    return np.einsum("ckn,cn->kn", lights.o6, m, out=out)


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


class Scratch:
    """A reusable float32 buffer handing out contiguous ``(k, n)`` views (no page faults per iteration)."""

    def __init__(self, k: int, n: int):
        self._buf = np.empty(k * n, np.float32)
        self.k = k

    def view(self, n: int) -> np.ndarray:
        return self._buf[: self.k * n].reshape(self.k, n)


class ActiveSet:
    """Per-pixel convergence bookkeeping of the iterative solvers (``l1``, ``sbl``).

    The solver iterates the columns ``act`` of its block; a pixel's result
    and iteration count are frozen when it finishes, and the iterated
    columns are compacted only once fewer than :data:`COMPACT_BELOW` of
    them still iterate (each compaction copies the solver's ``(k, m)``
    state; pixels are independent, so this changes nothing but the cost).

    Parameters
    ----------
    g : (3, n) array
        The block's results, written in place as pixels iterate.
    act : (m,) int array
        Columns of the block to iterate.
    """

    def __init__(self, g: np.ndarray, act: np.ndarray):
        n = g.shape[1]
        self.g, self.act = g, act
        self.iterations = np.zeros(n, np.int32)
        self.converged = np.zeros(n, bool)
        self.live = np.ones(act.size, bool)  # which of the iterated columns have not finished

    def record(self, gn: np.ndarray, ok: np.ndarray, finished: np.ndarray) -> bool:
        """Record one iteration's ``gn (3, m)`` of the iterated columns; return whether any pixel goes on.

        ``finished (m,)`` marks the pixels that met the stopping rule;
        singular ones (``~ok``) stop too, not converged.
        """
        live = self.live
        fin = self.act[live]
        self.iterations[fin] += 1
        self.g[:, fin] = gn[:, live]
        done = live & (finished | ~ok)
        self.converged[self.act[done & ok]] = True
        live &= ~done
        return bool(live.any())

    def compact(self, y: np.ndarray, g: np.ndarray, lights: "PixelLights") -> tuple[
            np.ndarray, np.ndarray, "PixelLights", np.ndarray | None]:
        """The solver's state ``y (k, m)``, ``g (3, m)``, ``lights`` for the next iteration.

        Compacted to the still-iterating columns when it is time (then the
        last value is that bool selection over the previous columns, for the
        caller's other state), else unchanged with None.
        """
        keep = self.live
        n_live = int(keep.sum())
        if n_live >= COMPACT_BELOW * keep.size:
            return y, g, lights, None
        self.act = self.act[keep]
        self.live = np.ones(n_live, bool)
        return y[:, keep], g[:, keep], lights.take(keep), keep


def relative_step(g_new: np.ndarray, g_old: np.ndarray) -> np.ndarray:
    """``|g_new - g_old| / |g_new|`` per pixel for ``(3, n)`` solutions."""
    d = g_new - g_old
    num = np.einsum("cn,cn->n", d, d)
    den = np.einsum("cn,cn->n", g_new, g_new)
    return np.sqrt(num / np.maximum(den, 1e-30))
