"""Station calibration targets: finding a chrome sphere, flat-field gain maps.

Two captures a station makes of a known target, besides the part itself:

:func:`sphere_mask`
    Segments a chrome (mirror) sphere on a dark background from its stack,
    so :func:`algorithms.calibrate.chrome_sphere_lights` can fit it without
    a hand-drawn mask.
:func:`flat_field`
    From a stack of a flat white Lambertian card filling the field, the
    per-light *gain map* ``G_j(x) = I_j(x) / P_j(x)``: measured over
    predicted, where ``P_j(x) = albedo * max(0, v_j(x) . z)`` is what the
    light model says a flat card with normal ``+z`` shows (``v_j`` the scaled
    light vector of :meth:`~algorithms.lights.DistantLights.pixel_vectors`,
    inverse-square fall-off and anisotropy included for near-field lights).
    ``G`` holds whatever the model does not: vignetting (common to every
    light), LED emission patterns and intensity errors (per light). It is
    smooth, so it is measured on a coarse grid (block means), which also
    averages out the sensor noise.
:func:`apply_flat_field`
    Divides each frame by its gain map (bilinear up-sampling), so a stack
    behaves as if lit and seen exactly as the light model says.

Gains are normalised so that their median over all lights and cells is 1:
corrected frames keep their overall brightness (and stay within the sensor's
[0, 1] range as far as possible), while relative light intensities and the
spatial non-uniformity are removed. The absolute response of the white card
(camera gain x exposure x card albedo) is kept as ``FlatField.scale``.

Conventions as everywhere: x right, y up, z towards the camera; shapes
``(h, w)``, frames ``(k, h, w)`` or ``(k, h, w, 3)``.

References
----------
.. [1] D. A. Forsyth, J. Ponce, "Computer Vision: A Modern Approach", 2nd ed.,
   2012, section 2.2 (vignetting, radiometric calibration).
.. [2] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 1980 (relative light
   intensities must be known for the albedo-scaled normal).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from algorithms.errors import CalibrationError, CountMismatchError, SizeMismatchError
from algorithms.lights import LightModel
from algorithms.stack import ImageStack

__all__ = ["FlatField", "sphere_mask", "flat_field", "apply_flat_field"]


def _otsu(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of ``values`` (1-D float): maximises the between-class variance."""
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return hi
    hist, edges = np.histogram(values, bins=bins, range=(lo, hi))
    p = hist.astype(np.float64) / hist.sum()
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centres)
    mt = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m0) ** 2 / (w0 * (1 - w0))
    between[~np.isfinite(between)] = -1
    return float(edges[int(np.argmax(between)) + 1])


def sphere_mask(images, *, blur_px: float = 2.0, min_fraction: float = 0.05) -> np.ndarray:
    """``(h, w)`` bool mask of a chrome sphere on a dark background.

    The brightest value of each pixel over all lights (the sphere's faint
    diffuse reflection reaches every point of it from some light) is
    Gaussian-smoothed by ``blur_px``, clipped at its 99th percentile (the
    highlights would dominate the histogram) and split by Otsu's threshold;
    the largest connected bright region, holes filled, is the sphere.

    Parameters
    ----------
    images : (k, h, w) or (k, h, w, 3) array, or ImageStack
        The chrome-sphere stack, linear intensity.
    blur_px : float
        Gaussian sigma in pixels applied before thresholding (noise).
    min_fraction : float
        The region must cover at least this fraction of the image.

    Raises
    ------
    CalibrationError
        Nothing sphere-like is found (no contrast, or a region that is too small).
    """
    import cv2
    from scipy import ndimage

    frames = images.frames if isinstance(images, ImageStack) else np.asarray(images, np.float32)
    if frames.ndim == 4:
        frames = frames.mean(axis=-1)
    if frames.ndim != 3:
        raise ValueError(f"images must be (k, h, w) or (k, h, w, 3), got shape {frames.shape}")
    peak = frames.max(axis=0).astype(np.float32)
    if blur_px > 0:
        peak = cv2.GaussianBlur(peak, (0, 0), blur_px)
    np.minimum(peak, np.float32(np.percentile(peak, 99)), out=peak)
    cut = _otsu(peak.ravel())
    labels, n = ndimage.label(peak > cut)
    if n == 0:
        raise CalibrationError("no chrome sphere found: the images have no bright region against the background")
    sizes = np.bincount(labels.ravel())[1:]
    mask = ndimage.binary_fill_holes(labels == int(np.argmax(sizes)) + 1)
    if mask.mean() < min_fraction:
        raise CalibrationError(f"no chrome sphere found: the brightest region covers {mask.mean():.2%} of the "
                               f"image (< {min_fraction:.0%})")
    return mask


@dataclass
class FlatField:
    """Per-light gain maps from a flat white card (see the module docstring).

    Attributes
    ----------
    gains : (k, gh, gw) float32
        Measured over predicted response on a coarse grid (cell means),
        normalised to median 1 over all lights and cells.
    shape : (h, w)
        Frame shape the maps belong to.
    scale : float
        The median before normalisation: the card's absolute response
        relative to the light model (camera gain x exposure x card albedo).
    stats : dict
        ``relative_intensity`` (median gain per light), ``p05`` / ``p95``
        (5th / 95th percentile of each light's map), ``grid`` (``[gh, gw]``).
    """

    gains: np.ndarray
    shape: tuple[int, int]
    scale: float
    stats: dict = field(default_factory=dict)

    @property
    def k(self) -> int:
        return self.gains.shape[0]


def _grid_shape(shape: tuple[int, int], grid: int) -> tuple[int, int]:
    h, w = shape
    f = min(1.0, grid / max(h, w))
    return max(1, int(round(h * f))), max(1, int(round(w * f)))


def _predicted(lights: LightModel, shape: tuple[int, int], grid_shape: tuple[int, int]) -> np.ndarray:
    """``(k, gh, gw)``: the model's radiance of a flat white card (``n = +z``) at the grid cell centres."""
    (h, w), (gh, gw) = shape, grid_shape
    rows = (np.arange(gh) + 0.5) * (h / gh) - 0.5
    cols = (np.arange(gw) + 0.5) * (w / gw) - 0.5
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    vz = np.asarray(lights.pixel_vectors(rr.ravel(), cc.ravel(), shape))[:, :, 2]  # (n, k)
    return np.maximum(vz, 0).T.reshape(lights.k, gh, gw).astype(np.float64)


def flat_field(stack: ImageStack, *, grid: int = 64, albedo: float = 1.0) -> FlatField:
    """Gain maps of ``stack``, a capture of a flat white card under each light.

    Parameters
    ----------
    stack : ImageStack
        Dark-subtracted frames of the card (colour is averaged to grey) and
        the light model the station uses.
    grid : int
        Long side of the gain grid in cells (each cell is a block mean).
    albedo : float
        The card's albedo (1: perfect white; only changes ``scale``).

    Raises
    ------
    CalibrationError
        A light predicted not to reach the card, or a frame with (nearly) no
        signal somewhere (a dead LED, a card not filling the field).
    """
    import cv2

    if stack.lights is None:
        raise CalibrationError("flat-field calibration needs the station's light model")
    if grid < 1:
        raise ValueError(f"grid must be >= 1 cell, got {grid}")
    frames = stack.as_grey().frames
    shape = stack.shape
    gshape = _grid_shape(shape, grid)
    measured = np.stack([cv2.resize(f, gshape[::-1], interpolation=cv2.INTER_AREA) for f in frames]).astype(np.float64)
    pred = albedo * _predicted(stack.lights, shape, gshape)
    if np.any(pred <= 1e-9):
        j = int(np.flatnonzero((pred <= 1e-9).reshape(stack.k, -1).any(axis=1))[0])
        raise CalibrationError(f"light {j}: the light model says it does not reach part of the card")
    ratio = measured / pred
    floor = 0.02 * np.median(ratio)
    dark = ratio <= floor
    if np.any(dark):
        j = int(np.flatnonzero(dark.reshape(stack.k, -1).any(axis=1))[0])
        raise CalibrationError(f"light {j}: the card is dark in {int(dark[j].sum())} of {dark[j].size} grid cells "
                               "(a dead LED, or a card that does not fill the field?)")
    scale = float(np.median(ratio))
    gains = (ratio / scale).astype(np.float32)
    flat = gains.reshape(stack.k, -1)
    stats = {
        "relative_intensity": np.median(flat, axis=1).round(5).tolist(),
        "p05": np.percentile(flat, 5, axis=1).round(5).tolist(),
        "p95": np.percentile(flat, 95, axis=1).round(5).tolist(),
        "grid": list(gshape),
    }
    return FlatField(gains, (int(shape[0]), int(shape[1])), scale, stats)


def apply_flat_field(stack: ImageStack, ff: FlatField, *, saturation: float = 0.98) -> ImageStack:
    """A copy of ``stack`` with frame ``j`` divided by gain map ``j``.

    Pixels at or above ``saturation`` keep their value (they stay marked as
    saturated); the result is clipped to [0, 1] (the sensor range). The
    dark and ambient frames are left as they are. ``meta["flat_field"]``
    records the correction.

    Raises
    ------
    CountMismatchError, SizeMismatchError
        The maps are for another number of lights or another frame shape.
    """
    import cv2

    if ff.k != stack.k:
        raise CountMismatchError(f"flat field has {ff.k} gain maps for {stack.k} frames")
    if tuple(ff.shape) != stack.shape:
        raise SizeMismatchError(f"flat field is for {tuple(ff.shape)} frames, the stack has {stack.shape}")
    h, w = stack.shape
    out = np.empty_like(stack.frames)
    for j in range(stack.k):  # one gain map per light; the pixel work is vectorised
        inv = 1.0 / cv2.resize(ff.gains[j], (w, h), interpolation=cv2.INTER_LINEAR)
        f = stack.frames[j]
        if f.ndim == 3:
            inv = inv[..., None]
        np.multiply(f, inv, out=out[j])
        np.copyto(out[j], f, where=f >= saturation)
    np.clip(out, 0, 1, out=out)
    meta = dict(stack.meta, flat_field={"grid": list(ff.gains.shape[1:]), "scale": ff.scale})
    return replace(stack, frames=out, meta=meta)
