"""Batched small linear algebra shared by the solvers (kernels: validated input)."""

from __future__ import annotations

import numpy as np


def solve_sym3(a: np.ndarray, b: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``n`` symmetric 3x3 systems ``A x = b`` in closed form.

    Parameters
    ----------
    a : (n, 6) array
        Upper triangle of each ``A`` as ``(a00, a01, a02, a11, a12, a22)``.
    b : (n, 3) array
    eps : float
        Systems with ``|det| <= eps * trace(A)**3`` count as singular.

    Returns
    -------
    x : (n, 3) array, zero where singular
    ok : (n,) bool
    """
    a00, a01, a02, a11, a12, a22 = (a[:, i] for i in range(6))
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    tr = a00 + a11 + a22
    ok = np.abs(det) > eps * np.maximum(tr, 1e-30) ** 3
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0).astype(a.dtype, copy=False)
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    x = np.empty_like(b)
    x[:, 0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv
    x[:, 1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv
    x[:, 2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    return x, ok


_TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def outer6(l: np.ndarray) -> np.ndarray:
    """``(..., 6)`` upper triangles of ``l l^T`` for ``(..., 3)`` vectors."""
    return np.stack([l[..., i] * l[..., j] for i, j in _TRIU], axis=-1)


def weighted_normal_equations(l: np.ndarray, w: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``A = sum_k w l l^T`` (as 6 terms) and ``b = sum_k w i l``.

    Parameters
    ----------
    l : (k, 3) shared light matrix, or (n, k, 3) per-pixel light vectors
    w : (k, n) weights
    i : (k, n) intensities
    """
    wi = w * i
    if l.ndim == 2:
        return w.T @ outer6(l), wi.T @ l
    a = np.einsum("kn,nkc->nc", w, outer6(l), optimize=True)
    b = np.einsum("kn,nkc->nc", wi, l, optimize=True)
    return a, b


def interleave3(planar: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Write ``(3, n)`` planar float32 rows into ``out`` ``(n, 3)`` C-contiguous (``out[:, c] = planar[c]``).

    OpenCV's channel merge does this several times faster than numpy's
    strided copy ``out[:] = planar.T``.
    """
    import cv2

    n = planar.shape[1]
    cv2.merge([planar[0].reshape(n, 1), planar[1].reshape(n, 1), planar[2].reshape(n, 1)], out.reshape(n, 1, 3))
    return out


def predict(l: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``(k, n)`` Lambertian prediction ``l . g`` (no clamping) for ``(n, 3)`` scaled normals ``g``."""
    if l.ndim == 2:
        return l @ g.T
    return np.einsum("nkc,nc->kn", l, g, optimize=True)
