"""``relief calibrate chrome|svd``: light directions from a chrome sphere or by SVD."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from server.cli._app import app
from server.cli._common import fail

calibrate_app = typer.Typer(
    help="Calibrate light directions (writes a lights.txt in the uw-psm layout).",
    no_args_is_help=True,
)
app.add_typer(calibrate_app, name="calibrate")


def _load(folder: Path, mask: Optional[Path]):
    from algorithms.errors import ReliefError
    from algorithms.stack import load_stack

    typer.echo(f"loading {folder} ...", err=True)
    try:
        return load_stack(folder, mask=mask)
    except ReliefError as exc:
        fail(str(exc))


def _reference(path: Optional[Path], k: int):
    from algorithms.errors import ReliefError
    from algorithms.lights import load_lights_txt

    if path is None:
        return None
    try:
        return load_lights_txt(path, k=k)
    except ReliefError as exc:
        fail(str(exc))


def _write(out: Path, lights, comparison) -> None:
    from algorithms.calibrate import angular_errors_deg
    from algorithms.lights import save_lights_txt

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        save_lights_txt(out, lights)
    except OSError as exc:
        fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {lights.k} light directions to {out}")
    if comparison is not None:
        err = angular_errors_deg(lights.directions, comparison.directions)
        typer.echo(f"vs reference: mean {err.mean():.2f} deg, median {np.median(err):.2f} deg, max {err.max():.2f} deg")


@calibrate_app.command("chrome")
def chrome(
    folder: Path = typer.Argument(..., help="Chrome-sphere stack: one image per light (NN.png) and mask.png of the sphere."),
    out: Path = typer.Option(..., "--out", "-o", help="Light file to write (count, then x y z per light)."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="Sphere mask image (default FOLDER/mask.png)."),
    threshold: float = typer.Option(0.8, help="Highlight blob: pixels >= THRESHOLD x the image's peak."),
    refine_limb: bool = typer.Option(True, "--refine-limb/--mask-circle", help="Refine the mask's circle on the sphere's silhouette in the images (falls back to the mask's circle when no clear limb shows)."),
    compare: Optional[Path] = typer.Option(None, "--compare", help="Reference light file to report the angular difference to."),
) -> None:
    """Light directions from the highlights on a mirror sphere (orthographic camera)."""
    from algorithms.calibrate import chrome_sphere_lights
    from algorithms.errors import ReliefError

    stack = _load(folder, mask)
    if stack.mask is None:
        fail(f"{folder}: no sphere mask: add mask.png or pass --mask")
    ref = _reference(compare, stack.k)
    try:
        res = chrome_sphere_lights(stack, threshold=threshold, refine_limb=refine_limb)
    except (ReliefError, ValueError) as exc:
        fail(str(exc))
    cx, cy = res.centre_px
    mx, my = res.stats["mask_centre_px"]
    source = (f"limb in the images, RMS {res.stats['limb_rms_px']:.2f} px" if res.stats["limb"] == "image"
              else "mask circle")
    typer.echo(
        f"sphere centre ({cx:.2f}, {cy:.2f}) px, radius {res.radius_px:.2f} px ({source}; mask circle "
        f"({mx:.2f}, {my:.2f}) px, radius {res.stats['mask_radius_px']:.2f} px, IoU {res.stats['disc_iou']:.3f})",
        err=True,
    )
    _write(out, res.lights, ref)


@calibrate_app.command("svd")
def svd(
    folder: Path = typer.Argument(..., help="Object stack: one image per light (NN.png), optional mask.png."),
    out: Path = typer.Option(..., "--out", "-o", help="Light file to write (count, then x y z per light; length = relative intensity)."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="Mask image (default FOLDER/mask.png)."),
    resolve: str = typer.Option(
        "intensity", "--resolve",
        help="How to fix the 3x3 ambiguity: 'intensity' (equal light intensities), 'albedo' (uniform albedo), "
             "'reference' (fit to --reference), 'none' (raw factors).",
    ),
    reference: Optional[Path] = typer.Option(
        None, "--reference", help="Known light file: fits the remaining rotation (or the whole 3x3 with --resolve reference) and reports the difference.",
    ),
) -> None:
    """Uncalibrated light estimation by a rank-3 SVD of the images (Hayakawa 1994).

    The images determine lights only up to an invertible 3x3 matrix; the
    --resolve assumption and --reference decide what remains (printed).
    """
    from algorithms.calibrate import estimate_lights_svd
    from algorithms.errors import ReliefError

    stack = _load(folder, mask)
    ref = _reference(reference, stack.k)
    try:
        res = estimate_lights_svd(stack, resolve=resolve, reference_lights=ref)
    except (ReliefError, ValueError) as exc:
        fail(str(exc))
    typer.echo(f"ambiguity: {res.ambiguity}", err=True)
    typer.echo(f"rank-3 energy {res.stats['rank3_energy']:.4f} over {res.stats['pixels_used']} pixels", err=True)
    _write(out, res.lights, ref)
