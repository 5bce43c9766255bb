"""Fast robust normals, with the gloss modelled where the data show a lobe that tilts them ("auto").

``robust`` is fast and right wherever the specular light is sparse (glints
on a few observations); on a broad lobe it is biased by degrees, which
``gloss`` removes at 30-200 x the cost. This solver runs ``robust`` on every
pixel and ``gloss``'s sum-of-lobes fit only on the pixels where one fused
sweep over the robust fit finds that modelling the specular light would
move the normal (:func:`lobe_shift`):

* **lobe shift**: the closed-form least-squares fit of the Lambertian term
  plus one broad lobe ``(n.h)^8`` at the robust normal; where the lobe's
  coefficient is positive and significant (``lobe_z`` standard errors, from
  the pixel's own residual variance: the noise level comes from the data),
  the angle by which it tilts the Lambertian solution. A faint broad lobe
  (coated board, paint) biases ``robust`` by 1-3 deg while leaving residuals
  at the noise level, so the residuals alone do not show it; the tilt does.
  Refit above ``shift_threshold`` (2 deg). With ``refit_threshold`` above
  it (off by default), pixels whose shift is at most that take the one-lobe
  fit's corrected normal instead of the refit (a faster, slightly less
  accurate trade-off: docs/solvers.md).
* **clipping shift**: on pixels with clipped observations, the angle between
  the robust normal and the fit without them; refit above
  ``clip_threshold`` (0.5 deg).
* **residual test** (the previous one): the share of the lit intensity
  above the robust fit beyond a 2 % noise floor,

      evidence = sum_j max(r_j - delta, 0) / sum_j y_j,

  on pixels with at least ``lobe_observations`` (5) such observations (an
  ambient offset or a strong lobe); refit above ``gloss_threshold`` (0.02).

Where the stack's lights spread in every direction (distant rigs, not a
ring at one elevation: :func:`ambient_separable`), pixels flagged by the
lobe shift or the clipping shift (not the residual test) with a lobe shift
of at most ``linear_threshold`` (4 deg) take the **linear correction**
instead of the refit (:func:`dictionary_correction`: the refit's lobe
dictionary held at the robust normal, clipped observations left out, one
linear NNLS solve; on a ring the lobes and the diffuse term trade against
each other and the refit is needed).

The robust fit and the tests run gated (:func:`gated_test`): one plain
least-squares sweep fits every pixel and takes the test's moments where
every observation is kept; only the other pixels get the trimmed passes and
the test's weighted sweep.

Only pixels with enough usable observations for the refit (2 per unknown,
as ``gloss``) are tested. The rest keep the robust solution; the refit
starts from the robust normal.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from algorithms.normals._common import Block, default_workers, make_block, map_blocks
from algorithms.normals._params import CHUNK_PIXELS, INLIER_THRESHOLD, MAX_ITER, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import (
    BlockOut,
    PixelLights,
    matmul_cols,
    planar_block,
    solve_blocks,
    sym3_apply,
    sym3_inverse,
)
from algorithms.normals.gloss import (
    AMBIENT_SPREAD,
    RIDGE,
    LobeGeometry,
    basis_images,
    nnls_active_set,
    DEFAULT_EXPONENTS,
    GLOSS_BLOCK,
    OBSERVATIONS_PER_UNKNOWN,
    clip_level,
    lobe_terms,
    refine,
)
from algorithms.normals.robust import DEFAULT_SCHEDULE, PIECE, ROBUST_BLOCK, Workspace, gated_block
from algorithms.stack import ImageStack

#: default refit threshold: predicted normal shift (deg) of the lobe test
SHIFT_THRESHOLD = 2.0

#: lobe shift (deg) above which a flagged pixel gets the full sum-of-lobes refit, not the one-lobe correction
REFIT_THRESHOLD = 0.0

#: lobe shift (deg) up to which a pixel flagged by the lobe or clipping shift (not the residual test) takes the linear
#: sum-of-lobes correction (:func:`dictionary_correction`) instead of the refit, where the lights separate the lobes
#: (not rings). 4 deg: the distant zoo rows lose <= 0.05 deg at 128 px (all shifts: <= 0.09), the bench carton
#: refits 1.7 % instead of 5.1 %
LINEAR_THRESHOLD = 4.0

#: default refit threshold of pixels with clipped observations: the normal's shift (deg) without them
CLIP_THRESHOLD = 0.5

#: default significance of the lobe test (standard errors)
LOBE_Z = 3.0

#: the shift test's lobe is ``(n.h)^(2^TEST_SQUARINGS)``: ``(n.h)^8`` is about 35 deg wide (microfacet roughness ~0.45), broad
#: enough to see every lobe of the zoo's paints, boards and foils on its flank
TEST_SQUARINGS = 3

#: Levenberg-Marquardt damping of the refit (start, growth after a rejected step, shrink after an accepted one).
#: ``gloss``'s (1e-3, 10, 0.3) takes one long Gauss-Newton step, then spends about four iterations rejecting
#: steps while the damping climbs back to ~1; starting at 0.3 and growing 4x saves those iterations
REFIT_DAMPING = (0.3, 4.0, 0.3)

#: a refitted pixel stops once an accepted step moves its normal by less than this (radians: 0.05 deg;
#: ``gloss`` goes on to 0.01 deg, which changes the zoo's errors by <= 0.03 deg but costs 2-3 more iterations)
REFIT_STABLE_STEP = 8.7e-4

#: largest near-field block (its (9, k, n) light planes), as for ``robust``
NEAR_FIELD_BLOCK = 1 << 14


#: residual level (fraction of the pixel's RMS) below which a positive residual is noise, for the residual test
EVIDENCE_FLOOR = 0.02


def _half_factors(lights: PixelLights, sl: slice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``e``, ``alpha``, ``beta`` of a piece with ``n.h_j = alpha_j (l_j . g) / |g| + beta_j n_z``.

    ``h_j = (u_j + z) / sqrt(2 + 2 u_jz)`` for unit light directions ``u_j =
    l_j / e_j`` and the view ``z``; ``(k, 1)`` for shared lights, ``(k, m)``
    planes for per-pixel ones.
    """
    e = lights.norms()
    lz = lights.l[:, 2] if lights.shared else lights.l[2][:, sl]
    if lights.shared:
        e = e[:, None]
        lz = lz[:, None]
    else:
        e = e[:, sl]
    beta = np.float32(1) / np.sqrt(np.float32(2) + np.float32(2) * lz / e)
    return e, beta / e, beta


def _scaled_half_vectors(lights: PixelLights) -> np.ndarray:
    """``(k, 3)`` float32 ``e_j^(1/8) h_j`` of shared lights: ``((e^(1/8) h_j) . n)^8 = e_j (n.h_j)^8``."""
    e, alpha, beta = _half_factors(lights, slice(None))
    h = beta * (lights.l / e + np.float32([0, 0, 1]))
    return np.ascontiguousarray(h * e ** np.float32(1 / 2**TEST_SQUARINGS), dtype=np.float32)


def _lobe_image(lights: PixelLights, sl: slice, f: np.ndarray, g: np.ndarray, irho: np.ndarray, nz: np.ndarray,
                h8: np.ndarray | None, out: np.ndarray) -> None:
    """``out (k, m) = e_j max(n.h_j, 0)^8`` for the piece ``sl`` of the block's ``lights``.

    ``f (k, m)`` is the piece's prediction ``l_j . g``; ``g (3, m)``,
    ``irho = 1 / |g|`` and ``nz = g_z / |g|`` ``(m,)`` are the piece's (``f``
    may be ``out``). Shared lights: one product with
    :func:`_scaled_half_vectors` ``h8``; per-pixel lights: ``n.h_j = alpha_j
    f_j / |g| + beta_j n_z`` (:func:`_half_factors`).
    """
    if h8 is not None:
        matmul_cols(h8, g * irho, out)
    else:
        e, alpha, beta = _half_factors(lights, sl)
        np.multiply(f, irho, out=out)
        out *= alpha
        out += beta * nz  # n.h
    np.maximum(out, 0, out=out)
    for _ in range(TEST_SQUARINGS):  # (n.h)^8 by squaring
        out *= out
    if h8 is None:
        out *= e


def _lobe_moments(i, s, g, lights: PixelLights, ws: Workspace, *, shadow_threshold: float, saturation: float,
                  band: float) -> dict:
    """One fused sweep: moments of the Lambertian + one-lobe model at ``g (3, n)``, and the residual test.

    The lobe image is ``B_j = e_j [l_j . g > 0] (n.h_j)^8`` (light length
    ``e_j``, half vector ``h_j``, view ``+z``, :func:`_half_factors`). The
    weights ``w`` keep the lit, unclipped observations within ``band`` x the
    pixel's RMS ``s`` of the fit (sparse glints stay out: they are the
    trimming's). Returns float64 ``A (6, n)``, ``b (3, n)``, ``C (3, n) =
    sum w B l``, ``d = sum w B^2``, ``e = sum w B i``, ``wii = sum w i^2``,
    ``count = sum w``, ``clipped`` (observations at the clip level) and the
    residual test's ``num`` (lit intensity above the fit beyond
    :data:`EVIDENCE_FLOOR` x ``s``), ``den`` (lit intensity) and ``above``
    (observations above that floor).
    """
    k, n = i.shape
    rho = np.maximum(np.sqrt(np.einsum("cn,cn->n", g, g)), np.float32(1e-30))
    nz, irho = g[2] / rho, np.float32(1) / rho
    out = {name: np.empty(shape) for name, shape in (("A", (6, n)), ("b", (3, n)), ("C", (3, n)))}
    out.update({name: np.zeros(n) for name in ("d", "e", "wii", "count", "clipped", "num", "den", "above")})
    f_, w_, b_, m_ = ws.pieces(k, n)
    t_, lit_ = ws.extra(k, n)
    h8 = _scaled_half_vectors(lights) if lights.shared else None
    clips = bool(np.isfinite(saturation))
    for c in range(0, n, PIECE):  # every (k, m) temporary is a reused scratch plane: no page faults per piece
        sl = slice(c, min(c + PIECE, n))
        m = sl.stop - c
        ic, f, w, B, keep, t, lit = i[:, sl], f_[:, :m], w_[:, :m], b_[:, :m], m_[:, :m], t_[:, :m], lit_[:, :m]
        sc = s[sl]
        lc = lights.take(sl)
        lc.predict(g[:, sl], out=f)
        np.greater_equal(ic, np.float32(shadow_threshold) * sc, out=lit)
        if clips:
            np.greater_equal(ic, np.float32(saturation), out=keep)
            out["clipped"][sl] = np.count_nonzero(keep, axis=0)
            np.greater(lit, keep, out=lit)  # lit and not clipped
        np.subtract(ic, f, out=w)
        np.subtract(w, np.float32(EVIDENCE_FLOOR) * sc, out=t)  # residual test: the share above the fit
        np.maximum(t, 0, out=t)
        t *= lit
        out["num"][sl], out["above"][sl] = t.sum(axis=0), np.count_nonzero(t, axis=0)
        np.multiply(ic, lit, out=t)
        out["den"][sl] = t.sum(axis=0)
        np.abs(w, out=w)
        np.less_equal(w, np.float32(band) * sc, out=keep)
        keep &= lit
        np.greater(f, 0, out=lit)  # attached shadows of the model: no lobe either
        keep &= lit
        np.copyto(w, keep)
        _lobe_image(lights, sl, f, g[:, sl], irho[sl], nz[sl], h8, B)
        B *= w
        np.multiply(w, ic, out=t)  # w i
        out["A"][:, sl], out["b"][:, sl], out["count"][sl] = lc.moments(w, t)
        out["C"][:, sl] = lc.weighted_sum(B)
        out["d"][sl], out["e"][sl] = np.einsum("kn,kn->n", B, B), np.einsum("kn,kn->n", B, ic)
        out["wii"][sl] = np.einsum("kn,kn->n", t, ic)
    return out


class _UnitTest:
    """The lobe test's moments with every observation kept, computed on the pieces of the plain sweep.

    ``robust``'s gate (:func:`~algorithms.normals.robust.gated_block`) keeps
    the plain least-squares fit of the pixels whose observations are all
    lit and close to it. Where, in addition, none is clipped, all are within
    ``band`` x RMS of the fit and all are predicted lit, every weight of
    :func:`_lobe_moments` is 1: its moments are then ``A = sum l l^T`` and
    ``b`` of the plain fit, ``C = L^T B``, ``d = sum B^2``, ``e = sum B i``
    (lobe image ``B`` at the plain fit), and this callback computes them on
    the sweep's pieces, while they are in cache (``ok``: those pixels).
    The other pixels get :func:`_lobe_moments` afterwards.
    """

    def __init__(self, lights: PixelLights, ws: Workspace, s: np.ndarray, *, saturation: float, band: float):
        n = s.size
        self.lights, self.ws, self.s, self.sat, self.band = lights, ws, s, np.float32(saturation), np.float32(band)
        self.h8 = _scaled_half_vectors(lights) if lights.shared else None
        self.mo = {"C": np.empty((3, n))}
        self.mo.update({name: np.empty(n) for name in ("d", "e", "num", "den", "above")})
        self.ok = np.empty(n, bool)

    def __call__(self, sl: slice, ic: np.ndarray, g: np.ndarray, r: np.ndarray, rabs: np.ndarray,
                 imin: np.ndarray) -> None:
        k, m = ic.shape
        mo, sc = self.mo, self.s[sl]
        B, t = (a[:, :m] for a in self.ws.pieces(k, m)[:2])  # the plain sweep uses the third plane
        self.ok[sl] = (rabs <= self.band * sc) & (imin > rabs)  # within the band, predicted lit (f >= i - |r|)
        if np.isfinite(self.sat):
            self.ok[sl] &= ic.max(axis=0) < self.sat
        np.subtract(r, np.float32(EVIDENCE_FLOOR) * sc, out=t)  # residual test: the share above the fit
        np.maximum(t, 0, out=t)
        mo["num"][sl], mo["above"][sl], mo["den"][sl] = t.sum(axis=0), np.count_nonzero(t, axis=0), ic.sum(axis=0)
        rho = np.maximum(np.sqrt(np.einsum("cn,cn->n", g, g)), np.float32(1e-30))
        if self.h8 is None:
            np.subtract(ic, r, out=B)  # the prediction, for the per-pixel half factors
        _lobe_image(self.lights, sl, B, g, np.float32(1) / rho, g[2] / rho, self.h8, B)
        mo["C"][:, sl] = self.lights.take(sl).weighted_sum(B)
        mo["d"][sl], mo["e"][sl] = np.einsum("kn,kn->n", B, B), np.einsum("kn,kn->n", B, ic)


def gated_test(i: np.ndarray, s: np.ndarray, lights: PixelLights, ws: Workspace, *, shadow_threshold: float,
               saturation: float, band: float, **shift) -> tuple:
    """``robust``'s fit and :func:`lobe_shift`'s four outputs at it, the gated way.

    :func:`~algorithms.normals.robust.gated_block` fits every pixel, with
    the lobe test's moments of the pixels that need no trimming taken on
    its plain sweep (:class:`_UnitTest`); the trimmed pixels, and those
    whose test keeps fewer than all observations, get the test's own sweep
    (:func:`_lobe_moments`) on their columns only. ``s (n,)``: the RMS
    intensities, 1 where a pixel is dark. Returns ``fit``, ``valid (n,)``
    (a non-singular, non-zero fit) and the shifts (``shift``: ``z_min``, ``min_count``,
    ``lobe_observations``).
    """
    unit = _UnitTest(lights, ws, s, saturation=saturation, band=band)
    fit, _, easy = gated_block(i, s, lights, ws, schedule=DEFAULT_SCHEDULE, shadow_threshold=shadow_threshold,
                               highlight_threshold=1.3, min_observations=4, extra=unit)
    n = s.size
    mo = dict(unit.mo, b=fit.b.astype(np.float64), wii=fit.wii.copy(), count=fit.count.astype(np.float64),
              clipped=np.zeros(n))
    mo["A"] = np.broadcast_to(lights.o6.sum(axis=1, dtype=np.float64)[:, None], (6, n)).copy() \
        if lights.shared else lights.o6.sum(axis=1).astype(np.float64)
    rest = np.flatnonzero(~(easy & unit.ok))
    if rest.size:
        sub = _lobe_moments(np.take(i, rest, axis=1), s[rest], fit.g[:, rest], lights.take(rest), ws,
                            shadow_threshold=shadow_threshold, saturation=saturation, band=band)
        for name, val in sub.items():
            mo[name][..., rest] = val
    valid = fit.ok & (np.einsum("cn,cn->n", fit.g, fit.g) > 0)
    return (fit, valid) + shifts_from_moments(mo, fit.g, **shift)


def dictionary_correction(i: np.ndarray, s: np.ndarray, g: np.ndarray, lights: PixelLights, *,
                          exponents: tuple[float, ...], shadow_threshold: float, saturation: float,
                          band: float) -> np.ndarray:
    """The Lambertian part of the sum-of-lobes fit with the lobes held at the normals of ``g (3, n)``: ``(3, n)``.

    Per pixel, the linear least-squares fit of ``i_j = l_j . g' + sum_q c_q
    B_qj``, ``c >= 0``, with the lobe images ``B_q = e_j [n.u_j > 0]
    (n.h_j)^p_q`` of the dictionary at the current normal ``n = g / |g|``,
    on the test's observations (lit, unclipped, within ``band`` x RMS of
    the fit and predicted lit). ``g'`` is unconstrained, so it is solved
    out (Schur complement of the 3 x 3 Lambertian system); the lobe
    coefficients are an exact NNLS
    (:func:`~algorithms.normals.gloss.nnls_active_set`). This is
    :func:`lobe_shift`'s one-lobe correction with the refit's dictionary:
    one linear solve instead of the refit's Levenberg-Marquardt iterations
    (the lobes' dependence on the normal is not followed).
    """
    k, n = i.shape
    f = lights.predict(g)
    w = (i >= np.float32(shadow_threshold) * s) & (i < np.float32(saturation)) & (f > 0)
    w &= np.abs(i - f) <= np.float32(band) * s
    w = w.astype(np.float32)
    rho = np.maximum(np.sqrt(np.einsum("cn,cn->n", g, g)), np.float32(1e-30))
    geom = LobeGeometry(lights)
    B, _, _ = basis_images(geom, g / rho, lobe_terms(exponents)[1:])
    B = B.astype(np.float64) * w
    wi = w * i
    a, b, _ = lights.moments(w, wi)
    inv, ok = sym3_inverse(a.astype(np.float64))
    m = B.shape[0]
    C = np.stack([lights.weighted_sum(B[q].astype(np.float32)) for q in range(m)], 1).astype(np.float64)  # (3, m, n)
    Q = np.stack([sym3_apply(inv, C[:, q]) for q in range(m)], 1)  # A^-1 C
    g0 = sym3_apply(inv, b.astype(np.float64))
    M = np.empty((m, m, n))
    for p_ in range(m):
        for q in range(p_, m):
            M[p_, q] = M[q, p_] = np.einsum("kn,kn->n", B[p_], B[q]) - np.einsum("cn,cn->n", C[:, p_], Q[:, q])
    rhs = np.stack([np.einsum("kn,kn->n", B[q], i) for q in range(m)]) - np.einsum("cqn,cn->qn", C, g0)
    for q in range(m):
        M[q, q] = np.maximum(M[q, q], 0) + RIDGE * np.einsum("kn,kn->n", B[q], B[q]) + 1e-30
    c = nnls_active_set(M, rhs, np.zeros((m, n)), full_start=True)
    out = g0 - np.einsum("cqn,qn->cn", Q, c)
    good = ok & np.isfinite(out).all(axis=0) & (np.einsum("cn,cn->n", out, out) > 0)
    return np.where(good, out, g).astype(np.float32)


def lobe_shift(i: np.ndarray, s: np.ndarray, g: np.ndarray, lights: PixelLights, ws: Workspace, *,
               shadow_threshold: float, saturation: float, band: float, z_min: float,
               min_count: int, lobe_observations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """How far (deg) a lobe the data supports, or the clipped observations, move each normal ``g (3, n)``.

    Returns three ``(n,)`` float32 arrays: the lobe shift, the clipping
    shift and the residual test's evidence (the share of the lit intensity
    above the fit beyond the noise floor, on pixels with at least
    ``lobe_observations`` such observations; the previous test of ``auto``),
    and ``g' (3, n)`` float32, the Lambertian part of the one-lobe fit (the
    lobe-corrected scaled normal; ``g`` where the lobe is not significant).

    Per pixel, the least-squares fit of ``i_j = l_j . g + c B_j`` (the
    Lambertian term plus one broad lobe, :func:`_lobe_moments`) is solved
    in closed form from the 3 x 3 Lambertian system ``A`` (Schur
    complement): ``q = A^-1 C``, ``c = (e - C . A^-1 b) / (d - C . q)``,
    ``g' = A^-1 b - c q``. The shift is the angle between ``g'`` and the
    Lambertian ``A^-1 b``, counted only where the lobe is there: ``c > 0``
    and significant, ``c / se(c) > z_min`` with ``se(c)^2 = sigma^2 / (d - C
    . q)`` and ``sigma^2`` the residual variance of the pixel's own fit (so
    the noise level comes from the data), on at least ``min_count``
    observations. A Lambertian pixel, or one whose lobe the fit can absorb
    without tilting the normal, scores 0. A pixel with clipped observations
    scores at least the angle between ``g`` and ``A^-1 b`` (the fit without
    them).
    """
    mo = _lobe_moments(i, s, g, lights, ws, shadow_threshold=shadow_threshold, saturation=saturation, band=band)
    return shifts_from_moments(mo, g, z_min=z_min, min_count=min_count, lobe_observations=lobe_observations)


def shifts_from_moments(mo: dict, g: np.ndarray, *, z_min: float, min_count: int,
                        lobe_observations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`lobe_shift`'s closed form from the moments ``mo`` of :func:`_lobe_moments` (or :class:`_UnitTest`)."""
    a, b, C, d, e, wii, cnt = (mo[name] for name in ("A", "b", "C", "d", "e", "wii", "count"))
    inv, ok = sym3_inverse(a)
    g0, q = sym3_apply(inv, b), sym3_apply(inv, C)
    den = d - np.einsum("cn,cn->n", C, q)
    good = ok & (den > 1e-12 * np.maximum(d, 1e-300)) & (cnt >= min_count)
    den = np.where(good, den, 1.0)
    coef = (e - np.einsum("cn,cn->n", C, g0)) / den
    g1 = g0 - coef * q
    rss = np.maximum(wii - np.einsum("cn,cn->n", g1, b) - coef * e, 0)
    se = np.sqrt(rss / np.maximum(cnt - 4, 1) / den)
    good &= (coef > 0) & (coef > z_min * se)
    lobe = np.where(good, _angle_deg(g0, g1), 0)
    # clipped observations bias the robust fit (it keeps those within its band): refit where dropping them moves it
    clip = np.where(ok & (cnt >= min_count) & (mo["clipped"] > 0), _angle_deg(g.astype(np.float64), g0), 0)
    evidence = np.where(mo["above"] >= lobe_observations, mo["num"] / np.maximum(mo["den"], 1e-30), 0)
    corrected = np.where(good, g1, g).astype(np.float32)
    return lobe.astype(np.float32), clip.astype(np.float32), evidence.astype(np.float32), corrected


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(n,)`` angles (deg) between the columns of ``a`` and ``b`` ``(3, n)``."""
    cos = np.einsum("cn,cn->n", a, b) / np.sqrt(np.maximum(np.einsum("cn,cn->n", a, a)
                                                           * np.einsum("cn,cn->n", b, b), 1e-300))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


@dataclass(frozen=True)
class AutoParams(SolverParams):
    """Parameters of ``auto`` (``robust`` everywhere, ``gloss`` where a lobe shows)."""

    gloss_threshold: float = param(
        0.02, "Residual test: pixels whose lobe evidence (share of the lit intensity above the robust Lambertian "
              "fit, beyond the 2 % noise floor) exceeds this are refitted; 1 turns this test off.", ge=0, le=1)
    lobe_observations: int = param(5, "Fewest observations above the fit (beyond the noise floor) that make a "
                                      "lobe for the residual test: sparser glints are left to the robust trimming.",
                                   ge=1, le=1024)
    shift_threshold: float = param(
        SHIFT_THRESHOLD, "Pixels where a significant lobe would move the Lambertian normal by more than this "
                         "(deg) are refitted with the sum-of-lobes model; 0 refits every pixel with a significant "
                         "lobe, 180 none.", ge=0, le=180)
    refit_threshold: float = param(
        REFIT_THRESHOLD, "Pixels whose lobe shift exceeds ``shift_threshold`` but not this (deg) take the one-lobe "
                         "fit's lobe-corrected normal instead of the sum-of-lobes refit; at most "
                         "``shift_threshold``: every flagged pixel is refitted.", ge=0, le=180)
    linear_threshold: float = param(
        LINEAR_THRESHOLD, "Pixels flagged by the lobe shift or the clipping shift, without residual evidence, whose "
                          "lobe shift is at most this (deg) take the linear sum-of-lobes correction (the dictionary's "
                          "lobes held at the robust normal, clipped observations left out) instead of the refit, on "
                          "stacks whose lights spread in every direction (not rings at one elevation); at most "
                          "``shift_threshold``: off.", ge=0, le=180)
    clip_threshold: float = param(
        CLIP_THRESHOLD, "Pixels whose robust normal moves by more than this (deg) when their clipped observations "
                        "are left out are refitted (the refit never uses clipped observations); 180: never.",
        ge=0, le=180)
    lobe_z: float = param(LOBE_Z, "Significance of the lobe test: its coefficient must exceed this many standard "
                                  "errors (from the pixel's own residual variance).", ge=0, le=1e3)
    test_band: float = param(0.25, "Observations further than this fraction of the pixel's RMS intensity from the "
                                   "robust fit stay out of the lobe test (sparse glints, cast shadows).", gt=0, le=10)
    exponents: tuple[float, ...] = param(DEFAULT_EXPONENTS, "Lobe exponents of the refit (as ``gloss.exponents``).",
                                         ge=1, le=4096, max_len=8)
    max_iter: int = MAX_ITER(12, "Levenberg-Marquardt iterations per refitted pixel.")
    shadow_threshold: float = param(0.05, "Observations darker than this fraction of the pixel's RMS intensity "
                                          "are shadows.", ge=0, lt=1)
    outlier_band: float = param(0.25, "As ``gloss.outlier_band``.", ge=0, le=10)
    saturation: float | None = param(None, "As ``gloss.saturation`` (None: detect the clipping plateau).", gt=0)
    inlier_threshold: float = INLIER_THRESHOLD()
    chunk_pixels: int = CHUNK_PIXELS(ROBUST_BLOCK)
    workers: int | None = WORKERS()


@register("auto", params=AutoParams)
def solve_auto(stack: ImageStack, p: AutoParams) -> NormalResult:
    """``robust`` normals, refitted with the sum-of-lobes reflectance where the robust fit leaves a lobe.

    Grey or colour stack; distant or near-field lights; masks as for every
    solver.

    Returns
    -------
    NormalResult
        ``confidence`` / ``residual``: those of ``robust`` (inlier fraction,
        RMS inlier residual) on the pixels it kept, those of ``gloss`` on the
        refitted ones; ``stats['gloss_fraction']`` is the share of the
        solved pixels refitted, ``linear_fraction`` the share given the
        linear sum-of-lobes correction (:func:`dictionary_correction`), ``iterations`` the robust passes plus the
        refit's Levenberg-Marquardt iterations.
    """
    nw = default_workers(p.workers)
    sat = clip_level(stack) if p.saturation is None else p.saturation
    flagged: list[np.ndarray] = []
    mild_count: list[int] = []
    linear_count: list[int] = []
    ambient = ambient_separable(stack)
    linear = ambient and p.linear_threshold > p.shift_threshold  # the lights can tell the lobes from the diffuse term
    local = threading.local()
    min_count = OBSERVATIONS_PER_UNKNOWN * (len(p.exponents) + 3)  # what the refit needs (diffuse + lobes + 2)

    def robust_kernel(blk: Block, lights: PixelLights) -> BlockOut:
        if not hasattr(local, "ws"):
            local.ws = Workspace()
        i = blk.intensities
        s = np.sqrt(np.einsum("kn,kn->n", i, i) / np.float32(i.shape[0]))
        lit = s > 0
        fit, valid, shift, clip, ev, g1 = gated_test(
            i, np.where(lit, s, np.float32(1)), lights, local.ws, shadow_threshold=p.shadow_threshold,
            saturation=sat, band=p.test_band, z_min=p.lobe_z, min_count=min_count,
            lobe_observations=p.lobe_observations)
        valid &= lit
        hit = (shift > np.float32(max(p.shift_threshold, p.refit_threshold))) | (clip > np.float32(p.clip_threshold))
        hit |= ev > np.float32(p.gloss_threshold) if p.gloss_threshold < 1 else False
        mild = valid & ~hit & (shift > np.float32(p.shift_threshold))  # the one-lobe fit's correction suffices
        g = np.where(mild, g1, fit.g)
        if linear:  # lobe-shift and clipping pixels without residual evidence: the linear correction, not the refit
            lin = valid & hit & (shift <= np.float32(p.linear_threshold))  # clipped ones too: it leaves them out
            lin &= ~(ev > np.float32(p.gloss_threshold)) if p.gloss_threshold < 1 else True
            idx = np.flatnonzero(lin)
            if idx.size:
                g[:, idx] = dictionary_correction(np.take(i, idx, axis=1), s[idx], fit.g[:, idx], lights.take(idx),
                                                  exponents=p.exponents, shadow_threshold=p.shadow_threshold,
                                                  saturation=sat, band=p.test_band)
                hit &= ~lin
            linear_count.append(idx.size)
        flagged.append(blk.index[valid & hit])
        mild_count.append(int(mild.sum()))
        resid = np.sqrt(fit.residual_sq() / np.maximum(fit.count, 1))
        return BlockOut(np.where(valid, g, 0).T.copy(), np.where(valid, fit.count / np.float32(i.shape[0]), 0),
                        np.where(valid, resid, 0).astype(np.float32), np.full(i.shape[1], 2, np.int32), valid)

    block = p.chunk_pixels if stack.lights.is_distant else min(p.chunk_pixels, NEAR_FIELD_BLOCK)
    res, summary = solve_blocks(stack, robust_kernel, chunk_pixels=block, workers=nw)
    sel = np.sort(np.concatenate(flagged)) if flagged else np.zeros(0, np.int64)
    if stack.mask is not None:
        sel = sel[stack.mask.ravel()[sel]]
    if sel.size:
        _refit(stack, res, sel, p, sat, nw, summary, ambient)
    solved = int(res.stats.get("valid_pixels", 0))
    res.stats.update(method="auto", params={**p.as_dict(), "chunk_pixels": block, "workers": nw},
                     light_model=stack.lights.kind, saturation=None if not np.isfinite(sat) else float(sat),
                     gloss_fraction=sel.size / solved if solved else 0.0, ambient_term=ambient,
                     corrected_fraction=sum(mild_count) / solved if solved else 0.0,
                     linear_fraction=sum(linear_count) / solved if solved else 0.0, **summary)
    return res


def ambient_separable(stack: ImageStack) -> bool:
    """Whether the stack's light directions can separate a constant offset from the diffuse term at all.

    The smallest eigenvalue of their covariance must reach
    :data:`~algorithms.normals.gloss.AMBIENT_SPREAD` (near-field lights: the
    directions from the image centre); the refit then models an ambient
    offset, on the pixels whose own usable lights spread that far
    (:func:`~algorithms.normals.gloss.ambient_pixels`). A ring at one
    elevation (``ring24``, ``quad4``, ``scanner4``) cannot.
    """
    d = stack.lights.directions if stack.lights.is_distant else stack.lights.mean_directions(stack.shape)
    d = np.asarray(d, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return bool(np.linalg.eigvalsh(np.cov(d.T, bias=True))[0] >= AMBIENT_SPREAD)


def refit_blocks(n: int, workers: int) -> int:
    """How many equal blocks the refit of ``n`` pixels takes: at most :data:`GLOSS_BLOCK` pixels each, a multiple
    of ``workers`` (so no thread refits a last odd block alone while the others wait)."""
    per = -(-n // (GLOSS_BLOCK * workers))
    return max(1, min(n, per * workers))


def _refit(stack: ImageStack, res: NormalResult, sel: np.ndarray, p: AutoParams, sat: float, nw: int,
           summary: dict, ambient: bool) -> None:
    """Refit the flat pixels ``sel`` of ``res`` with the sum-of-lobes model from their robust normals, in place.

    The refit's coefficients are exact non-negative least squares
    (:func:`~algorithms.normals.gloss.nnls_active_set`); with ``ambient``
    (:func:`ambient_separable`) the model has a constant (ambient) term
    too, on the pixels whose usable lights separate it.

    The flagged pixels of all blocks are gathered into equal blocks of at
    most :data:`~algorithms.normals.gloss.GLOSS_BLOCK` (a refit's cost is
    then the pixels', not the numpy calls'), as many per worker
    (:func:`refit_blocks`); ``summary`` gets the refit iterations.
    """
    opts = dict(terms=lobe_terms(p.exponents, ambient=ambient), max_iter=p.max_iter, outlier_band=p.outlier_band,
                shadow_threshold=p.shadow_threshold, saturation=sat, inlier_threshold=p.inlier_threshold,
                tol=REFIT_STABLE_STEP, damping=REFIT_DAMPING, exact=True)
    grey = stack.grey()
    normals, albedo = res.normals.reshape(-1, 3), res.albedo.reshape(-1)
    conf, resid = res.confidence.reshape(-1), res.residual.reshape(-1)
    its: list[np.ndarray] = []

    def run(idx: np.ndarray) -> None:
        blk = make_block(stack, idx, grey) if stack.lights.is_distant else planar_block(stack, idx, grey)
        i = np.ascontiguousarray(blk.intensities)
        s = np.sqrt(np.einsum("kn,kn->n", i, i) / np.float32(i.shape[0]))
        g0 = np.ascontiguousarray((normals[idx] * albedo[idx, None]).T)
        out, _, _ = refine(i, s, g0, np.ones(idx.size, bool), PixelLights(blk.lights), **opts)
        rho = np.sqrt(np.einsum("nc,nc->n", out.g, out.g))
        normals[idx] = out.g / np.maximum(rho, np.float32(1e-30))[:, None]
        albedo[idx], conf[idx], resid[idx] = rho, out.confidence, out.residual
        its.append(out.iterations)

    map_blocks(run, np.array_split(sel, refit_blocks(sel.size, nw)), nw)
    extra = np.concatenate(its)
    summary["iterations"] += int(extra.max(initial=0))
    n_pix = int(res.stats.get("valid_pixels", sel.size)) or 1
    summary["mean_iterations"] += float(extra.sum()) / n_pix
