"""Vectorised shading: Lambertian + Blinn-Phong lobe, attached and cast shadows.

For light ``j`` and pixel ``p`` with scaled light vector ``v = E l`` (``E``
the irradiance factor, ``l`` the unit direction to the light: what
``lights.pixel_vectors`` gives the solvers, interpolated from an 8-pixel grid
with relative error < 1e-4) and view direction ``+z``
(orthographic camera):

    I = vis * E * ( albedo * max(0, n.l) + ks * max(0, n.h) ** shininess * [n.l > 0] )

with ``h = (l + z) / |l + z|`` the half vector [2]_ and ``vis`` the cast-shadow
visibility from horizon marching over the height field. The Lambertian term
is ``albedo * max(0, n.v)``, so a shadow-free, specular-free render is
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


#: spacing (px) of the grid on which near-field light vectors are evaluated
#: before bilinear interpolation; the vectors vary on the scale of the
#: working distance, so the relative interpolation error is below
#: ``(8 px * pixel size / distance)^2`` (2e-5 at 0.05 mm, 100 mm)
LIGHT_GRID_PX = 8


def light_field(lights: LightModel, j: int, shape: tuple[int, int]) -> np.ndarray:
    """``(3, h, w)`` float32 planes of the scaled light vector of light ``j``.

    Distant models give constant planes (a broadcast view). Near-field models
    are evaluated with ``lights.pixel_vectors`` on a grid every
    :data:`LIGHT_GRID_PX` pixels and interpolated bilinearly.
    """
    h, w = shape
    if lights.is_distant:
        return np.broadcast_to(lights.matrix()[j][:, None, None], (3, h, w))
    step = LIGHT_GRID_PX
    gr = np.arange(0, h - 1 + step, step)
    gc = np.arange(0, w - 1 + step, step)
    rr, cc = np.meshgrid(gr, gc, indexing="ij")
    coarse = lights.subset([j]).pixel_vectors(rr.ravel(), cc.ravel(), shape)[:, 0, :]
    coarse = coarse.reshape(gr.size, gc.size, 3)
    my = (np.arange(h, dtype=np.float32) / step)[:, None].repeat(w, 1)
    mx = (np.arange(w, dtype=np.float32) / step)[None, :].repeat(h, 0)
    fine = cv2.remap(coarse, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(np.moveaxis(fine, -1, 0))


def cast_shadow_visibility(height_px: np.ndarray, l_unit, *, max_steps: int = 256) -> np.ndarray:
    """``(h, w)`` bool: True where the light is not blocked by the height field.

    Horizon marching: from every pixel step along the image-plane direction
    of the light; the pixel is shadowed when the surface at distance ``s``
    rises above the ray, ``z(p + s d) > z(p) + s tan(elevation)``. All pixels
    march together (one bilinear ``cv2.remap`` per step) after a dilation of
    the field has ruled out pixels nothing nearby can overshadow; steps are 1 px up to
    16 px, then grow by 1/16 of the distance, and stop at the distance where
    the ray clears the highest point of the field.

    Parameters
    ----------
    height_px : (h, w) float32
        Height field in pixel units (height in mm / pixel size in mm).
    l_unit : (3,) or (3, h, w)
        Unit direction towards the light (x right, y up, z up), constant or per pixel.
    max_steps : int
        Upper bound on the number of marching steps.
    """
    h, w = height_px.shape
    lx, ly, lz = (np.asarray(c, dtype=np.float32) for c in l_unit)
    horiz = np.sqrt(lx * lx + ly * ly)
    flat = horiz < 1e-6
    inv = np.float32(1) / np.where(flat, np.float32(1), horiz)
    dcol = np.where(flat, np.float32(0), lx * inv)
    drow = np.where(flat, np.float32(0), -ly * inv)
    tan_e = np.where(flat, np.float32(np.inf), lz * inv)
    below = tan_e <= 0
    rise = float(height_px.max() - height_px.min())
    positive = tan_e[tan_e > 0]
    if rise <= 0 or positive.size == 0:
        return np.broadcast_to(~below, (h, w)).copy()
    s_max = min(rise / float(positive.min()), float(np.hypot(h, w)))
    # only pixels with a point within reach higher than one step's rise can be shadowed
    # (bilinear samples never exceed the maximum of their four neighbours)
    reach = int(np.ceil(s_max)) + 1
    top = cv2.dilate(height_px, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * reach + 1, 2 * reach + 1)))
    tan_full = np.broadcast_to(tan_e, (h, w))
    idx = np.flatnonzero(top - height_px > tan_full)
    lit = ~np.broadcast_to(below, (h, w)).copy()
    if idx.size == 0:
        return lit
    # march the candidates, laid out as rows of 1024 (cv2.remap wants 2-D maps < 32767 a side)
    n = idx.size
    width = min(n, 1024)
    pad = -n % width
    take = np.concatenate([idx, np.full(pad, idx[0])]).reshape(-1, width)
    rows, cols = np.divmod(take, w)
    rows, cols = rows.astype(np.float32), cols.astype(np.float32)
    z0 = height_px.ravel()[take]
    dc, dr, te = (np.broadcast_to(a, (h, w)).ravel()[take] for a in (dcol, drow, tan_e))
    excess = np.full(take.shape, -np.inf, np.float32)
    s, steps = 1.0, 0
    while s <= s_max and steps < max_steps:
        ahead = cv2.remap(height_px, cols + np.float32(s) * dc, rows + np.float32(s) * dr,
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ahead -= z0
        ahead -= np.float32(s) * te
        np.maximum(excess, ahead, out=excess)
        s += max(1.0, s / 16)
        steps += 1
    lit.ravel()[idx] &= excess.ravel()[:n] <= 1e-3
    return lit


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

    ``normals`` is ``(3, h, w)`` (planar x, y, z). ``ks=None`` leaves out the
    specular lobe; ``height_px=None`` leaves out cast shadows (attached
    shadows, ``n.l <= 0``, are always dark).
    """
    nx, ny, nz = normals
    vx, vy, vz = light_field(lights, j, albedo.shape)
    e = np.sqrt(vx * vx + vy * vy + vz * vz)
    inv_e = np.float32(1) / np.maximum(e, np.float32(1e-30))
    lx, ly, lz = vx * inv_e, vy * inv_e, vz * inv_e
    ndotv = nx * vx + ny * vy + nz * vz  # = E (n . l)
    out = albedo * np.maximum(ndotv, 0)
    if ks is not None:
        hz = lz + np.float32(1)
        inv_h = np.float32(1) / np.sqrt(lx * lx + ly * ly + hz * hz)
        ndoth = np.clip((nx * lx + ny * ly + nz * hz) * inv_h, 0, 1)
        power = np.float32(shininess) if np.isscalar(shininess) else shininess
        out += np.where(ndotv > 0, ks * e * ndoth**power, np.float32(0))
    if height_px is not None:
        out *= cast_shadow_visibility(height_px, (lx, ly, lz))
    return out.astype(np.float32, copy=False)
