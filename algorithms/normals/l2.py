"""Least-squares photometric stereo (Woodham 1980), vectorised, blocked and threaded.

For each pixel solve ``min_g || W (I - L g) ||_2`` with ``g = albedo * n``;
``L`` is the ``(k, 3)`` scaled light matrix (distant) or the pixel's own
``(k, 3)`` light vectors (near-field).

Two paths:

*Distant lights, no weights* (the common case). ``g = P I`` with the
``(3, k)`` pseudo-inverse ``P = (L^T L)^-1 L^T``, one small sgemm per block of
pixels on a view of the frames (no copy of the stack). In the same
cache-hot block the residual follows from ``||I - L g||^2 = ||I||^2 - g^T M g``
(``M = L^T L``), the albedo from ``|g|``, and the unit normals are written
straight into the ``(h, w, 3)`` output. Blocks run on a few threads
(numpy, BLAS and OpenCV release the GIL) with BLAS itself limited to one
thread meanwhile.

*Weighted, distant lights.* Per pixel normal equations
``A g = b`` with ``A = sum_k w l l^T``, ``b = sum_k w i l``, on
component-major blocks, solved in closed form
(:func:`~algorithms.normals._linalg.solve_sym3_planar`); the weighted
residual is ``sum_k w i^2 - b . g``. Blocks on threads too.

*Near-field lights* (weighted or not). The same normal equations without
building the ``(3, k, n)`` light vectors: on the flat part each is
``s_k e_k (q_k - p)``, a per-light constant times one geometric factor
``e`` (:class:`~algorithms.lights.PlaneGeometry`) times the LED's offset
from the pixel's part point ``p``. So ``b`` is one ``(4, k)`` sgemm on
``w e i`` plus a per-pixel correction in ``p``, and ``A`` one ``(10, k)``
sgemm on ``w e^2``. Unweighted, ``A`` depends on the rig alone: its
inverse is computed once per rig and frame size and kept (a station's
next capture only pays for ``e i``, one sgemm and a 3 x 3 product per
pixel). Blocks are whole rows, small enough to stay in cache.

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 139-144, 1980.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import mmap
import os
import shutil
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from algorithms.normals._common import ResultBuilder, block_spans, default_workers, map_blocks
from algorithms.normals._linalg import (apply_sym3_planar, interleave3, inv_sym3_planar, planar_normal_equations,
                                        solve_sym3_planar)
from algorithms.normals._params import CHUNK_PIXELS, MIN_OBSERVATIONS, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.stack import ImageStack

#: pixels per block of the distant fast path. Long numpy calls keep the GIL released for long
#: stretches, so two threads overlap; with small (L2-sized) blocks the many short calls hand
#: the GIL back and forth and the threads serialise.
FAST_CHUNK = 1 << 16
#: pixels per block of the near-field path, rounded down to whole rows (at least one): small enough
#: that a block's few (k, n) float32 arrays stay in the core's cache (1.5 MB each for k = 24)
NEAR_CHUNK = 1 << 14
#: pixels per block of the weighted path (3 x k x 32768 float32 light vectors = 9.4 MB
#: for k = 24): the best of 8192 ... 65536 with two threads
WEIGHTED_CHUNK = 1 << 15
#: pixels per block of :meth:`NearStream.finish` (whole rows): a few long numpy calls per block, as
#: :data:`FAST_CHUNK`, so the threads overlap instead of handing the GIL back and forth
FINISH_CHUNK = 1 << 16
#: float32 values in a 4 kB memory page
PAGE_FLOATS = 1024


def observation_weights(
    i: np.ndarray,
    *,
    shadow_threshold: float | None,
    saturation_threshold: float | None,
) -> np.ndarray:
    """``(k, n)`` float32 0/1 weights that drop shadowed and saturated observations.

    ``shadow_threshold`` is relative to each pixel's brightest observation
    (exposure-invariant); ``saturation_threshold`` is absolute, in the
    stack's linear units (1.0 = full scale of the sensor).
    """
    w = np.ones(i.shape, np.float32)
    if shadow_threshold is not None:
        w *= i > np.float32(shadow_threshold) * i.max(axis=0, keepdims=True)
    if saturation_threshold is not None:
        w *= i < np.float32(saturation_threshold)
    return w


def _distant_block(i: np.ndarray, p4: np.ndarray, m4: np.ndarray, keep: np.ndarray | None,
                   normals: np.ndarray, albedo: np.ndarray, conf: np.ndarray, resid: np.ndarray) -> int:
    """Fill one block's outputs from its ``(k, n)`` intensities (the distant, unweighted kernel).

    ``p4`` is the ``(3, k)`` pseudo-inverse ``P`` padded with a zero row to
    ``(4, k)`` and ``m4`` is ``M = L^T L`` padded to ``(4, 4)``: OpenBLAS's
    sgemm is several times faster for 4 rows than for 3. ``g = P I`` and, for
    the least-squares ``g``, ``||I - L g||^2 = ||I||^2 - g^T M g``. ``keep``
    (n,) bool zeroes pixels outside the mask (``None``: keep all). Writes unit
    ``normals`` (n, 3), ``albedo``, ``conf`` and RMS ``resid`` (n,) in place;
    every step runs on the block while it is still in cache (L3 for the
    default 65536-pixel blocks). Returns the number of pixels with a
    non-zero albedo.
    """
    k = i.shape[0]
    g4 = p4 @ i  # (4, n) planar: every following op is on contiguous rows
    g = g4[:3]
    ssq = np.einsum("kn,kn->n", i, i)
    bg = np.einsum("cn,cn->n", (m4 @ g4)[:3], g)
    np.einsum("cn,cn->n", g, g, out=albedo)
    np.sqrt(albedo, out=albedo)
    scale = np.maximum(albedo, np.float32(1e-30))  # g = 0 stays 0 below
    np.divide(1, scale, out=scale)
    if keep is not None:
        scale *= keep
        albedo *= keep
    g *= scale
    interleave3(g, normals)
    inv_k = np.float32(1.0 / k)
    np.subtract(ssq, bg, out=bg)
    np.maximum(bg, 0, out=bg)
    bg *= inv_k
    np.sqrt(bg, out=resid)
    ssq *= inv_k
    rms = np.sqrt(ssq, out=ssq)
    # confidence 1 - resid / rms, written so an all-dark pixel (rms = 0) gets 0
    np.minimum(resid, rms, out=conf)
    np.subtract(rms, conf, out=conf)
    np.maximum(rms, np.float32(1e-30), out=rms)
    np.divide(conf, rms, out=conf)
    if keep is not None:
        conf *= keep
        resid *= keep
    return int(np.count_nonzero(albedo))


def _solve_distant(stack: ImageStack, chunk: int, workers: int, gather: bool) -> NormalResult:
    """The unweighted distant path (see module docstring)."""
    lights = stack.lights.matrix().astype(np.float64)
    m64 = lights.T @ lights
    if np.linalg.cond(m64) > 1e8:
        raise ValueError("the light directions are (nearly) coplanar: L^T L is singular")
    p4 = np.zeros((4, stack.k), np.float32)
    p4[:3] = np.linalg.solve(m64, lights.T)
    m4 = np.zeros((4, 4), np.float32)
    m4[:3, :3] = m64
    k = stack.k
    h, w = stack.shape
    flat = stack.grey().reshape(k, h * w)
    mask = None if stack.mask is None else stack.mask.ravel()
    alloc = np.zeros if gather else np.empty  # the full-frame path writes every pixel
    normals, albedo = alloc((h * w, 3), np.float32), alloc(h * w, np.float32)
    conf, resid = alloc(h * w, np.float32), alloc(h * w, np.float32)
    valid: list[int] = []  # pixels with an albedo, per block (list.append is atomic under the GIL)
    if gather:
        index = np.flatnonzero(mask)
        starts = range(0, index.size, chunk)

        def run(s: int) -> None:
            idx = index[s : s + chunk]
            n = idx.size
            outs = np.empty((n, 3), np.float32), np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
            valid.append(_distant_block(flat[:, idx], p4, m4, None, *outs))
            normals[idx], albedo[idx], conf[idx], resid[idx] = outs
    else:
        starts = range(0, h * w, chunk)

        def run(s: int) -> None:
            e = min(s + chunk, h * w)
            valid.append(_distant_block(flat[:, s:e], p4, m4, None if mask is None else mask[s:e],
                                        normals[s:e], albedo[s:e], conf[s:e], resid[s:e]))

    map_blocks(run, starts, workers)
    stats = {"valid_pixels": int(sum(valid))}
    return NormalResult(normals.reshape(h, w, 3), albedo.reshape(h, w), conf.reshape(h, w), resid.reshape(h, w), stats)


def _solve_weighted(stack: ImageStack, *, shadow_threshold, saturation_threshold, min_observations: int,
                    chunk: int, workers: int, gather: bool) -> NormalResult:
    """Per-pixel weighted normal equations of distant lights, component-major blocks."""
    k = stack.k
    h, w = stack.shape
    flat = stack.grey().reshape(k, h * w)
    l = stack.lights.matrix()
    weighted = shadow_threshold is not None or saturation_threshold is not None
    out = ResultBuilder(stack.shape)

    def run(span) -> None:
        idx = np.arange(span.start, span.stop) if isinstance(span, slice) else span
        i = flat[:, span]
        wts = observation_weights(i, shadow_threshold=shadow_threshold, saturation_threshold=saturation_threshold) if weighted else None
        a, b = planar_normal_equations(l, wts, i)
        g, ok = solve_sym3_planar(a, b)
        used = np.full(idx.size, np.float32(k)) if wts is None else wts.sum(axis=0)
        ok &= used >= min_observations
        g *= ok
        # sum_k w (i - l.g)^2 = sum_k w i^2 - b.g, since A g = b (g = 0 where not solved)
        wii = np.einsum("kn,kn->n", i if wts is None else i * wts, i)
        n_used = np.maximum(used, 1)
        resid = np.sqrt(np.maximum(wii - np.einsum("cn,cn->n", b, g), 0) / n_used)
        rms_i = np.sqrt(wii / n_used)
        fit = 1 - np.minimum(resid / np.maximum(rms_i, 1e-30), 1)
        conf = np.where(ok, used / k * fit, 0)
        out.put(span, g.T, conf, resid)

    map_blocks(run, block_spans(stack, chunk, masked=gather), workers)
    return out.finish({}, stack.mask)


def _near_matrices(geo) -> tuple[np.ndarray, np.ndarray]:
    """The ``(4, k)`` and ``(10, k)`` float32 light-side matrices of the near-field kernel (:func:`_solve_near`).

    With ``l_j = s_j e_j (q_j - p)`` and ``p = (x, y, 0)``: ``b = sum_j w i l = Q^T c - p c_3`` with
    ``c = w e i`` and ``Q^T`` the first rows of ``bm = [s q_x; s q_y; s q_z; s]``, and
    ``A = sum_j w l l^T`` follows from ``H = am @ (w e^2)``, ``am`` holding ``s^2`` times the upper
    triangle of ``q q^T``, then ``q``, then 1 (:func:`_near_normal_equations`).
    """
    q, s = geo.q, geo.scale
    bm = np.vstack([q.T * s, s]).astype(np.float32)
    rows = [q[:, c] * q[:, d] for c, d in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    am = (np.vstack(rows + [q[:, 0], q[:, 1], q[:, 2], np.ones(len(s))]) * s**2).astype(np.float32)
    return bm, am


def _near_b(g4: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``b`` ``(3, ...)`` of a block from ``g4 = bm @ (w e i)`` (:func:`_near_matrices`, ``(4, ...)``) and the
    pixels' part coordinates ``x``, ``y`` (mm, broadcasting against the block's pixel shape)."""
    return np.stack([g4[0] - x * g4[3], g4[1] - y * g4[3], g4[2]])


def _near_a(h: np.ndarray, x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Upper-triangle rows ``(a00, a01, a02, a11, a12, a22)`` of ``A`` from ``h = am @ (w e^2)``
    (``(10, ...)``, :func:`_near_matrices`) and the pixels' part coordinates (as :func:`_near_b`)."""
    xh9, yh9 = x * h[9], y * h[9]
    return [
        h[0] - x * (2 * h[6] - xh9),
        h[1] - x * h[7] - y * (h[6] - xh9),
        h[2] - x * h[8],
        h[3] - y * (2 * h[7] - yh9),
        h[4] - y * h[8],
        np.broadcast_to(h[5], (h[6] * x).shape),
    ]


#: the last unweighted near-field solve's inverse normal matrices: ``{(shape, lights): (inv, ok)}``
_NEAR_CACHE: dict = {}
_NEAR_LOCK = threading.Lock()
#: folder of the kept inverses' files (:func:`keep_near_inverses`); None: kept in this process only
_NEAR_DIR: Path | None = None
#: file name prefix of a kept inverse in :data:`_NEAR_DIR`
NEAR_FILE_PREFIX = "near-inverse-"
#: a kept inverse is written to its folder only while the disk has this many times its size free
NEAR_FILE_ROOM = 16


def keep_near_inverses(folder: str | os.PathLike | None) -> None:
    """Keep the near-field inverse normal matrices as files in ``folder``, shared by every process using it.

    The unweighted near-field solve's ``A^-1`` (:func:`_solve_near`) depends on the rig geometry and the
    frame size only. With a folder, the first process to need it for a rig and size writes it to
    ``folder/near-inverse-<hash>.npy`` (``(7, h * w)`` float32: the six upper-triangle rows, then 1 where
    ``A`` is regular; 28 bytes a pixel); every process, including later ones (a restarted daemon's
    workers), maps that file read-only instead of computing it: one copy in the page cache for all
    of them, no anonymous memory. Only the latest rig and size is kept (older files are removed). A file
    that cannot be written (read-only folder, or less than :data:`NEAR_FILE_ROOM` times its size free
    on the disk: the inspections' data comes first) leaves the inverse in this process's memory, as
    without a folder; a file that cannot be read is recomputed.

    Parameters
    ----------
    folder : path or None
        Created if missing; None: keep the inverse in this process only (the default).
    """
    global _NEAR_DIR
    with _NEAR_LOCK:
        _NEAR_DIR = None if folder is None else Path(folder)
        _NEAR_CACHE.clear()


def prepare_near_inverse(lights, shape: tuple[int, int], workers: int | None = None) -> bool:
    """Compute (or map) the kept inverse of an unweighted near-field ``l2`` solve of ``shape`` frames
    under ``lights`` now, so that no stack pays for it (a station's workers call this when they start).

    Returns
    -------
    bool
        False when ``lights`` are distant (nothing to prepare).
    """
    if lights.is_distant:
        return False
    geo = lights.plane_geometry(shape)
    _near_inverse(lights, geo, _near_matrices(geo)[1], shape, max(1, NEAR_CHUNK // shape[1]), default_workers(workers))
    return True


def _near_file(key: tuple) -> Path | None:
    if _NEAR_DIR is None:
        return None
    return _NEAR_DIR / f"{NEAR_FILE_PREFIX}{hashlib.sha256(repr(key).encode()).hexdigest()[:20]}.npy"


def _map_npy(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    """``path``'s float32 ``.npy`` of ``shape``, mapped read-only with its page tables filled
    (``MAP_POPULATE``: one call, not a fault per page); None if it is missing or not that array."""
    try:
        with open(path, "rb") as f:
            read = {(1, 0): np.lib.format.read_array_header_1_0,
                    (2, 0): np.lib.format.read_array_header_2_0}.get(np.lib.format.read_magic(f))
            if read is None:
                return None
            fshape, fortran, dtype = read(f)
            offset = f.tell()
            if fshape != shape or fortran or dtype != np.float32:
                return None
            size = offset + 4 * math.prod(shape)
            if os.fstat(f.fileno()).st_size != size:
                return None
            buf = mmap.mmap(f.fileno(), size, flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0),
                            prot=mmap.PROT_READ)
    except (OSError, ValueError):
        return None
    return np.frombuffer(buf, np.float32, offset=offset).reshape(shape)


def _store_npy(path: Path, arr: np.ndarray) -> np.ndarray:
    """Write ``arr`` to ``path`` atomically (others see the whole file or none) and return the mapped file
    (the anonymous copy can then go); ``arr`` itself when the file cannot be written or read back."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if shutil.disk_usage(path.parent).free < NEAR_FILE_ROOM * arr.nbytes:
            return arr  # a cache never takes what the inspections need of the disk
        with open(tmp, "wb") as f:
            np.save(f, arr)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        return arr
    for old in path.parent.glob(f"{NEAR_FILE_PREFIX}*.npy"):  # one rig and size kept, as in memory
        if old != path:
            old.unlink(missing_ok=True)  # a process mapping it keeps its pages until it lets go
    mapped = _map_npy(path, arr.shape)
    return arr if mapped is None else mapped


def _near_inverse(lights, geo, am: np.ndarray, shape: tuple[int, int], step: int,
                  workers: int) -> tuple[np.ndarray, np.ndarray]:
    """``A^-1`` of every pixel of the unweighted near-field solve, ``(6, h * w)`` float32 upper triangles,
    and where ``A`` is regular, ``(h * w,)`` float32, 1 or 0.

    ``A = sum_k l l^T`` depends on the rig geometry and the frame size only, so it is computed once
    and kept for the next stack of the same rig (a station's captures): one entry, 28 bytes a pixel
    (140 MB at 5 MP), in this process or in a file every process maps (:func:`keep_near_inverses`).
    """
    key = (shape, json.dumps(lights.to_dict(), sort_keys=True))
    with _NEAR_LOCK:
        hit = _NEAR_CACHE.get(key)
        if hit is not None:
            return hit
        _NEAR_CACHE.clear()
        h, w = shape
        path = _near_file(key)
        both = None if path is None else _map_npy(path, (7, h * w))
        if both is None:
            both = np.empty((7, h * w), np.float32)

            def run(r0: int) -> None:
                r1 = min(r0 + step, h)
                e2 = geo.factors(slice(r0, r1))
                e2 *= e2
                a = _near_a((am @ e2).reshape(10, r1 - r0, w), geo.x, geo.y[r0:r1, None])
                ok = inv_sym3_planar([r.reshape(-1) for r in a], both[:6, r0 * w : r1 * w])
                both[6, r0 * w : r1 * w] = ok

            map_blocks(run, range(0, h, step), workers)
            if path is not None:
                both = _store_npy(path, both)
        _NEAR_CACHE[key] = hit = (both[:6], both[6])
        return hit


def _solve_near(stack: ImageStack, *, shadow_threshold, saturation_threshold, min_observations: int,
                chunk: int, workers: int, gather: bool) -> NormalResult:
    """Near-field lights (flat-part geometry): per-pixel normal equations from small sgemms per block.

    The light vectors are never built: their per-pixel, per-light geometric factor ``e``
    (:meth:`~algorithms.lights.PlaneGeometry.factors`) times the intensities (and weights) goes
    through one ``(4, k)`` product for ``b`` (:func:`_near_matrices`). Unweighted, ``A`` is the
    rig's alone and its inverse comes from :func:`_near_inverse` (computed once per rig and frame
    size); weighted, ``w e^2`` goes through a ``(10, k)`` product for ``A`` and the ``3 x 3`` systems
    are solved in closed form. Blocks are whole rows (masked pixels gathered when ``gather``), on
    ``workers`` threads.
    """
    k = stack.k
    h, w = stack.shape
    flat = stack.grey().reshape(k, h * w)
    geo = stack.lights.plane_geometry((h, w))
    bm, am = _near_matrices(geo)
    weigh = {"shadow_threshold": shadow_threshold, "saturation_threshold": saturation_threshold}
    weighted = shadow_threshold is not None or saturation_threshold is not None
    step = max(1, chunk // w)
    inv_all, ok_all = (None, None) if weighted else _near_inverse(stack.lights, geo, am, (h, w), step, workers)
    mask = None if stack.mask is None else stack.mask.ravel()
    alloc = np.zeros if gather else np.empty
    normals, albedo = alloc((h * w, 3), np.float32), alloc(h * w, np.float32)
    conf, resid = alloc(h * w, np.float32), alloc(h * w, np.float32)
    valid: list[int] = []

    def block(i, factors, x, y, shape, span, keep, outs) -> None:
        wts = observation_weights(i, **weigh) if weighted else None
        if wts is None:
            c = factors(times=i)  # e i
        else:
            e = factors()
            c = e * i
            c *= wts
            e *= e
            e *= wts
        if wts is None:
            g, ok, b = _near_unweighted(bm @ c, x, y, shape, inv_all[:, span], ok_all[span])
        else:
            b = _near_b((bm @ c).reshape(4, *shape), x, y).reshape(3, -1)
            a = _near_a((am @ e).reshape(10, *shape), x, y)
            g, ok = solve_sym3_planar(np.stack(a).reshape(6, -1), b)
        used = None if wts is None else wts.sum(axis=0)
        wii = np.einsum("kn,kn->n", i if wts is None else i * wts, i)
        valid.append(_finish_block(g, ok, b, wii, used, k, min_observations, keep, *outs))

    if gather:
        index = np.flatnonzero(mask)

        def run(s: int) -> None:
            idx = index[s : s + chunk]
            rows, cols = idx // w, idx % w
            n = idx.size
            outs = np.empty((n, 3), np.float32), np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
            block(flat[:, idx], functools.partial(geo.factors, rows, cols), geo.x[cols], geo.y[rows], (n,), idx,
                  None, outs)
            normals[idx], albedo[idx], conf[idx], resid[idx] = outs

        starts = range(0, index.size, chunk)
    else:

        def run(r0: int) -> None:
            r1 = min(r0 + step, h)
            s, e = r0 * w, r1 * w
            block(flat[:, s:e], functools.partial(geo.factors, slice(r0, r1)), geo.x, geo.y[r0:r1, None],
                  (r1 - r0, w), slice(s, e), None if mask is None else mask[s:e],
                  (normals[s:e], albedo[s:e], conf[s:e], resid[s:e]))

        starts = range(0, h, step)
    map_blocks(run, starts, workers)
    return NormalResult(normals.reshape(h, w, 3), albedo.reshape(h, w), conf.reshape(h, w), resid.reshape(h, w),
                        {"valid_pixels": int(sum(valid))})


def _near_unweighted(g4: np.ndarray, x: np.ndarray, y: np.ndarray, shape: tuple[int, ...], inv: np.ndarray,
                     ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(g, ok, b)`` of an unweighted near-field block from ``g4 = bm @ (e i)`` (``(4, n)``,
    :func:`_near_matrices`), the pixels' part coordinates (as :func:`_near_b`, ``shape`` the block's pixel
    shape) and the block's kept inverse ``inv`` (``(6, n)``) and regular flags ``ok`` (1 / 0)."""
    b = _near_b(g4.reshape(4, *shape), x, y).reshape(3, -1)
    return apply_sym3_planar(inv, b, np.empty_like(b)), ok != 0, b


class NearStream:
    """The unweighted near-field ``l2`` solve of a stack whose frames arrive one at a time.

    ``b = sum_j e_j i_j bm_j`` (before its per-pixel correction in ``p``, :func:`_near_matrices`) and
    ``sum_j i_j^2`` are sums over the frames, so each frame is added to them as it lands
    (:meth:`add`: its factors ``e_j`` times its intensities, four multiply-adds and a square per
    pixel, in row blocks that stay in cache); a station capture's frames land over seconds, and this
    work is done by then. :meth:`finish` then only applies the kept inverse (:func:`_near_inverse`)
    and writes the outputs: the normals of :func:`solve_l2` (same sums in another order: float32
    rounding apart). 20 bytes a pixel (the four ``b`` rows and the sum of squares).

    Parameters
    ----------
    lights : NearFieldLights
        The stack's light model (the frames' order is its lights' order).
    shape : (h, w)
        Frame size.
    params : L2Params
        Unweighted ones (:func:`stream_l2` checks).
    """

    def __init__(self, lights, shape: tuple[int, int], params: "L2Params"):
        self.lights, self.shape, self.params = lights, tuple(shape), params
        self.k = lights.k
        h, w = self.shape
        self.geo = lights.plane_geometry(self.shape)
        self.bm = _near_matrices(self.geo)[0]
        self.g4 = np.zeros((4, h * w), np.float32)
        self.wii = np.zeros(h * w, np.float32)
        # the outputs, their pages mapped now: first-touching 16 bytes a pixel of fresh memory costs as much as
        # the rest of the finish (page faults), and the frames still take seconds to land
        self._out = (np.empty((h * w, 3), np.float32),) + tuple(np.empty(h * w, np.float32) for _ in range(3))
        for arr in self._out:
            arr.reshape(-1)[:: PAGE_FLOATS] = 0
        self.added = 0
        self.step = max(1, (params.chunk_pixels or NEAR_CHUNK) // w)
        self.seconds = 0.0  # time spent in add()

    def _light(self, j: int):
        g = self.geo
        one = slice(j, j + 1)
        return replace(g, u=g.u[one], v=g.v[one], cu=None if g.cu is None else g.cu[one],
                       cv=None if g.cv is None else g.cv[one], mu=g.mu[one], scale=g.scale[one], q=g.q[one])

    def add(self, frame: np.ndarray) -> None:
        """Add the next frame (``(h, w)`` grey, in light order) to the sums.

        Raises
        ------
        ValueError
            All ``k`` frames are in already, or ``frame`` is not ``(h, w)``.
        """
        t0 = time.perf_counter()
        h, w = self.shape
        if self.added >= self.k:
            raise ValueError(f"all {self.k} frames were added already")
        if frame.shape != self.shape:
            raise ValueError(f"frame {self.added} is {frame.shape}, the stream is {self.shape}")
        j, geo = self.added, self._light(self.added)
        col = self.bm[:, j : j + 1]
        flat = frame.reshape(1, h * w)
        with np.errstate(invalid="ignore", over="ignore"):  # a NaN / inf frame: the stack's own check refuses it
            for r0 in range(0, h, self.step):  # row blocks, each in cache for all its passes
                s, e = r0 * w, min(r0 + self.step, h) * w
                i = flat[:, s:e]
                c = geo.factors(slice(r0, min(r0 + self.step, h)), times=i)  # (1, n): e_j i_j
                self.g4[:, s:e] += col * c
                self.wii[s:e] += i[0] * i[0]
        self.added += 1
        self.seconds += time.perf_counter() - t0

    def finish(self, stack: ImageStack) -> NormalResult:
        """The normals of ``stack`` (the frames added, its mask and light model) from the sums.

        Raises
        ------
        ValueError
            Not every frame was added, or ``stack`` is not the stream's size, frames or light model.
        """
        k, (h, w) = self.k, self.shape
        if self.added != k:
            raise ValueError(f"{self.added} of {k} frames were added")
        if stack.shape != self.shape or stack.k != k or stack.lights.to_dict() != self.lights.to_dict():
            raise ValueError("the stack is not the one streamed (size, frames or light model differ)")
        if self._out is None:
            raise ValueError("the stream was finished already (its outputs are that result's)")
        workers = default_workers(self.params.workers)
        geo, step = self.geo, max(1, FINISH_CHUNK // w)  # long calls: the threads overlap (FAST_CHUNK)
        inv_all, ok_all = _near_inverse(self.lights, geo, _near_matrices(geo)[1], self.shape, self.step, workers)
        mask = None if stack.mask is None else stack.mask.ravel()
        (normals, albedo, conf, resid), self._out = self._out, None
        valid: list[int] = []

        def run(r0: int) -> None:
            r1 = min(r0 + step, h)
            s, e = r0 * w, r1 * w
            g, ok, b = _near_unweighted(self.g4[:, s:e], geo.x, geo.y[r0:r1, None], (r1 - r0, w),
                                        inv_all[:, s:e], ok_all[s:e])
            valid.append(_finish_block(g, ok, b, self.wii[s:e], None, k, self.params.min_observations,
                                       None if mask is None else mask[s:e],
                                       normals[s:e], albedo[s:e], conf[s:e], resid[s:e]))

        map_blocks(run, range(0, h, step), workers)
        return NormalResult(normals.reshape(h, w, 3), albedo.reshape(h, w), conf.reshape(h, w), resid.reshape(h, w),
                            {"valid_pixels": int(sum(valid)), **_l2_stats(self.params, workers, self.lights, "near"),
                             "streamed": True, "frames_added_s": self.seconds})


def stream_l2(lights, shape: tuple[int, int], **params) -> NearStream | None:
    """A :class:`NearStream` for an ``l2`` solve with ``params`` of ``shape`` frames under ``lights``; None when
    the solve cannot be accumulated frame by frame (distant lights, or weights: a weight needs the pixel's
    brightest frame).

    Raises
    ------
    ValueError
        ``params`` break :class:`L2Params`.
    """
    p = L2Params.parse(params)
    if lights.is_distant or p.shadow_threshold is not None or p.saturation_threshold is not None:
        return None
    return NearStream(lights, shape, p)


def _l2_stats(p: "L2Params", workers: int, lights, path: str) -> dict:
    """The ``stats`` entries every ``l2`` result carries (method, parameters, path)."""
    return {"method": "l2", "params": {**p.as_dict(), "workers": workers}, "light_model": lights.kind, "path": path,
            "iterations": 1, "converged_fraction": 1.0}


def _dot3(a: np.ndarray, b: np.ndarray, out: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``out = sum_c a[c] b[c]`` of two ``(3, n)`` arrays, in place (``t``: an ``(n,)`` scratch row)."""
    np.multiply(a[0], b[0], out=out)
    for c in (1, 2):
        out += np.multiply(a[c], b[c], out=t)
    return out


def _finish_block(g: np.ndarray, ok: np.ndarray, b: np.ndarray, wii: np.ndarray, used: np.ndarray | None, k: int,
                  min_observations: int, keep: np.ndarray | None, normals: np.ndarray, albedo: np.ndarray,
                  conf: np.ndarray, resid: np.ndarray) -> int:
    """Write one block's unit ``normals`` (n, 3), ``albedo``, ``conf`` and RMS ``resid`` (n,) from its
    solved ``(3, n)`` ``g`` (``ok``: solvable), ``b`` and ``wii = sum_k w i^2``; ``used``: observations
    per pixel (None: all ``k``); ``keep`` zeroes pixels outside the mask. Returns the pixels with an albedo.

    The weighted residual is ``sum_k w (i - l.g)^2 = wii - b.g`` (``A g = b``); the confidence is the
    fraction of observations used times ``1 - resid / rms_intensity`` (0 where not solved).
    """
    if used is not None:
        ok &= used >= min_observations
    if keep is not None:
        ok &= keep
    g *= ok
    t = np.empty_like(albedo)  # one scratch row: every step below writes in place
    _dot3(b, g, resid, t)
    np.subtract(wii, resid, out=resid)
    _dot3(g, g, albedo, t)
    np.sqrt(albedo, out=albedo)
    good = albedo > 0
    np.maximum(albedo, np.float32(1e-30), out=t)  # g = 0 where the albedo is: it stays 0
    np.divide(1, t, out=t)
    g *= t
    interleave3(g, normals)
    inv_n = np.float32(1 / k) if used is None else 1 / np.maximum(used, np.float32(1))
    np.maximum(resid, 0, out=resid)
    resid *= inv_n
    np.sqrt(resid, out=resid)
    rms = np.multiply(wii, inv_n, out=t)
    np.sqrt(rms, out=rms)
    # confidence 1 - min(resid / rms, 1), written so an all-dark pixel (rms = 0) gets 0
    np.minimum(resid, rms, out=conf)
    np.subtract(rms, conf, out=conf)
    np.maximum(rms, np.float32(1e-30), out=rms)
    conf /= rms
    if used is not None:
        conf *= used / np.float32(k)
    conf *= good
    resid *= good
    return int(np.count_nonzero(good))


@dataclass(frozen=True)
class L2Params(SolverParams):
    """Parameters of ``l2`` (least squares)."""

    shadow_threshold: float | None = param(
        None, "Drop observations darker than this fraction of the pixel's brightest one (e.g. 0.05; "
              "relative, so exposure-invariant); null keeps all.", ge=0, le=1)
    saturation_threshold: float | None = param(
        None, "Drop observations at or above this linear intensity (e.g. 0.98; 1.0 = the sensor's full "
              "scale); null keeps all.", ge=1e-6, le=1e6)
    min_observations: int = MIN_OBSERVATIONS(3, "Pixels with fewer usable observations are left invalid (normal 0).")
    chunk_pixels: int | None = CHUNK_PIXELS(None)
    workers: int | None = WORKERS()


@register("l2", params=L2Params)
def solve_l2(stack: ImageStack, p: L2Params) -> NormalResult:
    """Least-squares normals and albedo.

    Grey or colour stack (colour is averaged to grey) with a light model.
    Without weights and with distant lights the pseudo-inverse path runs
    (blocks of 65536 pixels unless ``chunk_pixels``); near-field lights take
    the factored near-field path (whole rows, about 16384 pixels; the
    unweighted normal matrices' inverse is kept for the next stack of the
    same rig and frame size, 28 bytes a pixel, in a file all the
    workers map when :func:`keep_near_inverses` names a folder); otherwise per-pixel normal
    equations (blocks of 32768).

    Returns
    -------
    NormalResult
        ``confidence`` is the fraction of observations used times the fit
        quality ``1 - rms_residual / rms_intensity``; ``residual`` is the RMS
        residual over used observations (intensity units).

    Raises
    ------
    ValueError
        A parameter outside its declaration (:class:`L2Params`), fewer than
        3 images, or (distant, unweighted) coplanar lights.

    Examples
    --------
    >>> from algorithms.render import lambertian_sphere
    >>> scene = lambertian_sphere(64)
    >>> res = solve_l2(scene.stack)
    >>> bool(abs(res.normals[32, 32, 2] - 1) < 1e-2)
    True
    """
    lights = stack.lights
    workers = default_workers(p.workers)
    weighted = p.shadow_threshold is not None or p.saturation_threshold is not None or not lights.is_distant
    # a nearly-full mask is cheaper to solve whole and cut afterwards than to gather
    gather = stack.mask is not None and stack.mask.mean() < 0.6
    if not lights.is_distant:
        res = _solve_near(
            stack, shadow_threshold=p.shadow_threshold, saturation_threshold=p.saturation_threshold,
            min_observations=p.min_observations, chunk=p.chunk_pixels or NEAR_CHUNK, workers=workers,
            gather=gather,
        )
    elif weighted:
        res = _solve_weighted(
            stack, shadow_threshold=p.shadow_threshold, saturation_threshold=p.saturation_threshold,
            min_observations=p.min_observations, chunk=p.chunk_pixels or WEIGHTED_CHUNK, workers=workers,
            gather=gather,
        )
    else:
        res = _solve_distant(stack, p.chunk_pixels or FAST_CHUNK, workers, gather)
    res.stats.update(_l2_stats(p, workers, lights,
                               "near" if not lights.is_distant else "weighted" if weighted else "distant-pinv"))
    return res
