"""Run the real LED-controller firmware image in simavr (``firmware/sim/relief_sim.c``).

:class:`FirmwareSim` builds the firmware and the harness (``make -C firmware``),
starts the harness with its UART on a pseudo-terminal behind a stable symlink
(``link``), and follows the LED state the harness decodes from the pins (JSON
lines on its stdout). The serial driver then talks to ``link`` exactly as to a
board on ``/dev/serial/by-id/...``. Used by the end-to-end tests, the lights
benchmark, and by hand::

    with FirmwareSim("/tmp/relief-leds") as sim:
        ...  # relief lights --port /tmp/relief-leds identify
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware"
ELF = FIRMWARE_DIR / "build" / "led_controller.elf"
HARNESS = FIRMWARE_DIR / "build" / "relief-ledsim"


def missing_tools() -> str | None:
    """Why the firmware cannot be built and simulated here, or None when it can."""
    for tool in ("make", "avr-gcc", "avr-objcopy", "gcc", "g++"):
        if shutil.which(tool) is None:
            return f"{tool} not installed (Debian: gcc-avr avr-libc g++ make)"
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        return "simavr headers not installed (Debian: simavr libsimavr-dev libsimavrparts1 libelf-dev)"
    return None


def build(target: str = "all") -> None:
    """``make -C firmware <target>``; raises RuntimeError with make's output on failure."""
    proc = subprocess.run(["make", "-C", str(FIRMWARE_DIR), target], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"make -C firmware {target} failed:\n{proc.stdout}\n{proc.stderr}")


class FirmwareSim:
    """One simavr harness process running the firmware.

    Parameters
    ----------
    link : str or Path
        Symlink to create for the pty (the "port" the driver opens).
    ready_timeout : float
        Seconds to wait for the harness to report its pty.
    """

    def __init__(self, link: str | Path, *, ready_timeout: float = 10.0):
        self.link = Path(link)
        self.ready_timeout = ready_timeout
        self.proc: subprocess.Popen | None = None
        self.pty: str | None = None
        self._state: dict | None = None
        self._cond = threading.Condition()
        self._stderr: list[str] = []

    def start(self) -> "FirmwareSim":
        """Build if needed, start the harness, wait until its pty exists."""
        build("firmware")
        build("sim")
        self._state = None
        self.proc = subprocess.Popen([str(HARNESS), str(ELF), "--link", str(self.link)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        ready = threading.Event()
        threading.Thread(target=self._read_stdout, args=(self.proc, ready), daemon=True).start()
        threading.Thread(target=self._read_stderr, args=(self.proc,), daemon=True).start()
        if not ready.wait(self.ready_timeout):
            self.kill()
            raise RuntimeError(f"simavr harness did not start: {''.join(self._stderr)}")
        return self

    def _read_stdout(self, proc: subprocess.Popen, ready: threading.Event) -> None:
        for line in proc.stdout:
            if not line.startswith("{"):
                continue  # simavr's own messages
            msg = json.loads(line)
            if msg.get("event") == "ready":
                self.pty = msg["pty"]
                ready.set()
            elif msg.get("event") == "state":
                with self._cond:
                    self._state = msg
                    self._cond.notify_all()
        proc.stdout.close()

    def _read_stderr(self, proc: subprocess.Popen) -> None:
        for line in proc.stderr:
            self._stderr.append(line)
        proc.stderr.close()

    @property
    def state(self) -> dict | None:
        """The last decoded state (``ring`` [[g, r, b]] x24, ``strips`` [4], ``trigger_*``, ``bad_*``)."""
        with self._cond:
            return self._state

    @staticmethod
    def levels(state: dict) -> list[int]:
        """28 channel levels from a state: ring LEDs must be white (G = R = B), else -1."""
        ring = [g if g == r == b else -1 for g, r, b in state["ring"]]
        return ring + list(state["strips"])

    def wait_for(self, predicate, timeout: float = 5.0) -> dict:
        """Block until ``predicate(state)`` holds; return that state.

        Raises
        ------
        TimeoutError
            With the last state seen.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._state is None or not predicate(self._state):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"LED state did not reach the expected value; last: {self._state}")
                self._cond.wait(remaining)
            return self._state

    def kill(self) -> None:
        """SIGKILL the harness (a board losing power / cable pulled)."""
        self._end(signal.SIGKILL)

    def stop(self) -> None:
        """Terminate the harness cleanly (removes the link)."""
        self._end(signal.SIGTERM)

    def _end(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=10)
        self.proc = None
        if sig == signal.SIGKILL and self.link.is_symlink():
            os.unlink(self.link)

    def __enter__(self) -> "FirmwareSim":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
