"""The data-driven foil detector (``extract_foil(method="auto")``, the default).

No per-texture parameter: every threshold comes from the stack itself, and
the method says how sure it is (``confidence``; ``foil_uncertain`` with an
empty mask when the evidence is weak). Hot-stamped foil is metal: where it
reflects a light towards the camera it is brighter than any Lambertian
surface with the same normal could be (body vs interface reflection [2]_),
whatever its colour, finish or level against the print.

Steps (``docs/foil.md`` has the full description):

1. **Evidence**, one pass over the frames on a grid of at most
   :data:`GRID_PX` pixels (every ``d``-th row and column of larger frames,
   the sample at the centre of each ``d x d`` block): the brightest frame
   ``a`` of each pixel is predicted from the others by a Lambertian fit [1]_,
   ``e = (I_a - max(P, 0)) / (I_a + W)`` the unexplained share (``W``: the
   90th percentile of the robust body level), ``|b|`` the shading-free level.
2. **Seeds**: Otsu's threshold [3]_ with hysteresis [4]_ on the local evidence.
3. **Region**: an iterated two-class histogram classifier on (evidence,
   level, level texture) trained on a trimap of the last mask, as GrabCut
   iterates its colour models [5]_, bounded to :data:`REACH_MM` beyond the
   seed clusters' hulls.
4. **Consistency**: glint lines on board (creases) dropped, holes a glinting
   rim encloses refilled, by Bhattacharyya overlaps [6]_ with the print.
5. **Full resolution** (``d > 1``): the outline is re-decided pixel by pixel
   in a band of two grid cells around it, from full-resolution features of
   the band only, by a classifier trained on the band's sure parts.
6. **Confidence** = ``containment x strength x (1 + separation) / 2``.

Cost: one pass over ``1/d`` of the stack's rows plus the band; linear in the
pixels (``bench foil --resolution``).

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 1980.
.. [2] S. A. Shafer, "Using color to separate reflection components", Color
   Research & Application 10(4), 1985.
.. [3] N. Otsu, "A threshold selection method from gray-level histograms",
   IEEE Trans. SMC 9(1), 1979.
.. [4] J. Canny, "A computational approach to edge detection", IEEE PAMI 8(6), 1986.
.. [5] C. Rother, V. Kolmogorov, A. Blake, "GrabCut: interactive foreground
   extraction using iterated graph cuts", SIGGRAPH 2004.
.. [6] A. Bhattacharyya, "On a measure of divergence between two statistical
   populations", Bull. Calcutta Math. Soc. 35, 1943.
"""

from __future__ import annotations

import cv2
import numpy as np

from algorithms.foil_morph import dilate, disk, erode, fill_holes, with_seeds
from algorithms.stack import ImageStack

__all__ = ["auto_foil", "MIN_CONFIDENCE", "REACH_MM", "MAX_AREA_FRACTION", "GRID_PX"]

#: smallest credible ``confidence``; below it the verdict is ``foil_uncertain``
MIN_CONFIDENCE = 0.5
#: farthest the foil reaches beyond its glints and the region they enclose (mm): the overhang of a
#: foil misaligned by 0.3 mm past an emboss shoulder whose glints sit at its middle, plus margin
REACH_MM = 0.6
#: largest credible foil share of the frame (a "foil" over most of the frame is no evidence of a foil)
MAX_AREA_FRACTION = 0.6
#: smallest mean log-likelihood ratio foil : print of a mask part beyond the glint-bounded core
#: (log 4: four times as likely foil as print)
LLR_DECISIVE = float(np.log(4.0))
#: largest evidence grid (pixels): larger frames are sampled every ``d``-th row and column, then refined
GRID_PX = 512 * 512
#: pixels per chunk of the vectorised evidence pass (bounds the temporaries to a few MB)
_CHUNK = 1 << 15


# ----------------------------------------------------------------------------- evidence


def _inv3(g: np.ndarray) -> np.ndarray:
    """Batched inverse of symmetric ``(..., 3, 3)`` matrices (adjugate; pseudo-inverse where near singular)."""
    a, b, c = g[..., 0, 0], g[..., 0, 1], g[..., 0, 2]
    d, e, f = g[..., 1, 1], g[..., 1, 2], g[..., 2, 2]
    adj = np.empty_like(g)
    adj[..., 0, 0] = d * f - e * e
    adj[..., 0, 1] = adj[..., 1, 0] = c * e - b * f
    adj[..., 0, 2] = adj[..., 2, 0] = b * e - c * d
    adj[..., 1, 1] = a * f - c * c
    adj[..., 1, 2] = adj[..., 2, 1] = b * c - a * e
    adj[..., 2, 2] = a * d - b * b
    det = a * adj[..., 0, 0] + b * adj[..., 0, 1] + c * adj[..., 0, 2]
    scale = (np.trace(g, axis1=-2, axis2=-1) / 3.0) ** 3
    ok = np.abs(det) > 1e-6 * np.maximum(scale, 1e-30)
    inv = adj / np.where(ok, det, 1.0)[..., None, None]
    if not ok.all():  # coplanar remaining lights: least-squares minimum-norm solution
        inv[~ok] = np.linalg.pinv(g[~ok])
    return inv


def _light_tables(lights, shape: tuple[int, int], block: int = 32) -> dict:
    """Light vectors and leave-one-out normal-equation inverses per cell of the frame.

    Near-field rigs: cells of ``block`` px (at least ``sqrt(h w / 4096)``),
    the vectors of each cell's centre (they vary by < 1 deg over 32 px on the
    station rigs); distant lights: one cell. ``inv[n, a]`` is
    ``(V^T V - v_a v_a^T)^-1`` of cell ``n`` without frame ``a``.
    """
    h, w = shape
    if lights.is_distant:
        rr, cc, block = np.zeros(1, int), np.zeros(1, int), max(h, w)
    else:
        block = max(block, int(np.ceil(np.sqrt(h * w / 4096.0))))
        rr, cc = np.meshgrid(np.minimum(np.arange(0, h, block) + block // 2, h - 1),
                             np.minimum(np.arange(0, w, block) + block // 2, w - 1), indexing="ij")
    v = np.asarray(lights.pixel_vectors(rr.ravel(), cc.ravel(), (h, w)), np.float64)  # (cells, k, 3)
    gram = np.einsum("nki,nkj->nij", v, v)[:, None] - v[:, :, :, None] * v[:, :, None, :]
    return {"v": v.astype(np.float32), "inv": _inv3(gram).astype(np.float32), "block": block,
            "ncol": -(-w // block), "distant": lights.is_distant}


def _evidence(f: np.ndarray, rows: np.ndarray, cols: np.ndarray, tables: dict | None, drop: int) -> tuple:
    """Brightest value, its frame, robust body level, Lambertian prediction and level of pixels ``f``.

    ``f`` is ``(k, n)`` float32 (one column per pixel at full-resolution
    ``rows``, ``cols``). The body level is the mean without the ``drop``
    brightest frames. With ``tables`` (:func:`_light_tables`) the brightest
    frame ``a`` is predicted from the others: ``b = inv_a (V^T I - v_a I_a)``,
    ``P = v_a . b``, level ``|b|``; without, ``P`` and the level are the body
    level. One compiled pass per pixel (:mod:`algorithms._foil_evidence_kernel`,
    imported here: numba loads when the auto method first runs, not with this module).
    """
    from algorithms._foil_evidence_kernel import evidence

    cell = None
    if tables is not None and not tables["distant"]:
        cell = (rows // tables["block"]) * tables["ncol"] + cols // tables["block"]
    return evidence(f, cell, tables, drop)


def _pixels(frames: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``(k, n)`` float32 grey values of full-resolution pixels ``rows``, ``cols`` (a copy)."""
    f = frames[:, rows, cols]
    return (f.mean(axis=-1, dtype=np.float32) if f.ndim == 3 else f).astype(np.float32, copy=False)


def _grid_pixels(frames: np.ndarray, d: int) -> np.ndarray:
    """``(k, n)`` float32 grey values of the grid of step ``d`` (:func:`_grid`, row-major): the same values as
    :func:`_pixels` at the grid's rows and columns, from one strided copy instead of a fancy-index gather."""
    f = frames[:, d // 2::d, d // 2::d]
    f = f.mean(axis=-1, dtype=np.float32) if f.ndim == 4 else f.astype(np.float32)  # a copy: the caller overwrites it
    return f.reshape(f.shape[0], -1)


def _evidence_at(frames: np.ndarray, rows: np.ndarray, cols: np.ndarray, tables: dict | None, drop: int,
                 f: np.ndarray | None = None) -> dict:
    """:func:`_evidence` of many pixels, in chunks of :data:`_CHUNK` (returns ``(n,)`` arrays); ``f``: their
    ``(k, n)`` grey values already gathered (:func:`_grid_pixels`; overwritten), else gathered per chunk."""
    parts = [_evidence(_pixels(frames, rows[i:i + _CHUNK], cols[i:i + _CHUNK]) if f is None else f[:, i:i + _CHUNK],
                       rows[i:i + _CHUNK], cols[i:i + _CHUNK], tables, drop) for i in range(0, rows.size, _CHUNK)]
    names = ("mx", "arg", "body", "pred", "level")
    return {nm: np.concatenate([p[j] for p in parts]) if parts else np.zeros(0, np.float32) for j, nm in enumerate(names)}


def _grid(shape: tuple[int, int], d: int) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution rows and columns of the evidence grid: the centre sample of each ``d x d`` block."""
    return np.arange(d // 2, shape[0], d), np.arange(d // 2, shape[1], d)


def _features(e: np.ndarray, level: np.ndarray, white: np.float32, r: int) -> np.ndarray:
    """``(3, h, w)`` float32 classifier features: local mean of ``e``, local mean and spread of the log level."""
    def box(a):
        return cv2.blur(a, (2 * r + 1, 2 * r + 1), borderType=cv2.BORDER_REFLECT)

    lv = np.log(np.maximum(level, 0) + np.float32(0.01) * white).astype(np.float32)
    fe, fl = box(e.astype(np.float32)), box(lv)
    sl = np.sqrt(np.maximum(box(lv * lv) - fl * fl, 0))
    return np.stack([fe, fl, sl])


def _grid_evidence(stack: ImageStack, d: int, r: int) -> dict:
    """Evidence and features on the grid of step ``d`` (one pass over ``1/d`` of the rows)."""
    frames = stack.frames
    k, h, w = frames.shape[:3]
    lambert = stack.lights is not None and k >= 4
    tables = _light_tables(stack.lights, (h, w)) if lambert else None
    rows, cols = _grid((h, w), d)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    ev = _evidence_at(frames, rr.ravel(), cc.ravel(), tables, 2 if k >= 8 else 1, f=_grid_pixels(frames, d))
    shape = (rows.size, cols.size)
    white = np.float32(max(float(np.percentile(ev["body"], 90)), 1e-6))
    pred = np.maximum(ev["pred"], 0)
    e = ((ev["mx"] - pred) / (ev["mx"] + white)).reshape(shape)
    return {"e": e, "features": _features(e, ev["level"].reshape(shape), white, r), "argmax": ev["arg"].reshape(shape),
            "lambert": lambert, "tables": tables, "white": white, "drop": 2 if k >= 8 else 1}


# ----------------------------------------------------------------------------- two-class statistics


def _otsu(values: np.ndarray, bins: int = 256) -> tuple[float, float]:
    """Otsu's threshold of ``values`` and its separability ``eta`` = between-class / total variance, in [0, 1]."""
    lo, hi = float(values.min()), float(values.max())
    if not hi > lo:
        return hi, 0.0
    hist, edges = np.histogram(values, bins=bins, range=(lo, hi))
    p = hist / hist.sum()
    c = 0.5 * (edges[1:] + edges[:-1])
    w0, m0 = np.cumsum(p), np.cumsum(p * c)
    with np.errstate(divide="ignore", invalid="ignore"):
        between = np.nan_to_num((m0[-1] * w0 - m0) ** 2 / (w0 * (1 - w0)))
    total = float((p * (c - m0[-1]) ** 2).sum())
    i = int(np.argmax(between))
    return float(edges[i + 1]), float(between[i] / total) if total > 0 else 0.0


def _quantise(x: np.ndarray, ref: np.ndarray, bins: int = 12) -> np.ndarray:
    """Joint bin index (int32, same leading shape as ``x[0]``) of features ``x`` (``(d, ...)``).

    Each feature is binned over the 0.5-99.5 % range of the ``ref`` values
    (``(d, n)``; at most 2^16 of them, evenly strided, enter the percentiles).
    """
    step = max(1, ref.shape[1] // 65536)
    idx = np.zeros(x.shape[1:], np.int32)
    for f, fr in zip(x, ref, strict=True):
        lo, hi = np.percentile(fr[::step], [0.5, 99.5]) if fr.size else (0.0, 1.0)
        idx = idx * bins + np.clip(((f - lo) * (bins / max(float(hi - lo), 1e-9))).astype(np.int32), 0, bins - 1)
    return idx


def _densities(idx_fg: np.ndarray, idx_bg: np.ndarray, dims: int, bins: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Class densities over the joint bins, smoothed by one bin (a kernel density estimate)."""
    from scipy.ndimage import gaussian_filter

    shape = (bins,) * dims
    dens = []
    for ix in (idx_fg, idx_bg):
        hst = gaussian_filter(np.bincount(ix, minlength=bins ** dims).reshape(shape).astype(np.float64), 1.0,
                              mode="nearest").ravel()
        hst += 1e-3 * hst.sum() / hst.size + 1e-12
        dens.append(hst / hst.sum())
    return dens[0], dens[1]


def _llr_table(idx: np.ndarray, fg: np.ndarray, bg: np.ndarray, dims: int) -> tuple[np.ndarray, float]:
    """Log-likelihood ratio foil : print per joint bin (equal priors) and the classes' Bhattacharyya coefficient."""
    p, q = _densities(idx[fg], idx[bg], dims)
    return np.log(p / q).astype(np.float32), float(np.sqrt(p * q).sum())


def _overlap(xa: np.ndarray, xb: np.ndarray) -> float:
    """Bhattacharyya coefficient (0 = disjoint, 1 = same) of two feature samples ``(d, na)``, ``(d, nb)``."""
    both = np.concatenate([xa, xb], axis=1)
    ia, ib = _quantise(xa, both), _quantise(xb, both)
    p, q = _densities(ia, ib, xa.shape[0])
    return float(np.sqrt(p * q).sum())


# ----------------------------------------------------------------------------- region


def _label_max(values: np.ndarray, lab: np.ndarray, n: int, where: np.ndarray) -> np.ndarray:
    """``(n,)`` maximum of ``values`` per label of ``lab`` over the ``where`` pixels (-inf for label 0 and empty labels)."""
    peak = np.full(n, -np.inf)
    np.maximum.at(peak, lab[where], values[where].astype(np.float64))
    peak[0] = -np.inf
    return peak


def _strong_components(seeds: np.ndarray, fe: np.ndarray, share: float = 0.5) -> np.ndarray:
    """The seed components whose peak evidence reaches ``share`` of the strongest one's.

    Glossy board (creases, varnish) leaves a few percent of a frame
    unexplained, metal foil tens of percent: weak evidence that is not linked
    to strong evidence is print, whatever its area.
    """
    n, lab = cv2.connectedComponents(seeds.astype(np.uint8), connectivity=8)
    if n <= 1:
        return seeds
    peak = _label_max(fe, lab, n, seeds)
    return (peak >= share * peak[1:].max())[lab]


def _coherence(arg: np.ndarray, comp: np.ndarray) -> float:
    """Share of 4-neighbour pixel pairs of ``comp`` that are brightest in the same frame.

    Smooth glossy geometry (a crease wall, an emboss rim) glints in the same
    frame over a stretch of pixels (near 1); micro-textured or holographic
    foil glints in frames that change from flake to flake (0.3-0.8).
    """
    ph, pv = comp[:, 1:] & comp[:, :-1], comp[1:] & comp[:-1]
    same = np.count_nonzero((arg[:, 1:] == arg[:, :-1]) & ph) + np.count_nonzero((arg[1:] == arg[:-1]) & pv)
    return same / max(int(ph.sum() + pv.sum()), 1)


def _distinct_components(mask: np.ndarray, x: np.ndarray, arg: np.ndarray, seeds: np.ndarray, r: int,
                         max_overlap: float = 0.5, max_coherence: float = 0.9) -> tuple[np.ndarray, int]:
    """Drop the components of ``mask`` that are glint lines on board.

    A glossy crease or varnished rule glints like foil but is board: its
    albedo level and texture (``x[1:]``: local mean and spread of the log
    level) are those of the print around it, and the component is its glints
    and nothing more. A component is kept when it has a body (at least half of
    it farther than ``2 r`` px from every seed: a mirror or satin foil glinting
    at its rim), when its glints are incoherent (:func:`_coherence` below
    ``max_coherence``: micro-texture), or when the Bhattacharyya coefficient
    of its level/texture density and that of a ring around it (``3 r + 2``
    px, other components left out) is below ``max_overlap``. The component
    holding the frame's strongest evidence is always kept (a crease is never
    the strongest glint next to a foil; without a foil the confidence
    decides). Returns the mask and the number of components dropped.
    """
    near = dilate(seeds, 2 * r)
    n, lab, st, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask, 0
    peak = _label_max(x[0], lab, n, mask)
    keep = np.ones(n, bool)
    keep[0] = False
    grow = 3 * r + 2
    h, w = mask.shape
    for i in range(1, n):  # loop over components (a handful), vectorised inside each bounding box
        x0, y0 = max(st[i, 0] - grow, 0), max(st[i, 1] - grow, 0)
        x1, y1 = min(st[i, 0] + st[i, 2] + grow, w), min(st[i, 1] + st[i, 3] + grow, h)
        comp = lab[y0:y1, x0:x1] == i
        if peak[i] >= 0.9 * peak.max() or np.count_nonzero(comp & near[y0:y1, x0:x1]) <= 0.5 * np.count_nonzero(comp):
            continue  # the strongest glints, or a body beyond its glints
        if _coherence(arg[y0:y1, x0:x1], comp) < max_coherence:
            continue  # glints that change frame from flake to flake: micro-texture, not smooth board
        ring = dilate(comp, grow) & ~mask[y0:y1, x0:x1]
        if ring.any():
            box = x[1:, y0:y1, x0:x1]
            keep[i] = _overlap(box[:, comp], box[:, ring]) < max_overlap
    return keep[lab], int(n - 1 - (keep[1:]).sum())


def _fill_distinct_holes(mask: np.ndarray, x: np.ndarray, r: int, max_overlap: float = 0.3,
                         rim_overlap: float = 0.5) -> tuple[np.ndarray, int]:
    """Fill the holes of ``mask`` that do not look like the print outside it.

    A satin or mirror foil of nearly the paper's level is found by its
    glinting rim; the classifier may give its flat inside to the print. A
    hole is filled when the Bhattacharyya coefficient of its level/texture
    density (``x[1:]``) and that of the print in a ``3 r + 2`` px ring outside
    the filled mask is below ``max_overlap`` (the paper a ring or a letter
    encloses looks like the paper outside and stays out), or below
    ``rim_overlap`` when the hole is larger than the mask itself (a foil
    found only by its glinting rim). Returns the mask and the number of holes
    filled.
    """
    filled = fill_holes(mask)
    holes = filled & ~mask
    n, lab = cv2.connectedComponents(holes.astype(np.uint8), connectivity=4)
    if n <= 1:
        return mask, 0
    outside = dilate(filled, 3 * r + 2) & ~filled
    if not outside.any():
        return mask, 0
    fill = np.zeros(n, bool)
    area = int(mask.sum())
    xo = x[1:, outside]
    for i in range(1, n):  # loop over holes (a handful)
        hole = lab == i
        limit = rim_overlap if np.count_nonzero(hole) > area else max_overlap
        fill[i] = _overlap(x[1:, hole], xo) < limit
    return mask | fill[lab], int(fill.sum())


def _trim_extensions(mask: np.ndarray, seeds: np.ndarray, x: np.ndarray, valid: np.ndarray, r: int, link_px: float,
                     min_llr: float = LLR_DECISIVE, max_overlap: float = 0.5) -> tuple[np.ndarray, int]:
    """Drop the parts of ``mask`` beyond its glint-bounded core that are not decisively foil.

    The core is the strong seeds' neighbourhood (``2 r`` px; ``seeds``: the
    local evidence above Otsu's threshold, not the weak evidence hysteresis
    links to it, which runs out over glossy board) with the holes a glinting
    rim encloses, and the convex hulls of the seed clusters (seeds within
    ``link_px`` linked: the open arcs of a 4-light rig). Outside it the mask is the classifier's extension
    (an overhang of a misaligned foil, or print of the foil's own level that
    touches its rim: checker squares, a gradient band). An extension
    component (beyond ``r`` px of the core) is kept only when its mean
    log-likelihood ratio foil : print, under the two class models of the final
    mask (sure parts: eroded by ``r`` / outside the mask dilated by ``2 r``), is
    at least ``min_llr`` (print that looks like the foil is as likely print as
    foil, and a confident mask must not claim it), and when its level/texture
    density differs from that of the print just outside it (``3 r + 2`` px
    ring; Bhattacharyya coefficient below ``max_overlap``: a gradient band
    continues across the outline the classifier drew in it). Returns the mask
    and the number of components dropped.
    """
    core = fill_holes(dilate(seeds, 2 * r)) | _seed_hulls(seeds, link_px)
    ext = mask & ~dilate(core, r)
    n, lab = cv2.connectedComponents(ext.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask, 0
    fg, bg = erode(mask, r), ~dilate(mask, 2 * r) & valid
    if not fg.any() or not bg.any():
        return mask, 0
    idx = _quantise(x, x[:, valid])
    table, _ = _llr_table(idx, fg, bg, x.shape[0])
    llr = table[idx]
    mean = np.bincount(lab.ravel(), weights=llr.ravel(), minlength=n) / np.maximum(np.bincount(lab.ravel(), minlength=n), 1)
    drop = mean < min_llr
    drop[0] = False
    grow = 3 * r + 2
    for i in np.flatnonzero(~drop)[1:]:  # loop over extensions (a handful): like the print just outside them?
        comp = lab == i
        ring = dilate(comp, grow) & ~mask & valid
        drop[i] = ring.any() and _overlap(x[1:, comp], x[1:, ring]) >= max_overlap
    return mask & ~drop[lab], int(drop.sum())


def _seed_hulls(seeds: np.ndarray, link_px: float) -> np.ndarray:
    """The convex hulls of the seed clusters (where a foil with these glints lies).

    Seeds closer than ``link_px`` belong to one cluster (the arcs a 4-light
    rig makes glint on one outline).
    """
    n, lab, st, _ = cv2.connectedComponentsWithStats(dilate(seeds, link_px).astype(np.uint8), connectivity=8)
    hulls = np.zeros(seeds.shape, np.uint8)
    for i in range(1, n):  # loop over clusters (a handful), each in its bounding box
        x0, y0, bw, bh = st[i, :4]
        rows, cols = np.nonzero((lab[y0:y0 + bh, x0:x0 + bw] == i) & seeds[y0:y0 + bh, x0:x0 + bw])
        if rows.size:
            cv2.fillConvexPoly(hulls, cv2.convexHull(np.stack([cols + x0, rows + y0], axis=1).astype(np.int32)), 1)
    return hulls > 0


def _auto_grow(x: np.ndarray, valid: np.ndarray, seeds: np.ndarray, r: int, max_iter: int,
               reach_px: float) -> tuple[np.ndarray, dict]:
    """Foil region from the seeds: iterated histogram classification with spatial regularisation.

    The first foil sample is the seeds' neighbourhood (``2 r`` px), the print
    sample everything else; later rounds train on the sure parts of the last
    mask (eroded / outside the dilated mask by ``r``), so the undecided outline
    is classified by the two models. Features are binned once (12 bins each
    over the valid pixels' 0.5-99.5 % range). Each round smooths the
    log-likelihood ratio (Gaussian, 1 px), opens by 1 px and keeps the
    components that hold seeds. The mask never reaches farther than
    ``reach_px`` beyond the convex hulls of the seed clusters
    (:func:`_seed_hulls`, seeds within ``5 reach_px`` linked), and a round that
    grows it by more than half is a
    leak into print of the foil's own appearance: the previous mask is kept.
    """
    mask = fill_holes(dilate(seeds, 2 * r))  # a glinting rim encloses its foil
    reach = dilate(_seed_hulls(seeds, 5 * reach_px), reach_px)
    idx = _quantise(x, x[:, valid])
    areas, bc, rounds = [int(mask.sum())], 1.0, 0
    for it in range(max_iter):
        fg, bg = (mask, ~mask) if it == 0 else (erode(mask, r), ~dilate(mask, r))
        fg = fg if fg.any() else mask
        if not fg.any() or not bg.any():
            break
        table, bc = _llr_table(idx, fg, bg, x.shape[0])
        new = cv2.GaussianBlur(table[idx], (0, 0), 1.0) > 0
        new = cv2.morphologyEx(new.astype(np.uint8), cv2.MORPH_OPEN, disk(1)) > 0
        new = with_seeds(new & reach, seeds, 3)
        rounds += 1
        if it > 0 and new.sum() > 1.5 * mask.sum():
            areas.append(int(new.sum()))
            break
        done = np.count_nonzero(new != mask) < 1e-4 * mask.size
        mask = new
        areas.append(int(mask.sum()))
        if done:
            break
    if mask.any():  # overlap of the two classes away from the outline (the outline mixes both by construction)
        fg, bg = erode(mask, r), ~dilate(mask, 2 * r)
        if fg.any() and bg.any():
            bc = _llr_table(idx, fg, bg, x.shape[0])[1]
    return mask, {"rounds": rounds, "areas_px": areas, "bhattacharyya": bc}


# ----------------------------------------------------------------------------- full resolution


def _upsample(grid_mask: np.ndarray, d: int, shape: tuple[int, int]) -> np.ndarray:
    """Full-resolution mask of a grid mask: each grid pixel covers its ``d x d`` block."""
    up = np.repeat(np.repeat(grid_mask, d, axis=0), d, axis=1)[:shape[0], :shape[1]]
    if up.shape != shape:
        up = np.pad(up, ((0, shape[0] - up.shape[0]), (0, shape[1] - up.shape[1])), mode="edge")
    return up


def _refine(stack: ImageStack, grid_mask: np.ndarray, d: int, ev: dict) -> tuple[np.ndarray, dict]:
    """Full-resolution outline of a grid mask (step 5 of the module docstring).

    The grid cells on either side of the outline are undecided (the outline
    lies somewhere in them); the cells one further out are sure foil
    (inside) or sure print (outside). Full-resolution evidence ``e`` and log
    level are computed for the undecided pixels and for every third row and
    column of the sure cells (only those: a band of about ``2.3 d`` px along
    the outline); a two-class histogram model on these two per-pixel
    features, trained on the sure samples, decides the undecided pixels
    (log-likelihood ratio smoothed by a 1 px Gaussian > 0, opened by 1 px).
    Returns the mask and its stats.
    """
    h, w = stack.shape
    near = dilate(grid_mask, 1) & ~erode(grid_mask, 1)
    sure = dilate(grid_mask, 2) & ~erode(grid_mask, 2) & ~near
    inside = _upsample(grid_mask, d, (h, w))
    rows_u, cols_u = np.nonzero(_upsample(near, d, (h, w)))
    sub = _upsample(sure, d, (h, w))[::3, ::3]
    rows_s, cols_s = np.nonzero(sub)
    rows_s, cols_s = rows_s * 3, cols_s * 3
    stats = {"undecided_px": int(rows_u.size), "samples_px": int(rows_s.size)}
    fg = inside[rows_s, cols_s]
    if rows_u.size == 0 or fg.all() or not fg.any():
        return inside, stats
    rows, cols = np.concatenate([rows_u, rows_s]), np.concatenate([cols_u, cols_s])
    full = _evidence_at(stack.frames, rows, cols, ev["tables"], ev["drop"])
    e = (full["mx"] - np.maximum(full["pred"], 0)) / (full["mx"] + ev["white"])
    lv = np.log(np.maximum(full["level"], 0) + np.float32(0.01) * ev["white"])
    x = np.stack([e, lv]).astype(np.float32)
    n_u = rows_u.size
    idx = _quantise(x, x[:, n_u:])
    table, _ = _llr_table(idx[n_u:], fg, ~fg, 2)
    y0, y1, x0, x1 = rows_u.min(), rows_u.max() + 1, cols_u.min(), cols_u.max() + 1
    llr = np.where(inside[y0:y1, x0:x1], np.float32(1), np.float32(-1))
    llr[rows_u - y0, cols_u - x0] = table[idx[:n_u]]
    new = cv2.GaussianBlur(llr, (0, 0), 1.0) > 0
    new = cv2.morphologyEx(new.astype(np.uint8), cv2.MORPH_OPEN, disk(1)) > 0
    mask = inside.copy()
    mask[rows_u, cols_u] = new[rows_u - y0, cols_u - x0]
    stats["changed_px"] = int(np.count_nonzero(mask[rows_u, cols_u] != inside[rows_u, cols_u]))
    return mask, stats


# ----------------------------------------------------------------------------- confidence and entry point


def _auto_confidence(fe: np.ndarray, tau: float, mask: np.ndarray, valid: np.ndarray,
                     bc: float) -> tuple[float, dict]:
    """Confidence in [0, 1] of an auto-method mask, from three scores in [0, 1].

    ``confidence = containment x strength x (1 + separation) / 2`` with
    ``separation`` = 1 - Bhattacharyya coefficient of the foil and print
    feature densities away from the outline (a satin foil of the paper's own
    level is found from its glinting rim, not its appearance: half weight);
    ``containment`` = share of the strong evidence (local evidence ``fe``
    above Otsu's threshold ``tau`` and half the frame's peak: board gloss
    stays below) inside the mask (dilated by 2 px); ``strength`` = the mask's
    peak local evidence over 0.2 (a Lambertian surface explains all but noise
    of every frame, so ``e`` stays near 0 on print; a metal glint leaves most
    of its frame unexplained).
    """
    area = int(mask.sum())
    n_valid = int(valid.sum())
    if area == 0 or area == n_valid:
        return 0.0, {"separation": 0.0, "containment": 0.0, "strength": 0.0,
                     "area_fraction": area / max(n_valid, 1)}
    strong = valid & (fe >= max(tau, 0.5 * float(fe[valid].max())))
    parts = {
        "separation": max(0.0, 1.0 - bc),
        "containment": float((strong & dilate(mask, 2)).sum() / max(strong.sum(), 1)),
        "strength": float(np.clip(fe[mask].max() / 0.2, 0, 1)),
    }
    conf = parts["containment"] * parts["strength"] * 0.5 * (1.0 + parts["separation"])
    parts["area_fraction"] = area / n_valid
    return conf, {k: round(v, 4) for k, v in parts.items()}


def _check(stack: ImageStack, radius_px, max_iter, min_confidence, decimate) -> int:
    """Validate the parameters; return the grid step ``d``."""
    if not isinstance(stack, ImageStack):
        raise TypeError(f"expected an ImageStack, got {type(stack).__name__}")
    if stack.k < 3:
        raise ValueError(f"the auto method needs >= 3 frames, got {stack.k}")
    if not (isinstance(radius_px, (int, np.integer)) and 1 <= radius_px <= 16):
        raise ValueError(f"radius_px must be an integer in [1, 16], got {radius_px!r}")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    if not 0 <= min_confidence <= 1:
        raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
    h, w = stack.shape
    if decimate is None:
        return max(1, int(np.ceil(np.sqrt(h * w / GRID_PX) - 1e-9)))
    if not (isinstance(decimate, (int, np.integer)) and 1 <= decimate <= min(h, w) // 16):
        raise ValueError(f"decimate must be an integer in [1, {max(1, min(h, w) // 16)}] (frames {h} x {w}), "
                         f"got {decimate!r}")
    return int(decimate)


def auto_foil(stack: ImageStack, normals=None, *, radius_px: int = 1, max_iter: int = 6,
              min_confidence: float = MIN_CONFIDENCE, decimate: int | None = None) -> tuple[np.ndarray, dict]:
    """Foil mask and stats of the auto method (module docstring); ``normals`` is not used.

    Parameters
    ----------
    radius_px : int
        Radius of the local feature windows, grid pixels (1: 3 x 3).
    max_iter : int
        Most rounds of the region classifier.
    min_confidence : float
        Below it the verdict is ``foil_uncertain`` and the mask empty.
    decimate : int, optional
        Grid step ``d`` of the evidence pass (default: the smallest with at
        most :data:`GRID_PX` grid pixels; 1 up to 512 x 512). A cost knob,
        not a texture parameter: the outline is refined at full resolution.
    """
    d = _check(stack, radius_px, max_iter, min_confidence, decimate)
    ev = _grid_evidence(stack, d, radius_px)
    x = ev["features"]
    fe = x[0]
    valid = np.ones(fe.shape, bool) if stack.mask is None else stack.mask[d // 2::d, d // 2::d]
    tau, eta = _otsu(fe[valid])
    med = float(np.median(fe[valid]))
    weak = med + 6.0 * 1.4826 * float(np.median(np.abs(fe[valid] - med)))  # the print's own spread (noise, gloss)
    seeds = with_seeds((fe > min(weak, tau)) & valid, (fe > tau) & valid)  # hysteresis: weak evidence linked to strong
    seeds = _strong_components(seeds, fe)
    ps = stack.pixel_size_mm
    reach = max(2 * radius_px + 1, REACH_MM / (ps * d) if ps else 10.0 / d)
    mask, grow = _auto_grow(x, valid, seeds, radius_px, max_iter, reach) if seeds.any() else (np.zeros(fe.shape, bool), {})
    mask, dropped = _distinct_components(mask & valid, x, ev["argmax"], seeds, radius_px)
    mask, filled = _fill_distinct_holes(mask, x, radius_px)
    mask &= valid
    mask, trimmed = _trim_extensions(mask, seeds & (fe > tau), x, valid, radius_px, 5 * reach) if mask.any() else (mask, 0)
    grow.update(components_dropped=dropped, holes_filled=filled, extensions_dropped=trimmed)
    conf, parts = _auto_confidence(fe, tau, mask, valid, grow.get("bhattacharyya", 1.0))
    if d > 1 and mask.any():
        mask, grow["refine"] = _refine(stack, mask, d, ev)
    stats = {"lambert_fit": ev["lambert"], "grid_step": d, "evidence_threshold": tau, "evidence_weak_threshold": weak,
             "otsu_eta": eta, "seed_px": int(seeds.sum()), **grow, **parts, "confidence": conf,
             "candidate_area_px": int(mask.sum()),
             "params": {"radius_px": radius_px, "max_iter": max_iter, "min_confidence": min_confidence, "decimate": d}}
    return _verdict(mask, stats, conf, parts, min_confidence)


def _verdict(mask: np.ndarray, stats: dict, conf: float, parts: dict, min_confidence: float) -> tuple[np.ndarray, dict]:
    """``foil`` or ``foil_uncertain`` (empty mask, the candidate kept in ``stats["candidate"]``)."""
    reasons = []
    if parts["area_fraction"] > MAX_AREA_FRACTION:
        reasons.append(f"candidate foil covers {parts['area_fraction']:.0%} of the frame (> {MAX_AREA_FRACTION:.0%})")
    if conf < min_confidence:
        reasons.append(f"weak evidence: confidence {conf:.2f} < {min_confidence:.2f}")
    if not mask.any():
        reasons.append("no specular evidence")
    stats["verdict"] = "foil_uncertain" if reasons else "foil"
    if reasons:
        stats["reason"] = "; ".join(dict.fromkeys(reasons))
        stats["candidate"] = mask  # kept off the report (extract_foil moves it to FoilResult.candidate)
        mask = np.zeros(mask.shape, bool)
    return mask, stats
