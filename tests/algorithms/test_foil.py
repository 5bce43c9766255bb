"""Foil extraction and misalignment against carton renders with a known foil mask and offset."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.foil import Misalignment, emboss_edges, extract_foil, foil_misalignment, foil_overlay, iou
from algorithms.normals import solve
from algorithms.render import carton
from algorithms.stack import ImageStack

OFFSET = (0.30, 0.0)  # mm, x right, y up


@pytest.fixture(scope="module")
def ring_star():
    return carton(256, rig="ring24", foil_shape="star", foil_offset_mm=OFFSET, seed=1, noise_sigma=0.002, bits=12)


@pytest.mark.parametrize("rig", ["ring24", "quad4"])
@pytest.mark.parametrize("shape", ["rect", "ring", "text"])
def test_stack_method_iou(rig, shape):
    sc = carton(256, rig=rig, foil_shape=shape, foil_offset_mm=OFFSET, seed=1, noise_sigma=0.002, bits=12)
    auto = extract_foil(sc.stack)  # default: method="auto"
    assert auto.stats["method"] == "auto" and auto.verdict == "foil" and iou(auto.mask, sc.foil_mask) >= 0.8
    res = extract_foil(sc.stack, method="stack")
    assert iou(res.mask, sc.foil_mask) >= 0.8
    assert res.stats["method"] == "stack" and res.stats["glints"] >= 3
    assert res.area_px == int(res.mask.sum())
    assert res.area_mm2 == pytest.approx(res.area_px * 0.05**2)
    assert res.contours and all(c.ndim == 2 and c.shape[1] == 2 for c in res.contours)


def test_stack_method_light_geometry_rejects_nothing_real_and_uses_normals(ring_star):
    sc = ring_star
    refit = extract_foil(sc.stack, method="stack")
    truth = extract_foil(sc.stack, method="stack", geometry="normals", normals=sc.normals)
    off = extract_foil(sc.stack, method="stack", geometry="off")
    for r in (refit, truth, off):
        assert iou(r.mask, sc.foil_mask) >= 0.8
    # with the true normals every foil glint is a mirror reflection of its light
    assert truth.stats["glints_geometry_rejected"] <= 0.05 * truth.stats["glints_raw"]
    # a normal map solved with all frames is pulled towards the glint: the check would reject them
    l2 = solve(sc.stack, "l2").normals
    biased = extract_foil(sc.stack, method="stack", geometry="normals", normals=l2)
    assert biased.stats["glints_geometry_rejected"] > 0.5 * biased.stats["glints_raw"]


def test_seed_method_runs_and_is_reported(ring_star):
    sc = ring_star
    res = extract_foil(sc.stack, method="seed")
    score = iou(res.mask, sc.foil_mask)
    assert 0.0 < score < 1.0  # reported, not required (the report's method outlines glints only)
    assert res.stats["method"] == "seed" and len(res.stats["hotspots"]) == sc.stack.k
    # its parameters matter: a lower percentile keeps more bright pixels
    loose = extract_foil(sc.stack, method="seed", percentile=97.0)
    assert loose.stats["bright_px"] > res.stats["bright_px"]


def test_no_foil_no_mask():
    sc = carton(192, rig="ring24", foil_shape=None, seed=3)
    for method in ("auto", "stack"):
        res = extract_foil(sc.stack, method=method)
        assert res.area_px < 0.002 * res.mask.size


def test_colour_stack_is_accepted(ring_star):
    sc = ring_star
    colour = ImageStack(np.repeat(sc.stack.frames[..., None], 3, axis=-1), sc.stack.lights, meta=dict(sc.stack.meta))
    for method in ("auto", "stack"):
        res = extract_foil(colour, method=method)
        assert iou(res.mask, sc.foil_mask) >= 0.8


@pytest.mark.parametrize("offset", [(0.30, 0.0), (0.0, -0.30), (-0.2, 0.2)])
def test_misalignment_from_true_relief(offset):
    sc = carton(256, rig="ring24", foil_shape="rect", foil_offset_mm=offset, seed=1)
    mis = foil_misalignment(sc.foil_mask, sc.depth_mm, pixel_size_mm=sc.pixel_size_mm)
    assert mis.dx_mm == pytest.approx(offset[0], abs=0.02)
    assert mis.dy_mm == pytest.approx(offset[1], abs=0.02)  # y up: a foil moved down gives dy < 0
    assert mis.magnitude_mm == pytest.approx(np.hypot(*offset), abs=0.02)
    assert mis.angle_deg == pytest.approx(np.degrees(np.arctan2(offset[1], offset[0])), abs=5)
    assert mis.confidence > 0.9
    # an emboss mask works as relief too
    mask_mis = foil_misalignment(sc.foil_mask, sc.emboss_mask, pixel_size_mm=sc.pixel_size_mm)
    assert mask_mis.dx_mm == pytest.approx(offset[0], abs=0.03)


@pytest.mark.parametrize("rig", ["ring24", "quad4"])
def test_misalignment_end_to_end_within_005_mm(rig):
    """Done-when: 0.30 mm offset at 0.05 mm/px, measured from the extracted foil and the L2 normal map."""
    sc = carton(256, rig=rig, foil_shape="circle", foil_offset_mm=OFFSET, seed=2, noise_sigma=0.002, bits=12)
    normals = solve(sc.stack, "l2").normals
    for method in ("auto", "stack"):
        res = extract_foil(sc.stack, method=method, normals=normals)
        mis = foil_misalignment(res.coverage, normals, pixel_size_mm=sc.pixel_size_mm)  # the sub-pixel outline
        assert np.hypot(mis.dx_mm - OFFSET[0], mis.dy_mm - OFFSET[1]) <= 0.05 and not mis.uncertain
    d = mis.to_dict()
    assert set(d) >= {"dx_mm", "dy_mm", "magnitude_mm", "angle_deg", "confidence"}


def test_misalignment_without_pixel_size_and_nothing_to_match(ring_star):
    sc = ring_star
    mis = foil_misalignment(sc.foil_mask, sc.depth_mm, pixel_size_mm=None)
    assert mis.dx_mm is None and mis.dx_px == pytest.approx(6.0, abs=0.4)
    empty = foil_misalignment(np.zeros(sc.foil_mask.shape, bool), sc.depth_mm, pixel_size_mm=0.05)
    assert isinstance(empty, Misalignment) and empty.confidence == 0.0


def test_emboss_edges_thin_and_on_the_outline(ring_star):
    import cv2

    sc = ring_star
    e = emboss_edges(sc.depth_mm)
    m = sc.emboss_mask.astype(np.uint8)
    outline = (m - cv2.erode(m, np.ones((3, 3), np.uint8))) > 0
    near = cv2.dilate(outline.astype(np.uint8), np.ones((31, 31), np.uint8)) > 0  # the creases have edges too
    assert e[near].sum() < 1.5 * outline.sum()
    dt = cv2.distanceTransform((~outline).astype(np.uint8), cv2.DIST_L2, 5)
    assert np.median(dt[e & near]) <= 1.0
    assert (dt[outline] == 0).all() and e[outline].mean() > 0.6


def test_overlay(ring_star):
    sc = ring_star
    rgb = np.full(sc.foil_mask.shape + (3,), 128, np.uint8)
    out = foil_overlay(rgb, sc.foil_mask)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    inner = sc.foil_mask & (np.roll(sc.foil_mask, 5, 0) & np.roll(sc.foil_mask, -5, 0) & np.roll(sc.foil_mask, 5, 1) & np.roll(sc.foil_mask, -5, 1))
    assert (out[inner] != 128).any(axis=1).all()  # translucent fill
    assert (out[~sc.foil_mask] == (255, 200, 0)).all(axis=1).any()  # outline drawn
    far = np.ones_like(sc.foil_mask)
    far[60:200, 60:200] = False
    assert (out[far] == 128).all()
    assert (rgb == 128).all()  # input untouched


def test_invalid_input(ring_star):
    sc = ring_star
    with pytest.raises(ValueError, match="unknown foil method"):
        extract_foil(sc.stack, method="magic")
    with pytest.raises(ValueError, match="bad parameter"):
        extract_foil(sc.stack, glint_ratoi=2)
    with pytest.raises(TypeError):
        extract_foil(sc.stack.frames)
    with pytest.raises(ValueError, match="needs a normal map"):
        extract_foil(sc.stack, method="stack", geometry="normals")
    with pytest.raises(ValueError, match="radius_px"):
        extract_foil(sc.stack, radius_px=0)
    with pytest.raises(ValueError, match="min_confidence"):
        extract_foil(sc.stack, min_confidence=1.5)
    for method in ("auto", "stack"):
        with pytest.raises(ValueError, match=">= 3 frames"):
            extract_foil(ImageStack(sc.stack.frames[:2]), method=method)
    with pytest.raises(ValueError, match="relief is"):
        foil_misalignment(sc.foil_mask, sc.depth_mm[:10], pixel_size_mm=0.05)
    with pytest.raises(ValueError, match="pixel_size_mm"):
        foil_misalignment(sc.foil_mask, sc.depth_mm, pixel_size_mm=-1)
    with pytest.raises(ValueError, match="uint8"):
        foil_overlay(np.zeros(sc.foil_mask.shape + (3,)), sc.foil_mask)
    with pytest.raises(ValueError, match="foil mask is"):
        foil_overlay(np.zeros((4, 4, 3), np.uint8), sc.foil_mask)


# ----------------------------------------------------------------------------- the auto method on the scene zoo


def _zoo(foil, rig="ring24", print_name="text", contrast="dark", size=192, seed=1):
    from algorithms.render.zoo import render_family

    return render_family(f"foil-{foil}", size, rig=rig, seed=seed, print=print_name, contrast=contrast)


@pytest.mark.parametrize("foil, print_name, contrast", [
    ("sparkle", "halftone", "dark"),      # the failure: micro-textured foil on high-contrast print
    ("sparkle", "text", "bright"),
    ("mirror", "checker", "bright"),
    ("satin", "halftone", "dark"),
    ("brushed", "plain", "bright"),
    ("holographic", "text", "dark"),
])
def test_auto_ring24_foil_types_and_prints(foil, print_name, contrast):
    """Done-when: IoU >= 0.85 on ring24 (asserted with margin: 0.9), area <= 2x truth, misalignment <= 0.05 mm."""
    sc = _zoo(foil, print_name=print_name, contrast=contrast)
    normals = solve(sc.stack, "l2").normals
    res = extract_foil(sc.stack, normals=normals)
    assert res.verdict == "foil" and not res.uncertain and res.confidence >= 0.6
    assert iou(res.mask, sc.foil_mask) >= 0.9
    assert res.area_px <= 1.3 * sc.foil_mask.sum()
    assert 0 <= res.stats["separation"] <= 1 and 0 <= res.stats["containment"] <= 1


@pytest.mark.parametrize("rig", ["quad4", "scanner4"])
@pytest.mark.parametrize("foil", ["sparkle", "brushed"])
def test_auto_four_light_rigs(rig, foil):
    """Done-when: IoU >= 0.7 on quad4 and scanner4 (asserted with margin: 0.8)."""
    sc = _zoo(foil, rig=rig, print_name="halftone")
    res = extract_foil(sc.stack)
    assert res.verdict == "foil" and iou(res.mask, sc.foil_mask) >= 0.8
    assert res.area_px <= 2 * sc.foil_mask.sum()


def test_auto_misalignment_on_textured_foil():
    sc = _zoo("sparkle", print_name="halftone", size=256, seed=2)
    res = extract_foil(sc.stack)
    mis = foil_misalignment(res.mask, sc.depth_mm, pixel_size_mm=sc.pixel_size_mm)
    truth = sc.foil_offset_mm
    assert np.hypot(mis.dx_mm - truth[0], mis.dy_mm - truth[1]) <= 0.04


def test_auto_uncertain_without_foil_and_on_noise():
    sc = carton(192, rig="ring24", foil_shape=None, seed=3)
    res = extract_foil(sc.stack)
    assert res.verdict == "foil_uncertain" and res.uncertain and res.area_px == 0
    assert res.confidence < 0.5 and "confidence" in res.reason
    noise = np.random.default_rng(0).uniform(0, 1, sc.stack.frames.shape).astype(np.float32)
    res = extract_foil(ImageStack(noise, sc.stack.lights, meta=dict(sc.stack.meta)))
    assert res.verdict == "foil_uncertain" and res.area_px == 0 and res.reason
    assert res.candidate is not None and res.candidate.shape == noise.shape[1:]
    # the stack and seed methods cannot tell: no confidence
    assert extract_foil(sc.stack, method="stack").confidence is None


def test_auto_threshold_follows_the_data():
    """The same detector, no parameter changed, on two foils of opposite contrast: the thresholds differ."""
    dark = extract_foil(_zoo("mirror", contrast="dark").stack)
    bright = extract_foil(_zoo("mirror", contrast="bright").stack)
    assert dark.verdict == bright.verdict == "foil"
    assert dark.stats["params"] == bright.stats["params"]
    assert dark.stats["evidence_threshold"] != bright.stats["evidence_threshold"]


def test_cli_analyze_foil_on_textured_foil(tmp_path):
    """`relief analyze --foil` on a micro-textured foil on halftone print: a confident mask, not the whole frame."""
    import json
    import subprocess
    import sys

    from algorithms.stack import save_stack

    sc = _zoo("sparkle", print_name="halftone", size=160)
    save_stack(sc.stack, tmp_path / "in", bits=16)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "server.cli", "analyze", str(tmp_path / "in"), "--out", str(out), "--foil",
                           "--method", "l2"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    foil = json.loads((out / "report.json").read_text())["foil"]
    assert foil["method"] == "auto" and foil["verdict"] == "foil" and foil["uncertain"] is False
    assert 0.6 <= foil["confidence"] <= 1
    assert 0.5 * sc.foil_mask.sum() <= foil["area_px"] <= 1.3 * sc.foil_mask.sum() < 0.5 * sc.foil_mask.size
    assert foil["misalignment"]["magnitude_mm"] is not None
    assert "confidence" in proc.stdout


def test_uncertain_foil_never_passes_the_verdict():
    from server.profiles import VerdictConfig
    from server.verdict import evaluate

    report = {"method": "l2", "inputs": {"mask_pixels": 1000}, "stats": {"l2": {"valid_pixels": 990}},
              "foil": {"area_px": 0, "area_mm2": 0.0, "confidence": 0.12, "verdict": "foil_uncertain", "uncertain": True,
                       "reason": "weak evidence: confidence 0.12 < 0.50",
                       "misalignment": {"dx_mm": None, "dy_mm": None, "magnitude_mm": None, "angle_deg": 0.0}}}
    verdict, m = evaluate(report, VerdictConfig(max_foil_misalignment_mm=0.2, min_valid_fraction=0.9))
    assert verdict == "fail" and m["foil_uncertain"] and m["foil_confidence"] == 0.12
    assert any("foil uncertain: weak evidence" in r for r in m["reasons"])
    assert {"rule": "foil_uncertain", "value": 0.12, "limit": None, "ok": False, "skipped": False} in m["checks"]
    report["foil"].update(verdict="foil", uncertain=False, confidence=0.9, area_px=100, area_mm2=0.25,
                          misalignment={"dx_mm": 0.05, "dy_mm": 0.0, "magnitude_mm": 0.05, "angle_deg": 0.0})
    verdict, m = evaluate(report, VerdictConfig(max_foil_misalignment_mm=0.2, min_valid_fraction=0.9))
    assert verdict == "pass" and not m["foil_uncertain"]
    # a measured misalignment whose match is ambiguous does not pass either
    report["foil"]["misalignment"].update(uncertain=True, reason="ambiguous: a second match costs 2.61 px against 2.47 px")
    verdict, m = evaluate(report, VerdictConfig(max_foil_misalignment_mm=0.2, min_valid_fraction=0.9))
    assert verdict == "fail" and any("misalignment uncertain: ambiguous" in r for r in m["reasons"])
    assert any(c["rule"] == "foil_misalignment_uncertain" and c["ok"] is False for c in m["checks"])
