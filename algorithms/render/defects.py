"""Bad parts for a simulated line: a seeded mix of cartons with injected defects, with their ground truth.

A :class:`PartLine` is an endless, seeded stream of parts. Each part is the
good carton (the same :class:`~algorithms.render.scene.Surface` object every
time, so a camera can keep its renders) or, with the probability given by
its share, a carton with one injected defect:

``foil_shift``
    the foil stamped off its embossing by ``shift_mm`` (a magnitude drawn
    uniformly in the range, in a uniformly drawn direction), on top of the
    profile's own ``foil_offset_mm``;
``foil_missing``
    the embossing without its foil (the print and paper show);
``foil_partial``
    a straight cut across the foil: the share ``partial_fraction`` of its
    area on one side of a line in a random direction is left unstamped;
``dent``
    a dent pressed into the embossing's plateau: a Gaussian depression of
    ``dent_depth_mm`` with a radius (2 sigma) of ``dent_radius_mm`` at a
    random point inside it; the foil's reflectance stays, its normals follow
    the dent;
``skew``
    the whole carton placed rotated by ``skew_deg`` (either sign) about the
    field centre: foil and embossing turn together, so the foil is still in
    register (a placement nuisance that a correct verdict must not fail).

Ground truth per part (:meth:`PartLine.__call__`): ``part`` (its number on
the line, from 0), ``kind`` (``"good"`` or one of :data:`DEFECT_KINDS`),
``seed``, ``foil_offset_mm`` (the true foil-minus-emboss shift ``[dx, dy]``,
mm, x right, y up) and the drawn parameters (``shift_mm``,
``removed_fraction``, ``dent`` = ``{x_mm, y_mm, depth_mm, radius_mm}``,
``skew_deg``). Angles are counter-clockwise from +x, in degrees.

Every operation on pixels is vectorised numpy (the rotation is a bilinear
resampling of the layers, edges clamped); normals are the central
differences of the changed height field
(:func:`~algorithms.render.scene.normals_from_depth`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import numpy as np

from algorithms.render.carton import carton_surface, foil_layout
from algorithms.render.prints import coords_mm
from algorithms.render.scene import Surface, normals_from_depth

__all__ = ["DEFECT_KINDS", "DefectMix", "PartLine", "cut_foil", "dent_surface", "skew_surface"]

#: the defects a :class:`PartLine` can inject, in the order their shares are drawn
DEFECT_KINDS = ("foil_shift", "foil_missing", "foil_partial", "dent", "skew")


def _range(name: str, v) -> tuple[float, float]:
    lo, hi = (float(x) for x in v)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
        raise ValueError(f"{name} must be [min, max] with 0 <= min <= max, got {list(v)}")
    return lo, hi


@dataclass(frozen=True)
class DefectMix:
    """What share of the parts gets which defect, and how bad.

    Attributes
    ----------
    shares : dict of str to float
        Probability of each kind of :data:`DEFECT_KINDS` per part (missing
        kinds: 0); their sum is at most 1, the rest are good parts.
    seed : int
        Seed of the sequence of parts (the same seed, the same line).
    shift_mm : (min, max)
        ``foil_shift`` magnitude, mm.
    partial_fraction : (min, max)
        ``foil_partial``: share of the foil area left unstamped, in (0, 1].
    dent_depth_mm, dent_radius_mm : (min, max)
        ``dent`` depth and radius, mm.
    skew_deg : (min, max)
        ``skew`` rotation magnitude, degrees.
    """

    shares: dict = field(default_factory=dict)
    seed: int = 0
    shift_mm: tuple[float, float] = (0.5, 1.0)
    partial_fraction: tuple[float, float] = (0.3, 0.6)
    dent_depth_mm: tuple[float, float] = (0.1, 0.2)
    dent_radius_mm: tuple[float, float] = (1.0, 2.5)
    skew_deg: tuple[float, float] = (2.0, 6.0)

    def __post_init__(self):
        unknown = sorted(set(self.shares) - set(DEFECT_KINDS))
        if unknown:
            raise ValueError(f"unknown defect kind(s) {unknown}; expected {', '.join(DEFECT_KINDS)}")
        if any(not 0 <= v <= 1 for v in self.shares.values()) or sum(self.shares.values()) > 1 + 1e-9:
            raise ValueError(f"defect shares must lie in [0, 1] and sum to at most 1, got {dict(self.shares)}")
        for name in ("shift_mm", "partial_fraction", "dent_depth_mm", "dent_radius_mm", "skew_deg"):
            object.__setattr__(self, name, _range(name, getattr(self, name)))
        if not (self.partial_fraction[0] > 0 and self.partial_fraction[1] <= 1):
            raise ValueError(f"partial_fraction must lie in (0, 1], got {list(self.partial_fraction)}")

    def draw(self, rng: np.random.Generator) -> str:
        """One part's kind: ``"good"`` or a defect, by the shares."""
        u, acc = rng.random(), 0.0
        for kind in DEFECT_KINDS:
            acc += self.shares.get(kind, 0.0)
            if u < acc:
                return kind
        return "good"


def cut_foil(sdf_foil: np.ndarray, pixel_size_mm: float, fraction: float, angle_deg: float) -> np.ndarray:
    """``(h, w)`` float32 share of the foil kept after a straight cut removes ``fraction`` of its area.

    The cut line is perpendicular to the direction ``angle_deg``; the foil
    beyond it (the ``fraction`` of the foil pixels furthest along that
    direction) is removed, anti-aliased over one pixel.
    """
    x, y = coords_mm(sdf_foil.shape, pixel_size_mm)
    t = np.radians(angle_deg)
    along = x * np.float32(np.cos(t)) + y * np.float32(np.sin(t))
    inside = sdf_foil < 0
    if not inside.any() or fraction <= 0:
        return np.ones(sdf_foil.shape, np.float32)
    cut = np.quantile(along[inside], 1.0 - min(float(fraction), 1.0))
    return np.clip(0.5 + (cut - along) / np.float32(pixel_size_mm), 0, 1).astype(np.float32)


def dent_surface(surface: Surface, x_mm: float, y_mm: float, depth_mm: float, radius_mm: float) -> Surface:
    """``surface`` with a Gaussian dent (sigma = radius / 2) of ``depth_mm`` centred at ``(x_mm, y_mm)``."""
    x, y = coords_mm(surface.shape, surface.pixel_size_mm)
    sigma = np.float32(radius_mm / 2.0)
    r2 = (x - np.float32(x_mm)) ** 2 + (y - np.float32(y_mm)) ** 2
    depth = (surface.depth_mm - np.float32(depth_mm) * np.exp(-r2 / (2 * sigma * sigma))).astype(np.float32)
    meta = {**surface.meta, "dent": {"x_mm": x_mm, "y_mm": y_mm, "depth_mm": depth_mm, "radius_mm": radius_mm}}
    return dataclasses.replace(surface, depth_mm=depth, normals=normals_from_depth(depth, surface.pixel_size_mm),
                               meta=meta)


def _rotate(a: np.ndarray, cos_t: float, sin_t: float, nearest: bool = False) -> np.ndarray:
    """``a`` (h, w[, c]) turned counter-clockwise (y up) about the field centre; edges clamped."""
    h, w = a.shape[:2]
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    r, c = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = c - cx, cy - r  # x right, y up, from the centre
    src_c = np.clip(cos_t * u + sin_t * v + cx, 0, w - 1)  # inverse rotation of each output pixel
    src_r = np.clip(cy - (-sin_t * u + cos_t * v), 0, h - 1)
    if nearest:
        return a[np.rint(src_r).astype(np.intp), np.rint(src_c).astype(np.intp)]
    r0, c0 = np.floor(src_r).astype(np.intp), np.floor(src_c).astype(np.intp)
    r1, c1 = np.minimum(r0 + 1, h - 1), np.minimum(c0 + 1, w - 1)
    fr, fc = src_r - r0, src_c - c0
    if a.ndim == 3:
        fr, fc = fr[..., None], fc[..., None]
    top = a[r0, c0] * (1 - fc) + a[r0, c1] * fc
    bottom = a[r1, c0] * (1 - fc) + a[r1, c1] * fc
    return (top * (1 - fr) + bottom * fr).astype(a.dtype)


def skew_surface(surface: Surface, angle_deg: float) -> Surface:
    """``surface`` placed rotated by ``angle_deg`` (counter-clockwise) about the field centre.

    Every layer is resampled (bilinear; the masks nearest); the normals come
    from the rotated height field and ``foil_offset_mm`` turns with the part.
    """
    t = np.radians(angle_deg)
    ct, st = float(np.cos(t)), float(np.sin(t))

    def rot(a, nearest=False):
        return None if a is None else _rotate(np.asarray(a), ct, st, nearest)

    depth = rot(surface.depth_mm)
    dx, dy = surface.foil_offset_mm
    shininess = surface.shininess if np.isscalar(surface.shininess) else rot(surface.shininess)
    return dataclasses.replace(
        surface, depth_mm=depth, normals=normals_from_depth(depth, surface.pixel_size_mm),
        albedo=rot(surface.albedo), specular=rot(surface.specular), shininess=shininess,
        foil_mask=rot(surface.foil_mask, True), emboss_mask=rot(surface.emboss_mask, True),
        albedo_rgb=rot(surface.albedo_rgb), foil_offset_mm=(ct * dx - st * dy, st * dx + ct * dy),
        meta={**surface.meta, "skew_deg": float(angle_deg)})


class PartLine:
    """An endless seeded stream of cartons, good or with one injected defect (module docstring).

    Parameters
    ----------
    shape : (h, w)
        Frame size, pixels.
    mix : DefectMix
    pixel_size_mm, foil_shape, foil_offset_mm, print_seed
        The good carton (:func:`~algorithms.render.carton.carton_surface`;
        ``print_seed`` is its ``seed``).

    Attributes
    ----------
    good : Surface
        The good part, returned (the same object) for every good part.
    count : int
        Parts delivered so far.
    """

    def __init__(self, shape, mix: DefectMix, *, pixel_size_mm: float, foil_shape: str = "rect",
                 foil_offset_mm=(0.0, 0.0), print_seed: int = 0):
        self.shape, self.mix = tuple(int(v) for v in shape), mix
        self.pixel_size_mm, self.foil_shape, self.offset = float(pixel_size_mm), foil_shape, tuple(foil_offset_mm)
        self.print_seed = int(print_seed)
        self.good = self._carton()
        self._rng = np.random.default_rng(mix.seed)
        self.count = 0

    def __call__(self) -> tuple[Surface, dict]:
        """The next part and its ground truth (module docstring)."""
        rng, kind = self._rng, self.mix.draw(self._rng)
        truth: dict = {"part": self.count, "kind": kind, "seed": self.mix.seed}
        self.count += 1
        surface = self.good if kind == "good" else getattr(self, "_" + kind)(rng, truth)
        truth["foil_offset_mm"] = [round(float(v), 6) for v in surface.foil_offset_mm]
        return surface, truth

    def _carton(self, **kw) -> Surface:
        return carton_surface(self.shape, pixel_size_mm=self.pixel_size_mm, foil_shape=self.foil_shape,
                              seed=self.print_seed, **{"foil_offset_mm": self.offset, **kw})

    def _uniform(self, rng, bounds) -> float:
        return float(rng.uniform(*bounds))

    def _foil_shift(self, rng, truth) -> Surface:
        mag, ang = self._uniform(rng, self.mix.shift_mm), float(rng.uniform(0, 360))
        t = np.radians(ang)
        truth.update(shift_mm=mag, angle_deg=ang)
        return self._carton(foil_offset_mm=(self.offset[0] + mag * np.cos(t), self.offset[1] + mag * np.sin(t)))

    def _foil_missing(self, rng, truth) -> Surface:
        truth["removed_fraction"] = 1.0
        return self._carton(foil_keep=np.zeros(self.shape, np.float32))

    def _foil_partial(self, rng, truth) -> Surface:
        frac, ang = self._uniform(rng, self.mix.partial_fraction), float(rng.uniform(0, 360))
        truth.update(removed_fraction=frac, angle_deg=ang)
        _, sdf_foil = foil_layout(self.shape, self.pixel_size_mm, self.foil_shape, self.offset)
        return self._carton(foil_keep=cut_foil(sdf_foil, self.pixel_size_mm, frac, ang))

    def _dent(self, rng, truth) -> Surface:
        depth, radius = self._uniform(rng, self.mix.dent_depth_mm), self._uniform(rng, self.mix.dent_radius_mm)
        sdf, _ = foil_layout(self.shape, self.pixel_size_mm, self.foil_shape, self.offset)
        plateau = np.flatnonzero(sdf.ravel() < -radius)  # the dent lies inside the embossing
        if plateau.size == 0:
            plateau = np.flatnonzero(sdf.ravel() < 0)
        x, y = coords_mm(self.shape, self.pixel_size_mm)
        i = int(rng.choice(plateau)) if plateau.size else (self.shape[0] // 2) * self.shape[1] + self.shape[1] // 2
        cx, cy = float(x.ravel()[i]), float(y.ravel()[i])
        truth["dent"] = {"x_mm": cx, "y_mm": cy, "depth_mm": depth, "radius_mm": radius}
        return dent_surface(self.good, cx, cy, depth, radius)

    def _skew(self, rng, truth) -> Surface:
        ang = self._uniform(rng, self.mix.skew_deg) * (1 if rng.random() < 0.5 else -1)
        truth["skew_deg"] = ang
        return skew_surface(self.good, ang)
