"""Simulated-station throughput and latency, end to end over HTTP.

Starts ``relief serve`` (subprocess, ring24-simulated with a chosen frame
size: 24 lit frames + dark + ambient, L2 + foil + depth + GIF) and measures

- ``throughput``: inspections per minute for a burst of N posts, with and
  without pipelining (capture of N+1 overlapping processing of N);
- ``latency``: post -> done of one inspection on an idle station at
  1024 x 1024 (median of several).

``python -m bench station`` (``--quick``: smaller frames, fewer parts).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import httpx

from bench._daemon import free_port, small_profile, start, stop, wait_final

TOKEN = "bench-token-0123456789"


def _client(port: int) -> httpx.Client:
    return httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {TOKEN}"},
                        timeout=60)


def _post(c: httpx.Client, part: str, foil: bool = True) -> str:
    r = c.post("/v1/inspections", json={"part_id": part, "methods": ["l2"], "foil": foil})
    r.raise_for_status()
    return r.json()["id"]


def _mean(jobs, key):
    vals = [j["timings"][key] for j in jobs if j["timings"][key] is not None]
    return statistics.mean(vals) if vals else None


def _throughput(tmp: Path, size: int, n: int, pipelined: bool, workers: int, foil: bool = True) -> dict:
    prof = small_profile(tmp, f"bench-{size}-{int(pipelined)}", size=size, queue_size=max(16, n), workers=workers,
                         foil=foil)
    port = free_port()
    proc = start(prof, tmp / f"data-{size}-{int(pipelined)}", port, TOKEN, *([] if pipelined else ["--no-pipeline"]))
    try:
        with _client(port) as c:
            wait_final(c, [_post(c, "warm-up", foil)], 600)
            t0 = time.perf_counter()
            ids = [_post(c, f"burst-{i}", foil) for i in range(n)]
            jobs = wait_final(c, ids, 1800)
            wall = time.perf_counter() - t0
    finally:
        stop(proc)
    done = [j for j in jobs if j["state"] == "done"]
    return {"bench": "throughput", "size": size, "foil": foil, "pipelined": pipelined, "workers": workers, "parts": n,
            "done": len(done), "wall_s": wall, "per_min": 60 * len(done) / wall,
            "capture_s": _mean(done, "capture_s"), "process_s": _mean(done, "process_s")}


def _latency(tmp: Path, size: int, repeat: int, workers: int, foil: bool = True) -> dict:
    prof = small_profile(tmp, f"bench-lat-{size}", size=size, workers=workers, foil=foil)
    port = free_port()
    proc = start(prof, tmp / f"data-lat-{size}", port, TOKEN)
    lat, jobs = [], []
    try:
        with _client(port) as c:
            wait_final(c, [_post(c, "warm-up", foil)], 600)
            for i in range(repeat):
                t0 = time.perf_counter()
                jobs += wait_final(c, [_post(c, f"lat-{i}", foil)], 600)
                lat.append(time.perf_counter() - t0)
    finally:
        stop(proc)
    return {"bench": "latency", "size": size, "foil": foil, "pipelined": True, "workers": workers, "parts": repeat,
            "done": sum(j["state"] == "done" for j in jobs), "median_s": statistics.median(lat), "min_s": min(lat),
            "capture_s": _mean(jobs, "capture_s"), "process_s": _mean(jobs, "process_s")}


def run(quick: bool) -> list[dict]:
    size, n = (256, 4) if quick else (512, 10)
    with tempfile.TemporaryDirectory(prefix="relief-bench-") as d:
        tmp = Path(d)
        rows = [_throughput(tmp, size, n, pipelined, workers=2) for pipelined in (True, False)]
        rows.append(_latency(tmp, 512 if quick else 1024, 2 if quick else 3, workers=2))
    return rows
