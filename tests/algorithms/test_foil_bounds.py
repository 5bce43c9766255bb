"""Issue #10 foil bounds on the matrix's hardest cells (256 px zoo renders), and the decimated path (issue #15).

The cells are those that failed or came closest to failing in ``bench.bench_foil.accuracy_rows``
(docs/foil.md): a dark satin foil whose lobe brings it to the print's level, on the prints that
have that level next to it (checker squares, a gradient band, colour patches), and the worst cells
of the 4-light rigs.
"""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.foil import extract_foil, foil_misalignment, iou
from algorithms.foil_subpixel import outline_coverage
from algorithms.normals import solve
from algorithms.render.zoo import render_family


def _zoo(foil, rig, print_name, contrast, metal="silver", size=256):
    return render_family(f"foil-{foil}", size, rig=rig, seed=1, print=print_name, contrast=contrast, metal=metal)


@pytest.fixture(scope="module")
def satin_gradient():
    return _zoo("satin", "ring24", "gradient", "dark")


@pytest.mark.parametrize("print_name", ["checker", "colour"])
def test_dark_satin_next_to_print_of_its_level(print_name):
    """IoU >= 0.85 on ring24 (asserted 0.9; was 0.80-0.83), area <= 2x (asserted 1.15x)."""
    sc = _zoo("satin", "ring24", print_name, "dark")
    res = extract_foil(sc.stack)
    assert res.verdict == "foil" and res.stats["grid_step"] == 1
    assert iou(res.mask, sc.foil_mask) >= 0.9
    assert res.area_px <= 1.15 * sc.foil_mask.sum()


def test_dark_satin_gradient_drops_the_band_of_its_level(satin_gradient):
    """The worst cell (IoU 0.78 before): the gradient band beyond the glinting rim is not claimed."""
    sc = satin_gradient
    res = extract_foil(sc.stack)
    assert res.verdict == "foil" and res.stats["extensions_dropped"] >= 1
    assert iou(res.mask, sc.foil_mask) >= 0.9
    assert res.area_px <= 1.15 * sc.foil_mask.sum()


def test_decimated_grid_refined_at_full_resolution(satin_gradient):
    """The evidence pass on every 2nd row/column, outline re-decided at full resolution: same foil."""
    sc = satin_gradient
    full = extract_foil(sc.stack)
    half = extract_foil(sc.stack, decimate=2)
    assert half.stats["grid_step"] == 2 and half.stats["refine"]["undecided_px"] > 0
    assert half.mask.shape == sc.foil_mask.shape and half.verdict == "foil"
    assert iou(half.mask, sc.foil_mask) >= 0.88
    assert iou(half.mask, full.mask) >= 0.9
    with pytest.raises(ValueError, match="decimate"):
        extract_foil(sc.stack, decimate=0)
    with pytest.raises(ValueError, match="decimate"):
        extract_foil(sc.stack, decimate=64)


@pytest.mark.parametrize("foil, rig, print_name, contrast, bound", [
    ("holographic", "quad4", "checker", "dark", 0.72),  # the worst 4-light cell (0.73)
    ("mirror", "quad4", "halftone", "bright", 0.8),     # the mirror foil's glossy-print cells (0.85-0.87)
    ("satin", "scanner4", "gradient", "dark", 0.85),    # the worst scanner4 cell (0.91)
])
def test_four_light_rigs_worst_cells(foil, rig, print_name, contrast, bound):
    """IoU >= 0.7 on quad4 and scanner4 (asserted at the bound plus a margin), area <= 2x (asserted 1.3x)."""
    sc = _zoo(foil, rig, print_name, contrast)
    res = extract_foil(sc.stack)
    assert res.verdict == "foil"
    assert iou(res.mask, sc.foil_mask) >= bound
    assert res.area_px <= 1.3 * sc.foil_mask.sum()


def test_coloured_satin_on_text_and_its_misalignment():
    """The worst metal cell (coloured satin, dark, text: 0.85): IoU >= 0.85; a gold one within 0.05 mm of the offset."""
    sc = _zoo("satin", "ring24", "text", "dark", metal="colour")
    res = extract_foil(sc.stack)
    assert res.verdict == "foil" and iou(res.mask, sc.foil_mask) >= 0.85
    assert res.area_px <= 1.25 * sc.foil_mask.sum()
    sc = _zoo("sparkle", "ring24", "text", "dark", metal="gold")
    res = extract_foil(sc.stack)
    assert iou(res.mask, sc.foil_mask) >= 0.95
    mis = foil_misalignment(res.mask, solve(sc.stack, "l2").normals, pixel_size_mm=sc.pixel_size_mm)
    assert np.hypot(mis.dx_mm - sc.foil_offset_mm[0], mis.dy_mm - sc.foil_offset_mm[1]) <= 0.05


def _rect_sdf(shape, centre, half):
    """Signed distance (px, negative inside) to an axis-aligned rectangle of half-sizes ``half`` at ``centre`` (row, col)."""
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    q = np.stack([np.abs(r - centre[0]) - half[0], np.abs(c - centre[1]) - half[1]])
    return np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(axis=0), 0)


def test_outline_coverage_unmixes_partial_pixels():
    """Two-endmember mixing: a mask one pixel too wide is brought back to the true sub-pixel coverage."""
    rng = np.random.default_rng(3)
    shape, k = (64, 64), 8
    cover = np.clip(0.5 - _rect_sdf(shape, (31.7, 30.2), (12.0, 15.4)), 0, 1).astype(np.float32)
    foil, paper = rng.uniform(0.0, 1.0, k), rng.uniform(0.2, 0.6, k)
    frames = (cover * foil[:, None, None] + (1 - cover) * paper[:, None, None]).astype(np.float32)
    frames += rng.normal(0, 0.002, frames.shape).astype(np.float32)
    wide = cover > 0  # a glint-biased mask: every pixel the foil touches
    est = outline_coverage(frames, wide)
    band = (cover > 0) & (cover < 1)
    assert np.abs(est[band] - cover[band]).max() < 0.05
    assert iou(est > 0.5, cover > 0.5) == 1.0 and iou(wide, cover > 0.5) < 0.95
    with pytest.raises(ValueError, match="mask"):
        outline_coverage(frames, wide[:10])


def test_misalignment_sub_pixel_and_ambiguity():
    """A coverage map against a smooth emboss shoulder: the fractional shift to 0.05 px; flat edges: uncertain."""
    shape, shift = (128, 128), (-1.4, 1.68)  # (row, col) px: foil up by 1.4 px, right by 1.68 px
    sdf = _rect_sdf(shape, (64.0, 64.0), (25.0, 35.0))
    t = np.clip(0.5 - sdf / 10.0, 0, 1)
    height = t * t * t * (t * (6 * t - 15) + 10)  # C2 smootherstep shoulder, 10 px wide
    cover = np.clip(0.5 - _rect_sdf(shape, (64.0 + shift[0], 64.0 + shift[1]), (25.0, 35.0)), 0, 1)
    mis = foil_misalignment(cover, height, pixel_size_mm=0.05)
    assert not mis.uncertain and mis.confidence > 0.95
    assert mis.dx_px == pytest.approx(shift[1], abs=0.05) and mis.dy_px == pytest.approx(-shift[0], abs=0.05)
    # two horizontal bars only: the shift along them is not observable
    bars = (np.abs(np.arange(128) - 64)[:, None] < 20) & np.ones((1, 128), bool)
    foil = np.roll(bars, 2, axis=0)
    flat = foil_misalignment(foil, bars, pixel_size_mm=0.05)
    assert flat.uncertain and "direction" in flat.reason
    assert flat.dy_px == pytest.approx(-2.0, abs=0.05)


@pytest.mark.parametrize("foil", ["satin", "sparkle"])
def test_misalignment_bound_on_scanner4_bright(foil):
    """Misalignment within 0.05 mm where IoU >= 0.85 (asserted 0.04 mm): scanner4 cells that read 0.07-0.08 mm
    from the glint-widened mask before the sub-pixel outline (0.01 / 0.03 mm now)."""
    sc = _zoo(foil, "scanner4", "halftone", "bright")
    res = extract_foil(sc.stack)
    assert iou(res.mask, sc.foil_mask) >= 0.85
    mis = foil_misalignment(res.coverage, solve(sc.stack, "l2").normals, pixel_size_mm=sc.pixel_size_mm)
    assert not mis.uncertain
    assert np.hypot(mis.dx_mm - sc.foil_offset_mm[0], mis.dy_mm - sc.foil_offset_mm[1]) <= 0.04


def test_misalignment_with_a_long_outline():
    """An outline of more than 32767 crossings (cv2.remap's map limit) on a 12 MP-like frame is measured."""
    from algorithms.foil import _bilinear

    img = np.arange(64 * 64, dtype=np.float32).reshape(64, 64)
    x = np.tile(np.arange(0, 63, 0.5, dtype=np.float32), 400)[:40000]
    y = np.full(x.size, 10.25, np.float32)
    assert np.allclose(_bilinear(img, x, y), 10.25 * 64 + x, atol=1e-2)
    on = np.arange(600) % 12 < 6
    grid = on[:, None] & on[None, :]  # 2500 squares of 6 px: 60 000 outline crossings
    foil = np.roll(grid, 1, axis=1)
    mis = foil_misalignment(foil, grid, pixel_size_mm=0.05, max_shift_mm=0.15)
    assert mis.dx_px == pytest.approx(1.0, abs=0.05) and mis.dy_px == pytest.approx(0.0, abs=0.05)


def test_misalignment_removes_a_uniform_outline_offset():
    """A foil outline 3 px outside the emboss outline all round (the L2 relief sits 2-3 px inside a shoulder
    on ring24) and shifted by (1.68, 1.4) px: the shift to 0.05 px, the offset reported, not uncertain.
    Matching the translation alone (before) lost the sides beyond its 3 px reach: (2.0, 2.0) px, confidence 0.46."""
    shape, shift = (128, 128), (-1.4, 1.68)  # (row, col) px
    sdf = _rect_sdf(shape, (64.0, 64.0), (25.0, 35.0))
    t = np.clip(0.5 - sdf / 10.0, 0, 1)
    height = t * t * t * (t * (6 * t - 15) + 10)
    cover = np.clip(0.5 - _rect_sdf(shape, (64.0 + shift[0], 64.0 + shift[1]), (28.0, 38.0)), 0, 1)
    mis = foil_misalignment(cover.astype(np.float32), height, pixel_size_mm=0.05)
    assert not mis.uncertain and mis.confidence > 0.9
    assert mis.offset_px == pytest.approx(3.0, abs=0.1)
    assert mis.dx_px == pytest.approx(shift[1], abs=0.05) and mis.dy_px == pytest.approx(-shift[0], abs=0.05)


def _shoulder(sdf: np.ndarray) -> np.ndarray:
    """Smootherstep emboss height (0 .. 1) over 10 px across the outline of ``sdf`` (px, negative inside)."""
    t = np.clip(0.5 - sdf / 10.0, 0, 1)
    return t * t * t * (t * (6 * t - 15) + 10)


def test_misalignment_uncertain_when_a_minority_of_the_outline_matches():
    """The foil mask also claims a print block away from the embossing (its outline longer than the foil's):
    fewer than half the outline points lie near the emboss outline, so the match is uncertain with that
    reason; the foil alone is trusted (confidence > 0.95)."""
    shape, shift = (128, 224), (-1.4, 1.68)
    height = _shoulder(_rect_sdf(shape, (64.0, 50.0), (12.0, 12.0)))
    good = np.clip(0.5 - _rect_sdf(shape, (64.0 + shift[0], 50.0 + shift[1]), (12.0, 12.0)), 0, 1)
    mis = foil_misalignment(good.astype(np.float32), height, pixel_size_mm=0.05)
    assert not mis.uncertain and mis.confidence > 0.95
    block = np.clip(0.5 - _rect_sdf(shape, (64.0, 180.0), (30.0, 20.0)), 0, 1)  # beyond the 1 mm search
    mis = foil_misalignment(np.maximum(good, block).astype(np.float32), height, pixel_size_mm=0.05)
    assert mis.uncertain and "of the foil outline lies within" in mis.reason and mis.confidence < 0.5


def test_misalignment_ambiguous_between_two_equal_embossings():
    """Two equal embossings 16 px apart (within the 1 mm search) and one foil: both matches fit alike after refinement: ambiguous."""
    shape = (128, 160)
    left = _rect_sdf(shape, (64.0, 50.0), (20.0, 6.0))
    right = _rect_sdf(shape, (64.0, 50.0 + 16.0), (20.0, 6.0))
    height = np.maximum(_shoulder(left), _shoulder(right))
    foil = np.clip(0.5 - _rect_sdf(shape, (64.0, 51.0), (20.0, 6.0)), 0, 1).astype(np.float32)
    mis = foil_misalignment(foil, height, pixel_size_mm=0.05)
    assert mis.uncertain and "ambiguous" in mis.reason


def test_misalignment_uncertain_when_the_sides_disagree():
    """One side of the foil outline 2.5 px out of place (a foil edge lost next to print of its level, or a
    shoulder that shades one way), the others right: the shift rests on sides that disagree, which the
    jackknife over the outline's sides shows (``stderr_px`` >= 0.6): uncertain, with that reason. The same
    outline without the side bias: ``stderr_px`` < 0.2, trusted, the shift to 0.05 px."""
    shape, shift = (128, 128), (-1.4, 1.68)  # (row, col) px
    height = _shoulder(_rect_sdf(shape, (64.0, 64.0), (25.0, 35.0)))
    good = np.clip(0.5 - _rect_sdf(shape, (64.0 + shift[0], 64.0 + shift[1]), (25.0, 35.0)), 0, 1)
    mis = foil_misalignment(good.astype(np.float32), height, pixel_size_mm=0.05)
    assert not mis.uncertain and mis.stderr_px < 0.2 and mis.stderr_mm == pytest.approx(0.05 * mis.stderr_px)
    assert mis.dx_px == pytest.approx(shift[1], abs=0.05) and mis.dy_px == pytest.approx(-shift[0], abs=0.05)
    assert mis.to_dict()["stderr_mm"] == pytest.approx(mis.stderr_mm, abs=1e-4)
    # the left side 2.5 px outwards: the box grows by 2.5 px to the left only
    biased = np.clip(0.5 - _rect_sdf(shape, (64.0 + shift[0], 64.0 + shift[1] - 1.25), (25.0, 36.25)), 0, 1)
    mis = foil_misalignment(biased.astype(np.float32), height, pixel_size_mm=0.05)
    assert mis.uncertain and "sides of the foil disagree" in mis.reason and mis.stderr_px >= 0.6


def test_outline_support_marks_the_outline_where_both_sides_look_alike():
    """A dark foil (0.03 in every frame but its glints) next to print of its level on the left and bright print
    elsewhere: the outline pixels on the left get support 0 (nothing locates the edge there), the others 1;
    off the outline the map is 1."""
    from algorithms.foil_subpixel import outline_support

    rng = np.random.default_rng(5)
    shape, k = (96, 96), 12
    foil = _rect_sdf(shape, (48.0, 48.0), (20.0, 28.0)) < 0
    dark_print = np.zeros(shape, bool)
    dark_print[:, :24] = True  # the foil's left edge (cols 20 | 21) borders print of its own level
    frames = np.where(foil | dark_print, 0.03, 0.5)[None].repeat(k, axis=0).astype(np.float32)
    frames += rng.normal(0, 0.002, frames.shape).astype(np.float32)
    frames[rng.integers(0, k, foil.sum()), *np.nonzero(foil)] = 1.0  # one glinting frame per foil pixel
    sup = outline_support(frames, foil)
    left, right = sup[30:66, 18:22], sup[30:66, 75:79]
    assert left.min() == 0.0 and (left == 0).mean() >= 0.45  # the two outline columns of the left side
    assert right.min() == 1.0 and sup[:, 40:60].min() == 1.0 and sup[48, 48] == 1.0


def test_misalignment_leaves_out_the_outline_no_edge_locates():
    """The left side of the foil outline 2 px inside (a dark overhang lost next to ink of its level) biases the
    shift by ~1 px; with that side's support 0 the shift is recovered to 0.05 px, the match trusted, and the
    side still counts in the confidence."""
    shape, shift = (128, 128), (-1.4, 1.68)  # (row, col) px
    height = _shoulder(_rect_sdf(shape, (64.0, 64.0), (25.0, 35.0)))
    biased = np.clip(0.5 - _rect_sdf(shape, (64.0 + shift[0], 64.0 + shift[1] + 1.0), (25.0, 34.0)), 0, 1)
    plain = foil_misalignment(biased.astype(np.float32), height, pixel_size_mm=0.05)
    assert abs(plain.dx_px - shift[1]) >= 0.5
    support = np.ones(shape, np.float32)
    support[:, :36] = 0.0  # the left side's outline (at col 32.7) and its neighbours
    mis = foil_misalignment(biased.astype(np.float32), height, pixel_size_mm=0.05, support=support)
    assert not mis.uncertain
    assert mis.dx_px == pytest.approx(shift[1], abs=0.05) and mis.dy_px == pytest.approx(-shift[0], abs=0.05)
    assert 0.7 < mis.confidence < 0.95  # the left side (2 px off) is in the outline but not within 1.5 px
    with pytest.raises(ValueError, match="support is"):
        foil_misalignment(biased.astype(np.float32), height, pixel_size_mm=0.05, support=support[1:])


def test_misalignment_of_dark_holographic_foil_on_checker_with_support():
    """scanner4, dark holographic foil on checker: 0.085 mm confidently wrong from the whole outline (session 6);
    0.016 mm when the outline where foil and print have one body level is left out of the fit."""
    sc = _zoo("holographic", "scanner4", "checker", "dark")
    res = extract_foil(sc.stack)
    assert iou(res.mask, sc.foil_mask) >= 0.85 and res.support.shape == res.mask.shape
    assert 0 < (res.support == 0).sum() < (res.coverage % 1 > 0).sum() + 4 * np.sqrt(res.area_px) * 4
    normals = solve(sc.stack, "l2").normals
    mis = foil_misalignment(res.coverage, normals, pixel_size_mm=sc.pixel_size_mm, support=res.support)
    assert not mis.uncertain
    assert np.hypot(mis.dx_mm - sc.foil_offset_mm[0], mis.dy_mm - sc.foil_offset_mm[1]) <= 0.04
