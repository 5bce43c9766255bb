"""The status page's first load with 500 inspections stored (``python -m bench ui``).

Starts ``relief serve`` on the shipped ``ring24-simulated`` station (its own
512 x 512 frames and its seeded mix of good and bad parts; ``--quick``:
128 x 128), runs :data:`REAL` real inspections with foil, stops the daemon and
fills its store to :data:`STORED` finished inspections by cycling those real
records (each clone gets its own job folder whose files are hard links to
the real one's, so every image the page shows exists), then restarts it and
measures:

- ``GET /`` (the HTML alone): bytes and wall time, median and max of
  :data:`REPEAT` requests on loopback after one warm-up;
- ``first load`` in headless Chromium (Debian's ``chromium`` through
  playwright) at 1366 x 768 and at 390 x 844, each a fresh browser context
  (cold cache): every request the page makes until the ``load`` event
  (the HTML, and whatever it links: its style sheet, script, the shown
  view's preview and the list's made thumbnails are inline), their
  transferred bytes and the time to ``load`` from the navigation's start;
  best, median and max of :data:`REPEAT_BROWSER` loads (``--loads``);
  without Chromium's own browser UI (:data:`NO_BROWSER_UI`: its headless
  mode preloads an omnibox WebUI in every new context, during the load);
- the same with JavaScript off (what an old panel PC gets);
- with ``--browser-ui``, 1366 x 768 with and without JavaScript again with
  that browser UI preloaded (the method of the earlier figures).

``python -m bench.bench_ui --screenshot docs/ui-screen.png`` seeds a store
from a seeded mix of good and bad parts, restarts the daemon with its LED
controller unplugged (a device fault), takes a 1366-wide screenshot of
``/`` with every image loaded and draws numbered callouts on it (the legend
it prints is in ``docs/ui.md``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

from bench._daemon import free_port, small_profile, start, stop, wait_final

TOKEN = "bench-ui-token-0123456789"
STORED = 500
REAL = 12
REPEAT = 20
REPEAT_BROWSER = 5
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]

#: Chromium's own browser UI that its headless mode still builds for every new window (browser context): the
#: omnibox popup, a WebUI page of ~30 scripts in a renderer of its own, preloaded as each context opens, i.e. in
#: the middle of every measured load (~0.1 CPU-s each on this 2-core machine, nothing to do with the page). The
#: loads are measured without it; ``--browser-ui`` keeps it (the method of the figures before 2026-12-16 22:45).
NO_BROWSER_UI = "--disable-features=PreloadTopChromeWebUI,WebUIOmniboxPopup,WebUIOmniboxFullPopup,WebUIOmniboxAimPopup"


def _clone_folder(src: Path, dst: Path) -> None:
    """``dst`` mirrors ``src`` with hard links (no bytes copied)."""
    for root, _dirs, files in os.walk(src):
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            os.link(Path(root) / f, dst / rel / f)


def seed(data: Path, size: int, real: int, defects: dict | None = None) -> Path:
    """A data folder with :data:`STORED` finished inspections (``real`` of them real, from the part mix
    ``defects``; none: every part good); returns the profile. The newest stored is a copy of the last real."""
    from server.store import JobStore

    profile = small_profile(data.parent, "ring24-bench-ui", size=size, workers=1, foil=True, queue_size=32,
                            defects=defects)
    port = free_port()
    proc = start(profile, data, port, TOKEN, "--workers", "1")
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=60) as c:
            ids = [c.post("/v1/inspections", json={"part_id": f"real-{i}"}).json()["id"] for i in range(real)]
            wait_final(c, ids, 60 * real)
            _wait_views(c, ids, 60 * real)  # a station part's views are written after its verdict
            c.get(f"/ui/inspections/{ids[-1]}/frames/0.png")  # the frames archive is written after the verdict
    finally:
        stop(proc)
    store = JobStore(data)
    try:
        models = [store.get(i) for i in ids]
        t0 = time.time() - 2.0 * STORED
        for n in range(STORED - real):
            m = models[(n - (STORED - real - 1) - 1) % real]  # the last copy is of the last real part
            job, _ = store.create(kind="inspection", part_id=f"line-{n}", options=m.options, profile=m.profile)
            _clone_folder(store.job_dir(m.id), store.job_dir(job.id))
            t = t0 + 2.0 * n
            store.transition(job.id, ("queued",), m.state, created_at=t, capture_started=t, capture_ended=t + 1,
                             process_started=t + 1, finished_at=t + 1.8, verdict=m.verdict, metrics=m.metrics,
                             error=m.error, artifacts=list(m.artifacts))
    finally:
        store.close()
    return profile


def _wait_views(client: httpx.Client, ids: list[str], timeout: float) -> None:
    """Poll until every artifact of the inspections ``ids`` is written (``bytes`` known): stopping the daemon
    earlier would leave the last parts without views ("views not written")."""
    deadline = time.monotonic() + timeout
    while any(a.get("bytes") is None for i in ids for a in client.get(f"/v1/inspections/{i}").json()["artifacts"]):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the views of {ids} were not all written within {timeout:.0f} s")
        time.sleep(0.1)


def _html(url: str) -> dict:
    with httpx.Client(timeout=30) as c:
        c.get(url + "/")
        times, size = [], 0
        for _ in range(REPEAT):
            t0 = time.perf_counter()
            r = c.get(url + "/")
            times.append(time.perf_counter() - t0)
            size = len(r.content)
    return {"case": "GET / (HTML)", "requests": 1, "bytes": size, "best_s": round(min(times), 4),
            "median_s": round(statistics.median(times), 4), "max_s": round(max(times), 4)}


_RESOURCES = """() => {
  const nav = performance.getEntriesByType("navigation")[0];
  const res = performance.getEntriesByType("resource");
  const ms = (t) => Math.round(t);
  return {names: ["HTML " + nav.transferSize + " B, response end " + ms(nav.responseEnd) + " ms, DOMContentLoaded "
                  + ms(nav.domContentLoadedEventEnd) + " ms, load " + ms(nav.loadEventEnd) + " ms"].concat(
            res.map(r => r.name.split("/").slice(-2).join("/") + " " + r.transferSize + " B "
                         + ms(r.startTime) + "-" + ms(r.responseEnd) + " ms")),
          requests: 1 + res.length, bytes: nav.transferSize + res.reduce((a, r) => a + r.transferSize, 0),
          load_s: nav.loadEventEnd / 1000, dcl_s: nav.domContentLoadedEventEnd / 1000};
}"""


def _browser_loads(url: str, viewport: tuple[int, int], js: bool, browser_ui: bool = False,
                   loads: int = REPEAT_BROWSER) -> dict:
    from playwright.sync_api import sync_playwright

    runs = []
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS + ([] if browser_ui else [NO_BROWSER_UI]),
                               headless=True)
        try:
            for _ in range(loads + 1):  # the first warms the daemon's caches and is not kept
                ctx = b.new_context(viewport={"width": viewport[0], "height": viewport[1]}, java_script_enabled=js)
                page = ctx.new_page()
                cdp = page.context.new_cdp_session(page)
                cdp.send("Performance.enable")
                page.goto(url + "/", wait_until="load")
                runs.append(page.evaluate(_RESOURCES) if js else _no_js_figures(page))
                metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
                runs[-1]["names"].append("renderer, s: " + ", ".join(  # where the browser's own time went
                    f"{k} {metrics.get(k, 0):.3f}" for k in ("ScriptDuration", "RecalcStyleDuration",
                                                              "LayoutDuration", "TaskDuration")))
                ctx.close()
        finally:
            b.close()
    runs = runs[1:]
    if os.environ.get("BENCH_UI_VERBOSE"):
        print(viewport, "JavaScript on" if js else "JavaScript off", *runs[-1].get("names"), sep="\n  ",
              file=sys.stderr)
    return {"case": f"first load {viewport[0]}x{viewport[1]}{'' if js else ', JavaScript off'}"
                    f"{', browser UI on' if browser_ui else ''}",
            "requests": runs[-1]["requests"], "bytes": runs[-1]["bytes"],
            "best_s": round(min(r["load_s"] for r in runs), 4),
            "median_s": round(statistics.median(r["load_s"] for r in runs), 4),
            "max_s": round(max(r["load_s"] for r in runs), 4),
            "dcl_median_s": round(statistics.median(r["dcl_s"] for r in runs), 4)}


def _no_js_figures(page) -> dict:
    """Without JavaScript the page cannot read its own timings: ask a JS-enabled CDP session instead."""
    cdp = page.context.new_cdp_session(page)
    nav = cdp.send("Runtime.evaluate", {"expression": "JSON.stringify((" + _RESOURCES + ")())",
                                        "returnByValue": True})
    import json

    return json.loads(nav["result"]["value"])


def _options(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m bench ui --", description="options of bench ui")
    ap.add_argument("--data", type=Path, help="keep the seeded data folder here and reuse it when it is already "
                                              "seeded (the seeding is most of the run's time)")
    ap.add_argument("--browser-ui", action="store_true",
                    help="also measure 1366x768 with and without JavaScript with Chromium's own browser UI "
                         "preloaded as each context opens (NO_BROWSER_UI: the method of the earlier figures)")
    ap.add_argument("--loads", type=int, default=REPEAT_BROWSER,
                    help=f"cold loads per case after the warm-up (default {REPEAT_BROWSER})")
    opts = ap.parse_args(argv or [])
    if opts.loads < 1:
        ap.error(f"--loads {opts.loads}: at least 1 load per case")
    return opts


def run(quick: bool = False, argv: list[str] | None = None) -> list[dict]:
    """The table's rows (module docstring); ``argv``: the options after ``python -m bench ui --``."""
    opts = _options(argv)
    size = 128 if quick else 512
    with tempfile.TemporaryDirectory() as tmp:
        folder = opts.data or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        data = folder / "data"
        profile = folder / "ring24-bench-ui.toml"
        if not (profile.exists() and (data / f"seeded-{size}").exists()):
            if data.exists():
                raise SystemExit(f"bench ui: {data} exists but was not seeded at {size} px: pick another --data")
            profile = seed(data, size, 4 if quick else REAL)
            (data / f"seeded-{size}").touch()
        from server.store import JobStore

        store = JobStore(data)
        stored = sum(store.counts().values())
        store.close()
        port = free_port()
        proc = start(profile, data, port, TOKEN, "--workers", "1")
        try:
            url = f"http://127.0.0.1:{port}"
            n = opts.loads
            rows = [_html(url), _browser_loads(url, (1366, 768), True, loads=n),
                    _browser_loads(url, (390, 844), True, loads=n), _browser_loads(url, (1366, 768), False, loads=n)]
            if opts.browser_ui:
                rows += [_browser_loads(url, (1366, 768), True, True, n), _browser_loads(url, (1366, 768), False, True, n)]
            for r in rows:
                r["stored"] = stored
                r["frame_px"] = size
        finally:
            stop(proc)
    return rows


#: The callouts of the annotated screenshot: (selector, what it is); numbered in this order when present.
CALLOUTS = (
    ("#fault .fault-banner", "fault banner: what is wrong and what to do, until it clears or is acknowledged"),
    ("#progress section", "in flight: one bar per part, capture frame k/n then the processing stage"),
    ("#last .banner", "the last part's verdict in words, with the reasons"),
    ("#last .foil", "foil misalignment in mm against the profile's limit"),
    ("#last .switcher", "view switcher (foil overlay, Sobel, normal map, curvature, albedo, depth, stack GIF)"),
    ("#last .large-views figure:not([hidden]) .canvas", "the view: misalignment arrow, value and limit, scale bar;"
                                                         " click to zoom"),
    ("#shift .counts", "shift counters, yield and parts/min since the shift started"),
    ("#shift .trends", "trends of the last 200 parts with their limit lines (x = beyond the limit)"),
    ("#shift form.reset", "reset the shift (needs the API token)"),
    ("#station section", "station state, queue and devices"),
    ("#inspections section", "last inspections: thumbnail, verdict, reason; each links to its own page"),
)

_ANNOTATE = """(callouts) => {
  const css = document.createElement("style");
  css.textContent = `.callout{position:absolute;z-index:99;width:34px;height:34px;border-radius:50%;background:#ffd400;
    color:#000;border:3px solid #000;font:bold 18px/28px system-ui,sans-serif;text-align:center;box-sizing:border-box}
    .callout-box{position:absolute;z-index:98;border:3px dashed #ffd400;outline:2px solid #000;pointer-events:none}`;
  document.head.append(css);
  const used = [];
  let n = 0;
  for (const [sel, what] of callouts) {
    const el = document.querySelector(sel);
    if (!el) continue;
    const r = el.getBoundingClientRect();
    if (!r.width) continue;
    n += 1;
    const box = document.createElement("div");
    box.className = "callout-box";
    Object.assign(box.style, {left: (r.left + scrollX - 3) + "px", top: (r.top + scrollY - 3) + "px",
                              width: (r.width + 6) + "px", height: (r.height + 6) + "px"});
    const dot = document.createElement("div");
    dot.className = "callout";
    dot.textContent = n;
    Object.assign(dot.style, {left: Math.max(0, r.right + scrollX - 40) + "px", top: (r.top + scrollY + 4) + "px"});
    document.body.append(box, dot);
    used.push([n, what]);
  }
  return used;
}"""


#: The screenshot's line: seed 29 of the simulated mix gives, in order, foil shifted, foil missing, foil
#: shifted, foil partly cut, good, skewed, skewed, dented (tests/server/test_simulated_line.py): the last
#: part shown is the dented one, a FAIL with its reason.
SCREEN_MIX = {"seed": 29, "foil_shift": 0.15, "foil_missing": 0.12, "foil_partial": 0.15, "dent": 0.12, "skew": 0.15}

#: Every image of the page loaded (lazy ones included) before the full-page screenshot.
_ALL_IMAGES = """() => {
  for (const img of document.images) img.loading = "eager";
  return Array.from(document.images).every((i) => i.complete && i.naturalWidth > 0);
}"""


def screenshot(path: Path, size: int = 256) -> list[tuple[int, str]]:
    """The annotated screenshot of ``/`` at 1366 px wide, from a real daemon, with a device fault and a FAIL.

    Seeds a store from 8 real parts of :data:`SCREEN_MIX` (the last, shown large, is dented: FAIL), then
    restarts the daemon with its LED controller on a serial port that does not exist (the real serial
    driver: the station is in fault, its banner says what to do), loads every image (thumbnails
    included), draws the numbered callouts of :data:`CALLOUTS` and saves ``path``; returns the legend.
    """
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        seed(data, size, 8, SCREEN_MIX)
        faulted = small_profile(Path(tmp), "ring24-bench-ui", size=size, workers=1, foil=True, queue_size=32,
                                lights_port=str(Path(tmp) / "ttyACM-unplugged"))
        port = free_port()
        proc = start(faulted, data, port, TOKEN, "--workers", "1")
        try:
            url = f"http://127.0.0.1:{port}"
            with sync_playwright() as pw:
                b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
                ctx = b.new_context(viewport={"width": 1366, "height": 768}, bypass_csp=True)
                page = ctx.new_page()
                page.goto(url + "/")
                page.wait_for_selector("#live.on", timeout=30_000)
                page.wait_for_selector("#fault .fault-banner", timeout=30_000)
                page.wait_for_function(_ALL_IMAGES, timeout=60_000)
                used = page.evaluate(_ANNOTATE, [list(c) for c in CALLOUTS])
                rows = page.locator("#inspections tbody tr")  # the list cut after its sixth row
                cut = rows.nth(min(5, rows.count() - 1)).bounding_box()
                bottom = cut["y"] + cut["height"] + page.evaluate("scrollY") + 24
                page.screenshot(path=str(path), full_page=True, clip={"x": 0, "y": 0, "width": 1366,
                                                                      "height": bottom})
                b.close()
        finally:
            stop(proc)
    return used


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_ui", description=__doc__.split("\n\n")[0])
    ap.add_argument("--screenshot", type=Path, required=True, help="write the annotated screenshot here (PNG)")
    ap.add_argument("--size", type=int, default=256, help="frame side of the simulated station (px)")
    args = ap.parse_args(argv)
    for n, what in screenshot(args.screenshot, args.size):
        print(f"{n}. {what}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
