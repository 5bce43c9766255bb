"""Foil extraction on carton renders: time, peak memory, IoU; misalignment accuracy.

Issue #4 targets: 24 frames of 1500 x 1500 in <= 0.5 s with peak memory <= 2x
the stack (the seed report: 5 s, 2x); IoU >= 0.8 for the stack method on
ring24 and quad4 renders (IoU of the seed method reported); misalignment of a
0.30 mm offset at 0.05 mm/px within 0.05 mm. Rows:

* ``speed``  ``extract_foil`` on a 24 x 1500 x 1500 ring24 render (star foil), all three
  methods: median time, ``peak_x_stack`` = traced peak / stack bytes, IoU
* ``accuracy`` 384 x 384 renders (12-bit, noise 0.002), each rig x foil shape, foil offset
  (0.30, 0) mm: IoU of ``auto`` (the default; ``iou``) and ``seed``, and the misalignment
  measured from the ``auto`` mask and the L2 normal map (``dx_mm``, ``dy_mm``, error vs the truth)

* ``accuracy_rows()`` (called by ``python -m bench accuracy``, section ``foil``): the
  foil x print x contrast x rig matrix of the scene zoo (``foil-<type>`` families,
  silver; gold and colour on ring24 text): IoU of ``auto`` (the default), ``stack``
  and ``seed``, the area ratio mask / truth, the misalignment error of the ``auto``
  sub-pixel outline (``FoilResult.coverage``) against the relief the pipeline measures it on
  (:func:`algorithms.pipeline.foil_relief`: the L2 normals, since session 9; mm,
  None without a mask) and whether that match is ``uncertain`` (``mis_uncertain``, ``mis_reason``;
  an uncertain match never counts as within 0.05 mm), its jackknife standard error over the outline's sides
  (``mis_stderr_mm``), its ``mis_confidence``, uniform outline
  offset ``mis_offset_px``, the same error against the default method's normals and their depth
  (:func:`primary_relief`, the pipeline's relief early in session 9: ``mis_err_primary_mm``,
  ``mis_uncertain_primary``), the same
  error measured from the binary mask (``mis_err_mask_mm``, for comparison), how far the shift moves
  when the outline support is not used (``mis_move_support_mm``) and when the binary mask replaces the
  coverage (``mis_move_mask_mm``: two candidate signals of an untrustworthy outline, recorded so that
  their separation of right and wrong cells can be read off the matrix; docs/foil.md), which part of the
  measurement fails (``mis_err_true_relief_mm``: the same coverage and support against the true height map,
  so only the outline errs; ``mis_err_true_outline_mm``: the true foil mask against the pipeline's relief, so only
  the relief errs, plus the binary mask's quantisation of ~0.01 mm), the confidence,
  verdict and seconds of ``auto``; then one ``WORST`` row per rig.

* ``resolution_rows()``: seconds (wall and CPU) of ``auto`` at 24 x 1500 x 1500, 24 x 2048 x 2448 and
  24 x 3000 x 4096 (a 512 px distant24 zoo scene tiled), the grid step, IoU, and the scaling exponent.

Run: ``.venv/bin/python -m bench foil`` (``--quick``: 1000 x 1000, fewer shapes);
``.venv/bin/python -m bench.bench_foil accuracy [--quick] [--jobs N]`` (the matrix alone, progress per cell,
``bench/results/foil_accuracy.json``); ``.venv/bin/python -m bench.bench_foil resolution [--repeat N]``
(``bench/results/foil_resolution.json``); ``.venv/bin/python -m bench.bench_foil station [--repeat N]``
(``station_rows``: the station's foil stage at 2448 x 2048, ``bench/results/foil_station.json``); ``.venv/bin/python -m bench.bench_foil markdown [--quick]``
(the docs/foil.md tables from the matrix JSON).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np

from algorithms.foil import extract_foil, foil_misalignment, iou
from algorithms.normals import solve
from algorithms.pipeline import foil_relief
from algorithms.render import carton
from algorithms.render.foils import CONTRASTS, FOIL_TYPES
from algorithms.render.prints import PRINTS
from algorithms.render.zoo import render_family
from bench._util import measure


def _offset_error(mis, truth) -> float | None:
    """Distance (mm) between a measured misalignment and the true foil offset (None without a pixel size)."""
    if mis.dx_mm is None:
        return None
    return round(float(np.hypot(mis.dx_mm - truth[0], mis.dy_mm - truth[1])), 3)


def _shift_gap(a, b) -> float | None:
    """Distance (mm) between two measured shifts of the same foil (None without a pixel size or a shift)."""
    if a.dx_mm is None or b.dx_mm is None:
        return None
    return round(float(np.hypot(a.dx_mm - b.dx_mm, a.dy_mm - b.dy_mm)), 3)


def _cell(spec: tuple) -> dict:
    """One cell of the accuracy matrix (see the module docstring); ``spec`` = (foil, rig, print, contrast, metal, size)."""
    foil, rig, print_name, contrast, metal, size = spec
    sc = render_family(f"foil-{foil}", size, rig=rig, seed=1, print=print_name, contrast=contrast, metal=metal)
    truth = sc.foil_mask
    t0 = time.perf_counter()
    auto = extract_foil(sc.stack)
    seconds = time.perf_counter() - t0
    stack = extract_foil(sc.stack, method="stack")
    seed = extract_foil(sc.stack, method="seed")
    err, unsure, err_mask, mis_conf, offset, reason, stderr = (None,) * 7
    moves = parts = (None, None)
    l2_err = l2_unsure = None
    if auto.mask.any():
        normals, depth = foil_relief(sc.stack), None  # the pipeline's relief (session 9: L2)
        mis = foil_misalignment(auto.coverage, normals, pixel_size_mm=sc.pixel_size_mm, support=auto.support)
        p_normals, p_depth = primary_relief(sc.stack)
        prim = foil_misalignment(auto.coverage, p_normals, pixel_size_mm=sc.pixel_size_mm, support=auto.support,
                                 depth=p_depth)  # the pipeline's relief in session 9 before foil_relief
        l2_err, l2_unsure = _offset_error(prim, sc.foil_offset_mm), bool(prim.uncertain)
        unsure, mis_conf, offset = bool(mis.uncertain), round(mis.confidence, 3), round(mis.offset_px, 2)
        reason, stderr = mis.reason, round(mis.stderr_mm, 3)
        err = _offset_error(mis, sc.foil_offset_mm)
        by_mask = foil_misalignment(auto.mask, normals, pixel_size_mm=sc.pixel_size_mm, depth=depth)
        err_mask = _offset_error(by_mask, sc.foil_offset_mm)
        unsupported = foil_misalignment(auto.coverage, normals, pixel_size_mm=sc.pixel_size_mm, depth=depth)
        moves = (_shift_gap(mis, unsupported), _shift_gap(mis, by_mask))
        # which part fails (session 8): the outline against the true relief, the true outline against the pipeline's
        parts = (_offset_error(foil_misalignment(auto.coverage, sc.depth_mm.astype(np.float32), pixel_size_mm=sc.pixel_size_mm,
                                                 support=auto.support), sc.foil_offset_mm),
                 _offset_error(foil_misalignment(truth, normals, pixel_size_mm=sc.pixel_size_mm, depth=depth),
                               sc.foil_offset_mm))
    candidate = auto.mask if auto.candidate is None else auto.candidate
    return {"family": f"foil-{foil}", "rig": rig, "print": print_name, "contrast": contrast, "metal": metal,
            "size": size, "iou": round(iou(auto.mask, truth), 3), "iou_stack": round(iou(stack.mask, truth), 3),
            "iou_seed": round(iou(seed.mask, truth), 3), "area_ratio": round(auto.area_px / max(int(truth.sum()), 1), 3),
            "candidate_area_ratio": round(int(candidate.sum()) / max(int(truth.sum()), 1), 3),
            "mis_err_mm": err, "mis_uncertain": unsure, "mis_confidence": mis_conf, "mis_offset_px": offset,
            "mis_reason": reason, "mis_stderr_mm": stderr, "mis_err_primary_mm": l2_err, "mis_uncertain_primary": l2_unsure,
            "mis_move_support_mm": moves[0], "mis_move_mask_mm": moves[1],
            "mis_err_true_relief_mm": parts[0], "mis_err_true_outline_mm": parts[1],
            "mis_err_mask_mm": err_mask, "confidence": None if auto.confidence is None else round(auto.confidence, 3),
            "verdict": auto.verdict, "seconds": round(seconds, 3)}


def primary_relief(stack) -> tuple[np.ndarray, np.ndarray]:
    """The default method's normals of the grey stack and their depth over the solved pixels (mm): the relief the
    pipeline measured the misalignment against in session 9 until :func:`algorithms.pipeline.foil_relief`."""
    from algorithms.integrate import depth_from_normals
    from algorithms.pipeline import Options

    grey = stack.as_grey()
    res = solve(grey, Options().methods[0])
    valid = grey.solve_mask() & (res.albedo > 0)
    return res.normals, depth_from_normals(res.normals, mask=valid, pixel_size_mm=grey.pixel_size_mm)


def _count_within(rows: list[dict], col: str, bound: float = 0.05) -> int:
    """Cells with IoU >= 0.85 whose misalignment error ``col`` is within ``bound`` mm (issue #10).

    A match flagged ``uncertain`` does not count, however close it came (``mis_uncertain``: the
    sub-pixel outline's; the binary mask's flag is not recorded, so ``mis_err_mask_mm`` counts
    every run).
    """
    unsure = UNSURE.get(col)
    return int(sum(r.get(col) is not None and r[col] <= bound and not (unsure and r.get(unsure))
                   for r in rows if r["iou"] >= 0.85))


#: the uncertain flag of each misalignment error column that records one
UNSURE = {"mis_err_mm": "mis_uncertain", "mis_err_primary_mm": "mis_uncertain_primary"}


def _confident_wrong(rows: list[dict], col: str = "mis_err_mm") -> int:
    """Cells with IoU >= 0.85 whose misalignment error ``col`` exceeds 0.05 mm although the match is trusted."""
    return int(sum(r.get(col) is not None and r[col] > 0.05 and not r.get(UNSURE[col]) for r in rows if r["iou"] >= 0.85))


#: IoU bound of the auto method per rig (issue #10): ring24 0.85, the 4-light rigs 0.7
IOU_BOUND = {"ring24": 0.85, "quad4": 0.7, "scanner4": 0.7}


def _worst(rows: list[dict], rig: str) -> dict:
    """The ``WORST`` row of a rig, with the counts of cells meeting each bound of issue #10."""
    own = [r for r in rows if r["rig"] == rig]
    errs = [r["mis_err_mm"] for r in own if r["mis_err_mm"] is not None and r["iou"] >= 0.85]
    return {"family": "WORST", "rig": rig, "iou": min(r["iou"] for r in own),
            "iou_stack": min(r["iou_stack"] for r in own), "iou_seed": min(r["iou_seed"] for r in own),
            "area_ratio": max(r["area_ratio"] for r in own),
            "candidate_area_ratio": max(r["candidate_area_ratio"] for r in own),
            "mis_err_mm": max(errs) if errs else None,
            "mis_err_confident_mm": max((r["mis_err_mm"] for r in own if r["mis_err_mm"] is not None
                                         and r["iou"] >= 0.85 and not r.get("mis_uncertain")), default=None),
            "confidence": min((r["confidence"] for r in own if r["confidence"] is not None), default=None),
            "uncertain": sum(r["verdict"] != "foil" for r in own), "seconds": max(r["seconds"] for r in own),
            "cells": len(own), "cells_iou_ok": int(sum(r["iou"] >= IOU_BOUND[rig] for r in own)),
            "cells_iou_085": int(sum(r["iou"] >= 0.85 for r in own)),
            "cells_mis_ok": _count_within(own, "mis_err_mm"),
            "cells_mis_mask_ok": _count_within(own, "mis_err_mask_mm"),
            "cells_mis_uncertain": int(sum(bool(r.get("mis_uncertain")) for r in own if r["iou"] >= 0.85)),
            "cells_mis_confident_wrong": _confident_wrong(own),
            "cells_mis_primary_ok": _count_within(own, "mis_err_primary_mm"),
            "cells_mis_primary_confident_wrong": _confident_wrong(own, "mis_err_primary_mm"),
            "cells_mis_true_relief_ok": _count_within(own, "mis_err_true_relief_mm"),
            "cells_mis_true_outline_ok": _count_within(own, "mis_err_true_outline_mm"),
            "cells_area_ok": int(sum(r["candidate_area_ratio"] <= 2.0 for r in own)),
            "worst_cell": min(own, key=lambda r: r["iou"])["family"] + " " + " ".join(
                min(own, key=lambda r: r["iou"])[c] for c in ("print", "contrast", "metal"))}


def _specs(quick: bool) -> list[tuple]:
    """Every foil type x print x contrast on each rig (silver), plus gold and colour on ring24 text."""
    size = 128 if quick else 256
    prints = ("text", "halftone") if quick else PRINTS
    specs = [(foil, rig, p, c, "silver", size) for rig in RIGS for foil in FOIL_TYPES for p in prints for c in CONTRASTS]
    specs += [(foil, "ring24", "text", c, metal, size) for foil in FOIL_TYPES for c in CONTRASTS for metal in ("gold", "colour")]
    return specs


RIGS = ("ring24", "quad4", "scanner4")
RESULTS = Path(__file__).parent / "results"


def accuracy_rows(quick: bool = False, jobs: int | None = None, out: Path | None = None) -> list[dict]:
    """The foil x print x contrast x rig matrix (module docstring); ``quick``: 128 px, two prints.

    Cells run in ``jobs`` processes (default: the CPU count, at most 4), each
    printed as it finishes (``[i/n] ...``, elapsed seconds); the rows so far
    are rewritten to ``out`` (default ``bench/results/foil_accuracy.json``)
    after every cell, so a run cut short keeps what it measured.
    """
    specs = _specs(quick)
    jobs = jobs or min(4, os.cpu_count() or 1)
    out = out or RESULTS / ("foil_accuracy_quick.json" if quick else "foil_accuracy.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    t0, rows = time.perf_counter(), [None] * len(specs)
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        for n, (i, r) in enumerate(pool.imap_unordered(_indexed_cell, list(enumerate(specs))), 1):
            rows[i] = r
            print(f"foil [{n}/{len(specs)}] {time.perf_counter() - t0:.0f}s {r['rig']} {r['family']} {r['print']} "
                  f"{r['contrast']} {r['metal']}: IoU {r['iou']} (stack {r['iou_stack']}, seed {r['iou_seed']}), "
                  f"area {r['area_ratio']}, mis err {r['mis_err_mm']}, conf {r['confidence']} {r['verdict']}", flush=True)
            _write(out, [x for x in rows if x is not None], quick, time.perf_counter() - t0, done=False)
    rows += [_worst(rows, rig) for rig in RIGS]
    _write(out, rows, quick, time.perf_counter() - t0, done=True)
    return rows


def _indexed_cell(item: tuple[int, tuple]) -> tuple[int, dict]:
    return item[0], _cell(item[1])


def _write(path: Path, rows: list[dict], quick: bool, wall_s: float, done: bool, name: str = "foil_accuracy") -> None:
    doc = {"benchmark": name, "quick": quick, "complete": done, "wall_s": round(wall_s, 1),
           "load_average": os.getloadavg(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=lambda v: v.item() if isinstance(v, np.generic) else str(v)))
    tmp.replace(path)


#: frame sizes (h, w) of ``resolution_rows``: 2.25, 5 and 12.3 MP
RESOLUTIONS = ((1500, 1500), (2048, 2448), (3000, 4096))


def tiled_scene(shape: tuple[int, int], tile: int = 512):
    """A zoo foil scene (sparkle foil on halftone, distant24, seed 1) tiled to ``shape``.

    Distant lights make a tiled stack a valid scene (each tile the same part
    under the same lights), with its foil mask tiled alike; rendering 12 MP
    directly would take minutes. Returns ``(stack, foil_mask)``.
    """
    from algorithms.stack import ImageStack

    sc = render_family("foil-sparkle", tile, rig="distant24", seed=1, print="halftone", contrast="dark")
    reps = (-(-shape[0] // tile), -(-shape[1] // tile))
    frames = np.tile(sc.stack.frames, (1, *reps))[:, :shape[0], :shape[1]]
    truth = np.tile(sc.foil_mask, reps)[:shape[0], :shape[1]]
    return ImageStack(np.ascontiguousarray(frames), sc.stack.lights, meta=dict(sc.stack.meta)), truth


def resolution_rows(sizes=RESOLUTIONS, repeat: int = 3) -> list[dict]:
    """Seconds of ``extract_foil`` (auto, the default) per frame size, and the scaling exponent (issue #15).

    Per size: median wall and CPU seconds of ``repeat`` runs on :func:`tiled_scene`,
    the grid step, IoU against the tiled truth; a last row ``exponent`` =
    slope of log(seconds) over log(pixels) between the smallest and the largest size.
    """
    rows = []
    for shape in sizes:
        stack, truth = tiled_scene(shape)
        extract_foil(stack)  # warm-up
        wall, cpu = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            res = extract_foil(stack)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        mp = shape[0] * shape[1] / 1e6
        rows.append({"case": "resolution", "size": f"{stack.k}x{shape[0]}x{shape[1]}", "mp": round(mp, 2),
                     "median_s": round(float(np.median(wall)), 3), "cpu_s": round(float(np.median(cpu)), 3),
                     "grid_step": res.stats["grid_step"], "iou": round(iou(res.mask, truth), 3),
                     "verdict": res.verdict, "load_average": round(os.getloadavg()[0], 1)})
        del stack, truth
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        rows.append({"case": "exponent", "size": f"{a['size']} -> {b['size']}",
                     "median_s": round(float(np.log(b["median_s"] / a["median_s"]) / np.log(b["mp"] / a["mp"])), 3),
                     "cpu_s": round(float(np.log(b["cpu_s"] / a["cpu_s"]) / np.log(b["mp"] / a["mp"])), 3)})
    return rows


def station_scene(shape: tuple[int, int] = (2048, 2448), up: int = 4, seed: int = 3):
    """A station-sized ring24 near-field carton (rect foil offset (0.3, 0) mm, 12 bit, noise 0.002).

    Rendered at ``shape / up`` with 0.1 mm pixels and up-sampled ``up`` x (bilinear), as the simulated
    camera up-samples its renders for industrial sensors; the near-field ring is the rig's at the
    sensor's pixel size (``0.1 / up`` mm, the same field of view in mm). Returns ``(stack, truth mask,
    pixel size mm, true offset mm)``.
    """
    import cv2

    from algorithms.render.rigs import rig_lights
    from algorithms.stack import ImageStack

    h, w = shape[0] // up, shape[1] // up
    sc = carton((h, w), rig="ring24", pixel_size_mm=0.1, foil_offset_mm=(0.3, 0.0), bits=12, noise_sigma=0.002,
                seed=seed)
    size = (shape[1], shape[0])
    frames = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_LINEAR) for f in sc.stack.frames])
    truth = cv2.resize(sc.foil_mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    ps = 0.1 / up
    lights = rig_lights("ring24", shape, ps)
    return ImageStack(frames.astype(np.float32), lights, meta={"pixel_size_mm": ps}), truth, ps, (0.3, 0.0)


def station_rows(repeat: int = 3, methods=("stack", "auto")) -> list[dict]:
    """The foil stage of the station path at 2448 x 2048 (issue #15): per method, median wall and CPU
    seconds of ``extract_foil``, of ``foil_misalignment`` from its ``coverage`` and ``support`` and the L2
    normal map (integrating the foil's box), and of the same from the depth the pipeline has already
    integrated (``depth=``, ``misalignment_depth``); IoU and misalignment error (mm)."""
    from algorithms.integrate import depth_from_normals

    stack, truth, ps, offset = station_scene()
    normals = solve(stack, "l2").normals
    depth = depth_from_normals(normals, pixel_size_mm=ps)
    rows = []
    for method in methods:
        times = {"extract": ([], []), "misalignment": ([], []), "misalignment_depth": ([], [])}
        for i in range(repeat + 1):  # the first run warms up
            t0, c0 = time.perf_counter(), time.process_time()
            res = extract_foil(stack, method=method)
            t1, c1 = time.perf_counter(), time.process_time()
            mis = foil_misalignment(res.coverage, normals, pixel_size_mm=ps, support=res.support)
            t2, c2 = time.perf_counter(), time.process_time()
            foil_misalignment(res.coverage, normals, pixel_size_mm=ps, support=res.support, depth=depth)
            t3, c3 = time.perf_counter(), time.process_time()
            if i:
                for key, (wall, cpu) in (("extract", (t1 - t0, c1 - c0)), ("misalignment", (t2 - t1, c2 - c1)),
                                         ("misalignment_depth", (t3 - t2, c3 - c2))):
                    times[key][0].append(wall)
                    times[key][1].append(cpu)
        err = None if mis.dx_mm is None else round(float(np.hypot(mis.dx_mm - offset[0], mis.dy_mm - offset[1])), 4)
        row = {"case": "station", "size": "x".join(str(v) for v in stack.frames.shape), "method": method}
        for key, (wall, cpu) in times.items():
            row[f"{key}_s"] = round(float(np.median(wall)), 3)
            row[f"{key}_cpu_s"] = round(float(np.median(cpu)), 3)
        row.update({"iou": round(iou(res.mask, truth), 4), "mis_err_mm": err, "mis_uncertain": bool(mis.uncertain),
                    "load_average": round(os.getloadavg()[0], 1)})
        rows.append(row)
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = []
    size = 1000 if quick else 1500
    sc = carton(size, rig="ring24", foil_shape="star", foil_offset_mm=(0.3, 0.0), seed=1)
    nbytes = sc.stack.frames.nbytes
    for method in ("auto", "stack", "seed"):
        m = measure(lambda: extract_foil(sc.stack, method=method), repeat=3 if quick else 5)
        res = extract_foil(sc.stack, method=method)
        rows.append({"case": "speed", "rig": "ring24", "shape": "star", "size": f"{sc.stack.k}x{size}x{size}",
                     "method": method, "median_s": m["median_s"], "peak_x_stack": round(m["peak_bytes"] / nbytes, 3),
                     "iou": round(iou(res.mask, sc.foil_mask), 3)})
    shapes = ("rect", "star") if quick else ("rect", "circle", "ring", "star", "text")
    truth = (0.30, 0.0)
    for rig in ("ring24", "quad4"):
        for shape in shapes:
            sc = carton(384, rig=rig, foil_shape=shape, foil_offset_mm=truth, seed=2, noise_sigma=0.002, bits=12)
            normals = solve(sc.stack, "l2").normals
            ours = extract_foil(sc.stack, normals=normals)
            seed = extract_foil(sc.stack, method="seed")
            mis = foil_misalignment(ours.mask if ours.coverage is None else ours.coverage, normals, pixel_size_mm=sc.pixel_size_mm,
                                    support=ours.support)
            err = None if mis.dx_mm is None else float(np.hypot(mis.dx_mm - truth[0], mis.dy_mm - truth[1]))
            rows.append({"case": "accuracy", "rig": rig, "shape": shape, "size": f"{sc.stack.k}x384x384",
                         "iou": round(iou(ours.mask, sc.foil_mask), 3), "iou_seed": round(iou(seed.mask, sc.foil_mask), 3),
                         "dx_mm": mis.dx_mm and round(mis.dx_mm, 3), "dy_mm": mis.dy_mm and round(mis.dy_mm, 3),
                         "mis_err_mm": err and round(err, 3), "confidence": round(mis.confidence, 2)})
    return rows


def markdown(doc: dict) -> str:
    """The docs/foil.md tables of a ``foil_accuracy.json`` document: bounds per rig, then every cell."""
    rows = doc["rows"]
    lines = ["| rig | cells | IoU >= bound | worst IoU (cell) | mis. err <= 0.05 mm, not uncertain (of IoU >= 0.85) "
             "| worst mis. err mm | worst not uncertain | match uncertain | confidently wrong | from the binary mask "
             "| true relief / true outline | primary (auto) relief: ok / confidently wrong | largest area / truth (candidate) "
             "| uncertain |",
             "| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for w in (r for r in rows if r["family"] == "WORST"):
        lines.append(f"| {w['rig']} (bound {IOU_BOUND[w['rig']]}) | {w['cells']} | {w['cells_iou_ok']} | {w['iou']:.3f} "
                     f"({w['worst_cell']}) | {w['cells_mis_ok']} / {w['cells_iou_085']} | {w['mis_err_mm']} | "
                     f"{w.get('mis_err_confident_mm')} | "
                     f"{w.get('cells_mis_uncertain', '')} | {w.get('cells_mis_confident_wrong', '')} | "
                     f"{w.get('cells_mis_mask_ok', '')} / {w['cells_iou_085']} | "
                     f"{w.get('cells_mis_true_relief_ok', '')} / {w.get('cells_mis_true_outline_ok', '')} | "
                     f"{w.get('cells_mis_primary_ok', '')} / {w.get('cells_mis_primary_confident_wrong', '')} | "
                     f"{w['candidate_area_ratio']:.2f} | {w['uncertain']} |")
    cols = ("rig", "family", "print", "contrast", "metal", "iou", "iou_stack", "iou_seed", "area_ratio", "mis_err_mm",
            "mis_uncertain", "mis_err_primary_mm", "mis_uncertain_primary", "mis_stderr_mm", "mis_offset_px", "mis_confidence",
            "mis_err_mask_mm", "mis_move_support_mm",
            "mis_move_mask_mm", "mis_err_true_relief_mm", "mis_err_true_outline_mm", "confidence", "verdict", "seconds")
    lines += ["", "| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        if r["family"] != "WORST":
            lines.append("| " + " | ".join(str(r.get(c)).removeprefix("foil-") for c in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.bench_foil accuracy|resolution`` (the sections ``python -m bench foil`` does not run)."""
    import argparse

    from bench.__main__ import _table

    ap = argparse.ArgumentParser(prog="python -m bench.bench_foil", description=main.__doc__)
    ap.add_argument("what", choices=("accuracy", "resolution", "station", "markdown"),
                    help="accuracy: the zoo matrix (accuracy_rows); resolution: auto seconds at 2.25, 5 and 12.3 MP; "
                         "station: extraction and misalignment at 2448 x 2048 on a ring24 carton, stack and auto; "
                         "markdown: the docs tables from bench/results/foil_accuracy.json")
    ap.add_argument("--quick", action="store_true", help="accuracy: 128 px, two prints")
    ap.add_argument("--jobs", type=int, default=None, help="accuracy: worker processes (default: CPUs, at most 4)")
    ap.add_argument("--repeat", type=int, default=3, help="resolution, station: runs per size (median)")
    args = ap.parse_args(argv)
    if args.what == "markdown":
        name = "foil_accuracy_quick.json" if args.quick else "foil_accuracy.json"
        print(markdown(json.loads((RESULTS / name).read_text())))
        return 0
    if args.what == "accuracy":
        rows = accuracy_rows(args.quick, jobs=args.jobs)
    elif args.what == "station":
        rows = station_rows(repeat=args.repeat)
        RESULTS.mkdir(parents=True, exist_ok=True)
        _write(RESULTS / "foil_station.json", rows, False, 0.0, done=True, name="foil_station")
    else:
        rows = resolution_rows(repeat=args.repeat)
        RESULTS.mkdir(parents=True, exist_ok=True)
        _write(RESULTS / "foil_resolution.json", rows, False, 0.0, done=True, name="foil_resolution")
    print(_table(rows), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
