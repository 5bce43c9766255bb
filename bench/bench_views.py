"""Inspector views, encoders and depth integration on a rendered carton.

``python -m bench views`` (1500 x 1500, the seed report's crop) or
``--quick`` (384 x 384). Rows: median seconds and tracemalloc peak of each
view, of PNG/GIF encoding, and of ``depth_from_normals`` with the DCT solver
(full frame) and the masked solver on three masks (an ellipse, a die-cut
blank with windows, a comb of slits that needs the multigrid stage), with the
depth RMS error against the renderer's ground truth in % of the depth range.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from algorithms import encode, views
from algorithms.integrate import depth_from_normals
from algorithms.render import carton, carton_surface
from bench._util import measure


def _masks(h: int, w: int) -> dict[str, np.ndarray]:
    yy, xx = np.mgrid[0:h, 0:w]
    ellipse = ((xx - w / 2) / (0.48 * w)) ** 2 + ((yy - h / 2) / (0.45 * h)) ** 2 < 1
    blank = np.zeros((h, w), bool)
    blank[int(0.05 * h) : int(0.95 * h), int(0.1 * w) : int(0.9 * w)] = True
    blank[int(0.05 * h) : int(0.2 * h), int(0.1 * w) : int(0.25 * w)] = False  # corner tab cut
    blank[int(0.4 * h) : int(0.5 * h), int(0.3 * w) : int(0.7 * w)] = False  # window
    comb = np.ones((h, w), bool)
    step = max(8, w // 30)
    comb[int(0.07 * h) :, ::step] = False
    comb[int(0.07 * h) :, 1::step] = False
    return {"ellipse": ellipse, "die-cut": blank, "slits": comb}


def _rms_pct(est: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    labels, count = ndimage.label(mask)
    diff = (est - truth).astype(np.float64)
    off = ndimage.mean(diff, labels, np.arange(1, count + 1))
    err = diff[mask] - np.asarray(off)[labels[mask] - 1]
    return float(100 * np.sqrt(np.mean(err**2)) / np.ptp(truth[mask]))


def run(quick: bool) -> list[dict]:
    size = 384 if quick else 1500
    rep = 3 if quick else 5
    surf = carton_surface(size, pixel_size_mm=0.05)
    n, ps, depth_gt = surf.normals, surf.pixel_size_mm, surf.depth_mm
    mask = np.ones(surf.shape, bool)
    depth = depth_from_normals(n, pixel_size_mm=ps)
    rgb8 = views.normal_rgb(n)
    rgb16 = views.normal_rgb(n, bits=16)
    frames = carton(size, rig="ring24", cast_shadows=False).stack.frames
    rows: list[dict] = []

    def add(name: str, fn, repeat: int = rep, **extra) -> None:
        r = measure(fn, repeat=repeat, warmup=1 if repeat > 1 else 0)
        rows.append({"what": name, "size": f"{size}x{size}", "median_s": r["median_s"], "peak_MB": r["peak_bytes"] / 2**20, **extra})

    add("normal_rgb 8-bit", lambda: views.normal_rgb(n, mask=mask))
    add("normal_rgb 16-bit", lambda: views.normal_rgb(n, bits=16, mask=mask))
    add("sobel_view", lambda: views.sobel_view(n, mask=mask))
    add("curvature_view (sigma 1)", lambda: views.curvature_view(n, mask=mask, pixel_size_mm=ps))
    ellipse = _masks(*surf.shape)["ellipse"]
    add("sobel_view (ellipse mask)", lambda: views.sobel_view(n, mask=ellipse))
    add("curvature_view (ellipse mask)", lambda: views.curvature_view(n, mask=ellipse, pixel_size_mm=ps))
    add("albedo_view", lambda: views.albedo_view(surf.albedo, mask=mask))
    add("depth_view", lambda: views.depth_view(depth, mask=mask))
    add("shaded_relief", lambda: views.shaded_relief(depth, mask=mask, pixel_size_mm=ps))
    add("thumbnail 256", lambda: views.thumbnail(rgb8, 256))
    add("png normal 8-bit", lambda: encode.png(rgb8), bytes=len(encode.png(rgb8)))
    add("png normal 16-bit", lambda: encode.png(rgb16), bytes=len(encode.png(rgb16)))
    add(f"stack_gif {frames.shape[0]} frames, 512", lambda: views.stack_gif(frames), repeat=max(1, rep - 2),
        bytes=len(views.stack_gif(frames)))
    add("depth dct (full frame)", lambda: depth_from_normals(n, pixel_size_mm=ps, method="dct"),
        rms_pct_of_range=_rms_pct(depth, depth_gt, mask))
    for name, m in _masks(*surf.shape).items():
        est = depth_from_normals(n, mask=m, pixel_size_mm=ps, method="sparse")
        add(f"depth sparse ({name}, {int(m.sum())} px)", lambda m=m: depth_from_normals(n, mask=m, pixel_size_mm=ps, method="sparse"),
            repeat=1 if not quick else 2, rms_pct_of_range=_rms_pct(est, depth_gt, m))
    return rows
