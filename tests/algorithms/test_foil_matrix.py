"""The foil matrix (``bench.bench_foil.accuracy_rows``) measures the misalignment as the pipeline does (session 9).

``algorithms.pipeline`` measures the foil's misalignment against its primary method's normals (the default,
``auto``) and the depth it integrated from them over the solved pixels; until session 9 the matrix used L2
normals integrated over the whole frame, which differ on ring24 (the cell below: 0.065 mm from L2, 0.043 mm as
the pipeline measured it at the start of session 9; the figure follows the solver's code).
"""

from __future__ import annotations

import numpy as np

from algorithms.foil import extract_foil, foil_misalignment
from algorithms.normals import solve
from algorithms.pipeline import Options, run
from algorithms.render.zoo import render_family
from bench.bench_foil import _cell


def _error(dx_mm, dy_mm, truth):
    return float(np.hypot(dx_mm - truth[0], dy_mm - truth[1]))


def test_matrix_cell_measures_what_the_pipeline_reports():
    row = _cell(("sparkle", "ring24", "halftone", "dark", "silver", 256))
    sc = render_family("foil-sparkle", 256, rig="ring24", seed=1, print="halftone", contrast="dark", metal="silver")
    mis = run(sc.stack, Options(foil=True, gif=False, outputs=("foil", "depth"))).report["foil"]["misalignment"]
    assert abs(row["mis_err_mm"] - _error(mis["dx_mm"], mis["dy_mm"], sc.foil_offset_mm)) <= 0.001
    assert row["mis_uncertain"] == mis["uncertain"]
    # the L2 column keeps the previous measurement, which is not the pipeline's on this cell
    res = extract_foil(sc.stack)
    l2 = foil_misalignment(res.coverage, solve(sc.stack, "l2").normals, pixel_size_mm=sc.pixel_size_mm,
                           support=res.support)
    assert abs(row["mis_err_l2_mm"] - _error(l2.dx_mm, l2.dy_mm, sc.foil_offset_mm)) <= 0.001
    assert row["mis_uncertain_l2"] == l2.uncertain
    assert abs(row["mis_err_mm"] - row["mis_err_l2_mm"]) >= 0.005
