"""Embossed-foil extraction from a photometric stack, and foil-to-emboss misalignment.

Three extraction methods share one result type (:class:`FoilResult`):

``method="auto"`` (default)
    Data-driven, no per-texture parameter, with a ``confidence`` and a
    ``foil_uncertain`` verdict (empty mask) when the evidence is weak: the
    share of each pixel's brightest observation that no Lambertian surface
    explains, seeds, an iterated two-class region classifier, consistency
    checks, a full-resolution outline; see :mod:`algorithms.foil_auto` (its
    references) and ``docs/foil.md``.

``method="seed"``
    The seed report's method (section 4.2.2), faithfully and with its numbers
    as parameters: per image grey + min-max normalisation to 0-255, keep the
    brightest 1 % (``percentile`` 99, taken over the whole stack as the
    report's snippet does); find the light's own hotspot per image (95 %
    threshold, Gaussian high-pass, 15 x 15 opening, inverted 90 % threshold,
    keep what is unique to that image, opening, circular blob detection) and
    blank the half-plane on the hotspot's side of the line through the image
    centre perpendicular to centre -> hotspot; drop the background that is
    bright in every image; combine; outline by Gaussian low-pass, dilation and
    threshold, and fill the outlines.
``method="stack"``
    Ours, from per-pixel statistics across the whole stack. Hot-stamped foil
    is a mirror: a pixel of foil on the emboss shoulder glints in the one or
    two frames whose half vector matches its normal and is dark (low diffuse
    albedo) in all others, while printed paper varies smoothly with the light.
    1. *glints*: ``G = (max - D) / D`` with ``D`` the mean of the frames
       without the brightest one(s) (a robust diffuse level; the median would
       cost a partition); ``G > glint_ratio`` and ``max`` bright;
    2. *light geometry*: a glint in frame ``j`` must sit where the normal is
       within ``geometry_tol_deg`` of the half vector of light ``j`` (mirror
       reflection to the camera). ``geometry="refit"`` (default) re-solves the
       normal of each glinting pixel from its non-glinting frames, because a
       normal map solved with every frame is pulled towards the glinting light
       (about 40 deg on the renders); ``"normals"`` uses the given ``normals``;
       ``"off"`` skips the check;
    3. *foil region*: pixels whose diffuse level is that of the glinting
       foil (``D < dark_factor x`` the glints' median ``D``), opened to cut thin
       print rules, connected components that hold glints, closed and with
       holes filled. The 4-light rigs give few glints per outline, but one glint
       per connected foil piece is enough (the report's method failed there,
       section 5.4.2).
    Memory: a few ``(h, w)`` float32 planes besides the stack; one pass over
    the frames.

:func:`foil_misalignment` measures the shift of the foil against the
embossing it should sit on (seed report 6.2): the outline of the foil is
chamfer-matched against the emboss edge (from a height map, normals or an
emboss mask), sub-pixel by a parabola through the best shift. ``dx`` is to
the right, ``dy`` **up** (towards the top image row), both foil minus emboss.

References
----------
.. [1] Seed report (``shared/seeds/000_bb9ecc6efa7d6420.txt``), sections 4.2.2,
   5.4.2 and 6.2.
.. [2] H. G. Barrow, J. M. Tenenbaum, R. C. Bolles, H. C. Wolf, "Parametric
   correspondence and chamfer matching", IJCAI 1977.
.. [3] :mod:`algorithms.foil_auto` for the references of the auto method.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

from algorithms.foil_auto import auto_foil
from algorithms.foil_morph import disk as _disk
from algorithms.foil_morph import fill_holes as _fill_holes
from algorithms.foil_subpixel import outline_coverage
from algorithms.normals._common import BlockPool
from algorithms.normals._linalg import solve_sym3_planar
from algorithms.normals.l2 import _near_a, _near_b, _near_matrices
from algorithms.stack import ImageStack

__all__ = [
    "FoilResult",
    "FrameStats",
    "Misalignment",
    "extract_foil",
    "foil_misalignment",
    "foil_overlay",
    "emboss_edges",
    "iou",
    "FOIL_METHODS",
]

FOIL_METHODS = ("auto", "seed", "stack")
#: threads of the ``stack`` method's passes over the frames (row bands; numpy releases the GIL)
FOIL_WORKERS = min(os.cpu_count() or 1, 4)
#: most pixels (evenly strided) that enter the ``stack`` method's frame-wide percentiles of the diffuse level
PERCENTILE_SAMPLES = 200_000


@dataclass
class FoilResult:
    """Extracted foil.

    Attributes
    ----------
    mask : (h, w) bool
    area_px : int
    area_mm2 : float or None
        ``area_px * pixel_size_mm**2`` when the stack knows its pixel size.
    contours : list of (n, 2) int arrays
        Outer outlines, ``(x, y)`` = (column, row) image coordinates (OpenCV order).
    stats : dict
        Method, parameters used, intermediate counts, timings (s).
    confidence : float or None
        How sure the method is that ``mask`` is the foil, in [0, 1]
        (``auto`` only; None for ``stack`` and ``seed``, which cannot tell).
    verdict : {"foil", "foil_uncertain", "no_foil"}
        ``foil_uncertain``: the evidence is too weak (or the candidate covers
        most of the frame) and ``mask`` is empty; ``no_foil`` (``stack`` and
        ``seed``): nothing was found.
    reason : str or None
        Why the verdict is ``foil_uncertain``.
    candidate : (h, w) bool or None
        With ``foil_uncertain``: the mask the method would have given (for
        display and diagnosis only; never measured).
    coverage : (h, w) float32 or None
        Sub-pixel foil coverage (:func:`algorithms.foil_subpixel.outline_coverage`):
        1 inside, 0 outside, the unmixed foil share on the outline pixels;
        what :func:`foil_misalignment` should be given. None with an empty mask.
    support : (h, w) float32 or None
        :func:`algorithms.foil_subpixel.outline_support`: 0 at the outline pixels
        whose two sides have the same body level (nothing in the frames locates
        the edge there), 1 elsewhere; pass it to :func:`foil_misalignment`
        (``support=``). None with an empty mask.
    """

    mask: np.ndarray
    area_px: int
    area_mm2: float | None
    contours: list
    stats: dict = field(default_factory=dict)
    confidence: float | None = None
    verdict: str = "foil"
    reason: str | None = None
    candidate: np.ndarray | None = None
    coverage: np.ndarray | None = None
    support: np.ndarray | None = None

    @property
    def uncertain(self) -> bool:
        """True when the verdict is ``foil_uncertain``."""
        return self.verdict == "foil_uncertain"


@dataclass
class Misalignment:
    """Shift of the foil against the embossing (foil minus emboss).

    Attributes
    ----------
    dx_mm, dy_mm : float or None
        x right, y **up**; None without a pixel size.
    magnitude_mm : float or None
    angle_deg : float
        Direction of the shift, counter-clockwise from +x (y up), in (-180, 180].
    confidence : float
        Share of foil outline points within 1.5 px of an emboss edge after the
        shift and the uniform offset, in [0, 1] (0: nothing to measure).
    dx_px, dy_px : float
        The same shift in pixels (x right, y up).
    uncertain : bool
        True when the match is not trustworthy (nothing to match, best shift
        on the search border, a second match nearly as good, or edges of one
        direction only); ``reason`` says which.
    reason : str or None
    offset_px : float
        Uniform offset of the foil outline outside the emboss outline (px; < 0:
        inside) that the match removed before the shift: what moves every
        outline point alike (a glint-widened mask, the relief of integrated
        normals 2-3 px inside a shoulder) and is no misalignment.
    stderr_px, stderr_mm : float, float or None
        Standard error of the shift (the larger axis), from a jackknife over
        the outline's directions (:func:`_sector_stderr`): how much the shift
        depends on which part of the outline it rests on. A bias of the
        outline that differs between the sides of the foil shows here.
    """

    dx_mm: float | None
    dy_mm: float | None
    magnitude_mm: float | None
    angle_deg: float
    confidence: float
    dx_px: float
    dy_px: float
    uncertain: bool = False
    reason: str | None = None
    offset_px: float = 0.0
    stderr_px: float = 0.0
    stderr_mm: float | None = None

    def to_dict(self) -> dict:
        r = lambda v: None if v is None else round(float(v), 4)  # noqa: E731
        return {
            "dx_mm": r(self.dx_mm), "dy_mm": r(self.dy_mm), "magnitude_mm": r(self.magnitude_mm),
            "angle_deg": round(float(self.angle_deg), 2), "confidence": round(float(self.confidence), 3),
            "dx_px": round(float(self.dx_px), 3), "dy_px": round(float(self.dy_px), 3),
            "uncertain": bool(self.uncertain), "reason": self.reason, "offset_px": round(float(self.offset_px), 3),
            "stderr_px": round(float(self.stderr_px), 3), "stderr_mm": r(self.stderr_mm),
        }


# ----------------------------------------------------------------------------- helpers


def _grey_frames(stack: ImageStack) -> np.ndarray:
    if not isinstance(stack, ImageStack):
        raise TypeError(f"expected an ImageStack, got {type(stack).__name__}")
    return stack.grey()


def _finish(mask: np.ndarray, stack: ImageStack, stats: dict, t0: float) -> FoilResult:
    mask = np.ascontiguousarray(mask, dtype=bool)
    if stack.mask is not None:
        mask &= stack.mask
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    area = int(mask.sum())
    ps = stack.pixel_size_mm
    candidate = stats.pop("candidate", None)
    coverage, support = outline_coverage(stack.frames, mask, support=True) if area else (None, None)
    stats["seconds"] = time.perf_counter() - t0
    return FoilResult(mask, area, None if ps is None else area * ps * ps, [c.reshape(-1, 2) for c in cs], stats,
                      stats.get("confidence"), stats["verdict"], stats.get("reason"), candidate, coverage, support)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b) / union)


# ----------------------------------------------------------------------------- the seed report's method


def _seed(stack: ImageStack, *, percentile: float = 99.0, light_percentile: float = 95.0,
          highpass_ksize: int = 15, open_ksize: int = 15, blob_percentile: float = 90.0,
          min_circularity: float = 0.01, remove_hotspots: bool = True,
          contour_blur: int = 5, contour_dilate: int = 5, contour_threshold: int = 10,
          fill_contours: bool = True) -> tuple[np.ndarray, dict]:
    frames = _grey_frames(stack)
    k, h, w = frames.shape
    # 4.2.2.1: grey, normalise 0-255 per image, keep the brightest (percentile over the whole stack, as in the snippet)
    lo = frames.reshape(k, -1).min(axis=1)[:, None, None]
    hi = frames.reshape(k, -1).max(axis=1)[:, None, None]
    norm = ((frames - lo) * (255.0 / np.maximum(hi - lo, 1e-12))).astype(np.uint8)
    thr = np.percentile(norm, percentile)
    bright = norm >= thr
    bright &= norm > 0  # `image[image < p] = 0; image[image != 0] = 255`
    # 4.2.2.2: the light's own hotspot per image
    kernel = np.ones((open_ksize, open_ksize), np.uint8)
    blobs = np.empty((k, h, w), np.uint8)
    for i in range(k):  # per image, each step vectorised
        im = np.where(norm[i] >= np.percentile(norm[i], light_percentile), 255, 0).astype(np.uint8)
        im = im & (norm[i] > 0).astype(np.uint8) * 255
        # Gaussian high-pass (the report's `highpass(light, 15)`: image minus its Gaussian blur, offset to mid-grey)
        hp = np.clip(im.astype(np.int16) - cv2.GaussianBlur(im, (highpass_ksize, highpass_ksize), 0) + 127, 0, 255)
        hp = cv2.morphologyEx(hp.astype(np.uint8), cv2.MORPH_OPEN, kernel)
        _, blobs[i] = cv2.threshold(hp, float(np.percentile(hp, blob_percentile)), 255, cv2.THRESH_BINARY_INV)
    # keep what is unique to each image: `tempImage[tempImage == im1] = 255` over the others
    dark = blobs == 0
    n_dark = dark.sum(axis=0)
    params = cv2.SimpleBlobDetector_Params()
    params.filterByCircularity = True
    params.minCircularity = float(min_circularity)
    detector = cv2.SimpleBlobDetector_create(params)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    hotspots = []
    cleaned = bright.copy()
    for i in range(k):
        unique = np.where(dark[i] & (n_dark == 1), 0, 255).astype(np.uint8)
        unique = cv2.morphologyEx(unique, cv2.MORPH_OPEN, kernel)
        pts = [kp.pt for kp in detector.detect(unique)] if remove_hotspots else []
        hotspots.append([(float(x), float(y)) for x, y in pts])
        for x, y in pts:  # removeBlobs: blank the half-plane on the hotspot's side of the centre line
            if (x - cx) ** 2 + (y - cy) ** 2 < 1.0:
                continue
            cleaned[i] &= (xx - cx) * (x - cx) + (yy - cy) * (y - cy) <= 0
    # 4.2.2.3: background bright in every image, combine
    background = bright.all(axis=0)
    final = cleaned.any(axis=0) & ~background
    # outline: Gaussian low-pass, dilation, threshold (and fill what the outlines enclose)
    img = final.astype(np.uint8) * 255
    if contour_blur > 1:
        img = cv2.GaussianBlur(img, (contour_blur | 1, contour_blur | 1), 0)
    if contour_dilate > 1:
        img = cv2.dilate(img, np.ones((contour_dilate, contour_dilate), np.uint8))
    mask = img > contour_threshold
    if fill_contours:
        mask = _fill_holes(mask)
    stats = {"threshold_255": float(thr), "hotspots": hotspots, "bright_px": int(final.sum()),
             "params": {"percentile": percentile, "light_percentile": light_percentile,
                        "highpass_ksize": highpass_ksize, "open_ksize": open_ksize,
                        "blob_percentile": blob_percentile, "min_circularity": min_circularity}}
    return mask, stats


# ----------------------------------------------------------------------------- our stack method


def _row_bands(h: int, rows: int, workers: int) -> list[tuple[int, int]]:
    """Split ``h`` rows into at most ``workers`` bands of whole blocks of ``rows`` rows (one per thread)."""
    blocks = -(-h // rows)
    n = max(1, min(workers, blocks))
    edges = [min(h, (blocks * i // n) * rows) for i in range(n + 1)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _on_bands(fn, bands: list[tuple[int, int]]) -> list:
    """``fn(r0, r1)`` for every row band, on a thread each when there are several (numpy's array loops
    release the GIL, so the bands use the cores in parallel); results in band order."""
    if len(bands) == 1:
        return [fn(*bands[0])]
    with ThreadPoolExecutor(max_workers=len(bands)) as pool:
        return list(pool.map(lambda b: fn(*b), bands))


def _frame_stats_band(frames: np.ndarray, drop: int, mx: np.ndarray, rest: np.ndarray, r0: int, r1: int,
                      rows: int) -> None:
    """:func:`_frame_stats` of the rows ``r0:r1`` into ``mx`` and ``rest``, blocks of ``rows`` rows."""
    k, _, w = frames.shape
    t = np.empty((rows, w), np.float32)
    second = np.empty((rows, w), np.float32)
    for b0 in range(r0, r1, rows):  # loop over row blocks and frames, vectorised over pixels
        b1 = min(r1, b0 + rows)
        blk, top, tot = frames[:, b0:b1], mx[b0:b1], rest[b0:b1]
        np.sum(blk, axis=0, dtype=np.float32, out=tot)
        np.copyto(top, blk[0])
        if drop == 2:
            sec, tt = second[:b1 - b0], t[:b1 - b0]
            sec.fill(-np.inf)
        for j in range(1, k):
            if drop == 2:  # the second largest: max(second, min(top, f)), before top takes f
                np.minimum(top, blk[j], out=tt)
                np.maximum(sec, tt, out=sec)
            np.maximum(top, blk[j], out=top)
        tot -= top
        if drop == 2:
            tot -= sec
        tot *= np.float32(1.0 / (k - drop))


class FrameStats:
    """Running :func:`_frame_stats` of frames added one at a time (as a capture lands them).

    ``acc = FrameStats(k, (h, w)); acc.add(frame)`` for the ``k`` grey frames in
    order, then ``mx, diffuse = acc.result()``: the per-pixel maximum and the mean
    without the ``drop`` largest values (``drop`` 2 with ``k >= 8`` frames, else
    1, as the ``stack`` method uses), bit-identical to :func:`_frame_stats` of
    the stacked frames (the same float32 operations in the same order). Hand the
    result to ``extract_foil(stack, method="stack", frame_stats=(mx, diffuse))``.
    Colour frames must be made grey first (``ImageStack.grey``: the channel mean).
    Memory: three or four ``(h, w)`` float32 planes.
    """

    def __init__(self, k: int, shape: tuple[int, int]):
        if k < 3:
            raise ValueError(f"the stack method needs >= 3 frames, got {k}")
        self.k, self.shape, self.n = int(k), (int(shape[0]), int(shape[1])), 0
        self.drop = 2 if k >= 8 else 1
        self._top = np.empty(self.shape, np.float32)
        self._sum = np.empty(self.shape, np.float32)
        self._second = np.full(self.shape, -np.inf, np.float32) if self.drop == 2 else None
        self._t = np.empty(self.shape, np.float32) if self.drop == 2 else None

    def add(self, frame: np.ndarray) -> None:
        """Add the next ``(h, w)`` grey frame (any real dtype; taken as float32)."""
        f = np.asarray(frame)
        if f.shape != self.shape:
            raise ValueError(f"frame is {f.shape}, expected {self.shape}")
        if self.n >= self.k:
            raise ValueError(f"all {self.k} frames were added already")
        f = f.astype(np.float32, copy=False)
        if self.n == 0:
            np.copyto(self._top, f)
            np.copyto(self._sum, f)
        else:
            self._sum += f
            if self.drop == 2:  # the second largest: max(second, min(top, f)), before top takes f
                np.minimum(self._top, f, out=self._t)
                np.maximum(self._second, self._t, out=self._second)
            np.maximum(self._top, f, out=self._top)
        self.n += 1

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """``(max, mean without the drop largest)``, ``(h, w)`` float32 each, once all ``k`` frames are in."""
        if self.n != self.k:
            raise ValueError(f"{self.n} of {self.k} frames added")
        rest = self._sum - self._top
        if self.drop == 2:
            rest -= self._second
        rest *= np.float32(1.0 / (self.k - self.drop))
        return self._top, rest


def _frame_stats(frames: np.ndarray, drop: int, pixels_per_chunk: int = 1 << 16,
                 workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(max, mean without the drop largest)`` per pixel, one pass over the frames (``drop`` 1 or 2).

    Blocks of about ``pixels_per_chunk`` pixels (whole rows) keep the working
    planes in cache; every operation writes in place: per frame one maximum
    (and one minimum and maximum for the second largest), the sum by one
    reduction per block. The brightest frame's index is only needed at the
    glints, where :func:`_stack` takes it from the gathered values. The rows
    are split into ``workers`` bands (default :data:`FOIL_WORKERS`), one thread
    each; the result does not depend on the split.
    """
    if drop not in (1, 2):
        raise ValueError(f"drop must be 1 or 2, got {drop}")
    k, h, w = frames.shape
    mx = np.empty((h, w), np.float32)
    rest = np.empty((h, w), np.float32)
    rows = max(1, pixels_per_chunk // max(w, 1))
    bands = _row_bands(h, rows, FOIL_WORKERS if workers is None else workers)
    _on_bands(lambda r0, r1: _frame_stats_band(frames, drop, mx, rest, r0, r1, rows), bands)
    return mx, rest


def _near_glints(vals: np.ndarray, rows: np.ndarray, cols: np.ndarray, near: tuple, j: np.ndarray,
                 wts: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray]:
    """The refit normals and the brightest light's vectors of a batch of glints under near-field lights,
    from the rig's plane geometry instead of per-pixel light vectors (:func:`_glint_normals`).

    With ``l_j = s_j e_j (q_j - p)`` on the flat part (``p = (x, y, 0)`` mm, x right, y up, z to the
    camera; ``e_j = |q_j - p|^-3 cos^mu``, mm^-3, :meth:`~algorithms.lights.PlaneGeometry.factors`),
    ``b = sum_j w i l`` and ``A = sum_j w l l^T`` are two small float32 products with the rig's
    ``(4, k)`` and ``(10, k)`` matrices (:func:`algorithms.normals.l2._near_matrices`, as the l2
    near-field solver), and the ``3 x 3`` systems are solved in closed form.

    Parameters
    ----------
    vals : (k, n) float32
        The glints' grey values, one row per frame.
    rows, cols : (n,) int
        Pixel rows and columns (row 0 at the top).
    near : tuple
        ``(geo, bm, am)``: ``lights.plane_geometry((h, w))`` and its ``_near_matrices``.
    j : (n,) int
        Index of each glint's brightest frame.
    wts : (k, n) bool or None
        The frames each glint's refit uses (``geometry="refit"``); None: no refit, the light vectors only.

    Returns
    -------
    nn : (3, n) float32 or None
        Refit normals (unnormalised; zero where the system is singular), None without ``wts``.
    l : (3, n) float32
        Scaled vector of each glint's brightest light ``s e (q - p)`` (unitless, ~ the light's intensity).
    """
    geo, bm, am = near
    e = geo.factors(rows, cols)  # (k, n) float32, mm^-3
    x, y = geo.x[cols], geo.y[rows]
    nn = None
    if wts is not None:
        we = e * wts
        b = _near_b(bm @ (we * vals), x, y)  # sum_j w i l
        a = _near_a(am @ (we * e), x, y)  # sum_j w l l^T, upper triangle
        for i in (0, 3, 5):  # the explicit path's 1e-9 ridge
            a[i] = a[i] + np.float32(1e-9)
        nn, _ = solve_sym3_planar(np.stack(a), b)
    qj = geo.q[j]  # (n, 3) mm
    l = np.stack([qj[:, 0] - x, qj[:, 1] - y, qj[:, 2]]) * (geo.scale[j] * e[j, np.arange(rows.size)])
    return nn, l


def _glint_normals(frames: np.ndarray, diffuse: np.ndarray, rows: np.ndarray, cols: np.ndarray, lights,
                   normals, geometry: str, glint_ratio: float, tol_deg: float, near: tuple | None = None) -> np.ndarray:
    """``(n,)`` bool: the glints at ``rows, cols`` whose normal lies within ``tol_deg`` (degrees) of the half
    vector of their brightest light (see :func:`_glint_geometry`).

    ``near``: ``(geo, bm, am)`` of near-field lights (:func:`_near_glints`: the normal equations from
    the plane geometry, float32); None: the explicit per-pixel ``(n, k, 3)`` float64 light vectors
    (``lights.pixel_vectors``), the path of distant lights.
    """
    h, w = frames.shape[1:]
    vals = frames[:, rows, cols]  # (k, n) float32, one gather of the stack at the glints
    j = np.argmax(vals, axis=0)
    refit = geometry != "normals"
    wts = None
    if refit:
        d = diffuse[rows, cols][None]
        wts = (vals < np.float32(1.0 + glint_ratio) * d) & (vals > np.float32(0.05) * d)  # (k, n)
    if near is not None:
        nn, l = _near_glints(vals, rows, cols, near, j, wts)
        nn, l = (None if nn is None else nn.T), l.T
    else:
        lv = np.asarray(lights.pixel_vectors(rows, cols, (h, w)), dtype=np.float64)  # (n, k, 3)
        if refit:
            wl = lv * wts.T[..., None]  # (n, k, 3)
            m3 = np.matmul(wl.transpose(0, 2, 1), lv) + 1e-9 * np.eye(3)
            b3 = np.matmul(vals.T.astype(np.float64)[:, None, :], wl)[:, 0]
            nn = np.linalg.solve(m3, b3[..., None])[..., 0]
        l = lv[np.arange(rows.size), j]
    if not refit:
        nn = np.asarray(normals, dtype=np.float64)[rows, cols]
    nn = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
    l = l / np.maximum(np.linalg.norm(l, axis=1, keepdims=True), 1e-12)
    half = l + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    return np.einsum("nc,nc->n", nn, half) >= np.cos(np.radians(tol_deg))


def _glint_geometry(frames: np.ndarray, diffuse: np.ndarray, glint: np.ndarray, lights, normals, geometry: str,
                    glint_ratio: float, tol_deg: float, points: tuple[np.ndarray, np.ndarray] | None = None,
                    workers: int | None = None, near_field: bool = True) -> np.ndarray:
    """Drop (in place, from ``glint``) the glints whose normal is not within ``tol_deg`` of the half vector
    of their brightest light (step 3 of the ``stack`` method); return the ``(n,)`` bool of the glints kept,
    in the order of ``points``.

    ``geometry="refit"``: the normal of a glinting pixel from its other frames, per-pixel 3 x 3
    weighted normal equations with the rig's light vectors (a normal map solved with
    every frame is pulled towards the glinting light: ~40 deg on the renders); ``"normals"``:
    the given ``(h, w, 3)`` map. The brightest frame is the first maximum of the pixel's values.
    Near-field lights build the equations from their plane geometry (:func:`_near_glints`, float32
    sgemms), distant lights from their per-pixel vectors; ``near_field=False`` forces the per-pixel
    vectors for near-field lights too (the explicit reference of the tests).
    ``points``: the glints' ``(rows, cols)`` when the caller has them (else ``np.nonzero(glint)``).
    Batches of glints go to ``workers`` threads (default :data:`FOIL_WORKERS`), BLAS limited to one
    thread meanwhile (:class:`~algorithms.normals._common.BlockPool`: the batches' products are small).
    """
    k, h, w = frames.shape
    if geometry == "normals" and np.shape(normals) != (h, w, 3):
        raise ValueError(f"normals must be (h, w, 3) = {(h, w, 3)}, got {np.shape(normals)}")
    rows, cols = np.nonzero(glint) if points is None else points
    if not rows.size:
        return np.zeros(0, bool)
    near = None
    if near_field and not lights.is_distant:
        geo = lights.plane_geometry((h, w))
        near = (geo, *_near_matrices(geo))
    batch = 1 << 14  # glints per batch: the explicit path's (n, k, 3) float64 light vectors stay a few MB
    starts = range(0, rows.size, batch)

    def run(i0: int) -> np.ndarray:
        sl = slice(i0, i0 + batch)
        return _glint_normals(frames, diffuse, rows[sl], cols[sl], lights, normals, geometry, glint_ratio, tol_deg,
                              near)

    with BlockPool(min(FOIL_WORKERS if workers is None else workers, len(starts))) as pool:
        ok = np.concatenate(list(pool.imap(run, starts)))
    glint[rows[~ok], cols[~ok]] = False
    return ok


def _glint_candidates(mx: np.ndarray, diffuse: np.ndarray, floor: np.float32, ratio: float, level: float,
                      valid: np.ndarray | None, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 2 of the ``stack`` method in threaded row bands: ``glint = (max - D) > ratio max(D, floor)`` and
    ``max > level`` (``(max - D) / max(D, floor) > ratio`` without the division), within ``valid``;
    returns the ``(h, w)`` bool plane and its pixels' rows and columns (row-major order)."""
    h = mx.shape[0]
    glint = np.empty(mx.shape, bool)
    ratio32, level32 = np.float32(ratio), np.float32(level)

    def band(r0: int, r1: int) -> tuple[np.ndarray, np.ndarray]:
        m, d, g = mx[r0:r1], diffuse[r0:r1], glint[r0:r1]
        t = np.maximum(d, floor)
        t *= ratio32
        t += d
        np.greater(m, t, out=g)  # max - D > ratio max(D, floor)
        g &= m > level32
        if valid is not None:
            g &= valid[r0:r1]
        r, c = np.nonzero(g)
        return r + r0, c

    parts = _on_bands(band, _row_bands(h, rows, FOIL_WORKERS))
    return glint, np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _stack(stack: ImageStack, normals=None, *, glint_ratio: float = 3.0, glint_level: float = 0.5,
           geometry: str = "refit", geometry_tol_deg: float = 20.0, dark_factor: float = 1.6, open_px: int = 2,
           close_px: int = 1, min_glints: int = 3, frame_stats: tuple | None = None) -> tuple[np.ndarray, dict]:
    frames = _grey_frames(stack)
    k, h, w = frames.shape
    if k < 3:
        raise ValueError(f"the stack method needs >= 3 frames, got {k}")
    drop = 2 if k >= 8 else 1
    rows = max(1, (1 << 16) // max(w, 1))  # rows per block of the banded passes
    if frame_stats is None:
        mx, diffuse = _frame_stats(frames, drop, rows * w)
    else:  # FrameStats' result, accumulated as the frames landed
        mx, diffuse = (np.asarray(a, np.float32) for a in frame_stats)
        if mx.shape != (h, w) or diffuse.shape != (h, w):
            raise ValueError(f"frame_stats must be two (h, w) = {(h, w)} planes, got {mx.shape} and {diffuse.shape}")
    # one selection for both, on at most PERCENTILE_SAMPLES evenly strided pixels (every pixel up to 0.2 MP: the
    # matrix and the tests; a 5 MP frame's full selection cost 0.1 CPU-s, its 1 / 26 sample moves p90 by < 0.1 %)
    flat = diffuse.reshape(-1)
    p50, p90 = (float(v) for v in np.percentile(flat[:: flat.size // PERCENTILE_SAMPLES + 1], [50, 90]))
    floor = np.float32(max(p50, 1e-6) * 0.02)
    level = glint_level * p90  # "bright": relative to well-lit paper
    glint, g_rows, g_cols = _glint_candidates(mx, diffuse, floor, glint_ratio, level, stack.mask, rows)
    del mx
    n_raw = int(g_rows.size)
    n_geom_rejected = 0
    if geometry not in ("refit", "normals", "off"):
        raise ValueError(f"geometry must be 'refit', 'normals' or 'off', got {geometry!r}")
    if geometry == "normals" and normals is None:
        raise ValueError("geometry='normals' needs a normal map")
    if geometry != "off" and stack.lights is not None and n_raw:
        ok = _glint_geometry(frames, diffuse, glint, stack.lights, normals, geometry, glint_ratio, geometry_tol_deg,
                             points=(g_rows, g_cols))
        g_rows, g_cols = g_rows[ok], g_cols[ok]
        n_geom_rejected = n_raw - int(g_rows.size)
    stats = {"glints_raw": n_raw, "glints_geometry_rejected": n_geom_rejected, "glints": int(g_rows.size),
             "params": {"glint_ratio": glint_ratio, "glint_level": glint_level, "geometry": geometry,
                        "geometry_tol_deg": geometry_tol_deg,
                        "dark_factor": dark_factor, "open_px": open_px, "close_px": close_px,
                        "min_glints": min_glints, "drop": drop}}
    if g_rows.size < min_glints:
        stats["reason"] = "no foil glints"
        return np.zeros((h, w), bool), stats
    foil_level = float(np.median(diffuse[g_rows, g_cols]))
    like_raw = (diffuse < dark_factor * foil_level) | glint
    like = like_raw
    if open_px > 0:
        like = cv2.morphologyEx(like.astype(np.uint8), cv2.MORPH_OPEN, _disk(open_px)) > 0
    like |= glint
    n_lab, lab, boxes, _ = cv2.connectedComponentsWithStats(like.astype(np.uint8), connectivity=8)
    counts = np.bincount(lab[g_rows, g_cols], minlength=n_lab)
    keep = counts >= min_glints
    keep[0] = False
    stats.update({"foil_level": foil_level, "components": int(keep.sum())})
    mask = np.zeros((h, w), bool)
    if keep.any():
        box = _kept_box(boxes[keep], close_px + 1, (h, w))
        mask[box] = _close_and_fill(keep[lab[box]], like_raw[box], close_px)
    return mask, stats


def _kept_box(boxes: np.ndarray, margin: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """The union of OpenCV component boxes ``(x, y, width, height, area)`` grown by ``margin`` px, clipped."""
    x0, y0 = int(boxes[:, 0].min()), int(boxes[:, 1].min())
    x1, y1 = int((boxes[:, 0] + boxes[:, 2]).max()), int((boxes[:, 1] + boxes[:, 3]).max())
    return (slice(max(0, y0 - margin), min(shape[0], y1 + margin)), slice(max(0, x0 - margin), min(shape[1], x1 + margin)))


def _close_and_fill(mask: np.ndarray, like_raw: np.ndarray, close_px: int) -> np.ndarray:
    """Step 4's end: close ``mask`` by ``close_px`` and fill its holes that are foil-like (glint gaps, noise;
    at least half ``like_raw``), not the paper a ring or a letter encloses.

    Works on the kept components' box grown by ``close_px + 1`` px (:func:`_kept_box`): a closing stays
    within the box of what it closes, and the margin ring is outside the mask and connected, so the holes and
    the result are those of the whole frame at the cost of the foil's box (0.1 CPU-s less at 5 MP).
    """
    if close_px > 0:
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, _disk(close_px)) > 0
    holes = _fill_holes(mask) & ~mask
    n_h, lab_h = cv2.connectedComponents(holes.astype(np.uint8), connectivity=4)
    if n_h > 1:
        share = np.bincount(lab_h.ravel(), weights=like_raw.ravel(), minlength=n_h) / np.maximum(
            np.bincount(lab_h.ravel(), minlength=n_h), 1)
        fill = share >= 0.5
        fill[0] = False
        mask |= fill[lab_h]
    return mask


def extract_foil(stack: ImageStack, *, method: str = "auto", normals=None, **params) -> FoilResult:
    """Extract the hot-stamped foil of a photometric stack.

    Parameters
    ----------
    stack : ImageStack
        Grey or colour frames, one per light (colour is averaged to grey).
    method : {"stack", "seed"}
        See the module docstring.
    normals : (h, w, 3) array, optional
        Normal map (e.g. from :func:`algorithms.normals.solve`): enables the
        light-geometry check of the stack method (ignored by ``seed``).
    **params
        Method parameters (see ``_seed`` / ``_stack`` keyword arguments; the
        values used are echoed in ``stats["params"]``). ``stack`` also takes
        ``frame_stats=(mx, diffuse)``: its per-pixel frame statistics already
        accumulated by :class:`FrameStats` as the frames landed (the same
        result, without the pass over the frames).

    Returns
    -------
    FoilResult

    Raises
    ------
    ValueError
        Unknown method or parameter, too few frames, bad normals shape.
    TypeError
        ``stack`` is not an :class:`~algorithms.stack.ImageStack`.
    """
    t0 = time.perf_counter()
    if method not in FOIL_METHODS:
        raise ValueError(f"unknown foil method {method!r}; expected one of {', '.join(FOIL_METHODS)}")
    fn = {"auto": auto_foil, "seed": _seed, "stack": _stack}[method]
    try:
        mask, stats = fn(stack, **params) if method == "seed" else fn(stack, normals, **params)
    except TypeError as exc:
        if not isinstance(stack, ImageStack):
            raise
        raise ValueError(f"bad parameter for foil method {method!r}: {exc}") from None
    stats["method"] = method
    stats.setdefault("verdict", "foil" if mask.any() else "no_foil")
    return _finish(mask, stack, stats, t0)


# ----------------------------------------------------------------------------- misalignment


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, width: int = 4096) -> np.ndarray:
    """``(n,)`` bilinear samples of ``img`` at points ``x`` (column), ``y`` (row), any ``n``.

    The points are laid out as rows of ``width`` for ``cv2.remap`` (whose maps
    must be narrower than 32767 px).
    """
    x, y = np.ravel(x).astype(np.float32), np.ravel(y).astype(np.float32)
    n = x.size
    pad = -n % width
    if n == 0:
        return np.zeros(0, np.float32)
    mx = np.pad(x, (0, pad)).reshape(-1, width)
    my = np.pad(y, (0, pad)).reshape(-1, width)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()[:n]


def _level_field(relief, window_px: int, min_height: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Signed field whose zero level set is the emboss outline, and where that outline is strong.

    A mask gives ``+-0.5`` (its outline the pixel edges between raised and
    flat: the symmetric definition); a height map ``z - mid`` with ``mid`` the
    mid-height of the local window (slow drifts of integrated normals cancel),
    strong where the local range is at least ``min_height`` (default a third
    of the largest).
    """
    r = np.asarray(relief)
    if r.ndim == 3 and r.shape[-1] == 3:
        from algorithms.integrate import depth_from_normals

        r = np.nan_to_num(depth_from_normals(r.astype(np.float32)), nan=0.0)
    if r.ndim != 2:
        raise ValueError(f"relief must be (h, w) (mask or height) or (h, w, 3) normals, got shape {r.shape}")
    if r.dtype == bool:
        return r.astype(np.float32) - np.float32(0.5), np.ones(r.shape, bool)
    z = r.astype(np.float32)
    if not np.all(np.isfinite(z)):
        raise ValueError("relief height map has NaN or infinite values")
    ker = np.ones((window_px | 1, window_px | 1), np.uint8)
    hi = cv2.dilate(z, ker)
    lo = cv2.erode(z, ker)
    rng = hi - lo
    thr = float(rng.max()) / 3.0 if min_height is None else float(min_height)
    return z - 0.5 * (hi + lo), rng >= thr


def _finite_height(z: np.ndarray) -> np.ndarray:
    """``(h, w)`` float32 copy of a height map with its NaN / infinite values (outside a masked solve) set to
    the mean of the finite ones."""
    z = np.array(z, dtype=np.float32)
    bad = ~np.isfinite(z)
    if bad.all():
        raise ValueError("depth has no finite value under the foil")
    if bad.any():
        z[bad] = np.float32(z[~bad].mean())
    return z


def emboss_edges(relief, *, window_px: int = 21, min_height: float | None = None) -> np.ndarray:
    """``(h, w)`` bool: the outline of the embossing, one pixel thin.

    Parameters
    ----------
    relief : (h, w) bool, (h, w) float or (h, w, 3) float
        An emboss mask; a height map (larger = raised, any unit); or a normal
        map, integrated to a height map first
        (:func:`algorithms.integrate.depth_from_normals`).
    window_px : int
        Local window (pixels, odd) that must span the emboss shoulder: a pixel
        is raised when it is above the mid-height of its window, so slow
        height drifts of integrated normals do not matter.
    min_height : float, optional
        Smallest local height range that counts as an edge (default: a third
        of the largest local range).
    """
    return _edge_pixels(*_level_field(relief, window_px, min_height))


def _edge_pixels(g: np.ndarray, strong: np.ndarray | None) -> np.ndarray:
    """Raised pixels (``g > 0``) with a flat 8-neighbour, where the outline is ``strong`` (None: everywhere)."""
    raised = g > 0
    edge = raised & (cv2.erode(raised.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) == 0)
    return edge if strong is None else edge & strong


def _crossings(g: np.ndarray, keep: np.ndarray | None = None, area: bool = False,
               normals: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Sub-pixel zero crossings of ``g`` between 4-neighbours, with unit normals.

    Returns ``(n, 2)`` points (row, col) on the segment between two
    neighbouring pixel centres whose ``g > 0`` differ: at the linear
    interpolation of the zero of a level field, or (``area``: ``g`` = coverage
    - 0.5 of a box-sampled step, one pixel wide) where the covered areas put
    the step (``t = c_a + c_b - 0.5`` px from the covered centre; the pixel
    edge for a +-0.5 mask); and ``(n, 2)``
    unit normals (row, col) towards ``g > 0`` (gradient of ``g`` smoothed by
    1 px; None when ``normals`` is False). ``keep``: only pairs with a kept pixel.
    """
    pos = g > 0
    pts = []
    for axis in (0, 1):
        lo = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
        hi = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        m = pos[lo] != pos[hi]
        if keep is not None:
            m &= keep[lo] | keep[hi]
        r, c = np.nonzero(m)
        a, b = g[lo][r, c], g[hi][r, c]
        if area:  # box-filtered step: the edge sits (a + b + 1) - 0.5 px past the brighter centre, a, b = coverage - 0.5
            t = np.where(a > b, a + b + 0.5, 0.5 - a - b).clip(0, 1).astype(np.float32)
        else:
            t = (a / (a - b)).astype(np.float32)
        pts.append(np.stack([r + t, c.astype(np.float32)] if axis == 0 else [r.astype(np.float32), c + t], axis=1))
    p = np.concatenate(pts).astype(np.float32)
    if not normals:
        return p, None
    gs = cv2.GaussianBlur(g, (0, 0), 1.0)
    gy = cv2.Sobel(gs, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)  # central differences
    gx = cv2.Sobel(gs, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    n = np.stack([_bilinear(gy, p[:, 1], p[:, 0]), _bilinear(gx, p[:, 1], p[:, 0])], 1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return p, n / np.maximum(norm, 1e-12)

def _foil_window(fm: np.ndarray, margin: int) -> tuple[slice, slice]:
    """The box of the foil (``fm > 0.5``) grown by ``margin`` px, clipped to the frame: all that a match sees.

    The shifted outline stays within ``smax`` px of the foil, the chamfer distance is truncated at
    ``2 smax``, the emboss outline's level field reaches half a window: ``margin = 3.2 smax + window / 2``
    (with 10 % for the 5 x 5 chamfer error) keeps every edge that can count. Integrating and filtering only this box makes the cost follow the
    foil's size instead of the frame's (a carton's foil is ~10 % of a station frame).
    """
    inside = fm > 0.5
    rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
    if rows.size == 0:
        return slice(None), slice(None)
    h, w = fm.shape
    return (slice(max(0, int(rows[0]) - margin), min(h, int(rows[-1]) + margin + 1)),
            slice(max(0, int(cols[0]) - margin), min(w, int(cols[-1]) + margin + 1)))


def _coarse_shift(gf: np.ndarray, edges: np.ndarray, smax: int) -> tuple[np.ndarray, float, np.ndarray | None, float]:
    """Integer chamfer search (Barrow et al. 1977): the best shift (row, col), its cost, the runner-up and its cost.

    Cost of a shift ``s``: mean truncated distance (at ``2 smax`` px) from each
    foil outline pixel ``p - s`` (``gf > 0`` inside) to the nearest emboss edge pixel. The
    runner-up is the lowest other local minimum of the cost surface farther
    than 2 px from the best (None and ``inf`` without one): a second edge that
    fits almost as well may make the match ambiguous (:func:`_second_match`).
    """
    rows, cols = np.nonzero(_edge_pixels(gf, None))
    if rows.size == 0:  # a mask over the whole frame: nothing to match (the caller finds no crossings either)
        return np.zeros(2), float("inf"), None, float("inf")
    # the shifted points stay within the outline's box +- smax (B); an edge farther than the truncation
    # (2 smax, with 10 % for the 5 x 5 chamfer's error) from B cannot count: distances on B + that margin
    h, w = gf.shape
    r0, r1 = max(0, int(rows.min()) - smax), min(h, int(rows.max()) + smax + 1)
    c0, c1 = max(0, int(cols.min()) - smax), min(w, int(cols.max()) + smax + 1)
    m = int(np.ceil(2.2 * smax)) + 2
    e0, e1, f0, f1 = max(0, r0 - m), min(h, r1 + m), max(0, c0 - m), min(w, c1 + m)
    dt = cv2.distanceTransform((~edges[e0:e1, f0:f1]).astype(np.uint8), cv2.DIST_L2, 5)[r0 - e0:r1 - e0, c0 - f0:c1 - f0]
    dt = np.minimum(dt, np.float32(2 * smax))  # truncated chamfer: robust to missing foil or emboss parts
    rows, cols = rows - r0, cols - c0
    if rows.size > 4000:  # subsample the outline evenly (cost only)
        step = rows.size // 4000 + 1
        rows, cols = rows[::step], cols[::step]
    shifts = np.arange(-smax, smax + 1)
    cost = np.empty((shifts.size, shifts.size), np.float32)
    flat = dt.ravel()
    cc = np.clip(cols[:, None] - shifts[None, :], 0, dt.shape[1] - 1).astype(np.intp)  # (n, shifts)
    for a, sr in enumerate(shifts):  # loop over row shifts, vectorised over points and column shifts
        rr = np.clip(rows - sr, 0, dt.shape[0] - 1).astype(np.intp) * dt.shape[1]
        cost[a] = np.take(flat, rr[:, None] + cc).mean(axis=0, dtype=np.float32)
    a, b = np.unravel_index(int(np.argmin(cost)), cost.shape)
    local = cost <= cv2.erode(cost, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    ia, ib = np.nonzero(local)
    far = np.maximum(np.abs(ia - a), np.abs(ib - b)) > 2
    best = np.array([shifts[a], shifts[b]], np.float64)
    if not far.any():
        return best, float(cost[a, b]), None, float("inf")
    k = int(np.argmin(cost[ia[far], ib[far]]))
    alt = np.array([shifts[ia[far][k]], shifts[ib[far][k]]], np.float64)
    return best, float(cost[a, b]), alt, float(cost[ia[far][k], ib[far][k]])


def _icp_shift(p: np.ndarray, q: np.ndarray, nq: np.ndarray, s: np.ndarray, tol: float = 3.0,
               iters: int = 30, tree=None) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Point-to-line ICP for a translation and a uniform outline offset (Chen & Medioni 1992), from ``s``.

    Minimises ``sum (n_j . (p_i - s - q_j) + b)^2`` over the shift ``s`` and
    the offset ``b`` (px; > 0: the foil outline lies ``b`` outside the emboss
    outline all round) for the foil outline points ``p_i`` whose nearest emboss
    point ``q_j`` (unit normal ``n_j``, towards the raised side) is within
    ``tol + |b|`` px (3: the outline's and the edge's localisation errors of
    about a pixel each, plus a pixel of residual integer-search error; farther
    points belong to another edge or to a missed part). The offset absorbs what
    moves every outline point along its normal alike and is no misalignment:
    the relief integrated from L2 normals puts a shoulder's mid-height 2-3 px
    inside the true outline on ring24, a glint-widened mask sits outwards. On
    a closed outline (normals in every direction) ``b`` and ``s`` are
    independent; the conditioning is that of ``s`` with ``b`` eliminated (the
    Schur complement of the normal equations: smallest / largest eigenvalue,
    near 0 when every matched edge has one direction, or one side only, and
    the shift along it is not observable).

    Returns the shift (row, col), the offset ``b``, the residual of every foil
    point (px: along the normal after ``s`` and ``b`` when matched, ``inf``
    otherwise) and the conditioning.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(q) if tree is None else tree  # a caller refitting against the same edges builds it once
    b, cond = 0.0, 0.0
    for it in range(iters):
        dist, j = tree.query(p - s, distance_upper_bound=tol + abs(b))
        ok = np.isfinite(dist)
        if ok.sum() < 5:
            break
        n = nq[j[ok]].astype(np.float64)
        design = np.concatenate([n, -np.ones((n.shape[0], 1))], axis=1)
        a = design.T @ design
        schur = a[:2, :2] - np.outer(a[:2, 2], a[2, :2]) / a[2, 2]
        ev = np.linalg.eigvalsh(schur)
        cond = float(ev[0] / max(ev[1], 1e-12))
        if cond < 1e-3:
            break
        x = np.linalg.solve(a, design.T @ np.einsum("ij,ij->i", n, p[ok] - q[j[ok]]))
        delta, s, b = x[:2] - s, x[:2], float(x[2])
        if it >= 2 and np.hypot(*delta) < 1e-4:
            break
    dist, j = tree.query(p - s, distance_upper_bound=tol + abs(b))
    resid = np.full(p.shape[0], np.inf)
    ok = np.isfinite(dist)
    resid[ok] = np.abs(np.einsum("ij,ij->i", nq[j[ok]], p[ok] - s - q[j[ok]]) + b)
    return s, b, resid, cond


def _sector_stderr(p: np.ndarray, q: np.ndarray, nq: np.ndarray, s: np.ndarray, b: float, sectors: int = 8,
                   max_points: int = 4000, tol: float = 3.0, tree=None) -> float:
    """Jackknife standard error (px, the larger axis) of the ICP shift over the outline's directions.

    The matched foil points are grouped by the direction of their emboss
    normal into ``sectors`` equal sectors; the shift is refitted (with its
    offset, from ``s``) without each sector holding at least 5 % of them, and
    ``se = sqrt((K - 1) / K sum_k |s_k - mean|^2)`` per axis (Efron & Stein 1981;
    a delete-a-group jackknife, the groups being the sides of the foil). Under
    the model (a translation and a uniform offset) every side gives the same
    shift and ``se`` is at the localisation noise; a bias of the outline that
    differs between the sides (a foil edge lost next to print of its level on
    one side, a shoulder that shades one way) moves the shift by what the
    other sides cannot check, and shows as a large ``se``. ``p`` is evenly
    subsampled to ``max_points`` (cost: ``sectors`` ICP refits).
    """
    from scipy.spatial import cKDTree

    if p.shape[0] > max_points:
        p = p[:: p.shape[0] // max_points + 1]
    tree = cKDTree(q) if tree is None else tree
    dist, j = tree.query(p - s, distance_upper_bound=tol + abs(b))
    ok = np.isfinite(dist)
    ang = np.arctan2(nq[j[ok], 0], nq[j[ok], 1])
    sec = np.full(p.shape[0], -1)
    sec[ok] = ((ang + np.pi) / (2 * np.pi) * sectors).astype(np.intp) % sectors
    counts = np.bincount(sec[ok], minlength=sectors)
    fits = [_icp_shift(p[sec != k], q, nq, s, tol, tree=tree)[0] for k in range(sectors) if counts[k] >= 0.05 * ok.sum()]
    if len(fits) < 2:
        return 0.0
    f = np.asarray(fits)
    return float(np.sqrt((len(f) - 1) / len(f) * ((f - f.mean(axis=0)) ** 2).sum(axis=0)).max())


def _matched_share(p: np.ndarray, q: np.ndarray, nq: np.ndarray, s: np.ndarray, b: float, tree,
                   tol: float = 1.5, reach: float = 3.0) -> float:
    """Share of the foil outline points ``p`` within ``tol`` px of the emboss outline along its normal after the
    shift ``s`` and the offset ``b`` (points with no emboss point within ``reach + |b|`` px: unmatched)."""
    dist, j = tree.query(p - s, distance_upper_bound=reach + abs(b))
    ok = np.isfinite(dist)
    resid = np.abs(np.einsum("ij,ij->i", nq[j[ok]], p[ok] - s - q[j[ok]]) + b)
    return float(np.count_nonzero(resid <= tol) / max(p.shape[0], 1))


def _fit_cost(resid: np.ndarray, tol: float = 3.0) -> float:
    """Mean residual (px) of the foil outline points after a match, truncated at ``tol`` (unmatched: ``tol``)."""
    return float(np.minimum(resid, tol).mean())


def _second_match(p, q, nq, first: tuple, start: np.ndarray, alt: np.ndarray,
                  tree=None) -> tuple[tuple, np.ndarray, str | None]:
    """Refine the chamfer runner-up ``alt`` as the best, keep the better fit, and say whether the two compete.

    ``first`` = ``(shift, offset, resid, cond)`` of :func:`_icp_shift` from the
    best integer shift. The runner-up is refined alike; when both converge to
    the same shift (within 1 px) there is one match. Otherwise the one with the
    lower :func:`_fit_cost` is kept, and the match is ambiguous when the other
    fits within :data:`AMBIGUOUS_COST_RATIO` of it (both costs plus 0.1 px, so that two
    near-perfect fits compete) (after the sub-pixel shift and
    the offset, which the integer chamfer cost does not see). Returns the kept
    result, its integer start (``start`` or ``alt``) and the reason (None: not ambiguous).
    """
    second = _icp_shift(p, q, nq, alt, tree=tree)
    if np.abs(second[0] - first[0]).max() <= 1.0:
        return first, start, None
    f1, f2 = _fit_cost(first[2]) + 0.1, _fit_cost(second[2]) + 0.1  # + 0.1 px: fits that close are equal
    best, s, fb, fo = (first, start, f1, f2) if f1 <= f2 else (second, alt, f2, f1)
    if fb > AMBIGUOUS_COST_RATIO * fo:
        return best, s, f"ambiguous: a second match fits with {fo - 0.1:.2f} px against {fb - 0.1:.2f} px"
    return best, s, None


#: most foil outline points the ICP refinement uses (evenly subsampled beyond: a 12 MP frame's outline
#: has 10^5 - 10^6 crossings; 20 000 keep the mean's sampling error far below 0.01 px)
MAX_ICP_POINTS = 20_000
#: a runner-up chamfer minimum within this ratio of the best makes the match ambiguous
AMBIGUOUS_COST_RATIO = 0.8
#: smallest conditioning of the shift (both directions must be pinned by edges)
MIN_SHIFT_CONDITIONING = 0.05
#: jackknife standard error of the shift over the outline's sides (:func:`_sector_stderr`) from which a match
#: is not trusted: a shift that moves by more when one side of the foil is left out rests on sides that
#: disagree. Both must be exceeded: the pixels (the localisation noise of a consistent outline is
#: 0.1-0.3 px) and, with a pixel size, the millimetres (0.04: issue #10's 0.05 mm bound with a margin; a
#: coarse pixel's 0.3 px noise is no disagreement, nor 0.5 px of a 0.025 mm pixel). ``stderr_mm`` is
#: reported for a verdict to weigh against its own tolerance
MAX_SHIFT_STDERR_PX = 0.4
MAX_SHIFT_STDERR_MM = 0.04
#: smallest share of the foil outline within 1.5 px of the emboss outline after the match (``confidence``):
#: a shift that a minority of the outline supports is not trusted
MIN_MATCHED_SHARE = 0.5


def foil_misalignment(foil_mask, relief, *, pixel_size_mm: float | None, max_shift_mm: float = 1.0,
                      window_px: int | None = None, depth: np.ndarray | None = None,
                      support: np.ndarray | None = None) -> Misalignment:
    """Shift of the foil against the embossing it should sit on (chamfer matching, then sub-pixel ICP).

    The foil outline and the emboss outline are both taken as sub-pixel level
    sets (:func:`_crossings`): the pixel edges of a mask (inside / outside
    symmetric), the 0.5 level of a coverage map, the mid-height crossing of a
    height map. An integer chamfer search over ``+-max_shift_mm`` [2]_ finds
    the basin; point-to-line ICP [4]_ refines it, for the shift and a uniform
    offset of the outline along its normal (``offset_px``: no misalignment,
    see :func:`_icp_shift`). The match is ``uncertain``
    (with a ``reason``) when the best shift lies on the search border, when a
    second distinct minimum, refined alike, fits within :data:`AMBIGUOUS_COST_RATIO` of
    the best, when the matched edges pin only one direction, when less than
    :data:`MIN_MATCHED_SHARE` of the outline supports the match, or when the
    sides of the outline disagree on the shift (its jackknife standard error over
    the outline's directions, :func:`_sector_stderr`, at least
    :data:`MAX_SHIFT_STDERR_PX` and, with a pixel size, :data:`MAX_SHIFT_STDERR_MM`).

    Parameters
    ----------
    foil_mask : (h, w) bool or float
        Extracted foil (:func:`extract_foil`), or its coverage in [0, 1].
    relief : (h, w) bool / float or (h, w, 3) float
        Emboss mask, height map or normal map (see :func:`emboss_edges`).
    pixel_size_mm : float or None
        Pixel size on the part; None: only the pixel shift is reported.
    max_shift_mm : float
        Largest shift searched (1 mm; 20 px when the pixel size is unknown).
    window_px : int, optional
        Local window of :func:`emboss_edges` (default: twice the search range + 1).
    depth : (h, w) float, optional
        The height map already integrated from the normal map ``relief`` (the
        pipeline's depth, :func:`algorithms.integrate.depth_from_normals`; any
        unit, larger = raised; NaN outside the solved region is allowed and
        taken as the mean height of the foil's window). Used for the emboss
        outline instead of integrating ``relief`` again (the local mid-height
        cancels the boundary's drift: the same shift as from ``relief`` to
        about 0.01 px); ``relief`` is then only checked for its shape.
    support : (h, w) float, optional
        :attr:`FoilResult.support` of the extraction: foil outline points where
        it is below 0.5 (the outline crosses a region of one body level, so its
        position there rests on where the glints end, not on an edge) are left
        out of the fits (ICP, second match, jackknife) and count against the
        matched share only by their distance after the shift (``confidence``
        is over the whole outline).

    Returns
    -------
    Misalignment
        Foil minus emboss, x right, y up.

    Raises
    ------
    ValueError
        Bad shapes, a coverage outside [0, 1], a bad pixel size, a ``depth``
        of another shape than the foil mask or without any finite value.
    """
    fm = np.asarray(foil_mask)
    if fm.ndim != 2:
        raise ValueError(f"foil_mask must be (h, w), got shape {fm.shape}")
    if pixel_size_mm is not None and not (np.isfinite(pixel_size_mm) and pixel_size_mm > 0):
        raise ValueError(f"pixel_size_mm must be > 0 or None, got {pixel_size_mm}")
    if np.asarray(relief).shape[:2] != fm.shape:
        raise ValueError(f"relief is {np.asarray(relief).shape[:2]}, foil mask is {fm.shape}")
    if depth is not None and np.shape(depth) != fm.shape:
        raise ValueError(f"depth is {np.shape(depth)}, foil mask is {fm.shape}")
    if support is not None and np.shape(support) != fm.shape:
        raise ValueError(f"support is {np.shape(support)}, foil mask is {fm.shape}")
    if fm.dtype != bool and not (np.all(np.isfinite(fm)) and fm.min() >= 0 and fm.max() <= 1):
        raise ValueError("foil_mask must be bool or a coverage in [0, 1]")
    ps = pixel_size_mm
    smax = max(2, int(np.ceil(max_shift_mm / ps))) if ps else 20
    window = window_px or (2 * smax + 1)
    win = _foil_window(fm, int(np.ceil(3.2 * smax)) + window // 2 + 2)
    gf = fm[win].astype(np.float32) - np.float32(0.5)
    ge, strong = _level_field(np.asarray(relief)[win] if depth is None else _finite_height(depth[win]), window, None)
    edges = _edge_pixels(ge, strong)
    none = Misalignment(None, None, None, 0.0, 0.0, 0.0, 0.0, True, "nothing to match")
    if np.count_nonzero(gf > 0) < 5 or not edges.any():
        return none
    s, c1, s2, c2 = _coarse_shift(gf, edges, smax)
    p_all, _ = _crossings(gf, area=True, normals=False)
    if p_all.shape[0] > MAX_ICP_POINTS:  # subsample the outline evenly (cost only: the shift is a mean over them)
        p_all = p_all[:: p_all.shape[0] // MAX_ICP_POINTS + 1]
    p = p_all
    if support is not None:  # the fits use the outline points that an edge locates
        p = p_all[_bilinear(np.ascontiguousarray(np.asarray(support)[win], np.float32), p_all[:, 1], p_all[:, 0]) >= 0.5]
    q, nq = _crossings(ge, strong)
    if p.shape[0] < 5 or q.shape[0] < 5:
        return none
    from scipy.spatial import cKDTree

    tree = cKDTree(q)  # one tree of the emboss points for every refit below
    fit, reason = _icp_shift(p, q, nq, s, tree=tree), None
    if s2 is not None and c1 >= AMBIGUOUS_COST_RATIO * c2:  # a second chamfer basin nearly as good: refine it too
        fit, s, reason = _second_match(p, q, nq, fit, s, s2, tree=tree)
    sub, offset, _, cond = fit
    if cond < MIN_SHIFT_CONDITIONING:
        reason = f"the matched edges pin one direction only (conditioning {cond:.3f})"
    elif np.abs(s).max() >= smax:
        reason = f"best shift at the search limit ({max_shift_mm} mm)"
    conf = _matched_share(p_all, q, nq, sub, offset, tree)  # of the fit (shift and offset together)
    if np.abs(sub - s).max() > 1.5 + abs(offset):  # ICP left the chamfer basin (as wide as the offset): keep s
        sub = s
    if reason is None and conf < MIN_MATCHED_SHARE:
        reason = f"only {conf:.0%} of the foil outline lies within 1.5 px of the emboss outline"
    se = _sector_stderr(p, q, nq, sub, offset, tree=tree)
    if reason is None and se >= MAX_SHIFT_STDERR_PX and (not ps or se * ps >= MAX_SHIFT_STDERR_MM):
        reason = (f"the sides of the foil disagree on the shift (jackknife standard error {se:.2f} px"
                  + (f", {se * ps:.3f} mm)" if ps else ")"))
    dx_px, dy_px = float(sub[1]), float(-sub[0])  # y up
    ang = float(np.degrees(np.arctan2(dy_px, dx_px))) if (dx_px or dy_px) else 0.0
    unc = reason is not None
    if ps is None:
        return Misalignment(None, None, None, ang, conf, dx_px, dy_px, unc, reason, offset, se)
    return Misalignment(dx_px * ps, dy_px * ps, float(np.hypot(dx_px, dy_px) * ps), ang, conf, dx_px, dy_px, unc, reason,
                        offset, se, se * ps)


# ----------------------------------------------------------------------------- overlay


def foil_overlay(normal_rgb, foil_mask, *, colour: tuple[int, int, int] = (255, 200, 0), alpha: float = 0.35,
                 thickness: int = 2) -> np.ndarray:
    """Foil outline and translucent fill drawn over a normal-map image.

    Parameters
    ----------
    normal_rgb : (h, w, 3) uint8
        RGB image (e.g. :func:`algorithms.views.normal_rgb`).
    foil_mask : (h, w) bool
    colour : RGB of the outline and fill; alpha : fill opacity in [0, 1];
    thickness : outline width, pixels.

    Returns
    -------
    (h, w, 3) uint8 RGB
    """
    img = np.asarray(normal_rgb)
    m = np.asarray(foil_mask)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"normal_rgb must be (h, w, 3) uint8, got {img.shape} {img.dtype}")
    if m.shape != img.shape[:2]:
        raise ValueError(f"foil mask is {m.shape}, image is {img.shape[:2]}")
    if not 0 <= alpha <= 1:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    m = m.astype(bool)
    out = img.copy()
    c = np.asarray(colour, np.float32)
    out[m] = np.round(out[m] * (1 - alpha) + c * alpha).astype(np.uint8)
    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, cs, -1, tuple(int(v) for v in colour), thickness)
    return out
