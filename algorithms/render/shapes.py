"""Signed distance fields (mm) of the foil / emboss shapes, vectorised over pixels.

Every function takes part-plane coordinates ``x, y`` (mm, x right, y up;
arrays of any equal shape) and returns the signed distance to the shape's
outline in mm: negative inside, positive outside. Shifting a shape by
``(dx, dy)`` is evaluating its field at ``(x - dx, y - dy)``, which is exact
at any sub-pixel offset.

References
----------
.. [1] I. Quilez, "2D distance functions",
   https://iquilezles.org/articles/distfunctions2d/ (box, segment, polygon).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SHAPES", "shape_sdf"]

#: the shapes :func:`shape_sdf` knows
SHAPES = ("rect", "circle", "ring", "star", "text")

# Stroke font for the "text" shape: segments in a unit cell (x 0..0.8, y 0..1).
_GLYPHS = {
    "R": [((0, 0), (0, 1)), ((0, 1), (0.55, 1)), ((0.55, 1), (0.8, 0.88)), ((0.8, 0.88), (0.8, 0.62)),
          ((0.8, 0.62), (0.55, 0.5)), ((0.55, 0.5), (0, 0.5)), ((0.35, 0.5), (0.8, 0))],
    "E": [((0, 0), (0, 1)), ((0, 1), (0.8, 1)), ((0, 0.5), (0.6, 0.5)), ((0, 0), (0.8, 0))],
    "L": [((0, 1), (0, 0)), ((0, 0), (0.8, 0))],
    "I": [((0.4, 0), (0.4, 1)), ((0.15, 1), (0.65, 1)), ((0.15, 0), (0.65, 0))],
    "F": [((0, 0), (0, 1)), ((0, 1), (0.8, 1)), ((0, 0.5), (0.6, 0.5))],
}
TEXT = "RELIEF"
_ADVANCE = 1.15  # glyph advance in cell heights
_STROKE = 0.13  # stroke half-width in cell heights


def _box(x, y, half_w, half_h, corner):
    qx = np.abs(x) - (half_w - corner)
    qy = np.abs(y) - (half_h - corner)
    outside = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0))
    return outside + np.minimum(np.maximum(qx, qy), 0) - corner


def _segments(x, y, segs):
    """Distance (unsigned) to the nearest of ``(n, 2, 2)`` segments."""
    d2 = np.full(x.shape, np.inf, dtype=x.dtype)
    for (ax, ay), (bx, by) in segs:
        ex, ey = bx - ax, by - ay
        px, py = x - ax, y - ay
        t = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0, 1)
        dx, dy = px - t * ex, py - t * ey
        np.minimum(d2, dx * dx + dy * dy, out=d2)
    return np.sqrt(d2)


def _polygon(x, y, verts):
    """Signed distance to a closed polygon ``(n, 2)`` (even-odd inside test)."""
    d2 = np.full(x.shape, np.inf, dtype=x.dtype)
    inside = np.zeros(x.shape, bool)
    n = len(verts)
    for i in range(n):
        (ax, ay), (bx, by) = verts[i], verts[i - 1]
        ex, ey = bx - ax, by - ay
        px, py = x - ax, y - ay
        t = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0, 1)
        dx, dy = px - t * ex, py - t * ey
        np.minimum(d2, dx * dx + dy * dy, out=d2)
        crosses = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = ax + (y - ay) * ex / np.where(ey == 0, 1, ey)
        inside ^= crosses & (x < xint)
    d = np.sqrt(d2)
    return np.where(inside, -d, d)


def _star_vertices(r_out, r_in, points=5):
    a = np.pi / 2 + np.arange(2 * points) * np.pi / points
    r = np.where(np.arange(2 * points) % 2 == 0, r_out, r_in)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


def _text_segments(size):
    """Segments (mm, centred on the origin) of :data:`TEXT` about ``size`` mm wide."""
    cell = size / (_ADVANCE * (len(TEXT) - 1) + 0.8)
    x0 = -0.5 * size
    segs = []
    for i, ch in enumerate(TEXT):
        for (ax, ay), (bx, by) in _GLYPHS[ch]:
            ox = x0 + i * _ADVANCE * cell
            segs.append(((ox + ax * cell, (ay - 0.5) * cell), (ox + bx * cell, (by - 0.5) * cell)))
    return segs, cell


def shape_sdf(name: str, x: np.ndarray, y: np.ndarray, size_mm: float) -> np.ndarray:
    """Signed distance (mm) to shape ``name`` of extent ``size_mm`` centred on the origin.

    Parameters
    ----------
    name : {"rect", "circle", "ring", "star", "text"}
        ``rect``: rounded rectangle ``size x 0.6 size``; ``circle``: disc of
        diameter ``size``; ``ring``: annulus of outer diameter ``size`` and
        width ``0.18 size``; ``star``: five-pointed star of outer diameter
        ``size``; ``text``: the word "RELIEF" in a stroke font, ``size`` wide.
    x, y : arrays, mm
    size_mm : float
    """
    if name == "rect":
        return _box(x, y, 0.5 * size_mm, 0.3 * size_mm, 0.06 * size_mm)
    if name == "circle":
        return np.hypot(x, y) - 0.5 * size_mm
    if name == "ring":
        return np.abs(np.hypot(x, y) - 0.41 * size_mm) - 0.09 * size_mm
    if name == "star":
        return _polygon(x, y, _star_vertices(0.5 * size_mm, 0.21 * size_mm))
    if name == "text":
        segs, cell = _text_segments(size_mm)
        return _segments(x, y, segs) - _STROKE * cell
    raise ValueError(f"unknown foil shape {name!r}; expected one of {', '.join(SHAPES)} or None")
