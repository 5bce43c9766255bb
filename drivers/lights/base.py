"""The light-controller interface every implementation (serial, simulated) provides.

Channel numbering (``firmware/PROTOCOL.md``): **0..23** the WS2812 ring LEDs in
ring order, **24..27** the four PWM strips. Levels are floats in [0, 1]; the
controller quantises them to 1/255 steps, and :meth:`LightController.state`
reports the quantised levels the controller actually holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

#: channels of the WS2812 ring
RING_CHANNELS = range(0, 24)
#: channels of the four PWM strips
STRIP_CHANNELS = range(24, 28)


@dataclass(frozen=True)
class ControllerInfo:
    """What a controller says about itself (``ID``).

    Attributes
    ----------
    firmware : str
        Firmware name and version, e.g. ``"relief-led 1.0.0"``.
    channels : int
        Number of channels (28 for the station controller).
    capabilities : tuple of str
        Feature words, e.g. ``("ring", "strips", "trigger", "watchdog")``.
    serial : str
        Controller serial number.
    protocol : int
        Protocol revision.
    watchdog_ms : int
        Current watchdog period in ms (0 = off).
    """

    firmware: str
    channels: int
    capabilities: tuple[str, ...]
    serial: str
    protocol: int = 1
    watchdog_ms: int = 0


@runtime_checkable
class LightController(Protocol):
    """A device that switches the station's lights (and pulses the camera trigger).

    Every method raises a :class:`drivers.errors.DriverError` subclass on device
    trouble and ``ValueError`` on a bad channel or level. Implementations are
    context managers: ``with controller:`` opens it and closes it (all off).
    """

    @property
    def channels(self) -> int:
        """Number of channels (valid channel numbers are ``0..channels-1``)."""

    @property
    def is_open(self) -> bool:
        """True between :meth:`open` and :meth:`close`."""

    def open(self) -> None:
        """Connect and identify the controller."""

    def close(self) -> None:
        """Switch all lights off (best effort) and release the device."""

    def identify(self) -> ControllerInfo:
        """Ask the controller who it is."""

    def set_exclusive(self, channel: int, level: float = 1.0) -> None:
        """Light ``channel`` at ``level`` and switch every other channel off."""

    def set_level(self, channel: int, level: float) -> None:
        """Set one channel's level, leaving the others as they are."""

    def all_off(self) -> None:
        """Switch every channel off."""

    def trigger(self, pulse_ms: float) -> None:
        """Pulse the camera-trigger output for ``pulse_ms`` milliseconds (1..1000)."""

    def state(self) -> list[float]:
        """Levels the controller holds now, one per channel, in [0, 1]."""

    def __enter__(self) -> "LightController": ...

    def __exit__(self, *exc: object) -> None: ...
