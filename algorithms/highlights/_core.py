"""Validation, detection and the public functions of :mod:`algorithms.highlights` (see its docstring)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from algorithms.errors import ReliefError
from algorithms.highlights import _estimate, _field, _fill, _params, _rcs
from algorithms.highlights._params import HighlightParams
from algorithms.stack import ImageStack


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


def _planes(a: np.ndarray) -> list[np.ndarray]:
    """The three channels of ``(h, w, 3)`` as contiguous float32 planes (every later pass is then contiguous)."""
    return [np.ascontiguousarray(a[..., c], dtype=np.float32) for c in range(3)]


def _masks(norm: np.ndarray, raw: np.ndarray, p: HighlightParams):
    """``(saturated, lit, valid, chromatic)`` pixel masks of a normalised image."""
    return _plane_masks(_planes(raw), None, p, norm=_planes(norm))[:4]


def _plane_masks(raw: list[np.ndarray], scale, p: HighlightParams, *, norm: list[np.ndarray] | None = None):
    """``(saturated, lit, valid, chromatic, norm, mx, s)`` of float32 channel planes ``raw`` (see :func:`_planes`).

    ``norm`` (the planes of ``raw * scale``), ``mx`` and ``s`` (their largest channel and sum) are
    what the detection needs too; ``norm`` is computed from ``scale`` unless given.
    """
    raw_max = np.maximum(np.maximum(raw[0], raw[1]), raw[2])
    saturated = raw_max >= p.saturation
    lit = ~saturated & (raw_max >= p.dark_level)
    if norm is None:
        norm = [x * np.float32(k) for x, k in zip(raw, scale)]
    mx = np.maximum(np.maximum(norm[0], norm[1]), norm[2])
    s = norm[0] + norm[1] + norm[2]
    chromatic = 3.0 * mx - s > p.achromatic * s  # 3 sigma_max - 1 > achromatic
    return saturated, lit, lit & chromatic, chromatic, norm, mx, s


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
    out = _rcs.shift_max_chroma(norm, np.full(norm.shape[0], max_chroma))
    return (out / scale).reshape(raw.shape).astype(np.float32)


def _detect(norm, valid, p: HighlightParams, mx=None, s=None):
    """Highlight pixels among ``valid`` ones of a normalised image (vectorised over pixels).

    ``norm``: the image's float32 channel planes (:func:`_planes`, or an ``(h, w, 3)`` array);
    ``mx`` and ``s``, their largest channel and sum, when known (:func:`_plane_masks`).
    """
    if not isinstance(norm, list):
        norm = _planes(norm)
    mx = np.maximum(np.maximum(norm[0], norm[1]), norm[2]) if mx is None else mx
    # invalid pixels never pair (both of a pair must be valid), so any finite value does for them
    inv = np.float32(1.0) / np.maximum(norm[0] + norm[1] + norm[2] if s is None else s, np.float32(1e-30))
    sig = mx * inv
    u = np.float32(p.paper_noise_sigma) * inv
    q = np.log(np.maximum(3.0 * sig - 1.0, np.float32(1e-6)))
    sr, sg = norm[0] * inv, norm[1] * inv
    ct = p.chroma_threshold
    out = np.zeros(valid.shape, bool)
    for axis in (0, 1):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        pair = (
            valid[a] & valid[b]
            & (np.abs(q[b] - q[a]) > p.log_threshold)
            & ~((np.abs(sr[b] - sr[a]) > ct) & (np.abs(sg[b] - sg[a]) > ct))
            & (np.abs(sig[b] - sig[a]) > p.noise_threshold + 3.0 * (u[a] + u[b]))
        )
        out[a] |= pair & (sig[a] < sig[b])
        out[b] |= pair & (sig[b] < sig[a])
    return out


def _prepare(image, illuminant, p: HighlightParams):
    """``(raw, scale, norm, (saturated, lit, valid, chromatic))`` of a validated image."""
    raw = _as_rgb(image)
    scale = _illuminant_scale(illuminant)
    norm = raw * scale
    return raw, scale, norm, _masks(norm, raw, p)


def detect_highlights(image, params: HighlightParams | None = None, *, illuminant=None, **overrides) -> np.ndarray:
    """``(h, w)`` bool: highlight pixels (Sun et al. 2017, section 2.2), saturated ones included.

    A pair of 4-neighbours is specular when ``|Delta| > log_threshold``, it is
    not a colour discontinuity (``chroma_threshold``) and not noise
    (``noise_threshold``, ``noise_sigma``); the pixel of the pair with the
    smaller maximum chromaticity is the highlight pixel.

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB in [0, 1] (uint8 / uint16 are scaled).
    params : HighlightParams, optional
        Thresholds (defaults: ``HighlightParams()``).
    illuminant : 3-vector, optional
        Light colour (default white).
    **overrides
        Fields of :class:`HighlightParams` that replace those of ``params``.

    Raises
    ------
    AchromaticImageError
        Grey image.
    ValueError, TypeError
        Bad image or parameter (the message names it).
    """
    p = HighlightParams.resolve(params, **overrides)
    return _highlight_mask(_planes(_as_rgb(image)), _illuminant_scale(illuminant), p)


def _highlight_mask(raw: list[np.ndarray], scale, p: HighlightParams) -> np.ndarray:
    """:func:`detect_highlights` of validated float32 channel planes (:func:`_planes`)."""
    saturated, _, valid, _, norm, mx, s = _plane_masks(raw, scale, p)
    return saturated | _detect(norm, valid, p, mx, s)


def count_highlights(image, params: HighlightParams | None = None, *, illuminant=None, **overrides) -> int:
    """Number of highlight pixels (the paper's figure of merit); arguments as :func:`detect_highlights`."""
    return int(detect_highlights(image, params, illuminant=illuminant, **overrides).sum())


def separate_reflection(image, params: HighlightParams | None = None, *, illuminant=None,
                        **overrides) -> tuple[np.ndarray, dict]:
    """Iterative reflection-component separation (Tan & Ikeuchi 2005), without region filling.

    Only pixels within ``zone_radius`` of a detected highlight pixel
    (:func:`detect_highlights`) are changed: the paper finds the specular
    pixels first, then separates them; this also keeps the maximum of the
    noise of a few pixels from flooding a whole print region. Saturated, dark
    and achromatic pixels are left unchanged (and are not used as
    chromaticity sources).

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB in [0, 1].
    params : HighlightParams, optional
        ``log_thresholds``, ``zone_radius``, ``consistency``,
        ``source_precision``, ``scales``, ``max_iter`` and the detection
        thresholds are used.
    illuminant : 3-vector, optional
        Light colour (default white).
    **overrides
        Fields of :class:`HighlightParams`.

    Returns
    -------
    diffuse : (h, w, 3) float32
    stats : dict
        ``sweeps``, ``updates``, ``converged``, ``zone_px``.

    Raises
    ------
    AchromaticImageError
        Grey image (no chromatic pixel).
    """
    p = HighlightParams.resolve(params, **overrides)
    _, scale, norm, (saturated, lit, valid, chromatic) = _prepare(image, illuminant, p)
    _require_chroma(chromatic, lit, p.min_chromatic_fraction)
    seeds = saturated | _detect(norm, valid, p)
    k = 2 * p.zone_radius + 1
    zone = cv2.dilate(seeds.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    diffuse, stats = _rcs.separate(norm, valid, zone, p)
    stats["zone_px"] = int(zone.sum())
    return (diffuse / scale).astype(np.float32), stats


def fill_regions(image, hole, params: HighlightParams | None = None, **overrides) -> np.ndarray:
    """Fill ``hole`` of an RGB image by priority-based exemplar copying (Criminisi et al. 2004).

    Parameters
    ----------
    image : (h, w, 3) array
        Values inside ``hole`` are ignored.
    hole : (h, w) bool
        Target region Omega.
    params : HighlightParams, optional
        ``patch`` (odd side, pixels) and ``search`` (radius, pixels) are used.
    **overrides
        Fields of :class:`HighlightParams`, e.g. ``patch=7``.

    Returns
    -------
    (h, w, 3) float32
    """
    p = HighlightParams.resolve(params, **overrides)
    raw = _as_rgb(image)
    hole = np.asarray(hole)
    if hole.shape != raw.shape[:2]:
        raise ValueError(f"hole is {hole.shape}, image is {raw.shape[:2]}")
    hole = hole.astype(bool)
    if hole.all():
        raise ValueError("hole covers the whole image: nothing to copy from")
    out, _ = _fill.fill(raw.astype(np.float32), hole, patch=p.patch, search=p.search)
    return out


def _inpaint(img: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """Navier-Stokes inpainting (Bertalmio et al. 2001, OpenCV) of ``hole``, channel by channel in float32."""
    m = hole.astype(np.uint8)
    chans = [cv2.inpaint(np.ascontiguousarray(img[..., c], dtype=np.float32), m, 3, cv2.INPAINT_NS) for c in range(3)]
    return np.stack(chans, axis=-1)


def _fill_hole(diffuse: np.ndarray, saturated: np.ndarray, p: HighlightParams, exemplar: bool):
    """Saturated pixels grown by ``fill_margin``, filled; returns ``(diffuse, hole, stats)``."""
    hole = saturated
    if p.fill_margin and hole.any():
        k = 2 * p.fill_margin + 1
        hole = cv2.dilate(hole.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    if not hole.any() or hole.all():
        return diffuse, hole, {"patches": 0, "regions": 0}
    if exemplar:
        out, st = _fill.fill(diffuse.astype(np.float32), hole, patch=p.patch, search=p.search)
        return out, hole, st
    return _inpaint(diffuse, hole), hole, {"patches": 0, "regions": int(cv2.connectedComponents(hole.astype(np.uint8))[0] - 1)}


def _estimate_illuminant(raw: np.ndarray, usable: np.ndarray, sigma: float, p: HighlightParams):
    """``(E, stats)``: the illuminant (largest channel 1) from the image, white when the evidence is weak.

    Voters are the confident pixels of a first specular field computed with a
    white illuminant; their inverse-intensity chromaticity lines give the
    illuminant (:func:`algorithms.highlights._estimate.illuminant_chromaticity`).
    """
    h, w = usable.shape
    if min(h, w) >= 200:  # half resolution: 4 x faster, and 2 x less noise per pixel
        small = cv2.resize(raw.astype(np.float32), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        usable = cv2.resize(usable.astype(np.uint8), (w // 2, h // 2), interpolation=cv2.INTER_NEAREST) > 0
        sigma = sigma / 2.0
    else:
        small = raw.astype(np.float32)
    field0, conf0, _ = _field.specular_field(small, usable, sigma, p, refine=False)
    grown = cv2.erode(usable.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    vote = grown & (conf0 >= 1.0) & (field0 > max(0.03, 5.0 * sigma))
    voters = _estimate.InverseIntensityVotes(small, vote)
    e, conf, votes = _illuminant_fixed_point(voters)
    # split-half agreement: the voters of the left and right halves must tell the same colour
    half = np.zeros_like(vote)
    half[:, : vote.shape[1] // 2] = True
    e_a = e_b = None
    if e is not None:  # (one round each from the whole image's estimate)
        e_a, _, _ = _illuminant_fixed_point(voters, half, start=e)
        e_b, _, _ = _illuminant_fixed_point(voters, ~half, start=e)
    agree = None if e_a is None or e_b is None else float(np.abs(e_a / e_a.sum() - e_b / e_b.sum()).max())
    info = {"illuminant_confidence": conf, "illuminant_votes": votes, "illuminant_split_difference": agree,
            "illuminant_locus_distance": None if e is None else _estimate.locus_distance(e)}
    reason = None
    if e is None:
        reason = "too few specular pixels"
    elif agree is not None and agree > ILLUMINANT_MAX_SPLIT:  # (a half without evidence: not tested)
        reason = "the two image halves disagree"
    elif info["illuminant_locus_distance"] > ILLUMINANT_MAX_LOCUS:
        reason = "not a white light (far from the blackbody locus)"
    if reason is not None:
        return np.ones(3), {"illuminant_source": f"white (estimate rejected: {reason})", **info}
    return e, {"illuminant_source": "estimated", **info}


def _illuminant_fixed_point(voters: _estimate.InverseIntensityVotes, subset: np.ndarray | None = None,
                            start: np.ndarray | None = None):
    """``(e, confidence, votes)``: rounds of estimation, each in the image normalised by the last (e: max 1).

    From white, ``ILLUMINANT_ROUNDS`` rounds of a safeguarded fixed point: each round's estimate
    ``gamma`` (the specular colour of ``small / e``, white at the solution) proposes
    ``e (3 gamma)^step``; the step is accepted when the voters agree at least as well there (the
    confidence of :func:`algorithms.highlights._estimate.illuminant_chromaticity`, which falls
    with the spread of their estimates) and halved otherwise (at most ``ILLUMINANT_HALVINGS``
    times; the last halving is taken). The plain iteration (``step`` 1) diverged on a
    print whose first estimate from white was poor (``print_warm_n010`` seed 3: green 0.52
    instead of 0.78, then 0.67 / 1 / 0.50, rejected by the locus test and white used: 22.5 dB
    instead of 35). From a ``start`` (the whole image's estimate, for the split-half test), one
    plain round of the voters within ``subset``: the halves are judged in the image normalised by it
    (the normalisation that the whole image's last round evaluated: ``voters`` keeps its per-voter
    estimates, so a half costs only its medians).
    """
    e = np.ones(3) if start is None else np.asarray(start, np.float64)
    gamma, conf, votes = voters.estimate(e, subset)
    if gamma is None:
        return None, 0.0, votes
    if start is not None:
        e = e * gamma
        return e / e.max(), conf, votes
    for _ in range(ILLUMINANT_ROUNDS):
        for halving in range(ILLUMINANT_HALVINGS + 1):
            cand = e * (3.0 * gamma) ** (0.5**halving)
            cand = cand / cand.max()
            g_c, conf_c, _ = voters.estimate(cand, subset)
            if g_c is not None and conf_c >= conf:
                break
        if g_c is None:  # (too few usable votes in the candidate's normalisation: keep the last estimate)
            break
        e, gamma, conf = cand, g_c, conf_c
    return e, conf, votes


#: largest difference (chromaticity) between the estimates of the two image halves
ILLUMINANT_MAX_SPLIT = 0.05
#: largest distance (rg chromaticity) of an accepted estimate from the blackbody locus
ILLUMINANT_MAX_LOCUS = 0.03

#: below this inverse-intensity voting confidence the illuminant is taken as white
ILLUMINANT_MIN_CONFIDENCE = 0.0

#: rounds of the illuminant fixed point (each re-estimates in the image normalised by the last estimate)
ILLUMINANT_ROUNDS = 3
#: step halvings per round of the fixed point when the voters agree less at the proposed estimate
ILLUMINANT_HALVINGS = 2


def _remove_field(raw: np.ndarray, p: HighlightParams, illuminant):
    """The ``field`` method: ``(diffuse, hole, stats, illuminant)`` (see :mod:`algorithms.highlights._field`)."""
    t0 = time.perf_counter()
    quant = _params.QUANTISATION_SIGMA_8BIT
    sigma = p.noise_sigma if p.noise_sigma is not None else _estimate.noise_sigma(raw, floor=quant)
    saturated, lit, _, chromatic, _, _, _ = _plane_masks(_planes(raw), _illuminant_scale(illuminant), p)
    _require_chroma(chromatic, lit, p.min_chromatic_fraction)
    if illuminant is None:  # (the lit pixels are the usable ones: neither saturated nor too dark)
        e, stats = _estimate_illuminant(raw, lit, sigma, p)
    else:
        e = np.asarray(illuminant, np.float64) / np.max(illuminant)
        stats = {"illuminant_source": "given", "illuminant_confidence": 1.0, "illuminant_votes": 0}
    J = (raw / e).astype(np.float32)
    field, conf, fstats = _field.specular_field(J, ~saturated, sigma / e, p)
    diffuse = np.clip(J - (conf * field)[..., None], 0.0, None) * e.astype(np.float32)
    changed = conf > 0
    t1 = time.perf_counter()
    diffuse, hole, fill_stats = _fill_hole(diffuse, saturated, p, p.fill == "exemplar")
    stats.update(fstats)
    stats.update(fill_stats)
    stats.update({
        "method": "field",
        "noise_sigma": float(sigma),
        "illuminant": [round(float(v), 4) for v in e],
        "changed_px": int(changed.sum()),
        "confidence": float(conf[changed].mean()) if changed.any() else 1.0,
        "separation_s": t1 - t0,
        "fill_s": time.perf_counter() - t1,
        "filled_px": int(hole.sum()),
    })
    return diffuse, hole, stats, e


def _remove_paper(raw: np.ndarray, p: HighlightParams, illuminant):
    """The ``paper`` method (Sun et al. 2017): ``(diffuse, hole, stats, illuminant)``."""
    t0 = time.perf_counter()
    diffuse, stats = separate_reflection(raw, p, illuminant=illuminant)
    t1 = time.perf_counter()
    diffuse, hole, fstats = _fill_hole(diffuse, _cmax(raw) >= p.saturation, p, True)
    stats.update(fstats)
    stats.update({"method": "paper", "separation_s": t1 - t0, "fill_s": time.perf_counter() - t1,
                  "filled_px": int(hole.sum())})
    return diffuse, hole, stats, illuminant


def remove_highlights(image, params: HighlightParams | None = None, *, illuminant=None,
                      **overrides) -> HighlightResult:
    """Detect, separate and fill specular highlights of one colour image.

    Two methods (``params.method``): ``field`` (default; noise and illuminant
    estimated from the image, a smooth specular field removed only where it
    is confidently above the noise, saturated pixels inpainted; see
    :mod:`algorithms.highlights._field`) and ``paper`` (Sun et al. 2017 as
    published: Tan & Ikeuchi separation and Criminisi filling).

    Parameters
    ----------
    image : (h, w, 3) array
        Linear RGB in [0, 1] (uint8 / uint16 are scaled).
    params : HighlightParams, optional
        Every step's parameters (defaults: ``HighlightParams()``).
    illuminant : 3-vector, optional
        Light colour. Default: estimated from the image by the ``field``
        method (``stats["illuminant"]``, ``stats["illuminant_source"]``), white
        for the ``paper`` method.
    **overrides
        Fields of :class:`HighlightParams` that replace those of ``params``.

    Returns
    -------
    HighlightResult
        ``stats["confidence"]`` (field method): mean confidence of the changed
        pixels (1: all far above the noise).

    Raises
    ------
    AchromaticImageError
        Grey image.
    ValueError, TypeError
        Bad shapes or parameters (the message names the parameter).

    Examples
    --------
    >>> from algorithms.render.dichromatic import dichromatic_scene, psnr
    >>> scene = dichromatic_scene((120, 160), seed=1)
    >>> res = remove_highlights(scene.image)
    >>> bool(psnr(res.diffuse, scene.diffuse) > psnr(scene.image, scene.diffuse) + 8)
    True
    >>> paper = remove_highlights(scene.image, method="paper")
    >>> paper.highlights_before > 10 * paper.highlights_after
    True
    """
    p = HighlightParams.resolve(params, **overrides)
    raw = _as_rgb(image)
    run = _remove_paper if p.method == "paper" else _remove_field
    diffuse, hole, stats, e = run(raw, p, illuminant)
    # the paper's figure of merit, with the noise level the method used
    pd = p.replace(noise_sigma=stats["noise_sigma"]) if "noise_sigma" in stats else p
    scale = _illuminant_scale(e)
    highlights = _highlight_mask(_planes(raw), scale, pd)
    after = int(_highlight_mask(_planes(diffuse), scale, pd).sum())
    return HighlightResult(
        diffuse=diffuse.astype(np.float32),
        specular=(raw - diffuse).astype(np.float32),
        highlights=highlights,
        filled=hole,
        highlights_before=int(highlights.sum()),
        highlights_after=after,
        stats=stats,
    )


def dehighlight_stack(stack: ImageStack, params: HighlightParams | None = None, *, illuminant=None,
                      **overrides) -> ImageStack:
    """A colour stack with the highlights of every frame removed (:func:`remove_highlights`).

    Parameters
    ----------
    stack : ImageStack
        Colour frames ``(k, h, w, 3)``.
    params : HighlightParams, optional
        Passed to :func:`remove_highlights` for every frame.
    illuminant : 3-vector, optional
        Light colour (default white).
    **overrides
        Fields of :class:`HighlightParams`.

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
    p = HighlightParams.resolve(params, **overrides)
    if not isinstance(stack, ImageStack):
        raise TypeError(f"expected an ImageStack, got {type(stack).__name__}")
    if not stack.is_colour:
        raise AchromaticImageError(
            f"grey stack {stack.frames.shape} carries no chromaticity; dehighlighting needs colour frames"
        )
    frames = np.empty_like(stack.frames)
    counts = []
    for i in range(stack.k):  # one frame at a time, each vectorised over pixels
        res = remove_highlights(stack.frames[i], p, illuminant=illuminant)
        frames[i] = res.diffuse
        counts.append({"before": res.highlights_before, "after": res.highlights_after})
    meta = dict(stack.meta)
    meta["dehighlight"] = counts
    return ImageStack(frames, stack.lights, stack.mask, stack.dark, stack.ambient, meta)
