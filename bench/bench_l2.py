"""L2 normal solve on 24 frames of 1500 x 1500 float32: time and peak memory.

Issue #2 target: <= 0.06 s for the solve (normals + albedo) and peak memory
<= 2x the stack, on the 2-core CI machine. Rows:

* ``distant``        unweighted distant lights (the pseudo-inverse path), all workers
* ``distant-1t``     the same on one thread
* ``distant-masked`` a disc mask covering ~40 % of the frame (the gather path)
* ``shadow``         distant with ``shadow_threshold=0.05`` (per-pixel weighted normal equations)
* ``near``           near-field ring of 24 LEDs with the near-field model (per-pixel light vectors)
* ``analyze``        the whole ``relief analyze DIR --out OUT`` (in-process) on 24 16-bit PNGs:
                     load, solve, every view, files written; ``steps`` = its report's timings (s)

``peak_x_stack`` is the traced peak allocation during the call divided by
the stack's size (inputs allocated before the call are not counted);
``cpu_s`` is the process CPU time of one call (all threads): close to
``median_s`` x workers when the cores are free, far below it when other
processes hold them.

Run: ``.venv/bin/python -m bench l2`` (``--quick``: 24 x 500 x 500).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from algorithms.lights import DistantLights, NearFieldLights, ring_positions
from algorithms.normals import solve
from algorithms.stack import ImageStack
from bench._util import measure


def _surface(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(h, w, 3)`` of a smooth bumpy height field and a textured albedo ``(h, w)``."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) / np.float32(max(h, w))
    zx = 0.6 * np.cos(14 * xx) * np.sin(9 * yy)
    zy = 0.5 * np.sin(11 * xx + 3 * yy)
    n = np.stack([-zx, -zy, np.ones_like(zx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = 0.5 + 0.3 * np.sin(40 * xx) * np.cos(37 * yy)
    return n.astype(np.float32), albedo.astype(np.float32)


def _render(lights, normals: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """``(k, h, w)`` Lambertian frames (clamped at 0) under ``lights``, rendered row block by row block."""
    h, w = albedo.shape
    frames = np.empty((lights.k, h, w), np.float32)
    rows_per = max(1, (1 << 16) // w)
    for r0 in range(0, h, rows_per):
        rr, cc = np.mgrid[r0 : min(h, r0 + rows_per), 0:w]
        lv = lights.pixel_vectors(rr.ravel(), cc.ravel(), (h, w))  # (n, k, 3)
        shade = np.einsum("nkc,nc->kn", lv, normals[r0 : r0 + rows_per].reshape(-1, 3))
        frames[:, r0 : r0 + rows_per] = (np.maximum(shade, 0) * albedo[r0 : r0 + rows_per].ravel()).reshape(lights.k, -1, w)
    return frames


def _cpu_seconds(fn, repeat: int) -> float:
    """Median process CPU time (s) of ``fn()``: on a shared machine, wall time minus waiting for a core."""
    times = []
    for _ in range(repeat):
        c0 = time.process_time()
        fn()
        times.append(time.process_time() - c0)
    return float(np.median(times))


def _row(name: str, stack: ImageStack, fn, repeat: int) -> dict:
    m = measure(fn, repeat=repeat)
    return {
        "case": name,
        "k": stack.k,
        "size": f"{stack.shape[1]}x{stack.shape[0]}",
        "median_s": m["median_s"],
        "min_s": m["min_s"],
        "cpu_s": _cpu_seconds(fn, max(1, repeat // 2)),
        "peak_mb": m["peak_bytes"] / 2**20,
        "peak_x_stack": m["peak_bytes"] / stack.nbytes(),
    }


def _analyze_row(stack: ImageStack) -> dict | None:
    """Time ``relief analyze`` (in-process CLI) on the stack written as 16-bit PNGs; None if it cannot run here."""
    import json

    try:
        from typer.testing import CliRunner

        from algorithms.stack import save_stack
        from server.cli import app
    except ImportError as exc:
        print(f"(analyze row skipped: the CLI is not importable here: {exc})")
        return None
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "stack", Path(tmp) / "out"
        save_stack(stack, data, bits=16)
        t0 = time.perf_counter()
        res = CliRunner().invoke(app, ["analyze", str(data), "--out", str(out)])
        total = time.perf_counter() - t0
        if res.exit_code != 0:
            print(f"(analyze row skipped: relief analyze failed: {res.output.strip()[-300:]} {res.exception!r})")
            return None
        timings = json.loads((out / "report.json").read_text()).get("timings", {})
    steps = {k: v for k, v in timings.items() if isinstance(v, (int, float))}
    # what the report does not time: CLI start-up and writing the artifacts to OUT
    steps["cli+write"] = total - steps.get("load", 0.0) - steps.get("pipeline", 0.0)
    return {
        "case": "analyze",
        "k": stack.k,
        "size": f"{stack.shape[1]}x{stack.shape[0]}",
        "median_s": total,
        "min_s": total,
        "steps": ", ".join(f"{k}={v:.3f}" for k, v in steps.items()),
    }


def run(quick: bool) -> list[dict]:
    k, side = 24, (500 if quick else 1500)
    repeat = 3 if quick else 7
    normals, albedo = _surface(side, side)
    pixel_mm = 0.1
    near = NearFieldLights(ring_positions(k, 60.0, 0.0), working_distance_mm=200.0, pixel_size_mm=pixel_mm * 1500 / side)
    distant = DistantLights(near.mean_directions((side, side)))
    frames = _render(distant, normals, albedo)
    stack = ImageStack(frames, distant)
    rows = [
        _row("distant", stack, lambda: solve(stack, "l2"), repeat),
        _row("distant-1t", stack, lambda: solve(stack, "l2", workers=1), repeat),
    ]
    yy, xx = np.mgrid[0:side, 0:side]
    disc = (xx - side / 2) ** 2 + (yy - side / 2) ** 2 <= (0.36 * side) ** 2
    masked = ImageStack(frames, distant, mask=disc)
    rows.append(_row("distant-masked", masked, lambda: solve(masked, "l2"), repeat))
    rows.append(_row("shadow", stack, lambda: solve(stack, "l2", shadow_threshold=0.05), max(1, repeat // 2)))
    del frames, stack, masked
    near_stack = ImageStack(_render(near, normals, albedo), near)
    rows.append(_row("near", near_stack, lambda: solve(near_stack, "l2"), max(1, repeat // 2)))
    analyze = _analyze_row(ImageStack(np.clip(near_stack.frames, 0, 1), distant))
    if analyze is not None:
        rows.append(analyze)
    return rows
