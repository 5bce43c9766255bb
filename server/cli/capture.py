"""``relief capture``: run a station profile's capture sequence into a dataset folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from server.cli._app import app
from server.cli._common import fail, progress_bar


def write_capture(stack, out: Path, profile, imager) -> list[Path]:
    """Write ``stack`` in the ``load_stack`` layout plus the profile copy and, for simulated imagers, the truth.

    Files: ``NN.png`` (16-bit, dark-subtracted), ``meta.json`` (with the light
    model for near-field rigs), ``lights.txt`` (distant rigs), ``ambient.png``,
    ``profile.toml``; simulated: ``normals_gt.npy``, ``foil_gt.png`` (the
    loader skips it), ``emboss_gt.npy`` and the true foil offset in ``meta.json``.
    """
    from algorithms.encode import npy, png, write_atomic
    from algorithms.stack import save_stack

    extra = {"profile": profile.name}
    truth = imager.ground_truth() if hasattr(imager, "ground_truth") else None
    if truth is not None:
        extra["ground_truth"] = {"foil_offset_mm": list(truth["foil_offset_mm"]),
                                 "files": ["normals_gt.npy", "foil_gt.png", "emboss_gt.npy"]}
    written = save_stack(stack, out, bits=16, extra_meta=extra)
    if stack.ambient is not None:
        amb = np.round(np.clip(stack.ambient, 0, 1) * 65535).astype(np.uint16)
        written.append(write_atomic(out / "ambient.png", png(amb)))
    written.append(write_atomic(out / "profile.toml", (profile.text or "").encode()))
    if truth is not None:
        written.append(write_atomic(out / "normals_gt.npy", npy(truth["normals"].astype(np.float32))))
        foil = truth["foil_mask"] if truth["foil_mask"] is not None else np.zeros(stack.shape, bool)
        written.append(write_atomic(out / "foil_gt.png", png(foil)))
        emboss = truth["emboss_mask"] if truth["emboss_mask"] is not None else np.zeros(stack.shape, bool)
        written.append(write_atomic(out / "emboss_gt.npy", npy(emboss)))
    return written


@app.command()
def capture(
    profile: str = typer.Option("ring24-simulated", "--profile", "-p",
                                help="Station profile: a shipped name (relief devices --profiles) or a .toml path."),
    out: Path = typer.Option(..., "--out", "-o", help="Dataset folder to write (must be empty or new)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Write into a non-empty folder."),
) -> None:
    """Capture one image stack with PROFILE's rig and write it as a dataset folder.

    The folder is what ``relief analyze`` and ``load_stack`` read: NN.png
    frames (16-bit, dark frame subtracted), meta.json (pixel size, exposure,
    light model), lights.txt for distant rigs, ambient.png, profile.toml; for
    simulated profiles also the renderer's truth (normals_gt.npy, foil_gt.png).
    """
    from drivers.errors import DriverError
    from server.profiles import ProfileError, load_profile
    from server.station_factory import build_rig

    try:
        prof = load_profile(profile)
    except ProfileError as exc:
        fail(str(exc))
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not overwrite)):
        fail(f"{out} exists and is not an empty folder (use --overwrite)")
    try:
        rig = build_rig(prof)
        with rig, progress_bar() as bar:
            task = bar.add_task(f"capture {prof.name}", total=None)
            stack = rig.capture(progress=lambda done, total: bar.update(task, completed=done, total=total))
            written = write_capture(stack, out, prof, rig.imager)
    except DriverError as exc:
        fail(f"capture failed: {exc}", code=1)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    sat = max(stack.meta.get("saturated_fraction") or [0.0])
    typer.echo(json.dumps({"out": str(out), "profile": prof.name, "frames": stack.k,
                           "shape": list(stack.shape), "files": len(written),
                           "max_saturated_fraction": sat}))
