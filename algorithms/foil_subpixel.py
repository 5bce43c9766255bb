"""Sub-pixel foil outline: the share of each outline pixel the foil covers (linear unmixing).

A pixel on the foil's outline sees part foil and part print: its radiance in
every frame is the area-weighted sum of the two (the sensor integrates over
the pixel), ``I = c F + (1 - c) P``. A binary mask must call it one or the
other, and a metal foil that glints over a third of a pixel looks more like
foil than print: the outline of a glint-driven mask sits up to a pixel
outwards wherever the shoulder glints, which biases a misalignment measured
from it. :func:`outline_coverage` estimates ``c`` per outline pixel by least
squares over all frames (and colour channels), with ``F`` and ``P`` the means
of the pixels two and three pixels inside and outside along the outline
normal, the spectral-unmixing estimate of a two-endmember mixture [1]_:

``c = sum_k w_k (I_k - P_k)(F_k - P_k) / sum_k w_k (F_k - P_k)^2``, clipped to [0, 1],

a weighted least-squares estimate over the values ``k`` (frames x channels)
with ``w_k = 1 / (var F_k + var P_k + noise^2)``, the variances of each
endmember over its three samples 2, 3 and 4 px from the outline. The
endmembers are only known a few pixels away, and on an emboss shoulder the
outline pixel's normal is not theirs: in the frames where a reference changes
along the normal (a glint on the shoulder, a shadow, the Lambertian shading of
bright print at a low light) the pixel's own foil and print values are not the
references', and such a value gets little weight; the frames where both
endmembers are constant across the outline decide (heteroscedastic least
squares: each value weighted by the inverse of its error variance). With
equal weights (before) the shading of bright print on the 4-light rigs' low
lights moved the outline of dark foils by 0.3-0.8 px in the light's direction
(scanner4 dark cells 0.06-0.10 mm misalignment error).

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

__all__ = ["REFERENCE_PX", "SPREAD_PX", "SUPPORT_PX", "SUPPORT_LOG_STEP", "outline_coverage", "outline_support"]

#: distances (px) along the outline normal of the pure foil / print references (their mean is the endmember)
REFERENCE_PX = (2.0, 3.0)
#: distances (px) of the samples whose variance weights each value (2 degrees of freedom per endmember)
SPREAD_PX = (2.0, 3.0, 4.0)
#: distance (px) either side of the outline at which :func:`outline_support` compares the body levels: the
#: nearest pixels wholly on each side (the outline pixel itself is mixed)
SUPPORT_PX = 1.0
#: smallest log ratio of the body levels either side for the outline to be located there (log 1.3: a 30 %
#: step; noise and the shading of a shoulder stay below, a foil next to other print well above)
SUPPORT_LOG_STEP = float(np.log(1.3))


def _outline_normals(mask: np.ndarray, rows: np.ndarray, cols: np.ndarray, r: int = 2) -> np.ndarray:
    """``(n, 2)`` unit outward normals (row, col) at outline pixels: from the mask's centroid offset in a (2r+1)^2 window."""
    # the mask padded by its edge values (what clipping the indices to the frame gave), one flat offset per
    # window position
    pad = np.pad(mask, r, mode="edge").ravel()
    pw = mask.shape[1] + 2 * r
    base = (rows + r) * pw + (cols + r)
    acc = np.zeros((rows.size, 2), np.float32)
    for dr in range(-r, r + 1):
        for dc in range(-r, r + 1):
            inside = pad[base + (dr * pw + dc)]
            acc[:, 0] -= inside * dr
            acc[:, 1] -= inside * dc
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.maximum(norm, 1e-6)


def _outline_band(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The outline pixels of ``mask`` (inside or outside, 8-neighbours of the other side): rows, cols, unit
    outward normals (row, col) and the outline location each one stands for (half a pixel towards its side)."""
    rs, cs = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    # the band lies within 1 px of the mask: its box grown by 2 px (the frame's border kept where it is reached)
    r0, r1, c0, c1 = max(0, rs[0] - 2), min(h, rs[-1] + 3), max(0, cs[0] - 2), min(w, cs[-1] + 3)
    u8 = mask[r0:r1, c0:c1].astype(np.uint8)
    ker = np.ones((3, 3), np.uint8)
    band = cv2.dilate(u8, ker) != cv2.erode(u8, ker, borderType=cv2.BORDER_REPLICATE)
    rows, cols = np.nonzero(band)
    rows, cols = rows + r0, cols + c0
    n = _outline_normals(mask, rows, cols)
    # the pixel's own side: inner outline pixels sit half a pixel inside the outline, outer ones outside
    sd = np.where(mask[rows, cols], -0.5, 0.5).astype(np.float32)
    orig = np.stack([rows, cols], 1).astype(np.float32) - sd[:, None] * n
    return rows, cols, n, orig


def _flat_index(orig: np.ndarray, n: np.ndarray, t: float, shape: tuple[int, int]) -> np.ndarray:
    """Flat indices of the pixels ``t`` px from ``orig`` along ``n`` (clipped to the frame)."""
    h, w = shape
    p = np.rint(orig + t * n).astype(np.intp)
    return np.clip(p[:, 0], 0, h - 1) * w + np.clip(p[:, 1], 0, w - 1)


def outline_coverage(frames: np.ndarray, mask: np.ndarray, noise: float | None = None,
                     support: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """``(h, w)`` float32 foil coverage: 1 inside, 0 outside, the unmixed share on the outline.

    Parameters
    ----------
    frames : (k, h, w) or (k, h, w, 3) array
        The stack's frames (any scale; linear in radiance).
    mask : (h, w) bool
        The foil mask; its outline pixels (inside or outside, 8-neighbours of
        the other side) are re-estimated.
    noise : float, optional
        Per-value noise level below which ``|F - P|`` means no contrast, and the
        floor of each value's variance in the weights (default: 1 % of the frames'
        99th percentile at the references, from at most 200 000 of them).
    support : bool
        Also return :func:`outline_support`'s map (from the same gathers' noise level).

    Returns
    -------
    (h, w) float32 in [0, 1]; ``cov > 0.5`` is the sub-pixel outline's inside.
    With ``support``: ``(coverage, support)``.
    """
    mask = np.asarray(mask, bool)
    if frames.shape[1:3] != mask.shape:
        raise ValueError(f"frames are {frames.shape[1:3]}, mask is {mask.shape}")
    cov = mask.astype(np.float32)
    if not mask.any() or mask.all():
        return (cov, np.ones(mask.shape, np.float32)) if support else cov
    rows, cols, n, orig = _outline_band(mask)
    h, w = mask.shape

    # one gather of the stack for the pixels and every reference (fancy indexing of the flattened frames)
    dist = sorted(set(REFERENCE_PX) | set(SPREAD_PX))
    at = [rows * w + cols] + [_flat_index(orig, n, sign * t, (h, w)) for sign in (-1.0, 1.0) for t in dist]
    flat = np.asarray(frames).reshape(frames.shape[0], h * w, *frames.shape[3:])
    g = np.take(flat, np.concatenate(at), axis=1).astype(np.float32)
    g = np.moveaxis(g, -1, 1).reshape(-1, g.shape[-2]) if g.ndim == 3 else g
    parts = np.split(g, len(at), axis=1)
    val = parts[0]
    fs, ps = dict(zip(dist, parts[1:1 + len(dist)])), dict(zip(dist, parts[1 + len(dist):]))
    fo = sum(fs[t] for t in REFERENCE_PX) / len(REFERENCE_PX)
    pr = sum(ps[t] for t in REFERENCE_PX) / len(REFERENCE_PX)
    dfp = fo - pr
    den = np.einsum("kn,kn->n", dfp, dfp)
    if noise is None:
        ends = np.abs(np.concatenate([fo, pr], axis=1)).ravel()
        noise = 0.01 * float(np.percentile(ends[:: ends.size // 200_000 + 1], 99))  # <= 200 000 samples
    ok = den > dfp.shape[0] * noise * noise
    var = np.full(dfp.shape, np.float32(noise * noise), np.float32)
    for ref in (fs, ps):  # the variance of each endmember over its SPREAD_PX samples (float32, in place)
        m = sum(ref[t] for t in SPREAD_PX) / np.float32(len(SPREAD_PX))
        for t in SPREAD_PX:
            var += (ref[t] - m) ** 2 / np.float32(len(SPREAD_PX))
    wdfp = dfp / var
    c = np.einsum("kn,kn->n", val - pr, wdfp) / np.maximum(np.einsum("kn,kn->n", dfp, wdfp), 1e-20)
    cov[rows[ok], cols[ok]] = np.clip(c[ok], 0.0, 1.0)
    if not support:
        return cov
    return cov, _support(flat, rows, cols, n, orig, (h, w), noise)


def _support(flat: np.ndarray, rows: np.ndarray, cols: np.ndarray, n: np.ndarray, orig: np.ndarray,
             shape: tuple[int, int], noise: float) -> np.ndarray:
    """:func:`outline_support` of the outline pixels given by :func:`_outline_band` (``flat``: the frames as
    ``(k, h w[, 3])``), ``noise`` the floor of the levels."""
    sup = np.ones(shape, np.float32)
    level = []
    for sign in (-1.0, 1.0):  # the robust body level (median over the frames of the grey value) 1 px either side
        v = np.take(flat, _flat_index(orig, n, sign * SUPPORT_PX, shape), axis=1).astype(np.float32)
        level.append(np.median(v.mean(axis=-1) if v.ndim == 3 else v, axis=0))
    step = np.abs(np.log((level[0] + noise) / (level[1] + noise)))
    sup[rows, cols] = (step >= SUPPORT_LOG_STEP).astype(np.float32)
    return sup


def outline_support(frames: np.ndarray, mask: np.ndarray, noise: float | None = None) -> np.ndarray:
    """``(h, w)`` float32: 0 at the outline pixels of ``mask`` where nothing in the frames locates the outline, else 1.

    An outline locates the foil's edge where the two sides differ in their body
    (diffuse) level: the robust level of a pixel is the median of its grey value
    over the frames (a glint is one or two frames of many: it does not move the
    median), compared :data:`SUPPORT_PX` px inside and outside the outline. Where
    the two levels differ by less than a factor ``exp(SUPPORT_LOG_STEP)`` (1.3)
    the outline runs through one uniform region (dark foil on the flat ground next
    to ink of its level, the dark shoulder of a brushed foil): its position there
    was set by where the foil's glints end or by the region classifier, not by an
    edge, and :func:`algorithms.foil.foil_misalignment` does not fit it (it still
    counts in the matched share). ``noise``: the level floor (default as
    :func:`outline_coverage`'s).
    """
    return outline_coverage(frames, mask, noise, support=True)[1]


