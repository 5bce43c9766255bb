"""Simulated-station throughput and latency, end to end over HTTP.

Starts ``relief serve`` (subprocess, ring24-simulated with a chosen frame
size: 24 lit frames + dark + ambient, L2 + foil + depth + GIF) and measures

- ``throughput``: inspections per minute for a burst of N posts, with and
  without pipelining (capture of N+1 overlapping processing of N);
- ``latency``: post -> done of one inspection on an idle station at
  1024 x 1024 (median of several);
- ``overhead`` (``-- --overhead 2448x2048,512x512``): post -> done at each
  frame size against the capture alone, and where the rest goes: queue
  (post -> capture start), hand-off (``raw/`` written), the worker's load
  (mapping the raw frames), each pipeline stage (``solve``, ``views``,
  ``depth``, ``foil``, ``gif``; ``feed``: the worker adding the frames as
  they land, during the capture), writing the artifacts, and what is left
  (pool hand-over, store updates, the client's 20 ms polls); plus the
  daemon's peak anonymous memory (``RssAnon``, sampled every 20 ms) against
  the float32 stack.

``python -m bench station`` (``--quick``: smaller frames, fewer parts);
``python -m bench station -- --overhead 2448x2048,512x512 [--repeat 3] [--method l2] [--workers 2]``
runs only the overhead rows.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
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


#: worker stages broken out by the overhead rows (the worker's report timings, s); ``feed``: the frames added
#: as they landed, during the capture (not in the overhead); ``foil_extract``: the foil extraction's own time,
#: on its thread from the pipeline's start (``foil`` is the wait for it plus the misalignment)
STAGES = ("load", "solve", "views", "depth", "foil", "gif", "write", "feed", "foil_extract")


def _rss_anon_mb(pid: int) -> float:
    """Anonymous resident memory of ``pid`` (MB): its own copies, not the page cache it maps."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class _PeakRss:
    """Samples a process's ``RssAnon`` every 20 ms on a thread; ``peak`` and ``base`` in MB."""

    def __init__(self, pid: int):
        self.pid, self.base, self.peak = pid, _rss_anon_mb(pid), 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            try:
                self.peak = max(self.peak, _rss_anon_mb(self.pid))
            except OSError:
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _wait_one(c: httpx.Client, job_id: str, timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = c.get(f"/v1/inspections/{job_id}").json()
        if job.get("state") in ("done", "failed", "cancelled"):
            return job
        if time.monotonic() > deadline:
            raise TimeoutError(job.get("state"))
        time.sleep(0.02)


def _overhead_row(job: dict, post_done: float) -> dict:
    t, st = job["timings"], job["metrics"].get("timings", {})
    row = {"post_done_s": post_done, "capture_s": t["capture_s"], "overhead_s": post_done - t["capture_s"],
           "queue_s": t["queue_s"], "handoff_s": st.get("handoff", 0.0)}
    row.update({f"{k}_s": st.get(k, 0.0) for k in STAGES})
    row["pipeline_s"] = st.get("pipeline", 0.0)  # its stages may overlap (views encoded while depth/foil run)
    known = sum(row[k] for k in ("queue_s", "handoff_s", "load_s", "pipeline_s", "write_s"))
    row["other_s"] = row["overhead_s"] - known
    return row


def _overhead(tmp: Path, size: tuple[int, int], repeat: int, workers: int, method: str) -> dict:
    """post -> done against the capture at ``size`` (w, h), with the overhead broken down (medians)."""
    w, h = size
    prof = small_profile(tmp, f"bench-ovh-{w}x{h}", size=(w, h), workers=workers, foil=True)
    port = free_port()
    proc = start(prof, tmp / f"data-ovh-{w}x{h}", port, TOKEN, timeout=600)
    rows, peak = [], None
    try:
        with _client(port) as c:
            warm = c.post("/v1/inspections", json={"part_id": "warm-up", "methods": [method], "foil": True})
            _wait_one(c, warm.json()["id"], 1200)
            peak = _PeakRss(proc.pid)
            for i in range(repeat):
                t0 = time.perf_counter()
                r = c.post("/v1/inspections", json={"part_id": f"ovh-{i}", "methods": [method], "foil": True})
                job = _wait_one(c, r.json()["id"])
                if job["state"] != "done":
                    raise RuntimeError(f"inspection {job['id']} {job['state']}: {job['error']}")
                rows.append(_overhead_row(job, time.perf_counter() - t0))
            peak.stop()
    finally:
        stop(proc)
    out = {"bench": "overhead", "size": f"{w}x{h}", "method": method, "workers": workers, "parts": repeat}
    out.update({k: statistics.median(r[k] for r in rows) for k in rows[0]})
    stack_mb = 24 * w * h * 4 / 2**20
    out.update(stack_mb=stack_mb, rss_anon_base_mb=peak.base, rss_anon_peak_mb=peak.peak,
               rss_anon_growth_per_stack=(peak.peak - peak.base) / stack_mb)
    return out


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h or w)


def _overhead_rows(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m bench station --")
    ap.add_argument("--overhead", default="2448x2048,512x512", help="frame sizes WxH, comma-separated")
    ap.add_argument("--repeat", type=int, default=3, help="inspections per size (medians)")
    ap.add_argument("--method", default="l2", help="normal method (the station default is auto)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="relief-bench-") as d:
        return [_overhead(Path(d), _size(s), args.repeat, args.workers, args.method)
                for s in args.overhead.split(",")]


def run(quick: bool, argv: list[str] | None = None) -> list[dict]:
    if argv:
        return _overhead_rows(argv)
    size, n = (256, 4) if quick else (512, 10)
    with tempfile.TemporaryDirectory(prefix="relief-bench-") as d:
        tmp = Path(d)
        rows = [_throughput(tmp, size, n, pipelined, workers=2) for pipelined in (True, False)]
        rows.append(_latency(tmp, 512 if quick else 1024, 2 if quick else 3, workers=2))
    return rows
