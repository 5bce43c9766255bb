"""Light calibration: chrome sphere and uncalibrated SVD estimation.

Two ways to get a distant light model for a stack:

:func:`chrome_sphere_lights`
    From a stack of a mirror sphere under the same lights (one image per
    light). The sphere's centre and radius come from its mask (a robust
    circle fit to the mask boundary), refined on the sphere's silhouette in
    the images when it shows; each image's highlight is located to a
    fraction of a pixel, and the light is the reflection of the view vector
    about the sphere normal at the highlight.
:func:`estimate_lights_svd`
    From the object stack alone (no calibration target), as the seed report
    did (section 4.2.1): a rank-3 factorisation of the intensity matrix
    (Hayakawa 1994). The result is only defined up to an invertible 3x3
    matrix; see that function for what is and is not recovered.

Conventions (DESIGN.md): x to the right, y up (towards the top image row),
z towards the camera; an orthographic camera looking along -z, so the view
vector is ``V = (0, 0, 1)`` everywhere. Pixel coordinates are given as
``(x, y) = (column, row)`` in pixels, row 0 at the top, pixel centres at
integer coordinates.

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 1980 (calibration with a
   sphere of known shape).
.. [2] H. Hayakawa, "Photometric stereo under a light source with arbitrary
   motion", J. Opt. Soc. Am. A 11(11), 3079-3089, 1994.
.. [3] P. N. Belhumeur, D. J. Kriegman, A. L. Yuille, "The bas-relief
   ambiguity", Int. J. Computer Vision 35(1), 33-44, 1999.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from algorithms.errors import CalibrationError
from algorithms.lights import DistantLights
from algorithms.stack import ImageStack

__all__ = [
    "CalibrationResult",
    "SVDResult",
    "chrome_sphere_lights",
    "estimate_lights_svd",
    "fit_circle",
    "angular_errors_deg",
]

#: view vector of the orthographic camera (towards the camera)
VIEW = np.array([0.0, 0.0, 1.0])


@dataclass
class CalibrationResult:
    """Lights found from a chrome-sphere stack.

    Attributes
    ----------
    lights : DistantLights
        Unit directions towards each light; intensities are all 1 (a mirror
        sphere's saturated highlights carry no intensity information).
    centre_px : (2,) float ndarray
        Sphere centre ``(x, y) = (column, row)`` in pixels.
    radius_px : float
        Sphere radius in pixels.
    highlights_px : (k, 2) float ndarray
        Sub-pixel highlight ``(x, y) = (column, row)`` of each image.
    normals : (k, 3) float ndarray
        Sphere normal at each highlight (x right, y up, z towards the camera).
    stats : dict
        ``circle_rms_px`` (radial RMS residual of the mask boundary fit),
        ``disc_iou`` (mask vs its fitted disc), ``boundary_points``,
        ``mask_centre_px`` / ``mask_radius_px`` (the mask's circle), ``limb``
        (``"image"`` when the circle was refined on the images' silhouette,
        with ``limb_rms_px`` and ``limb_rays``, else ``"mask"``), ``peaks``
        (brightest value per image), ``blob_pixels`` (highlight size).
    """

    lights: DistantLights
    centre_px: np.ndarray
    radius_px: float
    highlights_px: np.ndarray
    normals: np.ndarray
    stats: dict = field(default_factory=dict)


@dataclass
class SVDResult:
    """Lights and pseudo-normals from a rank-3 factorisation ``I ~ L N``.

    Attributes
    ----------
    lights : DistantLights
        Estimated lights after the chosen resolution (directions and relative
        intensities).
    pseudo_normals : (h, w, 3) float32 ndarray
        ``albedo * normal`` per pixel consistent with ``lights`` (zero outside
        the pixels used), so that ``I ~ lights.matrix() @ b``.
    ambiguity : str
        What is still undetermined after the resolution, in plain words.
    transform : (3, 3) float ndarray
        The matrix ``A`` applied to the raw factors: ``L = L_raw A``,
        ``N = A^-1 N_raw``.
    stats : dict
        ``singular_values``, ``rank3_energy`` (fraction of ``||I||^2``
        explained by the first three), ``pixels_used``, ``resolve``, and with
        a reference ``reference_mean_deg`` (mean angle to the reference lights).
    """

    lights: DistantLights
    pseudo_normals: np.ndarray
    ambiguity: str
    transform: np.ndarray
    stats: dict = field(default_factory=dict)


def angular_errors_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in degrees between matching rows of ``a`` and ``b`` (``(..., 3)``, any length)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    cos = np.einsum("...c,...c->...", a, b) / np.maximum(na * nb, 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _frames_and_mask(images, mask) -> tuple[np.ndarray, np.ndarray | None]:
    """Grey ``(k, h, w)`` float frames and the mask of an array or an ImageStack."""
    if isinstance(images, ImageStack):
        frames = images.grey()
        if mask is None:
            mask = images.mask
    else:
        frames = np.asarray(images)
        if frames.ndim == 4 and frames.shape[-1] == 3:
            frames = frames.mean(axis=-1)
        if frames.ndim != 3 or min(frames.shape) < 1:
            raise ValueError(f"images must be (k, h, w), (k, h, w, 3) or an ImageStack, got shape {frames.shape}")
        frames = frames.astype(np.float32, copy=False)
        if not np.all(np.isfinite(frames)):
            raise ValueError("images contain NaN or infinite values")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != frames.shape[1:]:
            raise ValueError(f"mask is {mask.shape}, images are {frames.shape[1:]}")
        mask = mask.astype(bool, copy=False)
    return frames, mask


# --------------------------------------------------------------------------- chrome sphere


def fit_circle(points_xy: np.ndarray, *, iterations: int = 3, clip: float = 3.0) -> tuple[np.ndarray, float, np.ndarray]:
    """Robust algebraic circle fit (Kasa) with iterative outlier trimming.

    Parameters
    ----------
    points_xy : (n, 2) array
        Points ``(x, y)`` near a circle, n >= 3.
    iterations : int
        Refits after dropping points whose radial residual exceeds ``clip``
        times the robust (MAD) spread of the residuals.
    clip : float
        Trimming threshold in robust standard deviations.

    Returns
    -------
    centre : (2,) array, radius : float, inliers : (n,) bool
    """
    p = np.asarray(points_xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise CalibrationError(f"a circle fit needs >= 3 points (n, 2), got shape {p.shape}")
    keep = np.ones(p.shape[0], bool)
    centre, radius = np.zeros(2), 0.0
    for _ in range(iterations + 1):
        q = p[keep]
        a = np.column_stack([2 * q, np.ones(q.shape[0])])
        sol, *_ = np.linalg.lstsq(a, (q * q).sum(axis=1), rcond=None)
        centre = sol[:2]
        r2 = sol[2] + centre @ centre
        if not np.isfinite(r2) or r2 <= 0:
            raise CalibrationError("boundary points do not lie on a circle")
        radius = float(np.sqrt(r2))
        resid = np.hypot(*(p - centre).T) - radius
        spread = 1.4826 * np.median(np.abs(resid[keep] - np.median(resid[keep])))
        new_keep = np.abs(resid) <= max(clip * spread, 1.0)
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return centre, radius, keep


def _sphere_from_mask(mask: np.ndarray, min_iou: float) -> tuple[np.ndarray, float, dict]:
    """Centre ``(x, y)`` and radius (px) of the disc in ``mask``; CalibrationError if it is no disc."""
    import cv2

    if mask.sum() < 50:
        raise CalibrationError(f"the sphere mask holds {int(mask.sum())} pixels; need a disc of >= 50")
    h, w = mask.shape
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(contours, key=len)[:, 0, :].astype(np.float64)
    # points on the image border are where the frame clips the sphere, not its edge
    inside = (pts[:, 0] > 0) & (pts[:, 0] < w - 1) & (pts[:, 1] > 0) & (pts[:, 1] < h - 1)
    if inside.sum() < 20:
        raise CalibrationError("the sphere mask has too little boundary inside the image to fit a circle")
    centre, radius, keep = fit_circle(pts[inside])
    # the contour runs through the outermost mask pixel centres, half a pixel inside the edge
    radius += 0.5
    resid = np.hypot(*(pts[inside][keep] - centre).T) - (radius - 0.5)
    yy, xx = np.mgrid[0:h, 0:w]
    disc = (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius**2
    iou = float((disc & mask).sum() / max((disc | mask).sum(), 1))
    stats = {
        "circle_rms_px": float(np.sqrt(np.mean(resid**2))),
        "disc_iou": iou,
        "boundary_points": int(keep.sum()),
    }
    if iou < min_iou:
        raise CalibrationError(
            f"the sphere mask is not a disc: overlap with the best-fit circle (centre "
            f"{centre[0]:.1f}, {centre[1]:.1f} px, radius {radius:.1f} px) is {iou:.3f} < {min_iou}"
        )
    return centre, radius, stats


def _refine_limb(frames: np.ndarray, centre: np.ndarray, radius: float, band: float) -> tuple[np.ndarray, float, dict] | None:
    """Sub-pixel sphere limb from the images: a circle through the strongest radial edge of each ray.

    The mean of the frames (log-scaled, so a dim rim against a dim background
    still shows) is sampled along 720 rays from ``centre`` over
    ``radius +- band`` px; each ray's edge is its largest ``|dI/dr|`` if that
    stands out (> 4x the ray's median), and a robust circle fit through the
    edges gives the limb. Returns None (keep the mask's circle) when too few
    rays see an edge, the fit is loose, or it moves by more than ``band / 2``.
    """
    from scipy import ndimage

    mean = frames.mean(axis=0, dtype=np.float32)
    img = np.log(mean + max(float(mean.max()), 1e-6) * 0.01)
    angles = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    radii = np.arange(radius - band, radius + band, 0.1)
    xs = centre[0] + np.outer(np.cos(angles), radii)
    ys = centre[1] - np.outer(np.sin(angles), radii)
    prof = ndimage.map_coordinates(img, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    grad = np.abs(np.gradient(prof, axis=1))
    j = grad.argmax(axis=1)
    rows = np.arange(angles.size)
    strong = grad[rows, j] > 4 * np.maximum(np.median(grad, axis=1), 1e-9)
    if strong.mean() < 0.25:
        return None
    pts = np.column_stack([xs[rows, j], ys[rows, j]])[strong]
    new_c, new_r, keep = fit_circle(pts)
    rms = float(np.sqrt(np.mean((np.hypot(*(pts[keep] - new_c).T) - new_r) ** 2)))
    if rms > 1.0 or abs(new_r - radius) > band / 2 or np.hypot(*(new_c - centre)) > band / 2:
        return None
    return new_c, float(new_r), {"limb_rms_px": rms, "limb_rays": int(keep.sum())}


def _highlight(frame: np.ndarray, region: np.ndarray, *, threshold: float, min_peak: float,
               ambiguity_ratio: float, index: int) -> tuple[np.ndarray, float, int]:
    """Sub-pixel highlight ``(x, y)`` of one frame inside ``region``: weighted centroid of the brightest blob."""
    from scipy import ndimage

    values = np.where(region, frame, 0.0)
    peak = float(values.max())
    if peak < min_peak:
        raise CalibrationError(f"image {index}: no highlight on the sphere (brightest value {peak:.3f} < {min_peak})")
    cut = threshold * peak
    labels, n = ndimage.label(values >= cut, structure=np.ones((3, 3)))
    weights = np.where(labels > 0, values - cut, 0.0) + np.where(labels > 0, 1e-6 * peak, 0.0)
    mass = ndimage.sum(weights, labels, np.arange(1, n + 1))
    order = np.argsort(mass)[::-1]
    best = order[0] + 1
    if n > 1 and mass[order[1]] > ambiguity_ratio * mass[order[0]]:
        raise CalibrationError(
            f"image {index}: ambiguous highlight, {n} bright blobs above {cut:.3f} and the second "
            f"holds {mass[order[1]] / mass[order[0]]:.0%} of the first"
        )
    cy, cx = ndimage.center_of_mass(weights, labels, best)
    return np.array([cx, cy]), peak, int((labels == best).sum())


def chrome_sphere_lights(
    images,
    mask: np.ndarray | None = None,
    *,
    threshold: float = 0.8,
    min_peak: float = 0.2,
    ambiguity_ratio: float = 0.25,
    min_iou: float = 0.95,
    refine_limb: bool = True,
    limb_band: float = 6.0,
) -> CalibrationResult:
    """Distant light directions from a chrome (mirror) sphere stack.

    Parameters
    ----------
    images : (k, h, w) or (k, h, w, 3) array, or ImageStack
        One image of the sphere per light, linear intensity (colour is
        averaged to grey).
    mask : (h, w) bool array, optional
        The sphere's pixels (default: the stack's mask). Must be a disc; a
        sphere clipped by the image border is fitted on its visible edge.
    threshold : float
        The highlight blob is the connected region at or above
        ``threshold * peak``; its centroid is weighted by ``I - threshold * peak``.
    min_peak : float
        An image whose brightest sphere pixel is below this linear value has
        no highlight.
    ambiguity_ratio : float
        A second blob holding more than this fraction of the main blob's
        weight makes the highlight ambiguous.
    min_iou : float
        Minimum intersection-over-union of the mask with the fitted disc.
    refine_limb : bool
        Refine the mask's circle on the sphere's silhouette in the images
        (a mask is an integer-pixel, often hand-drawn outline; the limb in the
        images is located to a fraction of a pixel). Falls back to the mask's
        circle when the images show no clear limb; ``stats['limb']`` says
        which was used.
    limb_band : float
        Search band (px) around the mask's circle for the limb.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        The mask is missing or not a disc; a highlight is missing, ambiguous
        or off the sphere.
    ValueError
        Arrays of the wrong shape.

    Notes
    -----
    With centre ``c`` and radius ``r`` (pixels) a highlight at ``(x, y)`` has
    the sphere normal ``N = ((x - c_x) / r, (c_y - y) / r, sqrt(1 - N_x^2 - N_y^2))``
    (y up) and, for an orthographic camera with view vector ``V = (0, 0, 1)``,
    the light ``L = 2 (N . V) N - V`` [1]_.

    Examples
    --------
    >>> import numpy as np
    >>> yy, xx = np.mgrid[0:64, 0:64]
    >>> disc = (xx - 32) ** 2 + (yy - 32) ** 2 <= 20 ** 2
    >>> img = np.exp(-((xx - 32) ** 2 + (yy - 32) ** 2) / 4.0)[None]  # highlight at the centre
    >>> res = chrome_sphere_lights(img, disc)
    >>> bool(np.allclose(res.lights.directions[0], [0, 0, 1], atol=1e-6))
    True
    """
    frames, mask = _frames_and_mask(images, mask)
    if mask is None:
        raise CalibrationError("chrome-sphere calibration needs the sphere's mask (mask.png)")
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    centre, radius, stats = _sphere_from_mask(mask, min_iou)
    stats.update({"mask_centre_px": centre.tolist(), "mask_radius_px": radius, "limb": "mask"})
    if refine_limb:
        limb = _refine_limb(frames, centre, radius, limb_band)
        if limb is not None:
            centre, radius, limb_stats = limb
            stats.update(limb_stats, limb="image")
    k = frames.shape[0]
    highlights = np.empty((k, 2))
    peaks, blobs = [], []
    for i in range(k):  # one highlight per image; the pixel work inside is vectorised
        highlights[i], peak, size = _highlight(
            frames[i], mask, threshold=threshold, min_peak=min_peak, ambiguity_ratio=ambiguity_ratio, index=i
        )
        peaks.append(peak)
        blobs.append(size)
    nx = (highlights[:, 0] - centre[0]) / radius
    ny = (centre[1] - highlights[:, 1]) / radius
    rho2 = nx**2 + ny**2
    off = np.flatnonzero(rho2 >= 1.0)
    if off.size:
        raise CalibrationError(f"image(s) {off.tolist()}: highlight lies outside the fitted sphere")
    normals = np.column_stack([nx, ny, np.sqrt(1.0 - rho2)])
    lights = 2.0 * (normals @ VIEW)[:, None] * normals - VIEW
    stats.update({"peaks": peaks, "blob_pixels": blobs, "threshold": threshold})
    return CalibrationResult(DistantLights(lights), centre, float(radius), highlights, normals, stats)


# --------------------------------------------------------------------------- SVD (uncalibrated)


#: pixels per block of the SVD's Gram accumulation; pixels used for the uniform-albedo fit
_SVD_BLOCK = 1 << 16
_ALBEDO_FIT_PIXELS = 200_000


def _lit_pixels(flat: np.ndarray, mask: np.ndarray | None, lo: float, hi: float) -> np.ndarray:
    """Flat indices of the pixels whose every observation lies in ``(lo, hi)`` (and in ``mask``), blockwise."""
    k, n = flat.shape
    keep = np.empty(n, bool)
    for s in range(0, n, _SVD_BLOCK):
        sub = flat[:, s : s + _SVD_BLOCK]
        keep[s : s + _SVD_BLOCK] = ((sub > lo) & (sub < hi)).all(axis=0)
    if mask is not None:
        keep &= mask
    return np.flatnonzero(keep)


def _unit_quadratic_form(v: np.ndarray, what: str) -> np.ndarray:
    """Symmetric positive-definite ``M`` (3x3) with ``v_i^T M v_i ~ 1`` for the rows of ``v`` (least squares)."""
    rows = np.column_stack([
        v[:, 0] ** 2, 2 * v[:, 0] * v[:, 1], 2 * v[:, 0] * v[:, 2],
        v[:, 1] ** 2, 2 * v[:, 1] * v[:, 2], v[:, 2] ** 2,
    ])
    m6, *_ = np.linalg.lstsq(rows, np.ones(v.shape[0]), rcond=None)
    m = np.array([[m6[0], m6[1], m6[2]], [m6[1], m6[3], m6[4]], [m6[2], m6[4], m6[5]]])
    evals = np.linalg.eigvalsh(m)
    if evals.min() <= 1e-3 * evals.max():
        raise CalibrationError(
            f"the {what} assumption does not determine the lights for this stack (its constraint "
            f"is degenerate: eigenvalues {np.round(evals, 4).tolist()}); try another resolve "
            "option or give reference lights"
        )
    return m


def _sqrt_spd(m: np.ndarray) -> np.ndarray:
    """``A`` with ``A A^T = m`` for a symmetric positive-definite ``m``."""
    evals, evecs = np.linalg.eigh(m)
    return evecs * np.sqrt(evals)


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Proper rotation ``R`` (3x3) taking unit vector ``a`` to unit vector ``b``: ``R a = b``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: half turn about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _rank3_factors(flat: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rank-3 factors of the pixels ``idx`` of ``flat (k, h*w)``, and the Gram eigenvalues.

    Returns ``L_raw = U_3 S_3^(1/2)`` (k, 3), ``N_raw = S_3^(1/2) V_3^T``
    (3, n) float32 and the eigenvalues of ``I I^T``.

    The ``k x k`` Gram matrix is accumulated in float64 over pixel blocks
    (no float64 copy of the stack): the SVD of a short, wide matrix without
    forming ``V`` for all pixels at once. Eigenvalues are descending,
    clipped at 0 (the squared singular values).
    """
    k = flat.shape[0]
    gram = np.zeros((k, k))
    for s in range(0, idx.size, _SVD_BLOCK):
        sub = flat[:, idx[s : s + _SVD_BLOCK]].astype(np.float64)
        gram += sub @ sub.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0, None), evecs[:, order]
    sv = np.sqrt(evals)
    # eigh of the Gram matrix is exact to about k * eps * evals[0] (its rounding: singular values near
    # sqrt(k * eps) * sv[0] ~ 1e-8 sv[0] on exactly rank-deficient data); below ten times that is no signal
    if evals[2] <= 10 * k * np.finfo(np.float64).eps * evals[0]:
        raise CalibrationError("the images have rank < 3 (lights coplanar or all the same)")
    l_raw = evecs[:, :3] * np.sqrt(sv[:3])  # U_3 S_3^(1/2)
    # S_3^(1/2) V_3^T = S_3^(-1/2) U_3^T I, float32 like the frames, block by block
    proj = (evecs[:, :3].T / np.sqrt(sv[:3])[:, None]).astype(np.float32)
    n_raw = np.empty((3, idx.size), np.float32)
    for s in range(0, idx.size, _SVD_BLOCK):
        np.matmul(proj, flat[:, idx[s : s + _SVD_BLOCK]], out=n_raw[:, s : s + _SVD_BLOCK])
    return l_raw, n_raw, evals


def _resolve_ambiguity(resolve: str, l_raw: np.ndarray, n_raw: np.ndarray,
                       ref: np.ndarray | None) -> tuple[np.ndarray, str]:
    """The 3x3 ``A`` of :func:`estimate_lights_svd`'s ``resolve`` option, and what ambiguity it leaves (words)."""
    if resolve == "none":
        a = np.eye(3)
        ambiguity = "any invertible 3x3 A (L = L_raw A, N = A^-1 N_raw): nothing resolved"
    elif resolve == "reference":
        a, *_ = np.linalg.lstsq(l_raw, ref, rcond=None)
        ambiguity = "none left: A fitted to the reference lights (least squares)"
    else:
        if resolve == "intensity":
            a = _sqrt_spd(_unit_quadratic_form(l_raw, "equal-intensity"))
            assumed = "equal light intensities"
        else:
            step = max(1, n_raw.shape[1] // _ALBEDO_FIT_PIXELS)  # an even subsample is plenty for 6 unknowns
            a = _sqrt_spd(np.linalg.inv(_unit_quadratic_form(n_raw[:, ::step].T.astype(np.float64), "uniform-albedo")))
            assumed = "uniform albedo"
        l_eq = l_raw @ a
        if ref is not None:
            u, _, vt = np.linalg.svd(l_eq.T @ ref)
            a = a @ (u @ vt)
            ambiguity = f"none left: {assumed} assumed, rotation fitted to the reference lights"
        else:
            mean = l_eq.mean(axis=0)
            a = a @ _rotation_to(mean / np.linalg.norm(mean), VIEW).T
            ambiguity = (
                f"{assumed} assumed and the mean light put on +z: a rotation about the "
                "optical axis and a mirror image remain undetermined"
            )
    return a, ambiguity


def estimate_lights_svd(
    stack_or_frames,
    mask: np.ndarray | None = None,
    *,
    rank: int = 3,
    resolve: str = "intensity",
    reference_lights: np.ndarray | DistantLights | None = None,
    min_intensity: float = 0.02,
    max_intensity: float = 0.98,
) -> SVDResult:
    """Uncalibrated lights and pseudo-normals by a rank-3 SVD (Hayakawa 1994).

    The ``(k, n)`` matrix of the ``n`` usable pixels' intensities is
    factorised ``I = U S V^T`` and truncated to its first three singular
    values: ``L_raw = U_3 S_3^(1/2)`` (``k x 3``), ``N_raw = S_3^(1/2) V_3^T``
    (``3 x n``). For any invertible 3x3 ``A``, ``L = L_raw A`` and
    ``N = A^-1 N_raw`` explain the images equally well, so **the images alone
    determine lights and normals only up to that ``A``** (9 unknowns; 8 up to
    scale). Imposing integrability on ``N`` narrows it to the 3-parameter
    generalised bas-relief (GBR) family (Belhumeur et al. 1999), which still
    contains the convex/concave flip; nothing here resolves that from images.

    Parameters
    ----------
    stack_or_frames : ImageStack or (k, h, w) / (k, h, w, 3) array
        The object stack (its light model, if any, is ignored); k >= 3.
    mask : (h, w) bool array, optional
        Pixels to use (default: the stack's mask, else all).
    rank : int
        Truncation rank; only 3 is meaningful for Lambertian lights and kept
        as a parameter so the intent is explicit.
    resolve : {"none", "intensity", "albedo", "reference"}
        How ``A`` is chosen:

        ``"none"``
            ``A = I``: the raw factors (``ambiguity``: a full invertible 3x3).
        ``"intensity"``
            Assume every light has the same intensity: ``A A^T`` follows from
            ``||L_i|| = 1`` (linear least squares in its 6 entries, k >= 6).
        ``"albedo"``
            Assume every used pixel has the same albedo: ``(A A^T)^-1``
            follows from ``||N_j|| = 1`` over the pixels (Hayakawa 1994).

        Both leave ``A`` up to a rotation/reflection. With ``reference_lights``
        that orthogonal part is fitted to them (orthogonal Procrustes);
        without, the mean light is rotated onto +z, leaving **a rotation about
        the optical axis (and a mirror image) undetermined**. Either
        assumption can be degenerate for a given rig (lights on a narrow cone
        barely constrain their intensity form); that raises CalibrationError.

        ``"reference"``
            Fit the full ``A`` to ``reference_lights`` by linear least squares
            (no assumption on intensities; needs the reference).
    reference_lights : (k, 3) array or DistantLights, optional
        Known lights for ``"reference"`` or to fix the rotation for ``"equal"``.
    min_intensity, max_intensity : float
        Only pixels whose every observation lies in this range are used
        (shadows and highlights break the rank-3 model).

    Returns
    -------
    SVDResult
        ``stats['reference_mean_deg']`` is the mean angle to the reference
        lights when one was given.

    Raises
    ------
    CalibrationError
        Too few usable pixels or lights, or an unsatisfiable constraint.
    ValueError
        Bad shapes or options.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> l = np.column_stack([rng.uniform(-.5, .5, (8, 2)), np.ones(8)])
    >>> l /= np.linalg.norm(l, axis=1, keepdims=True)
    >>> n = rng.normal(size=(3, 500)); n[2] = np.abs(n[2]) + 1; n /= np.linalg.norm(n, axis=0)
    >>> res = estimate_lights_svd((l @ n * 0.7).reshape(8, 20, 25), reference_lights=l)
    >>> bool(angular_errors_deg(res.lights.directions, l).max() < 1e-3)
    True
    """
    frames, mask = _frames_and_mask(stack_or_frames, mask)
    if rank != 3:
        raise ValueError(f"only rank 3 (Lambertian lights) is supported, got {rank}")
    if resolve not in ("none", "intensity", "albedo", "reference"):
        raise ValueError(f"resolve must be 'none', 'intensity', 'albedo' or 'reference', got {resolve!r}")
    k, h, w = frames.shape
    need = 6 if resolve == "intensity" else 3
    if k < need:
        raise CalibrationError(f"SVD light estimation with resolve={resolve!r} needs >= {need} images, got {k}")
    ref = None
    if reference_lights is not None:
        ref = reference_lights.directions if isinstance(reference_lights, DistantLights) else np.asarray(reference_lights, float)
        if ref.shape != (k, 3):
            raise ValueError(f"reference_lights must be ({k}, 3), got {ref.shape}")
        ref = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    if resolve == "reference" and ref is None:
        raise ValueError("resolve='reference' needs reference_lights")

    flat = frames.reshape(k, h * w)
    idx = _lit_pixels(flat, None if mask is None else mask.ravel(), min_intensity, max_intensity)
    if idx.size < 10 * k:
        raise CalibrationError(
            f"only {idx.size} pixels are lit in every image within ({min_intensity}, {max_intensity}); "
            f"need >= {10 * k}"
        )
    l_raw, n_raw, evals = _rank3_factors(flat, idx)
    sv = np.sqrt(evals)
    a, ambiguity = _resolve_ambiguity(resolve, l_raw, n_raw, ref)
    if np.linalg.matrix_rank(a) < 3:
        raise CalibrationError("the fitted transform is singular")
    lights_vec = l_raw @ a
    normals_vec = np.linalg.inv(a).astype(np.float32) @ n_raw
    if resolve == "none" and np.median(normals_vec[2]) < 0:
        # (L A)(A^-1 N) is unchanged by A -> -A; pick the sign with normals facing the camera
        a, lights_vec, normals_vec = -a, -lights_vec, -normals_vec
    norms = np.linalg.norm(lights_vec, axis=1)
    if np.any(norms <= 1e-12 * norms.max()):
        raise CalibrationError("an estimated light vector is zero")
    lights = DistantLights(lights_vec, norms / norms.max())
    # pseudo-normals consistent with the normalised intensities (I = lights.matrix() @ b)
    pseudo = np.zeros((h * w, 3), np.float32)
    pseudo[idx] = (normals_vec * norms.max()).T
    stats = {
        "singular_values": sv.tolist(),
        "rank3_energy": float(evals[:3].sum() / max(evals.sum(), 1e-300)),
        "pixels_used": int(idx.size),
        "resolve": resolve,
    }
    if ref is not None:
        err = angular_errors_deg(lights.directions, ref)
        stats["reference_mean_deg"] = float(err.mean())
        stats["reference_max_deg"] = float(err.max())
    return SVDResult(lights, pseudo.reshape(h, w, 3), ambiguity, a, stats)
