"""Hardware inspections over real HTTP on the simulated ring24 station (simulated lights + camera)."""

from __future__ import annotations

import threading
import time

import httpx
import pytest

from tests.server.conftest import TOKEN, LiveServer
from bench._daemon import small_profile

TYPES = {".png": "image/png", ".tif": "image/tiff", ".npy": "application/x-npy", ".gif": "image/gif", ".json": "application/json"}


@pytest.fixture(scope="module")
def carton(live):
    r = live.client.post("/v1/inspections", json={"part_id": "carton-1", "foil": True})
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == body["links"]["self"]
    assert body["links"]["artifacts"] == body["links"]["self"] + "/artifacts"
    return live.wait(body["id"])


def test_inspection_is_captured_processed_and_judged(live, carton):
    job = carton
    assert job["state"] == "done", job["error"]
    assert job["kind"] == "inspection" and job["profile"] == "ring24-test"
    t = job["timings"]
    assert all(t[k] is not None and t[k] >= 0 for k in ("queue_s", "capture_s", "process_s", "total_s"))
    assert t["total_s"] >= t["capture_s"] + t["process_s"] - 1e-6
    assert job["verdict"] in ("pass", "fail")
    m = job["metrics"]
    assert m["foil_misalignment_mm"] is not None and m["valid_fraction"] is not None
    assert {c["rule"] for c in m["checks"]} >= {"max_foil_misalignment_mm", "min_valid_fraction"}
    assert (job["verdict"] == "fail") == bool(m["reasons"])


def test_every_artifact_is_served_with_its_media_type(live, carton):
    names = {a["name"] for a in carton["artifacts"]}
    for n in ("normal-auto.png", "normal-auto.npy", "sobel-auto.png", "albedo.png", "depth-auto.png", "depth-auto.npy",
              "foil-mask.png", "foil-overlay.png", "stack.gif", "report.json"):
        assert n in names, n
    frames = sorted(n for n in names if n.startswith("frames/"))
    # captured frames are exposure-rescaled and calibrated: kept exactly, as float32 TIFF (issue #11)
    assert frames == [f"frames/{i:02d}.tif" for i in range(24)]
    pending = [a for a in carton["artifacts"] if a["bytes"] is None]
    assert not any(a["name"].startswith("frames/") for a in pending)  # the archive's sizes are known at done
    if pending:  # a station capture is done at its verdict, its views listed unwritten: a GET waits for them
        assert live.client.get(pending[0]["href"]).status_code == 200
    job = live.client.get(carton["links"]["self"]).json()
    assert [a["name"] for a in job["artifacts"]] == [a["name"] for a in carton["artifacts"]]  # the same list
    for a in job["artifacts"]:
        r = live.client.get(a["href"])
        assert r.status_code == 200
        assert r.headers["content-type"].split(";")[0] == TYPES[a["name"][a["name"].rfind("."):]] == a["media_type"]
        assert int(r.headers["content-length"]) == a["bytes"]
    report = live.client.get(f"{carton['links']['self']}/artifacts/report.json").json()
    assert report["inputs"]["frames"] == 24 and report["foil"]["misalignment"]["magnitude_mm"] >= 0


def test_list_filters(live, carton):
    r = live.client.get("/v1/inspections", params={"part_id": "carton-1", "state": "done"})
    assert [j["id"] for j in r.json()["items"]] == [carton["id"]]
    assert live.client.get("/v1/inspections", params={"part_id": "never"}).json()["items"] == []


def test_idempotency_key(live):
    h = {"Idempotency-Key": "plc-retry-77"}
    a = live.client.post("/v1/inspections", json={"part_id": "idem-1"}, headers=h)
    b = live.client.post("/v1/inspections", json={"part_id": "idem-1"}, headers=h)
    assert a.status_code == b.status_code == 202 and a.json()["id"] == b.json()["id"]
    c = live.client.post("/v1/inspections", json={"part_id": "idem-2"}, headers=h)
    assert c.status_code == 409 and c.json()["error"] == "idempotency_conflict"
    live.wait(a.json()["id"])
    assert len(live.client.get("/v1/inspections", params={"part_id": "idem-1"}).json()["items"]) == 1


def test_cancel_then_delete(live):
    ids = [live.client.post("/v1/inspections", json={"part_id": f"cancel-{i}"}).json()["id"] for i in range(3)]
    last = ids[-1]  # behind two others: still queued
    r = live.client.delete(f"/v1/inspections/{last}")
    assert r.status_code == 202 and r.json()["state"] == "cancelled"
    assert live.client.get(f"/v1/inspections/{last}").json()["state"] == "cancelled"
    assert live.client.delete(f"/v1/inspections/{last}").status_code == 204
    assert live.client.get(f"/v1/inspections/{last}").status_code == 404
    assert not live.daemon.store.job_dir(last).exists()
    for i in ids[:2]:
        assert live.wait(i)["state"] in ("done", "cancelled")


def test_station_resource_and_readiness(live):
    st = live.client.get("/v1/station").json()
    assert st["profile"] == "ring24-test" and st["state"] in ("idle", "capturing", "processing")
    kinds = {d["kind"]: d for d in st["devices"]}
    assert set(kinds) == {"lights", "imager"} and all(d["healthy"] for d in kinds.values())
    assert st["workers"] == 1 and st["queue_size"] == 16 and st["versions"]["relief"]
    r = live.anon.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] is True and "error" not in r.json()


def test_light_test_runs_on_the_station(live):
    r = live.client.post("/v1/station/lights", json={"channel": 3, "level": 128, "duration_s": 0.05})
    assert r.status_code == 200, r.text
    assert r.json() == {"light": 3, "channel": 3, "level": 128, "duration_s": 0.05}  # ring24: light i = channel i
    assert live.client.post("/v1/station/lights", json={"channel": 3, "level": 999}).status_code == 422


def test_metrics_count_finished_inspections(live, carton):
    text = live.anon.get("/metrics").text
    assert 'relief_inspections{state="done"}' in text
    assert 'relief_stage_seconds_count{stage="capture"}' in text
    assert 'relief_inspections_finished_total{state="done"' in text


def test_events_stream_inspection_changes(live):
    events = live.events()
    name, data = events.get(timeout=60)
    assert name == "station" and "state" in data
    job_id = live.client.post("/v1/inspections", json={"part_id": "sse-1"}).json()["id"]
    seen = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        name, data = events.get(timeout=120)
        if name == "inspection" and data["id"] == job_id:
            seen.append(data["state"])
            if data["state"] in ("done", "failed"):
                break
    assert seen[0] == "queued" and seen[-1] == "done"
    assert "capturing" in seen and "processing" in seen


def test_full_queue_is_429_with_retry_after(tmp_path):
    prof = small_profile(tmp_path, "ring24-q2", queue_size=2)
    with LiveServer(tmp_path / "data", profile=str(prof), workers=1) as srv:
        # hold the station thread so nothing leaves the queue, however fast a capture is on this machine
        running, release = threading.Event(), threading.Event()
        hold = threading.Thread(target=srv.daemon.rig.call,
                                args=(lambda rig: running.set() or release.wait(60),), kwargs={"timeout": 90})
        hold.start()
        assert running.wait(60)
        codes, retry = [], None
        try:
            for i in range(4):
                r = srv.client.post("/v1/inspections", json={"part_id": f"q-{i}"})
                codes.append(r.status_code)
                if r.status_code == 429:
                    retry = r.headers["retry-after"]
                    assert r.json()["error"] == "queue_full"
        finally:
            release.set()
            hold.join(30)
        assert codes == [202, 202, 429, 429]
        assert retry is not None and int(retry) >= 1


def test_faulted_station_is_503_with_reason(tmp_path):
    prof = small_profile(tmp_path, "ring24-broken", lights_port="/dev/relief-no-such-port")
    with LiveServer(tmp_path / "data", profile=str(prof), workers=1) as srv:
        deadline = time.monotonic() + 30
        while srv.client.get("/v1/station").json()["state"] != "fault":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        st = srv.client.get("/v1/station").json()
        assert "relief-no-such-port" in st["reason"]
        r = srv.client.post("/v1/inspections", json={"part_id": "x"})
        assert r.status_code == 503 and r.json()["error"] == "station_fault"
        assert "relief-no-such-port" in r.json()["detail"]
        ready = srv.anon.get("/readyz")
        assert ready.status_code == 503 and ready.json()["error"] == "not_ready"
        assert "devices" in ready.json()["detail"] and "relief-no-such-port" in ready.json()["detail"]
        assert ready.json()["ready"] is False and ready.json()["checks"]["devices"] is False
        assert srv.client.post("/v1/station/lights", json={"channel": 0}).status_code == 503
        r = srv.client.post("/v1/station/calibrate", json={"kind": "flat-field"})
        assert r.status_code == 503 and r.json()["error"] == "station_fault" and "relief-no-such-port" in r.json()["detail"]


def test_protected_reads(tmp_path):
    with LiveServer(tmp_path / "data", profile=str(small_profile(tmp_path)), workers=1, open_reads=False) as srv:
        assert srv.anon.get("/v1/station").status_code == 401
        assert srv.anon.get("/").status_code == 401
        assert srv.anon.get("/v1/station", headers={"Authorization": "Bearer not-the-token"}).status_code == 403
        assert srv.client.get("/v1/station").status_code == 200
        login = srv.anon.get("/login", params={"token": TOKEN}, follow_redirects=False)
        assert login.status_code == 303
        with httpx.Client(base_url=srv.url, cookies={"relief_token": login.cookies["relief_token"]}) as browser:
            assert browser.get("/").status_code == 200
        assert srv.anon.get("/healthz").status_code == 200


def _capture_start(j):
    return j["created_at"] + j["timings"]["queue_s"]


def _finish(j):
    return j["created_at"] + j["timings"]["total_s"]


def test_capture_of_next_part_overlaps_processing(live):
    ids = [live.client.post("/v1/inspections", json={"part_id": f"pipe-{i}"}).json()["id"] for i in range(2)]
    a, b = (live.wait(i) for i in ids)
    assert a["state"] == b["state"] == "done"
    assert _capture_start(b) < _finish(a)  # part 2 was being captured while part 1 was processed


def test_without_pipelining_parts_go_one_at_a_time(tmp_path):
    with LiveServer(tmp_path / "data", profile=str(small_profile(tmp_path)), workers=1, pipelined=False) as srv:
        ids = [srv.client.post("/v1/inspections", json={"part_id": f"seq-{i}"}).json()["id"] for i in range(2)]
        a, b = (srv.wait(i) for i in ids)
        assert a["state"] == b["state"] == "done"
        assert _capture_start(b) >= _finish(a) - 1e-3
        assert srv.client.get("/v1/station").json()["pipelined"] is False


def test_unplugged_lights_fault_the_station_until_replugged(tmp_path):
    """The real serial light driver over the simulated board, whose cable the test pulls."""
    from drivers.lights.simulated import SimulatedDevice, SimulatedLightController
    from server.station_factory import build_rig

    board = SimulatedDevice()
    factory = lambda profile: build_rig(profile, lights=SimulatedLightController(sim=board))  # noqa: E731
    with LiveServer(tmp_path / "data", profile=str(small_profile(tmp_path)), workers=1, rig_factory=factory) as srv:
        st = srv.daemon.rig
        st.poll_s = st.reopen_s = 0.1
        assert srv.wait(srv.client.post("/v1/inspections", json={"part_id": "before"}).json()["id"])["state"] == "done"
        board.unplug()
        deadline = time.monotonic() + 30
        while srv.client.get("/v1/station").json()["state"] != "fault":
            assert time.monotonic() < deadline, "unplug not noticed"
            time.sleep(0.05)
        station = srv.client.get("/v1/station").json()
        assert station["reason"].startswith("lights") and not station["devices"][0]["healthy"]
        r = srv.client.post("/v1/inspections", json={"part_id": "during"})
        assert r.status_code == 503 and r.json()["detail"].startswith("station faulted")
        assert 'relief_device_errors_total{kind="lights"} 1.0' in srv.anon.get("/metrics").text
        board.replug()
        while srv.client.get("/v1/station").json()["state"] == "fault":
            assert time.monotonic() < deadline + 30, "replug not noticed"
            time.sleep(0.05)
        assert srv.anon.get("/readyz").status_code == 200
        after = srv.client.post("/v1/inspections", json={"part_id": "after"})
        assert after.status_code == 202 and srv.wait(after.json()["id"])["state"] == "done"
