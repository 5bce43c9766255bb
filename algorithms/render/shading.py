"""Vectorised shading: Lambertian + Blinn-Phong lobe, attached and cast shadows.

For light ``j`` and pixel ``p`` with scaled light vector ``v = E l`` (``E``
the irradiance factor, ``l`` the unit direction to the light, exactly what
``lights.pixel_vectors`` gives the solvers) and view direction ``+z``
(orthographic camera):

    I = vis * E * ( albedo * max(0, n.l) + ks * max(0, n.h) ** shininess * [n.l > 0] )

with ``h = (l + z) / |l + z|`` the half vector [2]_ and ``vis`` the cast-shadow
visibility from horizon marching over the height field. The Lambertian term
is ``albedo * max(0, n.v)``, so a shadow-free, specular-free render is exactly
the model the least-squares solver inverts [1]_.

Light vectors are those of the flat part plane (the solvers' assumption); the
relief height changes them by at most ``height / working_distance`` (< 0.3 %
for 0.3 mm relief at 100 mm).

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 1980.
.. [2] J. F. Blinn, "Models of light reflection for computer synthesized
   pictures", SIGGRAPH 1977.
"""

from __future__ import annotations

import cv2
import numpy as np

from algorithms.lights import LightModel

__all__ = ["light_field", "cast_shadow_visibility", "shade"]


def _grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    return np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")


def light_field(lights: LightModel, j: int, shape: tuple[int, int]) -> np.ndarray:
    """``(h, w, 3)`` float32 scaled light vectors of light ``j`` at every pixel."""
    h, w = shape
    if lights.is_distant:
        return np.broadcast_to(lights.matrix()[j], (h, w, 3))
    rows, cols = np.divmod(np.arange(h * w), w)
    return lights.subset([j]).pixel_vectors(rows, cols, shape)[:, 0, :].reshape(h, w, 3)


def cast_shadow_visibility(height_px: np.ndarray, l_unit: np.ndarray, *, max_steps: int = 256) -> np.ndarray:
    """``(h, w)`` bool: True where the light is not blocked by the height field.

    Horizon marching: from every pixel step along the image-plane direction
    of the light; the pixel is shadowed when the surface at distance ``s``
    rises above the ray, ``z(p + s d) > z(p) + s tan(elevation)``. All pixels
    march together (one bilinear ``cv2.remap`` per step); steps are 1 px up to
    16 px, then grow by 1/16 of the distance, and stop at the distance where
    the ray clears the highest point of the field.

    Parameters
    ----------
    height_px : (h, w) float32
        Height field in pixel units (height in mm / pixel size in mm).
    l_unit : (3,) or (h, w, 3)
        Unit direction towards the light (x right, y up, z up).
    max_steps : int
        Upper bound on the number of marching steps.
    """
    h, w = height_px.shape
    l = np.asarray(l_unit, dtype=np.float32)
    lx, ly, lz = l[..., 0], l[..., 1], l[..., 2]
    horiz = np.sqrt(lx * lx + ly * ly)
    flat = horiz < 1e-6
    safe = np.where(flat, 1, horiz)
    dcol = np.where(flat, 0, lx / safe).astype(np.float32)
    drow = np.where(flat, 0, -ly / safe).astype(np.float32)
    tan_e = np.where(flat, np.inf, lz / safe).astype(np.float32)
    below = tan_e <= 0
    rise = float(height_px.max() - height_px.min())
    positive = tan_e[tan_e > 0]
    if rise <= 0 or positive.size == 0:
        return np.broadcast_to(~below, (h, w)).copy()
    s_max = min(rise / float(positive.min()), float(np.hypot(h, w)))
    rows, cols = _grid((h, w))
    excess = np.full((h, w), -np.inf, np.float32)
    s, steps = 1.0, 0
    while s <= s_max and steps < max_steps:
        mx = cols + np.float32(s) * dcol
        my = rows + np.float32(s) * drow
        ahead = cv2.remap(height_px, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        np.maximum(excess, ahead - height_px - np.float32(s) * tan_e, out=excess)
        s += max(1.0, s / 16)
        steps += 1
    return (excess <= 1e-3) & ~below


def shade(
    normals: np.ndarray,
    albedo: np.ndarray,
    lights: LightModel,
    j: int,
    *,
    ks: np.ndarray | None = None,
    shininess: float | np.ndarray = 1.0,
    height_px: np.ndarray | None = None,
) -> np.ndarray:
    """``(h, w)`` float32 radiance of one light (see module docstring).

    ``ks=None`` leaves out the specular lobe; ``height_px=None`` leaves out
    cast shadows (attached shadows, ``n.l <= 0``, are always dark).
    """
    v = light_field(lights, j, albedo.shape)
    e = np.sqrt(np.einsum("hwc,hwc->hw", v, v))
    l = v / np.maximum(e, 1e-30)[..., None]
    ndotl = np.einsum("hwc,hwc->hw", normals, l)
    lit = ndotl > 0
    out = albedo * e * np.maximum(ndotl, 0)
    if ks is not None:
        half = l + np.array([0, 0, 1], np.float32)
        half /= np.maximum(np.sqrt(np.einsum("hwc,hwc->hw", half, half)), 1e-30)[..., None]
        ndoth = np.clip(np.einsum("hwc,hwc->hw", normals, half), 0, 1)
        power = np.float32(shininess) if np.isscalar(shininess) else shininess
        out += np.where(lit, ks * e * ndoth**power, 0)
    if height_px is not None:
        out *= cast_shadow_visibility(height_px, l)
    return out.astype(np.float32, copy=False)
