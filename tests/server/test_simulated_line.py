"""A simulated line with a seeded mix of bad parts, end to end: capture, processing, verdict, ground truth.

One daemon (128 x 128 simulated ring24, one worker, L2 + foil per request) whose profile injects
``[simulation.defects]`` with seed 29: its first 8 parts are, in order, foil shifted, foil missing, foil
shifted, foil partly cut, good, skewed, skewed, dented. Each inspection's metrics carry what was injected
(``simulated_part``), and the verdict must match it (the dent fails on ``max_dent_depth_mm``).
"""

from __future__ import annotations

import pytest

from bench._daemon import small_profile
from tests.server.conftest import LiveServer

MIX = {"seed": 29, "foil_shift": 0.15, "foil_missing": 0.12, "foil_partial": 0.15, "dent": 0.12, "skew": 0.15}
KINDS = ["foil_shift", "foil_missing", "foil_shift", "foil_partial", "good", "skew", "skew", "dent"]


@pytest.fixture(scope="module")
def line(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("line")
    path = small_profile(tmp, size=128, defects=MIX)
    with LiveServer(tmp / "data", profile=str(path), workers=1) as srv:
        ids = []
        for i in range(len(KINDS)):
            r = srv.client.post("/v1/inspections", json={"part_id": f"line-{i}", "methods": ["l2"], "foil": True})
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        srv.jobs = [srv.wait(job_id) for job_id in ids]
        yield srv


def test_the_seeded_mix_is_the_same_line_every_time(line):
    truth = [job["metrics"]["simulated_part"] for job in line.jobs]
    assert [t["part"] for t in truth] == list(range(len(KINDS)))  # one part per capture, in order
    assert [t["kind"] for t in truth] == KINDS
    assert all(t["seed"] == MIX["seed"] for t in truth)


def test_verdicts_match_the_injected_defects(line):
    for job in line.jobs:
        assert job["state"] == "done", job["error"]
        truth, m = job["metrics"]["simulated_part"], job["metrics"]
        kind, reasons = truth["kind"], " | ".join(m["reasons"])
        if kind == "foil_shift":  # shifted 0.5-1.0 mm past the 0.2 mm limit
            assert 0.5 <= truth["shift_mm"] <= 1.0
            assert job["verdict"] == "fail" and "foil misaligned" in reasons, (truth, reasons)
            assert m["foil_misalignment_mm"] == pytest.approx(truth["shift_mm"], abs=0.25)
        elif kind == "foil_missing":
            assert job["verdict"] == "fail" and ("foil uncertain" in reasons or "foil covers" in reasons), reasons
        elif kind == "foil_partial":
            assert job["verdict"] == "fail" and "foil covers" in reasons, (truth, reasons)
            assert m["foil_coverage"] < 0.085
        elif kind in ("good", "skew"):  # a rotated carton is still a good part
            assert job["verdict"] == "pass", (truth, reasons)
            assert m["foil_misalignment_mm"] < 0.2 and 0.085 <= m["foil_coverage"] <= 0.125
            assert 0 <= m["dent_depth_mm"] <= 0.05  # the embossing was measured, and is not dented
        else:  # a 0.1-0.2 mm dent in the embossing: fails on the dent rule, found where it was pressed
            assert 0.1 <= truth["dent"]["depth_mm"] <= 0.2 and truth["dent"]["radius_mm"] > 0
            assert job["verdict"] == "fail" and reasons.startswith("dent ") and "deep in the embossing" in reasons
            assert m["dent_depth_mm"] > 0.05 and m["checks"][-1]["rule"] == "max_dent_depth_mm"
            report = line.client.get(f"/v1/inspections/{job['id']}/artifacts/report.json").json()
            d = report["dent"]
            assert abs(d["x_mm"] - truth["dent"]["x_mm"]) < 1.0 and abs(d["y_mm"] - truth["dent"]["y_mm"]) < 1.0


def test_the_truth_is_in_the_report_too(line):
    for job in line.jobs[:2]:
        report = line.client.get(f"/v1/inspections/{job['id']}/artifacts/report.json").json()
        assert report["simulated_part"] == job["metrics"]["simulated_part"]
