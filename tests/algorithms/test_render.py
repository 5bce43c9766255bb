"""algorithms.render: ground truth, determinism, physics of the shading, argument checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from algorithms.lights import DistantLights, NearFieldLights
from algorithms.normals import solve
from algorithms.render import (
    RIG_NAMES,
    carton,
    carton_surface,
    chrome_sphere,
    lambertian_sphere,
    render_scene,
    rig_lights,
    sphere_surface,
)
from algorithms.render.shading import cast_shadow_visibility, light_field
from algorithms.stack import ImageStack


def angular_error_deg(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    d = np.clip(np.einsum("hwc,hwc->hw", a, b), -1, 1)
    return np.degrees(np.arccos(d[mask]))


# ---------------------------------------------------------------- ground truth


def test_sphere_normals_are_analytic_and_match_depth_gradient():
    s = sphere_surface(96, radius_frac=0.4, pixel_size_mm=0.1)
    n = s.normals
    assert np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    # top of the sphere (small row) faces up (+y), right side faces +x
    c = 47
    assert n[c - 35, c, 1] > 0.85 and n[c, c + 35, 0] > 0.85
    # central differences of depth_mm (mm units, y up) agree away from the limb
    d = s.depth_mm.astype(np.float64)
    ps = s.pixel_size_mm
    zx = (d[1:-1, 2:] - d[1:-1, :-2]) / (2 * ps)
    zy = (d[:-2, 1:-1] - d[2:, 1:-1]) / (2 * ps)  # y up: row above minus row below
    fd = np.stack([-zx, -zy, np.ones_like(zx)], -1)
    fd /= np.linalg.norm(fd, axis=-1, keepdims=True)
    inner = s.mask[1:-1, 1:-1] & (n[1:-1, 1:-1, 2] > 0.6)
    assert angular_error_deg(fd, n[1:-1, 1:-1].astype(np.float64), inner).max() < 0.5


def test_carton_normals_are_the_depth_gradient_and_print_leaves_them_alone():
    a = carton_surface(128, seed=0)
    b = carton_surface(128, seed=1)
    assert np.array_equal(a.normals, b.normals)  # print layout changes albedo only
    assert not np.array_equal(a.albedo, b.albedo)
    d = a.depth_mm.astype(np.float64)
    ps = a.pixel_size_mm
    zx = (d[1:-1, 2:] - d[1:-1, :-2]) / (2 * ps)
    zy = (d[:-2, 1:-1] - d[2:, 1:-1]) / (2 * ps)
    n = a.normals[1:-1, 1:-1]
    assert np.allclose(-n[..., 0] / n[..., 2], zx, atol=1e-3)
    assert np.allclose(-n[..., 1] / n[..., 2], zy, atol=1e-3)
    assert np.allclose(np.linalg.norm(a.normals, axis=-1), 1, atol=1e-5)
    # emboss plateau at the requested height, creases below the part plane
    assert abs(a.depth_mm[64, 64] - 0.2) < 1e-4
    assert -0.125 < a.depth_mm.min() < -0.1
    assert a.mask.all() and 0 <= a.albedo.min() and a.albedo.max() <= 1


def test_emboss_upper_shoulder_faces_up():
    s = carton_surface(128, creases=False)
    rows = np.flatnonzero(s.emboss_mask[:, 64])
    top = rows[0]  # first emboss row from the top of the image
    assert s.normals[top, 64, 1] > 0.2  # y up: the upper shoulder tilts towards +y
    assert s.normals[rows[-1], 64, 1] < -0.2


@pytest.mark.parametrize("shape", ["rect", "circle", "ring", "star", "text"])
def test_foil_is_emboss_shifted_by_the_offset(shape):
    ps = 0.05
    dx, dy = 0.25, -0.1  # 5 px right, 2 px down
    s = carton_surface(160, pixel_size_mm=ps, foil_shape=shape, foil_offset_mm=(dx, dy))
    assert s.foil_offset_mm == (dx, dy)
    shifted = np.roll(s.emboss_mask, (2, 5), axis=(0, 1))
    assert s.emboss_mask.sum() > 100
    # equal up to pixel-centre ties on the outline
    assert np.mean(shifted != s.foil_mask) < 0.002
    # the foil has the foil reflectance: dark diffuse, strong lobe
    assert s.albedo[s.foil_mask].mean() < 0.2 and s.specular[s.foil_mask].min() > 1.0


def test_no_foil_means_no_masks():
    s = carton_surface(64, foil_shape=None)
    assert s.foil_mask is None and s.emboss_mask is None


# ---------------------------------------------------------------- determinism


def test_deterministic_for_a_seed():
    a = carton(96, rig="quad4", noise_sigma=0.01, seed=3)
    b = carton(96, rig="quad4", noise_sigma=0.01, seed=3)
    c = carton(96, rig="quad4", noise_sigma=0.01, seed=4)
    assert np.array_equal(a.stack.frames, b.stack.frames)
    assert not np.array_equal(a.stack.frames, c.stack.frames)
    assert a.stack.meta["seed"] == 3 and a.stack.meta["rig"] == "quad4"
    assert a.stack.meta["pixel_size_mm"] == 0.05
    json.dumps(a.stack.meta)  # the dataset writer stores it as meta.json


def test_noise_has_the_requested_sigma():
    clean = carton(128, rig="distant12", saturation=None, seed=5)  # seed sets the print too
    noisy = carton(128, rig="distant12", saturation=None, noise_sigma=0.02, seed=5)
    diff = noisy.stack.frames - clean.stack.frames
    inside = clean.stack.frames > 0.1  # away from the clip at 0
    assert abs(diff[inside].std() - 0.02) < 0.001 and abs(diff[inside].mean()) < 0.001


# ---------------------------------------------------------------- photometric stereo round trips


@pytest.mark.parametrize("rig", ["ring24", "quad4"])
def test_l2_recovers_near_field_render_with_near_field_model(rig):
    sc = carton(128, rig=rig, specular=False, cast_shadows=False, saturation=None)
    assert isinstance(sc.lights, NearFieldLights)
    res = solve(sc.stack, "l2")
    err = angular_error_deg(res.normals, sc.normals, sc.mask)
    assert err.mean() < 0.5
    assert np.abs(res.albedo - sc.albedo).max() < 1e-3
    # the same data with a distant approximation is clearly worse
    approx = ImageStack(sc.stack.frames, DistantLights(sc.lights.mean_directions(sc.stack.shape)), sc.stack.mask)
    assert angular_error_deg(solve(approx, "l2").normals, sc.normals, sc.mask).mean() > 2.0


def test_l2_on_shadow_free_lambertian_sphere():
    sc = lambertian_sphere(64, shadows=False)
    assert sc.stack.mask.sum() > 300 and not (sc.stack.mask & ~sc.mask).any()
    res = solve(sc.stack, "l2")
    assert angular_error_deg(res.normals, sc.normals, sc.stack.mask).mean() < 0.5
    # with the full disc, attached shadows bias least squares near the limb
    full = lambertian_sphere(64)
    assert full.stack.mask.sum() > sc.stack.mask.sum()
    assert angular_error_deg(solve(full.stack, "l2").normals, full.normals, full.mask).mean() > 1.0


def test_sphere_under_near_field_lights_takes_their_pixel_size():
    lights = rig_lights("ring24", (96, 96), 0.05)
    sc = lambertian_sphere(96, lights, shadows=False)
    assert sc.pixel_size_mm == 0.05 and sc.stack.meta["rig"] == "near"
    res = solve(sc.stack, "l2")
    assert angular_error_deg(res.normals, sc.normals, sc.stack.mask).mean() < 0.5


# ---------------------------------------------------------------- specular lobe and shadows


def test_foil_highlight_sits_where_the_normal_is_the_half_vector():
    surf = carton_surface(192, foil_shape="circle", creases=False)
    lights = rig_lights("ring24", surf.shape, surf.pixel_size_mm)
    idx = [0, 6, 13]
    spec = surf.render(lights, index=idx, cast_shadows=False) - surf.render(
        lights, index=idx, specular=False, cast_shadows=False)
    for m, j in enumerate(idx):
        v = np.moveaxis(light_field(lights, j, surf.shape), 0, -1)
        l = v / np.linalg.norm(v, axis=-1, keepdims=True)
        hv = l + np.array([0, 0, 1], np.float32)
        hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
        off = np.degrees(np.arccos(np.clip(np.einsum("hwc,hwc->hw", surf.normals, hv), -1, 1)))
        r, c = np.unravel_index(np.argmax(spec[m]), surf.shape)
        assert surf.foil_mask[r, c]
        # the brightest pixel is (up to the slow irradiance fall-off) the best mirror-aligned foil pixel
        assert off[r, c] < off[surf.foil_mask].min() + 0.5
        assert off[r, c] < 3.0  # within a pixel's worth of normal change on the shoulder
        # paper sheen is weak next to the foil lobe
        assert spec[m][~surf.foil_mask].max() < 0.1 * spec[m].max()


def test_chrome_sphere_highlights_at_mirror_points():
    sc = chrome_sphere(128)
    r_px = 0.4 * 128
    c = 63.5
    for j, l in enumerate(sc.lights.directions):
        f = sc.stack.frames[j]
        hv = (l + [0, 0, 1]) / np.linalg.norm(l + [0, 0, 1])
        expect_col, expect_row = c + hv[0] * r_px, c - hv[1] * r_px
        w = np.where(f > 0.5 * f.max(), f, 0)
        rows, cols = np.indices(f.shape)
        row, col = (w * rows).sum() / w.sum(), (w * cols).sum() / w.sum()
        assert np.hypot(row - expect_row, col - expect_col) < 1.0
        assert (f > 0.5 * f.max()).sum() < 40  # a small spot, not a broad lobe
    assert sc.stack.mask is not None and sc.stack.mask.sum() == sc.mask.sum()


def test_cast_shadow_of_a_wall_has_the_right_length():
    h = np.zeros((40, 80), np.float32)
    h[:, 40:44] = 10.0  # wall 10 px high, 4 px thick
    e = np.deg2rad(45)
    lit = cast_shadow_visibility(h, np.array([np.cos(e), 0, np.sin(e)]))  # light from +x
    row = lit[20]
    assert row[44:].all()  # lit side and wall top are lit
    shadow = np.flatnonzero(~row)
    assert shadow.max() == 39 and 39 - shadow.min() + 1 in (9, 10, 11)  # 10 px / tan(45 deg)
    assert row[:28].all()


def test_carton_render_has_cast_shadows_on_the_far_side_of_the_emboss():
    surf = carton_surface(128, pixel_size_mm=0.127, emboss_height_mm=0.4, creases=False)
    lights = rig_lights("scanner4", surf.shape, surf.pixel_size_mm)
    with_sh = surf.render(lights, index=0, specular=False)[0]  # light from +x, 30 deg up
    without = surf.render(lights, index=0, specular=False, cast_shadows=False)[0]
    shadowed = (without > 0) & (with_sh == 0)
    assert shadowed.sum() > 20
    cols = np.flatnonzero(surf.emboss_mask.any(axis=0))
    rr, cc = np.nonzero(shadowed)
    assert (cc < cols.mean()).all()  # all shadow on the -x side, away from the light


# ---------------------------------------------------------------- camera model and API


def test_render_index_quantisation_and_saturation():
    surf = carton_surface(64)
    lights = rig_lights("distant12", surf.shape, surf.pixel_size_mm)
    full = surf.render(lights)
    assert full.shape == (12, 64, 64) and full.dtype == np.float32
    assert np.array_equal(surf.render(lights, index=[3, 5]), full[[3, 5]])
    sc = render_scene(surf, lights, bits=8, saturation=0.5, exposure=2.0)
    f = sc.stack.frames
    assert f.max() <= 0.5 + 0.5 / 255 and np.allclose(f * 255, np.round(f * 255), atol=1e-3)
    assert np.isclose(f.max(), 0.5, atol=1 / 255)


def test_rigs_geometry():
    for name in RIG_NAMES:
        m = rig_lights(name, (256, 256), 0.05)
        assert m.k == {"ring24": 24, "quad4": 4, "scanner4": 4, "distant12": 12, "distant24": 24, "distant50": 50}[name]
    d = rig_lights("distant24", (64, 64), 0.05).directions
    elev = np.degrees(np.arcsin(d[:, 2]))
    assert elev.min() >= 30 and elev.max() <= 70
    assert np.linalg.cond(d) < 3
    ring = rig_lights("ring24", (64, 64), 0.05)
    assert np.allclose(np.hypot(*ring.positions_mm[:, :2].T), 60) and ring.working_distance_mm == 100


@pytest.mark.parametrize(
    "call, words",
    [
        (lambda: carton(64, rig="ring12"), "unknown rig"),
        (lambda: carton(64, foil_shape="hexagon"), "unknown foil shape"),
        (lambda: carton(8), "at least 16"),
        (lambda: carton(64, bits=7), "bits"),
        (lambda: carton(64, noise_sigma=-1), "noise_sigma"),
        (lambda: carton(64, saturation=0), "saturation"),
        (lambda: carton(64, foil_offset_mm=(0.1,)), "foil_offset_mm"),
        (lambda: carton(64, foil_offset_mm=(np.nan, 0)), "finite"),
        (lambda: carton(64, emboss_height_mm=-0.1), "emboss_height_mm"),
        (lambda: carton(64, rig="ring24", pixel_size_mm=2.0), "past the ring24 LEDs"),
        (lambda: carton(64, rig=42), "rig must be"),
        (lambda: sphere_surface(64, radius_frac=0.7), "radius_frac"),
        (lambda: lambertian_sphere(4), "size"),
        (lambda: carton_surface(64).render(rig_lights("ring24", (64, 64), 0.1)), "mm pixels"),
        (lambda: carton_surface(64).render(rig_lights("distant12", (64, 64), 0.05), index=[12]), "out of range"),
    ],
)
def test_invalid_input(call, words):
    with pytest.raises(ValueError, match=words):
        call()
