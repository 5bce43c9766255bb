"""Robust normal solvers (l1, sbl, rpca, robust): accuracy against ground truth,
exposure and chunking invariance, near-field stacks, stats, bad input, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from algorithms.lights import DistantLights
from algorithms.normals import available, solve
from algorithms.render import carton
from algorithms.stack import ImageStack, save_stack

from robust_scenes import angular_error_deg, domes_scene

ROBUST = ("l1", "sbl", "rpca", "robust")


def mean_err(res, scene, mask=None) -> float:
    m = scene.stack.solve_mask() if mask is None else mask
    return float(angular_error_deg(res.normals, scene.normals, m).mean())


@pytest.fixture(scope="module")
def cartons():
    """Rendered cartons (specular lobes + cast shadows) under 24 and 50 distant lights."""
    return {k: carton(96, rig=f"distant{k}", specular=True, cast_shadows=True) for k in (24, 50)}


@pytest.fixture(scope="module")
def domes():
    """Domes on a plate: strong highlights and cast shadows (private fixture)."""
    return {k: domes_scene(80, k) for k in (24, 50)}


@pytest.fixture(scope="module")
def results(cartons, domes):
    out = {}
    for name, scenes in (("carton", cartons), ("domes", domes)):
        for k, sc in scenes.items():
            out[name, k] = {m: mean_err(solve(sc.stack, m), sc) for m in ("l2", *ROBUST)}
    return out


def test_registered():
    assert set(ROBUST) <= set(available())


@pytest.mark.parametrize("scene", ["carton", "domes"])
@pytest.mark.parametrize("k", [24, 50])
def test_robust_methods_beat_l2(results, scene, k):
    err = results[scene, k]
    for m in ROBUST:
        assert err[m] < 0.75 * err["l2"], f"{m} {err[m]:.3f} deg vs l2 {err['l2']:.3f} deg ({scene}, {k} lights)"


@pytest.mark.parametrize("scene", ["carton", "domes"])
@pytest.mark.parametrize("k", [24, 50])
def test_fast_robust_within_0_3_deg_of_best(results, scene, k):
    err = results[scene, k]
    best = min(err[m] for m in ROBUST)
    assert err["robust"] <= best + 0.3, err


def test_absolute_accuracy_on_carton(results):
    # measured: l2 about 1.2 deg, robust methods 0.5-0.75 deg (96 px, see docs/solvers.md)
    for k in (24, 50):
        assert results["carton", k]["robust"] < 0.8
        assert results["carton", k]["l2"] > 1.0


@pytest.mark.parametrize("method", ROBUST)
@pytest.mark.parametrize("gain", [0.01, 100.0])
def test_exposure_invariance(domes, method, gain):
    st = domes[24].stack
    ref = solve(st, method)
    scaled = ImageStack(st.frames * np.float32(gain), st.lights, st.mask)
    res = solve(scaled, method)
    valid = (ref.albedo > 0) & (res.albedo > 0)
    assert valid.mean() > 0.95
    assert angular_error_deg(res.normals, ref.normals, valid).mean() < 0.05
    np.testing.assert_allclose(res.albedo[valid].mean(), gain * ref.albedo[valid].mean(), rtol=1e-3)


@pytest.mark.parametrize("method", ROBUST)
def test_chunked_equals_single_block(domes, method):
    st = domes[24].stack
    n = st.shape[0] * st.shape[1]
    one = solve(st, method, chunk_pixels=n, workers=1)
    many = solve(st, method, chunk_pixels=777, workers=2)
    valid = (one.albedo > 0) & (many.albedo > 0)
    assert valid.mean() > 0.95
    assert angular_error_deg(many.normals, one.normals, valid).mean() < 0.05


@pytest.mark.parametrize("method", ROBUST)
def test_stats_and_confidence(domes, method):
    sc = domes[24]
    res = solve(sc.stack, method)
    st = res.stats
    assert st["method"] == method
    assert st["iterations"] >= 1 and 0.0 <= st["converged_fraction"] <= 1.0
    json.dumps(st)  # report.json must be able to hold it
    assert res.confidence.min() >= 0 and res.confidence.max() <= 1
    # pixels with many true outliers (highlights, shadows) are trusted less
    n_out = sc.outliers.sum(axis=0)
    few, many = n_out <= np.percentile(n_out, 25), n_out >= np.percentile(n_out, 75)
    assert res.confidence[few].mean() > res.confidence[many].mean()


def test_iterative_methods_converge(domes):
    for m in ("l1", "sbl"):
        assert solve(domes[24].stack, m).stats["converged_fraction"] > 0.9
    assert solve(domes[24].stack, "rpca").stats["converged_fraction"] == 1.0


def test_exact_on_lambertian_without_outliers():
    sc = domes_scene(48, 24, specular=0.0, cast_shadows=False)
    lit = (np.einsum("hwc,kc->khw", sc.normals, sc.stack.lights.directions) > 0.05).all(axis=0)
    # rpca is a global fit whose nuclear-norm shrinkage leaves a small bias (measured 0.2 deg)
    for m, tol in (("l1", 0.05), ("sbl", 0.05), ("robust", 0.05), ("rpca", 0.3)):
        assert angular_error_deg(solve(sc.stack, m).normals, sc.normals, lit).mean() < tol, m


@pytest.fixture(scope="module")
def ring():
    return carton(96, rig="ring24", specular=True, cast_shadows=True)


def test_near_field_per_pixel_lights(ring):
    e_l2 = mean_err(solve(ring.stack, "l2"), ring)
    for m in ("l1", "sbl", "robust"):
        assert mean_err(solve(ring.stack, m), ring) < 0.8 * e_l2, m


def test_planar_pixel_lights_match_per_pixel_reference(ring):
    """Near-field kernels on (3, k, n) planes == float64 sums over each pixel's own (k, 3) light vectors."""
    from algorithms.normals._robust_common import PixelLights, leverage

    st = ring.stack
    h, w = st.shape
    rng = np.random.default_rng(3)
    idx = np.sort(rng.choice(h * w, 500, replace=False))
    rows, cols = idx // w, idx % w
    lv = st.lights.pixel_vectors(rows, cols, (h, w)).astype(np.float64)  # (n, k, 3)
    wt = rng.random((st.k, idx.size)).astype(np.float32)
    y = rng.random((st.k, idx.size)).astype(np.float32)
    g = rng.normal(size=(3, idx.size)).astype(np.float32)
    m6 = rng.normal(size=(6, idx.size))
    full = PixelLights(st.lights.planar_vectors(rows, cols, (h, w)))
    sel = rng.random(idx.size) < 0.5
    for lights, keep in ((full, slice(None)), (full.take(sel), sel), (full.take(np.flatnonzero(sel)), sel),
                         (full.take(slice(100, 300)), slice(100, 300))):
        l, ww, yy, gg, mm = lv[keep], wt[:, keep], y[:, keep], g[:, keep], m6[:, keep]
        a, b, wsum = lights.moments(ww, ww * yy)
        ll = np.einsum("nki,nkj->nkij", l, l)
        a_ref = np.einsum("kn,nkij->ijn", ww, ll)[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
        np.testing.assert_allclose(a, a_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b, np.einsum("kn,nkc->cn", ww * yy, l), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(wsum, ww.sum(axis=0), rtol=1e-6)
        np.testing.assert_allclose(lights.predict(gg), np.einsum("nkc,cn->kn", l, gg), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(lights.norms(), np.linalg.norm(l, axis=2).T, rtol=1e-5)
        inv = mm[[0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(3, 3, -1)  # full symmetric from upper triangles
        q_ref = np.einsum("nki,ijn,nkj->kn", l, inv, l)
        np.testing.assert_allclose(leverage(lights, mm), q_ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("method", ["robust", "l1", "sbl"])
def test_near_field_masked_chunks_equal_single_block(ring, method):
    """Near-field light vectors cut per block (index blocks of a mask) == one block over the image."""
    st = ring.stack
    mask = np.zeros(st.shape, bool)
    mask[8:90, 5:70] = True
    masked = ImageStack(st.frames, st.lights, mask)
    one = solve(st, method, chunk_pixels=st.shape[0] * st.shape[1], workers=1)
    many = solve(masked, method, chunk_pixels=999, workers=2)
    valid = mask & (one.albedo > 0) & (many.albedo > 0)
    assert valid.sum() > 0.95 * mask.sum()
    assert angular_error_deg(many.normals, one.normals, valid).mean() < 0.05
    assert not many.albedo[~mask].any()


def test_rpca_near_field_tiles(ring):
    """Near-field RPCA: fall-off compensated, per-tile decompositions, per-pixel L2 on the low-rank part."""
    res = solve(ring.stack, "rpca", tile=32)
    assert res.stats["light_model"] == "near" and res.stats["tiles"] == 9
    assert mean_err(res, ring) < 0.9 * mean_err(solve(ring.stack, "l2"), ring)


def test_mask_and_colour(domes):
    st = domes[24].stack
    mask = np.zeros(st.shape, bool)
    mask[10:40, 20:60] = True
    colour = ImageStack(np.repeat(st.frames[..., None], 3, axis=-1), st.lights, mask)
    for m in ROBUST:
        full = solve(st, m)
        part = solve(colour, m)
        assert (part.albedo[~mask] == 0).all() and (part.albedo[mask] > 0).all()
        if m != "rpca":  # per-pixel methods: the same answer inside the mask
            assert angular_error_deg(part.normals, full.normals, mask).mean() < 0.01


@pytest.mark.parametrize("method", ROBUST)
def test_invalid_input(method):
    rng = np.random.default_rng(0)
    st = ImageStack(rng.random((6, 8, 8), dtype=np.float32), DistantLights(rng.normal(size=(6, 3)) + [0, 0, 3]))
    with pytest.raises(ValueError, match="chunk_pixels"):
        solve(st, method, chunk_pixels=0)
    with pytest.raises(ValueError, match="workers"):
        solve(st, method, workers=0)
    two = ImageStack(st.frames[:2], st.lights.subset([0, 1]))
    with pytest.raises(ValueError, match=">= 3 images"):
        solve(two, method)


def test_invalid_method_params():
    st = domes_scene(16, 8).stack
    for m, kw, msg in [("l1", {"delta": 0}, "delta"), ("l1", {"tol": -1}, "tol"), ("sbl", {"noise_variance": 0}, "noise_variance"),
                       ("rpca", {"rho": 1.0}, "rho"), ("rpca", {"lam": -1}, "lam"), ("robust", {"schedule": ()}, "schedule"),
                       ("robust", {"min_observations": 2}, "min_observations"), ("sbl", {"max_iter": 0}, "max_iter"),
                       ("robust", {"highlight_threshold": 1.0}, "highlight_threshold")]:
        with pytest.raises(ValueError, match=msg):
            solve(st, m, **kw)


def test_all_dark_pixels_are_invalid_not_nan():
    sc = domes_scene(32, 12)
    frames = sc.stack.frames.copy()
    frames[:, :4] = 0
    st = ImageStack(frames, sc.stack.lights)
    for m in ROBUST:
        res = solve(st, m)
        assert np.isfinite(res.normals).all() and (res.albedo[:4] == 0).all() and (res.albedo[4:] > 0).mean() > 0.99


def test_cli_analyze_records_iterations(tmp_path, domes):
    sc = domes_scene(40, 12)
    save_stack(sc.stack, tmp_path / "stack")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "analyze", str(tmp_path / "stack"), "-o", str(out),
         "-m", "robust", "-m", "l1", "-m", "sbl", "-m", "rpca", "--no-gif", "--no-depth"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    for m in ("robust", "l1", "sbl", "rpca"):
        st = report["stats"][m]
        assert st["iterations"] >= 1 and 0 <= st["converged_fraction"] <= 1
        assert (out / f"normal-{m}.png").is_file()


@pytest.mark.parametrize("method", ["l1", "sbl"])
def test_iterations_do_not_depend_on_blocks(domes, method):
    """Pixels iterate independently: results frozen at convergence, compaction only changes the cost."""
    st = domes[24].stack
    n = st.shape[0] * st.shape[1]
    a = solve(st, method, chunk_pixels=n, workers=1)
    b = solve(st, method, chunk_pixels=777, workers=2)
    one, many = a.stats, b.stats
    assert one["iterations"] == many["iterations"]
    # BLAS may round L g differently for another block width (OpenBLAS's edge kernels; seen on an AMD EPYC:
    # 4 pixel-iterations of 6400 x ~48), so a pixel at the tolerance may stop one iteration earlier or later
    for key in ("mean_iterations", "converged_fraction"):
        assert abs(one[key] - many[key]) * n <= 8, key
    cos = np.clip((a.normals * b.normals).sum(-1), -1, 1)
    assert np.degrees(np.arccos(cos)).max() < 0.05  # float32 rounding of unit vectors: ~0.04 deg


@pytest.mark.parametrize("k", [24, 50])
def test_rpca_converges_with_low_rank(cartons, k):
    # a float32 Gram matrix resolves singular values only to ~2.4e-4 sigma_1: the SVT then kept
    # noise (rank 27 of 50) and the ALM stalled near a residual of 2e-4 (54 iterations here, 70 on
    # the bench object); the float64 Gram converges in about 20
    st = solve(cartons[k].stack, "rpca").stats
    assert st["converged_fraction"] == 1.0 and st["stop_criterion"] < 1e-4
    assert st["iterations"] <= 30 and st["rank"] <= 12


def test_sym3_inverse_matches_numpy():
    from algorithms.normals._robust_common import sym3_apply, sym3_inverse

    rng = np.random.default_rng(0)
    m = rng.normal(size=(500, 3, 5))
    full = np.einsum("nik,njk->nij", m, m)
    full[:3] = [[1, 2, 3], [2, 4, 6], [3, 6, 9]]  # singular (rank 1)
    iu = np.triu_indices(3)
    inv, ok = sym3_inverse(full[:, iu[0], iu[1]].T.copy())
    assert not ok[:3].any() and ok[3:].all() and (inv[:, :3] == 0).all()
    ref = np.linalg.inv(full[3:])
    np.testing.assert_allclose(inv[:, 3:].T, ref[:, iu[0], iu[1]], rtol=1e-9, atol=1e-12)
    b = rng.normal(size=(3, 497))
    np.testing.assert_allclose(sym3_apply(inv[:, 3:], b).T, np.einsum("nij,jn->ni", ref, b), rtol=1e-9, atol=1e-12)


def test_robust_per_pixel_kernel_does_not_depend_on_blocks_or_tiles(domes):
    """The compiled kernel fits each pixel on its own: blocks of any size (across its 64-pixel tiles, a last short
    tile, a masked gather) and either thread count give identical results, bit for bit."""
    st = domes[24].stack
    whole = solve(st, "robust", workers=1)
    for chunk, workers in ((777, 2), (64, 1), (65, 2)):
        part = solve(st, "robust", chunk_pixels=chunk, workers=workers)
        for name in ("normals", "albedo", "confidence", "residual"):
            np.testing.assert_array_equal(getattr(part, name), getattr(whole, name), err_msg=f"{name} {chunk}")
    mask = np.zeros(st.shape, bool)
    mask[::3, 1::2] = True  # a sparse mask: the blocks are gathered (contiguous) copies, not views
    sub = solve(ImageStack(st.frames, st.lights, mask), "robust")
    np.testing.assert_array_equal(sub.normals[mask], whole.normals[mask])
    assert not sub.normals[~mask].any()



def test_block_pools_that_overlap_restore_the_blas_threads_once_both_close():
    """The pipeline opens a block pool for the foil beside the solver's, and either may close first: while
    either is open BLAS has one thread, and it gets its threads back only when the last one closes."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from algorithms.normals._common import BlockPool

    def blas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    if not blas_threads():
        pytest.skip("this numpy exposes no BLAS library to threadpoolctl (numpy built without OpenBLAS / MKL), "
                    "so there is no BLAS thread count for the block pools to limit or restore")
    with threadpool_limits(limits=2, user_api="blas"):
        solver, foil = BlockPool(1), BlockPool(1)
        solver.__enter__()
        foil.__enter__()
        assert blas_threads() == {1}
        solver.__exit__(None, None, None)  # the first opened closes first
        assert blas_threads() == {1}, "the foil's pool lost its limit when the solver's closed"
        foil.__exit__(None, None, None)
        assert blas_threads() == {2}, "the last pool to close left BLAS at one thread"
