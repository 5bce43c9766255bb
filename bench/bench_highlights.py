"""Highlight removal (Sun et al. 2017) on 640 x 480 dichromatic renders: time, memory, accuracy.

Issue #4 target: 640 x 480 processed in <= 1 s including region filling, the
highlight-pixel count reduced >= 10x and the PSNR of the recovered diffuse
image >= 30 dB. Rows, one per render seed (8-bit, noise-free unless stated):

* ``total_s``       median wall time of :func:`remove_highlights` (detection, separation, filling, recount)
* ``separation_s`` / ``fill_s`` their split in that call (from ``stats``)
* ``before`` / ``after`` / ``reduction``  the paper's figure of merit
* ``psnr_in`` / ``psnr_out``  PSNR (dB) of the input / the result against the true diffuse image
* ``gt_spec_px``    pixels whose true specular weight exceeds 0.02 (for scale)
* ``filled_px``     pixels restored by region filling
* ``peak_mb``       traced peak allocation of the call

Run: ``.venv/bin/python -m bench highlights`` (``--quick``: 2 seeds, 3 repeats).
"""

from __future__ import annotations

from algorithms.highlights import remove_highlights
from algorithms.render.dichromatic import dichromatic_scene, psnr
from bench._util import measure


def run(quick: bool = False) -> list[dict]:
    cases = [(0, 0.0), (1, 0.0)] if quick else [(0, 0.0), (1, 0.0), (2, 0.0), (6, 0.0), (5, 0.003)]
    rows = []
    for seed, noise in cases:
        s = dichromatic_scene((480, 640), seed=seed, noise=noise)
        kw = {"noise_sigma": noise} if noise else {}
        m = measure(lambda: remove_highlights(s.image, **kw), repeat=3 if quick else 7)
        res = remove_highlights(s.image, **kw)
        rows.append({
            "seed": seed,
            "noise": noise,
            "total_s": m["median_s"],
            "separation_s": res.stats["separation_s"],
            "fill_s": res.stats["fill_s"],
            "before": res.highlights_before,
            "after": res.highlights_after,
            "reduction": round(res.reduction, 1) if res.highlights_after else "inf",
            "psnr_in": round(psnr(s.image, s.diffuse), 2),
            "psnr_out": round(psnr(res.diffuse, s.diffuse), 2),
            "gt_spec_px": int((s.specular > 0.02).sum()),
            "filled_px": int(res.filled.sum()),
            "peak_mb": round(m["peak_bytes"] / 2**20, 1),
        })
    return rows
