"""Light calibration: chrome sphere (synthetic + uw-psm) and SVD estimation with its ambiguity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from algorithms.calibrate import angular_errors_deg, chrome_sphere_lights, estimate_lights_svd, fit_circle
from algorithms.errors import CalibrationError
from algorithms.lights import DistantLights, load_lights_txt
from algorithms.normals import solve
from algorithms.render import chrome_sphere
from algorithms.stack import ImageStack, load_stack

DATA = Path(__file__).resolve().parents[1] / "data" / "uw-psm"


def disc(shape, cx, cy, r):
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r**2


def highlight_images(shape, centre, radius, lights):
    """Gaussian highlights where the sphere normal is the half vector of each light (y up)."""
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    half = lights + [0, 0, 1]
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    frames = []
    for hx, hy, _ in half:
        px, py = centre[0] + hx * radius, centre[1] - hy * radius
        frames.append(np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / 3.0))
    return np.array(frames, np.float32)


def random_lights(k, rng, max_tilt_deg=40):
    t = np.radians(rng.uniform(5, max_tilt_deg, k))
    a = rng.uniform(0, 2 * np.pi, k)
    return np.column_stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


# --------------------------------------------------------------------------- chrome sphere


def test_circle_fit_recovers_circle_with_outliers():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 300)
    pts = np.column_stack([40 + 25 * np.cos(a), 30 + 25 * np.sin(a)]) + rng.normal(0, 0.2, (300, 2))
    pts[:20] += rng.uniform(5, 15, (20, 2))  # outliers
    centre, radius, inliers = fit_circle(pts)
    np.testing.assert_allclose(centre, [40, 30], atol=0.1)
    assert abs(radius - 25) < 0.1
    assert not inliers[:20].any() and inliers[20:].mean() > 0.95


def test_chrome_analytic_highlights_exact_geometry():
    rng = np.random.default_rng(1)
    truth = random_lights(10, rng)
    shape, centre, radius = (180, 200), (97.3, 88.6), 70.0
    frames = highlight_images(shape, centre, radius, truth)
    res = chrome_sphere_lights(frames, disc(shape, *centre, radius))
    np.testing.assert_allclose(res.centre_px, centre, atol=0.3)
    assert abs(res.radius_px - radius) < 0.3
    err = angular_errors_deg(res.lights.directions, truth)
    assert err.mean() < 0.3 and err.max() < 0.6
    assert res.highlights_px.shape == (10, 2) and res.stats["disc_iou"] > 0.99


def test_chrome_render_from_algorithms_render():
    scene = chrome_sphere(256)
    res = chrome_sphere_lights(scene.stack)
    err = angular_errors_deg(res.lights.directions, scene.stack.lights.directions)
    assert err.mean() < 0.5
    assert np.allclose(res.lights.intensities, 1)


def test_chrome_sphere_clipped_by_image_border():
    rng = np.random.default_rng(2)
    truth = random_lights(6, rng, max_tilt_deg=25)
    shape, centre, radius = (150, 150), (75.0, 40.0), 60.0  # top of the disc is cut off
    frames = highlight_images(shape, centre, radius, truth)
    res = chrome_sphere_lights(frames, disc(shape, *centre, radius) & (np.arange(150)[:, None] >= 0))
    np.testing.assert_allclose(res.centre_px, centre, atol=0.5)
    assert angular_errors_deg(res.lights.directions, truth).max() < 1.0


def test_uw_psm_chrome_against_reference_lights():
    stack = load_stack(DATA / "chrome")
    ref = load_lights_txt(DATA / "lights_reference.txt")
    res = chrome_sphere_lights(stack)
    err = angular_errors_deg(res.lights.directions, ref.directions)
    # measured: mean 2.74, median 1.82, max 8.4 deg (issue #2 asks <= 3)
    assert res.stats["limb"] == "image" and res.stats["limb_rms_px"] < 0.5
    assert err.mean() <= 3.0
    assert np.median(err) <= 2.0
    # the limb in the images lies ~1.3 px inside the hand-drawn mask's circle
    np.testing.assert_allclose(res.stats["mask_centre_px"], [253.2, 147.7], atol=0.1)
    assert abs(res.stats["mask_radius_px"] - 120.1) < 0.1
    np.testing.assert_allclose(res.centre_px, [253.74, 146.61], atol=0.1)
    assert abs(res.radius_px - 118.88) < 0.1
    # on the mask's circle alone: mean 3.05 deg
    mask_only = chrome_sphere_lights(stack, refine_limb=False)
    assert mask_only.stats["limb"] == "mask"
    assert 3.0 < angular_errors_deg(mask_only.lights.directions, ref.directions).mean() < 3.1


def test_uw_psm_buddha_with_chrome_lights():
    lights = chrome_sphere_lights(load_stack(DATA / "chrome")).lights
    buddha = load_stack(DATA / "buddha", lights=lights)
    ref = np.load(DATA / "buddha" / "normals_reference.npz")["normals"][buddha.mask]
    plain = angular_errors_deg(solve(buddha, "l2").normals[buddha.mask], ref)
    shadow = angular_errors_deg(solve(buddha, "l2", shadow_threshold=0.05).normals[buddha.mask], ref)
    # measured: plain L2 mean 6.58 (median 4.85); with shadow_threshold=0.05 mean 5.95 (median 4.72).
    # Issue #2 asks <= 6; the reference lights themselves give 4.63 plain, 3.94 with the threshold.
    assert plain.mean() <= 6.7 and np.median(plain) <= 5.0
    assert shadow.mean() <= 6.0


def test_chrome_limb_refinement_corrects_a_loose_mask():
    rng = np.random.default_rng(7)
    truth = random_lights(8, rng, max_tilt_deg=35)
    shape, centre, radius = (200, 200), (101.3, 97.8), 70.0
    yy, xx = np.mgrid[0:200, 0:200].astype(float)
    dist = np.hypot(xx - centre[0], yy - centre[1])
    # a dark mirror ball in front of a grey wall, with its limb anti-aliased over one pixel
    body = np.clip(radius + 0.5 - dist, 0, 1)
    frames = highlight_images(shape, centre, radius, truth) + (0.25 * (1 - body) + 0.02 * body)[None]
    loose = disc(shape, centre[0] + 1.0, centre[1] - 1.0, radius + 2.0)  # a generous, offset hand mask
    refined = chrome_sphere_lights(frames.astype(np.float32), loose)
    assert refined.stats["limb"] == "image"
    np.testing.assert_allclose(refined.centre_px, centre, atol=0.15)
    assert abs(refined.radius_px - radius) < 0.3
    err_refined = angular_errors_deg(refined.lights.directions, truth).mean()
    err_mask = angular_errors_deg(chrome_sphere_lights(frames.astype(np.float32), loose, refine_limb=False).lights.directions, truth).mean()
    assert err_refined < 0.3 < err_mask


def test_chrome_limb_falls_back_to_mask_without_a_visible_limb():
    rng = np.random.default_rng(8)
    truth = random_lights(6, rng)
    shape, centre, radius = (120, 120), (60.0, 60.0), 45.0
    res = chrome_sphere_lights(highlight_images(shape, centre, radius, truth), disc(shape, *centre, radius))
    assert res.stats["limb"] == "mask"


def test_chrome_errors():
    shape = (100, 100)
    mask = disc(shape, 50, 50, 35)
    lights = np.array([[0.2, 0.1, 0.97], [-0.1, 0.3, 0.95]])
    frames = highlight_images(shape, (50, 50), 35, lights)
    with pytest.raises(CalibrationError, match="needs the sphere's mask"):
        chrome_sphere_lights(frames)
    dark = frames.copy()
    dark[1] *= 0.05
    with pytest.raises(CalibrationError, match="image 1: no highlight"):
        chrome_sphere_lights(dark, mask)
    two = frames.copy()
    two[0] = np.maximum(two[0], two[1])
    with pytest.raises(CalibrationError, match="image 0: ambiguous highlight"):
        chrome_sphere_lights(two, mask)
    square = np.zeros(shape, bool)
    square[20:80, 20:80] = True
    with pytest.raises(CalibrationError, match="not a disc"):
        chrome_sphere_lights(frames, square)
    with pytest.raises(CalibrationError, match="pixels"):
        chrome_sphere_lights(frames, np.zeros(shape, bool))
    with pytest.raises(ValueError, match="mask is"):
        chrome_sphere_lights(frames, mask[:50])
    with pytest.raises(ValueError, match="images must be"):
        chrome_sphere_lights(frames[0], mask)
    with pytest.raises(ValueError, match="threshold"):
        chrome_sphere_lights(frames, mask, threshold=1.5)


# --------------------------------------------------------------------------- SVD


def lambertian_scene(lights, intensities, rng, n_px=4000, uniform_albedo=False):
    t = np.radians(rng.uniform(0, 45, n_px))
    a = rng.uniform(0, 2 * np.pi, n_px)
    normals = np.column_stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    albedo = np.full(n_px, 0.6) if uniform_albedo else rng.uniform(0.3, 0.9, n_px)
    frames = (lights * intensities[:, None]) @ (normals * albedo[:, None]).T
    return frames.reshape(len(lights), 40, n_px // 40).astype(np.float32), normals, albedo


def test_svd_reference_resolution_is_exact_on_lambertian_data():
    rng = np.random.default_rng(3)
    truth = random_lights(12, rng)
    frames, normals, albedo = lambertian_scene(truth, np.ones(12), rng)
    res = estimate_lights_svd(frames, resolve="reference", reference_lights=truth)
    assert res.stats["rank3_energy"] > 0.9999
    assert angular_errors_deg(res.lights.directions, truth).max() < 0.01
    b = res.pseudo_normals.reshape(-1, 3)
    np.testing.assert_allclose(angular_errors_deg(b, normals), 0, atol=0.05)
    assert "none left" in res.ambiguity


@pytest.mark.parametrize("resolve", ["intensity", "albedo"])
def test_svd_assumptions_leave_only_a_rotation(resolve):
    rng = np.random.default_rng(4)
    truth = random_lights(12, rng, max_tilt_deg=60)
    intens = np.ones(12) if resolve == "intensity" else rng.uniform(0.6, 1.0, 12)
    frames, _, _ = lambertian_scene(truth, intens, rng, uniform_albedo=resolve == "albedo")
    free = estimate_lights_svd(frames, resolve=resolve)
    assert "rotation about the optical axis" in free.ambiguity
    # the assumption fixes everything but a rotation/mirror: angles between lights are right
    d = free.lights.directions
    np.testing.assert_allclose(d @ d.T, truth @ truth.T, atol=2e-3)
    mean = (d * free.lights.intensities[:, None]).mean(axis=0)
    np.testing.assert_allclose(mean[:2], 0, atol=1e-6)  # the mean (scaled) light is put on +z
    assert mean[2] > 0
    # with a reference the remaining rotation is fitted and the lights come out right
    fixed = estimate_lights_svd(frames, resolve=resolve, reference_lights=truth)
    assert angular_errors_deg(fixed.lights.directions, truth).max() < 0.1
    if resolve == "albedo":
        np.testing.assert_allclose(fixed.lights.intensities, intens / intens.max(), rtol=1e-3)


def test_svd_none_keeps_the_raw_factorisation():
    rng = np.random.default_rng(5)
    truth = random_lights(8, rng)
    frames, _, _ = lambertian_scene(truth, np.ones(8), rng)
    res = estimate_lights_svd(frames, resolve="none")
    assert "any invertible 3x3" in res.ambiguity
    recon = res.lights.matrix().astype(float) @ res.pseudo_normals.reshape(-1, 3).T.astype(float)
    np.testing.assert_allclose(recon, frames.reshape(8, -1), atol=1e-4)


def test_svd_uw_psm_buddha():
    stack = load_stack(DATA / "buddha")
    ref = load_lights_txt(DATA / "lights_reference.txt")
    normals_ref = np.load(DATA / "buddha" / "normals_reference.npz")["normals"]

    def normals_error(lights: DistantLights) -> float:
        est = solve(ImageStack(stack.frames, lights, mask=stack.mask), "l2").normals
        return float(angular_errors_deg(est[stack.mask], normals_ref[stack.mask]).mean())

    fitted = estimate_lights_svd(stack, resolve="reference", reference_lights=ref)
    # measured: lights 1.47 deg from the reference, normals 4.88 deg from the reference normals
    assert fitted.stats["reference_mean_deg"] < 2.0
    assert normals_error(fitted.lights) < 5.5
    albedo = estimate_lights_svd(stack, resolve="albedo", reference_lights=ref)
    # measured: 5.47 deg (lights), 12.8 deg (normals): buddha's albedo is not quite uniform
    assert albedo.stats["reference_mean_deg"] < 7.0
    # the 12 uw-psm lights lie on a narrow cone: equal intensities do not pin A down
    with pytest.raises(CalibrationError, match="equal-intensity assumption does not determine"):
        estimate_lights_svd(stack, resolve="intensity")


def test_svd_errors():
    rng = np.random.default_rng(6)
    truth = random_lights(8, rng)
    frames, _, _ = lambertian_scene(truth, np.ones(8), rng)
    with pytest.raises(ValueError, match="resolve must be"):
        estimate_lights_svd(frames, resolve="magic")
    with pytest.raises(ValueError, match="needs reference_lights"):
        estimate_lights_svd(frames, resolve="reference")
    with pytest.raises(ValueError, match="reference_lights must be"):
        estimate_lights_svd(frames, resolve="reference", reference_lights=truth[:3])
    with pytest.raises(ValueError, match="rank 3"):
        estimate_lights_svd(frames, rank=4)
    with pytest.raises(CalibrationError, match="needs >= 6 images"):
        estimate_lights_svd(frames[:5], resolve="intensity")
    with pytest.raises(CalibrationError, match="pixels are lit"):
        estimate_lights_svd(np.zeros_like(frames))
    coplanar = np.tile(frames[:1], (8, 1, 1)) * np.linspace(0.5, 1, 8)[:, None, None]
    with pytest.raises(CalibrationError, match="rank < 3"):
        estimate_lights_svd(coplanar, resolve="none")
