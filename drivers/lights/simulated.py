"""In-process simulated LED controller with fault injection.

The simulated controller is the real driver (:class:`SerialLightController`)
running over an in-process port, :class:`_SimPort`, behind which
:class:`SimulatedFirmware` answers exactly like ``firmware/led_controller/
protocol.c`` (same bytes, same error codes, same retry memory, same watchdog).
The shared contract tests (``tests/drivers/lights/test_contract.py``) run the
same assertions against this and against the real firmware in simavr.

Faults (:class:`FaultPlan`) act on whole lines between driver and firmware:
delay every reply, drop or garble lines at random (seeded) or by a one-shot
script, and unplug the device after a number of host lines. :meth:`SimulatedDevice.unplug`
/ :meth:`SimulatedDevice.replug` do it by hand; replugging power-cycles the
firmware (all off, like an Arduino re-enumerating on USB).

Default: no faults, instant replies.
"""

from __future__ import annotations

import collections
import random
import threading
import time
from dataclasses import dataclass, field

import serial

from drivers.errors import DeviceBusy, DeviceNotFound
from drivers.lights.protocol import LINE_MAX, crc8, frame
from drivers.lights.serial import SerialLightController

_VERSION = "1.0.0"
_RING = 24
_SCRIPT_FAULTS = frozenset({"drop_command", "drop_reply", "garble_command", "garble_reply", "pass"})


class SimulatedFirmware:
    """Python model of the firmware's protocol core (``protocol.c``), line in, reply out.

    Parameters
    ----------
    channels : int
        1..48; the first ``min(channels, 24)`` are ring LEDs, the rest strips.
    serial : str
        Serial number reported by ``ID``.
    clock : callable
        Seconds, monotonic (tests may pass a fake clock).
    """

    def __init__(self, channels: int = 28, serial: str = "SIM-0001", clock=time.monotonic):
        if isinstance(channels, bool) or not isinstance(channels, int) or not 1 <= channels <= 48:
            raise ValueError(f"channels must be an int in 1..48, got {channels!r}")
        self.channels = channels
        self.serial = serial[:16]
        self._clock = clock
        self._lock = threading.Lock()
        self.power_on()

    def _ms(self) -> int:
        return int(self._clock() * 1000)

    def power_on(self) -> None:
        """Reset as at power-on: all off, watchdog 2000 ms, counters and retry memory cleared."""
        self.levels = [0] * self.channels
        self.watchdog_ms = 2000
        self.counters = dict.fromkeys(("exec", "dup", "err", "crc", "wdt", "trig"), 0)
        self.trigger_pulses: list[int] = []
        self._boot = self._ms()
        self._last_host = self._boot
        self._trigger_until = self._boot - 1  # no pulse in progress at power-on (firmware: trigger_active = 0)
        self._last: tuple[int, int] | None = None
        self._cache = b""

    def tick(self) -> None:
        """Apply the watchdog for the time elapsed so far."""
        now = self._ms()
        if self.watchdog_ms and now - self._last_host >= self.watchdog_ms and any(self.levels):
            self.levels = [0] * self.channels
            self.counters["wdt"] += 1
            self._last = None

    def applied(self) -> list[int]:
        """The levels (0..255) the outputs show now — ground truth for the simulated camera."""
        with self._lock:
            self.tick()
            return list(self.levels)

    def handle(self, line: bytes) -> bytes | None:
        """One received line (with or without ``\\n``) -> reply line, or None (empty line)."""
        with self._lock:
            self.tick()
            return self._handle(line.rstrip(b"\n").replace(b"\r", b""))

    def _frame_error(self, code: str, reason: str) -> bytes:
        self.counters["err"] += 1
        return frame(f"- ERR {code} {reason}")

    def _handle(self, line: bytes) -> bytes | None:
        if len(line) > LINE_MAX:
            return self._frame_error("E_LONG", f"line longer than {LINE_MAX} bytes")
        if not line:
            return None
        if any(b < 0x20 or b > 0x7E for b in line):
            return self._frame_error("E_FRAME", "non-printable byte")
        star = line.rfind(b"*")
        if star < 0 or len(line) - star != 3:
            return self._frame_error("E_FRAME", "line must end with *HH (CRC-8)")
        try:
            given = int(line[star + 1:], 16)
        except ValueError:
            given = -1
        if given < 0 or not all(chr(c) in "0123456789abcdefABCDEF" for c in line[star + 1:]):
            return self._frame_error("E_FRAME", "CRC must be two hex digits")
        text = line[:star].decode("ascii")
        crc = crc8(line[:star])
        if crc != given:
            self.counters["crc"] += 1
            return self._frame_error("E_CRC", f"checksum mismatch, expected {crc:02X}")
        now = self._ms()
        self._last_host = now
        digits = len(text) - len(text.lstrip("0123456789"))
        if not 1 <= digits <= 3 or int(text[:digits]) > 255 or text[digits:digits + 1] != " ":
            return self._frame_error("E_FRAME", "sequence number must be 0..255 followed by a space")
        seq = int(text[:digits])
        if self._last == (seq, crc):
            self.counters["dup"] += 1
            return self._cache
        tokens = text[digits:].split()
        body = self._execute(tokens, now)
        self._cache = frame(f"{seq} {body}")
        self._last = (seq, crc)
        return self._cache

    def _error(self, code: str, reason: str) -> str:
        self.counters["err"] += 1
        return f"ERR {code} {reason}"

    @staticmethod
    def _number(token: str) -> int | None:
        return int(token) if token.isascii() and token.isdigit() and len(token) <= 5 and int(token) <= 65535 else None

    def _execute(self, tokens: list[str], now: int) -> str:
        if not tokens:
            return self._error("E_CMD", "empty command")
        if len(tokens) > 4:
            return self._error("E_ARG", "too many arguments")
        cmd, args = tokens[0].upper(), tokens[1:]
        if cmd in ("ID", "OFF", "STATE", "STAT", "PING"):
            if args:
                return self._error("E_ARG", "takes no arguments")
        elif cmd in ("ONLY", "SET"):
            if len(args) != 2:
                return self._error("E_ARG", "needs CHANNEL LEVEL")
            ch, lvl = (self._number(a) for a in args)
            if ch is None or lvl is None:
                return self._error("E_ARG", "CHANNEL and LEVEL must be decimal numbers")
            if ch >= self.channels:
                return self._error("E_RANGE", f"channel must be 0..{self.channels - 1}")
            if lvl > 255:
                return self._error("E_RANGE", "level must be 0..255")
        elif cmd in ("TRIG", "WDOG"):
            if len(args) != 1:
                return self._error("E_ARG", "needs MILLISECONDS")
            ms = self._number(args[0])
            if ms is None:
                return self._error("E_ARG", "MILLISECONDS must be a decimal number")
            if cmd == "TRIG" and not 1 <= ms <= 1000:
                return self._error("E_RANGE", "pulse must be 1..1000 ms")
            if cmd == "TRIG" and now <= self._trigger_until:
                return self._error("E_BUSY", "trigger pulse in progress")
            if cmd == "WDOG" and ms != 0 and not 50 <= ms <= 60000:
                return self._error("E_RANGE", "watchdog must be 0 (off) or 50..60000 ms")
        else:
            return self._error("E_CMD", "unknown command")

        self.counters["exec"] += 1
        if cmd == "ID":
            ring = min(self.channels, _RING)
            return (f"OK ID relief-led {_VERSION} proto=1 ch={self.channels} ring={ring} "
                    f"strips={self.channels - ring} wdog={self.watchdog_ms} "
                    f"caps=ring,strips,trigger,watchdog serial={self.serial}")
        if cmd == "OFF":
            self.levels = [0] * self.channels
            return "OK OFF"
        if cmd == "STATE":
            return "OK STATE " + bytes(self.levels).hex().upper()
        if cmd == "STAT":
            c = self.counters
            return (f"OK STAT exec={c['exec']} dup={c['dup']} err={c['err']} crc={c['crc']} "
                    f"wdt={c['wdt']} trig={c['trig']} up={now - self._boot}")
        if cmd == "PING":
            return "OK PING"
        if cmd in ("ONLY", "SET"):
            if cmd == "ONLY":
                self.levels = [0] * self.channels
            self.levels[ch] = lvl
            return f"OK {cmd} {ch} {lvl}"
        if cmd == "TRIG":
            self._trigger_until = now + ms
            self.counters["trig"] += 1
            self.trigger_pulses.append(ms)
            return f"OK TRIG {ms}"
        self.watchdog_ms = ms
        return f"OK WDOG {ms}"


@dataclass
class FaultPlan:
    """Faults injected between the driver and the simulated firmware.

    Attributes
    ----------
    delay_s : float
        Added before every reply arrives (seconds).
    drop : float
        Probability that a line (command or reply) is lost.
    garble : float
        Probability that one byte of a line (command or reply) has a bit flipped.
    seed : int
        Seed of the random faults.
    script : list of str
        One-shot faults, consumed in order, one per command line: ``"drop_command"``,
        ``"garble_command"``, ``"drop_reply"``, ``"garble_reply"`` or ``"pass"``.
    unplug_after : int, optional
        Unplug the device after this many host lines (a mid-sequence disconnect).
    """

    delay_s: float = 0.0
    drop: float = 0.0
    garble: float = 0.0
    seed: int = 0
    script: list[str] = field(default_factory=list)
    unplug_after: int | None = None

    def __post_init__(self):
        if self.delay_s < 0 or not 0 <= self.drop <= 1 or not 0 <= self.garble <= 1:
            raise ValueError("delay_s must be >= 0 and drop, garble in [0, 1]")
        unknown = set(self.script) - _SCRIPT_FAULTS
        if unknown:
            raise ValueError(f"unknown scripted faults {sorted(unknown)}; known: {sorted(_SCRIPT_FAULTS)}")


class SimulatedDevice:
    """The simulated board on its "USB cable": firmware, faults, plugged state, lock."""

    def __init__(self, channels: int = 28, serial: str = "SIM-0001", faults: FaultPlan | None = None):
        self.firmware = SimulatedFirmware(channels, serial)
        self.faults = faults or FaultPlan()
        self.plugged = True
        self.in_use = False
        self.generation = 0  # bumped by replug(): ports opened before are dead
        self.lines_seen = 0
        self._rng = random.Random(self.faults.seed)
        self._script = collections.deque(self.faults.script)

    def inject(self, *faults: str) -> None:
        """Queue one-shot faults (``FaultPlan.script`` words) for the next host lines."""
        unknown = set(faults) - _SCRIPT_FAULTS
        if unknown:
            raise ValueError(f"unknown scripted faults {sorted(unknown)}; known: {sorted(_SCRIPT_FAULTS)}")
        self._script.extend(faults)

    def unplug(self) -> None:
        """Pull the cable: open ports fail with an I/O error, new opens with DeviceNotFound."""
        self.plugged = False
        self.in_use = False

    def replug(self) -> None:
        """Plug it back: the board powers up again (all lights off)."""
        self.firmware.power_on()
        self.generation += 1
        self.plugged = True

    def _garble(self, line: bytes) -> bytes:
        i = self._rng.randrange(max(len(line) - 1, 1))
        return line[:i] + bytes([line[i] ^ 0x01]) + line[i + 1:]

    def transfer(self, line: bytes) -> bytes | None:
        """A host line through the faulty link to the firmware; the reply that makes it back."""
        self.lines_seen += 1
        fault = self._script.popleft() if self._script else "pass"
        if fault == "drop_command" or self._rng.random() < self.faults.drop:
            reply = None
        else:
            if fault == "garble_command" or self._rng.random() < self.faults.garble:
                line = self._garble(line)
            reply = self.firmware.handle(line)
        if self.faults.unplug_after is not None and self.lines_seen >= self.faults.unplug_after:
            self.faults.unplug_after = None
            self.unplug()
            return None
        if reply is None or fault == "drop_reply" or self._rng.random() < self.faults.drop:
            return None
        if fault == "garble_reply" or self._rng.random() < self.faults.garble:
            reply = self._garble(reply)
        return reply


class _SimPort:
    """The subset of a pyserial port the driver uses, wired to a :class:`SimulatedDevice`."""

    def __init__(self, device: SimulatedDevice, timeout: float):
        self._dev = device
        self.timeout = timeout
        self.write_timeout = timeout
        self._rx: collections.deque[tuple[float, bytes]] = collections.deque()
        self._pending = b""
        self._generation = device.generation
        self.is_open = True

    def _check(self) -> None:
        if not self.is_open:
            raise serial.SerialException("port not open")
        if not self._dev.plugged or self._dev.generation != self._generation:
            raise serial.SerialException(5, "simulated device unplugged (EIO)")

    def write(self, data: bytes) -> int:
        self._check()
        self._pending += data
        while b"\n" in self._pending:
            line, self._pending = self._pending.split(b"\n", 1)
            reply = self._dev.transfer(line + b"\n")
            if reply is not None:
                self._rx.append((time.monotonic() + self._dev.faults.delay_s, reply))
        return len(data)

    def flush(self) -> None:
        self._check()

    def reset_input_buffer(self) -> None:
        now = time.monotonic()
        while self._rx and self._rx[0][0] <= now:
            self._rx.popleft()

    def readline(self) -> bytes:
        self._check()
        deadline = time.monotonic() + (self.timeout or 0.0)
        if self._rx and self._rx[0][0] <= deadline:
            time.sleep(max(0.0, self._rx[0][0] - time.monotonic()))
            self._check()
            return self._rx.popleft()[1]
        time.sleep(max(0.0, deadline - time.monotonic()))
        self._check()
        return b""

    def close(self) -> None:
        if self.is_open and self._dev.generation == self._generation:
            self._dev.in_use = False
        self.is_open = False


class SimulatedLightController(SerialLightController):
    """The serial driver talking to an in-process simulated controller.

    Parameters
    ----------
    channels : int
        Channel count of the simulated board (28 like the station's).
    faults : FaultPlan, optional
        Faults on the link; none by default.
    serial : str
        Serial number the board reports.
    sim : SimulatedDevice, optional
        Share one simulated board between controllers (e.g. to test the port lock).
    timeout : float
        Per-command acknowledgement timeout (seconds); only matters with faults.
    **kwargs
        Passed to :class:`SerialLightController` (``retries``, ``keepalive``, ``watchdog_ms``).
    """

    def __init__(self, channels: int = 28, *, faults: FaultPlan | None = None, serial: str = "SIM-0001",
                 sim: SimulatedDevice | None = None, timeout: float = 0.05, **kwargs):
        self.sim = sim or SimulatedDevice(channels, serial, faults)
        kwargs.setdefault("boot_timeout", 0.0)
        super().__init__(f"sim://{self.sim.firmware.serial}", timeout=timeout, **kwargs)

    def _open_transport(self) -> _SimPort:
        if not self.sim.plugged:
            raise DeviceNotFound("simulated controller is unplugged", device=self.device)
        if self.sim.in_use:
            raise DeviceBusy("simulated controller is already open", device=self.device)
        self.sim.in_use = True
        return _SimPort(self.sim, self.timeout)
