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
