"""Fixtures for the light-controller tests.

``rig`` is parametrised over the two backends that must behave the same:

- ``simulated``: :class:`SimulatedLightController` in-process;
- ``simavr``: :class:`SerialLightController` over a pseudo-terminal to the
  real firmware image running in simavr, with the LED state decoded from the
  firmware's pins by the harness.

Faults on the serial link are injected by :class:`LineProxy`, a pty-to-pty
relay between the driver and the simulator that can garble or drop single
lines in either direction.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty

import pytest
import serial

from drivers.lights import FaultPlan, SerialLightController, SimulatedLightController
from drivers.lights import simavr
from tests.system import require_simavr

pytestmark = pytest.mark.timeout(120)



class LineProxy:
    """Relay between a new pty (the driver's port, ``self.link``) and ``target``.

    ``script`` holds one fault per host line, consumed in order:
    ``garble_command`` / ``drop_command`` act on the line going to the
    firmware, ``garble_reply`` / ``drop_reply`` on the firmware's next reply,
    ``pass`` on neither. A garble flips bit 0 of the line's fourth byte.
    """

    def __init__(self, target: str, link: str, script: list[str]):
        self.script = list(script)
        self.link = link
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self._slave_name = os.ttyname(slave)
        self._slave = slave  # held open so the master never sees a hang-up
        os.symlink(self._slave_name, link)
        self._dev = serial.Serial(target, 115200, timeout=0.05)
        self._reply_fault: list[str] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._host_to_dev, daemon=True),
                         threading.Thread(target=self._dev_to_host, daemon=True)]
        for t in self._threads:
            t.start()

    @staticmethod
    def _garble(line: bytes) -> bytes:
        return line[:3] + bytes([line[3] ^ 0x01]) + line[4:]

    def _host_to_dev(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self._master], [], [], 0.05)
                if not r:
                    continue
                buf += os.read(self._master, 1024)
            except OSError:
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                line += b"\n"
                fault = self.script.pop(0) if self.script else "pass"
                if fault in ("garble_reply", "drop_reply"):
                    self._reply_fault.append(fault)
                if fault == "drop_command":
                    continue
                self._dev.write(self._garble(line) if fault == "garble_command" else line)

    def _dev_to_host(self) -> None:
        while not self._stop.is_set():
            try:
                line = self._dev.readline()
            except (OSError, serial.SerialException):
                return
            if not line:
                continue
            fault = self._reply_fault.pop(0) if self._reply_fault else "pass"
            if fault == "drop_reply":
                continue
            os.write(self._master, self._garble(line) if fault == "garble_reply" else line)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        self._dev.close()
        os.close(self._master)
        os.close(self._slave)
        os.unlink(self.link)


class SimulatedRig:
    """The in-process backend."""

    name = "simulated"

    def __init__(self):
        self.controllers: list[SimulatedLightController] = []
        self._device = None

    def make(self, faults: list[str] | None = None, **kw) -> SimulatedLightController:
        kw.setdefault("timeout", 0.1)
        if self._device is None:
            c = SimulatedLightController(faults=FaultPlan(script=list(faults or [])), **kw)
            self._device = c.sim
        else:
            self._device.inject(*(faults or []))
            c = SimulatedLightController(sim=self._device, **kw)
        self.controllers.append(c)
        return c

    def observed(self) -> list[int]:
        return self._device.firmware.applied()

    def wait_observed(self, expected: list[int], timeout: float = 5.0) -> list[int]:
        deadline = time.monotonic() + timeout
        while self.observed() != expected:
            if time.monotonic() > deadline:
                raise AssertionError(f"outputs {self.observed()} != {expected}")
            time.sleep(0.01)
        return self.observed()

    def trigger_pulses(self, count: int = 0) -> list[float]:
        return [float(ms) for ms in self._device.firmware.trigger_pulses]

    def unplug(self) -> None:
        self._device.unplug()

    def replug(self) -> None:
        self._device.replug()

    def close(self) -> None:
        for c in self.controllers:
            c.close()


class SimavrRig:
    """The real firmware in simavr, through a pty (and a fault proxy when asked)."""

    name = "simavr"

    def __init__(self, tmp_path):
        self.tmp = tmp_path
        self.sim = simavr.FirmwareSim(tmp_path / "leds").start()
        self.controllers: list[SerialLightController] = []
        self.proxies: list[LineProxy] = []

    def make(self, faults: list[str] | None = None, **kw) -> SerialLightController:
        kw.setdefault("timeout", 0.5)
        port = str(self.sim.link)
        if faults is not None:
            proxy = LineProxy(port, str(self.tmp / f"proxy{len(self.proxies)}"), faults)
            self.proxies.append(proxy)
            port = proxy.link
        c = SerialLightController(port, **kw)
        self.controllers.append(c)
        return c

    def observed(self) -> list[int]:
        state = self.sim.state
        assert state["bad_bits"] == 0 and state["bad_frames"] == 0, state
        return self.sim.levels(state)

    def wait_observed(self, expected: list[int], timeout: float = 5.0) -> list[int]:
        state = self.sim.wait_for(lambda s: self.sim.levels(s) == expected, timeout)
        assert state["bad_bits"] == 0 and state["bad_frames"] == 0, state
        return self.sim.levels(state)

    def trigger_pulses(self, count: int = 0) -> list[float]:
        # the harness reports the count and the width of the last pulse; wait until
        # ``count`` pulses have been seen and the output is low again
        state = self.sim.wait_for(lambda s: s["trigger"] == 0 and s["trigger_pulses"] >= count, 5.0)
        return [state["trigger_last_ms"]] * state["trigger_pulses"]

    def unplug(self) -> None:
        self.sim.kill()

    def replug(self) -> None:
        self.sim.start()

    def close(self) -> None:
        for c in self.controllers:
            c.close()
        for p in self.proxies:
            p.close()
        self.sim.stop()




@pytest.fixture(params=["simulated", "simavr"])
def rig(request, tmp_path):
    if request.param == "simavr":
        require_simavr()
        r = SimavrRig(tmp_path)
    else:
        r = SimulatedRig()
    yield r
    r.close()


@pytest.fixture
def simavr_rig(tmp_path):
    require_simavr()
    r = SimavrRig(tmp_path)
    yield r
    r.close()
