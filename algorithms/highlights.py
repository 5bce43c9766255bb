"""Specular highlight removal from one colour image (Sun et al. 2017).

Three steps, after the paper:

1. **Detection** (section 2.2): a pair of neighbouring pixels is specular
   when the intensity-logarithmic differential of the image against its
   specular-free image is non-zero (``|Delta| > log_threshold``), the pair is
   not a colour discontinuity (``|d sigma_r| > 0.1`` and ``|d sigma_g| > 0.1``)
   and not noise (equal maximum chromaticities); the pixel of the pair with the
   smaller maximum chromaticity is the highlight pixel. Saturated pixels are
   highlight pixels too (their colour is lost).
2. **Reflection-component separation** (section 2.3, Tan & Ikeuchi 2005):
   the larger maximum chromaticity of a specular pair is passed to the other
   pixel, which removes white light from it, iterated until no specular pair
   is left, with the log-differential threshold lowered step by step.
   Vectorised over all pixels at once (:mod:`algorithms._highlights_rcs`).
3. **Priority region filling** (section 3, Criminisi et al. 2004): pixels whose
   colour information is lost (saturated, plus ``fill_margin`` pixels around)
   are filled from exemplar patches in order of priority
   ``P = C(p) D(p)`` (:mod:`algorithms._highlights_fill`).

The figure of merit of the paper (Table 1) is the number of highlight pixels
before and after processing: :func:`count_highlights`.

Conventions: images are linear RGB ``(h, w, 3)`` in [0, 1] (uint8/uint16
inputs are scaled by their maximum), the illuminant colour is white unless
given. Grey images carry no chromaticity and raise
:class:`AchromaticImageError`: a single grey image cannot be separated by this
method (use several lights, e.g. a robust normal solver, instead).

References
----------
.. [1] X. Sun, Y. Liu, X. Yu, H. Wu, N. Zhang, "Three-dimensional measurement
   for specular reflection surface based on reflection component separation
   and priority region filling theory", Sensors 17(1), 215, 2017.
   :doi:`10.3390/s17010215`
.. [2] R. T. Tan, K. Ikeuchi, "Separating reflection components of textured
   surfaces using a single image", IEEE TPAMI 27(2), 178-193, 2005.
.. [3] A. Criminisi, P. Perez, K. Toyama, "Region filling and object removal
   by exemplar-based image inpainting", IEEE TIP 13(9), 1200-1212, 2004.
.. [4] S. A. Shafer, "Using color to separate reflection components",
   Color Res. Appl. 10(4), 210-218, 1985.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from algorithms import _highlights_fill, _highlights_rcs
from algorithms.errors import ReliefError
from algorithms.stack import ImageStack

__all__ = [
    "AchromaticImageError",
    "HighlightResult",
    "specular_free",
    "detect_highlights",
    "count_highlights",
    "separate_reflection",
    "fill_regions",
    "remove_highlights",
    "dehighlight_stack",
]

#: log-differential thresholds, lowered step by step (Tan & Ikeuchi lower epsilon from 0.5)
DEFAULT_LOG_THRESHOLDS = (0.5, 0.25, 0.1, 0.05, 0.02)


class AchromaticImageError(ReliefError, ValueError):
    """The image has no chromaticity (grey), so reflection components cannot be separated."""


@dataclass
class HighlightResult:
    """Output of :func:`remove_highlights`.

    Attributes
    ----------
    diffuse : (h, w, 3) float32
        Recovered diffuse image, linear, same scale as the input.
    specular : (h, w, 3) float32
        ``image - diffuse`` (the removed specular light, >= 0 where separated).
    highlights : (h, w) bool
        Highlight pixels detected in the input.
    filled : (h, w) bool
        Pixels restored by region filling (colour information lost).
    highlights_before, highlights_after : int
        The paper's figure of merit: highlight pixels in the input and in
        ``diffuse`` (same detector, same thresholds).
    stats : dict
        Sweeps, updates, patches, timings (s).
    """

    diffuse: np.ndarray
    specular: np.ndarray
    highlights: np.ndarray
    filled: np.ndarray
    highlights_before: int
    highlights_after: int
    stats: dict = field(default_factory=dict)

    @property
    def reduction(self) -> float:
        """``highlights_before / highlights_after`` (inf when none is left)."""
        return float("inf") if self.highlights_after == 0 else self.highlights_before / self.highlights_after


# ----------------------------------------------------------------------------- input handling


def _as_rgb(image) -> np.ndarray:
    """Validate and convert to float64 ``(h, w, 3)`` in [0, 1]."""
    a = np.asarray(image)
    if a.ndim == 2 or (a.ndim == 3 and a.shape[-1] == 1):
        raise AchromaticImageError(
            f"grey image of shape {a.shape} carries no chromaticity; highlight separation needs RGB "
            "(for grey stacks use a robust multi-light normal solver instead)"
        )
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"image must be (h, w, 3) RGB, got shape {a.shape}")
    if a.shape[0] < 3 or a.shape[1] < 3:
        raise ValueError(f"image must be at least 3 x 3 pixels, got {a.shape[:2]}")
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float64) / 65535.0
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"image must be float, uint8 or uint16, got {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains NaN or infinite values")
    if a.min() < 0:
        raise ValueError(f"image must be non-negative linear intensities, min is {a.min():.3g}")
    return a


def _illuminant_scale(illuminant) -> np.ndarray:
    """Per-channel factor that maps the illuminant to white: ``1 / (3 Gamma_c)``."""
    if illuminant is None:
        return np.ones(3)
    e = np.asarray(illuminant, dtype=np.float64)
    if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e <= 0):
        raise ValueError(f"illuminant must be 3 positive values (R, G, B), got {illuminant!r}")
    gamma = e / e.sum()
    return 1.0 / (3.0 * gamma)


def _cmax(a: np.ndarray) -> np.ndarray:
    """Largest channel of ``(h, w, 3)`` (channel-wise maxima: much faster than ``max(axis=2)``)."""
    return np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2])


def _csum(a: np.ndarray) -> np.ndarray:
    return a[..., 0] + a[..., 1] + a[..., 2]


def _masks(norm: np.ndarray, raw: np.ndarray, saturation: float, dark_level: float, achromatic: float):
    """``(saturated, lit, valid, chromatic)`` pixel masks of a normalised image.

    Raises
    ------
    ValueError
        ``saturation`` outside (0, 1], ``dark_level`` outside [0, saturation)
        or a negative ``achromatic`` (NaN included).
    """
    if not 0 < saturation <= 1:
        raise ValueError(f"saturation must be in (0, 1], got {saturation}")
    if not 0 <= dark_level < saturation:
        raise ValueError(f"dark_level must be in [0, saturation={saturation}), got {dark_level}")
    if not achromatic >= 0:
        raise ValueError(f"achromatic must be >= 0, got {achromatic}")
    raw_max = _cmax(raw)
    saturated = raw_max >= saturation
    lit = ~saturated & (raw_max >= dark_level)
    mx = _cmax(norm)
    s = _csum(norm)
    chromatic = 3.0 * mx - s > achromatic * s  # 3 sigma_max - 1 > achromatic
    return saturated, lit, lit & chromatic, chromatic


def _require_chroma(chromatic: np.ndarray, bright: np.ndarray, min_fraction: float) -> None:
    n = int(bright.sum())
    if n == 0 or chromatic[bright].mean() < min_fraction:
        frac = 0.0 if n == 0 else float(chromatic[bright].mean())
        raise AchromaticImageError(
            f"only {100 * frac:.2f} % of the lit pixels are chromatic (need {100 * min_fraction:.2f} %): "
            "a grey image carries no chromaticity, reflection components cannot be separated"
        )


# ----------------------------------------------------------------------------- public functions


def specular_free(image, *, illuminant=None, max_chroma: float = 0.6) -> np.ndarray:
    """Specular-free image of Tan & Ikeuchi: every pixel's maximum chromaticity set to ``max_chroma``.

    Its geometric profile equals that of the diffuse component (its colours do
    not), which is what the log-differential detection compares against.

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB.
    illuminant : 3-vector, optional
        Light colour (default white).
    max_chroma : float
        The arbitrary maximum chromaticity, in (1/3, 1].

    Returns
    -------
    (h, w, 3) float32
    """
    if not 1.0 / 3.0 < max_chroma <= 1.0:
        raise ValueError(f"max_chroma must be in (1/3, 1], got {max_chroma}")
    raw = _as_rgb(image)
    scale = _illuminant_scale(illuminant)
    norm = (raw * scale).reshape(-1, 3)
    out = _highlights_rcs.shift_max_chroma(norm, np.full(norm.shape[0], max_chroma))
    return (out / scale).reshape(raw.shape).astype(np.float32)


def _detect(norm, valid, log_threshold: float, chroma_threshold: float, noise_threshold: float, noise_sigma: float):
    """Highlight pixels among ``valid`` ones of a normalised image (vectorised over pixels)."""
    mx = _cmax(norm)
    s = np.where(valid, _csum(norm), 1.0)
    sig = np.where(valid, mx / s, 0.0)
    u = noise_sigma / s
    q = np.log(np.maximum(3.0 * sig - 1.0, 1e-6))
    sr, sg = norm[..., 0] / s, norm[..., 1] / s
    out = np.zeros(valid.shape, bool)
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        pair = (
            valid[a] & valid[b]
            & (np.abs(q[b] - q[a]) > log_threshold)
            & ~((np.abs(sr[b] - sr[a]) > chroma_threshold) & (np.abs(sg[b] - sg[a]) > chroma_threshold))
            & (np.abs(sig[b] - sig[a]) > noise_threshold + 3.0 * (u[a] + u[b]))
        )
        out[a] |= pair & (sig[a] < sig[b])
        out[b] |= pair & (sig[b] < sig[a])
    return out


def detect_highlights(
    image,
    *,
    illuminant=None,
    log_threshold: float = 0.1,
    chroma_threshold: float = 0.1,
    noise_threshold: float = 0.01,
    noise_sigma: float = 1.0 / (255.0 * 12**0.5),
    saturation: float = 0.98,
    dark_level: float = 10.0 / 255.0,
    achromatic: float = 0.02,
) -> np.ndarray:
    """``(h, w)`` bool: highlight pixels (Sun et al. 2017, section 2.2), saturated ones included.

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB in [0, 1].
    illuminant : 3-vector, optional
        Light colour (default white).
    log_threshold : float
        ``|Delta|`` above which a pair is specular (the paper: ``Delta != 0``).
    chroma_threshold : float
        Colour-discontinuity threshold on ``|d sigma_r|`` and ``|d sigma_g|`` (paper: 0.1).
    noise_threshold : float
        Pairs whose maximum chromaticities differ by less are noise (the
        paper's "equal maximum chromaticity" test) ...
    noise_sigma : float
        ... widened by three times the chromaticity noise of both pixels for
        a sensor noise of ``noise_sigma`` per channel (linear units; default
        one 8-bit step). Without it the noise of dark pixels floods regions.
    saturation : float
        A channel at or above this value is clipped: the pixel's colour is lost.
    dark_level : float
        Pixels whose brightest channel is below this are too dark to judge.
    achromatic : float
        Pixels with ``3 sigma_max - 1`` below this have no usable chromaticity.

    Raises
    ------
    AchromaticImageError
        Grey image.
    """
    raw = _as_rgb(image)
    norm = raw * _illuminant_scale(illuminant)
    saturated, _, valid, _ = _masks(norm, raw, saturation, dark_level, achromatic)
    return saturated | _detect(norm, valid, log_threshold, chroma_threshold, noise_threshold, noise_sigma)


def count_highlights(image, **params) -> int:
    """Number of highlight pixels (the paper's figure of merit); ``params`` as :func:`detect_highlights`."""
    return int(detect_highlights(image, **params).sum())


def separate_reflection(
    image,
    *,
    illuminant=None,
    log_thresholds: tuple[float, ...] = DEFAULT_LOG_THRESHOLDS,
    chroma_threshold: float = 0.1,
    noise_threshold: float = 0.01,
    noise_sigma: float = 1.0 / (255.0 * 12**0.5),
    saturation: float = 0.98,
    dark_level: float = 10.0 / 255.0,
    achromatic: float = 0.02,
    log_threshold: float = 0.1,
    zone_radius: int = 16,
    consistency: float | None = 0.05,
    source_precision: float = 0.005,
    scales: tuple[int, ...] = (1, 2, 4, 8, 16),
    max_iter: int = 2000,
    min_chromatic_fraction: float = 0.001,
) -> tuple[np.ndarray, dict]:
    """Iterative reflection-component separation (Tan & Ikeuchi 2005), without region filling.

    Only pixels within ``zone_radius`` of a detected highlight pixel
    (:func:`detect_highlights` with ``log_threshold``) are changed: the paper
    finds the specular pixels first, then separates them; this also keeps the
    maximum of the noise of a few pixels from flooding a whole print region.
    Saturated, dark and achromatic pixels are left unchanged (and are not
    used as chromaticity sources).

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB in [0, 1].
    log_thresholds : decreasing floats
        Schedule of the log-differential threshold.
    zone_radius : int
        Growth of the detected highlight pixels into the zone that may change, pixels.
    consistency : float or None
        Chromaticity agreement required between a pixel shifted to its
        source's maximum chromaticity and the source (guards ink edges inside
        highlights; None: the paper's tests only).
    source_precision : float
        Largest chromaticity noise (``noise_sigma / sum``) of a pixel that may
        serve as a source of maximum chromaticity (keeps dark, noisy pixels out).
    scales : tuple of int
        Pair distances (pixels) compared in each sweep; 1 is the paper's pair,
        the longer ones bridge the smooth rim of a well-sampled highlight.
    max_iter : int
        Sweep budget per threshold; ``stats["converged"]`` says if it sufficed.
    others
        As :func:`detect_highlights`; ``min_chromatic_fraction`` is the share
        of lit pixels that must be chromatic.

    Returns
    -------
    diffuse : (h, w, 3) float32
    stats : dict

    Raises
    ------
    AchromaticImageError
        Grey image (no chromatic pixel).
    """
    raw = _as_rgb(image)
    thresholds = tuple(float(t) for t in log_thresholds)
    if not thresholds or any(t < 0 for t in thresholds):
        raise ValueError(f"log_thresholds must be non-empty and >= 0, got {log_thresholds!r}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    scale = _illuminant_scale(illuminant)
    norm = raw * scale
    saturated, lit, valid, chromatic = _masks(norm, raw, saturation, dark_level, achromatic)
    _require_chroma(chromatic, lit, min_chromatic_fraction)
    if zone_radius < 0:
        raise ValueError(f"zone_radius must be >= 0, got {zone_radius}")
    scales = tuple(int(d) for d in scales)
    if not scales or min(scales) < 1:
        raise ValueError(f"scales must be positive pixel distances, got {scales!r}")
    seeds = saturated | _detect(norm, valid, log_threshold, chroma_threshold, noise_threshold, noise_sigma)
    k = 2 * zone_radius + 1
    zone = cv2.dilate(seeds.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    diffuse, stats = _highlights_rcs.separate(
        norm, valid, zone, log_thresholds=thresholds, chroma_threshold=chroma_threshold,
        noise_threshold=noise_threshold, noise_sigma=noise_sigma, consistency=consistency,
        source_precision=source_precision, scales=scales, max_iter=max_iter,
    )
    stats["zone_px"] = int(zone.sum())
    return (diffuse / scale).astype(np.float32), stats


def fill_regions(image, hole, *, patch: int = 9, search: int = 40) -> np.ndarray:
    """Fill ``hole`` of an RGB image by priority-based exemplar copying (Criminisi et al. 2004).

    Parameters
    ----------
    image : (h, w, 3) array
        Values inside ``hole`` are ignored.
    hole : (h, w) bool
        Target region Omega.
    patch : int
        Odd patch side (pixels), >= 3.
    search : int
        Search radius (pixels) for the best exemplar around the target patch.

    Returns
    -------
    (h, w, 3) float32
    """
    raw = _as_rgb(image)
    hole = np.asarray(hole)
    if hole.shape != raw.shape[:2]:
        raise ValueError(f"hole is {hole.shape}, image is {raw.shape[:2]}")
    if patch < 3 or patch % 2 == 0:
        raise ValueError(f"patch must be an odd size >= 3, got {patch}")
    if search < 1:
        raise ValueError(f"search must be >= 1 pixel, got {search}")
    hole = hole.astype(bool)
    if hole.all():
        raise ValueError("hole covers the whole image: nothing to copy from")
    out, _ = _highlights_fill.fill(raw.astype(np.float32), hole, patch=patch, search=search)
    return out


def remove_highlights(
    image,
    *,
    illuminant=None,
    log_thresholds: tuple[float, ...] = DEFAULT_LOG_THRESHOLDS,
    log_threshold: float = 0.1,
    chroma_threshold: float = 0.1,
    noise_threshold: float = 0.01,
    noise_sigma: float = 1.0 / (255.0 * 12**0.5),
    saturation: float = 0.98,
    dark_level: float = 10.0 / 255.0,
    achromatic: float = 0.02,
    zone_radius: int = 16,
    consistency: float | None = 0.05,
    source_precision: float = 0.005,
    scales: tuple[int, ...] = (1, 2, 4, 8, 16),
    fill_margin: int = 1,
    patch: int = 9,
    search: int = 40,
    max_iter: int = 2000,
    min_chromatic_fraction: float = 0.001,
) -> HighlightResult:
    """Detect, separate and fill specular highlights of one colour image (Sun et al. 2017).

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB in [0, 1] (uint8 / uint16 are scaled).
    illuminant : 3-vector, optional
        Light colour (default white).
    log_thresholds : decreasing floats
        Separation schedule (see :func:`separate_reflection`).
    log_threshold : float
        Detection threshold (:func:`detect_highlights`): the figure of merit
        and the seeds of the separation zone.
    fill_margin : int
        Pixels around saturated ones that are filled too (their colour is
        usually corrupted by blooming and demosaicing).
    patch, search : int
        Region filling (see :func:`fill_regions`).
    others
        As :func:`detect_highlights` / :func:`separate_reflection`.

    Returns
    -------
    HighlightResult

    Raises
    ------
    AchromaticImageError
        Grey image.
    ValueError
        Bad shapes or parameters.

    Examples
    --------
    >>> from algorithms.render.dichromatic import dichromatic_scene, psnr
    >>> scene = dichromatic_scene((120, 160), seed=1)
    >>> res = remove_highlights(scene.image)
    >>> res.highlights_before > 10 * res.highlights_after
    True
    """
    if fill_margin < 0:
        raise ValueError(f"fill_margin must be >= 0, got {fill_margin}")
    t0 = time.perf_counter()
    raw = _as_rgb(image)
    det = dict(illuminant=illuminant, log_threshold=log_threshold, chroma_threshold=chroma_threshold,
               noise_threshold=noise_threshold, noise_sigma=noise_sigma, saturation=saturation,
               dark_level=dark_level, achromatic=achromatic)
    highlights = detect_highlights(raw, **det)
    diffuse, stats = separate_reflection(
        raw, illuminant=illuminant, log_thresholds=log_thresholds, chroma_threshold=chroma_threshold,
        noise_threshold=noise_threshold, noise_sigma=noise_sigma, saturation=saturation, dark_level=dark_level,
        achromatic=achromatic, log_threshold=log_threshold, zone_radius=zone_radius, consistency=consistency,
        source_precision=source_precision, scales=scales,
        max_iter=max_iter, min_chromatic_fraction=min_chromatic_fraction,
    )
    t1 = time.perf_counter()
    hole = _cmax(raw) >= saturation
    if fill_margin and hole.any():
        k = 2 * fill_margin + 1
        hole = cv2.dilate(hole.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    if hole.any() and not hole.all():
        diffuse, fstats = _highlights_fill.fill(diffuse, hole, patch=patch, search=search)
    else:
        fstats = {"patches": 0, "regions": 0}
    t2 = time.perf_counter()
    after = int(detect_highlights(diffuse, **det).sum())
    stats.update(fstats)
    stats.update({"separation_s": t1 - t0, "fill_s": t2 - t1, "filled_px": int(hole.sum())})
    specular = (raw - diffuse).astype(np.float32)
    return HighlightResult(
        diffuse=diffuse.astype(np.float32),
        specular=specular,
        highlights=highlights,
        filled=hole,
        highlights_before=int(highlights.sum()),
        highlights_after=after,
        stats=stats,
    )


def dehighlight_stack(stack: ImageStack, **params) -> ImageStack:
    """A colour stack with the highlights of every frame removed (:func:`remove_highlights`).

    Parameters
    ----------
    stack : ImageStack
        Colour frames ``(k, h, w, 3)``.
    **params
        Passed to :func:`remove_highlights`.

    Returns
    -------
    ImageStack
        Same lights, mask, dark/ambient frames; ``meta["dehighlight"]`` holds
        the per-frame highlight counts before and after.

    Raises
    ------
    AchromaticImageError
        Grey stack (no chromaticity to separate).
    """
    if not isinstance(stack, ImageStack):
        raise TypeError(f"expected an ImageStack, got {type(stack).__name__}")
    if not stack.is_colour:
        raise AchromaticImageError(
            f"grey stack {stack.frames.shape} carries no chromaticity; dehighlighting needs colour frames"
        )
    frames = np.empty_like(stack.frames)
    counts = []
    for i in range(stack.k):  # one frame at a time, each vectorised over pixels
        res = remove_highlights(stack.frames[i], **params)
        frames[i] = res.diffuse
        counts.append({"before": res.highlights_before, "after": res.highlights_after})
    meta = dict(stack.meta)
    meta["dehighlight"] = counts
    return ImageStack(frames, stack.lights, stack.mask, stack.dark, stack.ambient, meta)
