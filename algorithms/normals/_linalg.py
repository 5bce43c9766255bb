"""Batched small linear algebra shared by the solvers (kernels: validated input)."""

from __future__ import annotations

import numpy as np


def solve_sym3_planar(a: np.ndarray, b: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``n`` symmetric 3x3 systems ``A x = b`` in closed form, component-major.

    Parameters
    ----------
    a : (6, n) array
        Upper triangle of each ``A`` as rows ``(a00, a01, a02, a11, a12, a22)``.
    b : (3, n) array
    eps : float
        Systems with ``|det| <= eps * trace(A)**3`` count as singular.

    Returns
    -------
    x : (3, n) array, zero where singular
    ok : (n,) bool
    """
    (c00, c01, c02, c11, c12, c22), inv, ok = _cofactors(a, eps)
    b0, b1, b2 = b
    x = np.empty(b.shape, np.result_type(a, b))
    np.multiply(c00 * b0 + c01 * b1 + c02 * b2, inv, out=x[0])
    np.multiply(c01 * b0 + c11 * b1 + c12 * b2, inv, out=x[1])
    np.multiply(c02 * b0 + c12 * b1 + c22 * b2, inv, out=x[2])
    return x, ok


def sym3_cofactors(a00, a01, a02, a11, a12, a22):
    """Cofactors ``(c00, c01, c02, c11, c12, c22)``, determinant and trace of symmetric 3x3 matrices given by their
    upper triangles: plain arithmetic, so numpy arrays (one matrix per element) and scalars alike; the compiled
    kernels (``_kernels.sym3_inverse``) use it on scalars."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return (c00, c01, c02, c11, c12, c22), a00 * c00 + a01 * c01 + a02 * c02, a00 + a11 + a22


def _cofactors(a, eps: float):
    """Cofactors ``(c00, c01, c02, c11, c12, c22)`` of symmetric ``(6, n)`` systems, ``1 / det`` (0 where
    singular: ``|det| <= eps * trace**3``) in ``a``'s dtype, and the ``ok`` mask."""
    cof, det, tr = sym3_cofactors(*a)
    ok = np.abs(det) > eps * np.maximum(tr, 1e-30) ** 3
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok).astype(np.result_type(*a), copy=False)
    return cof, inv, ok


def inv_sym3_planar(a, out: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Invert ``n`` symmetric 3x3 matrices in closed form, component-major.

    Parameters
    ----------
    a : sequence of 6 (n,) arrays, or (6, n) array
        Upper triangle of each ``A`` as rows ``(a00, a01, a02, a11, a12, a22)``.
    out : (6, n) array
        Receives the upper triangle of ``A^-1`` in the same order; zero where singular.
    eps : float
        Singularity test as in :func:`solve_sym3_planar`.

    Returns
    -------
    ok : (n,) bool
    """
    cof, inv, ok = _cofactors(a, eps)
    for row, c in enumerate(cof):
        np.multiply(c, inv, out=out[row])
    return ok


def apply_sym3_planar(inv: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out = A^-1 b`` for ``(6, n)`` upper triangles ``inv`` (:func:`inv_sym3_planar`) and ``(3, n)`` ``b``."""
    i00, i01, i02, i11, i12, i22 = inv
    b0, b1, b2 = b
    for row, (p, q, r) in enumerate(((i00, i01, i02), (i01, i11, i12), (i02, i12, i22))):
        np.multiply(p, b0, out=out[row])
        out[row] += q * b1
        out[row] += r * b2
    return out


_TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def outer6(l: np.ndarray) -> np.ndarray:
    """``(..., 6)`` upper triangles of ``l l^T`` for ``(..., 3)`` vectors."""
    return np.stack([l[..., i] * l[..., j] for i, j in _TRIU], axis=-1)


def interleave3(planar: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Write ``(3, n)`` planar float32 rows into ``out`` ``(n, 3)`` C-contiguous (``out[:, c] = planar[c]``).

    OpenCV's channel merge does this several times faster than numpy's
    strided copy ``out[:] = planar.T``.
    """
    import cv2

    n = planar.shape[1]
    cv2.merge([planar[0].reshape(n, 1), planar[1].reshape(n, 1), planar[2].reshape(n, 1)], out.reshape(n, 1, 3))
    return out


def planar_normal_equations(l: np.ndarray, w: np.ndarray | None, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ``A = sum_k w l l^T`` as ``(6, n)`` rows and ``b = sum_k w i l`` as ``(3, n)``.

    Parameters
    ----------
    l : (k, 3) shared light matrix, or (3, k, n) per-pixel light vectors (component-major)
    w : (k, n) weights, or None for all ones
    i : (k, n) intensities
    """
    wi = i if w is None else w * i
    if l.ndim == 2:
        o6 = outer6(l)  # (k, 6)
        a = np.broadcast_to(o6.sum(axis=0)[:, None], (6, i.shape[1])) if w is None else o6.T @ w
        return a, l.T @ wi
    wl = l if w is None else l * w
    a = np.empty((6, i.shape[1]), np.result_type(l, i))
    for row, (c, d) in enumerate(_TRIU):
        np.einsum("kn,kn->n", wl[c], l[d], out=a[row])
    return a, np.einsum("ckn,kn->cn", l, wi)
