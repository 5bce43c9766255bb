"""Light controllers: the :class:`LightController` interface, the serial driver
for the Relief LED-controller firmware, and an in-process simulated twin.

``open_controller(port)`` picks the implementation from the port string:
``"sim"`` / ``"sim://SERIAL"`` is the simulated controller, anything else a
serial device path or pyserial URL.
"""

from drivers.lights.base import RING_CHANNELS, STRIP_CHANNELS, ControllerInfo, LightController
from drivers.lights.serial import SerialLightController, find_port
from drivers.lights.simulated import FaultPlan, SimulatedDevice, SimulatedFirmware, SimulatedLightController


def open_controller(port: str, **kwargs) -> SerialLightController:
    """A light controller for ``port`` (not yet opened); ``"sim"`` gives the simulated one."""
    if port == "sim" or port.startswith("sim://"):
        serial = port[len("sim://"):] if port.startswith("sim://") else ""
        return SimulatedLightController(serial=serial or "SIM-0001", **kwargs)
    return SerialLightController(port, **kwargs)


__all__ = [
    "RING_CHANNELS",
    "STRIP_CHANNELS",
    "ControllerInfo",
    "FaultPlan",
    "LightController",
    "SerialLightController",
    "SimulatedDevice",
    "SimulatedFirmware",
    "SimulatedLightController",
    "find_port",
    "open_controller",
]
