"""Pixel-block iteration and result assembly shared by the solvers."""

from __future__ import annotations

from typing import Iterator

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


def iter_blocks(stack: ImageStack, chunk: int = DEFAULT_CHUNK, *, masked: bool = True) -> Iterator[Block]:
    """Yield pixel blocks of ``stack`` (grey), only mask pixels when ``masked``.

    Intensities are float32 views when possible (no copy for contiguous
    unmasked blocks); lights are ``(k, 3)`` for distant models and
    ``(n, k, 3)`` for near-field ones.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 pixel, got {chunk}")
    grey = stack.grey()
    k = stack.k
    h, w = stack.shape
    flat = grey.reshape(k, h * w)
    lights = stack.lights
    shared = lights.matrix() if lights.is_distant else None
    if masked and stack.mask is not None:
        idx_all = np.flatnonzero(stack.mask.ravel())
        for s in range(0, idx_all.size, chunk):
            idx = idx_all[s : s + chunk]
            yield Block(idx, flat[:, idx], shared if shared is not None else lights.pixel_vectors(idx // w, idx % w, (h, w)))
    else:
        for s in range(0, h * w, chunk):
            idx = np.arange(s, min(s + chunk, h * w))
            block_l = shared if shared is not None else lights.pixel_vectors(idx // w, idx % w, (h, w))
            yield Block(idx, flat[:, s : s + idx.size], block_l)


class ResultBuilder:
    """Collects per-block outputs into full-size maps."""

    def __init__(self, shape: tuple[int, int]):
        h, w = shape
        self.shape = shape
        self.g = np.zeros((h * w, 3), np.float32)
        self.conf = np.zeros(h * w, np.float32)
        self.resid = np.zeros(h * w, np.float32)

    def put(self, index: np.ndarray, g: np.ndarray, conf: np.ndarray, resid: np.ndarray) -> None:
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
