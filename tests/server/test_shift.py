"""The shift counters (persisted, counted once, reset) and the shift panel's SVG trend charts."""

from __future__ import annotations

import time

import pytest

from server.events import EventBroker, InspectionEvent, ShiftEvent
from server.job import Job
from server.shift import Part, Shift
from server.ui_shift import Trend, chart_svg, parts_per_minute, shift_fragment, trends


def _job(n: int, state="done", verdict="pass", kind="inspection", mis=0.05, valid=0.95, finished=None) -> Job:
    metrics = {"foil_misalignment_mm": mis, "valid_fraction": valid, "timings": {"pipeline": 0.5 + n / 100},
               "checks": [{"rule": "max_foil_misalignment_mm", "value": mis, "limit": 0.2},
                          {"rule": "min_valid_fraction", "value": valid, "limit": 0.9}]}
    t = time.time() if finished is None else finished
    return Job(seq=n, id=f"{n:032x}", kind=kind, part_id=f"p{n}", profile=None, options={}, state=state, error=None,
               created_at=t - 2, process_started=t - 1, finished_at=t, verdict=verdict if state == "done" else None,
               metrics=metrics)


def test_counts_finished_inspections_once_and_keeps_them_across_a_restart(tmp_path):
    broker = EventBroker()
    seen = []
    broker.listen(seen.append)
    shift = Shift(tmp_path, broker)
    for job in (_job(1), _job(2, verdict="fail"), _job(3, state="failed"), _job(4, verdict=None),
                _job(5, kind="analysis"), _job(6, state="processing"), _job(1)):  # job 1 twice: counted once
        broker.publish(InspectionEvent(job))
    snap = shift.snapshot()
    assert snap["counts"] == {"pass": 1, "fail": 1, "no_verdict": 1, "error": 1}
    assert snap["parts"] == 4 and snap["yield"] == pytest.approx(0.25)
    shift.close()
    again = Shift(tmp_path, EventBroker())  # a daemon restart on the same data folder
    assert again.snapshot() == snap
    again.broker.publish(InspectionEvent(_job(1)))  # the recovered part finishing again is not a new part
    assert again.snapshot()["parts"] == 4
    started = again.reset()["started_at"]
    assert again.snapshot()["parts"] == 0 and again.snapshot()["yield"] is None
    assert started >= snap["started_at"]
    assert Shift(tmp_path, EventBroker()).snapshot()["started_at"] == started
    again.broker.publish(InspectionEvent(_job(9, finished=started - 100)))  # finished before this shift
    assert again.snapshot()["parts"] == 0
    assert not any(isinstance(e, ShiftEvent) for e in seen)  # the reset was published on the second broker only


def test_an_unreadable_shift_file_starts_a_new_shift(tmp_path):
    (tmp_path / "shift.json").write_text("{not json")
    assert Shift(tmp_path, EventBroker()).snapshot()["parts"] == 0


def test_the_trail_starts_from_the_store_history_and_follows_the_events(tmp_path):
    broker = EventBroker()
    history = [_job(3, mis=0.3), _job(2, kind="analysis"), _job(1, mis=None, valid=0.8)]  # newest first
    shift = Shift(tmp_path, broker, history=lambda: history)
    assert [p.id for p in shift.recent()] == [_job(1).id, _job(3).id]  # inspections only, oldest first
    broker.publish(InspectionEvent(_job(4, state="failed")))
    broker.publish(InspectionEvent(_job(4, state="failed")))  # once
    broker.publish(InspectionEvent(_job(5, state="processing")))  # not finished
    assert [p.id for p in shift.recent()][-1] == _job(4).id and len(shift.recent()) == 3


def test_trends_are_oldest_first_with_the_newest_limits():
    parts = [Part.of(_job(1, mis=None, valid=0.8)), Part.of(_job(3, mis=0.3))]
    mis, proc, valid = trends(parts)
    assert mis.values == (None, 0.3) and mis.limit == 0.2 and mis.limit_is_max
    assert proc.values == (0.51, 0.53) and proc.limit is None
    assert valid.values == (80.0, 95.0) and valid.limit == 90.0 and not valid.limit_is_max
    assert mis.beyond(0.3) and not mis.beyond(0.1) and valid.beyond(80.0) and not valid.beyond(95.0)


def test_chart_draws_the_limit_line_in_words_and_crosses_for_points_beyond_it():
    svg = chart_svg(Trend("misalignment", "foil misalignment", "mm", (0.05, 0.1, 0.3, None, 0.12), 0.2))
    assert svg.startswith('<svg class="chart" viewBox="0 0 480 200"')
    assert 'class="limit"' in svg and "limit max 0.2 mm" in svg
    assert svg.count('class="over"') == 1 and svg.count('class="pt"') == 3
    assert "last 5 parts, 0.12 mm latest" in svg
    assert "not measured yet</text>" in chart_svg(Trend("x", "x", "mm", (None, None)))
    assert "not measured yet (limit min 90 %)" in chart_svg(Trend("v", "v", "%", (None,), 90.0, False))


def test_parts_per_minute_over_the_last_five_minutes():
    now = 10_000.0
    jobs = [Part.of(_job(i, finished=now - 30 * i)) for i in range(20)]  # one every 30 s
    assert parts_per_minute(jobs, started_at=0.0, now=now) == pytest.approx(2.2)  # 11 in 300 s (0..300 s ago)
    assert parts_per_minute(jobs, started_at=now - 60, now=now) == pytest.approx(3.0)  # 3 in the shift's 60 s
    assert parts_per_minute(jobs, started_at=now - 5, now=now) is None


def test_shift_panel_says_counts_yield_and_rate_in_words_and_has_a_token_form():
    snap = {"started_at": time.time() - 120, "counts": {"pass": 7, "fail": 2, "no_verdict": 0, "error": 1},
            "parts": 10, "yield": 0.7}
    html = shift_fragment(snap, [Part.of(_job(1, mis=0.4)), Part.of(_job(2))])
    assert '<span class="n">7</span> <span class="w">PASS</span>' in html
    assert '<span class="n">2</span> <span class="w">FAIL</span>' in html and "70.0 %" in html
    assert "parts/min" in html and "10 parts" in html
    assert html.count("<svg") == 3 and "1 over the limit" in html
    assert 'action="/ui/shift/reset"' in html and 'type="password" name="token"' in html


def test_reset_over_http_is_a_write_and_the_form_needs_the_token(tmp_path):
    from tests.server.conftest import TOKEN, LiveServer

    from bench._daemon import small_profile

    with LiveServer(tmp_path / "data", profile=str(small_profile(tmp_path, size=32)), workers=1) as srv:
        assert srv.anon.get("/v1/shift").json()["parts"] == 0
        assert srv.anon.post("/v1/shift/reset").status_code == 401
        assert srv.anon.post("/v1/shift/reset", headers={"Authorization": "Bearer nope"}).status_code == 403
        before = srv.client.get("/v1/shift").json()["started_at"]
        time.sleep(0.01)
        assert srv.client.post("/v1/shift/reset").json()["started_at"] > before
        assert srv.anon.post("/ui/shift/reset", data={"token": "nope"}).status_code == 403
        r = srv.anon.post("/ui/shift/reset", data={"token": TOKEN})
        assert r.status_code == 303 and r.headers["location"] == "/"
        assert (tmp_path / "data" / "shift.json").is_file()
        page = srv.anon.get("/").text
        assert '<div id="shift"><section class="shift">' in page
