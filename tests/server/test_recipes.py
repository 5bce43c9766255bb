"""Recipes (``[recipes.NAME]``): processing and verdict limits per recipe, through REST on a running daemon.

One daemon (128 x 128 simulated ring24, one worker) whose profile lists a recipe with a foil register far
tighter than the part's and one far looser: the same good part fails under the first with the
misalignment reason and passes under the second, and each record names its recipe and limits.
"""

from __future__ import annotations

import types

import pytest

from bench._daemon import small_profile
from server.api.common import check_recipes
from server.profiles import ProfileError, load_profile, parse_profile
from tests.server.conftest import LiveServer

RECIPES = """
[recipes.tight]
description = "a foil register no real part meets"
methods = ["l2"]
foil = true
verdict = { max_foil_misalignment_mm = 0.0 }

[recipes.loose]
methods = ["l2"]
foil = true

[recipes.loose.verdict]
max_foil_misalignment_mm = 5.0
min_valid_fraction = 0.5
"""


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recipes")
    path = small_profile(tmp, size=128)
    path.write_text(path.read_text() + RECIPES)
    with LiveServer(tmp / "data", profile=str(path), workers=1) as srv:
        yield srv


def _inspect(station, **body):
    r = station.client.post("/v1/inspections", json={"part_id": "recipe-part", **body})
    assert r.status_code == 202, r.text
    return station.wait(r.json()["id"])


def test_the_recipe_sets_processing_and_verdict_limits(station):
    tight, loose = _inspect(station, recipe="tight"), _inspect(station, recipe="loose")
    for job, name in ((tight, "tight"), (loose, "loose")):
        assert job["state"] == "done", job["error"]
        assert job["options"]["recipe"] == name and job["options"]["methods"] == ["l2"]
        assert job["metrics"]["recipe"] == name
    mis = tight["metrics"]["foil_misalignment_mm"]
    assert mis is not None and mis > 0
    assert tight["verdict"] == "fail" and any("foil misaligned" in r for r in tight["metrics"]["reasons"])
    assert tight["metrics"]["limits"]["max_foil_misalignment_mm"] == 0.0
    assert tight["metrics"]["limits"]["min_valid_fraction"] == 0.9  # from [verdict]: not set by the recipe
    assert loose["verdict"] == "pass", loose["metrics"]["reasons"]
    limits = loose["metrics"]["limits"]
    assert (limits["max_foil_misalignment_mm"], limits["min_valid_fraction"]) == (5.0, 0.5)  # the recipe's
    assert limits["foil_coverage"] == station.daemon.profile.verdict.foil_coverage  # [verdict]'s: not set by it
    checks = {c["rule"]: c for c in loose["metrics"]["checks"]}
    assert checks["max_foil_misalignment_mm"]["limit"] == 5.0 and checks["max_foil_misalignment_mm"]["ok"]


def test_without_a_recipe_the_profile_judges(station):
    job = _inspect(station, methods=["l2"], foil=False)
    assert job["options"]["recipe"] is None and job["metrics"]["recipe"] is None
    assert job["metrics"]["limits"]["max_foil_misalignment_mm"] == 0.2


def test_the_body_overrides_the_recipes_processing(station):
    job = _inspect(station, recipe="loose", foil=False)
    assert job["options"]["foil"] is False and job["options"]["methods"] == ["l2"]
    assert job["metrics"]["foil_misalignment_mm"] is None and job["verdict"] == "pass"


def test_an_unknown_recipe_is_a_422_naming_it(station):
    r = station.client.post("/v1/inspections", json={"part_id": "p", "recipe": "no-such-recipe"})
    assert r.status_code == 422 and r.json()["error"] == "unknown_recipe"
    assert "'no-such-recipe'" in r.json()["detail"] and "loose, tight" in r.json()["detail"]
    r = station.client.post("/v1/inspections", json={"part_id": "p", "recipe": "bad name!"})
    assert r.status_code == 422 and "recipe" in r.json()["detail"]


def _profile(extra: str):
    return parse_profile(load_profile("ring24-simulated").text + extra, "line.toml")


@pytest.mark.parametrize("extra, named", [
    ("[recipes.a.verdict]\nfoil_area_mm2 = [50, 10]\n", "recipes.a.verdict"),
    ("[recipes.a.verdict]\nmin_valid_fraction = 1.5\n", "recipes.a.verdict.min_valid_fraction"),
    ("[recipes.a.verdict]\nmax_foil_misalignment_mm = -1\n", "recipes.a.verdict.max_foil_misalignment_mm"),
    ("[recipes.a.verdict]\nmax_misalignment = 0.1\n", "recipes.a.verdict.max_misalignment: unknown key"),
    ("[recipes.a]\nmethods = [\"nope\"]\n", "recipes.a.methods: unknown normal method"),
    ("[recipes.\"a b\"]\n", "recipes.a b"),
    ("[opcua]\nendpoint = \"opc.tcp://127.0.0.1:4840/x\"\n[opcua.recipes.a]\n", "recipes moved out of [opcua]"),
])
def test_bad_recipes_name_the_key(extra, named):
    with pytest.raises(ProfileError) as err:
        _profile(extra)
    assert named in str(err.value)


def test_merged_limits_are_the_recipes_over_the_profiles():
    prof = _profile("[recipes.a.verdict]\nfoil_area_mm2 = [10, 50]\n[recipes.b]\n")
    assert prof.verdict_for("a").foil_area_mm2 == [10, 50]
    assert prof.verdict_for("a").max_foil_misalignment_mm == prof.verdict.max_foil_misalignment_mm
    assert prof.verdict_for("b") == prof.verdict_for(None) == prof.verdict
    with pytest.raises(KeyError, match="no recipe 'c'.*a, b"):
        prof.verdict_for("c")


def test_a_recipe_no_request_could_use_stops_the_start():
    prof = _profile("[recipes.a]\nparams = { l2 = { shadow_threshold = 7.0 } }\n")
    with pytest.raises(ProfileError, match=r"recipes\.a: .*shadow_threshold"):
        check_recipes(types.SimpleNamespace(profile=prof))
    check_recipes(types.SimpleNamespace(profile=load_profile("ring24-opcua-simulated")))
