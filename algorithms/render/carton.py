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
from algorithms.render.prints import INK_ALBEDOS, PAPER_ALBEDO, PRINTS, coords_mm, print_albedo
from algorithms.render.shapes import SHAPES, shape_sdf

__all__ = ["carton_surface", "carton", "foil_layout", "foil_coverage", "PAPER_ALBEDO", "INK_ALBEDOS", "PRINTS", "FOIL_ALBEDO", "FOIL_KS", "FOIL_SHININESS"]

PAPER_KS = 0.04
PAPER_SHININESS = 12.0
FOIL_ALBEDO = 0.12
FOIL_KS = 2.5
FOIL_SHININESS = 300.0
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


def _smootherstep(t):
    t = np.clip(t, 0, 1)
    return t * t * t * (t * (t * 6 - 15) + 10)


def foil_layout(shape, pixel_size_mm: float, foil_shape: str, foil_offset_mm=(0.0, 0.0)):
    """Signed distances (mm, negative inside) of the emboss and of the foil on the carton.

    The shape is centred with extent ``0.42 min(W, H)`` (``text``: ``0.72 W``);
    the foil is the same shape shifted by ``foil_offset_mm`` (x right, y up).

    Returns
    -------
    sdf_emboss, sdf_foil : (h, w) float32
    """
    h, w = shape
    ps = float(pixel_size_mm)
    W, H = w * ps, h * ps
    x, y = coords_mm(shape, ps)
    extent = (0.72 * W if foil_shape == "text" else 0.42 * min(W, H))
    dx, dy = (np.float32(v) for v in foil_offset_mm)
    return shape_sdf(foil_shape, x, y, extent), shape_sdf(foil_shape, x - dx, y - dy, extent)


def _keep(foil_keep, shape) -> np.ndarray | None:
    """``foil_keep`` as float32, checked: an ``(h, w)`` array in [0, 1] (or ``None``)."""
    if foil_keep is None:
        return None
    keep = np.asarray(foil_keep, dtype=np.float32)
    if keep.shape != tuple(shape) or not np.all((keep >= 0) & (keep <= 1)):
        raise ValueError(f"foil_keep must be a {tuple(shape)} array in [0, 1], got shape {keep.shape}")
    return keep


def foil_coverage(sdf_foil: np.ndarray, pixel_size_mm: float) -> np.ndarray:
    """``(h, w)`` float32 fraction of each pixel the foil covers (anti-aliased over one pixel)."""
    return np.clip(0.5 - sdf_foil / np.float32(pixel_size_mm), 0, 1).astype(np.float32)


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
    print_name: str = "text",
    deboss: bool = False,
    foil_keep: np.ndarray | None = None,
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
    print_name : str
        The print, one of :data:`~algorithms.render.prints.PRINTS` (default
        ``"text"``, the layout above); the colour print also sets ``albedo_rgb``.
    deboss : bool
        Press the shape into the sheet (depth ``-emboss_height_mm``) instead of raising it.
    foil_keep : (h, w) float array in [0, 1], optional
        Share of the foil kept at each pixel (a missing or partly stamped foil:
        :mod:`algorithms.render.defects`); 0 leaves the print and paper. The
        embossing stays whole; ``foil_mask`` is where more than half is kept.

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
    foil_keep = _keep(foil_keep, shape)
    h, w = shape
    ps = float(pixel_size_mm)
    W, H = w * ps, h * ps
    x, y = coords_mm(shape, ps)
    rng = np.random.default_rng(seed)

    albedo, albedo_rgb = print_albedo(print_name, shape, ps, rng)
    depth = _crease_depth(x, y, W, H).astype(np.float32) if creases else np.zeros(shape, np.float32)
    ks = np.full(shape, PAPER_KS, np.float32)
    shininess: float | np.ndarray = PAPER_SHININESS
    foil_mask = emboss_mask = None
    if foil_shape is not None:
        sdf, sdf_foil = foil_layout(shape, ps, foil_shape, (dx, dy))
        emboss_mask = sdf < 0
        relief = np.float32(-emboss_height_mm if deboss else emboss_height_mm)
        depth += relief * _smootherstep(0.5 - sdf / np.float32(emboss_edge_mm))
        cover = foil_coverage(sdf_foil, ps)
        foil_mask = sdf_foil < 0
        if foil_keep is not None:
            cover *= foil_keep
            foil_mask &= foil_keep > 0.5
        albedo += cover * np.float32(FOIL_ALBEDO - albedo)
        if albedo_rgb is not None:
            albedo_rgb += cover[..., None] * (np.float32(FOIL_ALBEDO) - albedo_rgb)
        ks += cover * np.float32(FOIL_KS - PAPER_KS)
        shininess = np.exp(np.log(PAPER_SHININESS) + cover * np.float32(np.log(FOIL_SHININESS / PAPER_SHININESS)))
    meta = {
        "scene": "carton",
        "foil_shape": foil_shape,
        "emboss_height_mm": float(emboss_height_mm),
        "emboss_edge_mm": float(emboss_edge_mm),
        "creases": bool(creases),
        "print_seed": int(seed),
        "print": print_name,
        "deboss": bool(deboss),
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
        albedo_rgb=albedo_rgb,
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
