"""Inspector views and their encodings: values, signs, masks, bad input."""

from __future__ import annotations

import io
import os
import stat

import cv2
import numpy as np
import pytest
from PIL import Image, ImageSequence
from scipy import ndimage

from algorithms import encode, views
from algorithms.normals import solve
from algorithms.render import carton, carton_surface, sphere_surface


@pytest.fixture(scope="module")
def sphere():
    return sphere_surface(96, radius_frac=0.4)


def plane(h: int, w: int, nx: float, ny: float) -> np.ndarray:
    n = np.array([nx, ny, 1.0])
    return np.broadcast_to(n / np.linalg.norm(n), (h, w, 3)).astype(np.float32)


# ------------------------------------------------------------------ normal map


def test_normal_rgb_encoding_and_background(sphere):
    flat = views.normal_rgb(plane(4, 5, 0, 0))
    assert flat.dtype == np.uint8 and flat.shape == (4, 5, 3)
    assert (flat == (128, 128, 255)).all()
    n = sphere.normals
    for bits, tol in [(8, 1 / 255), (16, 1 / 65535)]:
        rgb = views.normal_rgb(n, mask=sphere.mask, bits=bits)
        assert rgb.dtype == (np.uint8 if bits == 8 else np.uint16)
        back = rgb.astype(np.float64) / (2**bits - 1) * 2 - 1
        assert np.abs(back[sphere.mask] - n[sphere.mask]).max() <= tol * 1.01
        assert (rgb[~sphere.mask] == 0).all()
    # x right -> red grows to the right of the sphere, y up -> green grows towards row 0
    rgb = views.normal_rgb(n, mask=sphere.mask)
    assert rgb[48, 70, 0] > rgb[48, 26, 0] and rgb[26, 48, 1] > rgb[70, 48, 1]


def test_normal_rgb_without_mask_blacks_out_zero_normals(sphere):
    n = sphere.normals.copy()
    n[~sphere.mask] = 0
    assert (views.normal_rgb(n) == views.normal_rgb(n, mask=sphere.mask)).all()


# ----------------------------------------------------------------------- Sobel


def test_sobel_lights_up_shape_not_print_or_outline():
    surf = carton_surface(128, foil_shape="rect", creases=True)
    sob = views.sobel_view(surf.normals)
    assert sob.dtype == np.uint8 and sob.shape == surf.shape
    flat = ndimage.binary_erosion(surf.depth_mm == 0, iterations=3)
    shaped = np.abs(views.mean_curvature(surf.normals)) > 1e-3
    assert np.mean(sob[flat]) < 5 and np.mean(sob[shaped]) > 60
    # a flat part inside a mask: the outline is not an edge
    m = np.zeros((40, 40), bool)
    m[5:35, 8:30] = True
    assert (views.sobel_view(plane(40, 40, 0.2, 0.1), mask=m) == 0).all()


def test_sobel_fixed_scale_is_comparable():
    n = np.tile(np.array([0, 0, 1], np.float32), (32, 32, 1))
    n[:, 16:] = plane(32, 16, 0.1, 0)  # a fold along a column
    weak = views.sobel_view(n, vmax=0.5)
    n2 = n.copy()
    n2[:, 16:] = plane(32, 16, 0.2, 0)
    strong = views.sobel_view(n2, vmax=0.5)
    assert strong[:, 15:17].mean() == pytest.approx(2 * weak[:, 15:17].mean(), rel=0.05)
    assert views.sobel_view(n).max() == 255  # percentile stretch


# ------------------------------------------------------------------- curvature


def test_mean_curvature_of_sphere_cylinder_and_plane(sphere):
    r_px = sphere.meta["radius_px"]
    inner = ndimage.binary_erosion(sphere.mask, iterations=4) & (np.hypot(*np.gradient(sphere.normals[..., 2])) < 0.2)
    h = views.mean_curvature(sphere.normals, mask=sphere.mask)
    assert h.dtype == np.float32
    assert np.median(h[inner] * r_px) == pytest.approx(-1.0, abs=0.02)
    h_mm = views.mean_curvature(sphere.normals, mask=sphere.mask, pixel_size_mm=0.1)
    assert np.allclose(h_mm[sphere.mask], h[sphere.mask] / 0.1, rtol=1e-5)
    assert (h[~sphere.mask] == 0).all()
    # cylinder along the rows, radius 40 px: H = -1 / (2 R)
    x = np.arange(-30, 31, dtype=np.float64)
    cyl = np.zeros((20, x.size, 3), np.float32)
    cyl[..., 0] = x / 40
    cyl[..., 2] = np.sqrt(1 - (x / 40) ** 2)
    assert np.median(views.mean_curvature(cyl)) == pytest.approx(-1 / 80, rel=0.02)
    assert np.abs(views.mean_curvature(plane(10, 12, 0.3, -0.2))).max() < 1e-6


def test_curvature_view_embossing_bright_crease_dark_print_gone():
    # L2 normals of a rendered, heavily printed carton (no lobe, no shadows: L2 is exact)
    scene = carton(128, rig="distant12", foil_shape="rect", specular=False, cast_shadows=False, saturation=None)
    res = solve(scene.stack, "l2")
    cv = views.curvature_view(res.normals, pixel_size_mm=scene.pixel_size_mm, sigma=0)
    depth = scene.depth_mm
    h_true = views.mean_curvature(scene.normals, pixel_size_mm=scene.pixel_size_mm)
    flat = ndimage.binary_erosion(depth == 0, iterations=3)
    albedo = views.albedo_view(res.albedo)
    assert albedo[flat].std() > 30  # print is there in the albedo...
    assert np.abs(cv[flat].astype(int) - 128).max() <= 2  # ...and gone from the curvature view
    assert cv[h_true < -0.5 * np.abs(h_true).max()].mean() > 200  # convex emboss shoulder: bright
    groove = (depth < -0.11)  # crease bottoms
    assert cv[groove].mean() < 60


# ---------------------------------------------------------------- albedo/depth


def test_albedo_view_percentile_stretch_and_colour():
    a = np.linspace(0, 1, 100 * 100, dtype=np.float32).reshape(100, 100)
    v = views.albedo_view(a, percentiles=(10, 90))
    assert v.dtype == np.uint8
    assert (v[a <= 0.1] == 0).all() and (v[a >= 0.9] == 255).all()
    assert 120 <= v[50, 0] <= 135
    m = a > 0.5
    vm = views.albedo_view(a, mask=m)
    assert (vm[~m] == 0).all() and vm[m].max() == 255
    rgb = views.albedo_view(np.dstack([a, a / 2, a / 4]))
    assert rgb.shape == (100, 100, 3) and rgb[..., 0].mean() > rgb[..., 2].mean()


def test_depth_view_closer_is_brighter_background_black():
    z = np.tile(np.linspace(0, 2, 64, dtype=np.float32), (32, 1))
    z[:, :4] = np.nan
    for bits in (8, 16):
        v = views.depth_view(z, bits=bits)
        assert v.dtype == (np.uint8 if bits == 8 else np.uint16)
        assert (v[:, :4] == 0).all() and (v[:, 4:] >= 1).all()
        assert (np.diff(v[0, 4:].astype(int)) >= 0).all() and v[0, -1] == 2**bits - 1
    m = np.zeros(z.shape, bool)
    m[:, 40:] = True
    assert (views.depth_view(z, mask=m)[:, :40] == 0).all()


def test_shaded_relief_lighting_signs():
    x = np.arange(50, dtype=np.float32)
    rising_right = np.tile(0.5 * x, (40, 1))  # z = 0.5 x: faces -x (left)
    rising_up = np.tile(0.5 * x[:40, None][::-1], (1, 50))  # z grows towards row 0 (+y): faces -y
    left = views.shaded_relief(rising_right, light=(-1, 0, 1))
    right = views.shaded_relief(rising_right, light=(1, 0, 1))
    assert left.dtype == np.uint8 and left.mean() > right.mean() + 100
    assert views.shaded_relief(rising_up, light=(0, -1, 1)).mean() > views.shaded_relief(rising_up, light=(0, 1, 1)).mean() + 100
    # facing the light straight on is white; pixel size scales the slopes
    assert (views.shaded_relief(np.zeros((8, 8)), light=(0, 0, 1)) == 255).all()
    assert (views.shaded_relief(rising_right * 0.1, pixel_size_mm=0.1, light=(-1, 0, 1)) == left).all()
    flat_ish = views.shaded_relief(rising_right * 0.1, light=(0, 0, 1))
    assert views.shaded_relief(rising_right * 0.1, light=(0, 0, 1), exaggeration=5).mean() < flat_ish.mean()
    nan = rising_right.copy()
    nan[:, :10] = np.nan
    out = views.shaded_relief(nan)
    assert (out[:, :10] == 0).all() and (out[:, 10:] == views.shaded_relief(rising_right)[:, 10:]).all()


@pytest.mark.parametrize("masked", [False, True])
def test_stencil_views_by_strips_equal_the_whole_frame(monkeypatch, sphere, masked):
    """Sobel, curvature (with its Gaussian's halo) and relief computed in row strips of a few rows give the
    whole frame's values exactly, at the frame's edges and the mask's outline too."""
    rng = np.random.default_rng(3)
    n = sphere.normals[:77, :61].astype(np.float32) + rng.normal(0, 0.02, (77, 61, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    m = sphere.mask[:77, :61] if masked else None
    z = rng.normal(0, 1, (77, 61)).cumsum(0).cumsum(1).astype(np.float32)

    def all_views():
        curvatures = [views.mean_curvature(n, mask=m, sigma=sigma) for sigma in (0, 0.3, 0.6, 1.1, 1.3, 2.1)]
        return [views.sobel_view(n, mask=m), *curvatures, views.curvature_view(n, mask=m, pixel_size_mm=0.05),
                views.shaded_relief(z, mask=m, pixel_size_mm=0.05)]

    monkeypatch.setattr(views, "_STRIP_PX", 10**9)  # one strip: the frame
    whole = all_views()
    monkeypatch.setattr(views, "_STRIP_PX", 1)  # the fewest rows a strip may have
    for a, b in zip(whole, all_views()):
        assert np.array_equal(a, b)


# ------------------------------------------------------------- thumbnail + GIF


def test_thumbnail_keeps_aspect_dtype_and_never_enlarges():
    img = np.arange(300 * 200, dtype=np.uint16).reshape(300, 200)
    t = views.thumbnail(img, 150)
    assert t.shape == (150, 100) and t.dtype == np.uint16
    assert views.thumbnail(img, 400) is img
    c = views.thumbnail(np.zeros((40, 80, 3), np.float32), 20)
    assert c.shape == (10, 20, 3)
    assert views.thumbnail(np.zeros((40, 80, 1), np.uint8), 20).shape == (10, 20, 1)


def test_stack_gif_frames_order_and_size():
    k = 6
    frames = np.stack([np.full((300, 200), 0.1 + 0.15 * i, np.float32) for i in range(k)])
    frames[:, 10:20, 10:20] = 5.0  # a few specular highlights do not darken the rest
    gif = views.stack_gif(frames, max_size=120, duration_ms=100)
    im = Image.open(io.BytesIO(gif))
    assert im.format == "GIF" and im.size == (80, 120) and im.info["duration"] == 100 and im.info["loop"] == 0
    grey = [np.asarray(f.convert("L"))[60, 40] for f in ImageSequence.Iterator(im)]
    assert len(grey) == k and all(a < b for a, b in zip(grey, grey[1:]))
    assert grey[-1] >= 250
    colour = views.stack_gif(np.random.default_rng(0).random((3, 40, 50, 3), dtype=np.float32))
    assert Image.open(io.BytesIO(colour)).n_frames == 3
    raw16 = views.stack_gif((frames.clip(0, 1) * 65535).astype(np.uint16), max_size=60)
    assert Image.open(io.BytesIO(raw16)).n_frames == k


# --------------------------------------------------------------------- encode


@pytest.mark.parametrize("shape", [(7, 9), (7, 9, 3), (7, 9, 4)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("row_filter", [None, "sub", "none"])
def test_png_round_trip(shape, dtype, row_filter):
    rng = np.random.default_rng(1)
    img = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype, endpoint=True)
    data = encode.png(img, row_filter=row_filter)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    back = np.asarray(Image.open(io.BytesIO(data)))
    if dtype == np.uint16 and len(shape) == 3:  # Pillow cannot open 16-bit colour; OpenCV can
        back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        back = cv2.cvtColor(back, cv2.COLOR_BGR2RGB if shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    assert back.shape == shape and (back.astype(np.int64) == img).all()


@pytest.mark.parametrize("shape", [(7, 9), (1, 1), (7, 9, 1), (6, 5, 3), (7, 9, 4)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, bool])
@pytest.mark.parametrize("level", [0, 1, 3])
def test_png_fast_round_trip(shape, dtype, level):
    """``png_fast`` files decode (Pillow and libpng) to the pixels given, as ``png``'s do."""
    rng = np.random.default_rng(3)
    if dtype == bool:
        img = rng.uniform(size=shape) < 0.5
        want = img.astype(np.uint8) * 255
    else:
        img = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype, endpoint=True)
        img[..., :2] = np.iinfo(dtype).max  # a wrap-around in the sub filter (255 - 0 and back)
        want = img
    data = encode.png_fast(img, level=level)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    ref = cv2.imdecode(np.frombuffer(encode.png(img), np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == ref.dtype and np.array_equal(back, ref)
    if len(shape) == 3 and shape[2] > 1:
        back = cv2.cvtColor(back, cv2.COLOR_BGR2RGB if shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    assert (back.reshape(want.shape).astype(np.int64) == want).all()
    if not (dtype == np.uint16 and len(shape) == 3 and shape[2] > 1):  # Pillow cannot open 16-bit colour
        assert (np.asarray(Image.open(io.BytesIO(data))).reshape(want.shape).astype(np.int64) == want).all()


def test_npy_round_trip():
    a = np.random.default_rng(2).random((5, 6, 3)).astype(np.float32)
    back = np.load(io.BytesIO(encode.npy(a)))
    assert back.dtype == np.float32 and (back == a).all()


def test_write_atomic(tmp_path):
    target = tmp_path / "sub" / "normal.png"
    assert encode.write_atomic(target, b"one") == target
    encode.write_atomic(target, b"two")
    assert target.read_bytes() == b"two"
    assert sorted(p.name for p in target.parent.iterdir()) == ["normal.png"]  # no temp files left
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o644
    with pytest.raises(TypeError, match="str"):
        encode.write_atomic(target, "text")


def test_write_atomic_failure_leaves_no_temp_file(tmp_path):
    folder = tmp_path / "artifacts"
    (folder / "keep").mkdir(parents=True)
    with pytest.raises(IsADirectoryError):
        encode.write_atomic(folder, b"x")  # renaming a file over a folder fails
    assert sorted(p.name for p in tmp_path.iterdir()) == ["artifacts"]  # the temp file is gone
    assert sorted(p.name for p in folder.iterdir()) == ["keep"]


# ----------------------------------------------------------------- bad input

_N = plane(6, 7, 0, 0)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: views.normal_rgb(np.zeros((6, 7))), r"\(h, w, 3\).*\(6, 7\)"),
        (lambda: views.normal_rgb(_N, bits=12), "bits.*12"),
        (lambda: views.normal_rgb(_N.astype(np.int32)), "floating.*int32"),
        (lambda: views.normal_rgb(np.full((6, 7, 3), np.nan)), "NaN"),
        (lambda: views.normal_rgb(_N, mask=np.ones((7, 6), bool)), r"\(6, 7\).*\(7, 6\)"),
        (lambda: views.sobel_view(_N, percentile=0), "percentile"),
        (lambda: views.sobel_view(_N, vmax=-1.0), "vmax"),
        (lambda: views.mean_curvature(_N, pixel_size_mm=0), "pixel_size_mm"),
        (lambda: views.mean_curvature(_N, sigma=-1), "sigma"),
        (lambda: views.curvature_view(np.zeros((6, 7, 4))), r"\(6, 7, 4\)"),
        (lambda: views.albedo_view(np.zeros((2, 3, 4))), r"\(2, 3, 4\)"),
        (lambda: views.albedo_view(np.full((3, 3), np.nan)), "NaN"),
        (lambda: views.albedo_view(np.zeros((3, 3)), percentiles=(90, 10)), "increasing"),
        (lambda: views.depth_view(np.full((3, 3), np.inf)), "infinite"),
        (lambda: views.depth_view(np.zeros((3, 3)), bits=32), "bits"),
        (lambda: views.depth_view(np.zeros((3, 3, 3))), r"\(3, 3, 3\)"),
        (lambda: views.shaded_relief(np.zeros((3, 3)), light=(0, 0, 0)), "light"),
        (lambda: views.shaded_relief(np.zeros((3, 3)), exaggeration=0), "exaggeration"),
        (lambda: views.thumbnail(np.zeros((3, 3), bool), 2), "dtype bool"),
        (lambda: views.thumbnail(np.zeros((3, 3)), 0), "max_size"),
        (lambda: views.stack_gif(np.zeros((3, 3))), r"\(3, 3\)"),
        (lambda: views.stack_gif(np.full((2, 3, 3), np.nan, np.float32)), "NaN"),
        (lambda: views.stack_gif(np.zeros((2, 3, 3), np.int32)), "int32"),
        (lambda: encode.png(np.zeros((3, 3), np.float32)), "float32"),
        (lambda: encode.png(np.zeros((3, 3, 2), np.uint8)), r"\(3, 3, 2\)"),
        (lambda: encode.png(np.zeros((3, 3), np.uint8), compression=11), "compression"),
        (lambda: encode.png(np.zeros((3, 3), np.uint8), row_filter="avg2"), "row_filter.*'avg2'"),
        (lambda: encode.png_fast(np.zeros((3, 3), np.float64)), "float64"),
        (lambda: encode.png_fast(np.zeros((0, 3), np.uint8)), r"\(0, 3\)"),
        (lambda: encode.png_fast(np.zeros((3, 3), np.uint8), level=4), "level must be 0-3, got 4"),
        (lambda: encode.gif(np.zeros((0, 3, 3), np.uint8)), "k >= 1"),
        (lambda: encode.gif(np.zeros((2, 3, 3), np.uint8), duration_ms=0), "duration"),
        (lambda: encode.npy(np.array([object()])), "object"),
    ],
)
def test_invalid_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()
