"""Synthetic folding-carton sheet: print, embossing, creases and a glossy foil.

Layout, in fractions of the field (``W x H`` mm, origin at the image centre,
x right, y up):

* **print** (albedo only, never the normals): paper (albedo 0.82) with rows
  of "word" blocks in ink of three densities at the top and bottom, a solid
  ink patch that runs under the emboss, a vertical grey gradient band
  (0.25 -> 0.80) and thin rules;
* **embossing**: the foil shape (``rect``, ``circle``, ``ring``, ``star`` or
  ``text``, see :mod:`algorithms.render.shapes`) raised by
  ``emboss_height_mm`` with a C2 smootherstep shoulder ``emboss_edge_mm``
  wide, centred on the sheet;
* **creases**: a rounded groove across the sheet at ``y = +0.36 H`` and a
  V groove (rounded bottom) down at ``x = -0.38 W``, 0.9 mm wide, 0.12 mm deep;
* **foil**: the same shape shifted by ``foil_offset_mm``, diffuse albedo
  0.12 and a Blinn-Phong lobe ``ks = 2.5``, shininess 300 (hot-stamped metal
  foil), anti-aliased at its outline; the paper has a faint lobe (``ks =
  0.04``, shininess 12) like a coated board.

Ground-truth normals are the central differences of the height field
(:func:`~algorithms.render.scene.normals_from_depth`).
"""

from __future__ import annotations

import numpy as np

from algorithms.lights import LightModel
from algorithms.render.rigs import DEFAULT_PIXEL_SIZE_MM, native_pixel_size_mm, rig_lights
from algorithms.render.scene import Scene, Surface, normals_from_depth, render_scene
from algorithms.render.shapes import SHAPES, shape_sdf

__all__ = ["carton_surface", "carton", "PAPER_ALBEDO", "FOIL_ALBEDO", "FOIL_KS", "FOIL_SHININESS"]

PAPER_ALBEDO = 0.82
PAPER_KS = 0.04
PAPER_SHININESS = 12.0
FOIL_ALBEDO = 0.12
FOIL_KS = 2.5
FOIL_SHININESS = 300.0
INK_ALBEDOS = (0.12, 0.3, 0.5)
CREASE_HALF_WIDTH_MM = 0.45
CREASE_DEPTH_MM = 0.12


def _shape_hw(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)):
        h = w = int(size)
    else:
        try:
            h, w = (int(v) for v in size)
        except (TypeError, ValueError):
            raise ValueError(f"size must be an int or (h, w), got {size!r}") from None
    if h < 16 or w < 16:
        raise ValueError(f"size must be at least 16 x 16 pixels, got {(h, w)}")
    return h, w


def _coords(shape, ps):
    """Part-plane coordinates (mm) of the pixel centres, float32, y up."""
    h, w = shape
    x = ((np.arange(w, dtype=np.float32) - (w - 1) / 2) * ps)[None, :]
    y = (((h - 1) / 2 - np.arange(h, dtype=np.float32)) * ps)[:, None]
    return np.broadcast_to(x, shape), np.broadcast_to(y, shape)


def _smootherstep(t):
    t = np.clip(t, 0, 1)
    return t * t * t * (t * (t * 6 - 15) + 10)


def _fill(img, x0, x1, y0, y1, value):
    """Set the field rectangle ``[x0, x1] x [y0, y1]`` (fractions of W, H from the centre, y up) to ``value``."""
    h, w = img.shape
    c0, c1 = int(round((x0 + 0.5) * w)), int(round((x1 + 0.5) * w))
    r0, r1 = int(round((0.5 - y1) * h)), int(round((0.5 - y0) * h))
    img[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = value


def _print_albedo(shape, ps, rng) -> np.ndarray:
    h, w = shape
    H = h * ps
    alb = np.full(shape, PAPER_ALBEDO, np.float32)
    # word blocks: rows of random-width words at top and bottom
    line_h = max(0.8 / H, 2.0 / h)  # ~0.8 mm x-height, at least 2 px
    for y_top in (0.47, -0.22):
        y = y_top
        for _ in range(5):
            x = -0.44
            ink = INK_ALBEDOS[int(rng.integers(len(INK_ALBEDOS)))]
            while x < 0.44:
                word = float(rng.uniform(0.02, 0.09))
                _fill(alb, x, min(x + word, 0.44), y - line_h, y, ink)
                x += word + float(rng.uniform(0.012, 0.02))
            y -= 2.2 * line_h
    # a solid ink patch running under the emboss / foil
    _fill(alb, 0.05, 0.3, -0.14, 0.06, INK_ALBEDOS[1])
    # vertical gradient band
    c0, c1 = int(0.84 * w), int(0.93 * w)
    alb[:, c0:c1] = np.linspace(0.8, 0.25, h, dtype=np.float32)[:, None]
    # thin rules (0.1 mm, at least one pixel)
    t = max(0.1 / H, 1.0 / h)
    for y in (0.28, 0.25, -0.18):
        _fill(alb, -0.3, 0.3, y - t, y, INK_ALBEDOS[0])
    return alb


def _crease_depth(x, y, W, H) -> np.ndarray:
    hw, d = CREASE_HALF_WIDTH_MM, CREASE_DEPTH_MM
    # rounded groove across the sheet
    u = np.abs(y - 0.36 * H)
    rounded = np.where(u < hw, -0.5 * d * (1 + np.cos(np.pi * np.minimum(u, hw) / hw)), 0)
    # V groove with a rounded bottom (radius 0.25 hw)
    r = 0.25 * hw
    v = np.sqrt((x + 0.38 * W) ** 2 + r * r)
    top = np.sqrt(hw * hw + r * r)
    vee = -d * np.clip((top - v) / (top - r), 0, 1)
    return np.minimum(rounded, vee)


def carton_surface(
    size=512,
    *,
    pixel_size_mm: float = 0.05,
    foil_shape: str | None = "rect",
    foil_offset_mm: tuple[float, float] = (0.0, 0.0),
    emboss_height_mm: float = 0.2,
    emboss_edge_mm: float = 0.5,
    creases: bool = True,
    seed: int = 0,
) -> Surface:
    """A carton sheet (see the module docstring for the layout).

    Parameters
    ----------
    size : int or (h, w)
        Image size in pixels (>= 16).
    pixel_size_mm : float
        Size of one pixel on the part, mm.
    foil_shape : {"rect", "circle", "ring", "star", "text"} or None
        Shape of the embossing and of the foil on it; None: neither.
    foil_offset_mm : (dx, dy)
        Misalignment of the foil versus the embossing, mm, x right, y up.
    emboss_height_mm : float
        Height of the embossing plateau, mm, in [0, 2].
    emboss_edge_mm : float
        Width of the embossing's soft shoulder, mm, > 0.
    creases : bool
        Cut the two crease grooves.
    seed : int
        Seed of the print layout.

    Raises
    ------
    ValueError
        Any argument outside the ranges above.
    """
    shape = _shape_hw(size)
    if not (np.isfinite(pixel_size_mm) and pixel_size_mm > 0):
        raise ValueError(f"pixel_size_mm must be > 0, got {pixel_size_mm}")
    if foil_shape is not None and foil_shape not in SHAPES:
        raise ValueError(f"unknown foil shape {foil_shape!r}; expected one of {', '.join(SHAPES)} or None")
    try:
        dx, dy = (float(v) for v in foil_offset_mm)
    except (TypeError, ValueError):
        raise ValueError(f"foil_offset_mm must be (dx, dy) in mm, got {foil_offset_mm!r}") from None
    if not (np.isfinite(dx) and np.isfinite(dy)):
        raise ValueError(f"foil_offset_mm must be finite, got {foil_offset_mm!r}")
    if not (np.isfinite(emboss_height_mm) and 0 <= emboss_height_mm <= 2):
        raise ValueError(f"emboss_height_mm must be in [0, 2] mm, got {emboss_height_mm}")
    if not (np.isfinite(emboss_edge_mm) and emboss_edge_mm > 0):
        raise ValueError(f"emboss_edge_mm must be > 0, got {emboss_edge_mm}")
    h, w = shape
    ps = float(pixel_size_mm)
    W, H = w * ps, h * ps
    x, y = _coords(shape, ps)
    rng = np.random.default_rng(seed)

    albedo = _print_albedo(shape, ps, rng)
    depth = _crease_depth(x, y, W, H).astype(np.float32) if creases else np.zeros(shape, np.float32)
    ks = np.full(shape, PAPER_KS, np.float32)
    shininess: float | np.ndarray = PAPER_SHININESS
    foil_mask = emboss_mask = None
    if foil_shape is not None:
        extent = (0.72 * W if foil_shape == "text" else 0.42 * min(W, H))
        sdf = shape_sdf(foil_shape, x, y, extent)
        emboss_mask = sdf < 0
        depth += np.float32(emboss_height_mm) * _smootherstep(0.5 - sdf / np.float32(emboss_edge_mm))
        sdf_foil = shape_sdf(foil_shape, x - np.float32(dx), y - np.float32(dy), extent)
        foil_mask = sdf_foil < 0
        cover = np.clip(0.5 - sdf_foil / np.float32(ps), 0, 1).astype(np.float32)
        albedo += cover * np.float32(FOIL_ALBEDO - albedo)
        ks += cover * np.float32(FOIL_KS - PAPER_KS)
        shininess = np.exp(np.log(PAPER_SHININESS) + cover * np.float32(np.log(FOIL_SHININESS / PAPER_SHININESS)))
    meta = {
        "scene": "carton",
        "foil_shape": foil_shape,
        "emboss_height_mm": float(emboss_height_mm),
        "emboss_edge_mm": float(emboss_edge_mm),
        "creases": bool(creases),
        "print_seed": int(seed),
    }
    return Surface(
        normals=normals_from_depth(depth, ps),
        depth_mm=depth,
        albedo=albedo,
        mask=np.ones(shape, bool),
        pixel_size_mm=ps,
        specular=ks,
        shininess=shininess,
        foil_mask=foil_mask,
        emboss_mask=emboss_mask,
        foil_offset_mm=(dx, dy),
        meta=meta,
    )


def carton(
    size=512,
    *,
    rig: str | LightModel = "ring24",
    pixel_size_mm: float | None = None,
    foil_shape: str | None = "rect",
    foil_offset_mm: tuple[float, float] = (0.0, 0.0),
    emboss_height_mm: float = 0.2,
    creases: bool = True,
    specular: bool = True,
    cast_shadows: bool = True,
    noise_sigma: float = 0.0,
    bits: int | None = None,
    saturation: float | None = 1.0,
    exposure: float = 1.0,
    seed: int = 0,
) -> Scene:
    """Render a carton sheet under a rig (the one-call scene for tests and demos).

    Parameters
    ----------
    rig : str or light model
        A name of :func:`~algorithms.render.rigs.rig_lights` (``"ring24"``,
        ``"quad4"``, ``"scanner4"``, ``"distant12/24/50"``) or a light model.
    pixel_size_mm : float, optional
        Default: the rig's native pixel (0.127 mm for ``scanner4``, else
        0.05 mm), or a near-field model's own.
    Others
        As :func:`carton_surface` and :func:`~algorithms.render.scene.render_scene`;
        ``seed`` seeds both the print layout and the noise.

    Examples
    --------
    >>> scene = carton(64, rig="distant12", foil_offset_mm=(0.1, 0.0))
    >>> scene.stack.frames.shape, scene.foil_offset_mm
    ((12, 64, 64), (0.1, 0.0))
    """
    shape = _shape_hw(size)
    if isinstance(rig, str):
        ps = native_pixel_size_mm(rig) if pixel_size_mm is None else pixel_size_mm
        lights = rig_lights(rig, shape, ps)
        rig_name = rig
    elif hasattr(rig, "pixel_vectors"):
        lights = rig
        ps = getattr(rig, "pixel_size_mm", None) if pixel_size_mm is None else pixel_size_mm
        ps = DEFAULT_PIXEL_SIZE_MM if ps is None else ps
        rig_name = None
    else:
        raise ValueError(f"rig must be a rig name or a light model, got {type(rig).__name__}")
    surface = carton_surface(
        shape, pixel_size_mm=ps, foil_shape=foil_shape, foil_offset_mm=foil_offset_mm,
        emboss_height_mm=emboss_height_mm, creases=creases, seed=seed,
    )
    return render_scene(
        surface, lights, specular=specular, cast_shadows=cast_shadows, noise_sigma=noise_sigma,
        bits=bits, saturation=saturation, exposure=exposure, seed=seed, rig=rig_name,
    )
