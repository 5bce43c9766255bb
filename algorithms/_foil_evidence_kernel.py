"""Compiled per-pixel kernel of the auto foil method's evidence (:func:`algorithms.foil_auto._evidence`).

For each pixel (one column of a ``(k, n)`` float32 block of grey values), in
one pass over its ``k`` values: the brightest value and its frame ``a``, the
robust body level (the mean without the ``drop`` brightest values), and, with
the rig's light tables, the Lambertian prediction of the brightest value from
the other frames (Woodham 1980): ``b = inv_a (V^T I - v_a I_a)``, ``P = v_a . b``
and the shading-free level ``|b|`` (``V``: the ``(k, 3)`` light vectors of the
pixel's cell, ``inv_a`` the inverse of ``V^T V - v_a v_a^T``).

The numpy path it replaces gathered each pixel's ``(k, 3)`` light vectors and
``(3, 3)`` inverse into ``(n, k, 3)`` / ``(n, 3, 3)`` arrays and reduced them
with ``einsum``; the kernel reads the per-cell tables in place. The body sum
is float32 in frame order (as numpy's reduction over the frame axis); ``V^T I``
and the 3 x 3 product are float64 (numpy's were float32: the predictions
agree to ~1e-6 relative).

``@numba.njit(cache=True, nogil=True)``: compiled on the first call of a fresh
install and cached next to this module (``NUMBA_CACHE_DIR`` elsewhere);
:func:`warm_up` runs it on a tiny input. The wrapper (:func:`evidence`)
validates and allocates; the kernel only loops.

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 1980.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["evidence", "warm_up"]


@numba.njit(cache=True, nogil=True)
def _evidence_kernel(f, cell, v, inv, drop, lambert, mx, arg, body, pred, level):  # pragma: no cover - compiled
    k, n = f.shape
    for i in range(n):
        a = 0
        m = f[0, i]
        tot = np.float32(0.0)
        for j in range(k):
            x = f[j, i]
            tot += x
            if x > m:
                m = x
                a = j
        tot -= m
        if drop == 2:
            m2 = np.float32(-np.inf)
            for j in range(k):
                if j != a and f[j, i] > m2:
                    m2 = f[j, i]
            tot -= m2
        mx[i] = m
        arg[i] = a
        body[i] = tot / np.float32(k - drop)
        if not lambert:
            pred[i] = body[i]
            level[i] = body[i]
            continue
        c = cell[i]
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for j in range(k):
            if j != a:
                x = f[j, i]
                s0 += v[c, j, 0] * x
                s1 += v[c, j, 1] * x
                s2 += v[c, j, 2] * x
        b0 = inv[c, a, 0, 0] * s0 + inv[c, a, 0, 1] * s1 + inv[c, a, 0, 2] * s2
        b1 = inv[c, a, 1, 0] * s0 + inv[c, a, 1, 1] * s1 + inv[c, a, 1, 2] * s2
        b2 = inv[c, a, 2, 0] * s0 + inv[c, a, 2, 1] * s1 + inv[c, a, 2, 2] * s2
        pred[i] = v[c, a, 0] * b0 + v[c, a, 1] * b1 + v[c, a, 2] * b2
        level[i] = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)


def evidence(f: np.ndarray, cell: np.ndarray | None, tables: dict | None, drop: int) -> tuple:
    """Brightest value, its frame, body level, Lambertian prediction and level of each column of ``f``.

    Parameters
    ----------
    f : (k, n) float32
        Grey values (any scale, linear in radiance), one column per pixel; read only.
    cell : (n,) int or None
        Each pixel's cell in ``tables`` (None: cell 0, distant lights).
    tables : dict or None
        :func:`algorithms.foil_auto._light_tables` (``"v"`` ``(cells, k, 3)``,
        ``"inv"`` ``(cells, k, 3, 3)``); None: no light model, the prediction
        and the level are the body level.
    drop : {1, 2}
        Brightest values left out of the body level.

    Returns
    -------
    mx, arg, body, pred, level : (n,) arrays
        float32; ``arg`` uint8 for k < 256, else int32.

    Raises
    ------
    ValueError
        ``f`` not ``(k >= 2, n)``, a bad ``drop``, tables for another ``k``,
        or a cell index outside the tables.
    """
    f = np.ascontiguousarray(f, np.float32)
    if f.ndim != 2 or f.shape[0] < 2:
        raise ValueError(f"f must be (k >= 2, n), got shape {f.shape}")
    k, n = f.shape
    if drop not in (1, 2) or drop >= k:
        raise ValueError(f"drop must be 1 or 2 and below k = {k}, got {drop}")
    if tables is None:
        v, inv, cell = np.zeros((1, k, 3), np.float32), np.zeros((1, k, 3, 3), np.float32), np.zeros(n, np.intp)
    else:
        v, inv = np.ascontiguousarray(tables["v"], np.float32), np.ascontiguousarray(tables["inv"], np.float32)
        if v.shape[1:] != (k, 3) or inv.shape[1:] != (k, 3, 3) or inv.shape[0] != v.shape[0]:
            raise ValueError(f"light tables {v.shape} / {inv.shape} do not fit {k} frames")
        cell = np.zeros(n, np.intp) if cell is None else np.ascontiguousarray(cell, np.intp)
        if cell.shape != (n,) or (n and (cell.min() < 0 or cell.max() >= v.shape[0])):
            raise ValueError(f"cell must be ({n},) indices below {v.shape[0]}")
    mx, body, pred, level = (np.empty(n, np.float32) for _ in range(4))
    arg = np.empty(n, np.uint8 if k < 256 else np.int32)
    _evidence_kernel(f, cell, v, inv, drop, tables is not None, mx, arg, body, pred, level)
    return mx, arg, body, pred, level


def warm_up() -> None:
    """Compile (a fresh install) or load (numba's cache) the kernel now, on a tiny input."""
    f = np.ones((4, 2), np.float32)
    evidence(f, None, {"v": np.ones((1, 4, 3), np.float32), "inv": np.zeros((1, 4, 3, 3), np.float32)}, 1)
