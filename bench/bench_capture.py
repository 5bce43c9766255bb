"""Capture sequence of the simulated rigs: first capture (renders) and warm captures (cached renders).

Rows per shipped simulated profile: ``cold_s`` (new rig: 24 / 4 per-light
renders + the sequence), ``warm_s`` (median of later captures: sums of cached
renders, noise, quantisation) and the warm capture's traced peak memory.
The lights are the in-process simulated LED controller (every light change is
a framed serial command, and every frame a ``STATE`` query).

Run: ``.venv/bin/python -m bench capture`` (``--quick``: fewer repeats).
"""

from __future__ import annotations

import time

from bench._util import measure
from drivers.lights.simulated import SimulatedLightController
from server.profiles import load_profile
from server.station_factory import build_rig


def run(quick: bool) -> list[dict]:
    repeat = 2 if quick else 5
    rows = []
    for name in ("ring24-simulated", "quad4-simulated", "scanner4-simulated"):
        prof = load_profile(name)
        rig = build_rig(prof, lights=SimulatedLightController(keepalive=False))
        with rig:
            t0 = time.perf_counter()
            stack = rig.capture()
            cold = time.perf_counter() - t0
            m = measure(rig.capture, repeat=repeat, warmup=0)
        rows.append({"profile": name, "frames": stack.k, "shape": f"{stack.shape[1]}x{stack.shape[0]}",
                     "cold_s": round(cold, 3), "warm_s": round(m["median_s"], 3),
                     "peak_mb": round(m["peak_bytes"] / 2**20, 1)})
    return rows
