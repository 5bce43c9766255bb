"""Pixel blocks, the block thread pool and result assembly shared by the solvers."""

from __future__ import annotations

import os
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator, TypeVar

import numpy as np

from algorithms.normals._registry import NormalResult
from algorithms.stack import ImageStack

T = TypeVar("T")
R = TypeVar("R")


class Block:
    """One block of pixels: flat indices, intensities ``(k, n)`` and lights."""

    __slots__ = ("index", "intensities", "lights")

    def __init__(self, index: np.ndarray, intensities: np.ndarray, lights: np.ndarray):
        self.index = index
        self.intensities = intensities
        self.lights = lights  # (k, 3) shared or (n, k, 3) per pixel


def block_spans(stack: ImageStack, chunk: int, *, masked: bool = True) -> Iterator[np.ndarray | slice]:
    """Cheap descriptors of the pixel blocks of ``stack``: flat-index arrays (masked) or slices.

    :func:`make_block` turns one into a :class:`Block`; splitting the two lets
    a thread pool build blocks (near-field light vectors included) in the
    workers instead of the caller's thread.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 pixel, got {chunk}")
    h, w = stack.shape
    if masked and stack.mask is not None:
        idx_all = np.flatnonzero(stack.mask.ravel())
        for s in range(0, idx_all.size, chunk):
            yield idx_all[s : s + chunk]
    else:
        for s in range(0, h * w, chunk):
            yield slice(s, min(s + chunk, h * w))


def make_block(stack: ImageStack, span: np.ndarray | slice, grey: np.ndarray | None = None) -> Block:
    """The :class:`Block` of one :func:`block_spans` descriptor (``grey``: ``stack.grey()``, if at hand)."""
    grey = stack.grey() if grey is None else grey
    k = stack.k
    h, w = stack.shape
    flat = grey.reshape(k, h * w)
    if isinstance(span, slice):
        idx = np.arange(span.start, span.stop)
        inten = flat[:, span]
    else:
        idx = span
        inten = flat[:, idx]
    lights = stack.lights
    block_l = lights.matrix() if lights.is_distant else lights.pixel_vectors(idx // w, idx % w, (h, w))
    return Block(idx, inten, block_l)


def default_workers(requested: int | None = None) -> int:
    """Threads for block loops: ``requested`` if given, else the CPUs this process may use."""
    if requested is not None:
        return requested
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class _OneBlasThread:
    """BLAS limited to one thread while any holder is inside: the first :meth:`enter` sets the limit, the last
    :meth:`exit` restores what was there before. Block pools open on several threads at once (the pipeline's
    foil extraction beside the solve) so share one limit; each with its own would restore in the wrong order
    and could leave the process at one BLAS thread."""

    def __init__(self):
        self._lock = threading.Lock()
        self._holders = 0
        self._limit = None

    def enter(self) -> None:
        from threadpoolctl import threadpool_limits

        with self._lock:
            if self._holders == 0:
                self._limit = threadpool_limits(limits=1, user_api="blas")
            self._holders += 1

    def exit(self) -> None:
        with self._lock:
            self._holders -= 1
            if self._holders == 0:
                self._limit.restore_original_limits()
                self._limit = None


_ONE_BLAS_THREAD = _OneBlasThread()


class BlockPool:
    """Threads for block loops, with BLAS limited to one thread while open: the one block pool of the solvers.

    ``with BlockPool(workers) as pool: for r in pool.imap(fn, items): ...``
    maps ``fn`` in order with at most ``inflight`` (default ``2 * workers``)
    items pending, so lazily produced items (blocks with their light
    vectors) never all exist at once; :meth:`run` is the same for ``fn``
    that write their results themselves. One pool serves all the passes of
    an iterative solver. ``workers == 1`` runs inline, without a thread.

    BLAS is limited to one thread meanwhile: the per-block products are
    small, and OpenBLAS splitting each of them across cores while the
    blocks already run in parallel only oversubscribes the CPUs (several
    times slower for the ``(k, 3)`` products of these solvers).

    Raises
    ------
    ValueError
        ``workers`` is not an integer >= 1.
    """

    def __init__(self, workers: int, *, inflight: int | None = None):
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.workers = int(workers)
        self.inflight = inflight or 2 * self.workers
        self._pool: ThreadPoolExecutor | None = None

    def __enter__(self) -> "BlockPool":
        _ONE_BLAS_THREAD.enter()
        if self.workers > 1:
            self._pool = ThreadPoolExecutor(self.workers)
        return self

    def __exit__(self, *_exc) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        _ONE_BLAS_THREAD.exit()

    def imap(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
        """``fn(item)`` for every item, in order; the first error is re-raised and the pending items cancelled."""
        if self._pool is None:
            for it in items:
                yield fn(it)
            return
        pending: deque = deque()
        try:
            for it in items:
                pending.append(self._pool.submit(fn, it))
                if len(pending) >= self.inflight:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for fut in pending:
                fut.cancel()

    def run(self, fn: Callable[[T], object], items: Iterable[T]) -> None:
        """Call ``fn(item)`` for every item (``fn`` writes its own results, e.g. disjoint output slices)."""
        for _ in self.imap(fn, items):
            pass


def map_blocks(fn: Callable[[T], object], items: Iterable[T], workers: int, *, inflight: int | None = None) -> None:
    """One :meth:`BlockPool.run` on a pool of its own: ``fn(item)`` for every item on ``workers`` threads."""
    with BlockPool(workers, inflight=inflight) as pool:
        pool.run(fn, items)


class ResultBuilder:
    """Collects per-block outputs into full-size maps.

    With ``eager`` each :meth:`put` also finishes its block (albedo, unit
    normals, zeroed confidence / residual where invalid or outside ``mask``)
    in the calling worker thread, while the block is in cache, and
    :meth:`finish` only reshapes: the same maps, without a serial pass over
    the whole frame after the blocks (about a third of ``robust``'s wall time
    at 2.25 MP on 2 threads).
    """

    def __init__(self, shape: tuple[int, int], *, mask: np.ndarray | None = None, eager: bool = False):
        h, w = shape
        self.shape = shape
        self.g = np.zeros((h * w, 3), np.float32)
        self.conf = np.zeros(h * w, np.float32)
        self.resid = np.zeros(h * w, np.float32)
        self.eager = eager
        self._mask = None if mask is None else mask.ravel()
        self._valid: list[int] = []
        if eager:
            self.albedo = np.zeros(h * w, np.float32)

    def put(self, index: np.ndarray | slice, g: np.ndarray, conf: np.ndarray, resid: np.ndarray) -> None:
        """Store one block's ``(n, 3)`` scaled normals, confidence and residual at flat ``index``.

        A slice (contiguous block) is a plain copy; an index array scatters
        (which holds the GIL, so threaded callers prefer slices). ``eager``:
        the block's unit normals go to ``g`` and its albedo to ``albedo``.
        """
        if not self.eager:
            self.g[index] = g
            self.conf[index] = conf
            self.resid[index] = resid
            return
        albedo, good = _albedo(g, None if self._mask is None else self._mask[index])
        if isinstance(index, slice):  # in place on the views
            np.divide(g, albedo[:, None], out=self.g[index], where=good[:, None])
        else:
            self.g[index] = np.divide(g, albedo[:, None], out=np.zeros_like(g), where=good[:, None])
        self.albedo[index] = np.where(good, albedo, np.float32(0))
        self.conf[index] = np.where(good, conf, np.float32(0))
        self.resid[index] = np.where(good, resid, np.float32(0))
        self._valid.append(int(np.count_nonzero(good)))

    def finish(self, stats: dict, mask: np.ndarray | None = None) -> NormalResult:
        h, w = self.shape
        if self.eager:
            stats.setdefault("valid_pixels", sum(self._valid))
            return NormalResult(self.g.reshape(h, w, 3), self.albedo.reshape(h, w), self.conf.reshape(h, w),
                                self.resid.reshape(h, w), stats)
        albedo, good = _albedo(self.g, None if mask is None else mask.ravel())
        normals = np.zeros_like(self.g)
        np.divide(self.g, albedo[:, None], out=normals, where=good[:, None])
        albedo[~good] = 0
        self.conf[~good] = 0
        self.resid[~good] = 0
        stats.setdefault("valid_pixels", int(good.sum()))
        return NormalResult(
            normals.reshape(h, w, 3),
            albedo.reshape(h, w),
            self.conf.reshape(h, w),
            self.resid.reshape(h, w),
            stats,
        )


def _albedo(g: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``|g| (n,)`` of scaled normals ``g (n, 3)`` and where it is valid (positive, and in ``mask`` if given)."""
    albedo = np.sqrt(np.einsum("nc,nc->n", g, g))
    good = albedo > 0
    if mask is not None:
        good &= mask
    return albedo, good
