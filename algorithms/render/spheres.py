"""Spheres with analytic ground truth: a Lambertian one and a chrome (mirror) one.

The sphere of radius ``R = radius_frac * min(h, w)`` pixels sits centred in
the image on a black background; its visible hemisphere has height
``sqrt(R^2 - r^2)`` (mm) above the background plane and normal
``(x, y, sqrt(R^2 - r^2)) / R`` (x right, y up, pixel units). The mask is the
disc ``r < R``. Spheres are convex, so they have attached shadows only.
"""

from __future__ import annotations

import numpy as np

from algorithms.lights import LightModel
from algorithms.render.rigs import rig_lights
from algorithms.render.scene import Scene, Surface, render_scene
from algorithms.render.shading import light_field

__all__ = ["sphere_surface", "lambertian_sphere", "chrome_sphere", "lit_by_all"]

#: pixel size on the part used for the spheres, mm
SPHERE_PIXEL_SIZE_MM = 0.1
CHROME_ALBEDO = 0.02
CHROME_KS = 1.0
CHROME_SHININESS = 4000.0


def sphere_surface(
    size: int | tuple[int, int] = 128,
    *,
    radius_frac: float = 0.4,
    chrome: bool = False,
    albedo: float = 0.8,
    pixel_size_mm: float = SPHERE_PIXEL_SIZE_MM,
) -> Surface:
    """A sphere centred in a ``size x size`` (or ``(h, w)``) image.

    Parameters
    ----------
    size : int or (h, w)
        Image side in pixels (>= 8), or the image shape.
    radius_frac : float
        Sphere radius as a fraction of ``min(h, w)``, in (0, 0.5].
    chrome : bool
        A mirror sphere: diffuse albedo 0.02 and a very narrow lobe (shininess
        4000, ``ks = 1``) that images each light as a small bright spot.
        Otherwise Lambertian with ``albedo``, no lobe.
    albedo : float
        Diffuse albedo of the Lambertian sphere, in (0, 1].
    pixel_size_mm : float
        Pixel size on the part, mm (sets ``depth_mm``).
    """
    shape = (size, size) if isinstance(size, (int, np.integer)) else tuple(size)
    if len(shape) != 2 or not all(isinstance(n, (int, np.integer)) and n >= 8 for n in shape):
        raise ValueError(f"size must be an int >= 8 pixels or (h, w) of such ints, got {size!r}")
    h, w = (int(n) for n in shape)
    if not (0 < radius_frac <= 0.5):
        raise ValueError(f"radius_frac must be in (0, 0.5], got {radius_frac}")
    if not (0 < albedo <= 1):
        raise ValueError(f"albedo must be in (0, 1], got {albedo}")
    if not (np.isfinite(pixel_size_mm) and pixel_size_mm > 0):
        raise ValueError(f"pixel_size_mm must be > 0, got {pixel_size_mm}")
    r_px = radius_frac * min(h, w)
    x = (np.arange(w) - (w - 1) / 2)[None, :] / r_px
    y = ((h - 1) / 2 - np.arange(h))[:, None] / r_px
    rho2 = x * x + y * y
    mask = rho2 < 1
    z = np.sqrt(np.clip(1 - rho2, 0, None))
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 0] = np.where(mask, x, 0)
    normals[..., 1] = np.where(mask, y, 0)
    normals[..., 2] = np.where(mask, z, 1)
    diffuse = CHROME_ALBEDO if chrome else albedo
    return Surface(
        normals=normals,
        depth_mm=(z * r_px * pixel_size_mm).astype(np.float32),
        albedo=np.where(mask, np.float32(diffuse), 0).astype(np.float32),
        mask=mask,
        pixel_size_mm=pixel_size_mm,
        specular=np.where(mask, np.float32(CHROME_KS if chrome else 0.0), 0).astype(np.float32),
        shininess=CHROME_SHININESS if chrome else 1.0,
        meta={"scene": "chrome_sphere" if chrome else "lambertian_sphere", "radius_px": float(r_px)},
    )


def lit_by_all(surface: Surface, lights: LightModel) -> np.ndarray:
    """``(h, w)`` bool: mask pixels that face every light (``n . l > 0`` for all)."""
    ok = surface.mask.copy()
    planar = np.moveaxis(surface.normals, -1, 0)
    for j in range(lights.k):
        ok &= np.einsum("chw,chw->hw", planar, light_field(lights, j, surface.shape)) > 0
    return ok


def _pixel_size(lights, pixel_size_mm) -> float:
    """The given pixel size, else a near-field model's own, else the sphere default."""
    if pixel_size_mm is not None:
        return pixel_size_mm
    return getattr(lights, "pixel_size_mm", None) or SPHERE_PIXEL_SIZE_MM


def _default_lights(lights, size, ps) -> tuple[LightModel, str | None]:
    if lights is None:
        return rig_lights("distant12", (size, size), ps), "distant12"
    return lights, None


def lambertian_sphere(
    size: int = 128,
    lights: LightModel | None = None,
    *,
    shadows: bool = True,
    noise_sigma: float = 0.0,
    seed: int = 0,
    radius_frac: float = 0.4,
    albedo: float = 0.8,
    pixel_size_mm: float | None = None,
) -> Scene:
    """A Lambertian sphere rendered under ``lights`` (default ``distant12``).

    Parameters
    ----------
    shadows : bool
        True: the stack mask is the whole disc, so pixels near the limb hold
        attached-shadow (zero) observations. False: the stack mask keeps only
        pixels lit by every light (``n . l > 0``), a shadow-free problem
        on which least squares is exact. Frames are identical either way.
    noise_sigma, seed : see :func:`~algorithms.render.scene.render_scene`.
    pixel_size_mm : float, optional
        Default: a near-field model's own pixel size, else 0.1 mm.

    Examples
    --------
    >>> scene = lambertian_sphere(32)
    >>> scene.stack.frames.shape, bool(scene.mask[16, 16])
    ((12, 32, 32), True)
    """
    pixel_size_mm = _pixel_size(lights, pixel_size_mm)
    surface = sphere_surface(size, radius_frac=radius_frac, albedo=albedo, pixel_size_mm=pixel_size_mm)
    lights, rig = _default_lights(lights, size, pixel_size_mm)
    mask = None if shadows else lit_by_all(surface, lights)
    return render_scene(
        surface, lights, specular=False, cast_shadows=False, noise_sigma=noise_sigma, seed=seed, mask=mask, rig=rig
    )


def chrome_sphere(
    size: int = 256,
    lights: LightModel | None = None,
    *,
    radius_frac: float = 0.4,
    noise_sigma: float = 0.0,
    seed: int = 0,
    pixel_size_mm: float | None = None,
) -> Scene:
    """A mirror sphere under ``lights`` (default ``distant12``): one small highlight per light.

    The highlight of light ``l`` sits where the normal is the half vector
    ``(l + v) / |l + v|`` with ``v = +z``, which is what chrome-sphere
    calibration inverts. The stack mask is the sphere's disc. ``pixel_size_mm``
    defaults as in :func:`lambertian_sphere`.
    """
    pixel_size_mm = _pixel_size(lights, pixel_size_mm)
    surface = sphere_surface(size, radius_frac=radius_frac, chrome=True, pixel_size_mm=pixel_size_mm)
    lights, rig = _default_lights(lights, size, pixel_size_mm)
    return render_scene(
        surface, lights, specular=True, cast_shadows=False, noise_sigma=noise_sigma, seed=seed, rig=rig
    )
