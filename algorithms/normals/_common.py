"""Pixel-block iteration, threaded block loops and result assembly shared by the solvers."""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator

import numpy as np

from algorithms.normals._registry import NormalResult
from algorithms.stack import ImageStack

#: default pixel block for chunked solvers: bounded memory, cache-friendly
DEFAULT_CHUNK = 1 << 15


class Block:
    """One block of pixels: flat indices, intensities ``(k, n)`` and lights."""

    __slots__ = ("index", "intensities", "lights")

    def __init__(self, index: np.ndarray, intensities: np.ndarray, lights: np.ndarray):
        self.index = index
        self.intensities = intensities
        self.lights = lights  # (k, 3) shared or (n, k, 3) per pixel


def block_spans(stack: ImageStack, chunk: int = DEFAULT_CHUNK, *, masked: bool = True) -> Iterator[np.ndarray | slice]:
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


def iter_blocks(stack: ImageStack, chunk: int = DEFAULT_CHUNK, *, masked: bool = True) -> Iterator[Block]:
    """Yield pixel blocks of ``stack`` (grey), only mask pixels when ``masked``.

    Intensities are float32 views when possible (no copy for contiguous
    unmasked blocks); lights are ``(k, 3)`` for distant models and
    ``(n, k, 3)`` for near-field ones.
    """
    grey = stack.grey()
    for span in block_spans(stack, chunk, masked=masked):
        yield make_block(stack, span, grey)


def check_int(name: str, value, minimum: int) -> int:
    """``value`` as an ``int`` >= ``minimum``; ``ValueError`` naming ``name`` otherwise (bools, floats, NaN refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_fraction(name: str, value, *, low: float = 0.0, high: float = 1.0) -> float | None:
    """``None`` or a finite float in ``[low, high]``; ``ValueError`` naming ``name`` otherwise."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) or not low <= value <= high:
        raise ValueError(f"{name} must be a number in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def default_workers() -> int:
    """Threads for block loops: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def map_blocks(fn: Callable[[object], None], items: Iterable, workers: int, *, inflight: int | None = None) -> None:
    """Call ``fn(item)`` for every item on ``workers`` threads; re-raise the first error.

    At most ``inflight`` (default ``2 * workers``) items are pending at once,
    so a lazy ``items`` iterator bounds the memory. BLAS is limited to one
    thread meanwhile: the per-block products are small, and OpenBLAS
    splitting each of them across cores while the blocks already run in
    parallel only oversubscribes the CPUs. ``fn`` writes its results itself
    (disjoint output slices), so nothing is returned.
    """
    from threadpoolctl import threadpool_limits

    workers = check_int("workers", workers, 1)
    with threadpool_limits(1, user_api="blas"):
        if workers == 1:
            for item in items:
                fn(item)
            return
        limit = inflight or 2 * workers
        with ThreadPoolExecutor(workers) as pool:
            pending: deque = deque()
            try:
                for item in items:
                    pending.append(pool.submit(fn, item))
                    if len(pending) >= limit:
                        pending.popleft().result()
                while pending:
                    pending.popleft().result()
            finally:
                for fut in pending:
                    fut.cancel()


class ResultBuilder:
    """Collects per-block outputs into full-size maps."""

    def __init__(self, shape: tuple[int, int]):
        h, w = shape
        self.shape = shape
        self.g = np.zeros((h * w, 3), np.float32)
        self.conf = np.zeros(h * w, np.float32)
        self.resid = np.zeros(h * w, np.float32)

    def put(self, index: np.ndarray | slice, g: np.ndarray, conf: np.ndarray, resid: np.ndarray) -> None:
        """Store one block's ``(n, 3)`` scaled normals, confidence and residual at flat ``index``.

        A slice (contiguous block) is a plain copy; an index array scatters
        (which holds the GIL, so threaded callers prefer slices).
        """
        self.g[index] = g
        self.conf[index] = conf
        self.resid[index] = resid

    def finish(self, stats: dict, mask: np.ndarray | None = None) -> NormalResult:
        h, w = self.shape
        g = self.g
        albedo = np.sqrt(np.einsum("nc,nc->n", g, g))
        good = albedo > 0
        if mask is not None:
            good &= mask.ravel()
        normals = np.zeros_like(g)
        np.divide(g, albedo[:, None], out=normals, where=good[:, None])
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
