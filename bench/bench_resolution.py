"""Pipeline stages at industrial resolution: 1 to 12 MP at 24 distant lights (issue #15).

For each size, in a fresh child process (so peak memory is that size's alone
and no two large stacks are ever held at once):

1. the stack is synthesised by tiling one scene-zoo render (``--family``,
   default ``mixed-board``: embossing, print and a foil; 512 px, ``distant24``
   rig, rendered once by the parent) to the frame size, and written as 24
   16-bit PNG files (zlib level 1, threads) plus ``lights.txt`` and
   ``meta.json``; then freed;
2. ``decode``: the PNG files only decoded (OpenCV, the loader's thread
   count), nothing kept: the floor for ``relief analyze``'s load;
3. ``load``: :func:`algorithms.stack.load_stack` of the folder (decode +
   conversion to the float32 stack);
4. ``solve``, ``depth``, ``foil``, ``verdict``: the stages of
   :func:`algorithms.pipeline.run` (default method ``auto``, foil ``auto``,
   depth and GIF on), timed from its ``progress`` hook (a stage's time runs to
   the start of the next); ``verdict`` includes
   :func:`server.verdict.evaluate` on the report;
5. ``views``: from ``run``'s return until every artifact's bytes exist (the
   views are computed and encoded by the pipeline's background threads);
6. ``write``: from there until every artifact is written to a folder
   (:func:`algorithms.pipeline.write_artifacts`, as ``relief analyze`` does:
   each file as soon as its encode finishes, so most writes overlap the
   views; this is the tail after the last encode).

``to_verdict_s`` is solve ... verdict (from memory to verdict, depth and
foil included: the issue's 2 s target at 12 MP); ``analyze_s`` = load + pipeline + write (what ``relief
analyze`` spends) and ``analyze_x_decode`` its ratio to ``decode`` (target
<= 2). ``peak_x_stack`` is the peak resident memory while loading and running
the pipeline, over the float32 stack's size, counted from the process's
resident memory before the stack existed, with the libraries already
imported (so the stack itself counts 1x; target <= 2.5). Peak is ``VmHWM`` of ``/proc/self/status`` after resetting it
through ``/proc/self/clear_refs``. The ``exponent`` row is
``log(t12 / t2.25) / log(px12 / px2.25)`` per stage (or between the smallest
and largest size run, if 2.25 or 12 MP is not among them; target <= 1.1).
``<stage>_cpu`` is the process CPU time of the stage (all threads): on the
shared 2-core machine wall times are noisy, and under load the CPU times (and
their exponents) are the steadier figure; ``load_avg`` is the 1-minute load
average when the size started.

Run (exact commands in docs/speed.md)::

    .venv/bin/python -m bench resolution                       # 1, 2.25, 5, 9, 12 MP, method auto
    .venv/bin/python -m bench resolution -- --sizes 2.25,12 --method l2 --foil-method stack
    .venv/bin/python -m bench.bench_resolution --sizes 12      # same, without the bench runner

Writes ``bench/results/resolution.json``; progress lines go to stderr.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

#: frame sizes (width, height) by nominal megapixels
SIZES = {0.25: (512, 512), 1.0: (1152, 864), 2.25: (1500, 1500), 5.0: (2448, 2048), 9.0: (3000, 3000),
         12.0: (4096, 3000)}
#: stage columns of a row, in order
STAGE_COLS = ("decode", "load", "solve", "depth", "foil", "verdict", "views", "write")
TILE = 512


def _say(msg: str) -> None:
    print(f"[resolution] {msg}", file=sys.stderr, flush=True)


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)  # pragma: no cover - Linux always has VmRSS / VmHWM


def _reset_peak() -> None:
    """Reset ``VmHWM`` to the current resident size (Linux >= 4.0)."""
    Path("/proc/self/clear_refs").write_text("5")


def _render_tile(family: str, path: Path) -> None:
    from algorithms.render import render_family

    scene = render_family(family, TILE, rig="distant24")
    st = scene.stack
    np.savez(path, frames=st.frames, directions=st.lights.directions, intensities=st.lights.intensities,
             pixel_size_mm=st.pixel_size_mm)


def _write_dataset(tile_path: Path, w: int, h: int, folder: Path) -> int:
    """Tile the rendered scene to ``h x w`` and write it as 16-bit PNGs; return the float32 stack's bytes."""
    import cv2

    from algorithms.stack import quantise

    t = np.load(tile_path)
    tile = t["frames"]
    k = tile.shape[0]
    reps = (1, -(-h // TILE), -(-w // TILE))
    folder.mkdir(parents=True, exist_ok=True)

    def write(i: int) -> None:
        frame = np.tile(tile[i], reps[1:])[:h, :w]
        ok, buf = cv2.imencode(".png", quantise(frame, 16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        assert ok
        (folder / f"{i:02d}.png").write_bytes(buf.tobytes())

    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(write, range(k)))
    d, e = t["directions"], t["intensities"]
    (folder / "lights.txt").write_text("\n".join(f"{a:.9f} {b:.9f} {c:.9f}" for a, b, c in d * e[:, None]) + "\n")
    (folder / "meta.json").write_text(json.dumps({"pixel_size_mm": float(t["pixel_size_mm"])}))
    return k * h * w * 4


def _decode_only(folder: Path) -> float:
    """Seconds to decode every frame PNG (the loader's thread count), results dropped."""
    import cv2

    from algorithms.stack import list_frames

    files = list_frames(folder)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for img in pool.map(lambda p: cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_UNCHANGED), files):
            assert img is not None
    return time.perf_counter() - t0


def _pipeline(folder: Path, method: str, foil_method: str, out: Path) -> dict:
    """Load, run the pipeline with stage times from its progress hook, evaluate the verdict, write the artifacts."""
    from algorithms.pipeline import Options, run, write_artifacts
    from algorithms.stack import load_stack
    from server.verdict import evaluate

    t0, c0 = time.perf_counter(), time.process_time()
    stack = load_stack(folder)
    row = {"load": time.perf_counter() - t0, "load_cpu": time.process_time() - c0}
    marks: list[tuple[str, float, float]] = []

    def progress(stage: str) -> None:
        marks.append((stage, time.perf_counter(), time.process_time()))
        _say(f"  {stage} ...")

    options = Options(methods=(method,), foil=foil_method != "none", foil_method=foil_method
                      if foil_method != "none" else "auto", depth=True, gif=True)
    result = run(stack, options, progress=progress)
    verdict, _ = evaluate(result.report, None)
    end = ("end", time.perf_counter(), time.process_time())
    del stack
    marks = [m for m in marks if m[0] != "views"]  # announced as run returns: the encodes follow
    for (stage, t, c), (_, t_next, c_next) in zip(marks, marks[1:] + [end]):
        row[stage], row[f"{stage}_cpu"] = t_next - t, c_next - c
    row["to_verdict_s"] = end[1] - marks[0][1]
    _say(f"  verdict inputs ready after {row['to_verdict_s']:.2f} s; views and writes ...")
    stamps: list[tuple[float, float]] = []  # (wall, CPU) as each artifact's bytes come to exist
    for art in result.artifacts.values():
        art.when_ready().add_done_callback(lambda f: stamps.append((time.perf_counter(), time.process_time())))
    write_artifacts(result.artifacts, out)  # as relief analyze: each file as its encode finishes
    views_end = max(stamps)
    row["views"], row["views_cpu"] = views_end[0] - end[1], views_end[1] - end[2]
    row["write"], row["write_cpu"] = time.perf_counter() - views_end[0], time.process_time() - views_end[1]
    row["artifacts"] = len(result.artifacts)
    row["foil_verdict"] = result.report.get("foil", {}).get("verdict")
    return row


def child(mp: float, method: str, foil_method: str, tile: Path, work: Path) -> dict:
    """One size, in this (fresh) process; returns the row."""
    w, h = SIZES[mp]
    import cv2  # noqa: F401  - libraries in before the baseline: their code is not the stack's overhead

    import algorithms.pipeline  # noqa: F401
    import server.verdict  # noqa: F401

    rss0 = _status_kb("VmRSS")
    t0 = time.perf_counter()
    data = work / f"stack-{mp:g}"
    stack_bytes = _write_dataset(tile, w, h, data)
    gc.collect()
    _say(f"{mp:g} MP ({w} x {h}): dataset written in {time.perf_counter() - t0:.1f} s")
    row = {"size_mp": mp, "width": w, "height": h, "megapixels": round(w * h / 1e6, 3), "method": method,
           "foil_method": foil_method, "load_avg": round(os.getloadavg()[0], 1),
           "stack_gb": round(stack_bytes / 1e9, 3)}
    c0 = time.process_time()
    row["decode"] = _decode_only(data)
    row["decode_cpu"] = time.process_time() - c0
    _say(f"{mp:g} MP: decode only {row['decode']:.2f} s")
    gc.collect()
    _reset_peak()
    out = work / f"out-{mp:g}"
    row.update(_pipeline(data, method, foil_method, out))
    row["peak_x_stack"] = (_status_kb("VmHWM") - rss0) * 1024 / stack_bytes
    row["analyze_s"] = row["load"] + sum(row.get(s, 0.0) for s in STAGE_COLS[2:])
    row["analyze_x_decode"] = row["analyze_s"] / row["decode"]
    _say(f"{mp:g} MP: " + ", ".join(f"{s} {row[s]:.2f}" for s in STAGE_COLS if s in row)
         + f" s; to verdict {row['to_verdict_s']:.2f} s; peak {row['peak_x_stack']:.2f}x stack")
    return row


def _exponents(rows: list[dict]) -> dict | None:
    """Per-stage scaling exponent between 2.25 and 12 MP (or the smallest and largest sizes run)."""
    by = {r["size_mp"]: r for r in rows}
    lo, hi = (2.25, 12.0) if {2.25, 12.0} <= set(by) else (min(by), max(by))
    if lo == hi:
        return None
    a, b = by[lo], by[hi]
    ratio = math.log(b["megapixels"] / a["megapixels"])
    out = {"size_mp": f"exponent {lo:g}-{hi:g}"}
    for col in STAGE_COLS + ("to_verdict_s", "analyze_s") + tuple(f"{c}_cpu" for c in STAGE_COLS):
        if col in a and col in b and a[col] > 0 and b[col] > 0:
            out[col] = math.log(b[col] / a[col]) / ratio
    return out


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_resolution", description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default=None, help=f"comma-separated megapixels from {sorted(SIZES)} (default 1,2.25,5,9,12)")
    ap.add_argument("--method", default="auto", help="normal method (default auto, the pipeline's default)")
    ap.add_argument("--foil-method", default="auto", help="foil method, or 'none' to skip the foil (default auto)")
    ap.add_argument("--family", default="mixed-board", help="scene-zoo family tiled to the frame size")
    ap.add_argument("--child", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tile", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--work", type=Path, default=None, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def run(quick: bool = False, argv: list[str] | None = None) -> list[dict]:
    """The bench runner's entry point: one row per size, then the exponent row."""
    args = _parse(argv or [])
    sizes = [float(s) for s in args.sizes.split(",")] if args.sizes else ([0.25, 1.0] if quick else [1.0, 2.25, 5.0, 9.0, 12.0])
    bad = [s for s in sizes if s not in SIZES]
    if bad:
        raise SystemExit(f"unknown size(s) {bad}; choose from {sorted(SIZES)}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-resolution-") as tmp:
        work = Path(tmp)
        tile = work / "tile.npz"
        t0 = time.perf_counter()
        _render_tile(args.family, tile)
        _say(f"rendered the {args.family} tile ({TILE} px, distant24) in {time.perf_counter() - t0:.1f} s")
        for mp in sizes:
            cmd = [sys.executable, "-m", "bench.bench_resolution", "--child", str(mp), "--method", args.method,
                   "--foil-method", args.foil_method, "--tile", str(tile), "--work", str(work)]
            proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parent.parent)
            if proc.returncode != 0:
                raise SystemExit(f"size {mp:g} MP failed (exit {proc.returncode})")
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            for p in work.glob(f"*-{mp:g}"):  # free the disk before the next size
                subprocess.run(["rm", "-rf", str(p)], check=True)
    exp = _exponents(rows)
    return rows + ([exp] if exp else [])


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    if args.child is not None:
        print(json.dumps(child(args.child, args.method, args.foil_method, args.tile, args.work)), flush=True)
        return 0
    from bench.__main__ import main as bench_main

    return bench_main(["resolution", "--", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())
