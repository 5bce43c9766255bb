"""Accuracy matrix (issue #10): every normal method x every scene-zoo family, worst case, real data.

Sections (the ``section`` column of every row):

* ``normals``: for every family of :data:`algorithms.render.zoo.FAMILIES` at its
  default rig (seed 0), plus the station rigs of a few (``carton-emboss`` on
  quad4, scanner4 and distant24; ``ggx-r0.2-blob`` and ``mixed-board`` on
  ring24 / distant50), each method of :func:`algorithms.normals.available`:
  ``<method>_mean`` and ``<method>_p90``, the mean and 90th percentile of the
  angular error (deg) against the ground-truth normals over the stack mask
  (a pixel a method leaves at zero counts as 90 deg), and ``<method>_s``, the
  solve time (one run, seconds); ``best`` names the method with the lowest
  mean. The row ``family = "WORST"`` holds each method's worst mean and worst
  p90 over the rows above it, and ``<method>_worst_family``, the family (and
  rig) where its mean was worst: the figure the default is chosen by.
* ``real``: the uw-psm photographs (``/work/shared/datasets/uw-psm``, see its
  README): every method on ``buddha`` against ``normals_reference.npy``
  (itself a least-squares estimate: a consistency check, not ground truth),
  and the chrome-sphere calibration against ``lights_reference.txt``
  (``light_err_mean_deg`` / ``light_err_max_deg``). Skipped with a message
  when the folder is missing.
* ``foil`` / ``highlights``: the rows of ``bench.bench_foil.accuracy_rows`` and
  ``bench.bench_highlights.accuracy_rows`` (foil IoU and misalignment per
  foil x print x rig; highlight-removal PSNR per material) when those
  functions exist; their columns are theirs.

Run: ``.venv/bin/python -m bench accuracy`` (256 px; ``--quick``: 96 px) writes
``bench/results/accuracy.json`` and prints a table, one progress line per row
while it runs. ``.venv/bin/python -m bench.bench_accuracy --section foil`` runs
one section (repeatable) and replaces its rows in that JSON, so the sections can
be re-run apart. ``.venv/bin/python -m bench.bench_accuracy --markdown`` turns the
JSON into the tables of ``docs/accuracy.md``. Every row of the normals section
carries ``default_gap``, the default method's mean minus the best mean (deg); the
WORST row carries the largest gap and ``default_within_bound``, the count of rows
within :data:`DEFAULT_GAP_BOUND`. Timings on a shared machine are noisy; the
errors are deterministic.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
import time
from pathlib import Path

import numpy as np

from algorithms.normals import available, solve
from algorithms.pipeline import Options
from algorithms.render.zoo import FAMILIES, render_family

UW_PSM = Path("/work/shared/datasets/uw-psm")
RESULTS = Path(__file__).parent / "results" / "accuracy.json"
#: the pipeline's default normal method: the one the "within 0.3 deg of the best" bound is about
DEFAULT = Options().methods[0]
#: the bound of issue #10 on the default's gap to the best method's mean (deg)
DEFAULT_GAP_BOUND = 0.3
SECTIONS = ("normals", "real", "foil", "highlights")
#: extra (family, rig) rows: the station rigs and near-field vs distant
EXTRA_RIGS = (
    ("carton-emboss", "quad4"),
    ("carton-emboss", "scanner4"),
    ("carton-emboss", "distant24"),
    ("ggx-r0.2-blob", "ring24"),
    ("mixed-board", "distant50"),
)


def angular_errors(normals: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Angular error (deg) per mask pixel; a zero (unsolved) normal counts as 90 deg."""
    n = normals[mask].astype(np.float64)
    t = truth[mask].astype(np.float64)
    norm = np.linalg.norm(n, axis=1) * np.linalg.norm(t, axis=1)
    cos = np.where(norm > 0, np.einsum("ij,ij->i", n, t) / np.maximum(norm, 1e-12), 0.0)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def _score(stack, truth, mask, methods) -> dict:
    row = {}
    for m in methods:
        t0 = time.perf_counter()
        res = solve(stack, m)
        row[f"{m}_s"] = round(time.perf_counter() - t0, 3)
        err = angular_errors(res.normals, truth, mask)
        row[f"{m}_mean"] = round(float(err.mean()), 3)
        row[f"{m}_p90"] = round(float(np.percentile(err, 90)), 3)
    best = min(methods, key=lambda m: row[f"{m}_mean"])
    row.update(best=best, best_mean=row[f"{best}_mean"])
    if DEFAULT in methods:
        row["default_gap"] = round(row[f"{DEFAULT}_mean"] - row["best_mean"], 3)
    return row


def _progress(i: int, n: int, row: dict, methods, t0: float) -> None:
    errs = "  ".join(f"{m} {row[f'{m}_mean']:.2f}/{row[f'{m}_p90']:.2f}" for m in methods)
    print(f"[{i:>2}/{n}] {row['family']:<24} {row['rig']:<9} {errs}  ({time.perf_counter() - t0:.0f} s)", flush=True)


def normal_rows(size: int, methods, *, families=None) -> list[dict]:
    """One row per (family, rig) of the zoo: mean / p90 error and seconds of every method."""
    names = list(FAMILIES) if families is None else list(families)
    cases = [(n, FAMILIES[n].rig) for n in names] + [c for c in EXTRA_RIGS if c[0] in names]
    rows, t0 = [], time.perf_counter()
    for i, (name, rig) in enumerate(cases, 1):
        sc = render_family(name, size, rig=rig, seed=0)
        row = {"section": "normals", "family": name, "rig": rig, "size": size, "kind": FAMILIES[name].kind}
        row.update(_score(sc.stack, sc.normals, sc.mask, methods))
        rows.append(row)
        _progress(i, len(cases), row, methods, t0)
    return rows


def worst_row(rows: list[dict], methods) -> dict:
    """Each method's worst mean and p90 over ``rows``, and the family of its worst mean."""
    out = {"section": "normals", "family": "WORST", "rig": "", "size": rows[0]["size"] if rows else None}
    for m in methods:
        worst = max(rows, key=lambda r: r[f"{m}_mean"])
        out[f"{m}_mean"] = worst[f"{m}_mean"]
        out[f"{m}_p90"] = max(r[f"{m}_p90"] for r in rows)
        out[f"{m}_s"] = max(r[f"{m}_s"] for r in rows)
        out[f"{m}_worst_family"] = f"{worst['family']}@{worst['rig']}"
    best = min(methods, key=lambda m: out[f"{m}_mean"])
    out.update(best=best, best_mean=out[f"{best}_mean"])
    gaps = [r["default_gap"] for r in rows if "default_gap" in r]
    if gaps:
        out["default_gap"] = max(gaps)
        out["default_within_bound"] = f"{sum(g <= DEFAULT_GAP_BOUND for g in gaps)}/{len(gaps)}"
    return out


def real_rows(methods, root: Path = UW_PSM) -> list[dict]:
    """uw-psm rows: methods on buddha vs its reference normals; chrome calibration vs the reference lights."""
    from algorithms.calibrate import chrome_sphere_lights
    from algorithms.lights import load_lights_txt
    from algorithms.stack import load_stack

    if not root.is_dir():
        print(f"real data: {root} is missing, uw-psm rows skipped", flush=True)
        return []
    ref = load_lights_txt(root / "lights_reference.txt")
    rows = []
    truth_path = root / "buddha" / "normals_reference.npy"
    if truth_path.is_file():
        stack = load_stack(root / "buddha", lights=ref).as_grey()
        truth = np.load(truth_path)
        mask = stack.solve_mask() & (np.linalg.norm(truth, axis=-1) > 0.5)
        row = {"section": "real", "family": "uw-psm buddha (vs reference)", "rig": "uw-psm12", "size": stack.shape[1]}
        row.update(_score(stack, truth, mask, methods))
        rows.append(row)
        print(f"real: buddha best {row['best']} {row['best_mean']:.2f} deg", flush=True)
    else:
        print(f"real data: {truth_path} is missing, buddha row skipped", flush=True)
    cal = chrome_sphere_lights(load_stack(root / "chrome", lights=ref))
    cos = np.clip(np.einsum("ij,ij->i", cal.lights.directions, ref.directions), -1, 1)
    err = np.degrees(np.arccos(cos))
    rows.append({"section": "real", "family": "uw-psm chrome calibration", "rig": "uw-psm12", "size": None,
                 "light_err_mean_deg": round(float(err.mean()), 3), "light_err_max_deg": round(float(err.max()), 3)})
    print(f"real: chrome calibration {err.mean():.2f} deg mean, {err.max():.2f} max", flush=True)
    return rows


def section_rows(module: str, section: str, quick: bool) -> list[dict]:
    """Rows of ``bench.<module>.accuracy_rows([quick=...])`` tagged with ``section``, if that function exists."""
    mod = importlib.import_module(f"bench.{module}")
    if not hasattr(mod, "accuracy_rows"):
        print(f"{section}: bench.{module}.accuracy_rows does not exist yet, rows skipped", flush=True)
        return []
    fn = mod.accuracy_rows
    takes_quick = "quick" in inspect.signature(fn).parameters
    rows = fn(quick=quick) if takes_quick else fn()
    print(f"{section}: {len(rows)} rows from bench.{module}.accuracy_rows", flush=True)
    return [{"section": section, **r} for r in rows]


def run(quick: bool = False, sections=SECTIONS) -> list[dict]:
    """The rows of the chosen ``sections`` (default all, in :data:`SECTIONS` order)."""
    methods = available()
    rows: list[dict] = []
    if "normals" in sections:
        rows = normal_rows(96 if quick else 256, methods)
        rows.append(worst_row(rows, methods))
    if "real" in sections:
        rows += real_rows(methods)
    if "foil" in sections:
        rows += section_rows("bench_foil", "foil", quick)
    if "highlights" in sections:
        rows += section_rows("bench_highlights", "highlights", quick)
    return rows


def merge_sections(path: Path, quick: bool, sections) -> dict:
    """Run ``sections`` and replace their rows in the results document at ``path`` (kept in section order)."""
    doc = json.loads(path.read_text()) if path.is_file() else {"benchmark": "accuracy", "rows": []}
    new = run(quick=quick, sections=sections)
    kept = [r for r in doc["rows"] if r.get("section") not in sections]
    doc["rows"] = sorted(kept + new, key=lambda r: SECTIONS.index(r.get("section", "normals")))
    doc.setdefault("sections_run", {}).update({s: time.strftime("%Y-%m-%dT%H:%M:%S") for s in sections})
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(doc, indent=2))
    return doc


def markdown(doc: dict) -> str:
    """Markdown tables (errors, then seconds) of an ``accuracy.json`` document's normals and real rows."""
    rows = [r for r in doc["rows"] if r.get("section") in ("normals", "real") and "best" in r]
    methods = [c[: -len("_mean")] for c in rows[0] if c.endswith("_mean") and c != "best_mean"] if rows else []
    head = "| family | rig | " + " | ".join(f"{m} mean / p90" for m in methods) + " | best |"
    lines = [head, "|" + " --- |" * (len(methods) + 3)]
    for r in rows:
        cells = [f"{r[f'{m}_mean']:.2f} / {r[f'{m}_p90']:.2f}" for m in methods]
        name = f"**{r['family']}**" if r["family"] == "WORST" else r["family"]
        lines.append(f"| {name} | {r['rig']} | " + " | ".join(cells) + f" | {r['best']} |")
    worst = next((r for r in rows if r["family"] == "WORST"), None)
    if worst:
        lines += ["", "Worst family per method: " + ", ".join(f"{m} `{worst[f'{m}_worst_family']}`" for m in methods)]
        if "default_gap" in worst:
            lines += ["", f"Default `{DEFAULT}`: within {DEFAULT_GAP_BOUND} deg of the best mean on "
                          f"{worst['default_within_bound']} rows, largest gap {worst['default_gap']:.2f} deg."]
    secs = [r for r in rows if r["family"] != "WORST"]
    if secs:
        lines += ["", "| method | median s | max s |", "| --- | --- | --- |"]
        for m in methods:
            t = [r[f"{m}_s"] for r in secs]
            lines.append(f"| {m} | {np.median(t):.2f} | {max(t):.2f} |")
    for section in ("foil", "highlights"):
        lines += _section_table([r for r in doc["rows"] if r.get("section") == section], section)
    return "\n".join(lines)


def _section_table(rows: list[dict], section: str) -> list[str]:
    """A markdown table of a section's rows over the union of their columns (empty for no rows)."""
    if not rows:
        return []
    cols = [c for c in dict.fromkeys(k for r in rows for k in r) if c != "section"]
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else ("" if v is None else str(v))  # noqa: E731
    out = ["", f"{section}:", "", "| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    return out + ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.bench_accuracy",
        description="Run sections of the accuracy matrix into accuracy.json, or print its markdown tables.")
    ap.add_argument("--section", action="append", choices=SECTIONS,
                    help="run this section (repeatable) and replace its rows in the results file")
    ap.add_argument("--quick", action="store_true", help="with --section: the smoke sizes")
    ap.add_argument("--markdown", action="store_true", help="print the markdown tables of the results file")
    ap.add_argument("--json", type=Path, default=RESULTS, help="results file (default bench/results/accuracy.json)")
    args = ap.parse_args(argv)
    if not (args.markdown or args.section):
        ap.error("nothing to do: pass --section NAME and/or --markdown (or run `python -m bench accuracy`)")
    if args.section:
        merge_sections(args.json, args.quick, tuple(dict.fromkeys(args.section)))
    if not args.json.is_file():
        ap.error(f"{args.json} does not exist: run `python -m bench accuracy` first")
    print(markdown(json.loads(args.json.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
