"""A simulated station as a subprocess: profile variants and ``relief serve`` on a free port.

Used by ``bench/bench_station.py`` and by the daemon tests (crash test,
calibration, the in-process test server's profiles), so both drive exactly
the same station. Nothing here is product code: ``relief serve`` itself is.

The daemon gets its own session, so :func:`stop` can signal the whole
process group: the daemon and its spawned worker processes.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from server.profiles import profile_dir

__all__ = ["RELIEF", "small_profile", "free_port", "start", "stop", "wait_final"]

RELIEF = Path(sys.executable).with_name("relief")


def small_profile(folder: Path, name: str = "ring24-test", *, base: str = "ring24-simulated",
                  size: int | tuple[int, int] = 96,
                  queue_size: int = 16, workers: int = 1, lights_port: str | None = None, foil: bool = False,
                  scheduler: str | None = None, simulation: dict | None = None,
                  defects: dict | None = None) -> Path:
    """Write a variant of the shipped simulated profile ``base``; returns its path.

    Parameters
    ----------
    size : int or (width, height)
        Frames of ``size`` x ``size`` pixels, or ``width`` x ``height``.
    queue_size, workers : int
        ``[station]`` capacity.
    lights_port : str, optional
        Switch the lights to the real serial driver on that port (a missing
        port makes the rig fail to open: a faulted station).
    foil : bool
        ``processing.foil`` default (tests that need foil results ask per request).
    scheduler : str, optional
        ``station.scheduler``: a Dask scheduler address instead of the local pool.
    simulation : dict, optional
        Extra ``[simulation]`` keys (numbers or lists of numbers), e.g.
        ``{"light_gains": [...]}``.
    defects : dict, optional
        The ``[simulation.defects]`` table (a seeded bad-part mix, e.g.
        ``{"seed": 3, "foil_shift": 0.3}``); without it the base's mix is
        removed, so every part is the good one.
    """
    text = (Path(profile_dir()) / f"{base}.toml").read_text()
    text = re.sub(r"(?ms)^\[simulation\.defects\][^\n]*\n.*?(?=^\[|\Z)", "", text)
    text = text.replace(f'name = "{base}"', f'name = "{name}"')
    w, h = (size, size) if isinstance(size, int) else size
    text = re.sub(r"(?m)^size = \[\d+, \d+\]", f"size = [{w}, {h}]", text)
    text = re.sub(r"(?m)^queue_size = \d+", f"queue_size = {queue_size}", text)
    text = re.sub(r"(?m)^workers = \d+", f"workers = {workers}", text)
    text = re.sub(r"(?m)^foil = (true|false)", f"foil = {str(foil).lower()}", text)
    if scheduler is not None:
        text = re.sub(r"(?m)^\[station\]$", f"[station]\nscheduler = {json.dumps(scheduler)}", text)
    if lights_port is not None:
        text = text.replace('[lights]\nkind = "simulated"', f'[lights]\nkind = "serial"\nport = "{lights_port}"')
    if simulation:
        if not text.rstrip().split("\n[")[-1].startswith("simulation]"):
            raise ValueError(f"{base}: [simulation] must be the last table to add keys to it")
        text = text.rstrip() + "\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in simulation.items())
    if defects:
        text = text.rstrip() + "\n\n[simulation.defects]\n" + "".join(f"{k} = {json.dumps(v)}\n"
                                                                     for k, v in defects.items())
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(profile: Path, data: Path, port: int, token: str, *args: str, timeout: float = 60) -> subprocess.Popen:
    """Start ``relief serve`` and wait until ``/healthz`` answers."""
    env = {**os.environ, "RELIEF_API_TOKEN": token}
    proc = subprocess.Popen(
        [str(RELIEF), "serve", "--profile", str(profile), "--port", str(port), "--data", str(data),
         "--log-level", "warning", *args],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"relief serve exited: {proc.stdout.read().decode()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    stop(proc, signal.SIGKILL)
    raise RuntimeError("relief serve did not come up")


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> bytes:
    """Signal the daemon's process group, wait, and return its output."""
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass
    out, _ = proc.communicate(timeout=60)
    return out or b""


def wait_final(client: httpx.Client, ids: list[str], timeout: float) -> list[dict]:
    """Poll until every inspection is done/failed/cancelled; returns them."""
    deadline = time.monotonic() + timeout
    while True:
        jobs = [client.get(f"/v1/inspections/{i}").json() for i in ids]
        if all(j.get("state") in ("done", "failed", "cancelled") for j in jobs):
            return jobs
        if time.monotonic() > deadline:
            raise TimeoutError([j.get("state") for j in jobs])
        time.sleep(0.05)
