"""Highlight removal on 640 x 480 colour renders: time, memory, accuracy (``python -m bench highlights``).

Two tables, both against the renders' true diffuse images:

* :func:`run` rows ``smooth seed N``: the smooth dichromatic renders of issue #4
  (:func:`algorithms.render.dichromatic.dichromatic_scene`), default method and
  the paper's (``method=paper``: Tan & Ikeuchi + Criminisi) for comparison;
* :func:`accuracy_rows`: the colour zoo (:data:`algorithms.render.dichromatic.ZOO_FAMILIES`:
  textured varnished print with glossy spheres under warm / cool / white LEDs and
  sensor noise 0-0.02, and the smooth families), one row per family and seed.
  ``bench accuracy`` (issue #10) calls it for its highlight-removal rows.

Columns: ``psnr_in`` / ``psnr_out`` (dB, input / result against the truth),
``gain_db``, ``before`` / ``after`` (the paper's figure of merit, highlight pixels
by its detector), ``seconds`` (median wall time of :func:`remove_highlights`), ``cpu_s`` (process CPU
time of one call: on a loaded machine closer to the quiet wall time than ``seconds``),
``illuminant`` (how the light colour was obtained), ``confidence`` (mean over
the changed pixels), ``peak_mb`` (traced peak allocation, run only).

:func:`run` also has rows ``... refine_rounds=0``: the field without its
refinement (the default before the noisy-print work) on the print families, for
comparison (not in :func:`accuracy_rows`, which is the default).

Issue #10 targets: never ``psnr_out < psnr_in``; >= 30 dB on the textured print
families with noise and non-white light; >= 35 dB on the smooth families;
<= 1 s at 640 x 480. Timings on a shared machine are noisy.
"""

from __future__ import annotations

import time

from algorithms.highlights import remove_highlights
from algorithms.render.dichromatic import ZOO_FAMILIES, dichromatic_scene, psnr, zoo_scene
from bench._util import measure


def _row(name: str, scene, repeat: int, **params) -> dict:
    m = measure(lambda: remove_highlights(scene.image, **params), repeat=repeat, warmup=0)
    c0 = time.process_time()
    res = remove_highlights(scene.image, **params)
    cpu = time.process_time() - c0
    p_in, p_out = psnr(scene.image, scene.diffuse), psnr(res.diffuse, scene.diffuse)
    return {
        "case": name,
        "method": res.stats["method"],
        "psnr_in": round(p_in, 2),
        "psnr_out": round(p_out, 2),
        "gain_db": round(p_out - p_in, 2),
        "before": res.highlights_before,
        "after": res.highlights_after,
        "seconds": round(m["median_s"], 3),
        "cpu_s": round(cpu, 3),
        "illuminant": res.stats.get("illuminant_source", "white (paper method)"),
        "confidence": round(res.stats.get("confidence", float("nan")), 3),
        "filled_px": int(res.filled.sum()),
        "peak_mb": round(m["peak_bytes"] / 2**20, 1),
    }


def accuracy_rows(quick: bool = False, *, shape: tuple[int, int] = (480, 640), seeds: tuple[int, ...] | None = None,
                  families: tuple[str, ...] | None = None) -> list[dict]:
    """One row per zoo family x seed: PSNR in/out, highlight px before/after, seconds, illuminant, confidence.

    Parameters
    ----------
    quick : bool
        One seed, one repeat.
    shape : (h, w)
        Render size.
    seeds, families : optional
        Default seeds (1, 2) ((1,) when quick) and every family of ``ZOO_FAMILIES``.
    """
    seeds = seeds if seeds is not None else ((1,) if quick else (1, 2))
    rows = []
    for fam in families or tuple(ZOO_FAMILIES):
        for seed in seeds:
            row = _row(f"{fam} seed {seed}", zoo_scene(fam, shape, seed=seed), repeat=1 if quick else 3)
            row["family"] = fam
            rows.append(row)
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = []
    for seed, noise in [(0, 0.0)] if quick else [(0, 0.0), (1, 0.0), (6, 0.0), (5, 0.003)]:
        s = dichromatic_scene((480, 640), seed=seed, noise=noise)
        for method in ("field", "paper"):
            extra = {"noise_sigma": noise} if noise and method == "paper" else {}
            rows.append(_row(f"smooth seed {seed} noise {noise}", s, 1 if quick else 3, method=method, **extra))
    # the field without its refinement (refine_rounds=0, the default before issue #10's noisy print), seed 1
    for fam in (f for f in ZOO_FAMILIES if f.startswith("print")):
        row = _row(f"{fam} seed 1, refine_rounds=0", zoo_scene(fam, (480, 640), seed=1), 1 if quick else 3,
                   refine_rounds=0)
        row["family"] = fam
        rows.append(row)
    return rows + accuracy_rows(quick)
