"""Least-squares photometric stereo (Woodham 1980), vectorised and chunked.

For each pixel solve ``min_g || W (I - L g) ||_2`` with ``g = albedo * n``;
``L`` is the ``(k, 3)`` scaled light matrix (distant) or the pixel's own
``(k, 3)`` light vectors (near-field).

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 139-144, 1980.
"""

from __future__ import annotations

import numpy as np

from algorithms.normals._common import DEFAULT_CHUNK, ResultBuilder, iter_blocks
from algorithms.normals._linalg import outer6, predict, solve_sym3, weighted_normal_equations
from algorithms.normals._registry import NormalResult, register
from algorithms.stack import ImageStack


def observation_weights(
    i: np.ndarray,
    *,
    shadow_threshold: float | None,
    saturation_threshold: float | None,
) -> np.ndarray:
    """``(k, n)`` float32 0/1 weights that drop shadowed and saturated observations.

    ``shadow_threshold`` is relative to each pixel's brightest observation
    (exposure-invariant); ``saturation_threshold`` is absolute, in the
    stack's linear units (1.0 = full scale of the sensor).
    """
    w = np.ones(i.shape, np.float32)
    if shadow_threshold is not None:
        w *= i > np.float32(shadow_threshold) * i.max(axis=0, keepdims=True)
    if saturation_threshold is not None:
        w *= i < np.float32(saturation_threshold)
    return w


@register("l2")
def solve_l2(
    stack: ImageStack,
    *,
    shadow_threshold: float | None = None,
    saturation_threshold: float | None = None,
    min_observations: int = 3,
    chunk_pixels: int = DEFAULT_CHUNK,
) -> NormalResult:
    """Least-squares normals and albedo.

    Parameters
    ----------
    stack : ImageStack
        Grey or colour stack (colour is averaged to grey) with a light model.
    shadow_threshold : float, optional
        Drop observations darker than this fraction of the pixel's brightest
        one (e.g. 0.05). ``None`` keeps all.
    saturation_threshold : float, optional
        Drop observations at or above this linear intensity (e.g. 0.98).
    min_observations : int
        Pixels with fewer usable observations are left invalid (normal 0).
    chunk_pixels : int
        Pixels per block; bounds the working memory to a few blocks.

    Returns
    -------
    NormalResult
        ``confidence`` is the fraction of observations used times the fit
        quality ``1 - rms_residual / rms_intensity``; ``residual`` is the RMS
        residual over used observations.

    Examples
    --------
    >>> from algorithms.render import lambertian_sphere
    >>> scene = lambertian_sphere(64)
    >>> res = solve_l2(scene.stack)
    >>> bool(abs(res.normals[32, 32, 2] - 1) < 1e-2)
    True
    """
    if min_observations < 3:
        raise ValueError(f"min_observations must be >= 3, got {min_observations}")
    lights = stack.lights
    k = stack.k
    if k < 3:
        raise ValueError(f"photometric stereo needs >= 3 images, got {k}")
    weighted = shadow_threshold is not None or saturation_threshold is not None or not lights.is_distant
    out = ResultBuilder(stack.shape)
    # a nearly-full mask is cheaper to solve whole and cut afterwards than to gather
    gather = stack.mask is not None and stack.mask.mean() < 0.6
    if not weighted:
        l = lights.matrix()
        m6 = outer6(l).sum(axis=0)[None, :]
        for blk in iter_blocks(stack, chunk_pixels, masked=gather):
            i = blk.intensities
            b = (l.T @ i).T  # (n, 3)
            g, _ = solve_sym3(np.broadcast_to(m6, (b.shape[0], 6)), b)
            ssq = np.einsum("kn,kn->n", i, i)
            r2 = np.maximum(ssq - np.einsum("nc,nc->n", b, g), 0)
            rms_i = np.sqrt(ssq / k)
            resid = np.sqrt(r2 / k)
            conf = np.where(rms_i > 0, 1 - np.minimum(resid / np.maximum(rms_i, 1e-30), 1), 0)
            out.put(blk.index, g, conf, resid)
    else:
        for blk in iter_blocks(stack, chunk_pixels, masked=gather):
            i = blk.intensities
            w = observation_weights(i, shadow_threshold=shadow_threshold, saturation_threshold=saturation_threshold)
            a, b = weighted_normal_equations(blk.lights, w, i)
            g, ok = solve_sym3(a, b)
            used = w.sum(axis=0)
            ok &= used >= min_observations
            g[~ok] = 0
            r = (i - predict(blk.lights, g)) * w
            n_used = np.maximum(used, 1)
            resid = np.sqrt(np.einsum("kn,kn->n", r, r) / n_used)
            rms_i = np.sqrt(np.einsum("kn,kn->n", i * w, i) / n_used)
            fit = 1 - np.minimum(resid / np.maximum(rms_i, 1e-30), 1)
            conf = np.where(ok, used / k * fit, 0)
            out.put(blk.index, g, conf, resid)
    stats = {
        "method": "l2",
        "params": {
            "shadow_threshold": shadow_threshold,
            "saturation_threshold": saturation_threshold,
            "min_observations": min_observations,
            "chunk_pixels": chunk_pixels,
        },
        "light_model": lights.kind,
        "iterations": 1,
        "converged_fraction": 1.0,
    }
    return out.finish(stats, stack.mask)
