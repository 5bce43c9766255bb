"""Server-rendered fragments of the status page (the browser test covers the live page)."""

from server.ui import station_fragment


def test_device_identity_is_shown_as_labelled_lines_not_a_python_dict():
    st = {
        "state": "idle", "reason": None, "profile": "ring24-simulated", "queue_depth": 0, "queue_size": 16,
        "processing": 0, "workers": 2, "worker_pool": "local",
        "devices": [{"kind": "lights", "name": "ctl", "healthy": True, "error": None,
                     "identity": {"firmware": "relief-led 1.0.0", "capabilities": ["ring", "strips"], "note": "<b>"}}],
    }
    html = station_fragment(st)
    assert "{'" not in html and "['" not in html
    assert '<span class="k">firmware</span> relief-led 1.0.0' in html
    assert '<span class="k">capabilities</span> ring, strips' in html
    assert "&lt;b&gt;" in html  # escaped


def test_progress_panel_says_the_frame_in_text_and_escapes_the_part():
    from server.ui import progress_fragment

    html = progress_fragment([{"id": "a1", "part_id": "<p7>", "stage": "capture", "done": 7, "total": 26},
                              {"id": "b2", "part_id": "p6", "stage": "processing", "done": 0, "total": 1}])
    assert "part &lt;p7&gt;: capturing, frame 7/26" in html
    assert '<progress max="26" value="7">7/26</progress>' in html
    assert "part p6: processing" in html and "<progress>processing</progress>" in html
    assert "no part in flight" in progress_fragment([])
    html = progress_fragment([{"id": "c3", "part_id": "p8", "stage": "processing", "done": 2, "total": 5,
                               "step": "depth"}])
    assert "part p8: processing, depth (stage 3/5)" in html and '<progress max="5" value="2">2/5</progress>' in html


def _inspection(**over):
    from server.api.common import public
    from server.job import Artifact, Job

    arts = [Artifact("normal-l2.png", "image/png", 10, "e1"), Artifact("stack.gif", "image/gif", 20, "e2"),
            Artifact("report.json", "application/json", 30, "e3"), Artifact("frames/00.png", "image/png", 40, "e4"),
            Artifact("frames/07.png", "image/png", 40, "e5")]
    fields = dict(seq=1, id="ab" * 16, kind="inspection", part_id="<p1>", profile="ring24", options={}, state="done",
                  error=None, created_at=100.0, capture_started=101.0, capture_ended=103.0, process_started=103.0,
                  finished_at=104.5, verdict="fail", artifacts=tuple(arts),
                  metrics={"reasons": ["foil misaligned by 0.300 mm (tolerance 0.2 mm)"],
                           "checks": [{"rule": "max_foil_misalignment_mm", "value": 0.3, "limit": 0.2, "ok": False,
                                       "skipped": False}],
                           "timings": {"load": 0.1, "solve": 0.25, "solve_l2": 0.25, "views": 0.05, "foil": 0.2,
                                       "pipeline": 0.7}})
    fields.update(over)
    return public(Job(**fields))


def test_report_numbers_are_rows_with_units_and_the_timings_stay_out():
    from server.ui_detail import fmt_value, report_rows

    report = {"inputs": {"frames": 24, "pixel_size_mm": 0.146, "colour": False, "warnings": ["odd <key>"]},
              "stats": {"l2": {"valid_pixels": 9000, "slope_deg_mean": 3.21234, "timings": {"solve": 0.1}}},
              "foil": {"area_mm2": 120.5, "misalignment": {"dx_mm": 0.1, "magnitude_mm": None}},
              "timings": {"solve": 0.1}}
    rows = report_rows(report)
    assert ("inputs", "pixel_size_mm", "0.146 mm") in rows and ("inputs", "colour", "no") in rows
    assert ("method l2", "slope_deg_mean", "3.212 deg") in rows and ("method l2", "valid_pixels", "9000") in rows
    assert ("foil", "area_mm2", "120.5 mm²") in rows and ("foil", "misalignment.magnitude_mm", "–") in rows
    assert ("inputs", "warning", "odd <key>") in rows
    assert not any("timings" in q for _, q, _ in rows)
    assert fmt_value("valid_fraction", 0.9512) == "95.1 %" and fmt_value("x_s", 1.23456) == "1.235 s"


def test_inspection_page_has_checks_timings_per_stage_frames_by_light_report_and_downloads():
    from server.ui import banner
    from server.ui_detail import detail_fragment

    job = _inspection()
    html = detail_fragment(job, {"inputs": {"frames": 2}}, banner(job))
    assert "Part &lt;p1&gt;" in html and "<p1>" not in html
    assert '<strong class="word">FAIL</strong>' in html and "foil misaligned by 0.300 mm" in html
    assert "<td>max_foil_misalignment_mm</td><td>0.3 mm</td><td>0.2 mm</td><td>FAIL</td>" in html
    assert "<td>capture</td><td>2 s</td>" in html and "<td>normal solve (all methods)</td><td>0.25 s</td>" in html
    assert "<td>solve l2</td>" in html and "<td>pipeline, whole</td><td>0.7 s</td>" in html
    assert html.index('<ol class="frames">') < html.index("<span>light 0</span>") < html.index("<span>light 7</span>")
    assert 'alt="stack.gif"' in html and 'alt="frames/00.png"' not in html  # frames in the strip, not the views
    assert f'href="/v1/inspections/{job.id}/artifacts/report.json" download="report.json"' in html
    assert 'download="frames-07.png"' in html
    assert "<td>inputs</td><td>frames</td><td>2</td>" in html
    assert "no report yet" in detail_fragment(job, None, banner(job))


def test_frame_preview_is_a_small_8_bit_png_of_a_float_tiff_or_16_bit_frame(tmp_path):
    import cv2
    import numpy as np

    from algorithms.encode import png
    from algorithms.errors import MissingFileError
    from server.ui_detail import frame_preview

    ramp = np.tile(np.linspace(0, 0.5, 400, dtype=np.float32), (300, 1))
    import tifffile

    tifffile.imwrite(tmp_path / "03.tif", ramp)
    (tmp_path / "04.png").write_bytes(png((ramp * 65535).astype(np.uint16)))
    for name in ("03.tif", "04.png"):
        img = cv2.imdecode(np.frombuffer(frame_preview(tmp_path / name, 160), np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint8 and img.shape == (120, 160)  # long side 160, aspect kept
        assert img[:, 0].max() < 30 and img[:, -1].min() == 255  # dark left, stretched to white on the right
        assert np.all(np.diff(img[60].astype(int)) >= 0)
    import pytest

    with pytest.raises(MissingFileError):
        frame_preview(tmp_path / "99.tif")


def test_overlay_scale_bar_is_round_and_the_arrow_points_from_emboss_to_foil_with_y_flipped():
    import re

    from server.ui_overlay import overlay_svg, scale_bar_mm

    assert scale_bar_mm(128, 0.146) == 2.0 and scale_bar_mm(2448, 0.01) == 2.0 and scale_bar_mm(100, 1.0) == 20.0
    geo = {"width": 128, "height": 128, "pixel_size_mm": 0.1, "centroid": (64.0, 64.0)}
    m = {"foil_dx_mm": 0.2, "foil_dy_mm": 0.1, "foil_misalignment_mm": 0.2236}  # foil right and up of the emboss
    svg = overlay_svg(geo, m, 0.2, arrow=True)
    assert svg.startswith('<svg class="overlay" viewBox="0 0 128 128"')
    assert '<rect x="5.1" y="118.8" width="20.0"' in svg and ">2 mm</text>" in svg  # 0.2 * 12.8 mm -> 2 mm = 20 px
    x0, y0, x1, y1 = map(float, re.search(r'<line x1="([\d.]+)" y1="([\d.]+)" x2="([\d.]+)" y2="([\d.]+)"', svg).groups())
    assert (x1, y1) == (64.0, 64.0) and x0 < x1 and y0 > y1  # drawn towards +x and up (image y down)
    k = (x1 - x0) / 2.0
    assert k == round(k) and (y0 - y1) == 1.0 * k and f">limit 0.2 mm: OVER, arrow x{int(k)}</text>" in svg
    assert ">0.224 mm</text>" in svg and 'class="arrow over"' in svg
    assert "arrow" not in overlay_svg(geo, m, 0.2, arrow=False) and "scalebar" in overlay_svg(geo, m, 0.2, arrow=False)
    assert overlay_svg({**geo, "pixel_size_mm": None}, m, 0.2, arrow=True) == ""  # nothing to scale by


def test_last_part_views_carry_the_overlay_and_the_stack_gif_is_a_view():
    from server.job import Artifact
    from server.ui import last_fragment

    job = _inspection(artifacts=(Artifact("foil-overlay.png", "image/png", 1, "a"),
                                 Artifact("stack.gif", "image/gif", 1, "b"), Artifact("frames/00.png", "image/png", 1, "c")),
                      metrics={"foil_misalignment_mm": 0.1, "foil_dx_mm": 0.1, "foil_dy_mm": 0.0, "reasons": [],
                               "checks": [{"rule": "max_foil_misalignment_mm", "value": 0.1, "limit": 0.2}]})
    html = last_fragment(job, {"width": 64, "height": 64, "pixel_size_mm": 0.1, "centroid": (30.0, 30.0)})
    assert ('<form class="switcher" method="get" action="/#last">'
            '<button type="submit" name="view" value="foil-overlay" data-view="foil-overlay" aria-pressed="true">'
            'foil overlay</button>') in html  # without JavaScript a button reloads /?view=KEY
    assert '<button type="submit" name="view" value="stack" data-view="stack" aria-pressed="false">stack GIF</button>' in html
    assert 'data-view="frames' not in html
    overlay, gif = html.split('<template data-view="stack">')  # not chosen: inert, nothing fetched
    assert 'class="arrow"' in overlay and ">0.100 mm</text>" in overlay and ">limit 0.2 mm: within" in overlay
    assert '<figure data-view="foil-overlay">' in overlay and '<figure data-view="foil-overlay">' not in gif
    base = f"/v1/inspections/{job.id}/artifacts/"
    assert f'src="/ui/inspections/{job.id}/view/foil-overlay.png" data-full="{base}foil-overlay.png"' in overlay
    assert f'src="{base}stack.gif" data-full="{base}stack.gif"' in gif  # a preview, zoom the stored view; the GIF itself
    assert gif.endswith("</template></div></section>")
    chosen = last_fragment(job, None, view="stack")
    assert '<template data-view="foil-overlay">' in chosen and '<template data-view="stack">' not in chosen
    assert 'value="stack" data-view="stack" aria-pressed="true"' in chosen
    assert last_fragment(job, None, view="nonsense") == last_fragment(job, None)  # unknown: the first view


def _station(state="fault", reason="lights: no answer on /dev/ttyACM0"):
    return {"state": state, "reason": reason, "devices": [
        {"kind": "lights", "name": "ctl", "healthy": state != "fault"}, {"kind": "imager", "name": "cam", "healthy": True}]}


def test_fault_banners_say_what_to_do_and_shrink_once_acknowledged():
    from server.ui_faults import faults_fragment

    html = faults_fragment(_station(), 5.0, [])
    assert html.startswith('<div class="fault-banner" role="alert"><strong>FAULT: station stopped</strong>')
    assert "LED controller not answering on its serial port: check its USB/serial cable" in html
    assert "retries every 5 s" in html and 'action="/ui/faults/ack"' in html
    assert 'name="fault" value="lights: no answer on /dev/ttyACM0"' in html
    acked = faults_fragment(_station(), 5.0, [], acked_fault="lights: no answer on /dev/ttyACM0")
    assert "FAULT (acknowledged):" in acked and "station stopped" in acked and "<form" not in acked
    assert "FAULT: station stopped" in faults_fragment(_station(reason="imager: timeout"), 5.0, [],
                                                       acked_fault="lights: no answer on /dev/ttyACM0")
    assert faults_fragment(_station("idle", None), 5.0, []) == ""


def test_failed_parts_banner_names_each_part_with_what_to_do_and_acks_up_to_the_newest():
    from server.job import Job
    from server.ui_faults import failure_advice, faults_fragment

    def failed(seq, error):
        return Job(seq=seq, id=f"{seq:032x}", kind="inspection", part_id=f"<p{seq}>", profile=None, options={},
                   state="failed", error=error, created_at=1.0)

    html = faults_fragment(_station("idle", None), 5.0, [failed(9, "capture failed: lights: timeout"),
                                                           failed(4, "interrupted")])
    assert "FAILED: 2 parts not inspected" in html and "part &lt;p9&gt;</a>: capture failed: lights: timeout" in html
    assert "What to do: the capture failed: check the lights and the camera" in html
    assert "What to do: the daemon stopped during this part&#x27;s capture: send the part again" in html
    assert 'name="seq" value="9"' in html and "acknowledge all" in html
    assert failure_advice("processing failed: bad stack").startswith("the part's images could not be processed")
    assert failure_advice(None).startswith("send the part again")


def test_acknowledgements_persist_and_survive_a_shift_reset(tmp_path):
    from server.events import EventBroker
    from server.shift import Shift

    shift = Shift(tmp_path, EventBroker())
    assert shift.acknowledge(seq=12, fault="lights: gone") == {"acked_seq": 12, "acked_fault": "lights: gone"}
    assert shift.acknowledge(seq=3)["acked_seq"] == 12  # never goes back
    shift.reset()
    again = Shift(tmp_path, EventBroker())
    assert (again.acked_seq, again.acked_fault) == (12, "lights: gone")


def test_a_rig_that_cannot_open_gets_the_advice_of_the_device_its_reason_names():
    from server.ui_faults import faults_fragment

    st = {"state": "fault", "devices": [],
          "reason": "cannot open the rig: open lights: /dev/ttyACM0: port does not exist"}
    html = faults_fragment(st, 5.0, [])
    assert "<li>LED controller not answering on its serial port: check its USB/serial cable" in html
    assert "camera not answering" not in html and "check the devices&#x27; cables" not in html
    assert "check the devices&#x27; cables and power" in faults_fragment({**st, "reason": "rig exploded"}, 5.0, [])


def test_thumbnails_are_made_once_stored_by_the_inspection_and_made_again_when_the_view_is_newer(tmp_path):
    import os

    import cv2
    import numpy as np

    from algorithms.encode import png
    from algorithms.errors import MissingFileError
    from server import ui_thumbs

    job = tmp_path / "job"
    (job / "out").mkdir(parents=True)
    view = job / "out" / "foil-overlay.png"
    red = np.zeros((200, 300, 3), np.uint8)
    red[..., 0] = 255
    view.write_bytes(png(red))
    assert ui_thumbs.stored(job, view, 96) is None  # nothing made yet, and stored() makes nothing
    assert not (job / "ui").exists()
    first = ui_thumbs.jpeg(job, view, 96)
    img = cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (64, 96, 3) and img[..., 2].min() > 240 and img[..., 0].max() < 15  # red, long side 96
    assert (job / "ui" / "foil-overlay-96.jpg").read_bytes() == first  # kept next to the inspection
    assert ui_thumbs.stored(job, view, 96) == first and ui_thumbs.stored(job, view, 640) is None
    assert ui_thumbs.data_uri(first).startswith("data:image/jpeg;base64,/9j/")
    blue = red[..., ::-1].copy()
    view.write_bytes(png(blue))  # the part reprocessed: its view rewritten after the JPEG was made
    made = (job / "ui" / "foil-overlay-96.jpg").stat().st_mtime_ns
    os.utime(view, ns=(made + 10**9, made + 10**9))
    assert ui_thumbs.stored(job, view, 96) is None  # older than its view: not served
    again = cv2.imdecode(np.frombuffer(ui_thumbs.jpeg(job, view, 96), np.uint8), cv2.IMREAD_COLOR)
    assert again[..., 0].min() > 240 and again[..., 2].max() < 15  # blue now
    assert sorted(p.name for p in (job / "ui").iterdir()) == ["foil-overlay-96.jpg"]  # no temporary left
    gone = tmp_path / "deleted"
    import pytest

    with pytest.raises(MissingFileError):
        ui_thumbs.jpeg(gone, gone / "out" / "foil-overlay.png", 96)
    assert not gone.exists()  # a deleted inspection's folder is not made again


def test_the_list_shows_made_thumbnails_inline_and_links_the_others():
    from server.job import Artifact
    from server.ui import inspections_fragment

    made, linked, none = (_inspection(id=i, options={"methods": ["l2"]},
                                      artifacts=tuple(Artifact(n, "image/png", 9, "e") for n in arts)) for i, arts in (
        ("a" * 32, ["foil-overlay.png", "normal-l2.png"]), ("b" * 32, ["normal-l2.png"]), ("c" * 32, [])))
    html = inspections_fragment([made, linked, none], {"a" * 32: b"\xff\xd8jpeg"})
    assert '<img class="thumb" width="96" height="96" alt="foil-overlay.png" src="data:image/jpeg;base64,/9hqcGVn">' \
        in html  # inline: no request, so no lazy loading either
    assert (f'<img class="thumb" loading="lazy" width="96" height="96" alt="normal-l2.png"'
            f' src="/ui/inspections/{"b" * 32}/thumb/normal-l2.png">') in html
    assert html.count('<span class="nothumb"></span>') == 1
    # in the whole page (deferred) the inline one is inside <noscript>: the plain <img> without JavaScript, text
    # the parser does not decode with it (relief.js puts it in place after load); a linked one stays as it is
    page = inspections_fragment([made, linked, none], {"a" * 32: b"\xff\xd8jpeg"}, deferred=True)
    assert ('<a href="/inspections/' + "a" * 32 + '"><noscript class="thumb"><img class="thumb" width="96" height="96"'
            ' alt="foil-overlay.png" src="data:image/jpeg;base64,/9hqcGVn"></noscript></a>') in page
    assert page.replace('<noscript class="thumb">', "").replace("</noscript>", "") == html


def test_every_page_inlines_the_style_sheet_and_script_the_csp_allows_by_their_hashes_and_nothing_else():
    import base64
    import hashlib
    import re
    from pathlib import Path

    from server.api.middleware import CSP
    from server.ui import page

    html = page("Station", "<p>x</p>")
    styles = re.findall(r"<style>(.*?)</style>", html, flags=re.S)
    css = (Path(__file__).parents[2] / "server" / "static" / "relief.css").read_text()
    assert styles == [css] and 'rel="stylesheet"' not in html  # no round trip before the first layout
    digest = base64.b64encode(hashlib.sha256(css.encode()).digest()).decode()
    style_src = next(d for d in CSP.split("; ") if d.startswith("style-src "))
    assert style_src == f"style-src 'self' 'sha256-{digest}'"  # that text only: no 'unsafe-inline'
    scripts = re.findall(r"<script>(.*?)</script>", html, flags=re.S)
    js = (Path(__file__).parents[2] / "server" / "static" / "relief.js").read_text()
    assert scripts == [js] and "<script src" not in html  # no round trip before DOMContentLoaded either
    digest = base64.b64encode(hashlib.sha256(js.encode()).digest()).decode()
    assert next(d for d in CSP.split("; ") if d.startswith("script-src ")) == f"script-src 'self' 'sha256-{digest}'"


def test_the_list_thumbnail_and_first_preview_are_made_as_soon_as_the_views_are_written(tmp_path):
    import dataclasses

    import numpy as np

    from algorithms.encode import png
    from server import ui_thumbs
    from server.events import EventBroker, InspectionEvent
    from server.job import Artifact, Job
    from server.ui import jpegs_ahead

    class Store:
        def list(self, state, limit):
            return []

        def job_dir(self, job_id):
            return tmp_path / job_id

        def out_dir(self, job_id):
            return tmp_path / job_id / "out"

    (tmp_path / "j1" / "out").mkdir(parents=True)
    for name in ("foil-overlay.png", "sobel-l2.png"):
        (tmp_path / "j1" / "out" / name).write_bytes(png(np.full((700, 800, 3), 90, np.uint8)))
    written = tuple(Artifact(n, "image/png", 9, "e") for n in ("stack.gif", "sobel-l2.png", "foil-overlay.png"))
    job = Job(seq=1, id="j1", kind="inspection", part_id="p", profile="r", options={}, state="done", error=None,
              created_at=1.0, capture_started=None, capture_ended=None, process_started=None, finished_at=2.0,
              verdict="pass", artifacts=tuple(dataclasses.replace(a, etag=None) for a in written), metrics={})
    assert jpegs_ahead(job) == [("foil-overlay.png", 96), ("foil-overlay.png", 640)]
    broker = EventBroker()
    maker = ui_thumbs.Maker(Store(), broker, jpegs_ahead)
    try:
        broker.publish(InspectionEvent(job))  # the verdict: views listed, not written yet
        maker.wait()
        assert not (tmp_path / "j1" / "ui").exists()
        broker.publish(InspectionEvent(dataclasses.replace(job, state="processing", artifacts=written)))
        maker.wait()
        assert not (tmp_path / "j1" / "ui").exists()
        broker.publish(InspectionEvent(dataclasses.replace(job, artifacts=written)))  # written: made now
        maker.wait()
        assert sorted(p.name for p in (tmp_path / "j1" / "ui").iterdir()) == ["foil-overlay-640.jpg",
                                                                            "foil-overlay-96.jpg"]
        broker.publish(InspectionEvent(dataclasses.replace(job, id="gone", artifacts=written)))  # deleted meanwhile
        maker.wait()
        assert not (tmp_path / "gone").exists()
    finally:
        maker.close()
    (tmp_path / "j2").mkdir()
    (tmp_path / "j1" / "out").rename(tmp_path / "j2" / "out")
    stored = [dataclasses.replace(job, id="j2", artifacts=written), dataclasses.replace(job, id="j3")]
    Store.list = lambda self, state, limit: stored[:limit] if state == "done" else []
    maker = ui_thumbs.Maker(Store(), broker, jpegs_ahead, recent=20)  # a restart: the newest stored are made
    try:
        maker.wait()
        assert len(list((tmp_path / "j2" / "ui").iterdir())) == 2
        assert not (tmp_path / "j3").exists()  # views still pending: left to the request that waits for them
    finally:
        maker.close()
        broker.close()


def test_the_image_preloaded_is_the_one_the_last_part_shows():
    import re

    from server.job import Artifact
    from server.ui import last_fragment, shown_image, shown_preview

    arts = tuple(Artifact(n, "image/png", 9, "e") for n in ("stack.gif", "sobel-l2.png", "foil-overlay.png"))
    job = _inspection(artifacts=arts)
    assert shown_image(job) == f"/ui/inspections/{job.id}/view/foil-overlay.png"
    assert shown_image(job, "sobel-l2") == f"/ui/inspections/{job.id}/view/sobel-l2.png"
    assert shown_image(job, "stack") == f"/v1/inspections/{job.id}/artifacts/stack.gif"  # the GIF is itself
    assert shown_image(job, "nothing") == shown_image(job) and shown_image(None) is None
    for view in (None, "sobel-l2", "stack"):
        html = re.sub(r"(?s)<template.*?</template>", "", last_fragment(job, None, view))  # what is fetched
        assert html.count("<img ") == 1 and f'src="{shown_image(job, view)}"' in html
    # the shown view's made preview goes inline (no request at all); the others stay links, inert until chosen
    assert shown_preview(job) == "foil-overlay.png" and shown_preview(job, "sobel-l2") == "sobel-l2.png"
    assert shown_preview(job, "stack") is None and shown_preview(None) is None  # the GIF is shown as itself
    html = last_fragment(job, None, "sobel-l2", preview=b"\xff\xd8jpeg")
    shown = re.sub(r"(?s)<template.*?</template>", "", html)
    assert shown.count("<img ") == 1 and 'src="data:image/jpeg;base64,/9hqcGVn"' in shown
    assert f'data-full="/v1/inspections/{job.id}/artifacts/sobel-l2.png"' in shown  # a zoom loads the stored PNG
    assert f'src="/ui/inspections/{job.id}/view/foil-overlay.png"' in html and html.count("data:") == 1


def test_the_recent_list_decodes_an_inspection_again_only_when_its_summary_changed():
    import dataclasses

    from server.api.routes import ui as routes
    from server.job import Artifact

    from server.job import Job
    from server.models import InspectionPublic

    job = Job(seq=1, id="j1", kind="inspection", part_id="p", profile="r", options={}, state="done", error=None,
              created_at=1.0, capture_started=None, capture_ended=None, process_started=None, finished_at=2.0,
              verdict="pass", artifacts=(Artifact("foil-overlay.png", "image/png", 9, "e"),),
              metrics={"reasons": []})

    class Store:
        rows, gets = [job], []

        def summaries(self, limit):
            return [(dataclasses.replace(j, options={}, metrics={}, artifacts=()), len(j.artifacts))
                    for j in self.rows[:limit]]

        def get(self, job_id):
            self.gets.append(job_id)
            return next((j for j in self.rows if j.id == job_id), None)

    daemon = type("D", (), {"store": Store()})()
    first = routes._recent(daemon)
    assert [j.id for j in first] == ["j1"] and first[0].artifacts[0].name == "foil-overlay.png"
    assert first[0].metrics == {"reasons": []} and daemon.store.gets == ["j1"]
    assert routes._recent(daemon)[0] is first[0] and daemon.store.gets == ["j1"]  # same summary: not decoded again
    Store.rows = [dataclasses.replace(job, verdict="fail", metrics={"reasons": ["dent"]})]
    again = routes._recent(daemon)  # the part re-judged: decoded again
    assert again[0].metrics["reasons"] == ["dent"] and daemon.store.gets == ["j1", "j1"]
    Store.rows = [dataclasses.replace(job, id="j2"), Store.rows[0]]
    assert [j.id for j in routes._recent(daemon)] == ["j2", "j1"] and daemon.store.gets == ["j1", "j1", "j2"]
    assert all(isinstance(j, InspectionPublic) for j in again)


def test_the_list_is_rendered_again_only_when_a_row_or_its_thumbnail_changes(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from server import ui_thumbs
    from server.api.routes import ui as routes

    class Store:
        def job_dir(self, job_id):
            return tmp_path / job_id

        def out_dir(self, job_id):
            return tmp_path / job_id / "out"

    store, made, looked = Store(), {}, []
    daemon = SimpleNamespace(store=store)
    jobs = [_inspection(id=c * 32, options={"methods": ["l2"]}) for c in "ab"]  # thumbnail view: normal-l2.png
    routes._decoded[store] = {j.id: (("done", "fail", None, 104.5, 5), j) for j in jobs}  # as _recent read them

    def stored(job_dir, view, px):
        looked.append(job_dir.name)
        return made.get(job_dir.name)

    monkeypatch.setattr(ui_thumbs, "stored", stored)
    first = routes._inspections(daemon, jobs, deferred=True)
    assert looked == [jobs[0].id, jobs[1].id] and "data:" not in first  # none made yet: both linked
    assert routes._inspections(daemon, jobs, deferred=True) == first and len(looked) == 4  # not made: looked again
    made[jobs[1].id] = b"\xff\xd8jpeg"
    second = routes._inspections(daemon, jobs, deferred=True)
    assert second.count('src="data:image/jpeg;base64,/9hqcGVn"') == 1 and len(looked) == 6
    assert routes._inspections(daemon, jobs, deferred=True) is second and looked[6:] == [jobs[0].id]  # kept
    assert routes._inspections(daemon, jobs) == second.replace('<noscript class="thumb">', "").replace(
        "</noscript>", "")  # the fragment: plain <img>s
    routes._decoded[store][jobs[1].id] = (("done", "fail", None, 200.0, 5), jobs[1])  # reprocessed: looked again
    del made[jobs[1].id]
    assert "data:" not in routes._inspections(daemon, jobs, deferred=True) and looked[-1] == jobs[1].id
