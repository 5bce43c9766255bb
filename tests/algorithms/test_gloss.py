"""The ``gloss`` solver (sum-of-lobes isotropic reflectance): accuracy on glossy renders against the
robust solvers, invariances, masks, near-field lights, confidence, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.errors import StackError
from algorithms.lights import DistantLights
from algorithms.normals import available, solve
from algorithms.normals._params import ParamError
from algorithms.normals.gloss import clip_level, lobe_terms
from algorithms.render import carton
from algorithms.render.zoo import render_family
from algorithms.stack import ImageStack

from robust_scenes import angular_error_deg, domes_scene


def mean_err(res, normals, mask) -> float:
    return float(angular_error_deg(res.normals, normals, mask).mean())


@pytest.fixture(scope="module")
def glossy():
    """Zoo spheres under 50 distant lights, 16-bit: GGX width 0.35 (paint-like) and Blinn-Phong 20."""
    return {name: render_family(name, 64, seed=3) for name in ("ggx-r0.35-sphere", "phong-s20-sphere")}


@pytest.fixture(scope="module")
def glossy_results(glossy):
    out = {}
    for name, sc in glossy.items():
        mask = sc.stack.solve_mask()
        out[name] = {m: mean_err(solve(sc.stack, m), sc.normals, mask) for m in ("l2", "robust", "rpca", "gloss")}
    return out


def test_registered():
    assert "gloss" in available()


def test_ggx_paint_beats_rpca_by_a_quarter(glossy_results):
    """The Done-when bound of issue #10 on a GGX 0.35 sphere, 50 lights: at least 25 % below rpca (margin: 40 %)."""
    err = glossy_results["ggx-r0.35-sphere"]
    assert err["gloss"] < 0.6 * err["rpca"], err
    assert err["gloss"] < 0.6 * err["robust"], err


def test_blinn_phong_beats_the_robust_solvers(glossy_results):
    """Not only the microfacet family: a Blinn-Phong lobe too (the dictionary is not the renderer's formula)."""
    err = glossy_results["phong-s20-sphere"]
    assert err["gloss"] < 0.75 * min(err["robust"], err["rpca"]), err


@pytest.mark.parametrize("k", [24, 50])
def test_carton_with_cast_shadows(k):
    """Coated carton (faint lobe, sharp foil glints, cast shadows): better than robust, far better than l2."""
    sc = carton(96, rig=f"distant{k}", specular=True, cast_shadows=True)
    mask = sc.stack.solve_mask()
    err = {m: mean_err(solve(sc.stack, m), sc.normals, mask) for m in ("l2", "robust", "gloss")}
    assert err["gloss"] < 0.6 * err["robust"] and err["gloss"] < 0.3 * err["l2"], err


def test_domes_sharp_highlights_and_shadows():
    """Strong Blinn-Phong glints and cast shadows (the robust solvers' test scene): not worse than robust."""
    sc = domes_scene(80, 24)
    err = {m: mean_err(solve(sc.stack, m), sc.normals, sc.stack.solve_mask()) for m in ("robust", "gloss")}
    assert err["gloss"] < err["robust"] + 0.05, err


def test_exact_on_lambertian():
    sc = render_family("lambertian-sphere", 48, seed=2)
    res = solve(sc.stack, "gloss")
    mask = sc.stack.solve_mask()
    assert mean_err(res, sc.normals, mask) < 0.1
    assert res.stats["specular_fraction"] < 0.01
    assert np.median(res.confidence[mask]) > 0.8


def test_near_field_ring():
    """Per-pixel near-field light vectors (ring24 carton): better than l2 and robust."""
    sc = carton(64, rig="ring24", noise_sigma=0.003, seed=1)
    mask = sc.stack.solve_mask()
    err = {m: mean_err(solve(sc.stack, m), sc.normals, mask) for m in ("l2", "robust", "gloss")}
    assert err["gloss"] < err["robust"] and err["gloss"] < 0.7 * err["l2"], err
    assert solve(sc.stack, "gloss").stats["light_model"] == "near"


@pytest.mark.parametrize("gain", [0.01, 100.0])
def test_exposure_invariance(glossy, gain):
    st = glossy["ggx-r0.35-sphere"].stack
    ref = solve(st, "gloss")
    res = solve(ImageStack(st.frames * np.float32(gain), st.lights, st.mask), "gloss")
    mask = st.solve_mask()
    assert angular_error_deg(res.normals, ref.normals, mask).mean() < 0.05
    # the diffuse / broad-lobe split of a few pixels is weakly determined; the bulk scales exactly
    assert np.median(np.abs(res.albedo[mask] / (gain * ref.albedo[mask]) - 1)) < 1e-3


def test_mask_and_chunks(glossy):
    """Pixels are independent: a sub-mask and small blocks give the same normals; zero outside the mask.

    (Not bit for bit: BLAS rounds float32 products of different widths differently, and a rounding can
    flip one Levenberg-Marquardt acceptance.)
    """
    st = glossy["phong-s20-sphere"].stack
    full = solve(st, "gloss")
    half = st.mask.copy()
    half[:, : st.shape[1] // 2] = False
    sub = solve(ImageStack(st.frames, st.lights, half), "gloss", chunk_pixels=333)
    diff = angular_error_deg(sub.normals, full.normals, half)
    assert diff.mean() < 0.01 and diff.max() < 0.1  # (0.02 deg is the float32 arccos floor)
    assert not sub.normals[~half].any() and not sub.albedo[~half].any() and not sub.confidence[~half].any()


def test_confidence_drops_where_the_model_does_not_fit(glossy):
    """Random gross errors in a third of the observations of the left half lower its confidence."""
    st = glossy["ggx-r0.35-sphere"].stack
    frames = st.frames.copy()
    rng = np.random.default_rng(0)
    left = np.zeros(st.shape, bool)
    left[:, : st.shape[1] // 2] = True
    hit = (rng.random(frames.shape) < 0.33) & left
    frames[hit] = rng.random(int(hit.sum()), dtype=np.float32)
    res = solve(ImageStack(frames, st.lights, st.mask), "gloss")
    m = st.solve_mask()
    assert res.confidence[m & left].mean() < res.confidence[m & ~left].mean() - 0.2
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()


def test_colour_stack_and_dark_pixels(glossy):
    st = glossy["ggx-r0.35-sphere"].stack
    frames = np.repeat(st.frames[..., None], 3, axis=-1)
    frames[:, :4] = 0
    res = solve(ImageStack(frames, st.lights, st.mask), "gloss")
    assert np.isfinite(res.normals).all() and np.isfinite(res.confidence).all()
    assert not res.albedo[:4].any() and not res.confidence[:4].any()


def test_cosine_lobes_option(glossy):
    sc = glossy["phong-s20-sphere"]
    res = solve(sc.stack, "gloss", cosine_exponents=(16.0,))
    assert res.stats["params"]["cosine_exponents"] == [16.0]
    assert mean_err(res, sc.normals, sc.stack.solve_mask()) < 1.0
    np.testing.assert_array_equal(lobe_terms((4.0,), (8.0,)), [[0, 1], [4, 0], [8, 1]])


def test_bad_input():
    rng = np.random.default_rng(0)
    st = ImageStack(rng.random((6, 8, 8), dtype=np.float32), DistantLights(rng.normal(size=(6, 3)) + [0, 0, 3]))
    for kw, name in [({"exponents": (0.5,)}, "exponents"), ({"exponents": ()}, "exponents"),
                     ({"outlier_band": -1}, "outlier_band"), ({"shadow_threshold": 1.0}, "shadow_threshold"),
                     ({"max_iter": 0}, "max_iter"), ({"chunk_pixels": 0}, "chunk_pixels"), ({"workers": 0}, "workers"),
                     ({"bogus": 1}, "bogus")]:
        with pytest.raises(ParamError, match=name):
            solve(st, "gloss", **kw)
    with pytest.raises(StackError, match=">= 3 images"):
        solve(ImageStack(st.frames[:2], st.lights.subset([0, 1])), "gloss")


def test_clipped_observations_leave_the_fit(glossy):
    """The zoo's 16-bit GGX sphere clips its highlights at 1.0: detected, and the fit is better without them."""
    sc = glossy["ggx-r0.35-sphere"]
    assert clip_level(sc.stack) == pytest.approx(1.0, rel=1e-4)
    unclipped = ImageStack(sc.stack.frames * np.float32(0.5), sc.stack.lights, sc.stack.mask)
    assert clip_level(ImageStack(np.random.default_rng(0).random((5, 8, 8)), unclipped.lights.subset(range(5)))) == np.inf
    mask = sc.stack.solve_mask()
    auto = solve(sc.stack, "gloss")
    blind = solve(sc.stack, "gloss", saturation=10.0)
    assert auto.stats["saturation"] == pytest.approx(1.0, rel=1e-4) and blind.stats["saturation"] == 10.0
    assert mean_err(auto, sc.normals, mask) < 0.7 * mean_err(blind, sc.normals, mask)


def test_too_few_lights_keep_the_robust_normal():
    """4 lights cannot support a normal + 5 coefficients: every pixel keeps robust's normal, and says so."""
    sc = render_family("ggx-r0.2-sphere", 48, rig="quad4", seed=1)
    res, rob = solve(sc.stack, "gloss"), solve(sc.stack, "robust")
    assert res.stats["fitted_fraction"] == 0
    mask = sc.stack.solve_mask()
    assert angular_error_deg(res.normals, rob.normals, mask).max() < 0.1  # float32 arccos floor 0.02-0.04 deg
    assert solve(render_family("ggx-r0.2-sphere", 48, seed=1).stack, "gloss").stats["fitted_fraction"] > 0.9


def test_clip_level_needs_a_plateau_not_one_bright_value():
    """A plateau at the maximum in a single frame counts once it reaches the threshold; one bright
    observation, or fewer plateau observations than frames, is no clipping."""
    rng = np.random.default_rng(6)
    lights = DistantLights(rng.normal(size=(6, 3)) * [1, 1, 0.2] + [0, 0, 1])
    frames = rng.random((6, 40, 40)).astype(np.float32) * 0.5
    frames[0, 0, 0] = 0.9  # one bright observation
    assert clip_level(ImageStack(frames.copy(), lights)) == np.inf
    plateau = frames.copy()
    plateau[0, 0, 0] = 0.5
    plateau[4, :2, :3] = 0.9  # 6 observations at the top (= k), all in the fifth frame
    assert clip_level(ImageStack(plateau.copy(), lights)) == pytest.approx(0.9, rel=1e-4)
    plateau[4, 1, 2] = 0.5  # 5 < k
    assert clip_level(ImageStack(plateau, lights)) == np.inf
