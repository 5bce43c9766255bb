"""L2 (Woodham) normals: accuracy on renders and real data, shadow handling, chunking, bad input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from algorithms.calibrate import angular_errors_deg
from algorithms.errors import StackError
from algorithms.lights import DistantLights, NearFieldLights, ring_positions
from algorithms.normals import solve
from algorithms.normals import l2
from algorithms.normals.l2 import solve_l2
from algorithms.render import lambertian_sphere, rig_lights
from algorithms.stack import ImageStack, load_stack

DATA = Path(__file__).resolve().parents[1] / "data" / "uw-psm"


def mean_error(res, truth: np.ndarray, mask: np.ndarray) -> float:
    return float(angular_errors_deg(res.normals[mask], truth[mask]).mean())


def analytic_sphere(size: int, lights, *, radius_frac: float = 0.45, albedo: float = 0.7):
    """Independent fixture: a hemisphere's unit normals and its Lambertian frames (no clamping).

    Only pixels whose normal is within 40 degrees of +z are kept, so every
    light in the tests below sees each of them (no attached shadows).
    """
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    r = radius_frac * size
    x = (xx - (size - 1) / 2) / r
    y = ((size - 1) / 2 - yy) / r  # y up
    rho2 = x**2 + y**2
    mask = rho2 < np.sin(np.radians(40)) ** 2
    n = np.dstack([x, y, np.sqrt(np.clip(1 - rho2, 0, None))]) * mask[..., None]
    lv = lights.pixel_vectors(yy.ravel().astype(int), xx.ravel().astype(int), (size, size)).astype(np.float64)
    frames = albedo * np.einsum("nkc,nc->kn", lv, n.reshape(-1, 3)).reshape(lights.k, size, size)
    return n, np.clip(frames, 0, None).astype(np.float32), mask


def spiral_lights(k: int = 12, tilt_deg: float = 35.0) -> DistantLights:
    a = np.linspace(0, 2 * np.pi, k, endpoint=False)
    t = np.radians(tilt_deg) * np.linspace(0.4, 1.0, k)
    return DistantLights(np.column_stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)]))


# --------------------------------------------------------------------------- accuracy


def test_lambertian_render_distant_noise_free():
    scene = lambertian_sphere(64, shadows=False)
    res = solve(scene.stack, "l2")
    mask = scene.stack.mask
    assert mean_error(res, scene.normals, mask) < 0.5
    np.testing.assert_allclose(res.albedo[mask], scene.albedo[mask], rtol=1e-3)
    assert res.residual[mask].max() < 1e-3
    assert res.confidence[mask].min() > 0.99
    # outside the mask everything is zero
    assert not res.normals[~mask].any() and not res.albedo[~mask].any()


def test_analytic_sphere_distant_matches_independent_fixture():
    lights = spiral_lights()
    n, frames, mask = analytic_sphere(80, lights)
    res = solve(ImageStack(frames, lights, mask=mask), "l2")
    assert mean_error(res, n, mask) < 0.01
    np.testing.assert_allclose(np.linalg.norm(res.normals[mask], axis=-1), 1, atol=1e-5)
    np.testing.assert_allclose(res.albedo[mask], 0.7, rtol=1e-4)


def test_near_field_model_on_near_field_render():
    lights = rig_lights("ring24", (64, 64), 0.5)
    assert not lights.is_distant
    scene = lambertian_sphere(64, lights=lights, shadows=False)
    mask = scene.stack.mask
    near = mean_error(solve(scene.stack, "l2"), scene.normals, mask)
    assert near < 0.5
    # the same frames solved with a distant approximation of the same ring are clearly worse
    distant = ImageStack(scene.stack.frames, DistantLights(lights.mean_directions((64, 64))), mask=mask)
    far = mean_error(solve(distant, "l2"), scene.normals, mask)
    assert far > 2.0 and far > 10 * near


def test_near_field_analytic_exact():
    lights = NearFieldLights(ring_positions(24, 60.0, 0.0), working_distance_mm=100.0, pixel_size_mm=0.25, mu=1.0)
    n, frames, mask = analytic_sphere(120, lights)
    res = solve(ImageStack(frames, lights, mask=mask), "l2")
    assert mean_error(res, n, mask) < 0.01


def _near_reference(frames: np.ndarray, lights, mask: np.ndarray | None, wts: np.ndarray | None):
    """Float64 per-pixel least squares on the explicit light vectors (``pixel_vectors``): g (n, 3), residual (n,)."""
    k, h, w = frames.shape
    rr, cc = np.mgrid[0:h, 0:w]
    lv = lights.pixel_vectors(rr.ravel(), cc.ravel(), (h, w)).astype(np.float64)  # (n, k, 3)
    i = frames.reshape(k, -1).T.astype(np.float64)  # (n, k)
    wt = np.ones_like(i) if wts is None else wts
    a = np.einsum("nk,nkc,nkd->ncd", wt, lv, lv)
    g = np.linalg.solve(a, np.einsum("nk,nkc,nk->nc", wt, lv, i)[..., None])[..., 0]
    res = np.sqrt((wt * (i - np.einsum("nkc,nc->nk", lv, g)) ** 2).sum(1) / wt.sum(1))
    return g, res


@pytest.mark.parametrize("mu, weighted, masked", [(0.0, False, None), (1.0, False, "dense"), (2.5, True, None),
                                                  (0.0, True, "sparse"), (0.0, False, "sparse")])
def test_near_field_factored_path_matches_explicit_light_vectors(mu, weighted, masked):
    """The factored near-field path (no per-pixel light vectors) is the least-squares solve on them."""
    rng = np.random.default_rng(5)
    h, w = 37, 52
    lights = NearFieldLights(ring_positions(12, 50.0, 5.0, 10.0), working_distance_mm=90.0, pixel_size_mm=0.9,
                             intensities=rng.uniform(0.8, 1.2, 12), mu=mu)
    frames = rng.uniform(0.05, 1.0, (12, h, w)).astype(np.float32)
    mask = None if masked is None else rng.uniform(size=(h, w)) < (0.9 if masked == "dense" else 0.3)
    params = {"shadow_threshold": 0.3} if weighted else {}
    for chunk in (None, 100):  # one row per block; the unweighted inverse is reused on the second pass
        res = solve(ImageStack(frames, lights, mask=mask), "l2", chunk_pixels=chunk, **params)
        wts = (frames > 0.3 * frames.max(axis=0)).reshape(12, -1).T.astype(float) if weighted else None
        g, resid = _near_reference(frames, lights, mask, wts)
        keep = np.ones(h * w, bool) if mask is None else mask.ravel()
        got = res.normals.reshape(-1, 3)[keep] * res.albedo.ravel()[keep, None]
        np.testing.assert_allclose(got, g[keep], rtol=0, atol=2e-5 * np.abs(g).max())
        # the residual comes from sum w i^2 - b.g in float32: exact to a few hundred eps of mean(w i^2)
        # (182 eps at most over seeds 0-19 of the weighted case), so compare the squares on that scale
        i = frames.reshape(12, -1).T.astype(np.float64)
        ms = ((i * i) if wts is None else (wts * i * i)).sum(1) / (12 if wts is None else wts.sum(1))
        np.testing.assert_array_less(np.abs(res.residual.ravel().astype(np.float64) ** 2 - resid ** 2)[keep],
                                     256 * np.finfo(np.float32).eps * ms[keep])
        assert res.stats["path"] == "near" and res.stats["valid_pixels"] == keep.sum()
        assert not res.albedo.ravel()[~keep].any() and not res.confidence.ravel()[~keep].any()


@pytest.mark.parametrize("mu, masked", [(0.0, None), (2.5, "sparse")])
def test_near_field_frames_added_one_by_one_match_the_solve(mu, masked):
    """:class:`l2.NearStream` (a capture's frames summed as they land) gives the least-squares solve's normals,
    albedo and residual; a stream that is not the stack's, a missing frame or an extra one is refused."""
    rng = np.random.default_rng(8)
    h, w = 29, 41
    lights = NearFieldLights(ring_positions(10, 50.0, 5.0, 10.0), working_distance_mm=90.0, pixel_size_mm=0.9,
                             intensities=rng.uniform(0.8, 1.2, 10), mu=mu)
    frames = rng.uniform(0.05, 1.0, (10, h, w)).astype(np.float32)
    mask = None if masked is None else rng.uniform(size=(h, w)) < 0.3
    stack = ImageStack(frames, lights, mask=mask)
    stream = l2.stream_l2(lights, (h, w), chunk_pixels=100)
    for j, frame in enumerate(frames):
        with pytest.raises(ValueError, match="frames were added"):
            stream.finish(stack)
        stream.add(frame)
    with pytest.raises(ValueError, match="added already"):
        stream.add(frames[0])
    res, ref = stream.finish(stack), solve(stack, "l2")
    g, resid = _near_reference(frames, lights, mask, None)
    keep = np.ones(h * w, bool) if mask is None else mask.ravel()
    got = res.normals.reshape(-1, 3)[keep] * res.albedo.ravel()[keep, None]
    np.testing.assert_allclose(got, g[keep], rtol=0, atol=2e-5 * np.abs(g).max())
    np.testing.assert_allclose(res.residual.ravel()[keep], resid[keep], atol=2e-5)
    for field in ("normals", "albedo", "confidence", "residual"):
        np.testing.assert_allclose(getattr(res, field), getattr(ref, field), atol=1e-5)
    assert res.stats["streamed"] and res.stats["valid_pixels"] == ref.stats["valid_pixels"] == keep.sum()
    other = NearFieldLights(ring_positions(10, 55.0, 5.0, 10.0), working_distance_mm=90.0, pixel_size_mm=0.9)
    with pytest.raises(ValueError, match="not the one streamed"):
        stream.finish(ImageStack(frames, other))
    assert l2.stream_l2(lights, (h, w), shadow_threshold=0.1) is None  # a weight needs every frame
    assert l2.stream_l2(DistantLights(lights.mean_directions((h, w))), (h, w)) is None


def test_near_field_kept_inverse_follows_the_rig():
    """A second stack with other LED positions or another frame size is not solved with the first one's matrices."""
    rng = np.random.default_rng(6)
    frames = rng.uniform(0.1, 1.0, (8, 30, 40)).astype(np.float32)
    first = NearFieldLights(ring_positions(8, 40.0, 0.0), working_distance_mm=80.0, pixel_size_mm=0.5)
    moved = NearFieldLights(ring_positions(8, 45.0, 0.0), working_distance_mm=80.0, pixel_size_mm=0.5)
    for lights, fr in [(first, frames), (moved, frames), (first, frames[:, :, :35]), (first, frames)]:
        res = solve(ImageStack(fr, lights), "l2")
        g, _ = _near_reference(fr, lights, None, None)
        np.testing.assert_allclose(res.normals.reshape(-1, 3) * res.albedo.reshape(-1, 1), g,
                                   atol=2e-5 * np.abs(g).max())


@pytest.fixture
def near_files(tmp_path):
    """Kept near-field inverses as files in a fresh folder (as a station's workers keep them), reset after."""
    l2.keep_near_inverses(tmp_path)
    yield tmp_path
    l2.keep_near_inverses(None)


def _no_inverse(*args, **kwargs):
    raise AssertionError("the inverse normal matrices were computed again instead of mapped from the file")


def test_near_field_inverse_file_is_shared_and_replaced(near_files, monkeypatch):
    """The first solve writes the kept inverse to a file; a process without it in memory maps the file (no
    recompute), gets the same normals, and a changed rig replaces the file (one kept)."""
    rng = np.random.default_rng(7)
    frames = rng.uniform(0.1, 1.0, (8, 30, 40)).astype(np.float32)
    first = NearFieldLights(ring_positions(8, 40.0, 0.0), working_distance_mm=80.0, pixel_size_mm=0.5)
    moved = NearFieldLights(ring_positions(8, 45.0, 0.0), working_distance_mm=80.0, pixel_size_mm=0.5)
    computed = solve(ImageStack(frames, first), "l2")
    files = sorted(near_files.glob("near-inverse-*.npy"))
    assert len(files) == 1 and np.load(files[0]).shape == (7, 30 * 40)
    l2.keep_near_inverses(near_files)  # another worker: nothing in memory, the same folder
    with monkeypatch.context() as m:
        m.setattr(l2, "inv_sym3_planar", _no_inverse)
        mapped = solve(ImageStack(frames, first), "l2")
    np.testing.assert_array_equal(mapped.normals, computed.normals)
    np.testing.assert_array_equal(mapped.albedo, computed.albedo)
    res = solve(ImageStack(frames, moved), "l2")
    g, _ = _near_reference(frames, moved, None, None)
    np.testing.assert_allclose(res.normals.reshape(-1, 3) * res.albedo.reshape(-1, 1), g, atol=2e-5 * np.abs(g).max())
    assert [p.name for p in near_files.glob("near-inverse-*.npy")] != [files[0].name]
    assert len(list(near_files.glob("near-inverse-*.npy"))) == 1


def test_near_field_inverse_file_damaged_or_unwritable(near_files, tmp_path_factory, monkeypatch):
    """A truncated file is recomputed (not read as an inverse); an unwritable folder, or a disk without
    room for it, keeps it in memory."""
    rng = np.random.default_rng(8)
    frames = rng.uniform(0.1, 1.0, (8, 20, 25)).astype(np.float32)
    lights = NearFieldLights(ring_positions(8, 40.0, 0.0), working_distance_mm=80.0, pixel_size_mm=0.5)
    assert l2.prepare_near_inverse(lights, (20, 25))
    assert not l2.prepare_near_inverse(spiral_lights(8), (20, 25))  # distant lights: nothing to keep
    (path,) = near_files.glob("near-inverse-*.npy")
    path.write_bytes(path.read_bytes()[:-100])
    g, _ = _near_reference(frames, lights, None, None)
    blocked = tmp_path_factory.mktemp("blocked") / "file-not-folder"
    blocked.write_text("")
    for folder in (near_files, blocked):
        l2.keep_near_inverses(folder)
        res = solve(ImageStack(frames, lights), "l2")
        np.testing.assert_allclose(res.normals.reshape(-1, 3) * res.albedo.reshape(-1, 1), g,
                                   atol=2e-5 * np.abs(g).max())
    assert np.load(path).shape == (7, 20 * 25)  # rewritten whole
    roomy = tmp_path_factory.mktemp("roomy")
    monkeypatch.setattr(l2, "NEAR_FILE_ROOM", 1e15)  # more than any disk has free
    l2.keep_near_inverses(roomy)
    res = solve(ImageStack(frames, lights), "l2")
    np.testing.assert_allclose(res.normals.reshape(-1, 3) * res.albedo.reshape(-1, 1), g, atol=2e-5 * np.abs(g).max())
    assert not list(roomy.iterdir())


def test_noise_residual_matches_sigma():
    rng = np.random.default_rng(0)
    lights = spiral_lights(24)
    n, frames, mask = analytic_sphere(96, lights)
    sigma = 0.01
    noisy = frames + rng.normal(0, sigma, frames.shape).astype(np.float32)
    res = solve(ImageStack(noisy, lights, mask=mask), "l2")
    # RMS residual over k observations of a 3-parameter fit: sigma * sqrt((k - 3) / k)
    expected = sigma * np.sqrt((24 - 3) / 24)
    assert abs(np.sqrt(np.mean(res.residual[mask] ** 2)) - expected) < 0.1 * expected
    assert mean_error(res, n, mask) < 2.0


def test_shadow_threshold_drops_attached_shadows():
    scene = lambertian_sphere(64, shadows=True)
    mask = scene.stack.mask
    obs = scene.stack.frames[:, mask]
    shadowed = (obs <= 1e-3 * obs.max(axis=0)).any(axis=0)
    assert (obs == 0).any(axis=0).mean() > 0.2  # the limb really is in shadow for some lights
    plain = solve(scene.stack, "l2")
    dropped = solve(scene.stack, "l2", shadow_threshold=1e-3)
    assert mean_error(plain, scene.normals, mask) > 2.0
    assert mean_error(dropped, scene.normals, mask) < 0.5
    # confidence tells which pixels lost observations
    conf = dropped.confidence[mask]
    assert conf[~shadowed].min() > 0.99 and conf[shadowed].max() < 1.0


def test_saturation_threshold_drops_clipped_observations():
    lights = spiral_lights(12)
    n, frames, mask = analytic_sphere(64, lights, albedo=1.1)
    clipped = np.minimum(frames, 1.0)
    assert (clipped[:, mask] >= 1.0).any(axis=0).mean() > 0.3
    plain = mean_error(solve(ImageStack(clipped, lights, mask=mask), "l2"), n, mask)
    res = solve(ImageStack(clipped, lights, mask=mask), "l2", saturation_threshold=0.999)
    assert res.stats["valid_pixels"] == mask.sum()
    assert mean_error(res, n, mask) < 0.05 < plain


def test_min_observations_marks_pixels_invalid():
    lights = spiral_lights(12)
    n, frames, mask = analytic_sphere(48, lights)
    frames = frames.copy()
    frames[:9, 20, 20] = 0  # leave 3 lit observations at one pixel
    res = solve(ImageStack(frames, lights, mask=mask), "l2", shadow_threshold=1e-3, min_observations=4)
    assert not res.normals[20, 20].any() and res.confidence[20, 20] == 0
    assert res.stats["valid_pixels"] == mask.sum() - 1


def test_colour_stack_is_solved_as_grey():
    lights = spiral_lights(12)
    _, frames, mask = analytic_sphere(48, lights)
    colour = np.stack([frames * 0.8, frames, frames * 1.2], axis=-1)
    a = solve(ImageStack(colour, lights, mask=mask), "l2")
    b = solve(ImageStack(frames, lights, mask=mask), "l2")
    np.testing.assert_allclose(a.normals, b.normals, atol=1e-6)
    np.testing.assert_allclose(a.albedo, b.albedo, rtol=1e-5)


# --------------------------------------------------------------------------- blocks and threads


@pytest.mark.parametrize("case", ["distant-full", "distant-gather", "distant-dense-mask", "weighted", "near"])
def test_chunked_equals_unchunked(case):
    rng = np.random.default_rng(1)
    size = 72
    if case == "near":
        lights = NearFieldLights(ring_positions(8, 40.0, 0.0), working_distance_mm=80.0, pixel_size_mm=0.3)
    else:
        lights = spiral_lights(10)
    n, frames, mask = analytic_sphere(size, lights)
    frames = frames + rng.uniform(0, 0.02, frames.shape).astype(np.float32)
    params = {}
    if case == "distant-full":
        mask = None
    elif case == "distant-dense-mask":
        mask = np.ones((size, size), bool)
        mask[::7, ::5] = False
    elif case == "weighted":
        params = {"shadow_threshold": 0.05}
    stack = ImageStack(frames, lights, mask=mask)
    whole = solve(stack, "l2", chunk_pixels=size * size, workers=1, **params)
    for chunk, workers in [(97, 1), (97, 3), (1000, 2)]:
        part = solve(stack, "l2", chunk_pixels=chunk, workers=workers, **params)
        np.testing.assert_allclose(part.normals, whole.normals, atol=2e-6)
        np.testing.assert_allclose(part.albedo, whole.albedo, rtol=2e-6, atol=1e-7)
        np.testing.assert_allclose(part.residual, whole.residual, atol=2e-5)
        np.testing.assert_allclose(part.confidence, whole.confidence, atol=2e-4)
    if mask is not None:
        assert not whole.normals[~mask].any() and not whole.confidence[~mask].any()


def test_result_layout():
    lights = spiral_lights(12)
    _, frames, mask = analytic_sphere(40, lights)
    res = solve(ImageStack(frames, lights), "l2")
    for arr, shape in [(res.normals, (40, 40, 3)), (res.albedo, (40, 40)), (res.confidence, (40, 40)), (res.residual, (40, 40))]:
        assert arr.shape == shape and arr.dtype == np.float32 and arr.flags["C_CONTIGUOUS"]
    assert res.stats["method"] == "l2" and res.stats["timings"]["solve"] > 0


# --------------------------------------------------------------------------- real data


def test_uw_psm_buddha_with_reference_lights():
    stack = load_stack(DATA / "buddha", lights=DATA / "lights_reference.txt")
    ref = np.load(DATA / "buddha" / "normals_reference.npz")["normals"]
    err = angular_errors_deg(solve(stack, "l2").normals[stack.mask], ref[stack.mask])
    # dataset README: "about 4.6 degrees (median 1.8)"; issue #2 asks <= 5
    assert err.mean() <= 5.0
    assert np.median(err) < 2.5


# --------------------------------------------------------------------------- bad input


def test_invalid_input():
    lights = spiral_lights(12)
    _, frames, mask = analytic_sphere(16, lights)
    stack = ImageStack(frames, lights, mask=mask)
    with pytest.raises(ValueError, match="min_observations"):
        solve_l2(stack, min_observations=2)
    with pytest.raises(ValueError, match="chunk_pixels"):
        solve_l2(stack, chunk_pixels=0)
    with pytest.raises(ValueError, match="workers"):
        solve_l2(stack, workers=0)
    with pytest.raises(ValueError, match=">= 3 images"):
        solve_l2(ImageStack(frames[:2], lights.subset([0, 1])))
    with pytest.raises(ValueError, match="coplanar"):
        flat = DistantLights(np.array([[1, 0, 1], [0, 1, 1], [1, 1, 2], [2, 1, 3]], float))
        solve_l2(ImageStack(frames[:4], flat))
    with pytest.raises(StackError, match="no light model"):
        solve(ImageStack(frames), "l2")
    with pytest.raises(ValueError, match="unknown normal method"):
        solve(stack, "nope")
    bad = frames.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(StackError, match="NaN"):
        ImageStack(bad, lights)


def test_map_blocks_bounds_pending_work_and_reraises():
    import threading

    from algorithms.normals._common import map_blocks

    produced, done = [], []
    lock = threading.Lock()

    def items():
        for n in range(50):
            with lock:
                # at most 2 x workers submitted but unfinished blocks at any time
                assert n - len(done) <= 4
            produced.append(n)
            yield n

    def work(n):
        with lock:
            done.append(n)

    map_blocks(work, items(), 2)
    assert sorted(done) == list(range(50))

    def boom(n):
        if n == 7:
            raise ValueError("block 7 failed")

    with pytest.raises(ValueError, match="block 7 failed"):
        map_blocks(boom, range(100), 2)
    with pytest.raises(ValueError, match="workers"):
        map_blocks(work, range(3), 0)


@pytest.mark.parametrize(
    "params, needle",
    [
        ({"workers": float("nan")}, "workers must be an integer >= 1"),
        ({"workers": 1.5}, "workers must be an integer >= 1"),
        ({"workers": True}, "workers must be an integer >= 1"),
        ({"chunk_pixels": 0}, "chunk_pixels must be an integer >= 1"),
        ({"min_observations": float("nan")}, "min_observations must be an integer >= 3"),
        ({"shadow_threshold": -0.1}, "shadow_threshold must be a number in [0, 1]"),
        ({"shadow_threshold": float("nan")}, "shadow_threshold must be a number in [0, 1]"),
        ({"saturation_threshold": 0.0}, "saturation_threshold must be a number"),
    ],
)
def test_l2_refuses_bad_parameters_before_any_work(params, needle):
    from algorithms.normals import solve
    from algorithms.render import lambertian_sphere

    with pytest.raises(ValueError, match=re.escape(needle)):
        solve(lambertian_sphere(16).stack, "l2", **params)
