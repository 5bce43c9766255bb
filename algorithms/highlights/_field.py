"""Kernel: noise-aware specular field of an illuminant-normalised image (the default method).

Dichromatic model in the normalised image ``J = I / E`` (``E`` the
illuminant colour, largest channel 1)::

    J(x) = m_d(x) rho(x) + s(x) (1, 1, 1)

The specular field ``s`` is what is removed. Per pixel it is not identifiable
(white paper and a highlight look alike, Shafer 1985), so three priors are
used, each on a different pixel class:

1. **chromatic pixels**: the min-subtracted colour ``C = J - min(J)`` does not
   depend on ``s`` (Tan & Ikeuchi's specular-free image); for one ink the
   ratio ``a = min(J) / range(C)`` of its diffuse pixels is a constant of the
   ink (Shen & Zheng 2013, "intensity ratio"). Inks are told apart by the hue
   of ``C`` (``n_hues`` bins); each bin's diffuse ratio is a low percentile
   of its pixels (highlights raise the ratio, they are a minority), so
   ``s = min(J) - a range(C)``;
2. **mixtures** (halftone dot edges, ink + paper), for which that estimate is
   too high, are corrected by the spatial prior: ``s`` is smooth, so the
   field is the morphological opening of the per-pixel estimate (``radius``):
   a window always holds a dot centre or a solid pixel;
3. **achromatic pixels** (paper, black text) carry no ratio; ``min(J)`` bounds
   ``s`` from above (diffuse >= 0) and the opening takes the lowest bound
   around (black text gives it tightly).

The field is then bounded by ``min(J)`` at every pixel. That opening is the
start; the refinement (``refine_rounds`` > 0, the default) replaces it with
noise-unbiased linear per-pixel estimates ``s = mean(J) - b (q . J)`` (``q``
the ink's unit chroma direction), ink ratios ``b`` with the noise
deconvolved and, after the first pass, tied to the field of the other inks
around each ink's pixels (:func:`_cross_ratios`), and inlier means over scales
chosen per pixel by the intersection of confidence intervals [4]_ (see
:func:`_refine`); inks too faint for a per-pixel estimate bound the field
from above where they are (:func:`_faint_ink_caps`). Detection is noise
aware: ``sd``, the field's noise (from the estimated sensor noise), sets a
soft confidence ``c = clip((s / sd - z0) / (z1 - z0), 0, 1)``; only pixels
with ``c > 0`` change, by ``c s``: a pixel not confidently specular is kept.

References
----------
.. [1] H.-L. Shen, Z.-H. Zheng, "Real-time highlight removal using intensity
   ratio", Applied Optics 52(19), 4483-4493, 2013.
.. [2] R. T. Tan, K. Ikeuchi, "Separating reflection components of textured
   surfaces using a single image", IEEE TPAMI 27(2), 178-193, 2005.
.. [3] S. A. Shafer, "Using color to separate reflection components",
   Color Res. Appl. 10(4), 210-218, 1985.
.. [4] V. Katkovnik, "A new method for varying adaptive bandwidth selection",
   IEEE Trans. Signal Processing 47(9), 2567-2571, 1999.
"""

from __future__ import annotations

from statistics import NormalDist

import cv2
import numpy as np

from algorithms.highlights._params import HighlightParams


#: the field is a local average of ~this many independent pixel estimates (Gaussian 1 px + opening)
SD_AVERAGING = 2.5


def _z_of_percentile(q: float) -> float:
    """Standard normal deviate below which ``q`` percent lie, negated (q = 5: 1.645)."""
    from statistics import NormalDist

    return -NormalDist().inv_cdf(min(max(q, 0.01), 50.0) / 100.0)


def specular_field(J: np.ndarray, usable: np.ndarray, sigma, p: HighlightParams, *,
                   refine: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    """Specular field ``s`` and its confidence of a normalised ``(h, w, 3)`` image.

    Parameters
    ----------
    J : (h, w, 3) float32
        Illuminant-normalised linear image.
    usable : (h, w) bool
        Pixels with information (not saturated); others get the field of their surroundings.
    sigma : float or (3,) array
        Sensor noise per channel of ``J`` (linear units; ``sigma_raw / E_c`` after normalisation).
    p : HighlightParams
        ``n_hues``, ``field_radius``, ``ratio_percentile``, ``ratio_noise_correction``,
        ``min_saturation``, ``confidence_low`` / ``confidence_high``, ``ici_gamma``,
        ``outlier_sd``, ``refine_rounds``.
    refine : bool
        False: the opening alone (biased low by about one noise deviation; the
        illuminant vote uses it), True: the multi-scale noise-aware refinement.

    Returns
    -------
    s : (h, w) float32
        Specular field (per channel of ``J``), 0 where not detected.
    conf : (h, w) float32
        Confidence in [0, 1] (0: unchanged).
    stats : dict
    """
    sig = np.broadcast_to(np.asarray(sigma, np.float64), (3,))
    sref = float(sig.max())
    t = np.minimum(np.minimum(J[..., 0], J[..., 1]), J[..., 2])
    C = J - t[..., None]
    r = np.maximum(np.maximum(C[..., 0], C[..., 1]), C[..., 2])
    # hue of the specular-free colour (an angle in the chromatic plane)
    hb = _hue_bins(C, p.n_hues)
    # near-neutral pixels (paper) are left to the interpolation: their ratio amplifies any illuminant error
    chromatic = usable & (r > 8.0 * sref) & (r > p.min_saturation * t)
    bright = chromatic & (r > 12.0 * sref)  # ratio statistics from well-exposed pixels: little noise
    stats = {"chromatic_px": int(chromatic.sum())}
    if not (refine and p.refine_rounds > 0):  # the opening of the per-pixel min / range estimate
        ratio = t / np.maximum(r, 1e-6)
        a, _ = _ink_ratios(hb, ratio, sref * np.sqrt(1.0 + ratio * ratio) / np.maximum(r, 1e-6), bright, p)
        a_px = a[hb]
        known = chromatic & np.isfinite(a_px)
        s_pix = np.where(known, t - np.where(known, a_px, 0.0) * r, np.inf).astype(np.float32)
        field = _smooth_field(s_pix, known, t, p.field_radius)
        # noise of the per-pixel estimate (t and r each carry ~sigma; a amplifies r's), averaged by the field
        sd_pix = sref * np.sqrt(1.0 + 2.0 * np.where(known, a_px, 1.0) ** 2)
        sd = cv2.GaussianBlur(sd_pix.astype(np.float32), (0, 0), 1.0) / SD_AVERAGING + 1e-6
        stats["ink_ratios"] = int(np.isfinite(a).sum())
    else:
        field, sd, stats["ink_ratios"] = _refined_field(J, t, hb, chromatic, bright, sig, p, usable)
    conf = np.clip((field / np.maximum(sd, 1e-6) - p.confidence_low) / (p.confidence_high - p.confidence_low), 0.0, 1.0)
    conf = np.where(np.isfinite(sd), conf, 0.0)
    return (field * (conf > 0)).astype(np.float32), conf.astype(np.float32), stats


def _at(mask: np.ndarray) -> np.ndarray:
    """Flat indices of ``mask``: several gathers through them are much faster than boolean indexing each."""
    return np.flatnonzero(mask)


def _hue_bins(C: np.ndarray, n_hues: int) -> np.ndarray:
    """Hue bin (``0 .. n_hues - 1``) of each colour: its angle in the chromatic plane (adding white leaves it)."""
    hue = np.arctan2(np.sqrt(3.0) * (C[..., 1] - C[..., 2]), 2 * C[..., 0] - C[..., 1] - C[..., 2])
    return np.clip(((hue + np.pi) / (2 * np.pi) * n_hues).astype(np.int32), 0, n_hues - 1)


def _refined_field(J, t, hb, chromatic, bright, sig, p: HighlightParams, usable):
    """``(field, sd, n_inks)`` of the refinement (``refine_rounds > 0``): linear per-pixel estimates, ICI means.

    Pixels of inks too faint for an estimate of their own (``usable`` but not chromatic) bound the
    field from above (:func:`_faint_ink_caps`).
    """
    sref = float(sig.max())
    q = _ink_directions(J, hb, bright, p.n_hues)
    g = (J[..., 0] + J[..., 1] + J[..., 2]) / 3.0
    m = q[hb, 0] * J[..., 0] + q[hb, 1] * J[..., 1] + q[hb, 2] * J[..., 2]  # chroma along the bin's ink
    chromatic = chromatic & (m > 4.0 * sref)
    bright = bright & (m > 6.0 * sref)
    # ink ratios from every chromatic pixel that is not an ink-paper mixture: selecting the well-exposed
    # ones instead (``bright``) selects by the glow too at high noise (only pixels lit and glowing pass)
    mixed = _mixtures(m, chromatic, sig, p.field_radius)
    vi = _at(chromatic & ~mixed)
    hv, mv = hb.ravel()[vi], m.ravel()[vi]
    ratio = g.ravel()[vi] / np.maximum(mv, 1e-6)
    b, b_unc = _ink_ratios(hv, ratio, _ratio_sd(ratio, mv, hv, q, sig), None, p, deconvolve=True,
                           percentile=p.refine_percentile)
    known = chromatic & np.isfinite(b[hb])
    cap = _faint_ink_caps(J, usable & ~chromatic, b, sig, p)
    field, sd = _refine(g, m, hb, q, b, sig, known, bright, p, mixed, cap)
    sd = np.sqrt(np.square(sd) + np.square(b_unc[hb] * m))  # noise and ratio uncertainty
    field = np.clip(np.minimum(field, t + 2.0 * sref), 0.0, None)  # diffuse >= 0, up to the noise of t
    return field, sd, int(np.isfinite(b).sum())


def _faint_ink_caps(J, candidates, b, sig, p: HighlightParams) -> np.ndarray:
    """``(h, w)`` upper bound of the field at the pixels of inks too faint to be seen pixel by pixel (inf elsewhere).

    An ink whose chroma is under the per-pixel threshold (8 noise deviations: at sigma 0.02 under a
    warm LED a violet or green ink, whose blue channel in ``J`` is twice as noisy) has no estimate
    of its own and used to take the field of its neighbours. On the board that is right (the
    varnish glow is smooth); on a glossy sphere of that ink it is not: its body took the board's
    glow (0.18) and was removed to near black (``print_warm_n020`` seed 2, the dark violet spheres:
    half of the image's error). The mean colour over ``FAINT_SMOOTH`` px has 1 / (2 sqrt(pi) h) of
    the noise, enough to tell such an ink's hue; its hue bins (those without a ratio of their own)
    get a unit chroma direction and a ratio ``b_f`` from these means as for the chromatic inks
    (:func:`_ink_directions`, :func:`_ink_ratios` with the noise deconvolved, mixtures left out),
    and each such pixel the estimate ``e = mean - b_f (q . mean)`` with its noise ``v``. The
    ratio's own uncertainty is the bin's spread ``u = median - b_f`` (a glow of varied strength
    spreads it), so ``cap = e + ici_gamma sqrt(v + (u m)^2)``: a field above it would leave the
    pixel more saturated than its ink is seen anywhere in the image, beyond that spread. Only the
    upper side is a constraint: on a board-only ink ``b_f`` is biased high by the weakest glow
    over it (the ambiguity of the section "What bounds the PSNR" of docs/highlights.md), so ``e``
    is biased low, and a lower bound would keep the right glow from being removed.
    """
    h = FAINT_SMOOTH
    ks = 1.0 / (2.0 * np.sqrt(np.pi) * h)  # noise deviation of a Gaussian mean of sigma h px (relative)
    cap = np.full(J.shape[:2], np.inf, np.float32)
    sref = float(np.max(sig)) * ks
    Js = cv2.GaussianBlur(np.ascontiguousarray(J, np.float32), (0, 0), h)
    ts = np.minimum(np.minimum(Js[..., 0], Js[..., 1]), Js[..., 2])
    rs = np.maximum(np.maximum(Js[..., 0], Js[..., 1]), Js[..., 2]) - ts
    # from here on only the faint pixels' values (flat indices ``fi``, increasing) are computed
    fi = _at(candidates & (rs > 8.0 * sref) & (rs > p.min_saturation * ts))
    Jf = Js.reshape(-1, 3)[fi]
    hf = _hue_bins(Jf, p.n_hues)
    keep = np.flatnonzero(~np.isfinite(b[hf]))  # (hue bins without a ratio of their own)
    if keep.size < 20:
        return cap
    fi, Jf, hf = fi[keep], Jf[keep], hf[keep]
    sig_s = np.asarray(sig, np.float64) * ks
    q = _ink_directions(Jf[None], hf[None], np.ones((1, fi.size), bool), p.n_hues)
    c0, c1, c2 = (np.ascontiguousarray(Jf[:, c]) for c in range(3))
    gs = (c0 + c1 + c2) / 3.0
    ms = q[hf, 0] * c0 + q[hf, 1] * c1 + q[hf, 2] * c2
    keep = np.flatnonzero(ms > 4.0 * sref)
    fi, hf, gs, ms = fi[keep], hf[keep], gs[keep], ms[keep]
    full = np.zeros(cap.size, np.float32)
    full[fi] = ms
    keep = np.flatnonzero(~_mixtures(ms, None, sig_s, p.field_radius, top_of=full.reshape(cap.shape), at=fi))
    fi, hf, gs, ms = fi[keep], hf[keep], gs[keep], ms[keep]
    ratio = gs / np.maximum(ms, 1e-6)
    bf, _ = _ink_ratios(hf, ratio, _ratio_sd(ratio, ms, hf, q, sig_s), None, p, deconvolve=True,
                        percentile=p.refine_percentile)
    med = _bin_medians(hf, ratio, None, p.n_hues, fallback=np.full(p.n_hues, np.inf))
    have = np.isfinite(bf) & np.isfinite(med)
    u = np.where(have, np.maximum(np.where(have, med, 0.0) - np.where(have, bf, 0.0), 0.0), 0.0)
    ok = np.flatnonzero(have[hf])
    est, var = _per_pixel(gs[ok], ms[ok], hf[ok], q, bf, sig_s)
    cap.ravel()[fi[ok]] = est + p.ici_gamma * np.sqrt(var + np.square(u[hf[ok]] * ms[ok]))
    return cap


#: Gaussian (sigma, px) of the mean colour that tells a faint ink's hue (:func:`_faint_ink_caps`)
FAINT_SMOOTH = 1.5


def _ink_directions(J: np.ndarray, hb: np.ndarray, bright: np.ndarray, n_hues: int) -> np.ndarray:
    """``(n_hues, 3)`` unit chroma direction of each hue bin's ink: the normalised mean of ``J - mean(J)``.

    The projection ``P J = J - mean(J) (1, 1, 1)`` removes white light and is
    linear, so its mean over a bin's pixels is unbiased under sensor noise
    (the per-pixel ``min`` / ``max`` of noisy channels are not).
    """
    g = (J[..., 0] + J[..., 1] + J[..., 2]) / 3.0
    bi = _at(bright)
    hbb, gb = hb.ravel()[bi], g.ravel()[bi]
    Jb = J.reshape(-1, 3)[bi]
    d = np.stack([np.bincount(hbb, weights=Jb[:, c] - gb, minlength=n_hues) for c in range(3)], -1)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return (d / np.maximum(norm, 1e-12)).astype(np.float32)


def _noise_moments(q, sig):
    """``(var g, var m per bin, cov(g, m) per bin)`` of ``g = mean(J)`` and ``m = q . J`` under channel noise ``sig``."""
    sig2 = np.square(np.asarray(sig, np.float64))
    return sig2.sum() / 9.0, (q.astype(np.float64) ** 2 * sig2).sum(1), (q * sig2).sum(1) / 3.0


def _ratio_sd(ratio, m, hb, q, sig):
    """Noise deviation of a pixel's ratio ``g / m`` (first order)."""
    var_g, var_m, cov = _noise_moments(q, sig)
    v = var_g + ratio * ratio * var_m[hb] - 2.0 * ratio * cov[hb]
    return np.sqrt(np.maximum(v, 0.0)) / np.maximum(m, 1e-6)


def _per_pixel(g, m, hb, q, b, sig):
    """``(s, var)``: per-pixel specular estimate ``s = mean(J) - b m`` and its noise variance.

    An ink is ``rho = |P rho| (q + b (1, 1, 1))`` (``q`` its unit chroma
    direction, ``b`` its whiteness ratio); a pixel ``J = m_d rho + s (1, 1, 1)``
    has chroma ``m = q . J`` and grey level ``g = mean(J) = b m + s``. Both are
    linear in ``J`` (unbiased under noise), ``var = var g + b^2 var m - 2 b cov``
    with the channel noise ``sig``. Both are finite everywhere (``s = g`` in a bin without a
    ratio); the caller knows which pixels have an estimate.
    """
    bk = np.where(np.isfinite(b), b, 0.0)
    var_g, var_m, cov = _noise_moments(q, sig)
    var = (var_g + bk * bk * var_m - 2.0 * bk * cov).astype(np.float32)[hb]
    s = (g - bk.astype(np.float32)[hb] * m).astype(np.float32, copy=False)
    return s, var


def _refine(g, m, hb, q, b, sig, known, bright, p: HighlightParams, mixed, cap=None):
    """``(field, sd)``: inlier means over adaptive scales, alternated with the inks' ratios.

    Inliers are the known pixels within ``outlier_sd`` noise deviations of the
    current field (a halftone or ink-paper mixture overestimates ``s`` far
    more); their Gaussian-weighted mean at 1, 2, ... 32 px is taken, each
    pixel at the largest scale whose interval ``mean +- ici_gamma sd`` still
    meets those of all smaller scales (intersection of confidence intervals,
    Katkovnik 1999): a sharp sphere highlight keeps a small scale, the broad
    glow of a varnish a large one, and the noise of the field falls with the
    scale. Between passes (``refine_rounds``) each ink's ratio ``b`` is
    re-estimated (the low percentile that starts it is biased by the noise
    and by a specular glow that covers every pixel of the ink): after the
    first pass from the field of the *other* inks around its pixels
    (:func:`_cross_ratios`; the next pass then takes every pure pixel again,
    since the old field no longer judges the new estimates), after later
    passes as the median of ``(g - field) / m`` over its own inliers; the voters are the well-exposed
    inliers, or every inlier of an ink with too few of those (:func:`_ratio_voters`). ``cap`` (optional, ``(h, w)``, inf: none) bounds the
    interval of pixels without an estimate of their own from above (:func:`_faint_ink_caps`).
    """
    field = sd = None
    dens = []  # the blurred inlier weights of the rounds whose inliers are ``pure`` (k <= 1)
    s_pix, var_pix = _per_pixel(g, m, hb, q, b, sig)  # (finite: the inliers are known pixels)
    # spikes (1-2 px: ink-ink edge pixels) stand above the 3 x 3 opening; a highlight's profile does not
    s_known = np.where(known, s_pix, np.float32(np.inf))
    spikes = s_known > _smooth_field(s_known, known, np.full_like(s_pix, np.inf), 1) + p.outlier_sd * np.sqrt(var_pix)
    pure = known & ~mixed & ~spikes  # (mixed: :func:`_mixtures` of the chromatic pixels)
    for k in range(p.refine_rounds):
        if k <= 1:  # every pure pixel: no field yet (k = 0), or one from other ratios (k = 1: after the cross update)
            inl = pure
        else:
            dev = (s_pix - field) / np.sqrt(var_pix)
            inl = pure & (dev < HI_SD) & (dev > -p.outlier_sd)
        field, sd = _ici_mean(s_pix, inl.astype(np.float32), var_pix, p.ici_gamma, cap, dens if k <= 1 else None)
        if k + 1 < p.refine_rounds:
            voters = _ratio_voters(hb, bright & inl, inl, p.n_hues)
            if k == 0:  # the inks' ratios made consistent with the field of the other inks around them
                b = _cross_ratios(g, m, hb, b, field, voters, inl, p.n_hues)
            else:  # then with their own inliers' field
                b = np.where(np.isfinite(b), _bin_medians(hb, (g - field) / np.maximum(m, 1e-6), voters,
                                                      p.n_hues, fallback=b), b)
            s_pix, var_pix = _per_pixel(g, m, hb, q, b, sig)
    return field, sd


def _ratio_voters(hb: np.ndarray, bright_inl: np.ndarray, inl: np.ndarray, n_hues: int) -> np.ndarray:
    """``(h, w)`` bool: the pixels whose ``(g - field) / m`` re-estimate their ink's ratio between passes.

    The well-exposed inliers (``bright_inl``: range above 12 noise deviations, the least noisy
    ratios), and every inlier of a hue bin with fewer than ``MIN_VOTERS`` of those. An ink whose
    chroma sits near the per-pixel threshold (at sigma 0.02 under a warm LED the violet ink,
    range about 0.24 in ``J`` against 8 deviations of its blue channel, 0.32) has inliers but
    almost no well-exposed pixel; before, its ratio was then never re-estimated and kept its
    start (the deconvolved low percentile, biased by the weakest glow over the ink: 1.77 against
    1.64 on ``print_warm_n020`` seed 3), and the field that its pixels gave was 0.05 short over
    every cell of that ink and, by the ICI means, around them (35 % of that image's error;
    29.9 dB). Its inliers are chosen by their noisy range, so their chroma ``m`` is biased high
    and the re-estimated ratio low (1.44), but the ratio is fitted on the same pixels whose
    estimates ``g - b m`` make the field, so the field there is unbiased (0.166 against the true
    0.170 on those pixels).
    """
    counts = np.bincount(hb.ravel()[_at(bright_inl)], minlength=n_hues)
    return bright_inl | (inl & (counts < MIN_VOTERS)[hb])


#: fewest well-exposed inliers of a hue bin that re-estimate its ratio alone (:func:`_ratio_voters`;
#: :func:`_cross_ratios` and :func:`_bin_medians` need as many voters)
MIN_VOTERS = 20


def _cross_ratios(g, m, hb, b, field, voters, inl, n_hues: int) -> np.ndarray:
    """Each ink's ratio ``b`` from the field of the *other* inks' inliers around its pixels.

    The ratio of an ink seen only under the varnish glow is ambiguous by itself (``b`` higher
    and ``s`` lower by ``c m`` explain its pixels equally well), and the low percentile that
    starts it is biased by the weakest glow over that ink, differently for each ink; the field
    is smooth across ink boundaries, though, so the field that the other inks give at an
    ink's pixels fixes its ratio: ``b_k`` is the median over ink ``k``'s voting inliers of
    ``(g - f_k) / m``, with ``f_k`` the Gaussian mean (``CROSS_SCALE`` px) of the field at the
    inliers of every hue bin but ``k`` and its two neighbours (an ink's pixels spread over
    adjacent bins). Only pixels where those inliers hold ``CROSS_SUPPORT`` of the kernel's
    weight vote (a sphere's body far from the board does not). The sums are per ``CROSS_GRID``
    px block and hue bin (one ``bincount``), blurred on the block grid: one small blur per bin.
    An ink without voters keeps its ratio.
    """
    rows, cols = g.shape
    f = CROSS_GRID
    gr, gc = -(-rows // f), -(-cols // f)
    blk = ((np.arange(rows, dtype=np.int32)[:, None] // f) * gc + np.arange(cols, dtype=np.int32)[None, :] // f)
    n, nb = n_hues, gr * gc
    ii = _at(inl)
    key = hb.ravel()[ii] * nb + blk.ravel()[ii]
    sf = np.bincount(key, weights=field.ravel()[ii], minlength=n * nb).reshape(n, gr, gc).astype(np.float32)
    sw = np.bincount(key, minlength=n * nb).reshape(n, gr, gc).astype(np.float32)
    for j in np.nonzero(sw.reshape(n, -1).sum(1) > 0)[0]:  # one blur per hue bin with inliers, on the block grid
        sf[j] = cv2.GaussianBlur(sf[j], (0, 0), CROSS_SCALE / f, borderType=cv2.BORDER_REFLECT)
        sw[j] = cv2.GaussianBlur(sw[j], (0, 0), CROSS_SCALE / f, borderType=cv2.BORDER_REFLECT)
    bf, bw = sf.reshape(n, -1), sw.reshape(n, -1)
    tf, tw = bf.sum(0), bw.sum(0)
    out = np.asarray(b, np.float64).copy()
    v = _at(voters)
    hv, bv, gv = hb.ravel()[v], blk.ravel()[v], g.ravel()[v]
    inv = 1.0 / np.maximum(m.ravel()[v], 1e-6)
    counts = np.bincount(hv, minlength=n)
    by_ink = np.argsort(hv.astype(np.int16), kind="stable")  # (a radix sort: each ink's voters in index order)
    starts = np.concatenate([[0], np.cumsum(counts)])
    for k in np.nonzero(np.isfinite(b) & (counts >= 20))[0]:  # loop over inks
        near = [(k + d) % n for d in (-1, 0, 1)]
        sel = by_ink[starts[k] : starts[k + 1]]
        bb = bv[sel]
        den = (tw - bw[near].sum(0))[bb]  # the other inks' inlier weight and field sums at the ink's voters
        ok = np.flatnonzero(den > CROSS_SUPPORT * f * f)  # (block sums: f^2 pixels per block)
        if ok.size < 20:
            continue
        f_other = (tf - bf[near].sum(0))[bb[ok]] / den[ok]
        out[k] = _median((gv[sel[ok]] - f_other) * inv[sel[ok]])
    return out


#: block size (px) of :func:`_cross_ratios`'s sums, its Gaussian (px) and the share of the kernel's weight
#: that the other inks' inliers must hold at a voting pixel
CROSS_GRID = 4
CROSS_SCALE = 8.0
CROSS_SUPPORT = 0.2


def _mixtures(m: np.ndarray, known: np.ndarray | None, sig, radius: int, *, top_of: np.ndarray | None = None,
              at: np.ndarray | None = None) -> np.ndarray:
    """Pixels whose chroma ``m`` falls clearly below the largest of their neighbourhood: ink mixed with paper.

    A halftone or ink-edge pixel that mixes an ink with paper (or another ink)
    has less chroma than a pure pixel of the ink beside it, and overestimates
    ``s``; a specular highlight leaves the chroma (``m = m_d |P rho|``, smooth).
    Tolerance: 5 % (shading over the window) plus 3 noise deviations.
    ``top_of`` (optional): the ``(h, w)`` image whose dilation is the neighbourhood's largest
    chroma (``m`` where ``known``, 0 elsewhere, by default); ``at``: flat indices of the pixels
    whose values ``m`` holds (then the result is for those pixels only).
    """
    k = 2 * max(radius, 1) + 1
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    src = np.where(known, m, 0.0).astype(np.float32) if top_of is None else top_of
    top = cv2.dilate(src, se, borderType=cv2.BORDER_REPLICATE)
    if at is not None:
        top = top.ravel()[at]
    return m < 0.95 * top - 3.0 * float(np.sqrt(np.mean(np.square(sig))))


def _bin_medians(hb: np.ndarray, values: np.ndarray, mask: np.ndarray | None, n_hues: int, *, fallback: np.ndarray,
                 min_count: int = 20) -> np.ndarray:
    """Median of ``values[mask]`` per hue bin (one sort of ``(bin, value)`` keys); ``fallback`` where too few.

    ``mask`` None: every value (``hb`` and ``values`` already gathered).
    """
    if mask is None:  # (every value)
        hc, v = hb, np.clip(values, -499.0, 499.0)
    else:
        mi = _at(mask)
        hc = hb.ravel()[mi]
        v = np.clip(values.ravel()[mi], -499.0, 499.0)
    keys = np.sort(hc.astype(np.float64) * 1000.0 + v)
    counts = np.bincount(hc, minlength=n_hues)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    mid = np.minimum(starts + counts // 2, max(keys.size - 1, 0))
    out = np.asarray(fallback, np.float64).copy()
    full = counts >= min_count
    if keys.size:
        out[full] = (keys[mid] - np.arange(n_hues) * 1000.0)[full]
    return out


#: a pixel without its own estimate takes a scale only where inliers hold at least this share of the
#: kernel's weight, i.e. lie within ~2 kernel deviations (a half-plane of inliers at distance d holds
#: Phi(-d / h); Phi(-2.05) = 0.02): it interpolates, it does not extrapolate. Without it a dark, noisy
#: sphere (no own estimate) took the field of its own sharp highlight at a large scale, with the small
#: deviation of that cluster's mean, and was removed to black (print_warm_n020, seed 2)
MIN_SUPPORT = 0.02
#: scales (Gaussian sigma, pixels) of the refinement
HI_SD = 2.0
ICI_SCALES = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def _blur(x: np.ndarray, h: float) -> np.ndarray:
    """Gaussian blur of sigma ``h`` px; from 4 px on a ``h // 2`` times smaller image (area down, linear up)."""
    x = np.ascontiguousarray(x, np.float32)
    if h < 4.0:
        return cv2.GaussianBlur(x, (0, 0), h, borderType=cv2.BORDER_REFLECT)
    f = int(h // 2)
    rows, cols = x.shape
    small = cv2.resize(x, (max(cols // f, 1), max(rows // f, 1)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), h / f, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (cols, rows), interpolation=cv2.INTER_LINEAR)


def _ici_mean(ws, wt, wv, gamma: float, cap=None, dens: list | None = None):
    """Per-pixel ICI choice among the normalised Gaussian means of ``ws / wt`` (``wv``: weighted variances).

    The variance of a normalised mean with kernel ``g`` is ``sum g^2 v / (sum g w)^2``,
    and ``g_h^2 = g_{h / sqrt 2} / (4 pi h^2)`` for a unit-sum Gaussian ``g_h``.
    Pixels without any inlier at any scale get ``sd = inf`` (not changed). ``cap``: an upper
    bound of the interval of pixels without their own estimate (a scale whose interval lies
    wholly above it is not taken, nor any larger one). ``ws`` and ``wv`` must be finite (they
    count only where ``wt > 0``). ``dens`` (optional list): the blurred
    weights per scale, filled when empty and reused when not (the caller's rounds with the same
    inliers ``wt``).

    The per-pixel arithmetic and masks are OpenCV's (``uint8`` masks 0 / 255): the same IEEE
    float32 operations as numpy's, on SIMD over both cores; numpy's masked selections on these
    noisy masks cost about ten times an arithmetic pass.
    """
    wt = np.ascontiguousarray(wt, np.float32)
    ws, wv = cv2.multiply(wt, np.ascontiguousarray(ws, np.float32)), cv2.multiply(wt, np.ascontiguousarray(wv, np.float32))
    own = cv2.compare(wt, 0.0, cv2.CMP_GT)  # scale 0: the pixel's own estimate
    not_own = cv2.bitwise_not(own)
    inf = np.full(wt.shape, np.inf, np.float32)
    est = ws.copy()  # (0 where not own)
    sd = cv2.copyTo(inf, not_own, cv2.sqrt(wv))
    g = float(gamma)
    lo, hi = cv2.subtract(est, cv2.multiply(sd, g)), cv2.add(est, cv2.multiply(sd, g))  # (-inf, inf) where not own
    if cap is not None:
        cv2.copyTo(cv2.min(hi, np.ascontiguousarray(cap, np.float32)), not_own, hi)
    # interpolate, do not extrapolate
    support = cv2.copyTo(np.full(wt.shape, 1e-3, np.float32), own, np.full(wt.shape, MIN_SUPPORT, np.float32))
    alive = np.full(wt.shape, 255, np.uint8)
    taken = np.zeros(wt.shape, np.uint8)  # pixels that took a scale (no longer judged at scale 0)
    fill = dens is not None and not dens
    for i, h in enumerate(ICI_SCALES):
        den = _blur(wt, h) if dens is None or fill else dens[i]
        if fill:
            dens.append(den)
        inv = cv2.divide(1.0, cv2.max(den, 1e-6))
        e = cv2.multiply(_blur(ws, h), inv)
        d = cv2.multiply(cv2.sqrt(cv2.multiply(cv2.max(_blur(wv, h / np.sqrt(2.0)), 0.0), 1.0 / (4.0 * np.pi * h * h))), inv)
        ok = cv2.compare(den, support, cv2.CMP_GT)
        cv2.copyTo(inf, cv2.bitwise_not(ok), d)  # too few inliers within reach: no constraint, not taken
        gd = cv2.multiply(d, g)
        lo = cv2.max(lo, cv2.subtract(e, gd))
        hi = cv2.min(hi, cv2.add(e, gd))
        alive = cv2.bitwise_and(alive, cv2.compare(lo, hi, cv2.CMP_LE))
        take = cv2.bitwise_and(alive, ok)
        cv2.copyTo(e, take, est)
        cv2.copyTo(d, take, sd)
        taken = cv2.bitwise_or(taken, take)  # (a dead pixel never takes a scale again)
    # a pixel left at scale 0 is judged on its own noise: twice the deviations (a lone noisy pixel is not a highlight)
    cv2.copyTo(cv2.multiply(sd, 2.0), cv2.bitwise_and(own, cv2.bitwise_not(taken)), sd)
    return est, sd


def _ink_ratios(hb: np.ndarray, ratio: np.ndarray, sd_ratio: np.ndarray, bright: np.ndarray | None, p: HighlightParams,
                *, deconvolve: bool = False, percentile: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Diffuse ratio of each hue bin (inf: too few pixels), from one sort of (bin, ratio) keys.

    The ``ratio_percentile`` of a bin's ratios, de-biased for noise: the low
    percentile of noisy ratios of one ink sits ``z`` of their noise deviations
    below the true one (``z = 1.645`` for 5 %); ``ratio_noise_correction``
    of that is added back (1: exact for an ink seen without any specular
    light somewhere; a varnish glow over the whole print already raises the
    low percentile, and the full correction then under-removes it).

    ``deconvolve=True`` (the refinement) sets the correction from the data
    instead: the distance from the bin's median down to its percentile is the
    spread of the true ratios and the noise's ``z sd`` added in quadrature
    (exact for Gaussian spreads), so the true distance is
    ``sqrt(max(d_obs^2 - (z sd)^2, 0))``: an ink seen without specular light
    (ratios = noise around one value) gets its median, an ink under a glow of
    varied strength keeps nearly its low percentile.

    Returns
    -------
    ratios : (n_hues,) float32
    uncertainty : (n_hues,) float
        The share of the noise bias left uncorrected (0 with ``deconvolve``).
    """
    n_hues = p.n_hues
    bi = slice(None) if bright is None else _at(bright)  # (None: every value)
    hc, rc = hb.ravel()[bi], np.clip(ratio.ravel()[bi], 0.0, 999.0)
    key = hc.astype(np.float64) * 1000.0 + rc
    order = np.argsort(key)
    keys = key[order]
    sd_sorted = sd_ratio.ravel()[bi][order]
    counts = np.bincount(hc, minlength=n_hues)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    a = np.full(n_hues, np.inf, np.float32)
    full = counts >= 20
    if not keys.size:
        return a, np.zeros(n_hues)
    pct = p.ratio_percentile if percentile is None else percentile  # (refinement: ``refine_percentile``)
    pos = np.minimum(starts + np.floor(pct / 100.0 * np.maximum(counts - 1, 0)).astype(np.int64), keys.size - 1)
    med_sd = np.array([_median(sd_sorted[st : st + c]) if c >= 20 else 0.0 for st, c in zip(starts, counts)])
    z = _z_of_percentile(pct)
    low = keys[pos] - np.arange(n_hues) * 1000.0
    if deconvolve:
        mid = np.minimum(starts + np.maximum(counts - 1, 0) // 2, keys.size - 1)
        med = keys[mid] - np.arange(n_hues) * 1000.0
        # the noise's own median-to-percentile distance, of these pixels' deviations (a seeded draw: the
        # deviations differ within a bin), plus 3 sampling errors of the two quantiles
        noise = np.random.default_rng(0).standard_normal(keys.size) * sd_sorted
        nkeys = np.sort(np.floor(keys / 1000.0) * 1000.0 + np.clip(noise, -499.0, 499.0))
        # standard error of a sample quantile: sqrt(q (1 - q) / n) / pdf(z), in noise deviations
        se = np.sqrt(pct / 100.0 * (1.0 - pct / 100.0)) / NormalDist().pdf(z) * med_sd / np.sqrt(np.maximum(counts, 1))
        d_noise = nkeys[mid] - nkeys[pos] + 3.0 * se
        d_true = np.sqrt(np.maximum(np.square(med - low) - np.square(d_noise), 0.0))
        a[full] = (med - d_true)[full]
        return a, np.zeros(n_hues)
    a[full] = (low + p.ratio_noise_correction * z * med_sd)[full]
    return a, abs(1.0 - p.ratio_noise_correction) * z * med_sd


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array by ``np.sort`` (vectorised; ``np.median``'s partition is several times slower)."""
    srt = np.sort(x)
    n = srt.size
    return float(srt[n // 2]) if n % 2 else float((srt[n // 2 - 1] + srt[n // 2]) / 2)


def _smooth_field(s_pix: np.ndarray, known: np.ndarray, t: np.ndarray, radius: int) -> np.ndarray:
    """Opening of the per-pixel estimates, interpolated where unknown, bounded by ``min(J)``."""
    k = 2 * radius + 1
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    # opening over the chromatic estimates: mixtures (too high) give way to a solid pixel in the window
    low = cv2.erode(s_pix, se, borderType=cv2.BORDER_REPLICATE)
    reach = np.isfinite(low)
    low = np.where(reach, low, -1e3).astype(np.float32)  # (estimates may be negative: noise, high ratio)
    opened = cv2.dilate(low, se, borderType=cv2.BORDER_REPLICATE)
    have = known & (opened > -1e2)
    opened = np.maximum(opened, 0.0)
    # achromatic pixels (paper, text) and uncovered ones: normalised Gaussian interpolation of the chromatic field
    spread = 3.0 * k  # (a wide Gaussian: on the reduced grid of :func:`_blur`)
    num = _blur(np.where(have, opened, 0.0), spread)
    den = _blur(have.astype(np.float32), spread)
    interp = np.where(den > 1e-3, num / np.maximum(den, 1e-6), 0.0)
    field = cv2.GaussianBlur(np.where(have, opened, interp).astype(np.float32), (0, 0), 1.0)
    return np.clip(np.minimum(field, t), 0.0, None)
