"""The status page in headless Chromium (Debian ``chromium`` driven by playwright; no ``playwright install``)."""

from __future__ import annotations

import base64
import re

import pytest
from playwright.sync_api import sync_playwright

from tests.system import require_executable

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def browser():
    chromium = require_executable("chromium", "chromium", "/usr/bin/chromium")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=chromium, args=ARGS, headless=True)
        yield b
        b.close()


def test_page_shows_station_thumbnail_and_goes_live(live, browser, tmp_path):
    first = live.client.post("/v1/inspections", json={"part_id": "page-1"}).json()["id"]
    assert live.wait(first)["state"] == "done"
    page = browser.new_page()
    try:
        page.goto(live.url + "/")
        state = page.locator("#station-state").inner_text()
        assert state in ("idle", "capturing", "processing")
        devices = page.locator("table.devices").inner_text()
        assert "lights" in devices and "imager" in devices
        row = page.locator(f'tr[data-id="{first}"]')
        assert row.locator(".state").inner_text() == "done"
        thumb = row.locator("img.thumb")
        _wait_image_loaded(page, f'tr[data-id="{first}"] img.thumb')  # thumbnails are lazy: the list is below the fold
        assert thumb.evaluate("i => i.naturalWidth") == 96  # the 96 px thumbnail, not the full view
        # linked while not made yet, inline (data: URI, no request) once made (server.ui_thumbs): the same JPEG
        url = f"/ui/inspections/{first}/thumb/{thumb.get_attribute('alt')}"
        r = live.client.get(url)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
        assert thumb.get_attribute("src") in (url, "data:image/jpeg;base64," + base64.b64encode(r.content).decode())
        again = live.client.get(url, headers={"If-None-Match": r.headers["etag"]})
        assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == r.headers["etag"]
        listed = live.client.get("/ui/inspections").text  # made now: the list carries it inline
        assert "data:image/jpeg;base64," + base64.b64encode(r.content).decode() in listed
        assert live.client.get(f"/ui/inspections/{first}/view/nothing.png").status_code == 404
        assert page.locator("#live.on").count() == 1 or page.wait_for_selector("#live.on", timeout=10_000)

        second = live.client.post("/v1/inspections", json={"part_id": "page-2", "foil": True}).json()["id"]
        # no reload: the row appears and turns "done" through /v1/events
        page.wait_for_selector(f'tr[data-id="{second}"] td.state:text-is("done")', timeout=120_000)
        _wait_image_loaded(page, f'tr[data-id="{second}"] img.thumb')

        page.click(f'tr[data-id="{second}"] a >> nth=1')
        page.wait_for_url(f"**/inspections/{second}")
        assert "page-2" in page.locator("h2").inner_text()
        gif = page.locator('img[alt="stack.gif"]')
        assert gif.count() == 1
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=gif.element_handle())
        assert page.locator('img[alt="foil-overlay.png"]').count() == 1
        # the inspection's own page: report numbers, per-stage timings, the frames by light, downloads
        assert page.locator("table.report").inner_text().count("misalignment.magnitude_mm") == 1
        stages = page.locator("table.timings").inner_text()
        assert "normal solve (all methods)" in stages and "foil" in stages and "capture" in stages
        strip = page.locator("ol.frames li")
        assert strip.count() >= 24 and strip.nth(7).inner_text() == "light 7"
        first_frame = strip.nth(0).locator("img")
        first_frame.scroll_into_view_if_needed()
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=first_frame.element_handle(),
                               timeout=90_000)  # the frames archive is written after the verdict
        link = page.locator('ul.files a[download="report.json"]')
        assert live.client.get(link.get_attribute("href")).json()["foil"]["misalignment"]
        page.screenshot(path=str(tmp_path / "inspection-page.png"), full_page=True)
    finally:
        page.close()


def test_page_goes_live_again_after_the_daemon_restarts_without_a_reload(tmp_path, browser):
    from bench._daemon import small_profile
    from tests.server.conftest import LiveServer

    profile = str(small_profile(tmp_path, size=96))
    page = browser.new_page(viewport={"width": 1366, "height": 768})
    try:
        with LiveServer(tmp_path / "data", profile=profile, workers=1) as first:
            port = first.port
            page.goto(first.url + "/")
            page.wait_for_selector("#live.on", timeout=30_000)
            before = first.client.post("/v1/inspections", json={"part_id": "before-restart", "foil": True}).json()["id"]
            assert first.wait(before)["state"] == "done"
            page.wait_for_selector('#shift h2:has-text("1 parts")', timeout=30_000)  # counted live
            started = first.client.get("/v1/shift").json()["started_at"]
        page.wait_for_selector("#live.off", timeout=30_000)  # the stream is gone with the daemon
        with LiveServer(tmp_path / "data", profile=profile, workers=1, port=port) as second:
            page.wait_for_selector("#live.on", timeout=30_000)  # EventSource reconnected by itself (retry:)
            shift = second.client.get("/v1/shift").json()
            assert shift["started_at"] == started and shift["parts"] == 1  # the restart kept the shift
            job = second.client.post("/v1/inspections", json={"part_id": "after-restart", "foil": True}).json()["id"]
            page.wait_for_selector(f'tr[data-id="{job}"] td.state:text-is("done")', timeout=120_000)
            page.wait_for_selector('#shift h2:has-text("2 parts")', timeout=30_000)
            assert page.locator("#shift svg.chart").count() == 3
            assert "limit max 0.2 mm" in page.locator('#shift [data-trend="misalignment"]').inner_text()
            assert "limit min 90 %" in page.locator('#shift [data-trend="valid"]').inner_text()
            page.locator("#shift").screenshot(path=str(tmp_path / "shift-after-restart.png"))
            page.screenshot(path=str(tmp_path / "after-restart.png"), full_page=True)
            assert page.evaluate("performance.getEntriesByType('navigation').length") == 1  # never reloaded
    finally:
        page.close()


def _wait_image_loaded(page, selector: str) -> None:
    """Scroll the image ``selector`` into view until it has loaded, looking it up afresh at each poll.

    A later event (e.g. the part archived) may redraw its row, so a handle taken once can go stale.
    """
    page.wait_for_function(
        """sel => { const i = document.querySelector(sel); if (!i) return false;
                    i.scrollIntoView({block: "center"}); return i.complete && i.naturalWidth > 0; }""",
        arg=selector, timeout=30_000)


#: Elements sticking out of a phone's viewport (inside a horizontally scrolling box is fine), and the page's width.
_OVERFLOW = """() => {
  const out = [];
  if (document.documentElement.scrollWidth > document.documentElement.clientWidth)
    out.push("page " + document.documentElement.scrollWidth + " > " + document.documentElement.clientWidth);
  for (const e of document.querySelectorAll("body *")) {
    if (e.closest(".scroll, .frames, .frame") || e.closest("svg")) continue;
    const r = e.getBoundingClientRect();
    if (r.width && r.right > window.innerWidth + 1) out.push(e.tagName + "." + e.className + " " + r.right);
  }
  return out;
}"""

_RECORD_PROGRESS = """() => {
  window.__seen = [];
  const box = document.getElementById("progress");
  new MutationObserver(() => {
    for (const r of box.querySelectorAll(".part-progress")) {
      const b = r.querySelector("progress");
      window.__seen.push([r.dataset.id, r.querySelector(".label").textContent,
                          b.hasAttribute("value") ? b.value : null, b.max]);
    }
  }).observe(box, {subtree: true, childList: true, characterData: true, attributes: true});
}"""


def test_progress_bar_fills_frame_by_frame_then_shows_processing(live, browser, tmp_path):
    page = browser.new_page()
    try:
        page.goto(live.url + "/")
        assert "no part in flight" in page.locator("#progress").inner_text()
        page.wait_for_selector("#live.on", timeout=30_000)
        page.evaluate(_RECORD_PROGRESS)
        job = live.client.post("/v1/inspections", json={"part_id": "bar-1"}).json()["id"]
        page.wait_for_selector(f'#progress [data-id="{job}"] progress[value]', timeout=60_000)
        page.screenshot(path=str(tmp_path / "progress-capturing.png"), full_page=True)
        assert live.wait(job)["state"] == "done"
        page.wait_for_selector(f'#progress [data-id="{job}"]', state="detached", timeout=30_000)
        seen = [s for s in page.evaluate("window.__seen") if s[0] == job]
        capture = [s for s in seen if s[2] is not None and ": capturing, " in s[1]]
        values, total = [s[2] for s in capture], capture[-1][3]
        assert total >= 24 and values == sorted(values) and len(set(values)) >= 3  # filled step by step
        assert values[-1] == total and capture[-1][1] == f"part bar-1: capturing, frame {total}/{total}"
        assert any("processing" in s[1] for s in seen)
        # then the pipeline's stages move the same bar, in order, their names in the label
        stages = [s for s in seen if ": processing, " in s[1] and "(stage " in s[1]]
        names = list(dict.fromkeys(s[1].split(", ")[1].split(" (")[0] for s in stages))
        from algorithms.pipeline import STAGES

        assert names and names == [n for n in STAGES if n in names]
        assert [s[2] for s in stages] == sorted(s[2] for s in stages) and stages[0][3] == 5
    finally:
        page.close()


def test_last_part_is_large_with_verdict_banner_foil_value_and_a_view_switcher(live, browser, tmp_path):
    job = live.client.post("/v1/inspections", json={"part_id": "large-1", "foil": True}).json()["id"]
    done = live.wait(job)
    assert done["state"] == "done"
    m = done["metrics"]
    page = browser.new_page(viewport={"width": 1366, "height": 768})
    try:
        page.goto(live.url + "/")
        last = page.locator("#last")
        assert "large-1" in last.locator("h2").inner_text()
        banner = last.locator(".banner").inner_text()
        assert banner.startswith(done["verdict"].upper())
        assert (("; ".join(m["reasons"])) if m["reasons"] else "every checked rule passed") in banner
        foil = last.locator(".foil").inner_text()
        limit = next(c["limit"] for c in m["checks"] if c["rule"] == "max_foil_misalignment_mm")
        assert f'{m["foil_misalignment_mm"]:.3f} mm' in foil and f"limit {limit:g} mm" in foil
        switcher = last.locator(".switcher")
        switcher.wait_for(state="visible")
        labels = switcher.locator("button").all_inner_texts()
        assert labels[0] == "foil overlay" and any(t.startswith("Sobel") for t in labels)
        assert any(t.startswith("normal map") for t in labels)
        assert last.locator("figure:visible").count() == 1
        overlay = last.locator('figure[data-view="foil-overlay"] img')
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=overlay.element_handle())
        # the misalignment arrow with its value and the limit, and the scale bar, drawn over the overlay
        svg = last.locator('figure[data-view="foil-overlay"] svg.overlay')
        arrow = svg.locator("g.arrow text").all_text_contents()
        assert arrow[0] == f'{m["foil_misalignment_mm"]:.3f} mm' and arrow[1].startswith(f"limit {limit:g} mm: ")
        assert svg.locator("g.scalebar text").text_content().endswith(" mm")
        img_box, svg_box = overlay.bounding_box(), svg.bounding_box()
        assert abs(img_box["width"] - svg_box["width"]) < 1 and abs(img_box["height"] - svg_box["height"]) < 1
        page.screenshot(path=str(tmp_path / "last-part-overlay.png"), full_page=True)
        # click-to-zoom: 3x where clicked, the layer zooms with the image; a second click zooms out
        width = img_box["width"]
        overlay.click()
        frame = last.locator('figure[data-view="foil-overlay"] .frame')
        assert "zoomed" in frame.get_attribute("class") and page.url.endswith("/")  # no navigation
        assert abs(overlay.evaluate("i => i.getBoundingClientRect().width") - 3 * width) < 2
        assert abs(svg.evaluate("s => s.getBoundingClientRect().width") - 3 * width) < 2
        assert overlay.get_attribute("src").endswith("/artifacts/foil-overlay.png")  # zoomed: the stored PNG
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=overlay.element_handle())
        assert overlay.evaluate("i => i.currentSrc").endswith("/artifacts/foil-overlay.png")
        page.screenshot(path=str(tmp_path / "last-part-zoomed.png"))
        overlay.click(position={"x": 5, "y": 5})
        assert "zoomed" not in frame.get_attribute("class")
        sobel = next(t for t in labels if t.startswith("Sobel"))
        switcher.locator(f'button:text-is("{sobel}")').click()
        assert last.locator("figure:visible").count() == 1
        shown = last.locator("figure:visible img")
        assert shown.get_attribute("alt").startswith("Sobel")
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=shown.element_handle())
        assert switcher.locator(f'button:text-is("{sobel}")').get_attribute("aria-pressed") == "true"
        page.screenshot(path=str(tmp_path / "last-part-sobel.png"), full_page=True)
        switcher.locator('button:text-is("stack GIF")').click()
        gif = last.locator('figure[data-view="stack"] img')
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=gif.element_handle())
        assert gif.get_attribute("src").endswith("/stack.gif")
    finally:
        page.close()
    # without JavaScript: the same banner, one view (its preview), the switcher's buttons reload /?view=KEY
    preview = live.client.get(f"/ui/inspections/{job}/view/foil-overlay.png").content  # made (ahead, or now)
    ctx = browser.new_context(java_script_enabled=False)
    try:
        page = ctx.new_page()
        fetched = []
        page.on("request", lambda r: fetched.append(r.url))
        page.goto(live.url + "/")
        assert page.locator("#last .banner").inner_text().startswith(done["verdict"].upper())
        assert page.locator("#last .switcher button").all_inner_texts() == labels
        assert page.locator("#last figure:visible").count() == 1
        shown = page.locator("#last figure:visible img")
        assert shown.get_attribute("alt").startswith("foil overlay")
        assert shown.get_attribute("src") == "data:image/jpeg;base64," + base64.b64encode(preview).decode()
        assert fetched == [live.url + "/"]  # the page alone: its script, style sheet and made preview are inline
        assert "link" not in live.client.get("/").headers  # nothing left to preload
        # a view whose preview is not made yet is linked, and preloaded as the headers arrive (before parsing)
        keys = page.locator("#last .switcher button").evaluate_all("bs => bs.map(b => b.value)")
        curv = next(k for k in keys if k.startswith("curvature-"))
        r = live.client.get(f"/?view={curv}")
        assert r.headers["link"] == f"</ui/inspections/{job}/view/{curv}.png>; rel=preload; as=image"
        assert re.sub(r"(?s)<template.*?</template>", "", r.text).count(f'src="/ui/inspections/{job}/view/{curv}.png"') == 1
        made = live.client.get(f"/ui/inspections/{job}/view/{curv}.png").content
        r = live.client.get(f"/?view={curv}")
        assert "link" not in r.headers and "data:image/jpeg;base64," + base64.b64encode(made).decode() in r.text
        page.locator(f'#last .switcher button:text-is("{sobel}")').click()
        page.wait_for_url("**/?view=sobel-*")
        shown = page.locator("#last figure:visible img")
        assert page.locator("#last figure:visible").count() == 1 and shown.get_attribute("alt").startswith("Sobel")
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=shown.element_handle())
        assert page.locator(f'#last .switcher button:text-is("{sobel}")').get_attribute("aria-pressed") == "true"
        assert not any(u.endswith("/stack.gif") for u in fetched)
    finally:
        ctx.close()
    # a phone (390 x 844): nothing overflows the page sideways (wide tables and strips scroll inside their box)
    page = browser.new_page(viewport={"width": 390, "height": 844})
    try:
        for path in ("/", f"/inspections/{job}"):
            page.goto(live.url + path)
            page.wait_for_selector("#live.on", timeout=30_000)
            assert page.evaluate(_OVERFLOW) == [], path
            page.screenshot(path=str(tmp_path / f"phone{path.replace('/', '-')}.png"), full_page=True)
    finally:
        page.close()


def test_a_device_fault_shows_a_banner_with_what_to_do_until_it_clears(tmp_path, browser):
    from bench._daemon import small_profile
    from drivers.lights.simulated import FaultPlan, SimulatedDevice, SimulatedLightController
    from server.station_factory import build_rig
    from tests.server.conftest import TOKEN, LiveServer

    board = SimulatedDevice()
    factory = lambda profile: build_rig(profile, lights=SimulatedLightController(sim=board))  # noqa: E731
    with LiveServer(tmp_path / "data", profile=str(small_profile(tmp_path, size=96)), workers=1,
                    rig_factory=factory) as srv:
        srv.daemon.rig.poll_s = srv.daemon.rig.reopen_s = 0.2
        page = browser.new_page(viewport={"width": 1366, "height": 768})
        try:
            page.goto(srv.url + "/")
            page.wait_for_selector("#live.on", timeout=30_000)
            assert page.locator(".fault-banner").count() == 0
            job = srv.client.post("/v1/inspections", json={"part_id": "before-fault"}).json()["id"]
            page.wait_for_selector(f'tr[data-id="{job}"] td.state:text-is("done")', timeout=120_000)
            board.faults = FaultPlan(unplug_after=board.lines_seen + 6)  # the cable is pulled mid-capture
            hit = srv.client.post("/v1/inspections", json={"part_id": "hit-by-fault"}).json()["id"]
            banner = page.wait_for_selector('.fault-banner[role="alert"]:not(.failed-parts)', timeout=30_000)
            text = banner.inner_text()
            assert text.startswith("FAULT") and "lights" in text
            assert "LED controller not answering on its serial port: check its USB/serial cable" in text
            assert "retries every 0.2 s" in text
            # it is at the top: above the progress, last-part and station panels
            tops = page.evaluate("""() => ["fault", "progress", "last", "station"].map(
                id => document.getElementById(id).getBoundingClientRect().top)""")
            assert tops == sorted(tops) and tops[0] < 100
            # the part in the capture failed: its own banner, with what to do, until acknowledged
            assert srv.wait(hit)["state"] == "failed"
            parts = page.wait_for_selector(".fault-banner.failed-parts", timeout=30_000)
            assert "FAILED: 1 part not inspected" in parts.inner_text()
            assert "part hit-by-fault: capture failed" in parts.inner_text()
            assert "What to do: the capture failed: check the lights and the camera" in parts.inner_text()
            page.screenshot(path=str(tmp_path / "fault.png"), full_page=True)
            # acknowledged (the token typed into the banner's form): the device fault shrinks to one line
            device = page.locator(".fault-banner:not(.failed-parts)")
            device.locator('input[name="token"]').fill(TOKEN)
            device.locator('button:text-is("acknowledge")').click()
            page.wait_for_selector(".fault-banner.acked", timeout=30_000)
            assert "FAULT (acknowledged)" in page.locator(".fault-banner.acked").inner_text()
            assert page.locator(".fault-banner.failed-parts").count() == 1  # a part's failure is acknowledged apart
            page.wait_for_selector("#live.on", timeout=30_000)
            board.replug()
            page.wait_for_selector(".fault-banner.acked", state="detached", timeout=60_000)  # cleared, no reload
            assert page.locator(".fault-banner.failed-parts").count() == 1  # stays: nobody acknowledged it yet
            failed = page.locator(".fault-banner.failed-parts")
            failed.locator('input[name="token"]').fill(TOKEN)
            failed.locator("button").click()
            page.wait_for_selector("#fault .fault-banner", state="detached", timeout=30_000)
            assert srv.client.get("/v1/shift").json()["counts"]["error"] == 1
            page.screenshot(path=str(tmp_path / "fault-cleared.png"), full_page=True)
        finally:
            page.close()
