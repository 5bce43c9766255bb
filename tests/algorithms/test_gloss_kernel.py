"""The compiled refit kernel of ``gloss`` / ``auto`` (``algorithms/normals/_refit_kernel.py``) and its shared
helpers (``_kernels.py``): edge cases per pixel, near-field light vectors, exact recovery, the NNLS and the
small solves against references."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.lights import NearFieldLights, ring_positions
from algorithms.normals.gloss import DEFAULT_EXPONENTS, RefitLights, lobe_terms, refine

K = 24
TERMS = lobe_terms(DEFAULT_EXPONENTS)
OPTS = dict(terms=TERMS, max_iter=20, shadow_threshold=0.05, outlier_band=0.25, saturation=np.inf,
            inlier_threshold=0.1)


def _lights(seed: int = 0) -> np.ndarray:
    """``(K, 3)`` unit light directions at elevations 25-75 deg (a dome)."""
    rng = np.random.default_rng(seed)
    elev, azim = np.radians(rng.uniform(25, 75, K)), rng.uniform(0, 2 * np.pi, K)
    return np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], axis=1)


def _render(l: np.ndarray, n: np.ndarray, rho: float = 0.6, lobe: float = 0.4, p: float = 16.0) -> np.ndarray:
    """``(k,)`` intensities of the model itself: diffuse ``rho n.u`` plus one dictionary lobe ``c (n.h)^p``."""
    e = np.linalg.norm(l, axis=1)
    u = l / e[:, None]
    h = u + [0, 0, 1]
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    lit = (u @ n > 0) * e
    return lit * (rho * np.clip(u @ n, 0, None) + lobe * np.clip(h @ n, 0, None) ** p)


def _run(i, g0, lights, valid=None, **over):
    i = np.asarray(i, np.float32)
    s = np.sqrt(np.mean(i * i, axis=0)).astype(np.float32)
    s = np.where(s > 0, s, np.float32(1))
    valid = np.ones(i.shape[1], bool) if valid is None else valid
    return refine(i, s, np.asarray(g0, np.float32), valid, lights, **{**OPTS, **over})


def _angle(a, b) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


@pytest.mark.parametrize("exact", [False, True])
def test_recovers_the_normal_of_the_model_itself(exact):
    """Intensities made by the model (diffuse + a lobe of the dictionary): from a start 4 deg off, the fit
    lands on the true normal, albedo and lobe share, and explains every observation."""
    l = _lights(1)
    normals = np.array([[0.2, -0.1, 1.0], [-0.3, 0.25, 1.0], [0.0, 0.05, 1.0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    i = np.stack([_render(l, n) for n in normals], axis=1)
    tilt = np.radians(4)
    start = normals @ np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]]).T
    out, share, fitted = _run(i, (0.6 * start).T, RefitLights(matrix=l.astype(np.float32)), exact=exact)
    assert fitted.all() and (out.converged.all() or not exact)  # inexact NNLS: the last steps are rejected
    assert _angle(out.g, normals).max() < 0.05  # the stop: a step below 0.01 deg
    np.testing.assert_allclose(np.linalg.norm(out.g, axis=1), 0.6, rtol=1e-2)
    assert (out.confidence == 1).all() and (out.residual < 1e-4).all()
    assert ((share > 0.05) & (share < 0.9)).all()


def test_shadowed_clipped_and_invalid_pixels_keep_their_start():
    """All observations shadowed, all clipped, too few usable ones, an invalid pixel: the start (or zero) comes
    back untouched, finite, with no iterations; a usable pixel next to them is fitted."""
    l = _lights(2).astype(np.float32)
    n = np.array([0.1, 0.1, 1.0]) / np.linalg.norm([0.1, 0.1, 1.0])
    good = _render(l, n)
    cols = [good * 0.01 * (np.arange(K) == 0),  # one lit observation, 23 below the shadow level
            np.full(K, 5.0),  # every observation at the clip level
            np.where(np.arange(K) < 10, good, 0.0),  # 10 usable < 2 x (5 + 2)
            good, good]
    i = np.stack(cols, axis=1)
    g0 = np.tile((0.6 * n)[:, None], (1, 5))
    valid = np.array([True, True, True, True, False])
    out, share, fitted = _run(i, g0, RefitLights(matrix=l), valid=valid, saturation=4.0)
    assert fitted.tolist() == [False, False, False, True, False]
    for p in range(3):
        np.testing.assert_array_equal(out.g[p], g0[:, p].astype(np.float32))
    assert (out.iterations[[0, 1, 2, 4]] == 0).all() and out.converged[:4].all() and not out.converged[4]
    assert not out.g[4].any() and out.confidence[4] == 0 and out.residual[4] == 0
    assert out.confidence[1] == 0  # nothing usable: nothing explained
    for arr in (out.g, out.confidence, out.residual, share):
        assert np.isfinite(arr).all()


def test_degenerate_inputs_give_finite_outputs():
    """Random, zero, huge and sign-flipped inputs and starts facing away from every light: no NaN or inf."""
    rng = np.random.default_rng(3)
    l = _lights(3).astype(np.float32)
    n = 64
    i = rng.random((K, n)) ** 3 * rng.choice([1e-6, 1.0, 1e6], n)
    i[:, :4] = 0
    i[:5, 4:8] = 1e6
    g0 = rng.normal(size=(3, n))
    g0[:, 8:12] = [[0], [0], [-1]]  # facing away
    g0[:, 12:14] = 0  # no start at all: kept
    out, share, fitted = _run(i, g0, RefitLights(matrix=l), valid=np.ones(n, bool))
    for arr in (out.g, out.confidence, out.residual, share):
        assert np.isfinite(arr).all()
    assert ((out.confidence >= 0) & (out.confidence <= 1)).all()
    assert not fitted[12:14].any() and not out.g[12:14].any()


def test_near_field_lights_are_the_planar_vectors():
    """The kernel's own near-field light vectors (LED geometry, inverse square, cos^mu lobe) are those of
    ``NearFieldLights.planar_vectors``, and the near-field fit is the fit with those vectors."""
    from algorithms.normals._refit_kernel import _near_lights

    shape = (40, 50)
    near = NearFieldLights(ring_positions(K, 60.0, 40.0) + [3.0, -2.0, 0.0], 120.0, 0.5,
                           intensities=np.linspace(0.9, 1.1, K), mu=1.5)
    idx = np.array([0, 77, 1234, 1999])
    rows, cols = np.divmod(idx, shape[1])
    planes = near.planar_vectors(rows, cols, shape)  # (3, k, n)
    rl = RefitLights.of(near, idx, shape)
    l = np.empty((K, 3))
    for p in range(4):
        _near_lights(near.positions_mm, near.intensities * near.working_distance_mm ** 2, near.mu, near.axes,
                     rl.x_mm[p], rl.y_mm[p], near.working_distance_mm, l)
        np.testing.assert_allclose(l, planes[:, :, p].T, rtol=2e-6, atol=1e-9)
    rng = np.random.default_rng(4)
    normals = rng.normal(0, 0.2, (4, 3)) + [0, 0, 1]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    i = np.stack([_render(planes[:, :, p].T.astype(np.float64), normals[p]) for p in range(4)], axis=1)
    g0 = (0.6 * normals).T + 0.02
    out, _, fitted = _run(i, g0, rl, exact=True)
    assert fitted.all()
    for p in range(4):
        ref, _, _ = _run(i[:, p:p + 1], g0[:, p:p + 1], RefitLights(matrix=np.ascontiguousarray(planes[:, :, p].T)),
                         exact=True)
        assert _angle(out.g[p], ref.g[0]) < 0.05  # float32 planes against float64 vectors: within the stop
        np.testing.assert_allclose(out.residual[p], ref.residual[0], rtol=0.05, atol=1e-5)


def test_ambient_term_only_where_the_usable_lights_spread():
    """With an ambient term in the basis, a constant offset is modelled on a dome (the fit explains it and
    finds the normal) but not on a ring at one elevation, where it would trade against the albedo."""
    from algorithms.normals._refit_kernel import _ambient_spread

    dome = _lights(6)
    ring = dome.copy()
    elev = np.arcsin(dome[:, 2])
    ring[:, :2] *= np.cos(np.radians(55)) / np.cos(elev)[:, None]
    ring[:, 2] = np.sin(np.radians(55))
    for u in (dome, ring, dome[:4]):
        cov = np.cov(u.T, bias=True)
        assert _ambient_spread(np.ascontiguousarray(np.vstack([u, dome]).T), len(u)) == pytest.approx(np.linalg.eigvalsh(cov)[0], abs=1e-9)
    n = np.array([0.15, -0.1, 1.0]) / np.linalg.norm([0.15, -0.1, 1.0])
    i = (_render(dome, n) + 0.05)[:, None]
    terms = lobe_terms(DEFAULT_EXPONENTS, ambient=True)
    out, _, _ = _run(i, 0.6 * n[:, None] + 0.03, RefitLights(matrix=dome.astype(np.float32)), terms=terms,
                     exact=True, tol=1e-6)
    assert _angle(out.g[0], n) < 0.05 and out.residual[0] < 1e-3


@pytest.mark.parametrize("start", ["diffuse", "full", "warm"])
def test_warm_started_nnls_is_exact(start):
    """The per-pixel Lawson-Hanson NNLS (``_kernels.nnls_from``) against scipy's, from the diffuse-only support,
    the full support and a perturbed solution's support (the refit's warm start)."""
    from scipy.optimize import nnls as scipy_nnls

    from algorithms.normals._kernels import nnls_from

    rng = np.random.default_rng(3)
    a, k, n = 5, 24, 200
    B = rng.random((a, k, n)) ** rng.integers(1, 40, (a, 1, 1))
    y = (B[0] * rng.random(n) + 0.3 * B[2] * rng.random(n) - 0.2 * B[3] * rng.random(n)
         + 0.01 * rng.standard_normal((k, n)))
    bad, z, L = np.empty(a, bool), np.empty(a), np.zeros((a, a))
    lobes = 0
    for p in range(n):
        G, c = B[:, :, p] @ B[:, :, p].T, B[:, :, p] @ y[:, p]
        ref = scipy_nnls(B[:, :, p].T, y[:, p])[0]
        x = np.zeros(a)
        x[0] = 1
        if start == "warm":
            x = np.maximum(ref + 0.05 * rng.standard_normal(a) * (ref > 0), 0)
        act = (x > 0) | (start == "full")
        act[0] = True
        nnls_from(G, c, x, act, bad, z, L)
        np.testing.assert_allclose(x, ref, atol=1e-9)
        lobes += (ref > 0).sum() > 1
    assert lobes > 0.3 * n  # lobes in the support, not only the diffuse term


def test_refine_rejects_inconsistent_shapes():
    l = _lights(0).astype(np.float32)
    i = np.ones((K, 3), np.float32)
    with pytest.raises(ValueError, match="do not fit 3 pixels"):
        refine(i, np.ones(2, np.float32), np.ones((3, 3), np.float32), np.ones(3, bool), RefitLights(matrix=l),
               **OPTS)
    with pytest.raises(ValueError, match="light matrix"):
        refine(i, np.ones(3, np.float32), np.ones((3, 3), np.float32), np.ones(3, bool), RefitLights(matrix=l[:5]),
               **OPTS)
    with pytest.raises(ValueError, match="diffuse"):
        refine(i, np.ones(3, np.float32), np.ones((3, 3), np.float32), np.ones(3, bool), RefitLights(matrix=l),
               **{**OPTS, "terms": TERMS[1:]})
