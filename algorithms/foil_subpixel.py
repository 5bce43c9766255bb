"""Sub-pixel foil outline: the share of each outline pixel the foil covers (linear unmixing).

A pixel on the foil's outline sees part foil and part print: its radiance in
every frame is the area-weighted sum of the two (the sensor integrates over
the pixel), ``I = c F + (1 - c) P``. A binary mask must call it one or the
other, and a metal foil that glints over a third of a pixel looks more like
foil than print: the outline of a glint-driven mask sits up to a pixel
outwards wherever the shoulder glints, which biases a misalignment measured
from it. :func:`outline_coverage` estimates ``c`` per outline pixel by least
squares over all frames (and colour channels), with ``F`` and ``P`` the pixels
two and three pixels inside and outside along the outline normal, the
spectral-unmixing estimate of a two-endmember mixture [1]_:

``c = <I - P, F - P> / |F - P|^2``, clipped to [0, 1].

The 0.5 level set of the result is the sub-pixel outline that
:func:`algorithms.foil.foil_misalignment` matches (a mask's own outline is
quantised to whole pixels). Where foil and print look alike in every frame
(``|F - P|`` at the noise level) the mask's value is kept. Cost: a few
gathers of the stack at the outline pixels only (linear in the outline
length, not the frame).

References
----------
.. [1] N. Keshava, J. F. Mustard, "Spectral unmixing", IEEE Signal Processing
   Magazine 19(1), 2002 (linear mixing model, least-squares abundances).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["REFERENCE_PX", "outline_coverage"]

#: distances (px) along the outline normal of the pure foil / print references
REFERENCE_PX = (2.0, 3.0)


def _outline_normals(mask: np.ndarray, rows: np.ndarray, cols: np.ndarray, r: int = 2) -> np.ndarray:
    """``(n, 2)`` unit outward normals (row, col) at outline pixels: from the mask's centroid offset in a (2r+1)^2 window."""
    h, w = mask.shape
    acc = np.zeros((rows.size, 2), np.float32)
    for dr in range(-r, r + 1):
        for dc in range(-r, r + 1):
            inside = mask[np.clip(rows + dr, 0, h - 1), np.clip(cols + dc, 0, w - 1)]
            acc[:, 0] -= inside * dr
            acc[:, 1] -= inside * dc
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.maximum(norm, 1e-6)


def _gather(frames: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``(k * channels, n)`` float32 values of the frames at pixels ``rows``, ``cols``."""
    f = frames[:, rows, cols].astype(np.float32)
    return np.moveaxis(f, -1, 1).reshape(-1, rows.size) if f.ndim == 3 else f


def outline_coverage(frames: np.ndarray, mask: np.ndarray, noise: float | None = None) -> np.ndarray:
    """``(h, w)`` float32 foil coverage: 1 inside, 0 outside, the unmixed share on the outline.

    Parameters
    ----------
    frames : (k, h, w) or (k, h, w, 3) array
        The stack's frames (any scale; linear in radiance).
    mask : (h, w) bool
        The foil mask; its outline pixels (inside or outside, 8-neighbours of
        the other side) are re-estimated.
    noise : float, optional
        Per-value noise level below which ``|F - P|`` means no contrast (default:
        1 % of the frames' 99th percentile at the references).

    Returns
    -------
    (h, w) float32 in [0, 1]; ``cov > 0.5`` is the sub-pixel outline's inside.
    """
    mask = np.asarray(mask, bool)
    if frames.shape[1:3] != mask.shape:
        raise ValueError(f"frames are {frames.shape[1:3]}, mask is {mask.shape}")
    cov = mask.astype(np.float32)
    if not mask.any() or mask.all():
        return cov
    u8 = mask.astype(np.uint8)
    ker = np.ones((3, 3), np.uint8)
    band = cv2.dilate(u8, ker) != cv2.erode(u8, ker, borderType=cv2.BORDER_REPLICATE)
    rows, cols = np.nonzero(band)
    n = _outline_normals(mask, rows, cols)
    # the pixel's own side: inner outline pixels sit half a pixel inside the outline, outer ones outside
    sd = np.where(mask[rows, cols], -0.5, 0.5).astype(np.float32)
    orig = np.stack([rows, cols], 1).astype(np.float32) - sd[:, None] * n
    h, w = mask.shape

    def ref(sign: float) -> np.ndarray:
        acc = 0.0
        for t in REFERENCE_PX:
            p = np.rint(orig + sign * t * n).astype(np.intp)
            acc = acc + _gather(frames, np.clip(p[:, 0], 0, h - 1), np.clip(p[:, 1], 0, w - 1))
        return acc / len(REFERENCE_PX)

    fo, pr = ref(-1.0), ref(+1.0)
    val = _gather(frames, rows, cols)
    dfp = fo - pr
    den = np.einsum("kn,kn->n", dfp, dfp)
    if noise is None:
        noise = 0.01 * float(np.percentile(np.abs(np.concatenate([fo, pr], axis=1)), 99))
    ok = den > dfp.shape[0] * noise * noise
    c = np.einsum("kn,kn->n", val - pr, dfp) / np.maximum(den, 1e-20)
    cov[rows[ok], cols[ok]] = np.clip(c[ok], 0.0, 1.0)
    return cov
