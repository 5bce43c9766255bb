"""Colour test scenes under the dichromatic reflection model, with diffuse ground truth.

A glossy printed sheet with embossed domes, lit by one distant white (or
coloured) light and seen orthographically from above::

    I(x) = clip( m_d(x) * Lambda(x) * E  +  m_s(x) * Gamma  +  noise, 0, 1 )

* ``Lambda(x)``: diffuse reflectance (RGB) of the print: Voronoi patches of a
  palette of inks, times a smooth grey brightness texture (which changes
  intensity but not chromaticity);
* ``m_d = max(0, n . l)``: Lambertian shading of the height field;
* ``m_s = k_s * max(0, n . h) ** shininess``: Blinn-Phong lobe, ``h`` the half
  vector between the light and the viewer ``(0, 0, 1)``;
* ``Gamma = E``: the illuminant colour (specular reflection keeps it, as for
  dielectrics, Shafer 1985).

The returned :class:`DichromaticScene` keeps the unclipped diffuse image (the
ground truth a highlight remover must recover), the specular weight and the
saturated pixels. Coordinates follow the project: x right, y up, z towards the
camera.

The default palette is chosen so that neighbouring inks differ by more than
0.1 in both the r and the g chromaticity (the colour-discontinuity test of
Tan & Ikeuchi / Sun et al. 2017 needs this to tell an ink edge from a
highlight).

References
----------
.. [1] S. A. Shafer, "Using color to separate reflection components",
   Color Res. Appl. 10(4), 1985.
.. [2] R. T. Tan, K. Ikeuchi, "Separating reflection components of textured
   surfaces using a single image", IEEE TPAMI 27(2), 2005.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DichromaticScene", "dichromatic_scene", "DEFAULT_PALETTE", "psnr"]

#: ink chromaticities (r, g, b sum to 1): pairwise |dr| > 0.1 and |dg| > 0.1
DEFAULT_PALETTE = np.array(
    [
        [0.14, 0.62, 0.24],  # green
        [0.30, 0.47, 0.23],  # yellow-green
        [0.46, 0.32, 0.22],  # orange-brown
        [0.63, 0.16, 0.21],  # red
    ]
)


@dataclass
class DichromaticScene:
    """A rendered dichromatic image and its ground truth.

    Attributes
    ----------
    image : (h, w, 3) float32
        Observed linear RGB in [0, 1] (clipped, noisy, optionally quantised).
    diffuse : (h, w, 3) float32
        Noise-free, unclipped diffuse component ``m_d * Lambda * E``.
    specular : (h, w) float32
        Specular weight ``m_s`` (the specular colour is ``m_s * illuminant``).
    saturated : (h, w) bool
        Pixels with at least one channel clipped at 1.
    normals : (h, w, 3) float32
        Unit surface normals (x right, y up, z towards the camera).
    illuminant : (3,) float64
        Light colour ``E`` (max channel 1).
    light : (3,) float64
        Unit direction towards the light.
    """

    image: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    saturated: np.ndarray
    normals: np.ndarray
    illuminant: np.ndarray
    light: np.ndarray


def _voronoi_labels(shape: tuple[int, int], n: int, rng: np.random.Generator) -> np.ndarray:
    """``(h, w)`` int label of the nearest of ``n`` random seeds (vectorised)."""
    h, w = shape
    seeds = rng.uniform([0, 0], [h, w], size=(n, 2))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    best = np.full(shape, np.inf, np.float32)
    lab = np.zeros(shape, np.int32)
    for i, (sy, sx) in enumerate(seeds):  # loop over seeds, vectorised over pixels
        d = (yy - sy) ** 2 + (xx - sx) ** 2
        closer = d < best
        best[closer] = d[closer]
        lab[closer] = i
    return lab


def _smooth_noise(shape: tuple[int, int], rng: np.random.Generator, scale_px: float) -> np.ndarray:
    """Zero-mean, unit-peak smooth random field (Gaussian-blurred white noise)."""
    import cv2

    f = rng.standard_normal(shape).astype(np.float32)
    f = cv2.GaussianBlur(f, (0, 0), scale_px)
    return f / max(float(np.abs(f).max()), 1e-12)


def _domes(shape: tuple[int, int], n: int, rng: np.random.Generator, radius_px: tuple[float, float]) -> np.ndarray:
    """Height field (px units) of ``n`` spherical-cap domes on a flat sheet."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.zeros(shape)
    for _ in range(n):
        r = rng.uniform(*radius_px)
        cy, cx = rng.uniform([r, r], [h - r, w - r])
        big_r = r * rng.uniform(1.0, 1.6)  # sphere radius >= footprint radius: caps of varied height
        d2 = (yy - cy) ** 2 + (xx - cx) ** 2
        inside = d2 < r * r
        cap = np.sqrt(np.maximum(big_r * big_r - d2, 0.0)) - np.sqrt(big_r * big_r - r * r)
        z = np.where(inside, np.maximum(z, cap), z)
    return z


def dichromatic_scene(
    shape: tuple[int, int] = (480, 640),
    *,
    seed: int = 0,
    light: tuple[float, float, float] = (0.55, 0.45, 0.70),
    illuminant: tuple[float, float, float] = (1.0, 1.0, 1.0),
    palette: np.ndarray | None = None,
    n_patches: int = 12,
    n_domes: int = 6,
    dome_radius_px: tuple[float, float] | None = None,
    albedo: float = 0.85,
    specular: float = 0.9,
    shininess: float = 80.0,
    noise: float = 0.0,
    bits: int | None = 8,
) -> DichromaticScene:
    """Render a glossy printed sheet with embossed domes (see module docstring).

    Parameters
    ----------
    shape : (h, w)
        Image size in pixels.
    seed : int
        Seed of the print layout, domes and noise.
    light : 3-vector
        Direction towards the (distant) light; normalised.
    illuminant : 3-vector
        Light colour, scaled so its largest channel is 1.
    palette : (m, 3) array, optional
        Ink chromaticities (rows normalised to sum 1); default
        :data:`DEFAULT_PALETTE`.
    n_patches, n_domes : int
        Number of Voronoi print patches and of domes.
    dome_radius_px : (min, max), optional
        Dome footprint radii; default 6 % to 14 % of the shorter side.
    albedo : float
        Largest channel reflectance of the inks (0, 1].
    specular, shininess : float
        Blinn-Phong specular weight and exponent.
    noise : float
        Standard deviation of additive Gaussian sensor noise (linear units).
    bits : int or None
        Quantise the observed image to this many bits (None: keep floats).

    Returns
    -------
    DichromaticScene
    """
    h, w = shape
    if h < 16 or w < 16:
        raise ValueError(f"shape must be at least 16 x 16 pixels, got {shape}")
    rng = np.random.default_rng(seed)
    pal = DEFAULT_PALETTE if palette is None else np.asarray(palette, dtype=np.float64)
    if pal.ndim != 2 or pal.shape[1] != 3 or np.any(pal < 0) or np.any(pal.sum(1) <= 0):
        raise ValueError(f"palette must be (m, 3) non-negative colours, got shape {pal.shape}")
    pal = pal / pal.sum(1, keepdims=True)
    pal = pal / pal.max(1, keepdims=True) * albedo
    l = np.asarray(light, dtype=np.float64)
    l = l / np.linalg.norm(l)
    e = np.asarray(illuminant, dtype=np.float64)
    if e.shape != (3,) or np.any(e <= 0):
        raise ValueError(f"illuminant must be 3 positive values, got {illuminant!r}")
    e = e / e.max()

    lab = _voronoi_labels(shape, n_patches, rng)
    ink = pal[rng.integers(0, len(pal), n_patches)][lab]  # (h, w, 3)
    brightness = 1.0 - 0.25 * (0.5 + 0.5 * _smooth_noise(shape, rng, max(h, w) / 40))
    rho = ink * brightness[..., None]

    rmin = min(h, w)
    radii = dome_radius_px if dome_radius_px is not None else (0.06 * rmin, 0.14 * rmin)
    z = _domes(shape, n_domes, rng, radii)
    dz_dx = np.gradient(z, axis=1)
    dz_dy = -np.gradient(z, axis=0)  # rows go down, y goes up
    n = np.stack([-dz_dx, -dz_dy, np.ones(shape)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)

    hv = l + np.array([0.0, 0.0, 1.0])
    hv /= np.linalg.norm(hv)
    m_d = np.clip(n @ l, 0.0, None)
    m_s = specular * np.clip(n @ hv, 0.0, None) ** shininess
    diffuse = rho * m_d[..., None] * e
    img = diffuse + m_s[..., None] * e
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    saturated = np.any(img >= 1.0, axis=-1)
    img = np.clip(img, 0.0, 1.0)
    if bits is not None:
        q = float(2**bits - 1)
        img = np.round(img * q) / q
    return DichromaticScene(
        image=img.astype(np.float32),
        diffuse=diffuse.astype(np.float32),
        specular=m_s.astype(np.float32),
        saturated=saturated,
        normals=n.astype(np.float32),
        illuminant=e,
        light=l,
    )


def psnr(estimate: np.ndarray, truth: np.ndarray, *, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB of ``estimate`` against ``truth`` (same shape)."""
    a = np.asarray(estimate, dtype=np.float64)
    b = np.asarray(truth, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)
