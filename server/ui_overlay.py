"""The SVG layer over the last part's views: the pixel-size scale bar and the foil misalignment arrow.

The layer is an ``<svg>`` whose ``viewBox`` is the frame in pixels
(``0 0 width height``, x right, y **down** as in the image), stretched over
the ``<img>``, so it stays registered with the image at any display size and
zoom. Report conventions are x right, y **up**: the arrow flips dy.

Arrow: foil minus emboss (``server.verdict``'s ``foil_dx_mm`` /
``foil_dy_mm``), drawn from where the foil should sit (the foil mask's
centroid minus the shift) to where it is (the centroid). A shift of a few
pixels would be invisible, so the arrow is magnified by an integer factor to
about a sixth of the frame width, and the label in the top-left corner says
so: the value ("0.075 mm") over "limit 0.2 mm: within, arrow x12".
"""

from __future__ import annotations

import math
from functools import lru_cache
from html import escape
from pathlib import Path

import numpy as np

__all__ = ["geometry", "overlay_svg", "scale_bar_mm"]


def _e(v) -> str:
    return escape("" if v is None else str(v))


@lru_cache(maxsize=32)
def _mask_centroid(path: str, mtime_ns: int) -> tuple[float, float, int, int] | None:
    from algorithms.stack import read_image

    mask = read_image(path) > 0.5
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return None
    return float(cols.mean()), float(rows.mean()), mask.shape[1], mask.shape[0]


def geometry(out_dir: Path, report: dict | None) -> dict | None:
    """``width``, ``height`` (px), ``pixel_size_mm`` (or ``None``) and ``centroid`` (x, y px, image axes,
    or ``None`` without a foil) of a finished inspection, from its ``report.json`` and ``foil-mask.png``."""
    inputs = (report or {}).get("inputs") or {}
    if not inputs.get("width") or not inputs.get("height"):
        return None
    geo = {"width": int(inputs["width"]), "height": int(inputs["height"]),
           "pixel_size_mm": inputs.get("pixel_size_mm"), "centroid": None}
    mask = out_dir / "foil-mask.png"
    try:
        c = _mask_centroid(str(mask), mask.stat().st_mtime_ns)
    except (OSError, ValueError):  # no foil requested, or the folder went meanwhile
        c = None
    if c is not None and (c[2], c[3]) == (geo["width"], geo["height"]):
        geo["centroid"] = (c[0], c[1])
    return geo


def scale_bar_mm(width_px: int, pixel_size_mm: float) -> float:
    """A round length (1, 2 or 5 x 10^n mm) close to a fifth of the frame width."""
    target = 0.2 * width_px * pixel_size_mm
    base = 10 ** math.floor(math.log10(target))
    return max((m * base for m in (1, 2, 5) if m * base <= target), default=base)


def _scale_bar(geo: dict) -> str:
    ps = geo["pixel_size_mm"]
    if not ps:
        return ""
    w, h = geo["width"], geo["height"]
    mm = scale_bar_mm(w, ps)
    length = mm / ps
    x0, y0, th = 0.04 * w, 0.94 * h, max(1.0, 0.012 * h)
    font = max(5.0, 0.042 * h)  # the size of the arrow's second line: one font strike fewer
    return (f'<g class="scalebar"><rect x="{x0:.1f}" y="{y0 - th:.1f}" width="{length:.1f}" height="{th:.1f}"/>'
            f'<text x="{x0:.1f}" y="{y0 - 2 * th:.1f}" font-size="{font:.1f}">{mm:g} mm</text></g>')


def _arrow(geo: dict, metrics: dict, limit: float | None) -> str:
    dx, dy, mag = metrics.get("foil_dx_mm"), metrics.get("foil_dy_mm"), metrics.get("foil_misalignment_mm")
    ps, c = geo["pixel_size_mm"], geo["centroid"]
    if None in (dx, dy, mag) or not ps or c is None:
        return ""
    w, h = geo["width"], geo["height"]
    vx, vy = dx / ps, -dy / ps  # px, image axes (y down)
    length = math.hypot(vx, vy)
    k = max(1, min(50, round(w / 6 / length))) if length > 0 else 1
    x1, y1 = c
    x0, y0 = x1 - k * vx, y1 - k * vy
    state = "no limit" if limit is None else f"limit {limit:g} mm: {'OVER' if mag > limit else 'within'}"
    small = state + (f", arrow x{k}" if k > 1 else "")
    f1, f2 = max(6.0, 0.075 * h), max(5.0, 0.042 * h)
    head = max(2.0, 0.03 * w)
    cls = "arrow over" if limit is not None and mag > limit else "arrow"
    return (f'<g class="{cls}"><defs><marker id="head" markerWidth="4" markerHeight="4" refX="2" refY="2"'
            f' orient="auto" markerUnits="strokeWidth"><path d="M0,0 L4,2 L0,4 z"/></marker></defs>'
            f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}" stroke-width="{head / 3:.2f}"'
            f' marker-end="url(#head)"/><circle cx="{x0:.1f}" cy="{y0:.1f}" r="{head / 3:.2f}"/>'
            f'<text x="{0.03 * w:.1f}" y="{0.03 * h + f1:.1f}" font-size="{f1:.1f}">{mag:.3f} mm</text>'
            f'<text x="{0.03 * w:.1f}" y="{0.05 * h + f1 + f2:.1f}" font-size="{f2:.1f}">{_e(small)}</text></g>')


def overlay_svg(geo: dict, metrics: dict, limit: float | None, *, arrow: bool) -> str:
    """The layer for one view: the scale bar, and with ``arrow`` the misalignment arrow and its label."""
    body = _scale_bar(geo) + (_arrow(geo, metrics, limit) if arrow else "")
    if not body:
        return ""
    return (f'<svg class="overlay" viewBox="0 0 {geo["width"]} {geo["height"]}" preserveAspectRatio="none"'
            f' aria-hidden="true">{body}</svg>')
