"""Foil extraction on carton renders: time, peak memory, IoU; misalignment accuracy.

Issue #4 targets: 24 frames of 1500 x 1500 in <= 0.5 s with peak memory <= 2x
the stack (the seed report: 5 s, 2x); IoU >= 0.8 for the stack method on
ring24 and quad4 renders (IoU of the seed method reported); misalignment of a
0.30 mm offset at 0.05 mm/px within 0.05 mm. Rows:

* ``speed``  ``extract_foil`` on a 24 x 1500 x 1500 ring24 render (star foil), both
  methods: median time, ``peak_x_stack`` = traced peak / stack bytes, IoU
* ``accuracy`` 384 x 384 renders (12-bit, noise 0.002), each rig x foil shape, foil offset
  (0.30, 0) mm: IoU of both methods, and the misalignment measured from the stack method's
  mask and the L2 normal map (``dx_mm``, ``dy_mm``, error vs the truth)

Run: ``.venv/bin/python -m bench foil`` (``--quick``: 1000 x 1000, fewer shapes).
"""

from __future__ import annotations

import numpy as np

from algorithms.foil import extract_foil, foil_misalignment, iou
from algorithms.normals import solve
from algorithms.render import carton
from bench._util import measure


def run(quick: bool = False) -> list[dict]:
    rows = []
    size = 1000 if quick else 1500
    sc = carton(size, rig="ring24", foil_shape="star", foil_offset_mm=(0.3, 0.0), seed=1)
    nbytes = sc.stack.frames.nbytes
    for method in ("stack", "seed"):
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
            ours = extract_foil(sc.stack, method="stack", normals=normals)
            seed = extract_foil(sc.stack, method="seed")
            mis = foil_misalignment(ours.mask, normals, pixel_size_mm=sc.pixel_size_mm)
            err = None if mis.dx_mm is None else float(np.hypot(mis.dx_mm - truth[0], mis.dy_mm - truth[1]))
            rows.append({"case": "accuracy", "rig": rig, "shape": shape, "size": f"{sc.stack.k}x384x384",
                         "iou": round(iou(ours.mask, sc.foil_mask), 3), "iou_seed": round(iou(seed.mask, sc.foil_mask), 3),
                         "dx_mm": mis.dx_mm and round(mis.dx_mm, 3), "dy_mm": mis.dy_mm and round(mis.dy_mm, 3),
                         "mis_err_mm": err and round(err, 3), "confidence": round(mis.confidence, 2)})
    return rows
