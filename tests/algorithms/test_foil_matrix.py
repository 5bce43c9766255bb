"""The foil matrix (``bench.bench_foil.accuracy_rows``) measures the misalignment as the pipeline does (session 9).

``algorithms.pipeline`` measures the foil's misalignment against the L2 normals (``foil_relief``), not its primary
method's: ``auto`` fits the foil's lobes and the relief integrated from them moves with the foil (matrix: 172 right
and trusted / 7 confidently wrong of 195 cells with L2, 169 / 10 with ``auto``'s normals and depth). The matrix keeps
the primary method's measurement as ``mis_err_primary_mm``; on the cell below the two differ.
"""

from __future__ import annotations

import numpy as np

from algorithms.foil import extract_foil, foil_misalignment
from algorithms.pipeline import Options, run
from algorithms.render.zoo import render_family
from bench.bench_foil import _cell, primary_relief


def _error(dx_mm, dy_mm, truth):
    return float(np.hypot(dx_mm - truth[0], dy_mm - truth[1]))


def test_matrix_cell_measures_what_the_pipeline_reports():
    row = _cell(("sparkle", "ring24", "halftone", "dark", "silver", 256))
    sc = render_family("foil-sparkle", 256, rig="ring24", seed=1, print="halftone", contrast="dark", metal="silver")
    mis = run(sc.stack, Options(foil=True, gif=False, outputs=("foil", "depth"))).report["foil"]["misalignment"]
    assert abs(row["mis_err_mm"] - _error(mis["dx_mm"], mis["dy_mm"], sc.foil_offset_mm)) <= 0.001
    assert row["mis_uncertain"] == mis["uncertain"]
    # the primary-method column keeps the other measurement, which is not the pipeline's on this cell
    res = extract_foil(sc.stack)
    normals, depth = primary_relief(sc.stack)
    prim = foil_misalignment(res.coverage, normals, pixel_size_mm=sc.pixel_size_mm, support=res.support, depth=depth)
    assert abs(row["mis_err_primary_mm"] - _error(prim.dx_mm, prim.dy_mm, sc.foil_offset_mm)) <= 0.001
    assert row["mis_uncertain_primary"] == prim.uncertain
    assert abs(row["mis_err_mm"] - row["mis_err_primary_mm"]) >= 0.005


def test_a_run_that_solves_l2_measures_the_foil_on_its_own_l2():
    """With ``l2`` among the run's methods the foil is measured on those normals (no second L2 solve): the same
    misalignment as a run whose foil relief is solved apart."""
    sc = render_family("foil-sparkle", 96, rig="ring24", seed=1, print="halftone", contrast="dark", metal="silver")
    apart = run(sc.stack, Options(foil=True, gif=False, outputs=("foil",))).report["foil"]["misalignment"]
    own = run(sc.stack, Options(methods=("auto", "l2"), foil=True, gif=False, outputs=("foil",))).report
    mis = own["foil"]["misalignment"]
    assert abs(mis["dx_mm"] - apart["dx_mm"]) <= 1e-4 and abs(mis["dy_mm"] - apart["dy_mm"]) <= 1e-4
