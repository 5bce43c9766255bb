"""Run ``relief serve`` as a subprocess (crash test, station benchmark).

The daemon gets its own session, so :func:`stop` can signal the whole
process group: the daemon and its spawned worker processes.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

RELIEF = Path(sys.executable).with_name("relief")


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
