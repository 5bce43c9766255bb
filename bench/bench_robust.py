"""Robust normal solvers: time and peak memory (``python -m bench robust``).

Two cases from the issue: a 24 x 1500 x 1500 float32 stack (a rendered
carton tile, repeated to size, so the outlier structure is realistic) and a
256 x 256 object under 50 lights with about 20k foreground pixels (a rendered
carton under ``distant50`` with a disc mask). ``peak_x_stack`` is the peak
traced allocation over the stack's size (``tracemalloc`` sees the numpy
buffers of every thread, so the worker threads' blocks are counted).
``robust 3-pass`` is the fast robust solver with the longer schedule
(0.2, 0.1, 0.05). ``auto`` (the default since issue #10) is ``robust`` plus
the sum-of-lobes refit where a lobe shows (``gloss_fraction`` in the row);
``gloss`` refits every pixel and is timed once per case.

``python -m bench.bench_robust --budget`` times the default ``auto`` and its
trade-offs (:data:`BUDGET_VARIANTS`) against the 1.0 s budget of issue #10
on 24 x 1500 x 1500 (wall and CPU, ``bench/results/auto_budget.json``);
``--scaling`` times ``l2`` / ``robust`` / ``auto`` at 2.25, 9 and 12.3 MP.

Near-field rows (``ring24 ...``): the default station's light model, a
rendered carton under the 24-LED ring (per-pixel light vectors), 512 x 512
and 1500 x 1500 (the larger only in the full run).
"""

from __future__ import annotations

import numpy as np

from algorithms.normals import solve
from algorithms.render import carton
from algorithms.stack import ImageStack
from bench._util import measure

#: (row label, method, parameters)
METHODS = (
    ("l2", "l2", {}),
    ("robust", "robust", {}),
    ("robust 3-pass", "robust", {"schedule": (0.2, 0.1, 0.05)}),
    ("rpca", "rpca", {}),
    ("l1", "l1", {}),
    ("sbl", "sbl", {}),
    ("auto", "auto", {}),
    ("gloss", "gloss", {}),
)

#: methods timed once per case (minutes on the large stacks)
SLOW = {"gloss"}


def _big_stack(side: int, width: int | None = None) -> ImageStack:
    """24 x ``side`` x ``width`` (default square) frames of the rendered 250 px carton tile, repeated."""
    width = side if width is None else width
    tile = carton(250, rig="distant24", specular=True, cast_shadows=True).stack
    frames = np.tile(tile.frames, (1, -(-side // 250), -(-width // 250)))[:, :side, :width]
    return ImageStack(np.ascontiguousarray(frames), tile.lights)


def _object_stack() -> ImageStack:
    st = carton(256, rig="distant50", specular=True, cast_shadows=True).stack
    yy, xx = np.mgrid[0:256, 0:256]
    mask = (yy - 127.5) ** 2 + (xx - 127.5) ** 2 < 80**2  # ~20k pixels
    return ImageStack(st.frames, st.lights, mask)


def _ring_stack(side: int) -> ImageStack:
    return carton(side, rig="ring24", noise_sigma=0.003, seed=1).stack


#: (height, width) of the scaling rows: 2.25, 9 and 12.3 MP
SCALING_SIZES = ((1500, 1500), (3000, 3000), (3000, 4096))


def scaling_rows(methods=("l2", "robust", "auto"), sizes=SCALING_SIZES, repeat: int = 2) -> list[dict]:
    """Time (wall and CPU) and peak memory of ``methods`` at growing sizes, 24 distant lights.

    Each row after the first size has ``exponent_wall`` / ``exponent_cpu``:
    ``log(t / t0) / log(pixels / pixels0)`` against the first size (1 =
    linear in pixels). CPU time is the process's (all threads): on a shared
    machine it is steadier than wall time.
    """
    import time

    first: dict[str, tuple[float, float, int]] = {}
    rows = []
    for h, w in sizes:
        st = _big_stack(h, w)
        for m in methods:
            walls, cpus = [], []
            for _ in range(repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                res = solve(st, m)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            wall, cpu = min(walls), min(cpus)
            peak = measure(lambda: solve(st, m), repeat=1, warmup=0)["peak_bytes"]
            row = {"case": f"24x{h}x{w}", "method": m, "MP": round(h * w / 1e6, 2), "wall_s": wall, "cpu_s": cpu,
                   "peak_x_stack": peak / st.nbytes(), "gloss_fraction": res.stats.get("gloss_fraction")}
            if m in first:
                w0, c0_, n0 = first[m]
                ratio = np.log(h * w / n0)
                row.update(exponent_wall=float(np.log(wall / w0) / ratio), exponent_cpu=float(np.log(cpu / c0_) / ratio))
            else:
                first[m] = (wall, cpu, h * w)
            rows.append(row)
            print(row, flush=True)
        del st
    return rows


#: (row label, method, parameters) of ``--budget``: the default and its trade-offs against the 1.0 s budget
BUDGET_VARIANTS = (
    ("l2", "l2", {}),
    ("robust", "robust", {}),
    ("auto (default)", "auto", {}),
    ("auto refit_threshold=4", "auto", {"refit_threshold": 4.0}),
    ("auto residual test only", "auto", {"shift_threshold": 180.0, "clip_threshold": 180.0}),
    ("auto tests, no refit", "auto", {"shift_threshold": 180.0, "clip_threshold": 180.0, "gloss_threshold": 1.0}),
)


def budget_rows(side: int = 1500, repeat: int = 2) -> list[dict]:
    """Wall and CPU seconds (best of ``repeat``) of :data:`BUDGET_VARIANTS` on the 24 x ``side`` x ``side`` carton.

    The issue #10 budget of the default is 1.0 s wall at ``side`` 1500;
    ``gloss_fraction`` / ``corrected_fraction`` / ``linear_fraction`` are the
    shares of the pixels refitted / given the one-lobe correction / given the
    linear sum-of-lobes correction.
    """
    import time

    st = _big_stack(side)
    rows = []
    for label, m, params in BUDGET_VARIANTS:
        walls, cpus = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            res = solve(st, m, **params)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        row = {"case": f"24x{side}x{side}", "variant": label, "params": params, "wall_s": round(min(walls), 3),
               "cpu_s": round(min(cpus), 3), "gloss_fraction": res.stats.get("gloss_fraction"),
               "corrected_fraction": res.stats.get("corrected_fraction"),
               "linear_fraction": res.stats.get("linear_fraction")}
        rows.append(row)
        print(row, flush=True)
    return rows


def run(quick: bool) -> list[dict]:
    rows = []
    cases = [("256x256x50 (20k px)", _object_stack, 3 if quick else 5)]
    side = 500 if quick else 1500
    cases.append((f"24x{side}x{side}", lambda: _big_stack(side), 1 if quick else 3))
    cases.append(("ring24 512x512", lambda: _ring_stack(512), 3))
    if not quick:
        cases.append(("ring24 1500x1500", lambda: _ring_stack(1500), 3))
    for name, make, rep in cases:
        st = make()
        for label, m, params in METHODS:
            holder = {}

            def call(m=m, params=params):
                holder["res"] = solve(st, m, **params)

            r = measure(call, repeat=1, warmup=0) if m in SLOW else measure(call, repeat=rep)
            stats = holder["res"].stats
            rows.append({
                "case": name,
                "method": label,
                "median_s": r["median_s"],
                "min_s": r["min_s"],
                "peak_MB": r["peak_bytes"] / 2**20,
                "peak_x_stack": r["peak_bytes"] / st.nbytes(),
                "iterations": stats.get("iterations"),
                "mean_iter": round(float(stats.get("mean_iterations", stats.get("iterations", 1))), 1),
                "converged": round(float(stats.get("converged_fraction", 1.0)), 3),
                "gloss_fraction": stats.get("gloss_fraction"),
            })
    return rows


if __name__ == "__main__":
    import argparse
    import json
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="python -m bench.bench_robust", description="robust solvers: scaling in pixels, auto's time budget")
    ap.add_argument("--scaling", action="store_true", help="time l2/robust/auto at 2.25, 9 and 12.3 MP (24 lights)")
    ap.add_argument("--methods", default="l2,robust,auto", help="comma-separated methods (default l2,robust,auto)")
    ap.add_argument("--budget", action="store_true",
                    help="time the default auto and its trade-offs on 24 x 1500 x 1500 (the 1.0 s budget of issue #10)")
    args = ap.parse_args()
    if args.budget:
        out, name = budget_rows(), "auto_budget.json"
    elif args.scaling:
        out, name = scaling_rows(tuple(args.methods.split(","))), "robust_scaling.json"
    else:
        ap.error("use python -m bench robust for the timing table; --scaling for the pixel scaling, --budget for auto")
    path = Path(__file__).parent / "results" / name
    path.write_text(json.dumps({"benchmark": f"robust --{'budget' if args.budget else 'scaling'}", "rows": out}, indent=2))
    print(f"wrote {path}")
