"""``relief analyze``: offline processing of a dataset folder (``relief render`` is in ``render.py``)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from server.cli._app import app
from server.cli._common import fail, progress_bar


def _parse_params(items: list[str]) -> dict[str, dict]:
    """``["l2.shadow_threshold=0.05", ...]`` -> ``{"l2": {"shadow_threshold": 0.05}}``."""
    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        method, dot, name = key.partition(".")
        if not sep or not dot or not method or not name:
            raise typer.BadParameter(f"{item!r}: expected METHOD.NAME=VALUE, e.g. l2.shadow_threshold=0.05", param_hint="--param")
        try:
            parsed = json.loads(value)
        except ValueError:
            parsed = value
        out.setdefault(method, {})[name] = parsed
    return out


def _list_params(show: bool) -> None:
    """``--list-params``: every registered solver's parameter declarations, then exit."""
    if not show:
        return
    from algorithms.normals import available, get_params

    for method in available():
        typer.echo(f"{method}:")
        for info in get_params(method).infos(job=True):
            typer.echo(f"  {method}.{info.name} = {json.dumps(info.json_default())}  ({info.domain()})")
            typer.echo(f"      {info.description}")
    raise typer.Exit(0)


@app.command()
def analyze(
    folder: Path = typer.Argument(..., help="Dataset folder: NN.png frames in light order, optional lights.txt, mask.png, dark.png, meta.json."),
    out: Path = typer.Option(None, "--out", "-o", help="Output folder (default: FOLDER/relief-out)."),
    lights: Optional[Path] = typer.Option(None, "--lights", help="Light directions file (k x 3, or uw-psm layout with the count first); overrides the folder's."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="Mask image (object = non-zero); overrides FOLDER/mask.png."),
    method: list[str] = typer.Option(["auto"], "--method", "-m", help="Normal solver: auto (default; robust, with the gloss modelled where a lobe shows), robust (trims shadows and highlights), gloss (models the gloss everywhere; slow), l2, l1, sbl, rpca; repeat for several (first is primary)."),
    param: list[str] = typer.Option([], "--param", "-p", help="Solver parameter METHOD.NAME=VALUE, VALUE as JSON (e.g. l2.shadow_threshold=0.05, robust.schedule=[0.2,0.1,0.05], l2.saturation_threshold=null); repeatable. Checked by the solver's parameter contract, as over the HTTP API; --list-params shows them all."),
    list_params: bool = typer.Option(False, "--list-params", is_eager=True, callback=_list_params, help="Print every solver's parameters (type, default, allowed values, meaning) and exit."),
    foil: bool = typer.Option(False, "--foil", help="Extract the foil mask and measure its misalignment to the embossing."),
    foil_method: str = typer.Option("auto", "--foil-method", help="Foil extraction method: 'auto' (data-driven, reports a confidence; 'foil_uncertain' when the evidence is weak), 'stack' (mirror-foil glints) or 'seed' (seed report 4.2.2)."),
    depth: bool = typer.Option(True, "--depth/--no-depth", help="Integrate the normals to a depth map."),
    gif: bool = typer.Option(True, "--gif/--no-gif", help="Write stack.gif, an animation of the frames."),
    dehighlight: bool = typer.Option(False, "--dehighlight", help="Remove specular highlights from a colour stack before solving."),
    truth: Optional[Path] = typer.Option(None, "--truth", help="Ground-truth normals (.npy, .mat with Normal_gt, or 16-bit .png of (n+1)/2; x right, y up, z to the camera): report.json gets each method's mean/median/p90 angular error over the mask. Default: the folder's Normal_gt.mat, Normal_gt.png or normals_gt.npy, if any."),
    auto_truth: bool = typer.Option(True, "--auto-truth/--no-auto-truth", help="Score against the folder's own truth file when there is one (--truth overrides it)."),
) -> None:
    """Compute normal maps and inspection views for a folder of images.

    Reads the relief layout (NN.png, lights.txt, meta.json ...) or a
    DiLiGenT-style folder (filenames.txt, light_directions.txt,
    light_intensities.txt, mask.png, Normal_gt.mat); see docs/datasets.md.
    Loader warnings (ignored meta.json keys, two light models) go to stderr
    and report.json. Writes into OUT: normal-<m>.png/.npy, sobel-<m>.png,
    curvature-<m>.png, depth-<m>.png/.npy, relief-<m>.png, albedo.png,
    stack.gif, report.json (and foil-mask.png, foil-overlay.png with --foil).
    """
    if list_params:  # pragma: no cover - the eager callback has printed the parameters and exited
        return
    from algorithms.errors import ReliefError
    from algorithms.pipeline import STAGES, Options, run, write_artifacts
    from algorithms.truth import find_truth, load_truth

    out = out or folder / "relief-out"
    try:
        options = Options(methods=tuple(method), params=_parse_params(param), foil=foil, foil_method=foil_method,
                          depth=depth, gif=gif, dehighlight=dehighlight)
    except ValueError as exc:
        fail(str(exc))
    t0 = time.perf_counter()
    stack = _load_with_warnings(folder, lights=lights, mask=mask, colour=dehighlight)
    if stack.lights is None:
        fail(f"{folder}: no light model: add lights.txt (or meta.json 'lights'), pass --lights, or run 'relief calibrate'")
    truth_path = truth or (find_truth(folder) if auto_truth else None)
    gt = None
    if truth_path is not None:
        try:
            gt = load_truth(truth_path, stack.shape)
        except ReliefError as exc:
            fail(str(exc) if truth else f"{exc} (the folder's truth file; --no-auto-truth skips it)")
    load_s = time.perf_counter() - t0
    with progress_bar() as bar:
        task = bar.add_task("analyze", total=len(STAGES))
        try:
            result = run(stack, options, timings={"load": load_s}, truth=gt,
                         progress=lambda stage: bar.update(task, completed=STAGES.index(stage), description=stage))
        except (ReliefError, ValueError) as exc:  # algorithms raise ValueError for inputs they cannot use
            fail(str(exc))
    t1 = time.perf_counter()
    try:
        write_artifacts(result.artifacts, out)  # each view as its encode finishes
    except OSError as exc:
        fail(f"cannot write to {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {len(result.artifacts)} files to {out} in {time.perf_counter() - t1:.2f} s")
    for m in options.methods:
        st = result.report["stats"][m]
        typer.echo(f"  {m}: solve {st['timings']['solve']:.3f} s, {st.get('valid_pixels', 0)} valid pixels")
    if "foil" in result.report:
        mis = result.report["foil"]["misalignment"]
        fr = result.report["foil"]
        typer.echo(f"  foil: {fr['verdict']} (confidence {fr['confidence']}), {fr['area_px']} px, misalignment {mis}"
                   + (f"; {fr['reason']}" if fr.get("reason") else ""))
    typer.echo(f"  lights: {stack.lights.kind}, from {stack.meta.get('light_source')}")
    if "truth" in result.report:
        tr = result.report["truth"]
        typer.echo(f"  error against {tr['source']} ({tr['pixels']} px):")
        for m, e in tr["methods"].items():
            typer.echo(f"    {m}: mean {e['mean_deg']:.2f} deg, median {e['median_deg']:.2f}, p90 {e['p90_deg']:.2f}")


def _load_with_warnings(folder: Path, **kwargs):
    """``load_stack`` with its LayoutWarnings printed as ``warning: ...`` on stderr (exit 2 on a load error)."""
    import warnings

    from algorithms.errors import LayoutWarning, ReliefError
    from algorithms.stack import load_stack

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LayoutWarning)
        try:
            stack = load_stack(folder, **kwargs)
        except ReliefError as exc:
            stack = exc
    for w in caught:
        if issubclass(w.category, LayoutWarning):
            typer.echo(f"warning: {w.message}", err=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if isinstance(stack, ReliefError):
        fail(str(stack))
    return stack
