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
