"""Depth from normals: signs, accuracy against analytic and rendered ground truth, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.fft import dctn as scipy_dctn, idctn as scipy_idctn

from algorithms import integrate
from algorithms.integrate import depth_from_normals, surface_gradients
from algorithms.normals import solve
from algorithms.render import carton, carton_surface, lambertian_sphere, sphere_surface


def normals_of(z: np.ndarray, pixel: float = 1.0) -> np.ndarray:
    """Unit normals (x right, y up, z to camera) of a height field by central differences."""
    dz_drow, dz_dcol = np.gradient(z.astype(np.float64), pixel)
    n = np.dstack([-dz_dcol, dz_drow, np.ones_like(z, dtype=np.float64)])
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def rel_rms(est: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """RMS depth error over ``mask`` after removing each connected piece's offset, / depth range."""
    labels, count = ndimage.label(mask)
    err = np.zeros(mask.shape)
    for i in range(1, count + 1):
        piece = labels == i
        err[piece] = (est - truth)[piece] - (est - truth)[piece].mean()
    return float(np.sqrt(np.mean(err[mask] ** 2)) / np.ptp(truth[mask]))


def emboss(h: int, w: int) -> np.ndarray:
    """Analytic embossed sheet (pixels): raised plateau with soft shoulders, a V crease, a dome."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    box = np.clip(np.minimum.reduce([xx - 0.2 * w, 0.6 * w - xx, yy - 0.25 * h, 0.7 * h - yy]) / 6.0, 0, 1)
    plateau = 4.0 * box * box * (3 - 2 * box)
    crease = -2.0 * np.clip(1 - np.abs(xx - 0.8 * w) / 5.0, 0, 1)
    dome = 6.0 * np.exp(-((xx - 0.75 * w) ** 2 + (yy - 0.3 * h) ** 2) / (2 * (0.08 * w) ** 2))
    return plateau + crease + dome


def test_signs_x_right_y_up():
    # z = 0.3 x + 0.2 y with x right, y up: depth grows to the right and towards row 0
    n = np.zeros((20, 30, 3))
    n[...] = np.array([-0.3, -0.2, 1.0]) / np.linalg.norm([-0.3, -0.2, 1.0])
    p, q = surface_gradients(n)
    assert np.allclose(p, 0.3) and np.allclose(q, 0.2)
    partial = np.ones((20, 30), bool)
    partial[:5, :5] = False
    for mask, method in [(None, "dct"), (partial, "sparse")]:
        z = depth_from_normals(n, mask=mask, method=method)
        valid = np.isfinite(z)
        assert np.allclose(np.diff(z, axis=1)[valid[:, 1:] & valid[:, :-1]], 0.3, atol=1e-4)
        assert np.allclose(np.diff(z, axis=0)[valid[1:] & valid[:-1]], -0.2, atol=1e-4)
        assert abs(float(np.nanmean(z))) < 1e-4  # zero mean over the mask


@pytest.mark.parametrize("method", ["dct", "sparse"])
def test_analytic_sphere(method):
    size, r = 160, 70.0
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    x, y = xx - (size - 1) / 2, (size - 1) / 2 - yy
    inside = x * x + y * y < r * r
    z = np.sqrt(np.clip(r * r - x * x - y * y, 0, None))
    n = np.dstack([x, y, z]) / r
    n[~inside] = (0, 0, 1) if method == "dct" else (0, 0, 0)  # dct: flat floor around the sphere
    est = depth_from_normals(n, mask=inside, method=method)
    assert np.isnan(est[~inside]).all() and np.isfinite(est[inside]).all()
    assert est.dtype == np.float32
    assert rel_rms(est, z, inside) < 0.01
    # the top of the sphere is closest to the camera
    assert np.unravel_index(np.nanargmax(est), est.shape) in {(79, 79), (79, 80), (80, 79), (80, 80)}


def test_rendered_sphere_from_l2_normals():
    # normals solved by L2 from a rendered shadow-free stack (the lit-by-all cap), integrated in mm
    scene = lambertian_sphere(128, shadows=False)
    res = solve(scene.stack, "l2")
    mask = scene.stack.mask
    est = depth_from_normals(res.normals, mask=mask, pixel_size_mm=scene.pixel_size_mm)
    assert rel_rms(est, scene.depth_mm, mask) < 0.01


@pytest.mark.parametrize("method", ["dct", "sparse"])
def test_rendered_sphere_ground_truth(method):
    # the renderer's normals are (0, 0, 1) around the disc: dct integrates the whole frame
    scene = lambertian_sphere(128)
    mask = None if method == "dct" else scene.mask
    est = depth_from_normals(scene.normals, mask=mask, method=method, pixel_size_mm=scene.pixel_size_mm)
    assert rel_rms(est, scene.depth_mm, scene.mask) < 0.01


@pytest.mark.parametrize("method", ["dct", "sparse"])
def test_rendered_carton_embossing(method):
    surf = carton_surface(192, pixel_size_mm=0.05, foil_shape="star", emboss_height_mm=0.3)
    mask = np.ones(surf.shape, bool)
    if method == "sparse":
        mask[10:40, 80:112] = False  # a die-cut window
    est = depth_from_normals(surf.normals, mask=mask, method=method, pixel_size_mm=surf.pixel_size_mm)
    assert rel_rms(est, surf.depth_mm, mask) < 0.01
    # the emboss plateau stands 0.3 mm above the sheet
    inner = ndimage.binary_erosion(surf.emboss_mask, iterations=15) & mask
    flat = ~ndimage.binary_dilation(surf.emboss_mask, iterations=15) & mask & (surf.depth_mm == 0)
    assert np.median(est[inner]) - np.median(est[flat]) == pytest.approx(0.3, abs=0.015)


def test_rendered_carton_from_near_field_l2_normals():
    # end to end: ring24 near-field render -> L2 with the near-field model -> depth in mm
    # (matte: the foil lobe would bias L2 itself, which is the robust solvers' business)
    scene = carton(160, rig="ring24", foil_shape="circle", specular=False, cast_shadows=False)
    res = solve(scene.stack, "l2")
    est = depth_from_normals(res.normals, mask=res.albedo > 0, pixel_size_mm=scene.pixel_size_mm)
    assert rel_rms(est, scene.depth_mm, scene.mask) < 0.01


def test_analytic_emboss_irregular_mask_and_units():
    h, w = 120, 150
    z = emboss(h, w)
    n = normals_of(z)
    yy, xx = np.mgrid[0:h, 0:w]
    mask = ((xx - 75) / 70.0) ** 2 + ((yy - 60) / 55.0) ** 2 < 1
    mask &= ~((np.abs(xx - 40) < 2) & (yy > 30))  # a slit
    est_px = depth_from_normals(n, mask=mask)
    assert rel_rms(est_px, z, mask) < 0.01
    est_mm = depth_from_normals(n, mask=mask, pixel_size_mm=0.1)
    assert np.allclose(est_mm[mask], 0.1 * est_px[mask], rtol=1e-5, atol=1e-6)


def test_dct_and_sparse_solve_the_same_equations():
    z = emboss(64, 80)
    n = normals_of(z)
    almost = np.ones(z.shape, bool)
    almost[0, 0] = False  # not a rectangle any more: the sparse path runs
    a = depth_from_normals(n, method="dct")
    b = depth_from_normals(n, mask=almost, method="sparse")
    assert np.isnan(b[0, 0])
    diff = (a - b)[almost]
    assert np.abs(diff - diff.mean()).max() < 0.02 * np.ptp(z)


def test_multigrid_stage_matches():
    # a comb of slits; force the multigrid stage from the start and compare with the default path
    h, w = 90, 100
    z = emboss(h, w)
    n = normals_of(z)
    mask = np.ones((h, w), bool)
    mask[10:, 10::12] = False
    p, q = surface_gradients(n)
    amg = integrate._solve_masked(p, -q, mask, tol=1e-8, dct_budget=0)
    default = depth_from_normals(n, mask=mask, tol=1e-8)
    assert rel_rms(amg, z, mask) < 0.01
    assert np.allclose(amg[mask], default[mask], atol=1e-4 * np.ptp(z))


def test_pieces_are_zero_mean_each_and_isolated_pixels_are_finite():
    h, w = 60, 100
    z = emboss(h, w) + 0.05 * np.arange(w)[None, :]
    n = normals_of(z)
    yy, xx = np.mgrid[0:h, 0:w]
    left = (xx - 25) ** 2 + (yy - 30) ** 2 < 400
    right = (xx - 75) ** 2 + (yy - 30) ** 2 < 400
    lone = (xx == 50) & (yy == 5)
    est = depth_from_normals(n, mask=left | right | lone)
    assert abs(est[left].mean()) < 1e-4 and abs(est[right].mean()) < 1e-4
    assert est[lone][0] == 0.0
    assert rel_rms(est, z, left | right) < 0.01


def test_mask_none_uses_nonzero_normals():
    sphere = sphere_surface(64)
    n = sphere.normals.copy()
    n[~sphere.mask] = 0
    est = depth_from_normals(n)
    assert (np.isfinite(est) == sphere.mask).all()
    # values outside an explicit mask are ignored, NaN included
    n[~sphere.mask] = np.nan
    assert np.allclose(depth_from_normals(n, mask=sphere.mask)[sphere.mask], est[sphere.mask], atol=1e-5)


@pytest.mark.parametrize(
    "normals, kwargs, match",
    [
        (np.zeros((4, 4)), {}, r"\(h, w, 3\).*\(4, 4\)"),
        (np.zeros((4, 4, 2)), {}, r"\(4, 4, 2\)"),
        (np.ones((4, 4, 3), np.int32), {}, "floating point.*int32"),
        (np.full((4, 4, 3), np.nan), {}, "NaN"),
        (np.ones((4, 4, 3)), {"mask": np.ones((3, 4), bool)}, r"\(4, 4\).*\(3, 4\)"),
        (np.ones((4, 4, 3)), {"mask": np.zeros((4, 4), bool)}, "empty"),
        (np.zeros((4, 4, 3)), {}, "empty"),
        (np.ones((4, 4, 3)), {"method": "fft"}, "'fft'"),
        (np.ones((4, 4, 3)), {"pixel_size_mm": 0.0}, "pixel_size_mm.*0.0"),
        (np.ones((4, 4, 3)), {"pixel_size_mm": float("nan")}, "pixel_size_mm"),
        (np.ones((4, 4, 3)), {"nz_min": 0.0}, "nz_min"),
    ],
)
def test_invalid_input(normals, kwargs, match):
    with pytest.raises(ValueError, match=match):
        depth_from_normals(normals, **kwargs)


@pytest.mark.parametrize("shape", [(2, 2), (3, 7), (61, 2), (97, 130)])
def test_full_frame_right_hand_side_is_twice_the_divergence(shape):
    """The threaded strip formula of the full-frame path equals D^T g of the pairwise energy (any frame size)."""
    rng = np.random.default_rng(shape[0])
    n = rng.normal(size=shape + (3,)).astype(np.float32)
    n[..., 2] = rng.uniform(-0.2, 1.0, shape)  # some nz below nz_min: clamped the same way
    p, q = surface_gradients(n)
    ref = 2 * integrate._divergence(p, -q)
    got = integrate._full_frame_rhs(n, 0.05, rows_per_strip=16)
    assert got.dtype == np.float32
    assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()


def test_full_frame_float32_path_matches_the_float64_solve():
    """Full frame, float32 normals: same depth as the float64 Poisson solve, and the analytic surface."""
    z_true = emboss(150, 190)
    n = normals_of(z_true).astype(np.float32)
    z = depth_from_normals(n, mask=np.ones(z_true.shape, bool), pixel_size_mm=0.05)
    p, q = surface_gradients(n.astype(np.float64))
    b = integrate._divergence(p, -q)
    lam = integrate._laplacian_eigenvalues(b.shape).astype(np.float64)
    ref = scipy_idctn(scipy_dctn(b, type=2, norm="ortho") / lam, type=2, norm="ortho") * 0.05
    ref -= ref.mean()
    assert z.dtype == np.float32 and abs(float(z.mean())) < 1e-6 * np.ptp(ref)
    assert np.abs(z - ref).max() < 1e-4 * np.ptp(ref)
    assert rel_rms(z, z_true * 0.05, np.ones(z.shape, bool)) < 0.01


@pytest.mark.parametrize("channel, value", [(2, np.inf), (2, -np.inf), (0, np.nan), (1, -np.inf)])
def test_full_frame_refuses_one_bad_normal_in_a_later_strip(channel, value):
    """The full-frame path checks finiteness strip by strip: one bad normal in the third strip is found and named."""
    n = np.zeros((70, 9, 3), np.float32)
    n[..., 2] = 1.0
    n[67, 4, channel] = value
    with pytest.raises(ValueError, match=r"1 mask pixels \(first at row 67, column 4\)"):
        depth_from_normals(n, mask=np.ones((70, 9), bool))
