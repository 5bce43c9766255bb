"""The ``auto`` solver (``robust`` everywhere, ``gloss`` where the robust fit leaves a lobe): close to
``gloss`` on glossy objects, exactly ``robust`` on matte ones, a small refit share on the bench carton."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.lights import DistantLights
from algorithms.normals import available, solve
from algorithms.normals._params import ParamError
from algorithms.render import carton
from algorithms.render.zoo import render_family
from algorithms.stack import ImageStack

from robust_scenes import angular_error_deg, domes_scene


def mean_err(res, sc) -> float:
    return float(angular_error_deg(res.normals, sc.normals, sc.stack.solve_mask()).mean())


@pytest.fixture(scope="module")
def ggx():
    return render_family("ggx-r0.2-sphere", 64, seed=3)


def test_registered():
    assert "auto" in available()


def test_glossy_object_close_to_gloss(ggx):
    """Zoo GGX 0.2 sphere, 50 lights: within 0.3 deg of ``gloss`` and far better than robust / rpca."""
    err = {m: mean_err(solve(ggx.stack, m), ggx) for m in ("robust", "rpca", "gloss", "auto")}
    assert err["auto"] < err["gloss"] + 0.3, err
    assert err["auto"] < 0.4 * err["robust"] and err["auto"] < 0.25 * err["rpca"], err
    assert solve(ggx.stack, "auto").stats["gloss_fraction"] > 0.3


def test_matte_object_is_robust():
    """No lobe, no refit: the normals are those of ``robust``."""
    sc = render_family("lambertian-sphere", 48, seed=2)
    res, rob = solve(sc.stack, "auto"), solve(sc.stack, "robust")
    assert res.stats["gloss_fraction"] == 0
    np.testing.assert_array_equal(res.normals, rob.normals)
    np.testing.assert_array_equal(res.confidence, rob.confidence)


def test_thresholds_off_is_plain_robust(ggx):
    res, rob = solve(ggx.stack, "auto", gloss_threshold=1.0, shift_threshold=180.0,
                            clip_threshold=180.0), solve(ggx.stack, "robust")
    assert res.stats["gloss_fraction"] == 0
    np.testing.assert_array_equal(res.normals, rob.normals)


def test_coated_carton_distant24():
    """The distant24 carton (foil glints on one or two lights, faint broad lobe of the coated paper): the
    residual test alone refitted 0.4 % of it and stayed at robust's 0.63 deg; the shift test refits the
    pixels the lobe tilts by > 2 deg: 0.34 deg at 96 px, gloss 0.13."""
    sc = carton(96, rig="distant24", specular=True, cast_shadows=True)
    err = {m: mean_err(solve(sc.stack, m), sc) for m in ("robust", "gloss", "auto")}
    assert err["auto"] < err["gloss"] + 0.25, err
    assert err["auto"] < 0.6 * err["robust"], err


def test_mild_lobe_shifts_take_the_one_lobe_correction():
    """``refit_threshold`` 4: pixels whose lobe shift is 2-4 deg take the one-lobe fit's corrected normal
    instead of the refit (the faster trade-off, not the default): fewer refitted pixels on the coated carton,
    and closer to ``gloss`` than ``robust``."""
    sc = carton(96, rig="distant24", specular=True, cast_shadows=True)
    every = solve(sc.stack, "auto", linear_threshold=0.0)  # every flagged pixel refitted
    fast = solve(sc.stack, "auto", refit_threshold=4.0, linear_threshold=0.0)
    assert every.stats["corrected_fraction"] == 0
    assert fast.stats["corrected_fraction"] > 0.05, fast.stats["corrected_fraction"]
    assert fast.stats["gloss_fraction"] < every.stats["gloss_fraction"] - 0.05
    assert fast.stats["gloss_fraction"] + fast.stats["corrected_fraction"] == pytest.approx(every.stats["gloss_fraction"])
    err = {m: mean_err(r, sc) for m, r in (("every", every), ("fast", fast), ("robust", solve(sc.stack, "robust")))}
    assert err["fast"] < err["every"] + 0.1 and err["fast"] < 0.7 * err["robust"], err


def test_linear_correction_where_the_lights_separate_the_lobes():
    """The default on distant lights: pixels flagged by a lobe shift of at most 4 deg or by clipping (not by the
    residual test) take the linear sum-of-lobes correction instead of the refit: a fifth of the coated carton's
    refits, within 0.05 deg of refitting them all (0.337 vs 0.335 at 96 px); rings at one elevation always refit."""
    sc = carton(96, rig="distant24", specular=True, cast_shadows=True)
    every, res = solve(sc.stack, "auto", linear_threshold=0.0), solve(sc.stack, "auto")
    assert every.stats["linear_fraction"] == 0
    assert res.stats["linear_fraction"] > 0.05, res.stats["linear_fraction"]
    assert res.stats["gloss_fraction"] + res.stats["linear_fraction"] == pytest.approx(every.stats["gloss_fraction"])
    assert res.stats["gloss_fraction"] < 0.5 * every.stats["gloss_fraction"], res.stats["gloss_fraction"]
    assert mean_err(res, sc) < mean_err(every, sc) + 0.05, (mean_err(res, sc), mean_err(every, sc))
    ring = render_family("print-gradient", 48, seed=0)
    assert solve(ring.stack, "auto").stats["linear_fraction"] == 0


@pytest.mark.parametrize("family, rig", [("print-gradient", None), ("ggx-r0.5-sphere", None),
                                         ("camera-saturated", None), ("foil-mirror", None)])
def test_within_a_quarter_degree_of_gloss(family, rig):
    """The rows the residual test missed (issue #10: ring24 prints and foils, broad GGX, clipped frames):
    within 0.25 deg of ``gloss`` (the 0.3 deg bound with a margin), and better than ``robust``."""
    sc = render_family(family, 64, rig=rig, seed=0)
    err = {m: mean_err(solve(sc.stack, m), sc) for m in ("robust", "gloss", "auto")}
    assert err["auto"] < err["gloss"] + 0.25, err
    assert err["auto"] < err["robust"] - 0.2, err


def test_brushed_foil_takes_the_plain_fit_where_the_clipped_lobe_is_spread(monkeypatch):
    """Brushed foil under the ring (anisotropic lobe, clipped on opposite sides of the ring): the isotropic refit
    neither fits nor reaches it, and the censored-lobe rule gives those pixels the plain least-squares normal
    (excess spread around the axis) or the robust one. 96 px, seed 0: 2.56 deg with the rule, 3.31 without,
    rpca 3.57 (at 256 px: 1.95, 2.75, rpca 2.02)."""
    import algorithms.normals.auto as auto

    sc = render_family("foil-brushed", 96, seed=0)
    res = solve(sc.stack, "auto")
    monkeypatch.setattr(auto, "REFIT_MISFIT", 0.0)  # the rule off
    off = solve(sc.stack, "auto")
    err = {"rule": mean_err(res, sc), "off": mean_err(off, sc), "rpca": mean_err(solve(sc.stack, "rpca"), sc)}
    assert err["rule"] < err["off"] - 0.4, err
    assert err["rule"] < err["rpca"] - 0.5, err
    assert 0.02 < res.stats["censored_fraction"] < 0.5 * res.stats["gloss_fraction"], res.stats
    assert off.stats["censored_fraction"] == 0


def test_ambient_offset_is_modelled_where_the_lights_separate_it():
    """An ambient offset of 0.03 (camera-ambient, distant24): the refit's constant term takes it (robust 7.2,
    gloss 3.0, auto 1.5 deg at 64 px, seed 0); rings at one elevation cannot tell a constant from the diffuse
    term, so their refit has none."""
    from algorithms.normals.auto import ambient_separable

    sc = render_family("camera-ambient", 64, seed=0)
    err = {m: mean_err(solve(sc.stack, m), sc) for m in ("robust", "gloss")}
    res = solve(sc.stack, "auto")
    assert res.stats["ambient_term"] is True
    assert mean_err(res, sc) < 0.7 * err["gloss"] and mean_err(res, sc) < 0.3 * err["robust"], (mean_err(res, sc), err)
    for rig, separable in (("distant24", True), ("distant50", True), ("ring24", False), ("quad4", False),
                           ("scanner4", False)):
        assert ambient_separable(render_family("carton-emboss", 16, rig=rig, seed=0).stack) is separable, rig
    assert solve(render_family("print-plain", 32, seed=0).stack, "auto").stats["ambient_term"] is False


def test_lobe_shift_sees_lobes_not_noise():
    """The shift test: 0 on a noisy Lambertian sphere (the lobe is not significant), degrees on a GGX one."""
    from algorithms.normals.auto import auto_block

    out = {}
    for name in ("lambertian-sphere", "ggx-r0.35-sphere"):
        sc = render_family(name, 48, seed=1)
        st = sc.stack
        m = st.solve_mask().ravel()
        i = np.ascontiguousarray(st.frames.reshape(st.k, -1)[:, m])
        g, _, _, _, tests = auto_block(i, st.lights.matrix(), shadow_threshold=0.05, saturation=np.inf, band=0.25,
                                       z_min=3.0, min_count=14, lobe_observations=5)
        out[name] = tests[(g != 0).any(axis=1), 0]
    assert np.mean(out["lambertian-sphere"] > 1.0) < 0.01, np.percentile(out["lambertian-sphere"], 99)
    assert np.median(out["ggx-r0.35-sphere"]) > 1.0, np.median(out["ggx-r0.35-sphere"])


def test_domes_not_worse_than_robust():
    sc = domes_scene(80, 24)
    assert mean_err(solve(sc.stack, "auto"), sc) < mean_err(solve(sc.stack, "robust"), sc) + 0.05


def test_near_field_mask_and_exposure():
    sc = render_family("mixed-board", 64, seed=1)
    st = sc.stack
    res = solve(st, "auto")
    assert res.stats["light_model"] == "near"
    assert mean_err(res, sc) <= mean_err(solve(st, "robust"), sc) + 0.05
    half = st.solve_mask().copy()
    half[:, :32] = False
    sub = solve(ImageStack(st.frames * np.float32(50), st.lights, half), "auto")
    assert not sub.normals[~half].any()
    assert angular_error_deg(sub.normals, res.normals, half).mean() < 0.05


def test_bad_input():
    rng = np.random.default_rng(0)
    st = ImageStack(rng.random((6, 8, 8), dtype=np.float32), DistantLights(rng.normal(size=(6, 3)) + [0, 0, 3]))
    for kw, name in [({"gloss_threshold": -0.1}, "gloss_threshold"), ({"gloss_threshold": 2}, "gloss_threshold"),
                     ({"lobe_observations": 0}, "lobe_observations"), ({"exponents": (0.0,)}, "exponents"),
                     ({"shift_threshold": -1.0}, "shift_threshold"), ({"lobe_z": -1.0}, "lobe_z"),
                     ({"test_band": 0.0}, "test_band"), ({"clip_threshold": 181.0}, "clip_threshold"),
                     ({"refit_threshold": -1.0}, "refit_threshold"), ({"linear_threshold": 181.0}, "linear_threshold"),
                     ({"workers": 0}, "workers")]:
        with pytest.raises(ParamError, match=name):
            solve(st, "auto", **kw)
