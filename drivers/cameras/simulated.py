"""Simulated camera: renders the synthetic carton under whatever the lights show.

Each grab asks the light controller for its channel levels *now* (not the
rig's intention, ``LightController.state()``), sums the per-light renders of
:mod:`algorithms.render` weighted by the levels in [0, 1] (light adds linearly), then applies the sensor:

    value = black_level + gain * exposure_ms / REFERENCE_EXPOSURE_MS * radiance
            + shot noise + read noise,

clipped to [0, 1] (saturation) and quantised to ``bits``. A radiance of 1 (a
white Lambertian surface facing a unit light) reaches full scale at 10 ms and
gain 1. Per-light renders are computed once, when the camera is opened, and
cached, so a capture costs only sums, the sensor model and the noise.

Industrial sensor sizes (2448 x 2048 and up): the scene is rendered at
``surface.shape`` and up-sampled bilinearly to ``sensor_shape`` when they
differ (:func:`render_shape` picks a render of at most
:data:`MAX_RENDER_PIXELS`: the renderer costs seconds per light and megapixel,
a camera does not); the sensor model and the noise are computed at the full
sensor size. Noise samples are windows of one standard-normal bank of
``h w + NOISE_SHIFTS`` values drawn once from ``seed``, at a random offset per
frame: per pixel the values across frames are independent draws (unless two
offsets coincide) and the statistics are those of fresh draws, at a fraction
of the cost of a Gaussian generator over 5 MP per frame.

Fault injection (for rig tests): :meth:`SimulatedCamera.inject` makes the
next grabs time out or report the camera unplugged.

A line of parts: given ``parts`` (e.g. an
:class:`algorithms.render.defects.PartLine`, a seeded mix of good and
defective cartons), :meth:`SimulatedCamera.next_part` puts the next part
under the camera and returns its ground truth; the rig calls it before each
part's capture. Renders of the good part (the same surface object each
time) stay cached; a defective part is rendered afresh (24 renders for a
ring24 capture).

Calibration targets: :meth:`SimulatedCamera.show_target` puts a chrome
sphere (``"chrome"``, :func:`algorithms.render.sphere_surface`) or a flat
white Lambertian card (``"flat"``, :func:`algorithms.render.flat_surface`)
in front of the camera instead of the part (``"part"``), as an operator
would for a calibration capture.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Mapping, Sequence

import numpy as np

from algorithms.lights import LightModel
from algorithms.render import Surface
from drivers.cameras.base import CameraSettings, Cue, Frame, ImagerInfo, crop_roi
from drivers.errors import DeviceDisconnected, DeviceTimeout, DriverError

__all__ = ["SimulatedCamera", "REFERENCE_EXPOSURE_MS", "TARGETS", "MAX_RENDER_PIXELS", "render_shape"]

REFERENCE_EXPOSURE_MS = 10.0
#: largest scene render (pixels); bigger sensors get an up-sampled render (1024 x 1024 and below: exact)
MAX_RENDER_PIXELS = 1024 * 1024
#: distinct noise windows of the noise bank
NOISE_SHIFTS = 1 << 16

#: what the simulated camera can be shown: the part, a chrome sphere, a flat white card
TARGETS = ("part", "chrome", "flat")

LevelSource = Callable[[], Mapping[int, float] | Sequence[float]]


def render_shape(sensor_shape: tuple[int, int], max_pixels: int = MAX_RENDER_PIXELS) -> tuple[int, int]:
    """``(h, w)`` to render a scene at for a ``(h, w)`` sensor: the sensor's own up to
    ``max_pixels``, else the same aspect ratio scaled down to at most ``max_pixels``.

    Examples
    --------
    >>> render_shape((512, 512))
    (512, 512)
    >>> render_shape((2048, 2448))
    (936, 1119)
    """
    h, w = (int(v) for v in sensor_shape)
    if h * w <= max_pixels:
        return h, w
    scale = (max_pixels / (h * w)) ** 0.5
    return max(2, int(h * scale)), max(2, int(w * scale))


class SimulatedCamera(CameraSettings):
    """A camera looking at a synthetic :class:`~algorithms.render.Surface`.

    Parameters
    ----------
    surface : Surface
        The part (with its ground truth), e.g. ``carton_surface(...)``.
    lights : LightModel
        Where the physical lights are (one per entry of ``channels``).
    channels : sequence of int
        Light-controller channel of each light, in light order.
    levels : callable
        Returns the controller's current channel levels in [0, 1]: a sequence
        indexed by channel (``LightController.state``) or a mapping ``channel -> level``.
    exposure_ms, gain : float
        Initial sensor settings.
    bits : int
        ADC depth (8..16).
    noise_sigma : float
        Read noise, fraction of full scale.
    full_well : float
        Electrons at full scale (shot noise ``sqrt(value / full_well)``); 0: none.
    black_level : float
        Dark offset, fraction of full scale.
    roi : (x, y, w, h), optional
        Crop of the rendered field.
    seed : int
        Noise seed.
    sensor_shape : (h, w), optional
        Sensor pixels when the scene is rendered at a lower resolution
        (``surface.shape``, with a pixel size scaled by the same factor so the
        field of view in mm is the sensor's): renders and ground truth are
        up-sampled to it. Default: ``surface.shape``.
    parts : callable, optional
        ``parts() -> (Surface, truth dict)``: the next part of a line
        (:meth:`next_part`); without it the camera always shows ``surface``.
    """

    kind = "simulated"

    def __init__(self, surface: Surface, lights: LightModel, channels: Sequence[int], levels: LevelSource, *,
                 exposure_ms: float = REFERENCE_EXPOSURE_MS, gain: float = 1.0, bits: int = 12,
                 noise_sigma: float = 0.002, full_well: float = 20000.0, black_level: float = 0.01,
                 roi: tuple[int, int, int, int] | None = None, seed: int = 0,
                 sensor_shape: tuple[int, int] | None = None,
                 parts: Callable[[], tuple[Surface, dict]] | None = None):
        if len(channels) != lights.k:
            raise ValueError(f"{len(channels)} channels for {lights.k} lights")
        if not 8 <= int(bits) <= 16:
            raise ValueError(f"bits must be in 8..16, got {bits}")
        if noise_sigma < 0 or full_well < 0 or not 0 <= black_level < 1:
            raise ValueError("noise_sigma, full_well must be >= 0 and black_level in [0, 1)")
        self.surface = surface
        self.target = "part"
        self._part = surface
        self.lights = lights
        self.channels = [int(c) for c in channels]
        self._levels = levels
        self._exposure = float(exposure_ms)
        self._gain = float(gain)
        self.bits = int(bits)
        self.noise_sigma = float(noise_sigma)
        self.full_well = float(full_well)
        self.black_level = float(black_level)
        self._roi = None if roi is None else tuple(int(v) for v in roi)
        self.sensor_shape = tuple(int(v) for v in (sensor_shape or surface.shape))
        self._render_lights = lights  # up-sampled: near-field lights at the render's pixel size (same mm)
        if self.sensor_shape != surface.shape and not lights.is_distant:
            self._render_lights = dataclasses.replace(lights, pixel_size_mm=surface.pixel_size_mm)
        self._rng = np.random.default_rng(seed)
        self._noise: np.ndarray | None = None
        self._cache: dict[int, np.ndarray] = {}
        self._part_cache = self._cache
        self._parts, self._base, self._base_cache = parts, surface, self._cache
        self._faults: list[str] = []
        self._open = False
        self._count = 0
        self.renders = 0  # per-light renders computed (cache misses)

    # -- fault injection ------------------------------------------------------
    def inject(self, fault: str, count: int = 1) -> None:
        """Make the next ``count`` grabs fail: ``"timeout"`` or ``"unplug"``."""
        if fault not in ("timeout", "unplug"):
            raise ValueError(f"unknown camera fault {fault!r}; expected 'timeout' or 'unplug'")
        self._faults.extend([fault] * int(count))

    # -- a line of parts ---------------------------------------------------------
    def next_part(self) -> dict | None:
        """Put the next part of ``parts`` under the camera; returns its ground truth (``None``: no line).

        The part is shown from the next grab on (after a calibration target,
        once the target is taken away). The good part keeps its cached renders.
        """
        if self._parts is None:
            return None
        surface, truth = self._parts()
        if surface is not self._part:
            self._part = surface
            self._part_cache = self._base_cache if surface is self._base else {}
            if self.target == "part":
                self.surface, self._cache = self._part, self._part_cache
        return truth

    # -- calibration targets ---------------------------------------------------
    def show_target(self, target: str) -> None:
        """Show ``target`` (one of :data:`TARGETS`) to the camera from the next grab on.

        ``"chrome"``: a mirror sphere of radius 0.4 min(h, w) centred in the
        field; ``"flat"``: a white (albedo 1) flat Lambertian card filling
        it; ``"part"``: the part again (its cached renders are kept).

        Raises
        ------
        ValueError
            Unknown target.
        """
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; expected one of {', '.join(TARGETS)}")
        if target == self.target:
            return
        if target == "part":
            self.surface, self._cache = self._part, self._part_cache
        else:
            from algorithms.render import flat_surface, sphere_surface

            ps, shape = self._part.pixel_size_mm, self._part.shape
            self.surface = (sphere_surface(shape, chrome=True, pixel_size_mm=ps) if target == "chrome"
                            else flat_surface(shape, pixel_size_mm=ps))
            self._cache = {}
        self.target = target

    # -- Imager -----------------------------------------------------------------
    def open(self) -> None:
        """Open, rendering every light not rendered yet (so no capture waits for the renderer)."""
        for j in range(self.lights.k):
            self._light(j)
        self._open = True

    def close(self) -> None:
        self._open = False

    def info(self) -> ImagerInfo:
        h, w = self.sensor_shape
        shape = (h, w) if self._roi is None else (self._roi[3], self._roi[2])
        return ImagerInfo(self.kind, "simulated camera", {"scene": self.surface.meta.get("scene", "surface"),
                                                          "sensor": [w, h]}, shape, self.bits)

    def cue(self, shot: Cue) -> None:
        """Ignored: the simulated camera sees what the controller shows."""

    def _light(self, j: int) -> np.ndarray:
        img = self._cache.get(j)
        if img is None:
            img = self.surface.render(self._render_lights, index=j)[0]
            self._cache[j] = img
            self.renders += 1
        return img

    def _current_levels(self) -> np.ndarray:
        lv = self._levels()
        if isinstance(lv, Mapping):
            return np.array([lv.get(c, 0) for c in self.channels], np.float64)
        return np.array([lv[c] if c < len(lv) else 0 for c in self.channels], np.float64)

    def radiance(self) -> np.ndarray:
        """``(h, w)`` float32 noise-free radiance at the sensor size under the current light levels."""
        weights = self._current_levels()
        out = np.zeros(self.surface.shape, np.float32)
        for j in np.flatnonzero(weights > 0):
            out += np.float32(weights[j]) * self._light(int(j))
        return self._to_sensor(out)

    def _to_sensor(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        """``img`` at render resolution -> sensor resolution (bilinear, or nearest for masks)."""
        if img.shape[:2] == self.sensor_shape:
            return img
        import cv2

        h, w = self.sensor_shape
        src = img.astype(np.uint8) if nearest else img
        out = cv2.resize(src, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)
        return out.astype(bool) if nearest else out

    def _unit_noise(self) -> np.ndarray:
        """``(h, w)`` standard-normal samples: a window of the noise bank at a random offset."""
        h, w = self.sensor_shape
        if self._noise is None:
            self._noise = self._rng.standard_normal(h * w + NOISE_SHIFTS, dtype=np.float32)
        start = int(self._rng.integers(NOISE_SHIFTS))
        return self._noise[start:start + h * w].reshape(h, w)

    def grab(self, timeout: float) -> Frame:
        if not self._open:
            raise DriverError("simulated camera is not open", device="simulated")
        if self._faults:
            fault = self._faults.pop(0)
            if fault == "timeout":
                raise DeviceTimeout(f"no frame within {timeout:g} s (injected)", device="simulated")
            raise DeviceDisconnected("camera unplugged (injected)", device="simulated")
        signal = self.radiance()  # a fresh array: the sensor model runs in place on it
        signal *= np.float32(self._gain * self._exposure / REFERENCE_EXPOSURE_MS)
        signal += np.float32(self.black_level)
        if self.full_well > 0:  # sigma^2 = read^2 + signal gain / full_well, in place
            sigma = np.maximum(signal, 0)
            sigma *= np.float32(self._gain / self.full_well)
            sigma += np.float32(self.noise_sigma ** 2)
            np.sqrt(sigma, out=sigma)
            sigma *= self._unit_noise()
            signal += sigma
        elif self.noise_sigma > 0:
            signal += np.float32(self.noise_sigma) * self._unit_noise()
        levels = np.float32(2 ** self.bits - 1)
        data = np.clip(signal, 0.0, 1.0, out=signal)
        data *= levels
        np.rint(data, out=data)
        data /= levels
        try:
            data = crop_roi(data, self._roi)
        except ValueError as exc:
            raise DriverError(str(exc), device="simulated") from None
        self._count += 1
        return Frame(np.ascontiguousarray(data, dtype=np.float32), time.time(), self.bits, self._exposure,
                     self._gain, self._count, {"renders": self.renders})

    def ground_truth(self) -> dict:
        """The part's truth, cropped like the frames: ``normals``, ``albedo``, ``depth_mm``,
        ``foil_mask``, ``emboss_mask`` (arrays or None) and ``foil_offset_mm``."""
        s = self.surface
        up = s.shape != self.sensor_shape

        def crop(a, nearest=False):
            return None if a is None else np.ascontiguousarray(crop_roi(self._to_sensor(a, nearest), self._roi))

        normals = crop(s.normals)
        if up:  # bilinear normals are shorter than 1 between samples
            normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        scale = s.shape[1] / self.sensor_shape[1]
        return {
            "normals": normals, "albedo": crop(s.albedo), "depth_mm": crop(s.depth_mm),
            "foil_mask": crop(s.foil_mask, True), "emboss_mask": crop(s.emboss_mask, True),
            "foil_offset_mm": tuple(s.foil_offset_mm), "pixel_size_mm": s.pixel_size_mm * scale,
        }
