"""Serial driver for the Relief LED controller (``firmware/PROTOCOL.md``).

:class:`SerialLightController` opens the port with pyserial's
``serial_for_url`` (so ``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, ``spy://``
and ``loop://`` URLs all work), locks it exclusively, identifies the
controller, and then sends one command at a time:

- every command waits for its acknowledgement for ``timeout`` seconds;
- a timeout, a garbled reply or a ``- ERR E_CRC/E_FRAME/E_LONG`` answer is
  retried up to ``retries`` times **with the same sequence number**, which the
  firmware answers from its retry memory without executing the command twice;
- if the port goes away the command fails with :class:`DeviceDisconnected`;
  the next command (or the keep-alive thread) reopens it by path, or by USB
  serial number when ``serial_number`` was given;
- a keep-alive ``PING`` is sent after a quarter of the firmware's watchdog
  period of silence, so lights stay on while the host is alive and go off by
  themselves when it dies;
- :meth:`close` switches everything off before releasing the port.
"""

from __future__ import annotations

import dataclasses
import errno as _errno
import random
import threading
import time

import serial
import serial.tools.list_ports

try:
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, serial.SerialException, termios.error)
except ImportError:  # not POSIX
    _PORT_ERRORS = (OSError, serial.SerialException)

from drivers.errors import (
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DeviceTimeout,
    DriverError,
    NotSupported,
    ProtocolError,
)
from drivers.lights.base import ControllerInfo
from drivers.lights.protocol import (
    FrameError,
    Reply,
    decode,
    encode,
    level_to_wire,
    parse_fields,
    parse_state,
    wire_to_level,
)


def find_port(serial_number: str) -> str:
    """Device path of the USB-serial port whose USB serial number is ``serial_number``.

    Raises
    ------
    DeviceNotFound
        No such port is attached.
    """
    for info in serial.tools.list_ports.comports():
        if info.serial_number == serial_number:
            return info.device
    raise DeviceNotFound(f"no serial port with USB serial number {serial_number!r}")


class SerialLightController:
    """LED controller on a serial port.

    Parameters
    ----------
    port : str, optional
        Device path or pyserial URL. Required unless ``serial_number`` is given.
    serial_number : str, optional
        USB serial number of the USB-serial bridge; the port is looked up on
        every (re)connect, so it survives re-enumeration under another name.
    baudrate : int
        115200 for the Relief firmware.
    timeout : float
        Seconds to wait for each acknowledgement.
    retries : int
        Extra attempts (same sequence number) after a timeout or garbled line.
    boot_timeout : float
        Seconds :meth:`open` keeps asking ``ID`` while the board boots (an
        Arduino resets when the port opens).
    keepalive : bool
        Send ``PING`` when idle for a quarter of the watchdog period.
    watchdog_ms : int, optional
        Watchdog period to set on connect (0 = off); None keeps the firmware's.
    """

    def __init__(
        self,
        port: str | None = None,
        *,
        serial_number: str | None = None,
        baudrate: int = 115200,
        timeout: float = 0.5,
        retries: int = 3,
        boot_timeout: float = 3.0,
        keepalive: bool = True,
        watchdog_ms: int | None = None,
    ):
        if port is None and serial_number is None:
            raise ValueError("give a port path/URL or a USB serial number")
        if timeout <= 0 or retries < 0 or boot_timeout < 0:
            raise ValueError("timeout must be > 0, retries and boot_timeout >= 0")
        self.port = port
        self.serial_number = serial_number
        self.baudrate = baudrate
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.boot_timeout = float(boot_timeout)
        self.keepalive = keepalive
        self.watchdog_ms = watchdog_ms
        self._ser = None
        self._lock = threading.RLock()
        self._seq = random.randrange(256)
        self._info: ControllerInfo | None = None
        self._wanted_open = False
        self._last_io = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---- transport ------------------------------------------------------

    @property
    def device(self) -> str:
        """Port path/URL used (or to be used) for the connection."""
        return self.port or f"usb-serial:{self.serial_number}"

    def _open_transport(self):
        """Open the port: exclusive lock, 8N1 at ``baudrate``. Returns the pyserial object."""
        path = find_port(self.serial_number) if self.serial_number else self.port
        ser = serial.serial_for_url(path, do_not_open=True)
        ser.baudrate = self.baudrate
        ser.timeout = self.timeout
        ser.write_timeout = self.timeout
        if hasattr(ser, "exclusive"):
            ser.exclusive = True
        try:
            ser.open()
        except serial.SerialException as exc:
            code = getattr(exc, "errno", None)
            text = str(exc)
            if code in (_errno.ENOENT, _errno.ENODEV, _errno.ENXIO) or "No such file" in text:
                raise DeviceNotFound(f"port does not exist ({text})", device=path, errno=code) from exc
            if code in (_errno.EBUSY, _errno.EAGAIN) or "exclusively lock" in text:
                raise DeviceBusy(f"port is in use by another program ({text})", device=path,
                                 errno=code) from exc
            raise DriverError(f"cannot open port ({text})", device=path, errno=code) from exc
        return ser

    def _drop_transport(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS:
                pass  # the port is already gone; nothing left to release

    # ---- lifecycle ------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    @property
    def channels(self) -> int:
        """Channel count reported by the controller (28 before the first ``ID``)."""
        return self._info.channels if self._info else 28

    @property
    def info(self) -> ControllerInfo | None:
        """The last :class:`ControllerInfo` read from the controller."""
        return self._info

    def open(self) -> None:
        """Open the port, identify the controller and start the keep-alive.

        Raises
        ------
        DeviceNotFound, DeviceBusy
            The port is absent or locked by someone else.
        DeviceTimeout
            The port opened but no controller answered ``ID`` within ``boot_timeout``.
        NotSupported
            The device answered but is not a Relief LED controller.
        """
        with self._lock:
            if self._ser is not None:
                return
            self._connect()
            self._wanted_open = True
        if self.keepalive and self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._keepalive_loop, name="lights-keepalive",
                                            daemon=True)
            self._thread.start()

    def _connect(self) -> None:
        self._ser = self._open_transport()
        self._seq = random.randrange(256)
        deadline = time.monotonic() + self.boot_timeout
        try:
            while True:
                try:
                    self._info = self._identify_locked()
                    break
                except DeviceTimeout:
                    if time.monotonic() >= deadline:
                        raise
            if self.watchdog_ms is not None:
                self._set_watchdog_locked(self.watchdog_ms)
        except DriverError:
            self._drop_transport()
            raise

    def close(self) -> None:
        """Switch all lights off (best effort), stop the keep-alive, release the port."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2 * self.timeout + 1)
        self._thread = None
        with self._lock:
            self._wanted_open = False
            if self._ser is not None:
                try:
                    self._command("OFF")
                except DriverError:
                    pass  # closing anyway; the firmware watchdog switches off a silent controller
            self._drop_transport()

    def __enter__(self) -> "SerialLightController":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _keepalive_loop(self) -> None:
        while not self._stop.is_set():
            info = self._info
            period = (info.watchdog_ms / 4000.0) if info and info.watchdog_ms else 0.5
            if self._stop.wait(min(max(period / 2, 0.01), 0.5)):
                return
            if not self._lock.acquire(timeout=0.01):
                continue  # a command is in flight: the link is alive
            try:
                if not self._wanted_open:
                    continue
                if self._ser is None:
                    try:
                        self._connect()  # came back: reconnect in the background
                    except DriverError:
                        pass  # still gone; try again next period
                elif info and info.watchdog_ms and time.monotonic() - self._last_io >= period:
                    self._command("PING")
            except DriverError:
                pass  # reported to the next caller, which sees the port closed
            finally:
                self._lock.release()

    # ---- one command ----------------------------------------------------

    def _command(self, text: str) -> Reply:
        """Send ``text`` with a fresh seq; retry with the same seq; return the OK reply."""
        with self._lock:
            if self._ser is None:
                if not self._wanted_open:
                    raise DriverError("controller is not open; call open() first", device=self.device)
                try:
                    self._connect()
                except DriverError as exc:
                    raise DeviceDisconnected(f"controller is disconnected and did not come back ({exc.reason})",
                                             device=self.device) from exc
            self._seq = (self._seq + 1) % 256
            seq = self._seq
            line = encode(seq, text)
            problem = "no reply"
            for _attempt in range(self.retries + 1):
                try:
                    reply = self._exchange(line, seq)
                except FrameError as exc:
                    problem = exc.reason
                    continue
                except _PORT_ERRORS as exc:
                    self._drop_transport()
                    raise DeviceDisconnected(f"port failed during {text!r}: {exc}", device=self.device,
                                             errno=getattr(exc, "errno", None)) from exc
                if reply is None:
                    problem = "no reply"
                    continue
                if reply.seq is None:  # the controller did not trust our line: resend it
                    problem = f"controller saw a damaged line ({reply.code} {reply.reason})"
                    continue
                if not reply.ok:
                    raise ProtocolError(f"{text!r} refused: {reply.code} {reply.reason}", code=reply.code,
                                        device=self.device)
                return reply
            raise DeviceTimeout(f"no valid reply to {text!r} after {self.retries + 1} attempts ({problem})",
                                device=self.device)

    def _exchange(self, line: bytes, seq: int) -> Reply | None:
        """Write ``line`` once; return the reply for ``seq``, a ``-`` reply, or None on timeout."""
        ser = self._ser
        ser.reset_input_buffer()
        ser.write(line)
        ser.flush()
        deadline = time.monotonic() + self.timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            ser.timeout = remaining
            raw = ser.readline()
            self._last_io = time.monotonic()
            if not raw.endswith(b"\n"):
                return None  # timed out (partial line discarded)
            reply = decode(raw)
            if reply.seq is None or reply.seq == seq:
                return reply
            # a late reply to an earlier command: skip it

    # ---- commands -------------------------------------------------------

    def _check_channel(self, channel: int) -> int:
        if isinstance(channel, bool) or not isinstance(channel, int):
            raise ValueError(f"channel must be an int, got {channel!r}")
        if not 0 <= channel < self.channels:
            raise ValueError(f"channel must be 0..{self.channels - 1}, got {channel}")
        return channel

    def _identify_locked(self) -> ControllerInfo:
        reply = self._command("ID")
        words = reply.words
        if len(words) < 3 or words[0] != "ID" or words[1] != "relief-led":
            raise NotSupported(f"not a Relief LED controller: {' '.join(words)!r}", device=self.device)
        f = parse_fields(words)
        try:
            return ControllerInfo(
                firmware=f"{words[1]} {words[2]}",
                channels=int(f["ch"]),
                capabilities=tuple(c for c in f.get("caps", "").split(",") if c),
                serial=f.get("serial", ""),
                protocol=int(f.get("proto", "1")),
                watchdog_ms=int(f.get("wdog", "0")),
            )
        except (KeyError, ValueError) as exc:
            raise ProtocolError(f"malformed ID reply {' '.join(words)!r}", device=self.device) from exc

    def identify(self) -> ControllerInfo:
        """Ask the controller for firmware, channels, capabilities and serial number."""
        with self._lock:
            self._info = self._identify_locked()
            return self._info

    def set_exclusive(self, channel: int, level: float = 1.0) -> None:
        """Light ``channel`` at ``level`` in [0, 1]; every other channel off."""
        self._command(f"ONLY {self._check_channel(channel)} {level_to_wire(level)}")

    def set_level(self, channel: int, level: float) -> None:
        """Set ``channel`` to ``level`` in [0, 1]; others unchanged."""
        self._command(f"SET {self._check_channel(channel)} {level_to_wire(level)}")

    def all_off(self) -> None:
        """Switch every channel off."""
        self._command("OFF")

    def trigger(self, pulse_ms: float) -> None:
        """Pulse the camera trigger for ``pulse_ms`` (rounded to whole ms, 1..1000)."""
        ms = int(round(pulse_ms)) if isinstance(pulse_ms, (int, float)) and not isinstance(pulse_ms, bool) else -1
        if not 1 <= ms <= 1000:
            raise ValueError(f"pulse_ms must be 1..1000, got {pulse_ms!r}")
        self._command(f"TRIG {ms}")

    def _set_watchdog_locked(self, ms: int) -> None:
        self._command(f"WDOG {ms}")
        if self._info is not None:
            self._info = dataclasses.replace(self._info, watchdog_ms=ms)

    def set_watchdog(self, ms: int) -> None:
        """Set the firmware watchdog: all lights off after ``ms`` of host silence (0 = off, 50..60000)."""
        if isinstance(ms, bool) or not isinstance(ms, int) or not (ms == 0 or 50 <= ms <= 60000):
            raise ValueError(f"watchdog must be 0 or 50..60000 ms, got {ms!r}")
        with self._lock:
            self._set_watchdog_locked(ms)

    def state(self) -> list[float]:
        """Levels the controller holds, per channel, in [0, 1] (1/255 steps)."""
        reply = self._command("STATE")
        if len(reply.words) != 2 or reply.words[0] != "STATE":
            raise ProtocolError(f"malformed STATE reply {' '.join(reply.words)!r}", device=self.device)
        return [wire_to_level(v) for v in parse_state(reply.words[1], self.channels)]

    def stats(self) -> dict[str, int]:
        """Firmware counters: exec, dup, err, crc, wdt, trig, up (ms)."""
        reply = self._command("STAT")
        try:
            return {k: int(v) for k, v in parse_fields(reply.words).items()}
        except ValueError as exc:
            raise ProtocolError(f"malformed STAT reply {' '.join(reply.words)!r}", device=self.device) from exc
