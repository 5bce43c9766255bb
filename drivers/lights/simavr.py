"""Test support: run the real LED-controller firmware image in simavr (``firmware/sim/relief_sim.c``).

:class:`FirmwareSim` builds the firmware and the harness (``make -C firmware``),
starts the harness with its UART on a pseudo-terminal behind a stable symlink
(``link``), and follows the LED state the harness decodes from the pins (JSON
lines on its stdout). The serial driver then talks to ``link`` exactly as to a
board on ``/dev/serial/by-id/...``. Used by the end-to-end tests, the lights
benchmark, and by hand::

    with FirmwareSim("/tmp/relief-leds") as sim:
        ...  # relief lights --port /tmp/relief-leds identify

The firmware sources are found by :func:`firmware_dir`: an explicit
``firmware_dir`` argument, else ``$RELIEF_FIRMWARE_DIR``, else the
``firmware/`` folder of the project root (the first folder, from the current
directory upwards, holding ``pyproject.toml`` and ``firmware/Makefile``), else
the checkout this module was imported from. An installed package without
the sources says so through :func:`missing_tools` (tests skip with that reason).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

__all__ = ["FirmwareSim", "FirmwareNotFound", "firmware_dir", "missing_tools", "build", "ENV"]

ENV = "RELIEF_FIRMWARE_DIR"


class FirmwareNotFound(FileNotFoundError):
    """No folder with the firmware sources (``Makefile``) was found; the message lists where it looked."""


def _is_firmware(folder: Path) -> bool:
    return (folder / "Makefile").is_file() and (folder / "led_controller").is_dir()


def firmware_dir(path: str | Path | None = None) -> Path:
    """The firmware source folder (``Makefile``, ``led_controller/``, ``sim/``).

    Parameters
    ----------
    path : str or Path, optional
        Use this folder (checked); default: ``$RELIEF_FIRMWARE_DIR``, the
        project root's ``firmware/`` (searched from the current directory
        upwards), then the checkout beside this module.

    Raises
    ------
    FirmwareNotFound
        The given folder is not a firmware folder, or none was found.
    """
    if path is None and os.environ.get(ENV):
        path, given = os.environ[ENV], f"${ENV}"
    else:
        given = "firmware_dir"
    if path is not None:
        folder = Path(path).expanduser().resolve()
        if not _is_firmware(folder):
            raise FirmwareNotFound(f"{given} = {folder} holds no firmware sources (Makefile, led_controller/)")
        return folder
    cwd = Path.cwd().resolve()
    candidates = [d / "firmware" for d in (cwd, *cwd.parents) if (d / "pyproject.toml").is_file()]
    candidates.append(Path(__file__).resolve().parents[2] / "firmware")
    for folder in candidates:
        if _is_firmware(folder):
            return folder
    raise FirmwareNotFound(f"no firmware sources found (looked in {', '.join(map(str, candidates))}); "
                           f"set ${ENV} to the project's firmware/ folder")


_firmware_dir = firmware_dir  # for FirmwareSim, whose argument has the same name


def __getattr__(name: str) -> Path:
    """``FIRMWARE_DIR``, ``ELF``, ``HARNESS``: paths under :func:`firmware_dir`, resolved when read."""
    if name == "FIRMWARE_DIR":
        return firmware_dir()
    if name == "ELF":
        return firmware_dir() / "build" / "led_controller.elf"
    if name == "HARNESS":
        return firmware_dir() / "build" / "relief-ledsim"
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def missing_tools(path: str | Path | None = None) -> str | None:
    """Why the firmware cannot be built and simulated here (tools, headers or sources), or None when it can."""
    for tool in ("make", "avr-gcc", "avr-objcopy", "gcc", "g++"):
        if shutil.which(tool) is None:
            return f"{tool} not installed (Debian: gcc-avr avr-libc g++ make)"
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        return "simavr headers not installed (Debian: simavr libsimavr-dev libsimavrparts1 libelf-dev)"
    try:
        firmware_dir(path)
    except FirmwareNotFound as exc:
        return str(exc)
    return None


def build(target: str = "all", path: str | Path | None = None) -> str:
    """``make -C <firmware> <target>``, one process at a time; returns make's standard output.

    Two processes building at once (two test workers, two harnesses started together) would write
    the same object files and could start a half-written harness, so the build holds an exclusive
    lock on ``<firmware>/build/.lock`` (``flock``; released when make ends, or by the kernel if the
    process dies). Raises RuntimeError with make's output on failure.
    """
    folder = firmware_dir(path)
    (folder / "build").mkdir(exist_ok=True)
    with open(folder / "build" / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        proc = subprocess.run(["make", "-C", str(folder), target], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"make -C {folder} {target} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc.stdout


class FirmwareSim:
    """One simavr harness process running the firmware.

    Parameters
    ----------
    link : str or Path
        Symlink to create for the pty (the "port" the driver opens).
    ready_timeout : float
        Seconds to wait for the harness to report its pty.
    firmware_dir : str or Path, optional
        The firmware sources (default: :func:`firmware_dir`).
    """

    def __init__(self, link: str | Path, *, ready_timeout: float = 10.0, firmware_dir: str | Path | None = None):
        self.link = Path(link)
        self.firmware = _firmware_dir(firmware_dir)
        self.ready_timeout = ready_timeout
        self.proc: subprocess.Popen | None = None
        self.pty: str | None = None
        self._state: dict | None = None
        self._cond = threading.Condition()
        self._stderr: list[str] = []

    def start(self) -> "FirmwareSim":
        """Build if needed, start the harness, wait until its pty exists."""
        build("firmware", self.firmware)
        build("sim", self.firmware)
        self._state = None
        harness, elf = self.firmware / "build" / "relief-ledsim", self.firmware / "build" / "led_controller.elf"
        self.proc = subprocess.Popen([str(harness), str(elf), "--link", str(self.link)],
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
