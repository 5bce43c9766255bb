"""algorithms.dents: the black top-hat dent measure on synthetic height maps (mm, 0.1 mm pixels)."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.dents import black_top_hat, emboss_dent, running_max
from algorithms.render.carton import carton_surface
from algorithms.render.defects import dent_surface

PS = 0.1


def test_running_max_is_the_centred_window_maximum():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 37))
    for k in (1, 3, 7, 9, 41):
        h = k // 2
        pad = np.pad(a, ((0, 0), (h, h)), constant_values=-np.inf)
        want = np.stack([pad[:, i:i + k].max(axis=1) for i in range(a.shape[1])], axis=1)
        np.testing.assert_array_equal(running_max(a, k, 1), want)
    with pytest.raises(ValueError, match="odd window"):
        running_max(a, 4, 1)


def _plateau(h=160, w=160, height=0.2):
    """A raised square plateau (the embossing) with a soft 0.5 mm shoulder on a flat sheet, and its top."""
    y, x = np.mgrid[0:h, 0:w] * PS
    d = np.maximum(np.abs(x - w * PS / 2), np.abs(y - h * PS / 2)) - 5.0  # signed distance to a 10 mm square
    z = height * np.clip(0.5 - d / 0.5, 0, 1)
    return z, d < 0, x - (w - 1) * PS / 2, (h - 1) * PS / 2 - y


def _gauss(x, y, cx, cy, depth, radius):
    s = radius / 2
    return depth * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))


def test_a_flat_plateau_a_tilt_and_a_slow_bow_read_no_dent():
    z, top, x, y = _plateau()
    assert emboss_dent(z, top, PS).depth_mm == pytest.approx(0.0, abs=1e-12)
    tilted = z + 0.03 * x  # the whole part tilted by 1.7 deg: monotone, nothing to fill
    assert emboss_dent(tilted, top, PS).depth_mm < 1e-9
    bowl = z + 0.2 * (x ** 2 + y ** 2) / 64.0  # a 0.2 mm bow over 8 mm: integration drift, not a dent
    assert emboss_dent(bowl, top, PS).depth_mm < 0.2 * (3.0 / 8.0) ** 2 * 1.5


@pytest.mark.parametrize("cx, cy, depth, radius", [(0.0, 0.0, 0.15, 2.0), (1.5, -2.0, 0.1, 1.0),
                                                    (3.6, 0.5, 0.12, 2.5)])  # the last opens onto the shoulder
def test_a_gaussian_dent_reads_its_depth_and_place(cx, cy, depth, radius):
    z, top, x, y = _plateau()
    r = emboss_dent(z - _gauss(x, y, cx, cy, depth, radius), top, PS)
    inside = abs(cx) + radius < 5.0 - 1.0
    assert r.depth_mm == pytest.approx(depth, rel=0.08 if inside else 0.5)
    assert r.depth_mm > 0.4 * depth
    assert np.hypot(r.x_mm - cx, r.y_mm - cy) < (0.25 if inside else 1.5)
    assert r.region_px == 79 * 79  # the 99 x 99 px top, 1 mm (10 px) in from its edge
    assert 0 < r.area_mm2 < np.pi * radius ** 2 and r.window_mm == 6.0 and r.edge_mm == 1.0


def test_a_groove_outside_the_region_is_not_a_dent_and_an_empty_region_says_so():
    z, top, x, y = _plateau()
    groove = z - 0.12 * (np.abs(y + 6.5) < 0.45)  # a crease across the sheet, below the plateau
    assert emboss_dent(groove, top, PS).depth_mm < 1e-9
    assert black_top_hat(groove, 61).max() >= 0.12 - 1e-9  # it is a pit, just not on the embossing
    empty = emboss_dent(z, np.zeros_like(top), PS)
    assert empty.region_px == 0 and empty.depth_mm == 0.0
    with pytest.raises(ValueError, match="same"):
        emboss_dent(z, top[:-1], PS)
    with pytest.raises(ValueError, match="pixel_size_mm"):
        emboss_dent(z, top, 0.0)


def test_the_simulated_carton_dent_is_measured_on_its_true_height_map():
    good = carton_surface(192, pixel_size_mm=0.15, foil_shape="rect")
    dented = dent_surface(good, -2.0, 1.0, 0.15, 2.0)
    ok, bad = (emboss_dent(s.depth_mm, s.foil_mask, 0.15) for s in (good, dented))
    assert ok.depth_mm < 1e-6 and bad.depth_mm == pytest.approx(0.15, rel=0.06)
    assert np.hypot(bad.x_mm + 2.0, bad.y_mm - 1.0) < 0.3


def test_a_fine_map_is_measured_on_0_1_mm_blocks_with_the_same_result():
    z, top, x, y = _plateau()
    dented = z - _gauss(x, y, 1.0, -0.5, 0.12, 1.5)
    fine = np.kron(dented, np.ones((3, 3)))  # the same part at 0.0333 mm pixels (3 x 3 per 0.1 mm pixel)
    a, b = emboss_dent(dented, top, PS), emboss_dent(fine, np.kron(top, np.ones((3, 3), bool)), PS / 3)
    assert b.depth_mm == pytest.approx(a.depth_mm, rel=1e-4) and b.region_px == 9 * a.region_px
    assert (b.x_mm, b.y_mm) == pytest.approx((a.x_mm, a.y_mm), abs=1e-9)
