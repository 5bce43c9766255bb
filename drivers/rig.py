"""The rig: lights + imager + light geometry + the capture sequence.

One capture is a fixed list of steps, each *set the lights, settle, grab*:

1. ``dark`` (optional): all lights off; the frame is subtracted from every
   other frame (clipped at 0) and kept as ``stack.dark``;
2. ``ambient`` (optional): every light on together, exposed ``1/k`` of light
   0's exposure (so it does not saturate), kept as ``stack.ambient``;
3. ``light i`` for ``i = 0..k-1``: only channel ``channels[i]`` on at
   ``level``, exposure ``exposure_ms[i]``.

Frames taken with different exposures are scaled to light 0's exposure, so
the stack is linear radiance on one scale. A failed step is retried up to
``retries`` times when the failure is transient (a timeout, a garbled or
refused command); the whole sequence must finish within ``timeout_s``. On any
failure or cancellation the lights are switched off and :class:`CaptureError`
says which step failed and why (``cause`` is the driver's typed error). The
rig then reopens its devices before the next capture, so it is usable again
once the device is back.

Device access is serialised by one lock; in the daemon only the station
thread calls the rig. This module must not import ``server``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Literal, Protocol

import numpy as np

from algorithms.lights import LightModel
from algorithms.stack import ImageStack
from drivers.cameras.base import Frame, Imager
from drivers.errors import DeviceTimeout, DriverError, ProtocolError

__all__ = [
    "Rig",
    "SequenceConfig",
    "DeviceStatus",
    "CaptureError",
    "CaptureCancelled",
    "LightController",
    "RigState",
]

RigState = Literal["idle", "capturing", "fault"]

#: failures worth another attempt of the same step
_TRANSIENT = (DeviceTimeout, ProtocolError)


class LightController(Protocol):
    """What the rig needs of a light controller (see ``drivers/lights``)."""

    def open(self) -> None: ...
    def close(self) -> None: ...
    def identify(self): ...
    def set_exclusive(self, channel: int, level: float = 1.0) -> None: ...
    def set_level(self, channel: int, level: float) -> None: ...
    def all_off(self) -> None: ...


@dataclass(frozen=True)
class SequenceConfig:
    """The capture sequence.

    Parameters
    ----------
    channels : sequence of int
        Controller channel of each light, in light order (``k`` entries).
    level : int
        Drive level of a lit channel, 1..255 (sent to the controller as ``level / 255``).
    exposure_ms : float or sequence of float
        Exposure of each light in ms (one value for all).
    settle_ms : float
        Wait after a light change before grabbing, ms.
    dark_frame, ambient_frame : bool
        Take the all-off / all-on frames.
    grab_timeout_s : float
        Longest wait for one frame, s.
    timeout_s : float
        Longest whole sequence, s.
    retries : int
        Extra attempts of a step that failed transiently.
    """

    channels: tuple[int, ...]
    level: int = 255
    exposure_ms: float | tuple[float, ...] = 10.0
    settle_ms: float = 20.0
    dark_frame: bool = True
    ambient_frame: bool = False
    grab_timeout_s: float = 2.0
    timeout_s: float = 60.0
    retries: int = 1

    def __post_init__(self):
        ch = tuple(int(c) for c in self.channels)
        if not ch or len(set(ch)) != len(ch):
            raise ValueError(f"channels must be distinct and non-empty, got {list(ch)}")
        object.__setattr__(self, "channels", ch)
        exp = self.exposure_ms
        exp = (float(exp),) * len(ch) if np.isscalar(exp) else tuple(float(e) for e in exp)
        if len(exp) != len(ch) or min(exp) <= 0:
            raise ValueError(f"exposure_ms must be > 0, one value or {len(ch)} values, got {self.exposure_ms}")
        object.__setattr__(self, "exposure_ms", exp)
        if not 1 <= int(self.level) <= 255:
            raise ValueError(f"level must be in 1..255, got {self.level}")
        if self.settle_ms < 0 or self.grab_timeout_s <= 0 or self.timeout_s <= 0 or self.retries < 0:
            raise ValueError("settle_ms, retries must be >= 0 and timeouts > 0")

    @property
    def k(self) -> int:
        return len(self.channels)


@dataclass
class DeviceStatus:
    """One device as ``relief devices`` and ``GET /v1/station`` show it."""

    kind: str
    name: str
    identity: dict = field(default_factory=dict)
    healthy: bool = True
    error: str | None = None


class CaptureError(DriverError):
    """A capture failed; the lights were switched off (``lights_off`` says if that worked).

    Attributes
    ----------
    step : str
        The failed step, e.g. ``"light 3 (channel 3): grab"`` or ``"dark: set lights"``.
    light_index : int or None
        The light whose step failed (None for dark / ambient / open).
    cause : Exception or None
        The driver's typed error.
    kind : str
        ``"lights"``, ``"imager"`` or ``"rig"``: which device failed.
    lights_off : bool
        Whether switching the lights off afterwards succeeded.
    """

    def __init__(self, step: str, *, light_index: int | None = None, cause: BaseException | None = None,
                 kind: str = "rig", lights_off: bool = True, message: str | None = None):
        self.step = step
        self.light_index = light_index
        self.cause = cause
        self.kind = kind
        self.lights_off = lights_off
        text = message or (str(cause) if cause is not None else "failed")
        super().__init__(f"{step}: {text}" + ("" if lights_off else " (and the lights could not be switched off)"),
                         errno=getattr(cause, "errno", None))
        self.device = getattr(cause, "device", None)


class CaptureCancelled(CaptureError):
    """The capture was cancelled (``cancel`` event set); the lights are off."""


@dataclass(frozen=True)
class _Step:
    label: str
    shot: int | str
    kind: str  # "dark" | "ambient" | "light"
    exposure_ms: float
    index: int | None = None


class _Landing:
    """The lit frames' ``(n, h, w)`` float32 stack, filled and made final one frame at a time.

    Each lit frame is moved into its slot as it arrives (the stack is allocated at the first one, by
    ``stack_buffer(shape)`` when given: a capture holds the stack once, not its frames and then their
    stack), and corrected there in place at once: the dark frame (the sequence's first step) subtracted
    and clipped at 0, then scaled to the first lit frame's exposure (when both exposures are > 0). Then
    ``landed(i + 1)`` says that slots ``0 .. i`` are final, so a consumer (the station's worker) can start
    on them during the capture. A frame of another shape than the first, or a dark frame of another shape,
    stops the corrections and the ``landed`` calls (:meth:`Rig._assemble` then reports the mismatch).
    """

    def __init__(self, n: int, stack_buffer: Callable[[tuple[int, ...]], np.ndarray] | None,
                 landed: Callable[[int], None] | None):
        self.n, self.make, self.landed = n, stack_buffer, landed
        self.buf: np.ndarray | None = None
        self.lit: list[Frame] = []
        self.dark: np.ndarray | None = None
        self.ok = True  # every frame so far is in its slot and final

    def add(self, f: Frame) -> None:
        """Land lit frame ``f`` in the next slot (see the class docstring)."""
        i = len(self.lit)
        if self.buf is None:
            shape = (self.n,) + f.data.shape
            self.buf = np.empty(shape, np.float32) if self.make is None else self.make(shape)
        if f.data.shape != self.buf.shape[1:] or (self.dark is not None and self.dark.shape != f.data.shape):
            self.ok = False
            self.lit.append(f)
            return
        slot = self.buf[i]
        slot[...] = f.data
        self.lit.append(replace(f, data=slot))
        if not self.ok:
            return
        if self.dark is not None:
            slot -= self.dark
            np.maximum(slot, 0, out=slot)
        ref, exp = float(self.lit[0].exposure_ms), float(f.exposure_ms)
        if ref > 0 and exp > 0 and exp != ref:
            slot *= np.float32(ref / exp)
        if self.landed is not None:
            self.landed(i + 1)


class Rig:
    """Lights + imager + geometry + sequence; see the module docstring.

    Parameters
    ----------
    lights : LightController
        The LED controller (simulated, serial or simavr-backed).
    imager : Imager
        Camera or scanner.
    geometry : LightModel
        The light model that goes into every stack (one light per channel).
    sequence : SequenceConfig
        The capture sequence.
    name : str
        Rig / profile name, recorded in ``stack.meta["rig"]``.
    pixel_size_mm : float, optional
        Pixel size on the part; default the geometry's (near-field models).
    meta : dict, optional
        Extra entries for every stack's ``meta``.
    """

    def __init__(self, lights: LightController, imager: Imager, geometry: LightModel, sequence: SequenceConfig,
                 *, name: str = "rig", pixel_size_mm: float | None = None, meta: dict | None = None):
        if geometry.k != sequence.k:
            raise ValueError(f"geometry has {geometry.k} lights, the sequence {sequence.k} channels")
        self.lights = lights
        self.imager = imager
        self.geometry = geometry
        self.sequence = sequence
        self.name = name
        ps = pixel_size_mm if pixel_size_mm is not None else getattr(geometry, "pixel_size_mm", None)
        self.pixel_size_mm = None if ps is None else float(ps)
        self.meta = dict(meta or {})
        self._lock = threading.RLock()
        self._state: RigState = "idle"
        self._opened = False
        self._errors: dict[str, str | None] = {"lights": None, "imager": None}

    # -- lifecycle --------------------------------------------------------------
    @property
    def state(self) -> RigState:
        """``"idle"``, ``"capturing"`` or ``"fault"`` (the last capture failed)."""
        return self._state

    def open(self) -> None:
        """Open both devices and switch the lights off; raise :class:`CaptureError` (step ``open ...``)."""
        with self._lock:
            for kind, dev in (("lights", self.lights), ("imager", self.imager)):
                try:
                    dev.open()
                except Exception as exc:
                    self._errors[kind] = str(exc)
                    self._state = "fault"
                    # the controller is open when the imager fails: make sure (and say) the lights are off
                    off = kind == "imager" and self._lights_off()
                    self._close_quietly()
                    raise CaptureError(f"open {kind}", cause=exc, kind=kind, lights_off=off) from exc
            self._errors = {"lights": None, "imager": None}
            self._opened = True
            off = self._lights_off()
            self._state = "idle" if off else "fault"
            if not off:
                raise CaptureError("open lights: all off", kind="lights", lights_off=False,
                                   message=self._errors["lights"])

    def close(self) -> None:
        """Lights off (best effort), close both devices; idempotent."""
        with self._lock:
            if self._opened:
                self._lights_off()
            self._close_quietly()

    def _close_quietly(self) -> None:
        for dev in (self.imager, self.lights):
            try:
                dev.close()
            except Exception:  # closing a broken device must not mask the original failure
                pass
        self._opened = False

    def __enter__(self) -> "Rig":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _lights_off(self) -> bool:
        try:
            self.lights.all_off()
            return True
        except Exception as exc:
            self._errors["lights"] = f"all off failed: {exc}"
            return False

    # -- status -----------------------------------------------------------------
    def devices(self) -> list[DeviceStatus]:
        """The light controller and the imager: identity, health, last error."""
        with self._lock:
            out = []
            try:
                ident = self.lights.identify() if self._opened else None
                ident = dict(ident) if isinstance(ident, Mapping) else (
                    asdict(ident) if hasattr(ident, "__dataclass_fields__") else {"id": str(ident)} if ident else {})
                err = self._errors["lights"] or (None if self._opened else "not open")
            except Exception as exc:
                ident, err = {}, str(exc)
                self._errors["lights"] = err
            out.append(DeviceStatus("lights", type(self.lights).__name__, ident, err is None, err))
            try:
                info = self.imager.info()
                name, ident = info.name, dict(info.identity, kind=info.kind, bits=info.bits)
                err = self._errors["imager"] or (None if self._opened else "not open")
            except Exception as exc:
                name, ident, err = type(self.imager).__name__, {}, str(exc)
            out.append(DeviceStatus("imager", name, ident, err is None, err))
            return out

    def light_test(self, channel: int | None = None, level: int = 255, duration_s: float = 1.0, *,
                   light: int | None = None) -> dict:
        """Light one LED at ``level`` (0..255) for ``duration_s`` s, then all off.

        Give exactly one of ``light`` (index in capture order, ``0..k-1``:
        what an operator calls "light 3 of 4"; mapped through
        ``sequence.channels``) or ``channel`` (a controller channel, 0..23 ring,
        24..27 strips, checked by the controller).

        Returns
        -------
        dict
            ``light`` (capture index, or None for a channel no light uses),
            ``channel``, ``level``, ``duration_s``.

        Raises
        ------
        ValueError
            Neither or both of ``light`` / ``channel``; light index out of
            range; channel refused by the controller; level outside 0..255 or
            duration outside (0, 30] s.
        CaptureError
            The controller failed (step ``light test``); lights switched off.
        """
        channels = self.sequence.channels
        if (light is None) == (channel is None):
            raise ValueError("give exactly one of light (index in capture order) or channel (controller channel)")
        if light is not None:
            if not 0 <= int(light) < len(channels):
                raise ValueError(f"light must be 0..{len(channels) - 1} (this rig has {len(channels)} lights), "
                                 f"got {light}")
            light, channel = int(light), channels[int(light)]
        else:
            channel = int(channel)
            light = channels.index(channel) if channel in channels else None
        if not 0 <= int(level) <= 255:
            raise ValueError(f"level must be in 0..255, got {level}")
        if not 0 < float(duration_s) <= 30:
            raise ValueError(f"duration_s must be in (0, 30] s, got {duration_s}")
        with self._lock:
            self._ensure_open()
            try:
                self.lights.set_exclusive(channel, int(level) / 255.0)
                time.sleep(float(duration_s))
            except ValueError:
                self._lights_off()
                raise
            except Exception as exc:
                self._errors["lights"] = str(exc)
                raise CaptureError(f"light test (channel {channel})", cause=exc, kind="lights",
                                   lights_off=self._lights_off()) from exc
            finally:
                off = self._lights_off()
            if not off:
                raise CaptureError(f"light test (channel {channel}): all off", kind="lights", lights_off=False,
                                   message=self._errors["lights"])
            return {"light": light, "channel": channel, "level": int(level), "duration_s": float(duration_s)}

    def _ensure_open(self) -> None:
        """Open (or, after a fault, reopen) the devices."""
        if self._opened and self._state != "fault":
            return
        self._close_quietly()
        self.open()

    # -- capture ----------------------------------------------------------------
    def _steps(self) -> list[_Step]:
        seq = self.sequence
        steps = []
        if seq.dark_frame:
            steps.append(_Step("dark", "dark", "dark", seq.exposure_ms[0]))
        if seq.ambient_frame:
            steps.append(_Step("ambient", "ambient", "ambient", seq.exposure_ms[0] / seq.k))
        for i, ch in enumerate(seq.channels):
            steps.append(_Step(f"light {i} (channel {ch})", i, "light", seq.exposure_ms[i], i))
        return steps

    def _set_lights(self, step: _Step) -> None:
        seq = self.sequence
        if step.kind == "dark":
            self.lights.all_off()
        elif step.kind == "ambient":
            for ch in seq.channels:
                self.lights.set_level(ch, seq.level / 255.0)
        else:
            self.lights.set_exclusive(seq.channels[step.index], seq.level / 255.0)

    def _run_step(self, step: _Step, deadline: float, cancel: threading.Event | None) -> Frame:
        seq = self.sequence
        attempts = seq.retries + 1
        for phase, kind in (("set lights", "lights"), ("grab", "imager")):
            for attempt in range(attempts):
                if cancel is not None and cancel.is_set():
                    raise CaptureCancelled(step.label, light_index=step.index, kind="rig", message="cancelled")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CaptureError(f"{step.label}: {phase}", light_index=step.index, kind="rig",
                                       cause=DeviceTimeout(f"sequence exceeded timeout_s = {seq.timeout_s:g} s"))
                failed, what = kind, phase
                try:
                    if phase == "set lights":
                        self._set_lights(step)
                        failed, what = "imager", "configure imager"  # the camera's part of the step
                        self.imager.cue(step.shot)
                        self.imager.configure(exposure_ms=step.exposure_ms)
                        if seq.settle_ms > 0:
                            wait = min(seq.settle_ms / 1000.0, left)
                            if cancel is not None:
                                cancel.wait(wait)
                            else:
                                time.sleep(wait)
                        break
                    return self.imager.grab(min(seq.grab_timeout_s, left))
                except _TRANSIENT as exc:
                    if attempt + 1 < attempts:
                        continue
                    self._errors[failed] = str(exc)
                    raise CaptureError(f"{step.label}: {what}", light_index=step.index, cause=exc,
                                       kind=failed) from exc
                except Exception as exc:
                    self._errors[failed] = str(exc)
                    raise CaptureError(f"{step.label}: {what}", light_index=step.index, cause=exc,
                                       kind=failed) from exc
        raise AssertionError("unreachable: the grab phase returns or raises")

    def capture(self, *, cancel: threading.Event | None = None,
                progress: Callable[[int, int], None] | None = None, target: str | None = None,
                stack_buffer: Callable[[tuple[int, ...]], np.ndarray] | None = None,
                landed: Callable[[int], None] | None = None) -> ImageStack:
        """Run the sequence; return the stack (see the module docstring).

        Parameters
        ----------
        cancel : threading.Event, optional
            Set it to abort between steps (raises :class:`CaptureCancelled`).
        progress : callable, optional
            ``progress(done, total)`` after every step.
        target : str, optional
            A calibration target (``"chrome"``, ``"flat"``) for imagers that
            can show one (``show_target``, the simulated camera), for this
            capture only; the part is shown again afterwards. Real imagers
            see whatever the operator placed under them. Recorded in
            ``meta["target"]``. Without a target, an imager with
            ``next_part`` (a simulated line of parts) is shown its next part
            first, and that part's ground truth is ``meta["simulated_part"]``.
        stack_buffer : callable, optional
            ``stack_buffer((k, h, w))`` returns the C-contiguous float32 array the lit frames are
            written into as they arrive (and dark-corrected and exposure-scaled there, in place, as
            each arrives): the returned stack's ``frames`` is that array (e.g. a mapped file, so
            nothing is copied afterwards). Default: a new array.
        landed : callable, optional
            ``landed(n)`` on the capturing thread as soon as lit frames ``0 .. n - 1`` of the stack
            buffer are final (dark-corrected, scaled to the first lit frame's exposure: the values the
            returned stack will hold), ``n`` = 1 .. k in order; a consumer may read those slots from
            then on (the station's worker starts on them during the capture). A frame whose exposure
            reads 0 is not scaled.

        Raises
        ------
        CaptureError
            Any failure, naming the step; the lights are off afterwards.
        """
        show = getattr(self.imager, "show_target", None) if target is not None else None
        next_part = getattr(self.imager, "next_part", None) if target is None else None
        with self._lock:
            truth = next_part() if next_part is not None else None  # a simulated line: the next part
            if show is not None:
                show(target)
            try:
                stack = self._capture(cancel, progress, _Landing(self.sequence.k, stack_buffer, landed))
            finally:
                if show is not None:
                    show("part")
        if target is not None:
            stack.meta["target"] = target
        if truth is not None:
            stack.meta["simulated_part"] = truth
        return stack

    def _capture(self, cancel: threading.Event | None, progress: Callable[[int, int], None] | None,
                 landing: _Landing) -> ImageStack:
        with self._lock:
            self._ensure_open()
            self._state = "capturing"
            steps = self._steps()
            t_start = time.time()
            deadline = time.monotonic() + self.sequence.timeout_s
            frames: dict[str, Frame] = {}
            try:
                for n, step in enumerate(steps, 1):
                    f = self._run_step(step, deadline, cancel)
                    if step.kind == "light":
                        landing.add(f)
                    else:
                        frames[step.kind] = f
                        if step.kind == "dark":  # the first step: every lit frame is corrected as it lands
                            landing.dark = f.data.astype(np.float32)
                    if progress is not None:
                        progress(n, len(steps))
            except CaptureError as exc:
                exc.lights_off = self._lights_off()
                self._state = "fault" if not isinstance(exc, CaptureCancelled) else "idle"
                raise
            except BaseException:
                self._lights_off()
                self._state = "fault"
                raise
            if not self._lights_off():
                self._state = "fault"
                raise CaptureError("end: all off", kind="lights", lights_off=False, message=self._errors["lights"])
            self._state = "idle"
            self._errors = {"lights": None, "imager": None}
            return self._assemble(landing, frames, t_start)

    def _assemble(self, landing: _Landing, extra: dict[str, Frame], t_start: float) -> ImageStack:
        """The stack of a finished sequence: ``landing``'s frames (final already) with its meta data."""
        lit = landing.lit
        shapes = {f.data.shape for f in lit} | {f.data.shape for f in extra.values()}
        if len(shapes) != 1 or not landing.ok:
            raise CaptureError("assemble", kind="imager", message=f"frames of different sizes {sorted(shapes)}")
        exp = np.array([f.exposure_ms for f in lit], np.float64)
        ref = float(exp[0]) if exp[0] > 0 else 1.0
        frames, dark = landing.buf, landing.dark
        ambient = None
        if "ambient" in extra:
            ambient = extra["ambient"].data.astype(np.float32)
            if dark is not None:
                ambient = np.maximum(ambient - dark, 0)
        info = self.imager.info()
        meta = dict(self.meta)
        meta.update({
            "rig": self.name,
            "exposure_ms": exp.tolist(),
            "exposure_reference_ms": ref,
            "bits": int(lit[0].bits),
            "dark_subtracted": dark is not None,
            "capture_started": t_start,
            "capture_ended": time.time(),
            "frame_times": [f.timestamp for f in lit],
            "saturated_fraction": [round(f.saturated_fraction, 6) for f in lit],
            "channels": list(self.sequence.channels),
            "level": self.sequence.level,
            "imager": {"kind": info.kind, "name": info.name, **info.identity},
        })
        dropped = sum(int(f.meta.get("dropped", 0)) for f in lit)
        if dropped:
            meta["dropped_frames"] = dropped
        if self.pixel_size_mm is not None:
            meta["pixel_size_mm"] = self.pixel_size_mm
        return ImageStack(frames, self.geometry, None, dark, ambient, meta)
