"""Light-controller round trips: "set channel + ack" over the simulated UART.

Backends: the real firmware image in simavr behind its pseudo-terminal at
115200 baud (``drivers.lights.simavr``), and the in-process simulated
controller. Each row gives the median / 95th-percentile time of one command
and its acknowledgement, the bytes on the wire, the pure UART time of those
bytes at the firmware's 117647 baud (10 bits per byte), and what 24 such
round trips (one per ring light of a capture) cost.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from drivers.lights import SerialLightController, SimulatedLightController, simavr
from drivers.lights.protocol import encode, frame

BAUD = 16_000_000 / (8 * (16 + 1))  # U2X, UBRR 16


def _wire_bytes(command: str, reply: str) -> int:
    return len(encode(200, command)) + len(frame(f"200 OK {reply}"))


def _time(fn, n: int) -> list[float]:
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def _rows(backend: str, c, n: int) -> list[dict]:
    rows = []
    cases = [
        ("set_exclusive (ONLY)", lambda i: c.set_exclusive(i % 24, 1.0), "ONLY 23 255", "ONLY 23 255"),
        ("set_level (SET)", lambda i: c.set_level(24 + i % 4, 0.5), "SET 27 128", "SET 27 128"),
        ("state (STATE)", lambda i: c.state(), "STATE", "STATE " + "00" * 28),
    ]
    for name, fn, cmd, reply in cases:
        ts = sorted(_time(fn, n))
        wire = _wire_bytes(cmd, reply)
        med = statistics.median(ts)
        rows.append({
            "backend": backend, "command": name, "n": n,
            "median_ms": med * 1e3, "p95_ms": ts[int(0.95 * (n - 1))] * 1e3,
            "wire_bytes": wire, "uart_ms": wire * 10 / BAUD * 1e3,
            "x24_ms": 24 * med * 1e3,
        })
    return rows


def run(quick: bool) -> list[dict]:
    n = 30 if quick else 300
    rows = []
    if simavr.missing_tools() is None:
        with tempfile.TemporaryDirectory() as tmp:
            with simavr.FirmwareSim(Path(tmp) / "leds"):
                with SerialLightController(str(Path(tmp) / "leds"), timeout=1.0) as c:
                    rows += _rows("simavr 115200", c, n)
    with SimulatedLightController() as c:
        rows += _rows("in-process sim", c, n)
    return rows
