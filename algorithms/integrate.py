"""Depth from normals: least-squares integration of the surface gradient.

A unit normal ``n = (nx, ny, nz)`` (x right, y up, z towards the camera) of
a surface ``z(x, y)`` gives its slopes ``p = dz/dx = -nx/nz`` and
``q = dz/dy = -ny/nz``. Image rows grow *downwards*, i.e. towards -y, so in
array terms ``dz/dcol = p`` and ``dz/drow = -q``.

Both solvers minimise the same discrete energy over the pixels of a mask,

    E(z) = sum over 4-neighbour pairs (a, b) inside the mask of
           (z_b - z_a - g_ab)^2,

where ``g_ab`` is the trapezoidal mean of the two pixels' gradients along the
pair. Its normal equations are a graph-Laplacian (Poisson) system with
natural Neumann boundary conditions on the mask outline:

- ``method="dct"``: on a full rectangle the Laplacian is diagonalised by the
  type-II DCT, so the system is solved exactly in ``O(N log N)``
  (Simchony et al. 1990; the Neumann-boundary form of Frankot & Chellappa
  1988). With a partial mask, pixels outside it are taken as flat (slope 0)
  and the mask's bounding box is integrated; fast, but biased near the
  outline when the part's edge is not at constant height.
- ``method="sparse"``: only the mask's own pairs, as a sparse system solved
  by conjugate gradients preconditioned with the DCT solve of the bounding
  box (a few iterations for compact masks); if that converges slowly
  (slits, many islands) it continues from where it is with an algebraic
  multigrid preconditioner (Ruge-Stueben, pyamg), whose iteration count does
  not depend on the mask's shape.
- ``method="auto"``: ``dct`` when every pixel is valid, else ``sparse``
  (which hands a rectangular mask to the exact DCT solve: same equations).

Offset: the integration constant is not observable. The result has zero mean
over the mask; with ``sparse``, each 4-connected piece of the mask separately
(their relative heights are unknowable from normals). Pixels outside the
mask are NaN.

References
----------
.. [1] R. T. Frankot, R. Chellappa, "A method for enforcing integrability in
   shape from shading algorithms", IEEE TPAMI 10(4), 1988.
.. [2] T. Simchony, R. Chellappa, M. Shao, "Direct analytical methods for
   solving Poisson equations in computer vision problems", IEEE TPAMI 12(5),
   1990.
.. [3] Y. Queau, J.-D. Durou, J.-F. Aujol, "Normal integration: a survey",
   J. Math. Imaging Vis. 60, 2018.
"""

from __future__ import annotations

import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.fft
import scipy.ndimage
import scipy.sparse

__all__ = ["depth_from_normals", "surface_gradients", "METHODS"]

METHODS = ("auto", "dct", "sparse")

log = logging.getLogger(__name__)

#: threads of the DCT transforms (scipy.fft ``workers``)
FFT_WORKERS = os.cpu_count() or 1
#: DCT-preconditioned CG hands over to multigrid when it predicts more steps than this
_DCT_PCG_BUDGET = 30
#: iteration cap of the multigrid-preconditioned stage (it normally needs < 15)
_AMG_MAXITER = 200


def surface_gradients(normals: np.ndarray, *, nz_min: float = 0.05, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """Slopes ``p = dz/dx`` and ``q = dz/dy`` (x right, y up) of a normal map.

    Parameters
    ----------
    normals : (h, w, 3) float ndarray
        Unit normals (x, y, z), z towards the camera.
    nz_min : float
        ``nz`` is clamped to at least this before dividing, which bounds the
        slope at ``sqrt(1 - nz_min^2) / nz_min`` (about 20 for 0.05, i.e.
        87 deg); back-facing and zero normals become steep or flat, never
        infinite.
    dtype : numpy float dtype
        Precision of the slopes (``float32`` for the DCT solve: half the
        memory traffic; default ``float64``).

    Returns
    -------
    p, q : (h, w) ndarray of ``dtype``
        Dimensionless slopes. ``dz/dcol = p`` and ``dz/drow = -q``.
    """
    n = np.asarray(normals)
    nz = np.maximum(n[..., 2], nz_min, dtype=dtype)
    np.negative(nz, out=nz)
    return np.divide(n[..., 0], nz, dtype=dtype), np.divide(n[..., 1], nz, dtype=dtype)


def depth_from_normals(
    normals: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    pixel_size_mm: float | None = None,
    method: str = "auto",
    nz_min: float = 0.05,
    tol: float = 1e-6,
) -> np.ndarray:
    """Integrate a normal map into a depth map (z towards the camera).

    Parameters
    ----------
    normals : (h, w, 3) float ndarray
        Unit normals, x right, y up, z towards the camera (as the solvers in
        :mod:`algorithms.normals` return them). Values outside ``mask`` are
        ignored and may be anything, NaN included.
    mask : (h, w) bool ndarray, optional
        Pixels to integrate. ``None`` means every pixel whose normal has
        non-zero length (the solvers mark unsolved pixels with zero normals).
    pixel_size_mm : float, optional
        Pixel pitch on the part. ``None`` gives depth in pixels, else in mm.
    method : {"auto", "dct", "sparse"}
        Solver, see the module docstring.
    nz_min : float
        Clamp of ``nz`` when converting normals to slopes
        (:func:`surface_gradients`).
    tol : float
        Relative residual at which the sparse solver stops.

    Returns
    -------
    (h, w) float32 ndarray
        Depth, larger = closer to the camera, zero mean over the mask (per
        connected piece with ``sparse``), NaN outside the mask.

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf normals inside the mask, an empty mask, an
        unknown method or a non-positive pixel size.

    Examples
    --------
    A plane rising by 0.5 per pixel to the right:

    >>> n = np.zeros((8, 9, 3)); n[...] = np.array([-0.5, 0, 1]) / np.sqrt(1.25)
    >>> z = depth_from_normals(n)
    >>> bool(np.allclose(np.diff(z, axis=1), 0.5, atol=1e-5))
    True
    """
    n = np.asarray(normals)
    if n.ndim != 3 or n.shape[2] != 3 or n.shape[0] < 1 or n.shape[1] < 1:
        raise ValueError(f"normals must be a non-empty (h, w, 3) array, got shape {n.shape}")
    if not np.issubdtype(n.dtype, np.floating):
        raise ValueError(f"normals must be floating point, got dtype {n.dtype}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if pixel_size_mm is not None and not (math.isfinite(pixel_size_mm) and pixel_size_mm > 0):
        raise ValueError(f"pixel_size_mm must be a positive number or None, got {pixel_size_mm!r}")
    if not 0 < nz_min < 1:
        raise ValueError(f"nz_min must be in (0, 1), got {nz_min!r}")
    if not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol!r}")
    h, w = n.shape[:2]
    if mask is None:
        with np.errstate(invalid="ignore", over="ignore"):
            m = np.einsum("ijc,ijc->ij", n, n) != 0  # NaN normals stay in: an error, not background
    else:
        m = np.asarray(mask)
        if m.shape != (h, w):
            raise ValueError(f"mask must have shape {(h, w)} like the normals, got {m.shape}")
        m = m.astype(bool, copy=False)
    if not m.any():
        raise ValueError("mask is empty: no pixel to integrate")
    scale = 1.0 if pixel_size_mm is None else float(pixel_size_mm)
    if m.all() and min(h, w) >= 2:  # the full frame: exact DCT solve in float32, no mask bookkeeping
        # 0.5: the right-hand side is 2 D^T g; zero mean: the DCT's constant mode is set to 0
        return _dct_poisson(_full_frame_rhs(n, nz_min, check_finite=True), overwrite=True, gain=0.5 * scale)
    _check_finite(n, m)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    mb = m[box]
    full = bool(mb.all())
    if method == "auto":
        method = "sparse"  # not the full frame (that returned above): only the mask's own pairs
    if method == "dct" or full:
        p, q = surface_gradients(n[box], nz_min=nz_min, dtype=np.float32)
        p[~mb] = 0.0
        q[~mb] = 0.0
        z = _dct_poisson(_divergence(p, -q))
        z -= z[mb].mean(dtype=np.float64)
    else:
        p, q = surface_gradients(n[box], nz_min=nz_min)
        z = _solve_masked(p, -q, mb, tol=tol)
    out = np.full((h, w), np.nan, np.float32)
    out[box][mb] = (z[mb] * scale).astype(np.float32)
    return out


def _full_frame_rhs(n: np.ndarray, nz_min: float, rows_per_strip: int = 32, *, check_finite: bool = False) -> np.ndarray:
    """``2 D^T g`` of the whole frame (float32), straight from the normals, in threaded row strips.

    With the trapezoidal pair gradients, the divergence at an inner pixel is
    a central difference: ``(a[j+1] - a[j-1]) / 2 + (c[i-1] - c[i+1]) / 2``
    with ``a = nx/nz`` (``= -p``) and ``c = ny/nz`` (``= -q``, the gradient
    along rows); at the frame's edge the missing pair drops out. This gives
    :func:`_divergence` of :func:`surface_gradients`, times 2, in a few
    passes per strip (numpy releases the GIL, so the strips run on
    :data:`FFT_WORKERS` threads; a strip of 32 rows stays in the core's
    cache between its passes). Needs ``h, w >= 2``. With ``check_finite``,
    each strip also checks its own normals while they are in cache, and a
    NaN / infinite normal raises :func:`_check_finite`'s ``ValueError``.
    """
    h, w = n.shape[:2]
    out = np.empty((h, w), np.float32)

    def strip(r0: int) -> bool:
        r1 = min(r0 + rows_per_strip, h)
        lo, hi = max(r0 - 1, 0), min(r1 + 1, h)
        blk = n[lo:hi]
        nz = np.maximum(blk[..., 2], nz_min, dtype=np.float32)
        c = np.divide(blk[..., 1], nz, dtype=np.float32)  # rows lo .. hi-1
        a = np.divide(blk[r0 - lo:r1 - lo, :, 0], nz[r0 - lo:r1 - lo], dtype=np.float32)
        o = out[r0:r1]
        np.subtract(a[:, 2:], a[:, :-2], out=o[:, 1:-1])
        np.add(a[:, 0], a[:, 1], out=o[:, 0])
        np.add(a[:, -2], a[:, -1], out=o[:, -1])
        np.negative(o[:, -1], out=o[:, -1])
        i0, i1 = max(r0, 1), min(r1, h - 1)  # rows with a neighbour on both sides
        if i1 > i0:
            o[i0 - r0:i1 - r0] += c[i0 - 1 - lo:i1 - 1 - lo]
            o[i0 - r0:i1 - r0] -= c[i0 + 1 - lo:i1 + 1 - lo]
        if r0 == 0:
            o[0] -= c[0] + c[1]
        if r1 == h:
            o[-1] += c[h - 2 - lo] + c[h - 1 - lo]
        return not check_finite or bool(np.isfinite(blk[r0 - lo:r1 - lo]).all())

    with ThreadPoolExecutor(max_workers=FFT_WORKERS) as pool:
        finite = all(pool.map(strip, range(0, h, rows_per_strip)))
    if not finite:
        _check_finite(n, np.ones((h, w), bool))  # raises, naming the first bad pixel
    return out


def _check_finite(n: np.ndarray, m: np.ndarray) -> None:
    """Refuse NaN / infinite normals inside the mask (one cheap pass when all are finite)."""
    if np.isfinite(n).all():
        return
    bad = m & ~np.isfinite(n).all(axis=2)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"normals contain NaN or infinite values at {int(bad.sum())} mask pixels (first at row {r}, column {c})")


def _pairs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal ``(h, w-1)`` and vertical ``(h-1, w)`` neighbour pairs inside ``mask``."""
    return mask[:, :-1] & mask[:, 1:], mask[:-1] & mask[1:]


def _divergence(gcol: np.ndarray, grow: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Right-hand side ``D^T g`` of the normal equations (a discrete divergence).

    ``gcol``/``grow`` are the pixel gradients along columns / rows; the pair
    value is their trapezoidal mean. Only pairs inside ``mask`` count (all
    pairs when ``mask`` is None).
    """
    half = gcol.dtype.type(0.5)
    gh = gcol[:, :-1] + gcol[:, 1:]
    gh *= half
    gv = grow[:-1] + grow[1:]
    gv *= half
    if mask is not None:
        eh, ev = _pairs(mask)
        gh = np.where(eh, gh, 0.0)
        gv = np.where(ev, gv, 0.0)
    b = np.zeros(gcol.shape, np.result_type(gcol.dtype, np.float32))
    b[:, 1:] += gh
    b[:, :-1] -= gh
    b[1:] += gv
    b[:-1] -= gv
    return b


def _laplacian_eigenvalues(shape: tuple[int, int]) -> np.ndarray:
    """Eigenvalues of the Neumann grid Laplacian in the DCT-II basis; the constant mode is inf."""
    h, w = shape
    lh = (2.0 - 2.0 * np.cos(np.pi * np.arange(h) / h)).astype(np.float32)
    lw = (2.0 - 2.0 * np.cos(np.pi * np.arange(w) / w)).astype(np.float32)
    lam = np.add(lh[:, None], lw[None, :])
    lam[0, 0] = np.inf
    return lam


def _dct_poisson(b: np.ndarray, lam: np.ndarray | None = None, *, overwrite: bool = False,
                 gain: float = 1.0) -> np.ndarray:
    """Zero-mean solution of ``L z = gain * b`` with ``L`` the full-rectangle Neumann Laplacian.

    Computed in float32 (twice as fast as float64; relative error ~1e-7,
    far below the discretisation error), on :data:`FFT_WORKERS` threads
    (pocketfft splits the 1-D transforms of each axis among them). The mean
    is removed by zeroing the constant DCT mode. With ``overwrite``, a
    float32 ``b`` may be destroyed (one 4-byte-per-pixel buffer less).
    ``lam``: the eigenvalues (:func:`_laplacian_eigenvalues`) of a caller
    that solves many times on one shape; without it, the spectrum is divided
    by ``lh[i] + lw[j]`` in threaded row strips, never materialising the
    eigenvalue array.

    The frame is not padded to a faster FFT length: the DCT-II diagonalises
    the Neumann Laplacian of exactly this ``h x w`` grid, and zero-padding
    would couple the border to the pad (a different, biased solution).
    pocketfft handles any length (mixed radix, Bluestein for large primes).
    """
    f = scipy.fft.dctn(b.astype(np.float32, copy=False), type=2, norm="ortho", overwrite_x=overwrite,
                       workers=FFT_WORKERS)
    if lam is not None:
        f /= lam
        if gain != 1.0:
            f *= np.float32(gain)
    else:
        _divide_spectrum(f, gain)
    return scipy.fft.idctn(f, type=2, norm="ortho", overwrite_x=True, workers=FFT_WORKERS)


def _divide_spectrum(f: np.ndarray, gain: float, rows_per_strip: int = 64) -> None:
    """``f *= gain / lam`` in place, ``lam[i, j] = lh[i] + lw[j]`` built per row strip; the constant mode -> 0."""
    h, w = f.shape
    inv = np.float32(1.0 / gain)
    lh = ((2.0 - 2.0 * np.cos(np.pi * np.arange(h) / h)) * inv).astype(np.float32)
    lw = ((2.0 - 2.0 * np.cos(np.pi * np.arange(w) / w)) * inv).astype(np.float32)

    def strip(r0: int) -> None:
        r1 = min(r0 + rows_per_strip, h)
        lam = np.add.outer(lh[r0:r1], lw)
        if r0 == 0:
            lam[0, 0] = np.inf  # the constant mode: the integration constant, zero mean
        np.divide(f[r0:r1], lam, out=f[r0:r1])

    with ThreadPoolExecutor(max_workers=FFT_WORKERS) as pool:
        list(pool.map(strip, range(0, h, rows_per_strip)))


def _masked_laplacian(mask: np.ndarray) -> scipy.sparse.csr_matrix:
    """Graph Laplacian of the 4-neighbour pairs inside ``mask``, unknowns in raster order.

    Built straight in CSR form (five sorted slots per row: up, left, self,
    right, down), which is several times faster than assembling COO triples.
    """
    h, w = mask.shape
    n = int(mask.sum())
    idx = np.full((h, w), -1, np.int32)
    idx[mask] = np.arange(n, dtype=np.int32)
    eh, ev = _pairs(mask)
    nb = np.full((4, h, w), -1, np.int32)  # up, left, right, down
    nb[0, 1:] = np.where(ev, idx[:-1], -1)
    nb[1, :, 1:] = np.where(eh, idx[:, :-1], -1)
    nb[2, :, :-1] = np.where(eh, idx[:, 1:], -1)
    nb[3, :-1] = np.where(ev, idx[1:], -1)
    cols = np.stack([nb[0][mask], nb[1][mask], idx[mask], nb[2][mask], nb[3][mask]], axis=1)
    valid = cols >= 0
    deg = valid.sum(axis=1) - 1
    vals = np.full(cols.shape, -1.0)
    vals[:, 2] = deg
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(valid.sum(axis=1), out=indptr[1:])
    return scipy.sparse.csr_matrix((vals[valid], cols[valid], indptr), shape=(n, n))


def _pcg(A, b, precond, x, *, tol: float, maxiter: int, budget: int | None = None) -> tuple[np.ndarray, int, bool]:
    """Preconditioned conjugate gradients on ``A x = b`` from ``x``.

    Stops when ``|r| <= tol |b|`` (converged), after ``maxiter`` steps, or --
    with ``budget`` -- as soon as the observed residual decay predicts more
    than ``budget`` steps in total. Returns ``(x, steps, converged)``.
    """
    bnorm = float(np.linalg.norm(b))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, True
    r = b - A @ x
    r0 = float(np.linalg.norm(r))
    z = precond(r)
    d = z.copy()
    rz = float(r @ z)
    for k in range(1, maxiter + 1):
        if float(np.linalg.norm(r)) <= tol * bnorm:
            return x, k - 1, True
        ad = A @ d
        alpha = rz / float(d @ ad)
        x += alpha * d
        r -= alpha * ad
        rnorm = float(np.linalg.norm(r))
        if rnorm <= tol * bnorm:
            return x, k, True
        if budget is not None and k >= 5 and rnorm < r0:
            predicted = k * math.log(tol * bnorm / r0) / math.log(rnorm / r0)
            if predicted > budget:
                return x, k, False
        z = precond(r)
        rz_new = float(r @ z)
        d *= rz_new / rz
        d += z
        rz = rz_new
    return x, maxiter, False


def _solve_masked(gcol: np.ndarray, grow: np.ndarray, mask: np.ndarray, *, tol: float, dct_budget: int = _DCT_PCG_BUDGET) -> np.ndarray:
    """Least-squares depth over ``mask`` only; each 4-connected piece zero-mean.

    Returns an array of ``mask.shape`` whose values outside ``mask`` are 0.
    """
    eh, ev = _pairs(mask)
    deg = np.zeros(mask.shape, np.int8)
    deg[:, 1:] += eh
    deg[:, :-1] += eh
    deg[1:] += ev
    deg[:-1] += ev
    linked = deg > 0  # isolated pixels have no equation; they stay 0 (their own piece's mean)
    z = np.zeros(mask.shape, np.float64)
    if linked.any():
        A = _masked_laplacian(linked)
        b = _divergence(gcol, grow, linked)[linked]
        lam = _laplacian_eigenvalues(mask.shape)
        grid = np.zeros(mask.shape, np.float32)

        def dct_precond(r: np.ndarray) -> np.ndarray:
            grid[linked] = r
            return _dct_poisson(grid, lam)[linked].astype(np.float64)

        x, steps, ok = _pcg(A, b, dct_precond, np.zeros_like(b), tol=tol, maxiter=dct_budget, budget=dct_budget)
        log.debug("masked depth: %d DCT-preconditioned CG steps (%s)", steps, "converged" if ok else "handing over")
        if not ok:
            import pyamg  # imported here: only slow-converging masks need it

            ml = pyamg.ruge_stuben_solver(A, max_coarse=500)
            x, steps, ok = _pcg(A, b, ml.aspreconditioner(cycle="V"), x, tol=tol, maxiter=_AMG_MAXITER)
            (log.debug if ok else log.warning)(
                "masked depth: %d multigrid-preconditioned CG steps (%s)", steps, "converged" if ok else f"not converged to tol {tol}"
            )
        z[linked] = x
    labels, count = scipy.ndimage.label(mask)
    lab = labels[mask]
    means = np.bincount(lab, weights=z[mask], minlength=count + 1) / np.maximum(np.bincount(lab, minlength=count + 1), 1)
    z[mask] -= means[lab]
    return z
