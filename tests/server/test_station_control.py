"""Station control over real HTTP: calibration (chrome on scanner4, flat-field on ring24), light tests on quad4.

The stations are the simulated profiles (simulated LED controller + simulated
camera, which shows the calibration target the capture asks for), with
``[simulation]`` deviations from the nominal geometry so the calibrations
have something to find.
"""

from __future__ import annotations

import json
import queue
import threading
import time

import numpy as np
import pytest

from algorithms.calibrate import angular_errors_deg
from algorithms.lights import load_lights_txt
from bench._daemon import small_profile
from drivers.lights.simulated import SimulatedLightController
from server.calibration import CalibrationStore
from server.profiles import load_profile
from server.station_factory import build_rig
from tests.server.conftest import LiveServer

#: where scanner4's simulated lights really are: lights 0 and 3 off their nominal direction
TRUE_DIRECTIONS = [[0.82, 0.1, 0.56], [0.0, 0.866, 0.5], [-0.866, 0.0, 0.5], [0.1, -0.85, 0.52]]
#: ring24's simulated LEDs: every third one at 75 %
LED_GAINS = [0.75 if i % 3 == 0 else 1.0 for i in range(24)]


def _drain(events: queue.Queue, until: float = 0.5) -> list:
    out = []
    try:
        while True:
            out.append(events.get(timeout=until))
    except queue.Empty:
        return out


@pytest.fixture(scope="module")
def scanner(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scanner4")
    prof = small_profile(tmp, "scanner4-test", base="scanner4-simulated", size=160,
                         simulation={"directions": TRUE_DIRECTIONS})
    with LiveServer(tmp / "data", profile=str(prof), workers=1) as srv:
        yield srv


def test_no_calibration_is_404_and_bad_bodies_are_422(scanner):
    r = scanner.client.get("/v1/station/calibration")
    assert r.status_code == 404 and "no stored calibration" in r.json()["detail"]
    assert scanner.anon.post("/v1/station/calibrate", json={"kind": "chrome"}).status_code == 401
    for body in ({}, {"kind": "chrome-sphere"}, {"kind": "chrome", "threshold": 1.5}, {"kind": "flat-field", "grid": 2},
                 {"kind": "chrome", "colour": "red"}):
        r = scanner.client.post("/v1/station/calibrate", json=body)
        assert r.status_code == 422 and r.json()["error"] == "invalid_request", body


def test_chrome_calibration_finds_the_true_lights_and_inspections_use_them(scanner):
    events = scanner.events()
    assert events.get(timeout=10)[0] == "station"
    r = scanner.client.post("/v1/station/calibrate", json={"kind": "chrome"}, timeout=120)
    assert r.status_code == 200, r.text
    cal = r.json()
    assert cal["kind"] == "chrome" and cal["version"] == 1 and cal["profile"] == "scanner4-test"
    chrome = cal["chrome"]
    found = np.array(chrome["directions"])
    assert angular_errors_deg(found, TRUE_DIRECTIONS).max() < 3.0
    nominal = load_profile("scanner4-simulated").geometry.light_model().directions
    truth_vs_nominal = angular_errors_deg(TRUE_DIRECTIONS, nominal)
    assert chrome["nominal_difference_deg"] == pytest.approx(truth_vs_nominal, abs=1.0)
    assert chrome["sphere_radius_px"] == pytest.approx(0.4 * 160, abs=1.5)
    assert chrome["sphere_centre_px"] == pytest.approx([79.5, 79.5], abs=1.0)
    states = [d["state"] for n, d in _drain(events) if n == "station"]
    assert "calibrating" in states and states[-1] != "calibrating"

    stored = scanner.client.get("/v1/station/calibration").json()
    assert stored["chrome"]["version"] == 1 and stored["flat_field"] is None
    assert (scanner.daemon.settings.data_dir / "calibration" / "scanner4-test" / "0001-chrome.json").is_file()

    job = scanner.wait(scanner.client.post("/v1/inspections", json={"part_id": "after-chrome"}).json()["id"])
    assert job["state"] == "done", job["error"]
    assert job["metrics"]["calibration"]["chrome"]["version"] == 1
    report = scanner.client.get(f"{job['links']['self']}/artifacts/report.json").json()
    assert report["calibration"] == {"chrome": {"version": 1, "created_at": cal["created_at"]}, "flat-field": None}
    assert scanner.daemon.jobs.archived(job["id"])  # the capture's archive is written after the verdict
    used = load_lights_txt(scanner.daemon.store.frames_dir(job["id"]) / "lights.txt")
    assert angular_errors_deg(used.directions, found).max() < 1e-3


def test_a_second_calibration_while_one_is_queued_is_409(scanner):
    # a station command blocks the station thread until released; the first calibration queues behind it
    station = scanner.daemon.rig
    running, release = threading.Event(), threading.Event()
    hold = threading.Thread(target=station.call, args=(lambda rig: running.set() or release.wait(120),),
                            kwargs={"timeout": 150})
    hold.start()
    assert running.wait(60)
    first: list = []
    t = threading.Thread(target=lambda: first.append(
        scanner.client.post("/v1/station/calibrate", json={"kind": "flat-field"}, timeout=120)))
    t.start()
    deadline = time.monotonic() + 60
    while not station._cal_pending:  # the first request has been accepted and waits for the station thread
        assert time.monotonic() < deadline and t.is_alive(), "the first calibration never queued"
        time.sleep(0.01)
    second = scanner.client.post("/v1/station/calibrate", json={"kind": "chrome"})
    release.set()
    t.join(120)
    hold.join(30)
    assert second.status_code == 409 and second.json()["error"] == "calibration_running"
    assert first[0].status_code == 200, first[0].text
    ff = first[0].json()
    assert ff["kind"] == "flat-field" and ff["version"] == 2 and ff["flat_field"]["lights_from"] == "chrome v1"


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ring24")
    prof = small_profile(tmp, "ring24-cal", size=64, simulation={"light_gains": LED_GAINS})
    with LiveServer(tmp / "data", profile=str(prof), workers=1) as srv:
        yield srv


def test_flat_field_measures_led_gains_and_corrects_the_next_inspection(ring):
    r = ring.client.post("/v1/station/calibrate", json={"kind": "chrome"})
    assert r.status_code == 422 and "near-field" in r.json()["detail"]
    r = ring.client.post("/v1/station/calibrate", json={"kind": "flat-field", "grid": 16}, timeout=120)
    assert r.status_code == 200, r.text
    ff = r.json()["flat_field"]
    rel = np.array(ff["relative_intensity"])
    assert rel / np.median(rel) == pytest.approx(np.array(LED_GAINS), abs=0.02)
    assert ff["grid"] == [16, 16] and ff["lights_from"] == "profile" and len(ff["p05"]) == 24

    job = ring.wait(ring.client.post("/v1/inspections", json={"part_id": "after-flat"}).json()["id"])
    assert job["state"] == "done", job["error"]
    report = ring.client.get(f"{job['links']['self']}/artifacts/report.json").json()
    assert report["calibration"]["flat-field"]["version"] == 1 and report["calibration"]["chrome"] is None
    assert ring.daemon.jobs.archived(job["id"])  # the capture's archive is written after the verdict
    meta = json.loads((ring.daemon.store.frames_dir(job["id"]) / "meta.json").read_text())
    assert meta["flat_field"]["grid"] == [16, 16]

    # stored, and what a restarted daemon loads
    cal = CalibrationStore(ring.daemon.settings.data_dir, "ring24-cal").active()
    assert cal.flat.gains.shape == (24, 16, 16) and cal.flat.shape == (64, 64) and cal.lights is None


class _SpyController(SimulatedLightController):
    """The simulated controller, recording which channel each exclusive set lit (a spy, not a mock)."""

    def __init__(self):
        super().__init__()
        self.lit: list[tuple[int, float]] = []

    def set_exclusive(self, channel, level=1.0):
        super().set_exclusive(channel, level)
        self.lit.append((channel, level))


def test_light_test_by_capture_index_or_controller_channel_on_quad4(tmp_path):
    spy = _SpyController()
    prof = small_profile(tmp_path, "quad4-test", base="quad4-simulated", size=32)
    with LiveServer(tmp_path / "data", profile=str(prof), workers=1,
                    rig_factory=lambda p: build_rig(p, lights=spy)) as srv:
        post = lambda body: srv.client.post("/v1/station/lights", json=body)  # noqa: E731
        r = post({"light": 2, "level": 102, "duration_s": 0.01})
        assert r.status_code == 200, r.text
        assert r.json() == {"light": 2, "channel": 26, "level": 102, "duration_s": 0.01}
        assert spy.lit[-1] == (26, pytest.approx(102 / 255)) and not any(spy.state())
        assert post({"channel": 25, "duration_s": 0.01}).json()["light"] == 1
        r = post({"channel": 3, "duration_s": 0.01})  # a ring channel quad4 does not use
        assert r.status_code == 200 and r.json()["light"] is None and spy.lit[-1][0] == 3
        for body, words in (({"light": 4}, "4 lights (0..3)"), ({"channel": 40}, "channel must be 0..27"),
                            ({"light": 1, "channel": 25}, "exactly one"), ({}, "exactly one"),
                            ({"light": -1}, "light"), ({"light": True}, "light"), ({"channel": "3"}, "channel"),
                            ({"light": 1e30}, "light")):
            r = post(body)
            assert r.status_code == 422 and words in r.json()["detail"], (body, r.text)
        spec = srv.anon.get("/openapi.json").json()
        light_doc = spec["components"]["schemas"]["LightTest"]["properties"]["light"]["description"]
        assert "capture order" in light_doc and "lights.channels" in light_doc
        assert "/v1/station/calibrate" in spec["paths"] and "/v1/station/calibration" in spec["paths"]
