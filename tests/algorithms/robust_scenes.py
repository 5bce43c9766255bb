"""Private ground-truth scenes for the robust-solver tests.

A flat plate carrying hemispherical domes, under distant lights: Lambertian
shading with attached shadows, a Blinn-Phong specular lobe and the cast
shadows the domes throw onto the plate (analytic ray-sphere test). Used until
``algorithms.render`` offers an equivalent; everything is vectorised.
"""

from __future__ import annotations

import numpy as np

from algorithms.lights import DistantLights
from algorithms.stack import ImageStack


def hemisphere_lights(k: int, *, min_elevation_deg: float = 25.0, seed: int = 0) -> np.ndarray:
    """``(k, 3)`` unit directions spread over the hemisphere above ``min_elevation_deg``.

    A Fibonacci spiral in ``z = sin(elevation)`` with a seeded azimuth phase.
    """
    z_lo = np.sin(np.radians(min_elevation_deg))
    j = np.arange(k) + 0.5
    z = z_lo + (1 - z_lo) * j / k
    phi = j * np.pi * (3 - np.sqrt(5)) + np.random.default_rng(seed).uniform(0, 2 * np.pi)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


class Scene:
    """Stack plus ground truth (``normals (h, w, 3)``, ``albedo (h, w)``, ``outliers (k, h, w)``)."""

    def __init__(self, stack, normals, albedo, outliers):
        self.stack = stack
        self.normals = normals
        self.albedo = albedo
        self.outliers = outliers


def domes_scene(
    size: int = 96,
    k: int = 24,
    *,
    specular: float = 1.5,
    shininess: float = 100.0,
    cast_shadows: bool = True,
    noise: float = 0.0,
    intensities: np.ndarray | None = None,
    seed: int = 0,
) -> Scene:
    """Render the domes plate (unit = one pixel; the plate is ``z = 0``).

    Parameters
    ----------
    size : int
        Image side in pixels.
    k : int
        Number of distant lights.
    specular : float
        Peak specular intensity relative to a unit diffuse albedo.
    shininess : float
        Blinn-Phong exponent.
    cast_shadows : bool
        Domes throw shadows onto the plate.
    noise : float
        Std. dev. of additive Gaussian noise (linear units).
    """
    rng = np.random.default_rng(seed)
    dirs = hemisphere_lights(k, seed=seed)
    inten = np.ones(k) if intensities is None else np.asarray(intensities, float)
    # three domes (centre x, centre y, radius) in pixels, y up
    s = size
    domes = np.array([[0.3 * s, 0.62 * s, 0.2 * s], [0.7 * s, 0.68 * s, 0.14 * s], [0.55 * s, 0.25 * s, 0.17 * s]])
    rows, cols = np.mgrid[0:s, 0:s].astype(np.float64)
    x = cols + 0.5
    y = (s - rows) - 0.5
    n = np.zeros((s, s, 3))
    n[..., 2] = 1
    zs = np.zeros((s, s))
    on_dome = np.zeros((s, s), bool)
    for cx, cy, r in domes:
        d2 = (x - cx) ** 2 + (y - cy) ** 2
        inside = d2 < (0.98 * r) ** 2
        z = np.sqrt(np.maximum(r * r - d2, 0))
        n[inside] = np.stack([x - cx, y - cy, z], -1)[inside] / r
        zs[inside] = z[inside]
        on_dome |= inside
    albedo = 0.55 + 0.35 * np.sin(x / 7.0) * np.cos(y / 11.0) + 0.05 * rng.standard_normal((s, s))
    albedo = np.clip(albedo, 0.15, 1.0)
    shade = np.einsum("hwc,kc->khw", n, dirs)
    diffuse = np.maximum(shade, 0) * albedo[None]
    half = dirs + np.array([0, 0, 1.0])
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    nh = np.maximum(np.einsum("hwc,kc->khw", n, half), 0)
    spec = specular * nh**shininess * (shade > 0)
    img = diffuse + spec
    shadow = np.zeros(img.shape, bool)
    if cast_shadows:
        p = np.stack([x, y, zs], -1)
        for cx, cy, r in domes:
            oc = p - np.array([cx, cy, 0.0])
            # ray p + t d hits the sphere for some t > 0: |oc + t d|^2 = r^2
            b = np.einsum("hwc,kc->khw", oc, dirs)
            c = np.einsum("hwc,hwc->hw", oc, oc) - r * r
            disc = b * b - c[None]
            t_far = -b + np.sqrt(np.maximum(disc, 0))
            shadow |= (disc > 0) & (t_far > 1e-6) & ((-b - np.sqrt(np.maximum(disc, 0))) > 1e-6)
    img[shadow] = 0
    img *= inten[:, None, None]
    if noise:
        img += noise * rng.standard_normal(img.shape)
    outliers = shadow | (spec * inten[:, None, None] > 0.02 * diffuse.max())
    stack = ImageStack(img.astype(np.float32), DistantLights(dirs, inten))
    return Scene(stack, n.astype(np.float32), albedo.astype(np.float32), outliers)


def angular_error_deg(normals: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel angle (degrees) between two normal maps over ``mask``."""
    dot = np.clip(np.einsum("...c,...c->...", normals, truth), -1, 1)
    err = np.degrees(np.arccos(dot))
    return err if mask is None else err[mask]
