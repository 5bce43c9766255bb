"""Dents in an embossing: pits in the integrated height map, by a morphological black top-hat.

A dent is a local depression of a surface that should be smooth and convex
there (the embossing's plateau under the foil). Its depth is measured as the
*black top-hat* of the height map ``z`` (Serra, *Image Analysis and
Mathematical Morphology*, 1982, ch. 12; Soille, *Morphological Image
Analysis*, 2nd ed. 2003, sec. 4.5):

    pit(z) = closing_B(z) - z,    closing_B(z) = erode_B(dilate_B(z)),

with ``B`` a flat square of side :data:`WINDOW_MM`. The closing fills every
depression narrower than ``B`` and leaves the rest of the surface as it is:
flat, tilted or curving-down parts, the plateau's edges and the shoulder
down to the sheet give ``pit = 0`` (a flat structuring element does not
change a profile that is monotone across it), and a slow bow of the
integrated depth over a field of half-width ``L`` adds only about
``bow * (WINDOW_MM / 2 L)^2``. A Gaussian dent of depth ``d`` and sigma
``s`` reads ``d (1 - exp(-(w/2)^2 / (2 s^2)))`` with ``w`` the segment's length:
more than 0.94 d for the radii (2 s) up to 2.5 mm of the simulated line.

The pit is read only inside ``region`` (the foil the detector found, which
sits on the plateau) shrunk by :data:`EDGE_MM`, where photometric normals at
the foil's edge are least reliable; the sheet's creases, deliberate grooves
outside the embossing, are not dents. Units: the height map is in mm
(``algorithms.integrate.depth_from_normals`` with a pixel size), z towards
the camera, so a dent is lower (smaller z); rows run down the image, the
reported position is in mm from the frame centre, x right, y up.

The grey-scale dilation and erosion by a segment run in O(1) per pixel
whatever its length (van Herk, *Pattern Recognition Letters* 13, 1992; Gil
and Werman, *IEEE PAMI* 15, 1993), vectorised over whole rows; a diagonal
is a column of the frame sheared by one pixel per row.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["WINDOW_MM", "EDGE_MM", "DentResult", "black_top_hat", "emboss_dent", "running_max"]

#: Length of the structuring segments, mm: the widest dent the measure sees in full.
WINDOW_MM = 6.0

#: How far inside the region's edge the pit is read, mm.
EDGE_MM = 1.0

#: Finest pixel the measure works at, mm: finer maps are block-averaged to it first (a dent of the
#: smallest radius looked for, 1 mm, still spans 20 pixels; a 12 MP frame costs a ninth).
MEASURE_PX_MM = 0.1


@dataclass(frozen=True)
class DentResult:
    """The deepest pit inside the region.

    Attributes
    ----------
    depth_mm : float
        Its depth below the closing (>= 0), mm.
    x_mm, y_mm : float
        Its position, mm from the frame centre (x right, y up).
    area_mm2 : float
        Area where the pit is deeper than half ``depth_mm``, mm^2 (0 when flat).
    window_mm, edge_mm : float
        The structuring segments' length and the edge margin used, mm.
    region_px : int
        Pixels of the frame the pit was read over (0: nothing to measure, ``depth_mm`` 0).
    """

    depth_mm: float
    x_mm: float
    y_mm: float
    area_mm2: float
    window_mm: float
    edge_mm: float
    region_px: int

    def to_dict(self) -> dict:
        """The fields rounded for a report (mm to the micrometre)."""
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def running_max(a: np.ndarray, size: int, axis: int) -> np.ndarray:
    """Centred running maximum of ``size`` (odd) samples along ``axis``, edges padded with ``-inf``.

    The van Herk / Gil-Werman scheme: the padded line is cut into blocks of
    ``size``; a forward cumulative maximum inside each block and a backward
    one give every window's maximum as the larger of two values.
    """
    if size < 1 or size % 2 == 0:
        raise ValueError(f"running_max needs an odd window of at least 1 sample, got {size}")
    a = np.moveaxis(np.asarray(a), axis, -1)
    if size == 1:
        return np.moveaxis(a.copy(), -1, axis)
    n, half = a.shape[-1], size // 2
    blocks = -(-(n + 2 * half) // size)
    pad = np.full(a.shape[:-1] + (blocks * size,), -np.inf, a.dtype if a.dtype.kind == "f" else np.float64)
    pad[..., half:half + n] = a
    b = pad.reshape(a.shape[:-1] + (blocks, size))
    fwd = np.maximum.accumulate(b, axis=-1).reshape(pad.shape)
    bwd = np.maximum.accumulate(b[..., ::-1], axis=-1)[..., ::-1].reshape(pad.shape)
    out = np.maximum(bwd[..., :n], fwd[..., size - 1:size - 1 + n])  # window [i, i + size - 1] of the padded line
    return np.moveaxis(out, -1, axis)


def _dilate(z: np.ndarray, k: int) -> np.ndarray:
    return running_max(running_max(z, k, 0), k, 1)


def _close_columns(z: np.ndarray, k: int, empty: np.ndarray | None = None) -> np.ndarray:
    """Closing by a vertical segment of ``k`` pixels; ``empty`` cells (a sheared frame's padding) take no part."""
    d = running_max(np.where(empty, -np.inf, z) if empty is not None else z, k, 0)
    if empty is not None:
        d[empty] = np.inf
    return -running_max(-d, k, 0)


def _close_diagonal(z: np.ndarray, k: int, sign: int) -> np.ndarray:
    """Closing by a ``k``-pixel diagonal segment (``sign`` +1: down-right, -1: down-left): each row is shifted
    by its index so the diagonals become columns of a wider array, closed there, and shifted back."""
    h, w = z.shape
    rows = np.arange(h)[:, None]
    cols = np.arange(w)[None, :] + (rows if sign > 0 else (h - 1 - rows))
    sheared = np.zeros((h, w + h - 1), z.dtype)
    empty = np.ones(sheared.shape, bool)
    sheared[rows, cols], empty[rows, cols] = z, False
    return _close_columns(sheared, k, empty)[rows, cols]


def _odd(n: float) -> int:
    """The odd integer nearest ``n`` (the larger one at an even ``n``), at least 1."""
    return max(1, 2 * int(np.floor(n / 2)) + 1)


def black_top_hat(z: np.ndarray, k: int) -> np.ndarray:
    """``closing(z) - z`` (>= 0) with the supremum of the closings by segments of ``k`` pixels' length in four
    directions (0, 45, 90, 135 degrees; a diagonal one has ``k / sqrt 2`` pixels; Soille 2003, sec. 4.5): a
    pit is filled when a segment spans it in some direction, so a dent opening onto the embossing's
    shoulder (a notch in its edge) is filled along the edge; a monotone slope is filled in none. The
    frame's outside takes no part."""
    z = np.asarray(z, np.float32)
    kd = _odd(k / np.sqrt(2.0))
    closed = np.maximum.reduce([_close_columns(z, k), _close_columns(z.T, k).T,
                                _close_diagonal(z, kd, 1), _close_diagonal(z, kd, -1)])
    return np.maximum(closed - z, np.float32(0.0))


def _shrink(mask: np.ndarray, k: int) -> np.ndarray:
    """``mask`` eroded by a ``k`` x ``k`` square (pixels whose whole square lies inside it)."""
    if k <= 1:
        return mask.copy()
    outside = np.where(mask, 0.0, 1.0)
    return _dilate(outside, k) <= 0.0


def emboss_dent(depth_mm: np.ndarray, region: np.ndarray, pixel_size_mm: float, *, window_mm: float = WINDOW_MM,
                edge_mm: float = EDGE_MM) -> DentResult:
    """The deepest dent of ``depth_mm`` inside ``region`` (module docstring).

    Parameters
    ----------
    depth_mm : (h, w) float array
        Height map, mm, z towards the camera (invalid pixels: anything finite;
        keep them out of ``region``).
    region : (h, w) bool array
        Where a dent counts (the foil found on the embossing, valid pixels only).
    pixel_size_mm : float
        Pixel size on the part, mm, > 0.
    window_mm, edge_mm : float
        Structuring segments' length (> 0) and edge margin (>= 0), mm.

    Returns
    -------
    DentResult
        ``region_px == 0`` (and depth 0) when nothing of the region is left
        after the margin: the caller must not read that as "no dent".

    Raises
    ------
    ValueError
        Shapes that differ, a non-positive pixel size or window, a negative margin.
    """
    depth_mm, region = np.asarray(depth_mm), np.asarray(region, bool)
    if depth_mm.ndim != 2 or depth_mm.shape != region.shape:
        raise ValueError(f"depth is {depth_mm.shape} and region {region.shape}: both must be the same (h, w)")
    if not (np.isfinite(pixel_size_mm) and pixel_size_mm > 0):
        raise ValueError(f"pixel_size_mm must be > 0, got {pixel_size_mm}")
    if not (window_mm > 0 and edge_mm >= 0):
        raise ValueError(f"window_mm must be > 0 and edge_mm >= 0, got {window_mm} and {edge_mm}")
    (H, W), ps0 = region.shape, float(pixel_size_mm)
    f = max(1, int(MEASURE_PX_MM / pixel_size_mm))
    if not region.any():
        return DentResult(0.0, 0.0, 0.0, 0.0, float(window_mm), float(edge_mm), 0)
    # the region's box with the segments' reach around it, on the f x f block grid of the frame
    reach = f * (_odd(window_mm / (ps0 * f)) + 1)
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    R0, C0 = max(rows[0] - reach, 0) // f * f, max(cols[0] - reach, 0) // f * f
    R1, C1 = min(rows[-1] + 1 + reach, H // f * f), min(cols[-1] + 1 + reach, W // f * f)
    R1, C1 = R0 + (R1 - R0) // f * f, C0 + (C1 - C0) // f * f
    depth_mm, region = depth_mm[R0:R1, C0:C1], region[R0:R1, C0:C1]
    if f > 1:  # block means of f x f pixels (the region: blocks wholly inside it)
        h, w = region.shape
        depth_mm = depth_mm.reshape(h // f, f, w // f, f).mean(axis=(1, 3))
        region = region.reshape(h // f, f, w // f, f).all(axis=(1, 3))
        pixel_size_mm = pixel_size_mm * f
    k = _odd(window_mm / pixel_size_mm)
    inner = _shrink(region, _odd(2 * edge_mm / pixel_size_mm))
    h, w = region.shape
    read_px = int(inner.sum()) * f * f
    none = DentResult(0.0, 0.0, 0.0, 0.0, float(window_mm), float(edge_mm), read_px)
    if not inner.any():
        return none
    rows, cols = np.flatnonzero(inner.any(axis=1)), np.flatnonzero(inner.any(axis=0))
    r0, r1 = max(rows[0] - k, 0), min(rows[-1] + k + 1, h)  # a segment reaches k / 2 out, its closing k
    c0, c1 = max(cols[0] - k, 0), min(cols[-1] + k + 1, w)
    z = depth_mm[r0:r1, c0:c1]
    pit = np.where(inner[r0:r1, c0:c1], black_top_hat(np.where(np.isfinite(z), z, 0.0), k), 0.0)
    r, c = divmod(int(np.argmax(pit)), c1 - c0)
    top = float(pit[r, c])
    if top <= 0:
        return none
    area = float(np.count_nonzero(pit > 0.5 * top)) * pixel_size_mm ** 2
    x_mm = (C0 + (c + c0) * f + (f - 1) / 2 - (W - 1) / 2) * ps0  # the block's centre in the full frame
    y_mm = ((H - 1) / 2 - R0 - (r + r0) * f - (f - 1) / 2) * ps0
    return DentResult(top, float(x_mm), float(y_mm), area, float(window_mm), float(edge_mm), read_px)
