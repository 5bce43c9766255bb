"""Fast robust normals, with the gloss modelled where the data show a lobe that tilts them ("auto").

``robust`` is fast and right wherever the specular light is sparse (glints
on a few observations); on a broad lobe it is biased by degrees, which
``gloss`` removes at 30-200 x the cost. This solver runs ``robust`` on every
pixel and ``gloss``'s sum-of-lobes fit only on the pixels where one fused
sweep over the robust fit finds that modelling the specular light would
move the normal (:func:`auto_block`):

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
instead of the refit (:func:`auto_block`: the refit's lobe
dictionary held at the robust normal, clipped observations left out, one
linear NNLS solve; on a ring the lobes and the diffuse term trade against
each other and the refit is needed).

The robust fit, the tests, the flags and the linear correction are one
compiled per-pixel kernel (:func:`algorithms.normals._gate_kernel.gate_block`,
numba; wrapper :func:`auto_block`): each pixel's observations are read once
and the gated robust fit, the one-lobe closed form and the correction run on
them in cache.

Only pixels with enough usable observations for the refit (2 per unknown,
as ``gloss``) are tested. The rest keep the robust solution; the refit
starts from the robust normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from algorithms.normals._common import Block, default_workers, map_blocks
from algorithms.normals._params import CHUNK_PIXELS, INLIER_THRESHOLD, MAX_ITER, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.normals._robust_common import BlockOut, PixelLights, solve_blocks
from algorithms.normals.gloss import (
    AMBIENT_SPREAD,
    DEFAULT_EXPONENTS,
    GLOSS_BLOCK,
    OBSERVATIONS_PER_UNKNOWN,
    RefitLights,
    clip_level,
    lobe_terms,
    refine,
)
from algorithms.normals.robust import DEFAULT_SCHEDULE, NEAR_FIELD_BLOCK, ROBUST_BLOCK, light_planes
from algorithms.stack import ImageStack

#: default refit threshold: predicted normal shift (deg) of the lobe test
SHIFT_THRESHOLD = 2.0

#: lobe shift (deg) above which a flagged pixel gets the full sum-of-lobes refit, not the one-lobe correction
REFIT_THRESHOLD = 0.0

#: lobe shift (deg) up to which a pixel flagged by the lobe or clipping shift (not the residual test) takes the linear
#: sum-of-lobes correction (:func:`auto_block`) instead of the refit, where the lights separate the lobes
#: (not rings). 4 deg: the distant zoo rows lose <= 0.05 deg at 128 px (all shifts: <= 0.09), the bench carton
#: refits 1.7 % instead of 5.1 %
LINEAR_THRESHOLD = 4.0

#: default refit threshold of pixels with clipped observations: the normal's shift (deg) without them
CLIP_THRESHOLD = 0.5

#: default significance of the lobe test (standard errors)
LOBE_Z = 3.0

#: Levenberg-Marquardt damping of the refit (start, growth after a rejected step, shrink after an accepted one).
#: ``gloss``'s (1e-3, 10, 0.3) takes one long Gauss-Newton step, then spends about four iterations rejecting
#: steps while the damping climbs back to ~1; starting at 0.3 and growing 4x saves those iterations
REFIT_DAMPING = (0.3, 4.0, 0.3)

#: a refitted pixel stops once an accepted step moves its normal by less than this (radians: 0.05 deg;
#: ``gloss`` goes on to 0.01 deg, which changes the zoo's errors by <= 0.03 deg but costs 2-3 more iterations)
REFIT_STABLE_STEP = 8.7e-4

#: the refit's censored-lobe rule (:func:`~algorithms.normals.gloss.refine` ``misfit``): refitted pixels whose kept
#: residuals' RMS exceeds this fraction of their RMS (the residual test's 2 % noise floor, ``EVIDENCE_FLOOR``) and
#: whose clipped observations the model does not reach take a Lambertian normal. 256 px zoo, ring24:
#: foil-brushed 2.75 -> 1.95 deg (rpca 2.02), foil-sparkle 4.02 -> 3.82, foil-holographic 2.44 -> 2.48
REFIT_MISFIT = 0.02



def auto_block(i: np.ndarray, lights: PixelLights | np.ndarray, *, shadow_threshold: float = 0.05,
               saturation: float = np.inf, band: float = 0.25, z_min: float = LOBE_Z, min_count: int = 14,
               lobe_observations: int = 5, shift_threshold: float = SHIFT_THRESHOLD,
               refit_threshold: float = REFIT_THRESHOLD, linear_threshold: float = LINEAR_THRESHOLD,
               clip_threshold: float = CLIP_THRESHOLD, gloss_threshold: float = 0.02, linear: bool = False,
               exponents: tuple[float, ...] = DEFAULT_EXPONENTS, want_tests: bool = True) -> tuple[np.ndarray, ...]:
    """``auto``'s robust fit, tests and flags of one block of intensities ``i (k, n)`` under ``lights``.

    ``lights``: a :class:`PixelLights`, a shared ``(k, 3)`` matrix or
    near-field ``(3, k, n)`` planes. Per pixel (compiled kernel
    :func:`algorithms.normals._gate_kernel.gate_block`): ``robust``'s gated
    fit; at it the **lobe shift** (the one-lobe ``(n.h)^8`` closed form,
    counted where its coefficient exceeds ``z_min`` standard errors on at
    least ``min_count`` observations), the **clipping shift** (observations
    at ``saturation`` left out) and the residual test's **evidence**; then
    the flags: shifted by more than ``max(shift_threshold,
    refit_threshold)``, clipping shift above ``clip_threshold`` or evidence
    above ``gloss_threshold`` (< 1) is a hit; a hit without evidence and a
    lobe shift of at most ``linear_threshold`` takes the linear dictionary
    correction where ``linear``; other hits need the refit; a pixel shifted
    by more than ``shift_threshold`` but no hit takes the one-lobe
    correction.

    Returns ``g (n, 3)`` float32 (zero where invalid: dark or singular),
    ``confidence``, ``residual`` (the robust fit's), ``code (n,)`` int8
    (:data:`~algorithms.normals._gate_kernel.ROBUST` 0, ``MILD`` 1,
    ``LINEAR`` 2, ``REFIT`` 3) and ``tests (n, 3)`` float32 (lobe shift
    deg, clipping shift deg, evidence; None unless ``want_tests``: the
    flags compare the shifts' cosines, only the degrees need an arccos).
    """
    from algorithms.normals import _gate_kernel  # numba: imported when a solve runs, not at boot

    planes, shared = light_planes(lights)
    k, n = i.shape
    g, tests = np.empty((n, 3), np.float32), np.empty((n if want_tests else 0, 3), np.float32)
    conf, resid, code = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.int8)
    opts = np.array([saturation, band, z_min, min_count, lobe_observations, shift_threshold, refit_threshold,
                     linear_threshold, clip_threshold, gloss_threshold], np.float64)
    exps = np.asarray(exponents, np.float64)
    _gate_kernel.gate_block(i if i.dtype == np.float32 else i.astype(np.float32), planes, shared,
                            np.asarray(DEFAULT_SCHEDULE, np.float64), np.array([shadow_threshold, 1.3, 4.0]), opts,
                            bool(linear), exps, _gate_kernel.exponent_bits(exps), g, conf, resid, np.empty(0, bool),
                            code, tests)
    return g, conf, resid, code, tests if want_tests else None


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
        linear sum-of-lobes correction (:func:`auto_block`), ``censored_fraction`` the share whose refit
        ended with a Lambertian normal (the censored-lobe rule, :data:`REFIT_MISFIT`), ``iterations`` the
        robust passes plus the refit's Levenberg-Marquardt iterations.
    """
    nw = default_workers(p.workers)
    sat = clip_level(stack) if p.saturation is None else p.saturation
    flagged: list[np.ndarray] = []
    mild_count: list[int] = []
    linear_count: list[int] = []
    ambient = ambient_separable(stack)
    opts = dict(shadow_threshold=p.shadow_threshold, saturation=sat, band=p.test_band, z_min=p.lobe_z,
                min_count=OBSERVATIONS_PER_UNKNOWN * (len(p.exponents) + 3),  # what the refit needs (diffuse + lobes + 2)
                lobe_observations=p.lobe_observations, shift_threshold=p.shift_threshold,
                refit_threshold=p.refit_threshold, linear_threshold=p.linear_threshold,
                clip_threshold=p.clip_threshold, gloss_threshold=p.gloss_threshold, exponents=p.exponents,
                linear=ambient and p.linear_threshold > p.shift_threshold,  # the lights tell the lobes from the diffuse
                want_tests=False)

    def robust_kernel(blk: Block, lights: np.ndarray) -> BlockOut:
        from algorithms.normals._gate_kernel import LINEAR, MILD, REFIT

        g, conf, resid, code, _ = auto_block(blk.intensities, lights, **opts)
        flagged.append(blk.index[code == REFIT])
        mild_count.append(int(np.count_nonzero(code == MILD)))
        linear_count.append(int(np.count_nonzero(code == LINEAR)))
        n = g.shape[0]
        return BlockOut(g, conf, resid, np.full(n, 2, np.int32), (g != 0).any(axis=1))

    block = p.chunk_pixels if stack.lights.is_distant else min(p.chunk_pixels, NEAR_FIELD_BLOCK)
    res, summary = solve_blocks(stack, robust_kernel, chunk_pixels=block, workers=nw, raw_lights=True)
    sel = np.sort(np.concatenate(flagged)) if flagged else np.zeros(0, np.int64)
    if stack.mask is not None:
        sel = sel[stack.mask.ravel()[sel]]
    if sel.size:
        _refit(stack, res, sel, p, sat, nw, summary, ambient)
    summary.setdefault("censored_fraction", 0.0)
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
    (:func:`~algorithms.normals.gloss.refine`). A ring at one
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
    (:func:`~algorithms.normals.gloss.refine` with ``exact``); with ``ambient``
    (:func:`ambient_separable`) the model has a constant (ambient) term
    too, on the pixels whose usable lights separate it.

    The flagged pixels of all blocks are gathered into equal blocks of at
    most :data:`~algorithms.normals.gloss.GLOSS_BLOCK` (a refit's cost is
    then the pixels', not the numpy calls'), as many per worker
    (:func:`refit_blocks`); ``summary`` gets the refit iterations and
    ``censored_fraction``: the share of the solved pixels whose refit the
    censored-lobe rule (:data:`REFIT_MISFIT`) replaced by a Lambertian normal.
    """
    from algorithms.normals._refit_kernel import CENSORED  # numba: imported when a solve runs, not at boot

    opts = dict(terms=lobe_terms(p.exponents, ambient=ambient), max_iter=p.max_iter, outlier_band=p.outlier_band,
                shadow_threshold=p.shadow_threshold, saturation=sat, inlier_threshold=p.inlier_threshold,
                tol=REFIT_STABLE_STEP, damping=REFIT_DAMPING, exact=True, misfit=REFIT_MISFIT, share=False)
    k, (h, w) = stack.k, stack.shape
    flat = stack.grey().reshape(k, h * w)
    normals, albedo = res.normals.reshape(-1, 3), res.albedo.reshape(-1)
    conf, resid = res.confidence.reshape(-1), res.residual.reshape(-1)
    its: list[np.ndarray] = []
    lambertian: list[int] = []

    def run(idx: np.ndarray) -> None:
        i = np.take(flat, idx, axis=1)
        s = np.sqrt(np.einsum("kn,kn->n", i, i) / np.float32(k))
        g0 = np.ascontiguousarray((normals[idx] * albedo[idx, None]).T)
        outcome = np.empty(idx.size, np.int8)
        out, _, _ = refine(i, s, g0, np.ones(idx.size, bool), RefitLights.of(stack.lights, idx, (h, w)), **opts,
                           outcome=outcome)
        lambertian.append(int(np.count_nonzero(outcome == CENSORED)))
        rho = np.sqrt(np.einsum("nc,nc->n", out.g, out.g))
        normals[idx] = out.g / np.maximum(rho, np.float32(1e-30))[:, None]
        albedo[idx], conf[idx], resid[idx] = rho, out.confidence, out.residual
        its.append(out.iterations)

    map_blocks(run, np.array_split(sel, refit_blocks(sel.size, nw)), nw)
    extra = np.concatenate(its)
    summary["iterations"] += int(extra.max(initial=0))
    n_pix = int(res.stats.get("valid_pixels", sel.size)) or 1
    summary["mean_iterations"] += float(extra.sum()) / n_pix
    summary["censored_fraction"] = sum(lambertian) / n_pix
