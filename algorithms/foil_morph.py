"""Small mask operations shared by the foil methods (``algorithms.foil``, ``algorithms.foil_auto``).

Masks are ``(h, w)`` bool, row 0 at the top; distances in pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["fill_holes", "disk", "dilate", "erode", "with_seeds"]


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every region not reachable from the image border filled."""
    h, w = mask.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = mask
    flood = pad.copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 1)
    return (pad[1:-1, 1:-1] > 0) | (flood[1:-1, 1:-1] == 0)


def disk(r: int) -> np.ndarray:
    """Elliptic structuring element of radius ``r`` px (``(2r + 1)`` square)."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def dilate(mask: np.ndarray, r: float) -> np.ndarray:
    """Pixels within ``r`` px (Euclidean) of ``mask``; linear time in the pixels whatever ``r``.

    Small radii use a disk kernel; from 4 px on a distance transform (the
    cost of a kernel grows with its area: a 60 px disk took 0.27 s at 1500^2).
    """
    m = np.asarray(mask, bool)
    if r <= 0 or not m.any():
        return m.copy()
    if r < 4:
        return cv2.dilate(m.astype(np.uint8), disk(int(round(r)))) > 0
    return cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) <= r


def erode(mask: np.ndarray, r: float) -> np.ndarray:
    """Pixels farther than ``r`` px from the outside of ``mask`` (the image border counts as inside)."""
    m = np.asarray(mask, bool)
    if r <= 0:
        return m.copy()
    if r < 4:
        return cv2.erode(m.astype(np.uint8), disk(int(round(r)))) > 0
    return cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) > r


def with_seeds(mask: np.ndarray, seeds: np.ndarray, min_seeds: int = 1) -> np.ndarray:
    """Connected components (8-connected) of ``mask`` holding at least ``min_seeds`` seed pixels."""
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    keep = np.bincount(lab[seeds & mask], minlength=n) >= min_seeds
    keep[0] = False
    return keep[lab]
