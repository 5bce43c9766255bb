"""Pass/fail from a pipeline report and the profile's ``[verdict]`` rules.

Rules (``server.profiles.VerdictConfig``):

``max_foil_misalignment_mm``
    ``report["foil"]["misalignment"]["magnitude_mm"]`` must not exceed it.
``foil_area_mm2 = [min, max]``
    ``report["foil"]["area_mm2"]`` must lie within (inclusive).
``foil_uncertain``
    not a rule but a guard: when the foil detector says its evidence is too
    weak (``report["foil"]["verdict"] == "foil_uncertain"``), the foil rules
    cannot be checked and the verdict is ``fail`` with the detector's reason
    (never ``pass`` on a foil nobody found).
``foil_misalignment_uncertain``
    a guard too: a misalignment that was measured but whose match is not
    trustworthy (``report["foil"]["misalignment"]["uncertain"]``: a second
    match nearly as good, the best shift on the search border, edges of one
    direction only) fails the misalignment rule with its reason instead of
    passing on a number nobody can vouch for.
``foil_coverage = [min, max]``
    ``report["foil"]["area_px"]`` over the part's (mask) pixels must lie within
    (inclusive): scale-free, so one limit serves every frame size of a layout;
    a partly stamped foil falls below it.
``min_valid_fraction``
    valid (solved, non-zero-albedo) pixels of the primary method over the
    mask pixels must reach it.
``max_dent_depth_mm``
    ``report["dent"]["depth_mm"]`` (:mod:`algorithms.dents`: the deepest pit
    of the integrated height map on the embossing the foil sits on, below
    its morphological closing) must not exceed it; skipped without depth,
    foil or pixel size.

A rule whose measurement is missing from the report (no foil requested, no
pixel size known) is listed as ``skipped``, not failed. The verdict is
``pass`` when at least one rule was checked and all passed, ``fail`` when any
failed, and ``None`` when nothing could be checked.
"""

from __future__ import annotations

__all__ = ["evaluate"]


def _get(d: dict | None, *keys):
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def _ratio(part, whole) -> float | None:
    return part / whole if whole and part is not None else None


def evaluate(report: dict, rules, recipe: str | None = None) -> tuple[str | None, dict]:
    """Apply ``rules`` to ``report``.

    Parameters
    ----------
    report : dict
        ``algorithms.pipeline.run(...).report``.
    rules : VerdictConfig or None
        The limits in force: the profile's ``[verdict]``, or a recipe's
        (``StationProfile.verdict_for``); ``None`` checks nothing.
    recipe : str, optional
        The recipe the part was processed with, recorded as ``metrics["recipe"]``
        (``None``: the profile's own ``[processing]`` and ``[verdict]``).

    Returns
    -------
    verdict : {"pass", "fail"} or None
    metrics : dict
        ``recipe`` and ``limits`` (the rules applied, as a dict), the measured values
        (``foil_misalignment_mm``, ``foil_area_mm2``, ``valid_fraction``, ...), ``checks`` (one entry per rule: ``rule``,
        ``value``, ``limit``, ``ok``) and ``reasons`` (plain-words failures).
    """
    method = report.get("method")
    mask_px = _get(report, "inputs", "mask_pixels")
    valid_px = _get(report, "stats", method, "valid_pixels")
    metrics: dict = {
        "recipe": recipe,
        "limits": None if rules is None else rules.model_dump(),
        "method": method,
        "valid_fraction": _ratio(valid_px, mask_px),
        "foil_area_mm2": _get(report, "foil", "area_mm2"),
        "foil_area_px": _get(report, "foil", "area_px"),
        "foil_coverage": _ratio(_get(report, "foil", "area_px"), mask_px),
        "foil_misalignment_mm": _get(report, "foil", "misalignment", "magnitude_mm"),
        "foil_dx_mm": _get(report, "foil", "misalignment", "dx_mm"),
        "foil_dy_mm": _get(report, "foil", "misalignment", "dy_mm"),
        "slope_deg_mean": _get(report, "stats", method, "slope_deg_mean"),
        "dent_depth_mm": _get(report, "dent", "depth_mm") if _get(report, "dent", "region_px") else None,
    }
    checks, reasons = [], []

    def check(rule: str, value, limit, ok_fn, fail_text: str):
        if value is None or limit is None:
            checks.append({"rule": rule, "value": value, "limit": limit, "ok": None, "skipped": True})
            return
        ok = bool(ok_fn(value, limit))
        checks.append({"rule": rule, "value": value, "limit": limit, "ok": ok, "skipped": False})
        if not ok:
            reasons.append(fail_text.format(value=value, limit=limit))

    if rules is not None:
        check("max_foil_misalignment_mm", metrics["foil_misalignment_mm"], rules.max_foil_misalignment_mm,
              lambda v, lim: v <= lim, "foil misaligned by {value:.3f} mm (tolerance {limit} mm)")
        unsure = metrics["foil_misalignment_mm"] is not None and _get(report, "foil", "misalignment", "uncertain")
        if unsure and rules.max_foil_misalignment_mm is not None:
            checks.append({"rule": "foil_misalignment_uncertain", "value": metrics["foil_misalignment_mm"],
                           "limit": rules.max_foil_misalignment_mm, "ok": False, "skipped": False})
            reasons.append("foil misalignment uncertain: "
                           f"{_get(report, 'foil', 'misalignment', 'reason') or 'ambiguous match'}")
        area = rules.foil_area_mm2
        check("foil_area_mm2", metrics["foil_area_mm2"], list(area) if area is not None else None,
              lambda v, lim: lim[0] <= v <= lim[1], "foil area {value:.1f} mm2 outside {limit} mm2")
        cover = rules.foil_coverage
        check("foil_coverage", metrics["foil_coverage"], list(cover) if cover is not None else None,
              lambda v, lim: lim[0] <= v <= lim[1], "foil covers {value:.1%} of the part, outside {limit}")
        check("min_valid_fraction", metrics["valid_fraction"], rules.min_valid_fraction,
              lambda v, lim: v >= lim, "only {value:.1%} of the part solved (minimum {limit:.0%})")
        check("max_dent_depth_mm", metrics["dent_depth_mm"], rules.max_dent_depth_mm,
              lambda v, lim: v <= lim, "dent {value:.3f} mm deep in the embossing (limit {limit} mm)")
    metrics["foil_confidence"] = _get(report, "foil", "confidence")
    metrics["foil_uncertain"] = _get(report, "foil", "verdict") == "foil_uncertain"
    if metrics["foil_uncertain"]:
        checks.append({"rule": "foil_uncertain", "value": metrics["foil_confidence"], "limit": None, "ok": False,
                       "skipped": False})
        reasons.append(f"foil uncertain: {_get(report, 'foil', 'reason') or 'weak evidence'}")
    metrics["checks"] = checks
    metrics["reasons"] = reasons
    evaluated = [c for c in checks if not c["skipped"]]
    verdict = None if not evaluated else ("fail" if reasons else "pass")
    return verdict, metrics
