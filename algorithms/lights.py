"""Light models: distant directions and near-field point LEDs.

Conventions (see DESIGN.md): x to the right, y up (towards the top image row),
z towards the camera. The camera's optical centre is the origin; a flat part
lies in the plane ``z = -working_distance_mm``. Pixel ``(row, col)`` of an
``(h, w)`` image sees the part point

    X = (col - (w - 1) / 2) * pixel_size_mm
    Y = ((h - 1) / 2 - row) * pixel_size_mm
    Z = -working_distance_mm

(an orthographic/telecentric approximation: ``pixel_size_mm`` is the size of a
pixel on the part, as the station profiles give it).

Both models expose the same two methods used by every solver:

``matrix()``
    ``(k, 3)`` float32 scaled light vectors, only for distant models.
``pixel_vectors(rows, cols, shape)``
    ``(n, k, 3)`` float32 scaled light vectors for ``n`` pixels: direction
    from the surface point to the light times the irradiance factor. For a
    distant model every pixel gets the same ``matrix()``.
``planar_vectors(rows, cols, shape)``
    The same vectors as ``(3, k, n)`` (component-major), the layout the
    solvers' per-pixel kernels use.

Irradiance of a near-field LED at a point is
``intensity * max(0, a . (-l)) ** mu / d**2 * working_distance_mm**2`` with
``l`` the unit vector from the point to the LED, ``d`` its distance and ``a``
the LED's unit axis; the ``working_distance_mm**2`` factor makes the value 1
for an isotropic unit LED straight above the part at the working distance, so
albedos stay comparable between the two models.

References
----------
.. [1] R. J. Woodham, "Photometric method for determining surface orientation
   from multiple images", Optical Engineering 19(1), 1980.
.. [2] R. Mecca, A. Wetzler, A. Bruckstein, R. Kimmel, "Near field photometric
   stereo with point light sources", SIAM J. Imaging Sci. 7(4), 2014.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Union

import numpy as np

from algorithms.errors import CountMismatchError, LightsError

__all__ = [
    "DistantLights",
    "NearFieldLights",
    "PlaneGeometry",
    "LightModel",
    "ring_positions",
    "quad_positions",
    "load_lights_txt",
    "save_lights_txt",
    "read_number_rows",
    "pixel_coordinates_mm",
    "light_condition",
    "MAX_LIGHT_CONDITION",
]


def _as_unit_rows(vectors: np.ndarray, what: str, path=None) -> tuple[np.ndarray, np.ndarray]:
    """Split ``(k, 3)`` vectors into unit directions and norms; reject bad rows."""
    v = np.asarray(vectors, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise LightsError(f"{what} must be a non-empty (k, 3) array, got shape {v.shape}", path)
    if not np.all(np.isfinite(v)):
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
        raise LightsError(f"{what} has non-finite values in row(s) {bad.tolist()}", path)
    norms = np.linalg.norm(v, axis=1)
    if np.any(norms < 1e-9):
        bad = np.flatnonzero(norms < 1e-9)
        raise LightsError(f"{what} has zero-length vector(s) in row(s) {bad.tolist()}", path)
    return v / norms[:, None], norms


@dataclass(frozen=True)
class DistantLights:
    """Distant (directional) lights.

    Parameters
    ----------
    directions : (k, 3) array
        Directions towards each light; normalised on construction.
    intensities : (k,) array, optional
        Relative intensities (default 1).
    """

    directions: np.ndarray
    intensities: np.ndarray | None = None

    def __post_init__(self):
        d, _ = _as_unit_rows(self.directions, "light directions")
        k = d.shape[0]
        inten = np.ones(k) if self.intensities is None else np.asarray(self.intensities, dtype=np.float64)
        if inten.shape != (k,) or not np.all(np.isfinite(inten)) or np.any(inten <= 0):
            raise LightsError(f"intensities must be {k} positive finite values, got {inten!r}")
        object.__setattr__(self, "directions", d)
        object.__setattr__(self, "intensities", inten)

    kind = "distant"

    @property
    def k(self) -> int:
        return self.directions.shape[0]

    @property
    def is_distant(self) -> bool:
        return True

    def matrix(self) -> np.ndarray:
        """``(k, 3)`` float32 scaled light vectors ``intensity * direction``."""
        return (self.directions * self.intensities[:, None]).astype(np.float32)

    def pixel_vectors(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """``(n, k, 3)`` float32: the same ``matrix()`` for every pixel."""
        n = np.asarray(rows).size
        return np.broadcast_to(self.matrix(), (n, self.k, 3))

    def planar_vectors(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """``(3, k, n)`` float32: ``matrix().T`` broadcast to every pixel (a read-only view)."""
        n = np.asarray(rows).size
        return np.broadcast_to(self.matrix().T[:, :, None], (3, self.k, n))

    def subset(self, index) -> "DistantLights":
        return DistantLights(self.directions[index], self.intensities[index])

    def to_dict(self) -> dict:
        return {"kind": "distant", "directions": self.directions.tolist(), "intensities": self.intensities.tolist()}


def pixel_coordinates_mm(rows, cols, shape, pixel_size_mm: float, working_distance_mm: float) -> np.ndarray:
    """``(n, 3)`` float64 part-plane points (mm) seen by pixels ``(rows, cols)``."""
    h, w = shape
    rows = np.asarray(rows, dtype=np.float64).ravel()
    cols = np.asarray(cols, dtype=np.float64).ravel()
    pts = np.empty((rows.size, 3))
    pts[:, 0] = (cols - (w - 1) / 2.0) * pixel_size_mm
    pts[:, 1] = ((h - 1) / 2.0 - rows) * pixel_size_mm
    pts[:, 2] = -working_distance_mm
    return pts


@dataclass(frozen=True)
class NearFieldLights:
    """Point LEDs close to the part (inverse-square fall-off, optional ``cos^mu``).

    Parameters
    ----------
    positions_mm : (k, 3) array
        LED positions in mm relative to the camera's optical centre.
    working_distance_mm : float
        Distance from the optical centre to the (flat) part, mm, > 0.
    pixel_size_mm : float
        Size of one pixel on the part, mm, > 0.
    intensities : (k,) array, optional
        Relative radiant intensities (default 1).
    mu : float or (k,) array, optional
        Anisotropy exponent of each LED's ``cos^mu`` emission lobe (0: isotropic).
    axes : (k, 3) array, optional
        Principal emission direction of each LED (default straight down, -z).
    """

    positions_mm: np.ndarray
    working_distance_mm: float
    pixel_size_mm: float
    intensities: np.ndarray | None = None
    mu: Union[float, np.ndarray] = 0.0
    axes: np.ndarray | None = None

    kind = "near"

    def __post_init__(self):
        p = np.asarray(self.positions_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0 or not np.all(np.isfinite(p)):
            raise LightsError(f"LED positions must be a finite (k, 3) array in mm, got shape {p.shape}")
        k = p.shape[0]
        if not (np.isfinite(self.working_distance_mm) and self.working_distance_mm > 0):
            raise LightsError(f"working_distance_mm must be > 0, got {self.working_distance_mm}")
        if not (np.isfinite(self.pixel_size_mm) and self.pixel_size_mm > 0):
            raise LightsError(f"pixel_size_mm must be > 0, got {self.pixel_size_mm}")
        if np.any(p[:, 2] <= -self.working_distance_mm):
            raise LightsError("every LED must lie above the part plane (z > -working_distance_mm)")
        inten = np.ones(k) if self.intensities is None else np.asarray(self.intensities, dtype=np.float64)
        if inten.shape != (k,) or not np.all(np.isfinite(inten)) or np.any(inten <= 0):
            raise LightsError(f"intensities must be {k} positive finite values")
        mu = np.broadcast_to(np.asarray(self.mu, dtype=np.float64), (k,)).copy()
        if not np.all(np.isfinite(mu)) or np.any(mu < 0):
            raise LightsError("anisotropy mu must be finite and >= 0")
        axes = np.tile([0.0, 0.0, -1.0], (k, 1)) if self.axes is None else self.axes
        axes, _ = _as_unit_rows(axes, "LED axes")
        if axes.shape[0] != k:
            raise LightsError(f"{axes.shape[0]} LED axes for {k} LEDs")
        object.__setattr__(self, "positions_mm", p)
        object.__setattr__(self, "intensities", inten)
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "working_distance_mm", float(self.working_distance_mm))
        object.__setattr__(self, "pixel_size_mm", float(self.pixel_size_mm))

    @property
    def k(self) -> int:
        return self.positions_mm.shape[0]

    @property
    def is_distant(self) -> bool:
        return False

    def matrix(self) -> np.ndarray:
        raise TypeError("near-field lights have no single light matrix; use pixel_vectors()")

    def planar_vectors(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """``(3, k, n)`` float32 scaled light vectors, component-major (see module docstring).

        The layout solvers want (contiguous ``(k, n)`` planes per component);
        computed in float32 from the separable geometry of the flat part.
        """
        pts = pixel_coordinates_mm(rows, cols, shape, self.pixel_size_mm, self.working_distance_mm)
        pos = self.positions_mm.astype(np.float32)
        out = np.empty((3, self.k, pts.shape[0]), np.float32)
        for c in range(3):  # 3 components, each a (k, n) plane
            np.subtract(pos[:, c, None], pts[None, :, c].astype(np.float32), out=out[c])
        d2 = np.einsum("ckn,ckn->kn", out, out)
        inv_d = np.sqrt(d2, out=d2)
        np.divide(1, inv_d, out=inv_d)
        # unit * intensity * wd^2 / d^2  ==  vec * intensity * wd^2 / d^3
        scale = inv_d * inv_d
        scale *= inv_d
        scale *= (self.intensities * self.working_distance_mm**2).astype(np.float32)[:, None]
        if np.any(self.mu):
            cos_axis = np.einsum("ckn,kc->kn", out, -self.axes.astype(np.float32))
            cos_axis *= inv_d
            np.maximum(cos_axis, 0, out=cos_axis)
            scale *= cos_axis ** self.mu.astype(np.float32)[:, None]
        out *= scale
        return out

    def pixel_vectors(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """``(n, k, 3)`` float32 scaled light vectors (see module docstring)."""
        return np.ascontiguousarray(self.planar_vectors(rows, cols, shape).transpose(2, 1, 0))

    def plane_geometry(self, shape: tuple[int, int]) -> "PlaneGeometry":
        """The light vectors of an ``(h, w)`` frame split into per-row and per-column terms
        (:class:`PlaneGeometry`), for solvers that evaluate them block by block without
        :meth:`planar_vectors`' per-pixel, per-light vector arrays."""
        h, w = shape
        q = self.positions_mm.copy()
        q[:, 2] += self.working_distance_mm  # LED relative to the part plane's origin (0, 0, -wd)
        x = (np.arange(w) - (w - 1) / 2.0) * self.pixel_size_mm
        y = ((h - 1) / 2.0 - np.arange(h)) * self.pixel_size_mm
        dx, dy = q[:, 0, None] - x[None, :], q[:, 1, None] - y[None, :]  # (k, w), (k, h)
        f32 = np.float32
        if np.any(self.mu):  # -a . (q - p) = cos(axis) * d, split into its column and row terms
            cu = (-self.axes[:, 0, None] * dx).astype(f32)
            cv = (-self.axes[:, 1, None] * dy - (self.axes[:, 2] * q[:, 2])[:, None]).astype(f32)
        else:
            cu = cv = None
        return PlaneGeometry(q, x.astype(f32), y.astype(f32), (dx * dx).astype(f32),
                             (dy * dy + q[:, 2, None] ** 2).astype(f32), cu, cv,
                             self.intensities * self.working_distance_mm**2, self.mu.copy())

    def mean_directions(self, shape: tuple[int, int]) -> np.ndarray:
        """``(k, 3)`` unit directions seen from the image centre (a distant approximation)."""
        h, w = shape
        v = self.pixel_vectors(np.array([(h - 1) / 2]), np.array([(w - 1) / 2]), shape)[0].astype(np.float64)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def subset(self, index) -> "NearFieldLights":
        return NearFieldLights(
            self.positions_mm[index], self.working_distance_mm, self.pixel_size_mm,
            self.intensities[index], self.mu[index], self.axes[index],
        )

    def to_dict(self) -> dict:
        return {
            "kind": "near",
            "positions_mm": self.positions_mm.tolist(),
            "working_distance_mm": self.working_distance_mm,
            "pixel_size_mm": self.pixel_size_mm,
            "intensities": self.intensities.tolist(),
            "mu": self.mu.tolist(),
            "axes": self.axes.tolist(),
        }


@dataclass(frozen=True)
class PlaneGeometry:
    """Near-field light vectors of one frame size, in separable form (:meth:`NearFieldLights.plane_geometry`).

    On the flat part, pixel ``(row, col)`` sees the point ``p = (x[col], y[row], 0)`` (mm, relative to
    the part plane's origin ``(0, 0, -working_distance_mm)``) and the scaled light vector of LED ``j``
    is ``scale[j] * e[j] * (q[j] - p)``, with the geometric factor

        e = |q - p|^-3 * max(0, cos_axis)^mu,   |q - p|^2 = u[j, col] + v[j, row],
        cos_axis * |q - p| = cu[j, col] + cv[j, row]

    (:meth:`factors`); this is exactly :meth:`NearFieldLights.planar_vectors`, factored so that a
    solver needs one ``(k, n)`` array per block instead of three.

    Attributes
    ----------
    q : (k, 3) float64
        LED positions relative to the part plane's origin, mm.
    x, y : (w,), (h,) float32
        Part coordinates of the columns and rows, mm (x right, y up).
    u, v : (k, w), (k, h) float32
        ``(q_x - x)^2`` and ``(q_y - y)^2 + q_z^2``, mm^2.
    cu, cv : (k, w), (k, h) float32 or None
        Column and row terms of ``-axis . (q - p)``, mm; None when every ``mu`` is 0.
    scale : (k,) float64
        ``intensity * working_distance_mm^2``.
    mu : (k,) float64
        Anisotropy exponents.
    """

    q: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    v: np.ndarray
    cu: np.ndarray | None
    cv: np.ndarray | None
    scale: np.ndarray
    mu: np.ndarray

    def factors(self, rows, cols=None, times: np.ndarray | None = None) -> np.ndarray:
        """The geometric factors ``e`` (float32, mm^-3) of a block of pixels, or ``e * times``.

        ``factors(slice(r0, r1))``: every pixel of rows ``r0 .. r1 - 1``, as ``(k, (r1 - r0) * w)``
        in row-major order; ``factors(rows, cols)`` with two ``(n,)`` index arrays: those
        pixels, ``(k, n)``. ``times``: a ``(k, n)`` array (the block's intensities) the factors
        are multiplied with on the way, at no extra pass over the block when ``mu`` is 0.
        """
        k = self.u.shape[0]
        if cols is None:  # whole rows: broadcast the column and row terms
            d2 = np.add(self.u[:, None, :], self.v[:, rows, None]).reshape(k, -1)
            num = None if self.cu is None else np.add(self.cu[:, None, :], self.cv[:, rows, None]).reshape(k, -1)
        else:
            d2 = self.u[:, cols] + self.v[:, rows]
            num = None if self.cu is None else self.cu[:, cols] + self.cv[:, rows]
        d = np.sqrt(d2)
        if num is not None:  # cos^mu, cos = num / d
            num /= d
            np.maximum(num, 0, out=num)
            mu = self.mu.astype(np.float32)[:, None]
            if not np.all(mu == 1):
                num **= mu
        d2 *= d  # d^3
        e = np.divide(1 if times is None else times, d2, out=d2)
        if num is not None:
            e *= num
        return e


LightModel = Union[DistantLights, NearFieldLights]


def light_model_from_dict(d: dict) -> LightModel:
    """Inverse of ``to_dict()`` of either model (missing optional keys take their defaults)."""
    def opt(key):
        return None if d.get(key) is None else np.asarray(d[key], dtype=np.float64)

    if d.get("kind") == "distant":
        return DistantLights(np.asarray(d["directions"], dtype=np.float64), opt("intensities"))
    if d.get("kind") == "near":
        return NearFieldLights(
            np.asarray(d["positions_mm"], dtype=np.float64), d["working_distance_mm"], d["pixel_size_mm"],
            opt("intensities"), d.get("mu", 0.0), opt("axes"),
        )
    raise LightsError(f"unknown light model kind {d.get('kind')!r}")


#: Largest condition number of the unit light-direction matrix a stack may have:
#: the L2 normal error grows up to this factor times the relative intensity
#: error, so past it a 1 % intensity error can tilt a normal by more than a radian.
MAX_LIGHT_CONDITION = 100.0


def light_condition(lights: LightModel, shape: tuple[int, int]) -> float:
    """Condition number of the ``(k, 3)`` unit light directions (``inf`` if rank < 3).

    Near-field models use the directions seen from the image centre
    (:meth:`NearFieldLights.mean_directions`); intensities do not enter.

    Examples
    --------
    >>> ring = DistantLights(np.array([[1, 0, 1], [0, 1, 1], [-1, 0, 1], [0, -1, 1]], float))
    >>> round(light_condition(ring, (8, 8)), 3)
    1.414
    >>> light_condition(DistantLights(np.array([[0, 0, 1.0]] * 3)), (8, 8))
    inf
    """
    d = lights.directions if lights.is_distant else lights.mean_directions(shape)
    s = np.linalg.svd(np.asarray(d, dtype=np.float64), compute_uv=False)
    if s.size < 3 or s[2] <= s[0] * 1e-12:
        return float("inf")
    return float(s[0] / s[2])


def ring_positions(n: int, radius_mm: float, height_mm: float, phase_deg: float = 0.0) -> np.ndarray:
    """``(n, 3)`` positions of ``n`` LEDs evenly on a ring around the optical axis.

    LED ``i`` sits at angle ``phase_deg + 360 * i / n`` counter-clockwise from +x,
    in the plane ``z = -height_mm`` (mm below the optical centre; 0 for a ring
    flush with the lens).
    """
    if n < 1 or radius_mm <= 0:
        raise LightsError(f"a ring needs n >= 1 LEDs and radius > 0, got n={n}, radius={radius_mm}")
    a = np.deg2rad(phase_deg) + 2 * np.pi * np.arange(n) / n
    return np.stack([radius_mm * np.cos(a), radius_mm * np.sin(a), np.full(n, -float(height_mm))], axis=1)


def quad_positions(radius_mm: float, height_mm: float, phase_deg: float = 0.0) -> np.ndarray:
    """``(4, 3)`` positions of four strips at 90 degrees (right, top, left, bottom)."""
    return ring_positions(4, radius_mm, height_mm, phase_deg)


def read_number_rows(path: str | Path) -> list[list[float]]:
    """The rows of numbers of a text file (light directions, intensities).

    Numbers are separated by blanks or commas; blank lines and ``#``
    comments are skipped. Rows may have different lengths (the caller checks).

    Raises
    ------
    LightsError
        The file cannot be read, or a line is not numbers (naming the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # files saved by Windows tools may start with a byte-order mark
    except (OSError, UnicodeDecodeError) as exc:
        raise LightsError(f"cannot read light file: {exc}", path) from exc
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            rows.append([float(t) for t in line.replace(",", " ").split()])
        except ValueError:
            raise LightsError(f"line {lineno} is not numbers: {line!r}", path) from None
    return rows


def load_lights_txt(path: str | Path, k: int | None = None) -> DistantLights:
    """Read distant light directions from a text file.

    Two layouts are accepted: ``k`` lines of ``x y z`` (optionally a fourth
    column with the intensity), or the uw-psm layout whose first line is the
    count. Blank lines and ``#`` comments are ignored. In the 3-column form
    the vectors' lengths are the relative intensities (normalised to the
    brightest; all equal when the lengths are), which is how
    :func:`save_lights_txt` and the SVD estimate write them.

    Raises
    ------
    LightsError
        Unparsable numbers, wrong column count, non-finite or zero vectors.
    CountMismatchError
        ``k`` is given and differs from the number of vectors.
    """
    path = Path(path)
    rows = read_number_rows(path)
    if not rows:
        raise LightsError("light file holds no vectors", path)
    if len(rows[0]) == 1:  # uw-psm: count first
        count = rows[0][0]
        rows = rows[1:]
        if count != len(rows):
            raise LightsError(f"header says {count:g} lights but {len(rows)} vectors follow", path)
    widths = {len(r) for r in rows}
    if widths - {3, 4} or len(widths) != 1:
        raise LightsError(f"each light line needs 3 (x y z) or 4 (x y z intensity) numbers, got {sorted(widths)}", path)
    arr = np.asarray(rows, dtype=np.float64)
    if k is not None and arr.shape[0] != k:
        raise CountMismatchError(f"{arr.shape[0]} light vectors for {k} images", path)
    try:
        if arr.shape[1] == 4:
            return DistantLights(arr[:, :3], arr[:, 3])
        # vector length in a 3-column file is the intensity (SVD output keeps it)
        _, norms = _as_unit_rows(arr, "light vectors", path)
        return DistantLights(arr, norms / norms.max() if np.ptp(norms) > 1e-6 * norms.max() else None)
    except LightsError as exc:
        raise LightsError(exc.reason, path) from None


def save_lights_txt(path: str | Path, lights: DistantLights) -> None:
    """Write lights in the uw-psm layout (count first).

    Equal intensities give unit directions; otherwise each vector's length is
    its intensity relative to the brightest, which :func:`load_lights_txt`
    reads back as the intensities.
    """
    path = Path(path)
    vec = lights.directions * (lights.intensities / lights.intensities.max())[:, None]
    lines = [str(lights.k)] + [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in vec]
    path.write_text("\n".join(lines) + "\n")
