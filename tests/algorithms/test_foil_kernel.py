"""The auto foil method's compiled evidence kernel (algorithms/_foil_evidence_kernel.py) against the numpy
formulas it replaced: brightest value and frame, body level without the 1-2 brightest, and the leave-one-out
Lambertian prediction and level from per-cell light tables."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms._foil_evidence_kernel import evidence, warm_up
from algorithms.foil_auto import _inv3


def _reference(f, cell, v, inv, drop):
    k, n = f.shape
    idx = np.arange(n)
    arg = f.argmax(axis=0)
    mx = f[arg, idx]
    srt = np.sort(f, axis=0)
    body = srt[:-drop].astype(np.float64).sum(axis=0) / (k - drop)
    if v is None:
        return mx, arg, body, body, body
    s = np.einsum("nkc,kn->nc", v[cell].astype(np.float64), f)
    va = v[cell, arg].astype(np.float64)
    b = np.einsum("nij,nj->ni", inv[cell, arg].astype(np.float64), s - va * mx[:, None])
    return mx, arg, body, np.einsum("ni,ni->n", va, b), np.linalg.norm(b, axis=1)


@pytest.mark.parametrize("drop", [1, 2])
@pytest.mark.parametrize("cells", [0, 1, 5])
def test_kernel_matches_the_numpy_formulas(drop, cells):
    rng = np.random.default_rng(10 * drop + cells)
    k, n = 9, 700
    f = rng.random((k, n), dtype=np.float32)
    f[:, :5] = 0.25  # ties: the first brightest frame, as argmax
    if cells == 0:  # no light model
        got = evidence(f, None, None, drop)
        cell, v, inv = None, None, None
    else:
        v = rng.normal(size=(cells, k, 3)).astype(np.float32)
        v[..., 2] = np.abs(v[..., 2]) + 1
        gram = np.einsum("nki,nkj->nij", v.astype(np.float64), v)[:, None] - v[:, :, :, None] * v[:, :, None, :]
        inv = _inv3(gram).astype(np.float32)
        cell = rng.integers(0, cells, n) if cells > 1 else None
        got = evidence(f, cell, {"v": v, "inv": inv}, drop)
    want = _reference(f, np.zeros(n, int) if cell is None else cell, v, inv, drop)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert got[1].dtype == np.uint8
    for g, w in zip(got[2:], want[2:]):
        assert np.allclose(g, w, rtol=1e-5, atol=1e-6)


def test_kernel_does_not_modify_its_input_and_rejects_bad_input():
    f = np.random.default_rng(0).random((6, 40), dtype=np.float32)
    keep = f.copy()
    warm_up()
    evidence(f, None, None, 2)
    assert np.array_equal(f, keep)
    tables = {"v": np.ones((2, 6, 3), np.float32), "inv": np.zeros((2, 6, 3, 3), np.float32)}
    with pytest.raises(ValueError, match="f must be"):
        evidence(f[0], None, None, 1)
    with pytest.raises(ValueError, match="drop"):
        evidence(f, None, None, 3)
    with pytest.raises(ValueError, match="do not fit"):
        evidence(f[:5], None, tables, 1)
    with pytest.raises(ValueError, match="cell must be"):
        evidence(f, np.full(40, 2), tables, 1)
