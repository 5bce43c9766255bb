"""Simulated camera: renders the synthetic carton under whatever the lights show.

Each grab asks the light controller for its channel levels *now* (not the
rig's intention, ``LightController.state()``), sums the per-light renders of
:mod:`algorithms.render` weighted by the levels in [0, 1] (light adds linearly), then applies the sensor:

    value = black_level + gain * exposure_ms / REFERENCE_EXPOSURE_MS * radiance
            + shot noise + read noise,

clipped to [0, 1] (saturation) and quantised to ``bits``. A radiance of 1 (a
white Lambertian surface facing a unit light) reaches full scale at 10 ms and
gain 1. Per-light renders are computed once and cached, so a 24-light
capture costs 24 renders the first time and only sums afterwards.

Fault injection (for rig tests): :meth:`SimulatedCamera.inject` makes the
next grabs time out or report the camera unplugged.

Calibration targets: :meth:`SimulatedCamera.show_target` puts a chrome
sphere (``"chrome"``, :func:`algorithms.render.sphere_surface`) or a flat
white Lambertian card (``"flat"``, :func:`algorithms.render.flat_surface`)
in front of the camera instead of the part (``"part"``), as an operator
would for a calibration capture.
"""

from __future__ import annotations

import time
from typing import Callable, Mapping, Sequence

import numpy as np

from algorithms.lights import LightModel
from algorithms.render import Surface
from drivers.cameras.base import CameraSettings, Cue, Frame, ImagerInfo, crop_roi
from drivers.errors import DeviceDisconnected, DeviceTimeout, DriverError

__all__ = ["SimulatedCamera", "REFERENCE_EXPOSURE_MS", "TARGETS"]

REFERENCE_EXPOSURE_MS = 10.0

#: what the simulated camera can be shown: the part, a chrome sphere, a flat white card
TARGETS = ("part", "chrome", "flat")

LevelSource = Callable[[], Mapping[int, float] | Sequence[float]]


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
    """

    kind = "simulated"

    def __init__(self, surface: Surface, lights: LightModel, channels: Sequence[int], levels: LevelSource, *,
                 exposure_ms: float = REFERENCE_EXPOSURE_MS, gain: float = 1.0, bits: int = 12,
                 noise_sigma: float = 0.002, full_well: float = 20000.0, black_level: float = 0.01,
                 roi: tuple[int, int, int, int] | None = None, seed: int = 0):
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
        self._rng = np.random.default_rng(seed)
        self._cache: dict[int, np.ndarray] = {}
        self._part_cache = self._cache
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
        self._open = True

    def close(self) -> None:
        self._open = False

    def info(self) -> ImagerInfo:
        h, w = self.surface.shape
        shape = (h, w) if self._roi is None else (self._roi[3], self._roi[2])
        return ImagerInfo(self.kind, "simulated camera", {"scene": self.surface.meta.get("scene", "surface"),
                                                          "sensor": [w, h]}, shape, self.bits)

    def cue(self, shot: Cue) -> None:
        """Ignored: the simulated camera sees what the controller shows."""

    def _light(self, j: int) -> np.ndarray:
        img = self._cache.get(j)
        if img is None:
            img = self.surface.render(self.lights, index=j)[0]
            self._cache[j] = img
            self.renders += 1
        return img

    def _current_levels(self) -> np.ndarray:
        lv = self._levels()
        if isinstance(lv, Mapping):
            return np.array([lv.get(c, 0) for c in self.channels], np.float64)
        return np.array([lv[c] if c < len(lv) else 0 for c in self.channels], np.float64)

    def radiance(self) -> np.ndarray:
        """``(h, w)`` float32 noise-free radiance under the current light levels."""
        weights = self._current_levels()
        out = np.zeros(self.surface.shape, np.float32)
        for j in np.flatnonzero(weights > 0):
            out += np.float32(weights[j]) * self._light(int(j))
        return out

    def grab(self, timeout: float) -> Frame:
        if not self._open:
            raise DriverError("simulated camera is not open", device="simulated")
        if self._faults:
            fault = self._faults.pop(0)
            if fault == "timeout":
                raise DeviceTimeout(f"no frame within {timeout:g} s (injected)", device="simulated")
            raise DeviceDisconnected("camera unplugged (injected)", device="simulated")
        signal = self.radiance()
        signal *= np.float32(self._gain * self._exposure / REFERENCE_EXPOSURE_MS)
        signal += np.float32(self.black_level)
        noise_var = np.float32(self.noise_sigma ** 2)
        if self.full_well > 0:
            noise_var = noise_var + np.clip(signal, 0, None) * np.float32(self._gain / self.full_well)
        signal += np.sqrt(noise_var) * self._rng.standard_normal(signal.shape, dtype=np.float32)
        levels = np.float32(2 ** self.bits - 1)
        data = np.round(np.clip(signal, 0.0, 1.0) * levels) / levels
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
        crop = (lambda a: None if a is None else np.ascontiguousarray(crop_roi(a, self._roi)))
        return {
            "normals": crop(s.normals), "albedo": crop(s.albedo), "depth_mm": crop(s.depth_mm),
            "foil_mask": crop(s.foil_mask), "emboss_mask": crop(s.emboss_mask),
            "foil_offset_mm": tuple(s.foil_offset_mm), "pixel_size_mm": s.pixel_size_mm,
        }
