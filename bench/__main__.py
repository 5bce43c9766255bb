"""Run benchmarks: ``python -m bench [--quick] [NAME ...] [-- OPTIONS]`` (``make bench``).

Everything after ``--`` goes to the one benchmark named (its own options,
e.g. ``python -m bench resolution -- --sizes 2.25,12 --method l2``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent


def _names() -> list[str]:
    return sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))


def _table(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)"
    cols = list(dict.fromkeys(c for r in rows for c in r))
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    cells = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    line = lambda vals: "  ".join(v.rjust(wd) for v, wd in zip(vals, widths))  # noqa: E731
    return "\n".join([line(cols), line(["-" * wd for wd in widths])] + [line(r) for r in cells])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("names", nargs="*", help=f"benchmarks to run (default all): {', '.join(_names())}")
    ap.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats (smoke run)")
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = ap.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    names = args.names or _names()
    if extra and len(names) != 1:
        ap.error("options after -- need exactly one benchmark name")
    unknown = set(names) - set(_names())
    if unknown:
        ap.error(f"unknown benchmark(s): {', '.join(sorted(unknown))}")
    out_dir = HERE / "results"
    out_dir.mkdir(exist_ok=True)
    for name in names:
        mod = importlib.import_module(f"bench.bench_{name}")
        print(f"\n== {name} ==", flush=True)
        t0 = time.perf_counter()
        rows = mod.run(quick=args.quick, argv=extra) if extra else mod.run(quick=args.quick)
        print(_table(rows), flush=True)
        doc = {
            "benchmark": name,
            "quick": args.quick,
            "options": extra,
            "rows": rows,
            "wall_s": time.perf_counter() - t0,
            "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.platform()},
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        (out_dir / f"{name}.json").write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
