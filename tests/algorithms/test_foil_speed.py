"""The cost-side API of the foil stage (issue #15): threaded row bands, frame statistics accumulated as the
frames land, and the pipeline's depth handed to the misalignment. Each must give the result of the plain path."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms import foil
from algorithms.foil import FrameStats, extract_foil, foil_misalignment
from algorithms.integrate import depth_from_normals
from algorithms.normals import solve
from algorithms.render import carton

OFFSET = (0.30, 0.0)  # mm, x right, y up


@pytest.fixture(scope="module")
def ring_rect():
    sc = carton(256, rig="ring24", foil_shape="rect", foil_offset_mm=OFFSET, seed=2, noise_sigma=0.002, bits=12)
    return sc, solve(sc.stack, "l2").normals


@pytest.mark.parametrize("k", [5, 24])
def test_frame_stats_bands_and_accumulator_are_bit_identical(k):
    rng = np.random.default_rng(k)
    frames = rng.random((k, 37, 29), dtype=np.float32)
    drop = 2 if k >= 8 else 1
    one = foil._frame_stats(frames, drop, pixels_per_chunk=29 * 3, workers=1)
    three = foil._frame_stats(frames, drop, pixels_per_chunk=29 * 3, workers=3)  # 13 blocks over 3 threads
    acc = FrameStats(k, (37, 29))
    for f in frames:
        acc.add(f)
    for got in (three, acc.result()):
        assert all(np.array_equal(a, b) for a, b in zip(one, got))
    srt = np.sort(frames, axis=0)
    assert np.allclose(one[0], srt[-1]) and np.allclose(one[1], srt[:-drop].mean(axis=0), atol=1e-6)


def test_frame_stats_accumulator_rejects_misuse():
    with pytest.raises(ValueError, match=">= 3 frames"):
        FrameStats(2, (4, 4))
    acc = FrameStats(3, (4, 4))
    with pytest.raises(ValueError, match="expected"):
        acc.add(np.zeros((4, 5), np.float32))
    acc.add(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="1 of 3"):
        acc.result()
    acc.add(np.zeros((4, 4)))
    acc.add(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="already"):
        acc.add(np.zeros((4, 4)))


def test_row_bands_cover_every_row_once():
    for h, rows, workers in ((100, 7, 2), (5, 7, 4), (64, 1, 3), (13, 13, 2)):
        bands = foil._row_bands(h, rows, workers)
        assert bands[0][0] == 0 and bands[-1][1] == h and len(bands) <= workers
        assert all(a[1] == b[0] for a, b in zip(bands, bands[1:]))
        assert all(r0 % rows == 0 for r0, _ in bands)


def test_stack_method_with_accumulated_frame_stats_and_threads(ring_rect, monkeypatch):
    sc, _ = ring_rect
    plain = extract_foil(sc.stack, method="stack")
    acc = FrameStats(sc.stack.k, sc.stack.frames.shape[1:3])
    for f in sc.stack.grey():
        acc.add(f)
    landed = extract_foil(sc.stack, method="stack", frame_stats=acc.result())
    monkeypatch.setattr(foil, "FOIL_WORKERS", 1)
    single = extract_foil(sc.stack, method="stack")
    for r in (landed, single):
        assert np.array_equal(r.mask, plain.mask) and r.stats["glints"] == plain.stats["glints"]
    assert plain.stats["glints"] >= 3 and foil.iou(plain.mask, sc.foil_mask) >= 0.8
    with pytest.raises(ValueError, match="frame_stats"):
        extract_foil(sc.stack, method="stack", frame_stats=(np.zeros((3, 3)), np.zeros((3, 3))))


def test_glint_geometry_in_batches_keeps_the_same_glints(ring_rect, monkeypatch):
    sc, _ = ring_rect
    frames = sc.stack.grey()
    mx, diffuse = foil._frame_stats(frames, 2)
    glint = (mx - diffuse) > 3 * np.maximum(diffuse, 1e-3)
    pts = np.nonzero(glint)
    ok1 = foil._glint_geometry(frames, diffuse, glint.copy(), sc.stack.lights, None, "refit", 3.0, 20.0, points=pts)
    monkeypatch.setattr(foil, "_glint_normals", _small_batches(foil._glint_normals))
    ok2 = foil._glint_geometry(frames, diffuse, glint.copy(), sc.stack.lights, None, "refit", 3.0, 20.0, points=pts,
                               workers=2)
    assert ok1.size == pts[0].size and np.array_equal(ok1, ok2) and 0 < ok1.sum() < ok1.size


def _small_batches(fn):
    """``_glint_normals`` over batches of 7 points (the batching of ``_glint_geometry`` at any size)."""
    def run(frames, diffuse, rows, cols, *args):
        return np.concatenate([fn(frames, diffuse, rows[i:i + 7], cols[i:i + 7], *args) for i in range(0, rows.size, 7)])
    return run


def test_misalignment_from_the_pipelines_depth(ring_rect):
    """The depth the pipeline integrated (whole frame, mm, NaN outside its mask) gives the shift of the normals."""
    sc, normals = ring_rect
    res = extract_foil(sc.stack)
    ref = foil_misalignment(res.coverage, normals, pixel_size_mm=sc.pixel_size_mm)
    valid = np.ones(sc.foil_mask.shape, bool)
    valid[:, :6] = False  # a masked solve: NaN in the first columns, far from the foil
    depth = depth_from_normals(normals, mask=valid, pixel_size_mm=sc.pixel_size_mm)
    assert np.isnan(depth[:, :6]).all()
    mis = foil_misalignment(res.coverage, normals, pixel_size_mm=sc.pixel_size_mm, depth=depth)
    assert not mis.uncertain and not ref.uncertain
    assert abs(mis.dx_px - ref.dx_px) <= 0.05 and abs(mis.dy_px - ref.dy_px) <= 0.05
    assert np.hypot(mis.dx_mm - OFFSET[0], mis.dy_mm - OFFSET[1]) <= 0.05
    with pytest.raises(ValueError, match="depth is"):
        foil_misalignment(res.coverage, normals, pixel_size_mm=0.05, depth=depth[1:])
    with pytest.raises(ValueError, match="no finite"):
        foil_misalignment(res.coverage, normals, pixel_size_mm=0.05, depth=np.full(depth.shape, np.nan))


def _reference_close_and_fill(mask: np.ndarray, like_raw: np.ndarray, close_px: int) -> np.ndarray:
    """The whole-frame closing and foil-like hole filling of the stack method (before the foil's box)."""
    import cv2

    from algorithms.foil_morph import disk, fill_holes

    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, disk(close_px)) > 0 if close_px else mask.copy()
    holes = fill_holes(m) & ~m
    n, lab = cv2.connectedComponents(holes.astype(np.uint8), connectivity=4)
    share = np.bincount(lab.ravel(), weights=like_raw.ravel(), minlength=n) / np.maximum(np.bincount(lab.ravel(), minlength=n), 1)
    fill = share >= 0.5
    fill[0] = False
    return m | fill[lab]


@pytest.mark.parametrize("close_px", [0, 1, 3])
@pytest.mark.parametrize("where", ["inside", "border"])
def test_close_and_fill_on_the_foils_box_is_the_whole_frames(close_px, where):
    import cv2

    rng = np.random.default_rng(close_px)
    h, w = 90, 120
    like = np.zeros((h, w), np.uint8)
    r0, c0 = (30, 40) if where == "inside" else (0, 80)  # "border": the foil reaches the top and right edges
    like[r0:r0 + 40, c0:c0 + 40] = 1
    like[r0 + 10:r0 + 20, c0 + 10:c0 + 20] = 0  # a hole of print (not foil-like: stays)
    like[r0 + 25:r0 + 28, c0 + 25:c0 + 28] = 0  # a glint gap (foil-like: filled)
    like &= rng.random((h, w)) > 0.03  # noise holes the closing bridges
    like[5:15, 5:15] = 1  # a component without glints, dropped
    like_raw = like.astype(bool).copy()
    like_raw[r0 + 25:r0 + 28, c0 + 25:c0 + 28] = True
    n, lab, boxes, _ = cv2.connectedComponentsWithStats(like, connectivity=8)
    keep = np.zeros(n, bool)
    keep[lab[r0 + 1, c0 + 1]] = True
    want = _reference_close_and_fill(keep[lab], like_raw, close_px)
    box = foil._kept_box(boxes[keep], close_px + 1, (h, w))
    got = np.zeros((h, w), bool)
    got[box] = foil._close_and_fill(keep[lab[box]], like_raw[box], close_px)
    assert np.array_equal(got, want)
    assert not got[r0 + 12, c0 + 12] and got[r0 + 26, c0 + 26] and not got[10, 10]


@pytest.mark.parametrize("where", [(30, 40), (0, 0), (50, 80)])
def test_outline_band_on_the_masks_box_is_the_whole_frames(where):
    import cv2

    from algorithms.foil_subpixel import _outline_band

    mask = np.zeros((90, 120), bool)
    r, c = where
    mask[r:r + 40, c:c + 40] = True  # (0, 0) and (50, 80): touching the frame's edges
    mask[r + 15:r + 20, c + 15:c + 20] = False
    u8 = mask.astype(np.uint8)
    ker = np.ones((3, 3), np.uint8)
    rows, cols = np.nonzero(cv2.dilate(u8, ker) != cv2.erode(u8, ker, borderType=cv2.BORDER_REPLICATE))
    got = _outline_band(mask)
    assert np.array_equal(got[0], rows) and np.array_equal(got[1], cols)


@pytest.mark.parametrize("colour", [False, True])
@pytest.mark.parametrize("d", [1, 3, 5])
def test_grid_pixels_are_the_gathered_grid(colour, d):
    from algorithms.foil_auto import _grid, _grid_pixels, _pixels

    rng = np.random.default_rng(d)
    frames = rng.random((6, 23, 31, 3) if colour else (6, 23, 31), dtype=np.float32)
    rows, cols = _grid((23, 31), d)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    assert np.array_equal(_grid_pixels(frames, d), _pixels(frames, rr.ravel(), cc.ravel()))


def test_outline_normals_from_the_padded_mask_are_the_clipped_ones():
    from algorithms.foil_subpixel import _outline_band, _outline_normals

    mask = np.zeros((40, 50), bool)
    mask[:18, 30:] = True  # touches the top and right edges
    mask[25:35, 5:20] = True
    rows, cols = _outline_band(mask)[:2]
    h, w = mask.shape
    acc = np.zeros((rows.size, 2), np.float32)
    for dr in range(-2, 3):
        for dc in range(-2, 3):
            inside = mask[np.clip(rows + dr, 0, h - 1), np.clip(cols + dc, 0, w - 1)]
            acc[:, 0] -= inside * dr
            acc[:, 1] -= inside * dc
    want = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-6)
    assert np.array_equal(_outline_normals(mask, rows, cols), want)


def test_grid_pixels_are_a_copy():
    from algorithms.foil_auto import _grid_pixels

    frames = np.ones((4, 8, 8), np.float32)
    _grid_pixels(frames, 1)[:] = 0  # _evidence overwrites its input: the stack's frames must not change
    assert frames.min() == 1.0
