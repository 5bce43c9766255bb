"""The seeded bad-part mix of a simulated line (algorithms/render/defects.py)."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.render import carton_surface
from algorithms.render.carton import foil_layout
from algorithms.render.defects import DEFECT_KINDS, DefectMix, PartLine, cut_foil, dent_surface, skew_surface

PS = 0.146


def test_shares_are_drawn_as_configured_and_seeded():
    mix = DefectMix(shares={"foil_shift": 0.2, "dent": 0.1}, seed=4)
    rng = np.random.default_rng(11)
    draws = np.array([mix.draw(rng) for _ in range(4000)])
    assert abs(np.mean(draws == "foil_shift") - 0.2) < 0.03 and abs(np.mean(draws == "dent") - 0.1) < 0.02
    assert abs(np.mean(draws == "good") - 0.7) < 0.03 and set(draws) == {"good", "foil_shift", "dent"}


@pytest.mark.parametrize("kw, why", [
    ({"shares": {"scratch": 0.1}}, "unknown defect kind"),
    ({"shares": {"foil_shift": 0.7, "dent": 0.5}}, "sum to at most 1"),
    ({"shares": {"dent": -0.1}}, "in \\[0, 1\\]"),
    ({"shift_mm": (1.0, 0.5)}, "shift_mm must be \\[min, max\\]"),
    ({"partial_fraction": (0.0, 0.5)}, "partial_fraction must lie in \\(0, 1\\]"),
])
def test_bad_mixes_are_refused(kw, why):
    with pytest.raises(ValueError, match=why):
        DefectMix(**kw)


def test_the_same_seed_is_the_same_line_and_good_parts_are_one_surface():
    mix = DefectMix(shares={k: 0.15 for k in DEFECT_KINDS}, seed=29)
    a, b = (PartLine((48, 48), mix, pixel_size_mm=4 * PS) for _ in range(2))
    parts_a, parts_b = [a() for _ in range(12)], [b() for _ in range(12)]
    assert [t for _, t in parts_a] == [t for _, t in parts_b]
    assert [t["part"] for _, t in parts_a] == list(range(12))
    goods = [s for s, t in parts_a if t["kind"] == "good"]
    assert goods and all(s is a.good for s in goods)  # a camera keeps the good part's renders
    assert all(s is not a.good for s, t in parts_a if t["kind"] != "good")


def test_a_shifted_foil_is_off_by_the_drawn_amount():
    line = PartLine((64, 64), DefectMix(shares={"foil_shift": 1.0}, shift_mm=(0.6, 0.8), seed=2),
                    pixel_size_mm=PS, foil_offset_mm=(0.1, 0.0))
    s, truth = line()
    dx, dy = truth["foil_offset_mm"]
    assert truth["kind"] == "foil_shift" and 0.6 <= truth["shift_mm"] <= 0.8
    assert np.hypot(dx - 0.1, dy) == pytest.approx(truth["shift_mm"], abs=1e-5)
    assert s.foil_offset_mm == pytest.approx((dx, dy), abs=1e-5)


def test_cut_foil_removes_the_fraction_and_missing_foil_leaves_the_embossing():
    _, sdf = foil_layout((128, 128), PS, "rect")
    keep = cut_foil(sdf, PS, 0.4, 30.0)
    inside = sdf < 0
    assert keep[inside].sum() / inside.sum() == pytest.approx(0.6, abs=0.02)
    assert np.all(keep[~inside & (keep < 1)] >= 0)
    good = carton_surface(128, pixel_size_mm=PS)
    part = carton_surface(128, pixel_size_mm=PS, foil_keep=keep)
    bare = carton_surface(128, pixel_size_mm=PS, foil_keep=np.zeros((128, 128)))
    assert part.foil_mask.sum() / good.foil_mask.sum() == pytest.approx(0.6, abs=0.03)
    assert not bare.foil_mask.any() and np.array_equal(bare.emboss_mask, good.emboss_mask)
    assert np.array_equal(bare.depth_mm, good.depth_mm) and bare.specular.max() < 0.1
    with pytest.raises(ValueError, match="foil_keep must be a \\(128, 128\\) array in \\[0, 1\\]"):
        carton_surface(128, pixel_size_mm=PS, foil_keep=np.full((128, 128), 2.0))


def test_a_dent_is_a_depression_of_the_given_depth():
    good = carton_surface(96, pixel_size_mm=PS)
    dented = dent_surface(good, 0.5, -0.3, 0.15, 2.0)
    diff = dented.depth_mm - good.depth_mm
    r, c = np.unravel_index(np.argmin(diff), diff.shape)
    assert diff.min() == pytest.approx(-0.15, abs=0.01)
    assert (c - 47.5) * PS == pytest.approx(0.5, abs=PS) and (47.5 - r) * PS == pytest.approx(-0.3, abs=PS)
    assert abs(diff[0, 0]) < 1e-6 and not np.allclose(dented.normals, good.normals)
    assert np.allclose(np.linalg.norm(dented.normals, axis=-1), 1, atol=1e-5)


def test_a_skewed_carton_turns_foil_and_embossing_together():
    good = carton_surface(128, pixel_size_mm=PS, foil_offset_mm=(0.3, 0.0))
    turned = skew_surface(good, 90.0)
    assert turned.foil_offset_mm == pytest.approx((0.0, 0.3), abs=1e-6)  # counter-clockwise, y up
    # a quarter turn of a square field is exact: rows become columns
    assert np.array_equal(turned.emboss_mask, np.rot90(good.emboss_mask))
    assert np.allclose(turned.depth_mm, np.rot90(good.depth_mm), atol=1e-6)
    small = skew_surface(good, 4.0)
    assert abs(int(small.foil_mask.sum()) - int(good.foil_mask.sum())) < 0.03 * good.foil_mask.sum()
    assert small.meta["skew_deg"] == 4.0
