"""algorithms.targets: chrome-sphere segmentation, flat-field gain maps and their use on renders."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from algorithms.calibrate import angular_errors_deg, chrome_sphere_lights
from algorithms.errors import CalibrationError, SizeMismatchError
from algorithms.normals import solve
from algorithms.render import carton_surface, flat_surface, rig_lights, sphere_surface
from algorithms.stack import ImageStack
from algorithms.targets import apply_flat_field, flat_field, sphere_mask

PS = 0.146


def _stack(surface, lights, *, noise=0.002, seed=0, black=0.0):
    frames = surface.render(lights)
    frames += black + noise * np.random.default_rng(seed).standard_normal(frames.shape, dtype=np.float32)
    return ImageStack(np.clip(frames, 0, 1), lights, meta={"pixel_size_mm": surface.pixel_size_mm})


def _angles(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("hwc,hwc->hw", a, b), -1, 1)))


def test_sphere_mask_of_a_chrome_sphere_on_a_non_square_frame_feeds_calibration():
    lights = rig_lights("scanner4", (120, 160), 0.254)
    sphere = sphere_surface((120, 160), chrome=True, pixel_size_mm=0.254)
    stack = _stack(sphere, lights, black=0.01)  # a black level, no dark frame (as scanner4-simulated)
    mask = sphere_mask(stack)
    iou = (mask & sphere.mask).sum() / (mask | sphere.mask).sum()
    assert iou > 0.97
    res = chrome_sphere_lights(stack, mask)
    assert res.centre_px == pytest.approx([79.5, 59.5], abs=0.5) and res.radius_px == pytest.approx(48, abs=1)
    assert angular_errors_deg(res.lights.directions, lights.directions).max() < 1.0


def test_sphere_mask_refuses_images_without_a_sphere():
    with pytest.raises(CalibrationError, match="no chrome sphere"):
        sphere_mask(np.zeros((4, 32, 32), np.float32))
    speck = np.zeros((4, 64, 64), np.float32)
    speck[:, 10:12, 10:12] = 0.5
    with pytest.raises(CalibrationError, match="covers"):
        sphere_mask(speck)


def test_flat_field_recovers_led_gains_and_vignetting():
    shape = (64, 64)
    nominal = rig_lights("ring24", shape, PS)
    true_gains = np.where(np.arange(24) % 4 == 0, 0.7, 1.0)
    true = dataclasses.replace(nominal, intensities=nominal.intensities * true_gains)
    yy, xx = np.mgrid[0:64, 0:64]
    vignette = (1 - 0.3 * (((xx - 31.5) ** 2 + (yy - 31.5) ** 2) / 45.0**2)).astype(np.float32)
    card = _stack(flat_surface(shape, pixel_size_mm=PS), true)
    card = dataclasses.replace(card, frames=card.frames * vignette, lights=nominal)
    ff = flat_field(card, grid=16)
    assert ff.gains.shape == (24, 16, 16) and ff.stats["grid"] == [16, 16]
    rel = np.array(ff.stats["relative_intensity"])
    assert rel / np.median(rel) == pytest.approx(true_gains / np.median(true_gains), abs=0.01)
    centre, corner = ff.gains[1, 8, 8], ff.gains[1, 0, 0]
    assert corner / centre == pytest.approx(vignette[2, 2] / vignette[32, 32], abs=0.03)
    flat = apply_flat_field(card, ff)
    per_light = flat.frames.reshape(24, -1).mean(axis=1) / card.lights.pixel_vectors(
        np.array([31.5]), np.array([31.5]), shape)[0, :, 2]
    assert np.ptp(per_light) / per_light.mean() < 0.03  # every light as bright as the model says
    assert flat.meta["flat_field"]["grid"] == [16, 16]


def test_flat_field_makes_l2_normals_accurate_under_unequal_leds():
    shape = (96, 96)
    nominal = rig_lights("ring24", shape, PS)
    gains = np.where(np.arange(24) < 12, 0.6, 1.0)  # one half of the ring dimmer: biases the normals
    true = dataclasses.replace(nominal, intensities=nominal.intensities * gains)
    part = carton_surface(shape, pixel_size_mm=PS, foil_shape=None)
    stack = dataclasses.replace(_stack(part, true, noise=0.0), lights=nominal)
    ff = flat_field(dataclasses.replace(_stack(flat_surface(shape, pixel_size_mm=PS), true, seed=1), lights=nominal))
    raw = np.median(_angles(solve(stack, "l2").normals, part.normals))
    fixed = np.median(_angles(solve(apply_flat_field(stack, ff), "l2").normals, part.normals))
    assert raw > 3.0 and fixed < 0.5


def test_flat_field_errors():
    shape = (32, 32)
    lights = rig_lights("ring24", shape, PS)
    card = _stack(flat_surface(shape, pixel_size_mm=PS), lights)
    dead = card.frames.copy()
    dead[5] = 0
    with pytest.raises(CalibrationError, match="light 5: the card is dark"):
        flat_field(dataclasses.replace(card, frames=dead))
    ff = flat_field(card)
    with pytest.raises(SizeMismatchError, match=r"\(32, 32\)"):
        apply_flat_field(ImageStack(np.zeros((24, 16, 16), np.float32), rig_lights("ring24", (16, 16), PS)), ff)
    saturated = card.frames.copy()
    saturated[0, :4, :4] = 1.0
    out = apply_flat_field(dataclasses.replace(card, frames=saturated), ff)
    assert np.all(out.frames[0, :4, :4] == 1.0)  # saturated pixels stay saturated
