"""A flat, uniform Lambertian card: the flat-field calibration target.

The card fills the image, lies in the part plane (``depth_mm = 0``, normal
``+z`` everywhere, so no shadows) and reflects diffusely with one albedo and
no specular lobe. Under a light model its image is exactly what the model
predicts for ``n = (0, 0, 1)`` times the albedo; any difference in a real
capture is the station's own non-uniformity (vignetting, LED emission
patterns, light intensity errors), which flat-field calibration measures.
"""

from __future__ import annotations

import numpy as np

from algorithms.render.scene import Surface

__all__ = ["flat_surface"]


def flat_surface(shape: tuple[int, int], *, pixel_size_mm: float, albedo: float = 1.0) -> Surface:
    """A white (``albedo``) flat Lambertian card of ``shape = (h, w)`` pixels.

    Parameters
    ----------
    shape : (h, w)
        Image shape in pixels.
    pixel_size_mm : float
        Pixel size on the part, mm (must match a near-field light model's).
    albedo : float
        Diffuse albedo in (0, 1] (1: a perfect white reference).

    Examples
    --------
    >>> card = flat_surface((4, 6), pixel_size_mm=0.1)
    >>> card.shape, float(card.albedo.min()), card.normals[0, 0].tolist()
    ((4, 6), 1.0, [0.0, 0.0, 1.0])
    """
    h, w = (int(n) for n in shape)
    if h < 1 or w < 1:
        raise ValueError(f"shape must be (h, w) with h, w >= 1, got {shape!r}")
    if not 0 < albedo <= 1:
        raise ValueError(f"albedo must be in (0, 1], got {albedo}")
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = 1
    return Surface(
        normals=normals,
        depth_mm=np.zeros((h, w), np.float32),
        albedo=np.full((h, w), albedo, np.float32),
        mask=np.ones((h, w), bool),
        pixel_size_mm=pixel_size_mm,
        specular=np.zeros((h, w), np.float32),
        meta={"scene": "flat_card", "albedo": float(albedo)},
    )
