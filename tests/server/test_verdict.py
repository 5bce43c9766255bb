"""Verdict rules from the profile's [verdict] table applied to pipeline reports."""

from __future__ import annotations

from server.profiles import VerdictConfig
from server.verdict import evaluate


def _report(mis=None, area=None, valid=950, mask=1000):
    r = {"method": "l2", "inputs": {"mask_pixels": mask}, "stats": {"l2": {"valid_pixels": valid}}}
    if mis is not None:
        r["foil"] = {"area_px": 100, "area_mm2": area,
                     "misalignment": {"dx_mm": mis, "dy_mm": 0.0, "magnitude_mm": mis, "angle_deg": 0.0}}
    return r


def test_pass_when_every_rule_holds():
    v, m = evaluate(_report(mis=0.05, area=120.0), VerdictConfig(max_foil_misalignment_mm=0.2,
                                                                   foil_area_mm2=[100, 150], min_valid_fraction=0.9))
    assert v == "pass" and m["reasons"] == []
    assert {c["rule"] for c in m["checks"] if c["ok"]} == {"max_foil_misalignment_mm", "foil_area_mm2",
                                                           "min_valid_fraction"}
    assert m["valid_fraction"] == 0.95 and m["foil_misalignment_mm"] == 0.05


def test_each_rule_can_fail_with_a_reason():
    rules = VerdictConfig(max_foil_misalignment_mm=0.2, foil_area_mm2=[100, 150], min_valid_fraction=0.9)
    v, m = evaluate(_report(mis=0.5, area=200.0, valid=500), rules)
    assert v == "fail"
    assert len(m["reasons"]) == 3
    assert "misaligned by 0.500 mm" in m["reasons"][0]
    assert "outside" in m["reasons"][1]
    assert "50.0%" in m["reasons"][2]


def test_missing_measurements_are_skipped_not_failed():
    v, m = evaluate(_report(), VerdictConfig(max_foil_misalignment_mm=0.2))
    assert v == "pass"  # valid fraction checked, foil rules skipped
    skipped = {c["rule"] for c in m["checks"] if c["skipped"]}
    assert skipped == {"max_foil_misalignment_mm", "foil_area_mm2", "foil_coverage", "max_dent_depth_mm"}
    v, m = evaluate({"method": "l2", "inputs": {}, "stats": {}}, VerdictConfig())
    assert v is None and m["reasons"] == []
    assert evaluate(_report(), None)[0] is None


def test_foil_coverage_is_the_foils_share_of_the_part():
    rules = VerdictConfig(max_foil_misalignment_mm=0.2, foil_coverage=[0.08, 0.12])
    v, m = evaluate(_report(mis=0.05, area=10.0), rules)  # 100 foil pixels of 1000
    assert v == "pass" and m["foil_coverage"] == 0.1
    r = _report(mis=0.05, area=10.0)
    r["foil"]["area_px"] = 60  # a partly stamped foil
    v, m = evaluate(r, rules)
    assert v == "fail" and m["reasons"] == ["foil covers 6.0% of the part, outside [0.08, 0.12]"]


def test_the_recipe_and_its_limits_are_recorded():
    rules = VerdictConfig(max_foil_misalignment_mm=0.3)
    v, m = evaluate(_report(mis=0.25), rules, recipe="loose")
    assert v == "pass" and m["recipe"] == "loose" and m["limits"]["max_foil_misalignment_mm"] == 0.3
    assert evaluate(_report(mis=0.25), VerdictConfig())[0] == "fail"


def test_a_dent_deeper_than_the_limit_fails_and_an_unmeasured_one_is_skipped():
    rules = VerdictConfig(max_foil_misalignment_mm=0.2, max_dent_depth_mm=0.05)
    r = _report(mis=0.05, area=10.0)
    r["dent"] = {"depth_mm": 0.021, "x_mm": 1.0, "y_mm": -2.0, "area_mm2": 9.0, "window_mm": 6.0, "edge_mm": 1.0,
                 "region_px": 400}
    v, m = evaluate(r, rules)
    assert v == "pass" and m["dent_depth_mm"] == 0.021
    assert next(c for c in m["checks"] if c["rule"] == "max_dent_depth_mm") == {
        "rule": "max_dent_depth_mm", "value": 0.021, "limit": 0.05, "ok": True, "skipped": False}
    r["dent"]["depth_mm"] = 0.1376
    v, m = evaluate(r, rules)
    assert v == "fail" and m["reasons"] == ["dent 0.138 mm deep in the embossing (limit 0.05 mm)"]
    r["dent"]["region_px"] = 0  # no foil left to read the embossing on: not measured, never a pass by default
    v, m = evaluate(r, rules)
    assert m["dent_depth_mm"] is None and v == "pass"
    assert next(c for c in m["checks"] if c["rule"] == "max_dent_depth_mm")["skipped"] is True
    assert evaluate(_report(mis=0.05), rules)[1]["dent_depth_mm"] is None  # no depth in the report
