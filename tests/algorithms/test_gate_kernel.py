"""The compiled per-pixel kernels of ``robust`` and ``auto`` (algorithms/normals/_gate_kernel.py): edge cases
that the zoo renders do not reach, against what the algorithm says (docs/solvers.md)."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.normals import solve, warm_up
from algorithms.normals.auto import auto_block
from algorithms.normals.robust import light_planes, robust_fit
from algorithms.render import carton
from algorithms.stack import ImageStack

K = 24


def lights(k: int = K, seed: int = 0) -> np.ndarray:
    """``(k, 3)`` float32 unit light vectors spread over the upper hemisphere."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(k, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1.0
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def lambertian(l: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``(k, n)`` float32 ``max(l . g, 0)`` for scaled normals ``g (n, 3)``."""
    return np.maximum(l @ g.T, 0).astype(np.float32)


def test_warm_up_loads_every_kernel_and_returns_its_time():
    assert warm_up() >= 0.0


def test_exact_on_lit_lambertian_pixels_and_the_gate_keeps_the_plain_fit():
    l = lights()
    g = np.array([[0.0, 0.0, 0.8], [0.2, -0.1, 0.5], [0.05, 0.3, 1.7]])
    out, conf, resid, stable = robust_fit(lambertian(l, g), l)
    np.testing.assert_allclose(out, g, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(conf, 1.0)  # every observation kept
    assert (resid < 1e-5).all() and stable.all()


def test_all_shadowed_dark_and_too_few_observations_are_zero_not_nan():
    l = lights()
    i = np.zeros((K, 4), np.float32)  # 0: all dark
    i[:, 1] = 1e-12  # 1: a uniform tiny value (positive, all "lit")
    i[:3, 2] = [0.5, 0.4, 0.3]  # 2: three lit observations: fewer than min_observations and than the unknowns
    i[:, 3] = lambertian(l, np.array([[0.1, 0.1, 0.9]]))[:, 0]
    g, conf, resid, stable = robust_fit(i, l)
    for arr in (g, conf, resid):
        assert np.isfinite(arr).all()
    assert not g[0].any() and conf[0] == 0 and resid[0] == 0 and not stable[0]
    np.testing.assert_allclose(g[3], [0.1, 0.1, 0.9], rtol=1e-5)
    gg, conf_a, _, code, tests = auto_block(i, l, linear=True)
    assert np.isfinite(gg).all() and np.isfinite(tests).all()
    assert not gg[0].any() and code[0] == 0 and not tests[0].any()


def test_coplanar_lights_are_singular_everywhere_not_nan():
    l = lights()
    l[:, 1] = 2 * l[:, 0]  # every light in the plane y = 2 x: the 3 x 3 normal equations are singular
    i = np.abs(np.random.default_rng(1).normal(size=(K, 5))).astype(np.float32)
    g, conf, resid, stable = robust_fit(i, l)
    assert not g.any() and not conf.any() and not resid.any()
    gg, *_ = auto_block(i, l)
    assert not gg.any()


def test_light_planes_layouts():
    l = lights(6)
    planes, shared = light_planes(l)
    assert shared and planes.shape == (3, 6, 1) and planes.flags.c_contiguous
    per = np.broadcast_to(l.T[:, :, None], (3, 6, 5))
    planes, shared = light_planes(per)
    assert not shared and planes.shape == (3, 6, 5) and planes.flags.c_contiguous


def test_near_field_per_pixel_lights_equal_their_distant_fit_pixel_by_pixel():
    """Per-pixel (near-field) planes that happen to be the same for every pixel give the shared-lights result."""
    l = lights()
    rng = np.random.default_rng(2)
    g = np.column_stack([rng.normal(0, 0.3, 200), rng.normal(0, 0.3, 200), np.full(200, 1.0)])
    i = lambertian(l, g)
    i[rng.integers(0, K, 200), np.arange(200)] += 0.8  # one glint per pixel: the trimmed passes drop it
    per = np.ascontiguousarray(np.broadcast_to(l.T[:, :, None], (3, K, 200)))
    a = robust_fit(i, l)
    b = robust_fit(i, per)
    np.testing.assert_allclose(b[0], a[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(b[1], a[1])
    np.testing.assert_allclose(a[0], g, rtol=1e-4, atol=1e-5)  # the glints are trimmed away
    aa, bb = auto_block(i, l), auto_block(i, per)
    np.testing.assert_allclose(bb[0], aa[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(bb[3], aa[3])


@pytest.mark.parametrize("method", ["robust", "auto"])
def test_near_field_masked_solve_matches_the_unmasked_one(method):
    st = carton(48, rig="ring24", specular=True, cast_shadows=True).stack
    whole = solve(st, method)
    mask = np.zeros(st.shape, bool)
    mask[5:40, 3:30] = True
    sub = solve(ImageStack(st.frames, st.lights, mask), method)
    assert not sub.normals[~mask].any()
    # robust: per pixel, bit for bit; auto's refit runs on the flagged pixels in blocks of their own
    np.testing.assert_allclose(sub.normals[mask], whole.normals[mask], atol=0 if method == "robust" else 1e-5)
