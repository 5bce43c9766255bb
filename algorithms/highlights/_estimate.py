"""Estimates from the image itself: sensor noise level and illuminant colour.

* :func:`noise_sigma` -- Immerkaer's fast noise estimate (1996): the image
  convolved with the mask ``[[1,-2,1],[-2,4,-2],[1,-2,1]] / 6`` has the noise's
  standard deviation on smooth image parts (the mask annihilates planes); on
  texture it is larger. The median absolute response of each 16 x 16 block is
  taken, and the noise is the low (10th) percentile over blocks, i.e. over the
  smoothest blocks: prints with texture everywhere still have some flat cells.
* :func:`illuminant_chromaticity` -- inverse-intensity chromaticity space
  (Tan, Nishino & Ikeuchi 2004): for pixels of one surface colour and one
  diffuse weight with a varying specular weight, the chromaticity
  ``sigma_c = I_c / sum(I)`` is a straight line in ``1 / sum(I)`` whose
  intercept is the illuminant chromaticity ``Gamma_c``. On a curved object
  the diffuse weight changes too, so the lines form a fan; the intercept is
  taken locally, from neighbouring pixels (their line's intercept is
  ``dI_c / d(sum I)``), and the weighted median over the specular-looking
  pixels is the estimate. (A global Hough vote over intercepts, as in the
  paper, was biased towards the mean chromaticity of the voters on our
  renders: the fan has no common slope.)

References
----------
.. [1] J. Immerkaer, "Fast noise variance estimation", Computer Vision and
   Image Understanding 64(2), 300-302, 1996.
.. [2] R. T. Tan, K. Nishino, K. Ikeuchi, "Color constancy through
   inverse-intensity chromaticity space", JOSA A 21(3), 321-334, 2004.
"""

from __future__ import annotations

import cv2
import numpy as np

_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32) / 6.0


def noise_sigma(rgb: np.ndarray, *, block: int = 16, percentile: float = 10.0, floor: float = 0.0) -> float:
    """Standard deviation (linear units) of additive sensor noise in an ``(h, w, 3)`` image.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear image in [0, 1].
    block : int
        Block side, pixels.
    percentile : float
        Percentile of the block estimates taken (the smoothest blocks).
    floor : float
        Lower bound of the result (e.g. the quantisation step / sqrt(12)).

    Returns
    -------
    float
    """
    h, w = rgb.shape[:2]
    resp = np.abs(cv2.filter2D(rgb.astype(np.float32), -1, _IMMERKAER, borderType=cv2.BORDER_REFLECT))[1:-1, 1:-1]
    hb, wb = max((h - 2) // block, 1), max((w - 2) // block, 1)
    bh, bw = min(block, h - 2), min(block, w - 2)
    blocks = resp[: hb * bh, : wb * bw].reshape(hb, bh, wb, bw, 3).transpose(0, 2, 4, 1, 3)
    # per block and channel the median (np.sort: much faster than the partition of np.median on this layout)
    srt = np.sort(blocks.reshape(hb * wb, 3, -1), axis=2)
    n = srt.shape[2]
    mid = srt[..., (n - 1) // 2] if n % 2 else np.mean(srt[..., n // 2 - 1 : n // 2 + 1], axis=2)
    med = mid.mean(axis=1)  # per block, channels averaged
    # the mask's squared weights sum to 1: its response to white noise has the noise's deviation;
    # median |N(0, s)| = 0.6745 s
    sigma = float(np.percentile(med, percentile)) / 0.6745
    return max(sigma, floor)


def _sorted_quantiles(values: np.ndarray, weights: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """Weighted quantiles ``qs`` (in [0, 1]) of ascending ``values`` with their ``weights``."""
    cw = np.cumsum(weights)
    return values[np.minimum(np.searchsorted(cw, np.asarray(qs) * cw[-1]), values.size - 1)]


def _argsort32(values: np.ndarray) -> np.ndarray:
    """``np.argsort`` of float32-exact values (ties in index order), by one ``np.sort`` of packed keys.

    The float32 bit pattern made monotonic (negatives inverted, positives' sign bit set) in the
    high 32 bits and the index in the low 32: numpy's vectorised sort of ``uint64`` is about twice
    as fast as ``argsort``'s indirect sort here (50 k voters, 18 sorts per image).
    """
    v = np.ascontiguousarray(values, np.float32).view(np.uint32)
    mono = np.where(v >> np.uint32(31) != 0, ~v, v | np.uint32(0x80000000)).astype(np.uint64)
    keys = np.sort((mono << np.uint64(32)) | np.arange(v.size, dtype=np.uint64))
    return (keys & np.uint64(0xFFFFFFFF)).astype(np.intp)


def illuminant_chromaticity(rgb: np.ndarray, vote: np.ndarray, *, min_votes: int = 100,
                            spread_scale: float = 0.03) -> tuple[np.ndarray | None, float, int]:
    """Illuminant chromaticity ``Gamma`` (sums to 1): intercepts of local inverse-intensity chromaticity lines.

    For two nearby pixels of one surface with the same diffuse weight ``m_d``
    and different specular weights, the line through them in inverse-intensity
    chromaticity space (``sigma_c`` against ``1 / sum I``) meets the axis at
    ``Gamma_c = dI_c / d(sum I)`` (Tan, Nishino & Ikeuchi 2004, eq. 7, for a
    pair). Each voter gives this ratio along the gradient of ``sum I`` (Sobel
    derivatives of the image smoothed with a 1 px Gaussian), weighted by how
    much the minimum channel (where white light shows most) rises along it and
    by how little the range ``max - min`` changes meanwhile (white light
    leaves it; an edge between ink and paper, which would vote for the
    paper's colour, changes it), so that specular change outweighs diffuse
    shading and print edges; the channel's estimate is the weighted median.
    (One call of :class:`InverseIntensityVotes`, which re-normalises one image cheaply.)

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear image.
    vote : (h, w) bool
        Pixels that vote: specular-looking, unsaturated (the caller picks
        them, e.g. confident pixels of a first specular field).
    min_votes : int
        Fewer voters (with a usable gradient) than this: no estimate (``None``).
    spread_scale : float
        Weighted inter-quartile half-range of the per-pixel estimates at
        which the confidence is 0.5.

    Returns
    -------
    gamma : (3,) float or None
        Estimated chromaticity, or None when the evidence is too weak.
    confidence : float
        In (0, 1]: ``1 / (1 + (spread / spread_scale)^2)`` of the widest channel.
    votes : int
        Number of voting pixels.
    """
    return InverseIntensityVotes(rgb, vote).estimate(np.ones(3), min_votes=min_votes, spread_scale=spread_scale)


class InverseIntensityVotes:
    """The voters of one image, for :func:`illuminant_chromaticity` under several illuminant normalisations.

    The estimate is wanted for ``rgb / e`` at several ``e`` (the safeguarded fixed point and the
    split-half test of :mod:`algorithms.highlights._core`). Blur and derivatives are linear, so the
    smoothed image and its per-channel Sobel derivatives (at the voters) are computed once and
    divided by ``e``; only the minimum and the range of the channels are not linear, and are
    differentiated again for each ``e``. Results are those of the direct computation up to float32
    rounding. The last normalisation's per-voter estimates are kept, so a subset of the voters
    (``subset=``) at the same ``e`` costs only its weighted medians.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear image (not normalised).
    vote : (h, w) bool
        The voters (every later ``subset`` is a subset of them).
    """

    def __init__(self, rgb: np.ndarray, vote: np.ndarray):
        img = cv2.GaussianBlur(np.ascontiguousarray(rgb, np.float32), (0, 0), 1.0)
        self.where = np.flatnonzero(vote)
        self.ch = ch = [np.ascontiguousarray(img[..., c]) for c in range(3)]
        # per channel, at the voters: d/dx and d/dy of the smoothed image (Sobel, OpenCV's border)
        self.dx = [cv2.Sobel(x, cv2.CV_32F, 1, 0).ravel()[self.where] for x in ch]
        self.dy = [cv2.Sobel(x, cv2.CV_32F, 0, 1).ravel()[self.where] for x in ch]
        self._last = None

    def estimate(self, e, subset: np.ndarray | None = None, *, min_votes: int = 100,
                 spread_scale: float = 0.03) -> tuple[np.ndarray | None, float, int]:
        """``(gamma, confidence, votes)`` of ``rgb / e`` (see :func:`illuminant_chromaticity`).

        ``subset`` (``(h, w)`` bool, optional): only the voters within it vote.
        """
        e = np.asarray(e, np.float64)
        if self._last is None or not np.array_equal(self._last[0], e):
            w, g = self._terms(e)
            v = np.flatnonzero(w > 0)
            gv = [x[v].astype(np.float64) for x in g]
            # each channel's sort order over the voting pixels: a subset's is this order filtered
            self._last = (e.copy(), v, w[v].astype(np.float64), gv, [_argsort32(x) for x in gv])
        _, v, wv, gv, orders = self._last
        member = None if subset is None else subset.ravel()[self.where][v]
        n = int(v.size if member is None else np.count_nonzero(member))
        if n < min_votes:
            return None, 0.0, n
        gamma = np.empty(3)
        spread = 0.0
        for c in range(3):  # three channels, each vectorised over the voters
            o = orders[c] if member is None else orders[c][member[orders[c]]]
            q1, med, q3 = _sorted_quantiles(gv[c][o], wv[o], (0.25, 0.5, 0.75))
            gamma[c] = med
            spread = max(spread, 0.5 * (q3 - q1))
        if not np.all(gamma > 0):
            return None, 0.0, n
        return gamma / gamma.sum(), float(1.0 / (1.0 + (spread / spread_scale) ** 2)), n

    def _terms(self, e: np.ndarray) -> tuple[np.ndarray, list]:
        """Per voter: weight ``w`` (<= 0: no vote) and the three ratios ``dI_c / d(sum I)`` of ``rgb / e``."""
        inv = [np.float32(1.0 / x) for x in e]
        a, b, c = (x * k for x, k in zip(self.ch, inv))
        t = np.minimum(np.minimum(a, b), c)
        r = np.maximum(np.maximum(a, b), c) - t  # range of the specular-free colour: white light leaves it
        at = self.where
        tx, ty = cv2.Sobel(t, cv2.CV_32F, 1, 0).ravel()[at], cv2.Sobel(t, cv2.CV_32F, 0, 1).ravel()[at]
        rx, ry = cv2.Sobel(r, cv2.CV_32F, 1, 0).ravel()[at], cv2.Sobel(r, cv2.CV_32F, 0, 1).ravel()[at]
        dx = [d * k for d, k in zip(self.dx, inv)]
        dy = [d * k for d, k in zip(self.dy, inv)]
        sx, sy = dx[0] + dx[1] + dx[2], dy[0] + dy[1] + dy[2]
        den = sx * sx + sy * sy
        g2t, g2r = tx * tx + ty * ty, rx * rx + ry * ry
        purity = g2t / np.maximum(g2t + 4.0 * g2r, 1e-12)
        # rise of the minimum channel along the gradient of the total, where the chromatic range stays
        w = (tx * sx + ty * sy) * purity**2 * (den > 1e-10)
        inv_den = 1.0 / np.maximum(den, 1e-10)
        return w, [(dx[k] * sx + dy[k] * sy) * inv_den for k in range(3)]


#: white-light locus: blackbody colours 2000 K - 10000 K in linear sRGB (max channel 1), from the
#: gamma-encoded table of M. Charity ("What color is a blackbody?", CIE 1964 10-degree observer)
BLACKBODY_LINEAR_RGB = np.array(
    [
        [1.00, 0.25, 0.004],  # 2000 K
        [1.00, 0.46, 0.15],  # 3000 K
        [1.00, 0.64, 0.37],  # 4000 K
        [1.00, 0.78, 0.62],  # 5000 K
        [1.00, 0.95, 0.98],  # 6500 K
        [0.77, 0.81, 1.00],  # 8000 K
        [0.60, 0.71, 1.00],  # 10000 K
    ]
)


def locus_distance(gamma: np.ndarray) -> float:
    """Distance (in rg chromaticity) of an illuminant chromaticity from the blackbody locus polyline."""
    loc = BLACKBODY_LINEAR_RGB / BLACKBODY_LINEAR_RGB.sum(axis=1, keepdims=True)
    a, b = loc[:-1, :2], loc[1:, :2]
    g = np.asarray(gamma, dtype=np.float64)[:2] / float(np.sum(gamma))
    d = b - a
    u = np.clip(((g - a) * d).sum(axis=1) / (d * d).sum(axis=1), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + u[:, None] * d - g, axis=1)))
