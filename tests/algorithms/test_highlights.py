"""Highlight removal (Sun et al. 2017) against dichromatic renders with known diffuse ground truth."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from algorithms.highlights import (
    AchromaticImageError,
    HighlightParams,
    count_highlights,
    dehighlight_stack,
    detect_highlights,
    fill_regions,
    remove_highlights,
    separate_reflection,
    specular_free,
)
from algorithms.lights import DistantLights
from algorithms.render.dichromatic import ZOO_FAMILIES, dichromatic_scene, psnr, zoo_scene
from algorithms.stack import ImageStack


@pytest.fixture(scope="module")
def scene_small():
    return dichromatic_scene((240, 320), seed=3)


@pytest.mark.parametrize("seed", [0, 1, 6])
def test_done_when_640x480(seed):
    """Issue #4 done-when: >= 10x fewer highlight pixels, PSNR of the diffuse >= 30 dB (8-bit render).

    The paper's method (``method="paper"``); the default ``field`` method's bounds on the same
    scenes are in :func:`test_field_default_on_the_issue4_scenes`.
    """
    s = dichromatic_scene((480, 640), seed=seed)
    res = remove_highlights(s.image, method="paper")
    assert s.saturated.sum() > 500  # the scene does need region filling
    assert res.highlights_before >= 10 * max(res.highlights_after, 1)
    assert psnr(res.diffuse, s.diffuse) >= 30.0
    assert psnr(res.diffuse, s.diffuse) > psnr(s.image, s.diffuse) + 8.0
    assert res.filled.sum() >= s.saturated.sum()


def test_noisy_render_still_meets_the_bar():
    s = dichromatic_scene((240, 320), seed=5, noise=0.003)
    res = remove_highlights(s.image, noise_sigma=0.003, method="paper")
    assert res.highlights_before >= 10 * max(res.highlights_after, 1)
    assert psnr(res.diffuse, s.diffuse) >= 30.0


def test_separation_alone_is_accurate_without_saturation():
    """No clipped pixel: the separation by itself must recover the diffuse image (no filling involved)."""
    s = dichromatic_scene((240, 320), seed=2, specular=0.3, albedo=0.6, bits=None)
    assert not s.saturated.any()
    diffuse, stats = separate_reflection(s.image)
    assert stats["converged"] and stats["updates"] > 0
    spec = s.specular > 0.02
    err_before = np.abs(s.image - s.diffuse).max(-1)[spec].mean()
    err_after = np.abs(diffuse - s.diffuse).max(-1)[spec].mean()
    assert err_after < 0.15 * err_before
    assert psnr(diffuse, s.diffuse) >= 38.0
    # diffuse pixels far from highlights are left alone
    far = cv2.dilate(spec.astype(np.uint8), np.ones((41, 41), np.uint8)) == 0
    assert np.abs(diffuse - s.image)[far].max() < 1e-6


def test_coloured_illuminant():
    e = (1.0, 0.85, 0.6)
    s = dichromatic_scene((240, 320), seed=4, illuminant=e)
    res = remove_highlights(s.image, illuminant=e, method="paper")
    assert psnr(res.diffuse, s.diffuse) >= 30.0
    assert res.highlights_before >= 10 * max(res.highlights_after, 1)


def test_specular_free_keeps_the_diffuse_geometry():
    """The specular-free image depends on m_d only: it is the same with and without the specular term."""
    s = dichromatic_scene((240, 320), seed=3, specular=0.3, bits=None)
    # (the constant must exceed every ink's maximum chromaticity, else white would have to be added)
    sf_obs = specular_free(s.image, max_chroma=0.7)
    sf_diffuse = specular_free(s.diffuse, max_chroma=0.7)
    ok = (s.diffuse.max(-1) > 0.05) & ~s.saturated
    np.testing.assert_allclose(sf_obs[ok], sf_diffuse[ok], atol=2e-4)
    # its maximum chromaticity is the chosen constant
    sig = sf_obs[ok].max(-1) / sf_obs[ok].sum(-1)
    np.testing.assert_allclose(sig, 0.7, atol=1e-4)


def test_detection_finds_the_highlights(scene_small):
    s = scene_small
    det = detect_highlights(s.image)
    assert det[s.saturated].all()
    strong = (s.specular > 0.1) & ~s.saturated
    near = cv2.dilate(det.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert near[strong].mean() > 0.9
    # the diffuse ground truth has (almost) no highlight pixel: ink edges are discontinuities, not highlights
    assert count_highlights(s.diffuse) < 0.02 * count_highlights(s.image)


def test_region_filling_reproduces_a_periodic_texture():
    h, w = 60, 80
    cols = np.arange(w)
    stripes = np.where((cols // 3) % 2 == 0, 0.8, 0.2)
    img = np.zeros((h, w, 3), np.float32)
    img[..., 0] = stripes
    img[..., 1] = 0.4
    img[..., 2] = stripes[::-1]
    hole = np.zeros((h, w), bool)
    hole[22:37, 30:47] = True
    corrupted = img.copy()
    corrupted[hole] = 1.0
    out = fill_regions(corrupted, hole, patch=7, search=30)
    np.testing.assert_allclose(out[~hole], img[~hole])
    assert np.abs(out - img)[hole].max() < 1e-6


def test_region_filling_at_the_image_border():
    rng = np.random.default_rng(0)
    img = np.repeat(rng.uniform(0.2, 0.8, (1, 50, 3)), 40, axis=0).astype(np.float32)  # vertical structure
    hole = np.zeros((40, 50), bool)
    hole[:6, 10:20] = True  # touches the top edge
    out = fill_regions(img, hole, patch=5, search=15)
    assert np.isfinite(out).all()
    assert np.abs(out - img)[hole].max() < 1e-6


def test_grey_images_are_refused():
    grey = np.full((40, 40), 0.5, np.float32)
    with pytest.raises(AchromaticImageError, match="no chromaticity"):
        remove_highlights(grey)
    with pytest.raises(AchromaticImageError):
        remove_highlights(np.repeat(grey[..., None], 3, axis=2))  # a grey file read as RGB
    stack = ImageStack(np.stack([grey, grey]), DistantLights(np.array([[0, 0, 1.0], [0.5, 0, 1.0]])))
    with pytest.raises(AchromaticImageError):
        dehighlight_stack(stack)


def test_dehighlight_stack_on_a_colour_stack():
    lights = [(0.55, 0.45, 0.7), (-0.5, 0.5, 0.7)]
    scenes = [dichromatic_scene((120, 160), seed=8, light=l) for l in lights]
    frames = np.stack([s.image for s in scenes])
    stack = ImageStack(frames, DistantLights(np.array(lights)), meta={"pixel_size_mm": 0.05})
    out = dehighlight_stack(stack)
    assert out.frames.shape == frames.shape and out.lights is stack.lights
    assert out.meta["pixel_size_mm"] == 0.05 and len(out.meta["dehighlight"]) == 2
    for i, s in enumerate(scenes):
        assert psnr(out.frames[i], s.diffuse) > psnr(frames[i], s.diffuse) + 5


@pytest.mark.parametrize(
    "image, kwargs, exc, match",
    [
        (np.zeros((10, 10, 4)), {}, ValueError, "RGB"),
        (np.zeros((2, 2, 3)), {}, ValueError, "3 x 3"),
        (np.full((10, 10, 3), np.nan), {}, ValueError, "NaN"),
        (-np.ones((10, 10, 3)), {}, ValueError, "non-negative"),
        (np.zeros((10, 10, 3), np.int32), {}, TypeError, "uint8"),
        (None, {"illuminant": (1, 0, 1)}, ValueError, "illuminant"),
        (None, {"log_thresholds": ()}, ValueError, "log_thresholds"),
        (None, {"scales": (0,)}, ValueError, "scales"),
        (None, {"fill_margin": -1}, ValueError, "fill_margin"),
        (None, {"saturation": float("nan")}, ValueError, "saturation"),
        (None, {"saturation": 1.5}, ValueError, "saturation"),
        (None, {"dark_level": 0.99}, ValueError, "dark_level"),
        (None, {"achromatic": -0.1}, ValueError, "achromatic"),
    ],
)
def test_invalid_input(image, kwargs, exc, match, scene_small):
    img = scene_small.image if image is None else image
    with pytest.raises(exc, match=match):
        remove_highlights(img, **kwargs)


def test_fill_regions_invalid_input(scene_small):
    img = scene_small.image
    with pytest.raises(ValueError, match="odd"):
        fill_regions(img, np.zeros(img.shape[:2], bool), patch=8)
    with pytest.raises(ValueError, match="hole is"):
        fill_regions(img, np.zeros((3, 3), bool))
    with pytest.raises(ValueError, match="whole image"):
        fill_regions(img, np.ones(img.shape[:2], bool))


def test_uint8_input_is_scaled(scene_small):
    u8 = np.round(scene_small.image * 255).astype(np.uint8)
    res = remove_highlights(u8)
    assert res.diffuse.dtype == np.float32 and res.diffuse.max() <= 1.0
    assert psnr(res.diffuse, scene_small.diffuse) >= 30.0


# ----------------------------------------------------------------------------- CLI, as a user runs it


def relief(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True, text=True, timeout=300)


def test_cli_dehighlight(tmp_path):
    s = dichromatic_scene((240, 320), seed=1)
    src = tmp_path / "in.png"
    cv2.imwrite(str(src), np.round(s.image[..., ::-1] * 255).astype(np.uint8))
    out = tmp_path / "out.png"
    proc = relief("dehighlight", str(src), "--out", str(out), "--report", "--param", "method=paper")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["highlights_before"] >= 10 * max(rep["highlights_after"], 1)
    got = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float32) / 255
    assert got.shape == s.image.shape
    assert psnr(got, s.diffuse) >= 30.0


def test_cli_refuses_grey_and_missing(tmp_path):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((32, 32), 128, np.uint8))
    proc = relief("dehighlight", str(grey), "--out", str(tmp_path / "o.png"))
    assert proc.returncode == 2 and "no chromaticity" in proc.stderr
    assert not (tmp_path / "o.png").exists()
    proc = relief("dehighlight", str(tmp_path / "nope.png"), "--out", str(tmp_path / "o.png"))
    assert proc.returncode == 2 and "not found" in proc.stderr


# ----------------------------------------------------------------------------- the parameter object


def test_params_object_is_the_single_declaration(scene_small):
    """One frozen object: keyword overrides and ``params=`` give the same result; bad names/values are refused."""
    p = HighlightParams(noise_sigma=0.002, zone_radius=12)
    a = remove_highlights(scene_small.image, p)
    b = remove_highlights(scene_small.image, noise_sigma=0.002, zone_radius=12)
    np.testing.assert_array_equal(a.diffuse, b.diffuse)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.patch = 7  # type: ignore[misc]
    with pytest.raises(TypeError, match="bogus"):
        remove_highlights(scene_small.image, bogus=1)
    with pytest.raises(ValueError, match="zone_radius"):
        HighlightParams(zone_radius=-1)
    with pytest.raises(ValueError, match="max_iter must be an integer"):
        HighlightParams(max_iter=2.5)
    # every field is documented, with its bounds, in the class docstring
    for name in HighlightParams.names():
        assert f"    {name} : " in HighlightParams.__doc__


def test_params_from_cli_strings():
    p = HighlightParams.from_strings(["scales=1,2,4", "consistency=none", "noise_sigma=0.01"])
    assert p.scales == (1, 2, 4) and p.consistency is None and p.noise_sigma == 0.01
    with pytest.raises(ValueError, match="NAME=VALUE"):
        HighlightParams.from_strings(["nope=1"])
    with pytest.raises(ValueError, match="patch"):
        HighlightParams.from_strings(["patch=8"])


def test_cli_param_is_checked(tmp_path):
    s = dichromatic_scene((60, 80), seed=1)
    src = tmp_path / "in.png"
    cv2.imwrite(str(src), np.round(s.image[..., ::-1] * 255).astype(np.uint8))
    proc = relief("dehighlight", str(src), "--out", str(tmp_path / "o.png"), "--param", "zone_radius=-3")
    assert proc.returncode == 2 and "zone_radius" in proc.stderr


# ----------------------------------------------------------------------------- the default (field) method on the zoo


@pytest.mark.parametrize("seed", [0, 1, 6])
def test_field_default_on_the_issue4_scenes(seed):
    """The default method on the issue #4 scenes: >= 30 dB, >= 8 dB better than the input, saturated pixels filled.

    (Its highlight count falls 6.9-8.4x there, not the paper method's >= 10x: pixels whose specular
    part is not confidently above the noise are kept by design, and the paper's detector counts them.)
    """
    s = dichromatic_scene((480, 640), seed=seed)
    res = remove_highlights(s.image)
    assert psnr(res.diffuse, s.diffuse) >= 36.0
    assert psnr(res.diffuse, s.diffuse) > psnr(s.image, s.diffuse) + 8.0
    assert res.filled.sum() >= s.saturated.sum()
    assert res.highlights_before >= 5 * max(res.highlights_after, 1)
    assert 0.0 < res.stats["confidence"] <= 1.0


@pytest.mark.parametrize("family", list(ZOO_FAMILIES))
def test_never_further_from_the_truth_than_the_input(family):
    """Every zoo family (160 x 120): the result is closer to the true diffuse image than the input."""
    s = zoo_scene(family, (120, 160), seed=1)
    res = remove_highlights(s.image)
    assert psnr(res.diffuse, s.diffuse) > psnr(s.image, s.diffuse) + 3.0


@pytest.mark.parametrize("family, bound, gain", [
    ("print_warm_n005", 30.0, 10.0), ("print_warm_n010", 30.0, 10.0), ("print_warm_n020", 30.0, 10.0),
    ("print_cool_n010", 30.0, 10.0), ("print_white_n010", 29.0, 10.0), ("smooth_white", 42.0, 5.0),
    ("smooth_warm_n005", 35.0, 5.0), ("smooth_cool_n010", 36.0, 5.0),
])
def test_zoo_accuracy_320x240(family, bound, gain):
    """Textured varnished print with noise and warm / cool / white LEDs, and the smooth families (320 x 240).

    The issue #10 bound on noisy print with a non-white LED (>= 30 dB at sigma 0.005-0.02) with its
    margin on these renders: measured 32.0, 31.6, 31.2 (warm, sigma 0.005 / 0.01 / 0.02), 30.6 (cool),
    30.0 (white, not in the bound) and 43.5, 37.3, 38.3 dB (smooth) on seed 2; the ceiling (the input
    with its true specular part subtracted) is 45.8 / 40.0 / 34.0 dB. Before the ink-ratio selection
    and support fixes: 32.1 (sigma 0.01), 28.4, 29.1, 27.8; before the field refinement 26.2, 22.1,
    24.9, 26.2 (these figures predate session 5). The 640 x 480 rows are in docs/highlights.md (all 8 >= 30 dB).
    """
    s = zoo_scene(family, (240, 320), seed=2)
    res = remove_highlights(s.image)
    assert psnr(res.diffuse, s.diffuse) >= bound
    assert psnr(res.diffuse, s.diffuse) > psnr(s.image, s.diffuse) + gain


def test_noise_level_and_illuminant_are_estimated():
    s = zoo_scene("print_warm_n010", (240, 320), seed=2)
    res = remove_highlights(s.image)
    assert res.stats["noise_sigma"] == pytest.approx(0.01, rel=0.25)
    assert res.stats["illuminant_source"] == "estimated"
    est = np.asarray(res.stats["illuminant"]) / np.sum(res.stats["illuminant"])
    np.testing.assert_allclose(est, s.illuminant / s.illuminant.sum(), atol=0.03)
    # given, it is used as is
    given = remove_highlights(s.image, illuminant=s.illuminant)
    assert given.stats["illuminant_source"] == "given"


def test_a_diffuse_only_image_is_left_alone():
    """No specular light at all: (almost) nothing changes and nothing gets worse."""
    s = dichromatic_scene((120, 160), seed=3, specular=0.0, noise=0.01)
    res = remove_highlights(s.image)
    assert psnr(res.diffuse, s.diffuse) >= psnr(s.image, s.diffuse) - 0.05
    assert float(np.abs(res.diffuse - s.image).mean()) < 0.002


def test_exemplar_fill_option():
    s = dichromatic_scene((120, 160), seed=1)
    res = remove_highlights(s.image, fill="exemplar")
    assert res.stats["patches"] > 0
    assert psnr(res.diffuse, s.diffuse) > psnr(s.image, s.diffuse) + 8.0


@pytest.mark.parametrize("family, margin", [("print_warm_n020", 3.0), ("print_white_n010", 1.0)])
def test_field_refinement_beats_the_opening_on_noisy_print(family, margin):
    """The refinement (default ``refine_rounds=3``) against the opening alone (``refine_rounds=0``), 320 x 240.

    Measured 28.4 vs 22.1 dB and 27.8 vs 25.8 dB on seed 2.
    """
    s = zoo_scene(family, (240, 320), seed=2)
    refined = psnr(remove_highlights(s.image).diffuse, s.diffuse)
    opening = psnr(remove_highlights(s.image, refine_rounds=0).diffuse, s.diffuse)
    assert refined > opening + margin



def test_illuminant_fixed_point_is_safeguarded():
    """Warm LED, noise-free print, seed 3, 640 x 480 (the size where the plain iteration failed; ~2 s).

    The first estimate from white is poor here (green 0.52 instead of 0.78); the plain fixed point
    then oscillated (0.67 / 1 / 0.50), the locus test rejected it, white was used: 22.3 dB. With the
    step halved whenever the voters agree less, the estimate is within 0.013 of the truth and the
    result 33.0 dB.
    """
    s = zoo_scene("print_warm_n000", (480, 640), seed=3)
    res = remove_highlights(s.image)
    assert res.stats["illuminant_source"] == "estimated"
    est = np.asarray(res.stats["illuminant"]) / np.sum(res.stats["illuminant"])
    np.testing.assert_allclose(est, s.illuminant / s.illuminant.sum(), atol=0.025)
    assert psnr(res.diffuse, s.diffuse) >= 31.0


def test_faint_ink_sphere_keeps_its_body():
    """Warm LED, sigma 0.02, seed 2, 640 x 480 (issue #10's last row under 30 dB; ~2 s).

    Two dark violet spheres have a chroma under the per-pixel threshold (no estimate of their own);
    they took the varnished board's glow (about 0.18) and were removed to near black (rms 0.13 on
    their pixels, 29.5 dB overall). The faint-ink caps (the hue of a 1.5 px mean colour) bound the
    field there: measured 31.9 dB and rms 0.075 on those spheres (31.0 / 0.072 with the caps alone,
    before the cross-ink ratios; 0.136 before the caps; the input's own rms there, highlights and
    noise, is 0.078).
    """
    s = zoo_scene("print_warm_n020", (480, 640), seed=2)
    res = remove_highlights(s.image)
    assert psnr(res.diffuse, s.diffuse) >= 30.5
    # the violet spheres: sphere pixels whose true reflectance is violet (red > green < blue, not blue ink)
    sphere = s.normals[..., 2] < 0.9999
    d = s.diffuse
    violet = sphere & (d[..., 0] > 1.5 * d[..., 1]) & (d[..., 2] > 1.2 * d[..., 1])
    assert violet.sum() > 3000
    rms = float(np.sqrt(np.mean(np.square(res.diffuse[violet] - d[violet]))))
    assert rms < 0.09


def test_an_ink_near_the_chroma_threshold_gets_its_ratio_from_the_field():
    """Warm LED, sigma 0.02, seed 3, 640 x 480 (the extra-seed row under 30 dB; ~2 s).

    The violet ink's range in the normalised image (about 0.24) is under 8 deviations of its blue
    channel (0.32): 14 % of its board pixels have an estimate of their own, almost none is well
    exposed, so its ratio was never re-estimated between passes and kept its start (1.77 against
    1.64), and the field was 0.05 short over every violet cell (35 % of the image's error, 29.9
    dB). Its inliers now vote (:func:`algorithms.highlights._field._ratio_voters`): measured 31.8
    dB, the violet cells' error within 0.004 per channel on average (rms 0.023 with the noise,
    0.058 before).
    """
    from algorithms.render.dichromatic import PRINT_INKS

    s = zoo_scene("print_warm_n020", (480, 640), seed=3)
    res = remove_highlights(s.image)
    assert psnr(res.diffuse, s.diffuse) >= 31.0
    # the board's violet cells: the true diffuse colour (in the LED's normalisation) has the violet ink's chromaticity
    e = np.asarray(s.illuminant, float) / max(s.illuminant)
    rho = s.diffuse / e
    chroma = rho / np.maximum(rho.sum(-1, keepdims=True), 1e-6)
    violet_ink = PRINT_INKS[6] / PRINT_INKS[6].sum()
    violet = (s.normals[..., 2] > 0.9999) & (np.linalg.norm(chroma - violet_ink, axis=-1) < 0.02)
    assert violet.sum() > 15000
    err = res.diffuse[violet] - s.diffuse[violet]
    assert np.all(np.abs(err.mean(0)) < 0.015), err.mean(0)
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.035


@pytest.mark.parametrize("family, bound", [
    ("print_warm_n005", 33.3), ("print_warm_n010", 32.5), ("print_cool_n010", 31.8), ("print_white_n010", 31.2),
])
def test_cross_ink_ratios_320x240(family, bound):
    """The inks' ratios tied to the field of the other inks around them (320 x 240, seed 2).

    Measured 34.2, 33.3, 32.6, 32.0 dB; with each ink's ratio from its own pixels only (before)
    32.0, 31.6, 30.7, 30.0: the weakest glow over each ink biased its ratio differently.
    """
    s = zoo_scene(family, (240, 320), seed=2)
    assert psnr(remove_highlights(s.image).diffuse, s.diffuse) >= bound
