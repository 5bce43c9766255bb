"""Images for inspectors: normal map, Sobel, curvature, albedo, depth, relief, stack GIF.

Pure functions, arrays in and arrays out (``uint8``, or ``uint16`` where a
``bits`` option says so); :mod:`algorithms.encode` turns them into file
bytes. Conventions: x right, y up (towards row 0), z towards the camera;
pixels outside ``mask`` are black in every view. When ``mask`` is None the
valid pixels are those with a non-zero normal (the solvers' marking of
unsolved pixels), or with a finite depth.

Contrast stretches use percentiles of the valid pixels, taken on a regular
sub-grid of at most ~260 000 of them (percentiles of a smooth image barely
change, and it keeps every view well under 0.1 s on 1500 x 1500).

References
----------
.. [1] I. Sobel, G. Feldman, "A 3x3 isotropic gradient operator for image
   processing", 1968 (the Sobel view of the seed report, section 4.2.1).
.. [2] M. P. do Carmo, "Differential geometry of curves and surfaces", 1976,
   section 3-3: mean curvature ``H = -div(n) / 2`` of a unit normal field.
.. [3] B. K. P. Horn, "Hill shading and the reflectance map", Proc. IEEE
   69(1), 1981.
"""

from __future__ import annotations

import math
from typing import Callable

import cv2
import numpy as np

from algorithms import encode

__all__ = [
    "normal_rgb",
    "sobel_view",
    "mean_curvature",
    "curvature_view",
    "albedo_view",
    "depth_view",
    "shaded_relief",
    "stack_gif",
    "thumbnail",
]

_SAMPLE = 1 << 18  # pixels used for a percentile
#: smallest automatic white level of the Sobel view, normal change per pixel (~0.06 deg):
#: a flat part stays black instead of showing float rounding stretched to full range
_MIN_EDGE = 1e-3
#: smallest automatic |H| scale of the curvature view, 1/pixel (radius 10 000 px)
_MIN_CURVATURE_PX = 1e-4
#: pixels per row strip of the stencil views (Sobel, curvature, relief; see :func:`_by_strips`)
_STRIP_PX = 1 << 18


# ----------------------------------------------------------------- validation


def _check_mask(mask, shape: tuple[int, int]) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"mask must have shape {shape} like the image, got {m.shape}")
    return m.astype(bool, copy=False)


def _check_normals(normals, mask) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``(h, w, 3)`` normals and the bool mask of valid pixels."""
    n = np.asarray(normals)
    if n.ndim != 3 or n.shape[2] != 3 or n.shape[0] < 1 or n.shape[1] < 1:
        raise ValueError(f"normals must be a non-empty (h, w, 3) array, got shape {n.shape}")
    if not np.issubdtype(n.dtype, np.floating):
        raise ValueError(f"normals must be floating point, got dtype {n.dtype}")
    n = n.astype(np.float32, copy=False)
    m = _check_mask(mask, n.shape[:2])
    if not math.isfinite(float(n.sum(dtype=np.float64))):  # one cheap pass; locate only when needed
        bad = ~np.isfinite(n).all(axis=2)
        if m is None:
            raise ValueError(f"normals contain {int(bad.sum())} NaN/infinite pixels (pass a mask to exclude them)")
        if (bad & m).any():
            raise ValueError(f"normals contain {int((bad & m).sum())} NaN/infinite pixels inside the mask")
    if m is None:
        m = np.einsum("ijc,ijc->ij", n, n) > 0
    return n, m


def _check_scalar_image(a, name: str, *, allow_colour: bool = False) -> np.ndarray:
    arr = np.asarray(a)
    ok = arr.ndim == 2 or (allow_colour and arr.ndim == 3 and arr.shape[2] == 3)
    if not ok or arr.shape[0] < 1 or arr.shape[1] < 1:
        want = "(h, w) or (h, w, 3)" if allow_colour else "(h, w)"
        raise ValueError(f"{name} must be a non-empty {want} array, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return arr


def _check_bits(bits) -> int:
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits!r}")
    return 255 if bits == 8 else 65535


def _check_pixel_size(pixel_size_mm) -> float:
    if pixel_size_mm is None:
        return 1.0
    if not (isinstance(pixel_size_mm, (int, float, np.floating, np.integer)) and math.isfinite(pixel_size_mm) and pixel_size_mm > 0):
        raise ValueError(f"pixel_size_mm must be a positive number or None, got {pixel_size_mm!r}")
    return float(pixel_size_mm)


def _check_percentile(p, name: str = "percentile") -> float:
    if not 0 < p <= 100:
        raise ValueError(f"{name} must be in (0, 100], got {p!r}")
    return float(p)


# ------------------------------------------------------------------- helpers


def _sample(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Values of ``mask`` pixels on a regular sub-grid of about ``_SAMPLE`` pixels (all if few)."""
    step = max(1, int(math.sqrt(mask.size / _SAMPLE)))
    sub = values[::step, ::step][mask[::step, ::step]]
    return sub if sub.size >= 1024 or step == 1 else values[mask]


def _to_uint(v: np.ndarray, lo: float, hi: float, maxval: int, mask: np.ndarray) -> np.ndarray:
    """Map ``lo`` to 0 and ``hi`` to ``maxval`` linearly (rounded, clipped to the dtype), 0 outside ``mask``.

    ``hi < lo`` inverts the scale. Output ``uint8`` for ``maxval <= 255``,
    else ``uint16``; one saturating OpenCV pass.
    """
    scale = maxval / (hi - lo) if hi != lo else 0.0
    src = v if v.dtype in (np.float32, np.float64) else v.astype(np.float32)
    out = cv2.addWeighted(src, scale, src, 0.0, -lo * scale, dtype=cv2.CV_8U if maxval <= 255 else cv2.CV_16U)
    out = out.reshape(v.shape)  # OpenCV drops a trailing channel axis of 1
    if maxval not in (255, 65535):
        np.minimum(out, maxval, out=out)
    if not mask.all():
        np.multiply(out, mask if out.ndim == 2 else mask[..., None], out=out)
    return out


def _masked_derivative(a: np.ndarray, m: np.ndarray, axis: int) -> np.ndarray:
    """``da / d(index)`` along ``axis`` (0 rows, 1 columns) of a 2-D array, using only pairs inside ``m``.

    Central difference where both neighbours are valid, one-sided where one
    is, 0 where none and outside ``m`` (so the mask outline never shows as an
    edge). Values of ``a`` outside ``m`` are never read (they may be NaN).
    """
    if m.all():  # the same differences, one numpy pass
        return np.gradient(a, axis=axis)
    am = np.where(m, a, np.float32(0)).astype(np.float32, copy=False)
    line = (1, 3) if axis == 1 else (3, 1)
    d = cv2.filter2D(am, -1, np.array([-0.5, 0.0, 0.5], np.float32).reshape(line), borderType=cv2.BORDER_CONSTANT)
    # pixels lacking a neighbour along the axis (few: the outline) get one-sided differences
    both = cv2.erode(m.astype(np.uint8), np.ones(line, np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    r, c = np.nonzero(m & (both == 0))
    h, w = m.shape
    if axis == 1:
        prev, nxt, at_start, at_end = (r, np.maximum(c - 1, 0)), (r, np.minimum(c + 1, w - 1)), c == 0, c == w - 1
    else:
        prev, nxt, at_start, at_end = (np.maximum(r - 1, 0), c), (np.minimum(r + 1, h - 1), c), r == 0, r == h - 1
    has_prev = ~at_start & m[prev]
    has_next = ~at_end & m[nxt]
    here = am[r, c]
    total = np.where(has_next, am[nxt] - here, 0) + np.where(has_prev, here - am[prev], 0)
    d[r, c] = total / np.maximum(has_next.astype(np.float32) + has_prev, 1)
    np.multiply(d, m, out=d)
    return d


def _fill_ring(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a`` with pixels outside ``m`` set to 0, except those touching ``m``: mean of their valid 3x3 neighbours."""
    m8 = m.astype(np.uint8)
    out = _zero_outside(a, m8)
    num = cv2.boxFilter(out, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(m8.astype(np.float32), -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    ring = ((den > 0.5) & ~m).astype(np.uint8)
    num *= (1 / np.maximum(den, 1))[..., None]
    return cv2.copyTo(num, ring, out)


def _zero_outside(a: np.ndarray, m8: np.ndarray) -> np.ndarray:
    """Copy of float32 ``a`` (h, w[, c]) with 0 where the uint8 mask ``m8`` is 0 (NaN there included)."""
    return cv2.copyTo(np.ascontiguousarray(a), m8, np.zeros(a.shape, np.float32))


def _by_strips(out: np.ndarray, halo: int, compute: Callable[[int, int], np.ndarray]) -> np.ndarray:
    """Fill ``out`` (h, ...) strip by strip: rows ``r0:r1`` are rows ``r0 - s0 : r1 - s0`` of ``compute(s0, s1)``.

    ``compute(s0, s1)`` evaluates a stencil view on the input rows ``s0:s1``, which extend each strip
    by ``halo`` rows on either side (clipped to the frame). For a stencil of radius ``halo`` that
    treats the slab's first and last rows as the frame's border only where they are (OpenCV's
    filters, ``np.gradient``), the strip's own rows are then exactly those of the whole frame. Strips
    of about :data:`_STRIP_PX` pixels keep the view's temporaries in the core's cache (a 12 MP view
    otherwise allocates and first-touches several frame-sized float arrays, which costs more than the
    arithmetic).
    """
    h, w = out.shape[:2]
    rows = max(2 * halo + 2, _STRIP_PX // max(w, 1))
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        s0 = max(0, r0 - halo)
        out[r0:r1] = compute(s0, min(h, r1 + halo))[r0 - s0 : r1 - s0]
    return out


# --------------------------------------------------------------------- views


def normal_rgb(normals: np.ndarray, *, bits: int = 8, mask: np.ndarray | None = None) -> np.ndarray:
    """Normal map as RGB: ``(n + 1) / 2`` scaled to the full range, R, G, B = x, y, z.

    Parameters
    ----------
    normals : (h, w, 3) float ndarray
        Unit normals, x right, y up, z towards the camera.
    bits : {8, 16}
        Output depth: ``uint8`` (0-255) or ``uint16`` (0-65535).
    mask : (h, w) bool ndarray, optional
        Valid pixels; others are black. Default: non-zero normals.

    Returns
    -------
    (h, w, 3) uint8 or uint16 ndarray
        A flat part facing the camera is (128, 128, 255) in 8 bits.

    Examples
    --------
    >>> from algorithms.render import sphere_surface
    >>> s = sphere_surface(32)
    >>> rgb = normal_rgb(s.normals, mask=s.mask)
    >>> rgb[16, 16].tolist(), rgb[0, 0].tolist()    # near the apex; background
    ([132, 123, 255], [0, 0, 0])
    """
    maxval = _check_bits(bits)
    n, m = _check_normals(normals, mask)
    return _to_uint(n, -1.0, 1.0, maxval, m)


def sobel_view(normals: np.ndarray, *, mask: np.ndarray | None = None, percentile: float = 99.0, vmax: float | None = None) -> np.ndarray:
    """Sobel edge view of the normal map (seed report, section 4.2.1).

    The 3x3 Sobel derivatives of each normal component are combined into
    ``|dn| = sqrt(sum_c (dn_c/dx)^2 + (dn_c/dy)^2)``, the change of the normal
    per pixel: creases, embossing edges and dents light up, flat print stays
    dark.

    Parameters
    ----------
    normals : (h, w, 3) float ndarray
        Unit normals.
    mask : (h, w) bool ndarray, optional
        Valid pixels; the view is black outside. The ring of pixels just
        outside is filled with the mean of its valid neighbours first, so
        the mask outline itself is not an edge.
    percentile : float
        Percentile of ``|dn|`` over the mask mapped to white (contrast
        stretch), but never below 0.001 per pixel.
    vmax : float, optional
        Fixed ``|dn|`` (per pixel) mapped to white instead, so views of
        different parts are comparable.

    Returns
    -------
    (h, w) uint8 ndarray
    """
    n, m = _check_normals(normals, mask)
    pct = _check_percentile(percentile)
    if vmax is not None and not (math.isfinite(vmax) and vmax > 0):
        raise ValueError(f"vmax must be a positive number or None, got {vmax!r}")
    full = bool(m.all())
    ones = np.ones((1, 3), np.float32)

    def strip(s0: int, s1: int) -> np.ndarray:
        filled = n[s0:s1] if full else _fill_ring(n[s0:s1], m[s0:s1])
        gx = cv2.Sobel(filled, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(filled, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        # |dn| = sqrt(sum_c gx_c^2 + gy_c^2), in three OpenCV passes
        return cv2.sqrt(cv2.transform(cv2.accumulateSquare(gy, cv2.multiply(gx, gx)), ones))

    mag = _by_strips(np.empty(m.shape, np.float32), 2, strip)  # the ring fill reads 1 row, the Sobel 1 more
    hi = float(vmax) if vmax is not None else max(float(np.percentile(_sample(mag, m), pct)) if m.any() else 0.0, _MIN_EDGE)
    return _to_uint(mag, 0.0, hi, 255, m)


def mean_curvature(normals: np.ndarray, *, mask: np.ndarray | None = None, pixel_size_mm: float | None = None, sigma: float = 0.0) -> np.ndarray:
    """Mean curvature ``H = -(d nx/dx + d ny/dy) / 2`` of a normal field.

    With x right and y up, ``d/dy = -d/drow``. A sphere of radius R seen from
    the camera has ``H = -1/R`` everywhere: caps, bumps and embossing
    (convex towards the camera) are negative, grooves and debossing
    positive, a plane 0 -- printed ink does not change it at all.

    Parameters
    ----------
    normals : (h, w, 3) float ndarray
        Unit normals.
    mask : (h, w) bool ndarray, optional
        Valid pixels; derivatives use only pairs inside it, H is 0 outside.
    pixel_size_mm : float, optional
        ``None``: H in 1/pixel; else in 1/mm.
    sigma : float
        Gaussian pre-smoothing of the normals (pixels, normalised
        convolution inside the mask), 0 = none. Curvature is a second
        derivative of the surface, so solver noise is amplified; 1-2 px
        suppresses it at the cost of fine detail.

    Returns
    -------
    (h, w) float32 ndarray

    Examples
    --------
    >>> from algorithms.render import sphere_surface
    >>> s = sphere_surface(64, radius_frac=0.4)          # radius 25.6 px
    >>> h = mean_curvature(s.normals, mask=s.mask)
    >>> round(float(h[32, 32] * 25.6), 2)
    -1.0
    """
    n, m = _check_normals(normals, mask)
    return _mean_curvature(n, m, _check_pixel_size(pixel_size_mm), sigma)


def _mean_curvature(n: np.ndarray, m: np.ndarray, px: float, sigma: float) -> np.ndarray:
    """:func:`mean_curvature` on validated normals ``n`` and mask ``m``."""
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be >= 0 (pixels), got {sigma!r}")
    full = bool(m.all())
    # OpenCV's float Gaussian kernel (ksize (0, 0)) is round(8 sigma + 1) | 1 wide: radius at most ceil(4 sigma) + 1;
    # the derivative reads 1 row more
    halo = (math.ceil(4 * sigma) + 1 if sigma > 0 else 0) + 1

    def strip(s0: int, s1: int) -> np.ndarray:
        ms = m[s0:s1]
        # nx and ny as contiguous planes (OpenCV's channel extraction: a numpy copy of the strided
        # (h, w, 2) view costs more than the blur)
        nx, ny = cv2.extractChannel(n[s0:s1], 0), cv2.extractChannel(n[s0:s1], 1)
        if not full:
            m8 = ms.astype(np.uint8)
            nx, ny = _zero_outside(nx, m8), _zero_outside(ny, m8)
        if sigma > 0:
            nx, ny = cv2.GaussianBlur(nx, (0, 0), sigma), cv2.GaussianBlur(ny, (0, 0), sigma)
            if not full:  # normalised convolution: only valid pixels contribute (their weight is > 0)
                inv = 1 / np.maximum(cv2.GaussianBlur(ms.astype(np.float32), (0, 0), sigma), np.float32(1e-6))
                nx *= inv
                ny *= inv
        dnx_dx = _masked_derivative(nx, ms, axis=1)
        dny_dy = _masked_derivative(ny, ms, axis=0)
        np.subtract(dnx_dx, dny_dy, out=dnx_dx)  # d/dy = -d/drow
        dnx_dx *= np.float32(-0.5 / px)
        if not full:
            dnx_dx[~ms] = 0
        return dnx_dx

    return _by_strips(np.empty(m.shape, np.float32), halo, strip)


def curvature_view(
    normals: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    pixel_size_mm: float | None = None,
    sigma: float = 1.0,
    percentile: float = 99.0,
    vmax: float | None = None,
) -> np.ndarray:
    """Mean-curvature view: flat = mid-grey, convex (embossing) bright, concave (creases) dark.

    ``grey = 128 - 127 * H / s`` clipped, with ``s`` the ``percentile`` of
    ``|H|`` over the mask (at least 1e-4 per pixel, so a flat part stays
    flat grey) or ``vmax`` (same unit as :func:`mean_curvature`).
    Print, which changes albedo but not shape, vanishes.

    Returns
    -------
    (h, w) uint8 ndarray
        Black outside the mask.
    """
    pct = _check_percentile(percentile)
    if vmax is not None and not (math.isfinite(vmax) and vmax > 0):
        raise ValueError(f"vmax must be a positive number or None, got {vmax!r}")
    n, m = _check_normals(normals, mask)
    px = _check_pixel_size(pixel_size_mm)
    hmap = _mean_curvature(n, m, px, sigma)
    s = float(vmax) if vmax is not None else max(
        float(np.percentile(np.abs(_sample(hmap, m)), pct)) if m.any() else 0.0, _MIN_CURVATURE_PX / px
    )
    # maps H = s * 128/127 to 0, H = 0 to 128 and H = -s to 255
    return _to_uint(hmap, s * 128.0 / 127.0, -s, 255, m)


def albedo_view(albedo: np.ndarray, *, mask: np.ndarray | None = None, percentiles: tuple[float, float] = (1.0, 99.0)) -> np.ndarray:
    """Albedo (grey or RGB) stretched between two percentiles of the valid pixels.

    Returns
    -------
    (h, w) or (h, w, 3) uint8 ndarray
        Black outside the mask.
    """
    a = _check_scalar_image(albedo, "albedo", allow_colour=True)
    m = _check_mask(mask, a.shape[:2])
    m = np.ones(a.shape[:2], bool) if m is None else m
    lo_p, hi_p = (_check_percentile(p, "percentiles") for p in percentiles)
    if not lo_p < hi_p:
        raise ValueError(f"percentiles must be increasing, got {percentiles!r}")
    if not np.isfinite(a[m]).all():
        raise ValueError("albedo contains NaN or infinite values inside the mask")
    if not m.any():
        return np.zeros(a.shape, np.uint8)
    lo, hi = np.percentile(_sample(a, m), [lo_p, hi_p])
    return _to_uint(a, float(lo), float(hi), 255, m)


def _depth_and_mask(depth, mask) -> tuple[np.ndarray, np.ndarray]:
    d = _check_scalar_image(depth, "depth")
    if not np.issubdtype(d.dtype, np.floating):
        d = d.astype(np.float32)
    m = _check_mask(mask, d.shape)
    finite = np.isfinite(d)
    if np.isinf(d).any():
        raise ValueError("depth contains infinite values (NaN marks pixels without depth)")
    m = finite if m is None else m & finite
    return d, m


def depth_view(depth: np.ndarray, *, mask: np.ndarray | None = None, bits: int = 8, percentiles: tuple[float, float] = (0.5, 99.5)) -> np.ndarray:
    """Depth as grey: lower percentile black, upper white (closer = brighter).

    Parameters
    ----------
    depth : (h, w) float ndarray
        Depth, z towards the camera; NaN = no depth (as
        :func:`algorithms.integrate.depth_from_normals` returns outside the mask).
    mask : (h, w) bool ndarray, optional
        Valid pixels (intersected with the finite ones).
    bits : {8, 16}
        ``uint8`` or ``uint16`` output (16 bits keep 0.002 % steps of the range).
    percentiles : (lo, hi)
        Percentiles mapped to 1 and the top value; 0 stays for background.

    Returns
    -------
    (h, w) uint8 or uint16 ndarray
    """
    maxval = _check_bits(bits)
    d, m = _depth_and_mask(depth, mask)
    lo_p, hi_p = (float(p) for p in percentiles)
    if not 0 <= lo_p < hi_p <= 100:
        raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {percentiles!r}")
    if not m.any():
        return np.zeros(d.shape, np.uint8 if bits == 8 else np.uint16)
    lo, hi = (float(v) for v in np.percentile(_sample(d, m), [lo_p, hi_p]))
    out = _to_uint(d, lo, hi, maxval - 1, m)  # 0 .. maxval-1, then shift so valid pixels are never black
    out[m] += 1
    return out


def shaded_relief(
    depth: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    pixel_size_mm: float | None = None,
    light: tuple[float, float, float] = (-1.0, 1.0, 1.0),
    exaggeration: float = 1.0,
) -> np.ndarray:
    """Hill-shaded rendering of a depth map (Lambertian, one distant light).

    Parameters
    ----------
    depth : (h, w) float ndarray
        Depth in mm when ``pixel_size_mm`` is given, else in pixels; NaN = none.
    mask : (h, w) bool ndarray, optional
        Valid pixels (intersected with the finite ones).
    pixel_size_mm : float, optional
        Pixel pitch, so slopes are ``d depth / d x`` in consistent units.
    light : (x, y, z)
        Direction towards the light (x right, y up, z towards the camera);
        the default is the cartographers' upper-left light at 45 deg
        elevation.
    exaggeration : float
        Factor on the slopes (> 0): low embossing is easier to see at 3-10.

    Returns
    -------
    (h, w) uint8 ndarray
        ``255 * max(0, n . l)``; black outside the mask.
    """
    d, m = _depth_and_mask(depth, mask)
    px = _check_pixel_size(pixel_size_mm)
    lv = np.asarray(light, np.float64)
    if lv.shape != (3,) or not np.isfinite(lv).all() or np.linalg.norm(lv) == 0:
        raise ValueError(f"light must be a finite non-zero (x, y, z) vector, got {light!r}")
    if not (math.isfinite(exaggeration) and exaggeration > 0):
        raise ValueError(f"exaggeration must be > 0, got {exaggeration!r}")
    lv = (lv / np.linalg.norm(lv)).astype(np.float32)
    k = np.float32(exaggeration / px)

    full = bool(m.all())
    d32 = d.astype(np.float32, copy=False)

    def strip(s0: int, s1: int) -> np.ndarray:
        ms = m[s0:s1]
        z = d32[s0:s1] if full else np.where(ms, d32[s0:s1], np.float32(0))
        p = _masked_derivative(z, ms, axis=1)
        p *= k  # dz/dx
        q = _masked_derivative(z, ms, axis=0)
        q *= -k  # dz/dy, y up
        # n = (-p, -q, 1) / sqrt(1 + p^2 + q^2); shade = n . l, in place on the strip's arrays
        norm = np.multiply(p, p)
        norm += q * q
        norm += np.float32(1)
        np.sqrt(norm, out=norm)
        p *= -lv[0]
        q *= lv[1]
        p -= q
        p += lv[2]
        p /= norm
        return p

    shade = _by_strips(np.empty(m.shape, np.float32), 1, strip)
    return _to_uint(shade, 0.0, 1.0, 255, m)


def thumbnail(img: np.ndarray, max_size: int) -> np.ndarray:
    """Shrink ``img`` so its longer side is at most ``max_size`` (area averaging; never enlarges).

    Parameters
    ----------
    img : (h, w) or (h, w, c) ndarray, uint8 / uint16 / int16 / float32 / float64
    max_size : int
        Longest side of the result, pixels (>= 1).

    Returns
    -------
    ndarray
        Same dtype and channels; the same array when it already fits.
    """
    a = np.asarray(img)
    if a.ndim not in (2, 3) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"thumbnail needs a non-empty (h, w) or (h, w, c) image, got shape {a.shape}")
    if a.dtype not in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        raise ValueError(f"thumbnail supports uint8, uint16, int16, float32 and float64, got dtype {a.dtype}")
    if not isinstance(max_size, (int, np.integer)) or max_size < 1:
        raise ValueError(f"max_size must be an int >= 1, got {max_size!r}")
    h, w = a.shape[:2]
    f = max_size / max(h, w)
    if f >= 1:
        return a
    size = (max(1, round(w * f)), max(1, round(h * f)))
    out = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
    return out[..., None] if a.ndim == 3 and out.ndim == 2 else out


def stack_gif(frames: np.ndarray, *, max_size: int = 512, duration_ms: int = 200, loop: int = 0, gamma: float = 2.2) -> bytes:
    """Animated GIF of an image stack, one frame per light (seed report, section 6.1).

    Frames are shrunk to ``max_size``, scaled by one common factor (the
    99.5th percentile of the whole stack maps to white, so the relative
    brightness of the lights is kept and a few specular highlights do not
    darken everything) and gamma-encoded for display.

    Parameters
    ----------
    frames : (k, h, w) or (k, h, w, 3) ndarray
        Linear intensities (float, nominally [0, 1]) or raw ``uint8``/``uint16``.
    max_size : int
        Longest side of the GIF, pixels.
    duration_ms : int
        Time per frame.
    loop : int
        0 = loop forever.
    gamma : float
        Display gamma (2.2 ~ sRGB; 1 = linear).

    Returns
    -------
    bytes
        A GIF file.
    """
    f = np.asarray(frames)
    if not (f.ndim == 3 or (f.ndim == 4 and f.shape[3] == 3)) or min(f.shape[:3]) < 1:
        raise ValueError(f"frames must be (k, h, w) or (k, h, w, 3) with k >= 1, got shape {f.shape}")
    if not (np.issubdtype(f.dtype, np.floating) or f.dtype in (np.uint8, np.uint16)):
        raise ValueError(f"frames must be float, uint8 or uint16, got dtype {f.dtype}")
    if not (math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be > 0, got {gamma!r}")
    if f.dtype == np.float16:
        f = f.astype(np.float32)
    small = np.stack([thumbnail(fr, max_size) for fr in f])
    small = small.astype(np.float32, copy=False)
    if not np.isfinite(small).all():
        raise ValueError("frames contain NaN or infinite values")
    top = float(np.percentile(small[:, ::2, ::2], 99.5))
    top = top if top > 0 else 1.0
    v = np.clip(small * np.float32(1.0 / top), 0, 1)
    if gamma != 1:
        v **= np.float32(1.0 / gamma)
    return encode.gif((v * 255 + 0.5).astype(np.uint8), duration_ms=duration_ms, loop=loop)
