"""Photometric stereo that models the gloss: a sum-of-lobes isotropic reflectance ("gloss").

Robust solvers treat a specular lobe as outliers to reject; a broad lobe
(paint, varnish, coated board) lights up a large share of the observations
of every pixel, so rejecting it either keeps part of it (bias) or leaves too
few observations. This solver fits it instead, per pixel, with a reflectance
that is general for isotropic surfaces: for light ``j`` with unit direction
``u_j``, irradiance ``e_j`` and half vector ``h_j = (u_j + v) / |u_j + v|``
(orthographic camera, view ``v = +z``),

    I_j = e_j [n.u_j > 0] ( rho n.u_j + sum_q c_q (n.h_j) ** p_q ),   rho, c_q >= 0.

The first term is the diffuse (Lambertian) part; the lobes are a
non-negative combination of monotone basis functions of ``n.h`` (the
"sum-of-lobes" representation of isotropic reflectance [2]_, the variable
of every microfacet / Blinn-Phong / Ward specular term: ``D(n.h)`` times
factors that vary slowly with the light for a fixed view). The exponents
``p_q`` (default 4, 16, 64, 256: lobes from about 60 deg down to 6 deg wide,
microfacet roughness about 0.7 to 0.09) are a fixed dictionary, so the
lobe's shape is free: non-negativity and monotonicity are what is assumed,
as in the constrained regressions of Ikehata & Aizawa [1]_ (they use
bivariate Bernstein polynomials; these power lobes are a smaller basis of
the same kind of monotone functions of ``n.h``). The ``1 / (n.v)`` factor of
microfacet models is constant over the lights of a pixel, so it only scales
``c_q``. Optional ``cosine_exponents`` add lobes ``(n.h)^p (n.u)`` (a BRDF
lobe times the irradiance cosine, as in Phong-like models): the
reflectance is then a bivariate function of ``(n.h, n.u)``.

Per pixel, starting from the ``robust`` solver's normal:

1. **Coefficients** ``(rho, c)`` for the current normal: a non-negative
   least-squares fit of the ``1 + m`` basis images on the ``(1 + m) x (1 +
   m)`` Gram matrix: an exact (batched Cholesky) solve on the current
   support, kept where it is feasible, then a few sweeps of projected
   coordinate descent (warm-started from the previous iteration).
2. **Normal**: a Levenberg-Marquardt step on the two tangent directions of
   ``n`` with the coefficients eliminated (variable projection: the
   ``3 x 3`` system ``J^T W J - C G^-1 C^T`` with ``J_j = e_j (sum_q theta_q
   (c_q (n.h_j)^p_q (n.u_j)^(c_q - 1) u_j + p_q (n.h_j)^(p_q - 1) (n.u_j)^c_q
   h_j))``, ``C = J^T W B`` and ``G`` the Gram matrix over the support; the
   normal direction penalised), accepted only where the weighted residual
   falls, else the damping grows tenfold. A pixel stops once its accepted
   step is below 0.01 deg, and the iterated columns are compacted.
3. **Outliers**: observations darker than ``shadow_threshold`` x the pixel's
   RMS intensity are shadows and never used, nor are observations at the
   sensor's clipping level (detected as a plateau at the stack's maximum:
   a clipped highlight is not the lobe's value); after the first iterations an
   observation whose residual exceeds ``outlier_band`` x the pixel's RMS
   (cast shadows, inter-reflections, glints sharper than the dictionary)
   leaves the fit.

All pixels of a block iterate together (pixels-last ``(k, n)`` arrays, no
per-pixel Python); near-field stacks use each pixel's own light vectors.

References
----------
.. [1] S. Ikehata, K. Aizawa, "Photometric stereo using constrained
   bivariate regression for general isotropic surfaces", CVPR 2014,
   pp. 2187-2194.
.. [2] M. Chandraker, R. Ramamoorthi, "What an image reveals about material
   reflectance", ICCV 2011.
.. [3] B. Shi, P. Tan, Y. Matsushita, K. Ikeuchi, "Bi-polynomial modeling of
   low-frequency reflectances", IEEE TPAMI 36(6), 2014.
.. [4] D. W. Marquardt, "An algorithm for least-squares estimation of
   nonlinear parameters", J. SIAM 11(2), 1963.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from algorithms.normals._common import Block, default_workers
from algorithms.normals._params import CHUNK_PIXELS, INLIER_THRESHOLD, MAX_ITER, WORKERS, SolverParams, param
from algorithms.normals._registry import NormalResult, register
from algorithms.lights import LightModel, NearFieldLights
from algorithms.normals._robust_common import BlockOut, PixelLights, solve_blocks
from algorithms.normals.robust import robust_fit
from algorithms.stack import ImageStack

#: default lobe exponents of the ``n.h`` dictionary
DEFAULT_EXPONENTS = (4.0, 16.0, 64.0, 256.0)

#: pixels per block (the (1 + m, k, n) basis planes of a block stay a few tens of MB)
GLOSS_BLOCK = 1 << 13

#: a pixel whose last accepted step moved its normal by less than this (radians) has converged
STABLE_STEP = 1.7e-4

#: projected coordinate-descent sweeps per coefficient update (warm-started: few are needed)
NNLS_SWEEPS = 6

#: Levenberg-Marquardt damping of ``gloss``: start, growth after a rejected step, shrink after an accepted one
DAMPING = (1e-3, 10.0, 0.3)

#: Tikhonov weight of the lobe coefficients, relative to the diffuse basis' energy
RIDGE = 1e-6


def lobe_terms(exponents, cosine_exponents=(), ambient: bool = False) -> np.ndarray:
    """``(a, 2)`` float64 ``(p, c)`` of the basis functions ``(n.h)^p (n.u)^c``: the diffuse ``(0, 1)`` first.

    Then one lobe ``(p, 0)`` per exponent and one ``(p, 1)`` per cosine
    exponent (a lobe of the BRDF times the cosine factor); with ``ambient``
    last a constant ``(0, 0)``: an offset added to every observation, lit or
    not (ambient light, a sensor's black level).
    """
    terms = [(0.0, 1.0)] + [(float(p), 0.0) for p in exponents] + [(float(p), 1.0) for p in cosine_exponents]
    return np.array(terms + [(0.0, 0.0)] * bool(ambient))


@dataclass(frozen=True)
class GlossParams(SolverParams):
    """Parameters of ``gloss`` (sum-of-lobes reflectance fit)."""

    exponents: tuple[float, ...] = param(
        DEFAULT_EXPONENTS, "Exponents ``p`` of the lobe dictionary ``(n.h)^p`` (4: a lobe about 60 deg wide, "
                           "256: about 6 deg; microfacet roughness about 0.7 to 0.09).", ge=1, le=4096, max_len=8)
    cosine_exponents: tuple[float, ...] | None = param(
        None, "Exponents of extra lobes ``(n.h)^p (n.u)``, a BRDF lobe seen through the irradiance cosine "
              "(Phong-like and some measured BRDFs; microfacet models cancel it). With them the reflectance is "
              "a bivariate function of ``(n.h, n.u)``; each doubles the cost of a plain lobe. None: no such lobes.",
        ge=1, le=4096, max_len=8)
    max_iter: int = MAX_ITER(20, "Levenberg-Marquardt iterations per pixel (a pixel stops earlier once its "
                                 "accepted step is below 0.01 deg).")
    shadow_threshold: float = param(0.05, "Observations darker than this fraction of the pixel's RMS intensity "
                                          "are shadows and never enter the fit.", ge=0, lt=1)
    outlier_band: float = param(
        0.25, "From the third iteration on, observations whose residual exceeds this fraction of the pixel's "
              "RMS intensity leave the fit (cast shadows, inter-reflections, glints sharper than the "
              "dictionary); 0 keeps all.", ge=0, le=10)
    saturation: float | None = param(
        None, "Observations at or above this level (intensity units of the frames) are clipped by the sensor and "
              "never enter the fit. None: the stack's maximum when at least 0.01 % of the observations reach it "
              "(a clipping plateau), else no clipping.", gt=0)
    inlier_threshold: float = INLIER_THRESHOLD()
    chunk_pixels: int = CHUNK_PIXELS(GLOSS_BLOCK)
    workers: int | None = WORKERS()

    def terms(self) -> np.ndarray:
        """The ``(p, c)`` basis of this dictionary (:func:`lobe_terms`)."""
        return lobe_terms(self.exponents, self.cosine_exponents or ())


@register("gloss", params=GlossParams)
def solve_gloss(stack: ImageStack, p: GlossParams) -> NormalResult:
    """Normals with a fitted non-Lambertian (sum-of-lobes) reflectance per pixel.

    Grey or colour stack (colour averaged to grey); distant lights or
    near-field lights (each pixel uses its own light vectors). The camera is
    orthographic (view ``+z``), as everywhere in Relief.

    Returns
    -------
    NormalResult
        ``albedo`` = the diffuse albedo ``rho``; ``confidence`` = the fraction
        of all observations (shadows count as unexplained) that the model
        explains within ``inlier_threshold``; ``residual`` = RMS residual of
        the fitted observations (intensity units); ``stats`` hold the
        iterations, ``converged_fraction``, ``specular_fraction`` (the
        mean share of the fitted intensity that the lobes carry) and
        ``fitted_fraction``: the pixels with enough usable observations
        for the lobes (2 per unknown: 14 with the default dictionary); the
        others keep the ``robust`` normal (a 4-light rig never fits lobes).
    """
    nw = default_workers(p.workers)
    sat = clip_level(stack) if p.saturation is None else p.saturation
    opts = dict(terms=p.terms(), max_iter=p.max_iter, outlier_band=p.outlier_band, saturation=sat,
                shadow_threshold=p.shadow_threshold, inlier_threshold=p.inlier_threshold)
    shares: list[np.ndarray] = []

    def kernel(blk: Block, lights: PixelLights) -> BlockOut:
        out, share, fitted = gloss_block(blk.intensities, lights, RefitLights.of(stack.lights, blk.index, stack.shape),
                                         **opts)
        shares.append((share, fitted))
        return out

    res, summary = solve_blocks(stack, kernel, chunk_pixels=p.chunk_pixels, workers=nw)
    share = np.concatenate([a for a, _ in shares]) if shares else np.zeros(0)
    fitted = np.concatenate([b for _, b in shares]) if shares else np.zeros(0, bool)
    res.stats.update(method="gloss", params={**p.as_dict(), "workers": nw}, light_model=stack.lights.kind,
                     saturation=None if not np.isfinite(sat) else float(sat),
                     specular_fraction=float(share.mean()) if share.size else 0.0,
                     fitted_fraction=float(fitted.mean()) if fitted.size else 0.0, **summary)
    return res


#: fewest observations at the stack's maximum, as a fraction of all, that make it a clipping plateau
PLATEAU_FRACTION = 1e-4


def clip_level(stack: ImageStack) -> float:
    """The sensor's clipping level seen in ``stack`` (grey, masked), or ``inf`` when nothing clipped.

    The maximum over the solved pixels counts as the clip level when at
    least :data:`PLATEAU_FRACTION` of the observations (and at least one per
    frame) sit within 1e-5 (relative) of it: unclipped data has one brightest
    value, a saturated sensor a plateau of them.
    """
    grey = stack.grey()
    obs = grey[:, stack.mask] if stack.mask is not None else grey.reshape(stack.k, -1)
    if obs.size == 0:
        return float("inf")
    top = float(obs.max())
    if top <= 0:
        return float("inf")
    level, need = np.float32(top * (1 - 1e-5)), max(stack.k, PLATEAU_FRACTION * obs.size)
    at_top = 0
    for frame in obs:  # frame by frame: no stack-sized temporary, and a plateau is seen after a frame or two
        at_top += int(np.count_nonzero(frame >= level))
        if at_top >= need:
            return top * (1 - 1e-5)
    return float("inf")


def robust_start(i: np.ndarray, lights: PixelLights, shadow_threshold: float):
    """The ``robust`` solver's fit of a block: ``s (n,)`` RMS intensities (1 where dark), ``g (3, n)``, ``valid (n,)``."""
    k = i.shape[0]
    s = np.sqrt(np.einsum("kn,kn->n", i, i) / np.float32(k))
    valid = s > 0
    s = np.where(valid, s, np.float32(1)).astype(np.float32)
    g = np.ascontiguousarray(robust_fit(i, lights, shadow_threshold=shadow_threshold)[0].T)
    valid &= np.einsum("cn,cn->n", g, g) > 0
    return s, g, valid


#: a pixel's constant (ambient) term is fitted only where its usable light directions tell it from the diffuse
#: term: the smallest eigenvalue of their covariance (unit directions) is at least this. Lights at one elevation
#: (a ring) see ``n.u_j`` vary only by azimuth, so a constant trades against the albedo times ``n_z`` and the slope
#: comes loose (print-checker@ring24 1.6 -> 3.1 deg with it); the zoo's ``distant24`` / ``distant50`` have 0.016,
#: ``ring24``, ``quad4`` and ``scanner4`` 0.0000; clipping the brightest observations narrows a pixel's spread
AMBIENT_SPREAD = 0.005


#: a pixel needs this many usable observations per unknown (normal 2 + coefficients) for the lobe fit
OBSERVATIONS_PER_UNKNOWN = 2


class RefitLights:
    """The lights of the pixels a refit sees: one shared ``(k, 3)`` light matrix (distant), or the near-field
    LEDs with the part-plane coordinates of each pixel (the kernel builds the pixel's light vectors itself).

    Build with :meth:`of`; :meth:`take` selects pixels.
    """

    def __init__(self, matrix: np.ndarray | None = None, near: NearFieldLights | None = None,
                 x_mm: np.ndarray | None = None, y_mm: np.ndarray | None = None):
        self.matrix, self.near, self.x_mm, self.y_mm = matrix, near, x_mm, y_mm

    @classmethod
    def of(cls, lights: LightModel, index: np.ndarray, shape: tuple[int, int]) -> "RefitLights":
        """The lights of the pixels at flat ``index`` of an ``(h, w)`` frame (x right, y up, mm on the part)."""
        if lights.is_distant:
            return cls(matrix=np.ascontiguousarray(lights.matrix(), np.float32))
        h, w = shape
        rows, cols = np.divmod(np.asarray(index, np.int64), w)
        return cls(near=lights, x_mm=(cols - (w - 1) / 2.0) * lights.pixel_size_mm,
                   y_mm=((h - 1) / 2.0 - rows) * lights.pixel_size_mm)

    def take(self, keep: np.ndarray) -> "RefitLights":
        """The lights of the pixels ``keep`` (index array) of these."""
        if self.near is None:
            return self
        return RefitLights(near=self.near, x_mm=self.x_mm[keep], y_mm=self.y_mm[keep])


def refine(
    i: np.ndarray,
    s: np.ndarray,
    g0: np.ndarray,
    valid: np.ndarray,
    lights: RefitLights,
    *,
    terms: np.ndarray,
    max_iter: int,
    shadow_threshold: float,
    outlier_band: float,
    saturation: float,
    inlier_threshold: float,
    tol: float = STABLE_STEP,
    damping: tuple[float, float, float] = DAMPING,
    exact: bool = False,
    misfit: float = 0.0,
    outcome: np.ndarray | None = None,
    share: bool = True,
) -> tuple[BlockOut, np.ndarray, np.ndarray]:
    """The sum-of-lobes fit of intensities ``i (k, n)`` (RMS ``s``) from scaled normals ``g0 (3, n)``.

    Per pixel (the compiled kernel of :mod:`algorithms.normals._refit_kernel`,
    one loop over the pixels): observations below ``shadow_threshold`` x RMS
    or at ``saturation`` never enter the fit; the coefficients of the basis
    ``terms`` (:func:`lobe_terms`) are a non-negative least squares at each
    normal (``exact``: Lawson-Hanson's active set; else one solve on the
    support and :data:`NNLS_SWEEPS` coordinate-descent sweeps, with one
    more evaluation at the end); the normal takes Levenberg-Marquardt steps
    (variable projection) with ``damping = (start, grow, shrink)``, accepted
    where the weighted residual falls; from the third iteration on,
    observations off the model by more than ``outlier_band`` x RMS leave the
    fit; a pixel stops when its step is below ``tol`` (radians; accepted
    steps only unless ``exact``), its damping saturates (1e7) or after
    ``max_iter`` iterations. A constant (ambient) term in ``terms`` is
    fitted only where the pixel's usable light directions spread by
    :data:`AMBIENT_SPREAD` and it has the observations for it.

    ``misfit > 0`` (``auto``) turns on the **censored-lobe rule**: a fitted
    pixel whose kept residuals' RMS exceeds ``misfit`` (fraction of its RMS)
    and that has a clipped observation more than ``outlier_band`` above the
    fitted model (a clipped lobe the isotropic dictionary does not reach:
    brushed foil's anisotropic lobe) gets a Lambertian normal instead:
    where its excess over the start ``g0`` is spread around the optical
    axis more evenly than the broadest lobe of the dictionary at the start's
    normal could be (``E1 < E1_iso``, :func:`~algorithms.normals._refit_kernel._excess_spread`),
    the plain least-squares fit of every observation (the anisotropic lobe's
    excess, on opposite sides of the ring, cancels in it), else ``g0``;
    it is scored as a Lambertian fit and not counted as ``fitted``. An
    ``outcome (n,)`` int8 array, if given, receives each pixel's
    :data:`~algorithms.normals._refit_kernel.KEPT` / ``FITTED`` / ``CENSORED``.
    Without ``share`` the lobe share is not computed (0: it costs a basis
    evaluation over every observation).

    Pixels with fewer usable observations than :data:`OBSERVATIONS_PER_UNKNOWN`
    x the unknowns (2 for the normal + one per basis function: 14 for the
    default dictionary) cannot support the lobes: they keep ``g0``, scored as
    a Lambertian fit. Returns the :class:`BlockOut` (``valid`` pixels only;
    others zero), the per-pixel lobe share of the fitted intensity and
    ``fitted (n,)`` (the pixels the lobe model was fitted to).

    Raises
    ------
    ValueError
        Inconsistent shapes of ``i``, ``s``, ``g0``, ``valid``, ``terms``, ``outcome`` or the lights.
    """
    from algorithms.normals import _refit_kernel as kernel

    i = np.ascontiguousarray(i, np.float32)
    k, npx = i.shape
    terms = np.asarray(terms, np.float64)
    if terms.ndim != 2 or terms.shape[1] != 2 or terms.shape[0] < 1 or (terms[0] != (0, 1)).any():
        raise ValueError(f"terms must be an (a, 2) basis with the diffuse (0, 1) term first, got {terms.tolist()}")
    if np.shape(s) != (npx,) or np.shape(g0) != (3, npx) or np.shape(valid) != (npx,):
        raise ValueError(f"s {np.shape(s)}, g0 {np.shape(g0)}, valid {np.shape(valid)} do not fit {npx} pixels")
    if outcome is not None and (outcome.shape != (npx,) or outcome.dtype != np.int8 or not outcome.flags.c_contiguous):
        raise ValueError(f"outcome must be a contiguous ({npx},) int8 array, got {outcome.dtype} {outcome.shape}")
    lobes = terms[(terms[:, 0] > 0) & (terms[:, 1] == 0), 0]  # the plain lobes; the broadest spreads the least
    opts = np.array([max_iter, shadow_threshold, outlier_band, saturation, inlier_threshold, tol, *damping,
                     bool(exact), NNLS_SWEEPS, RIDGE, AMBIENT_SPREAD, OBSERVATIONS_PER_UNKNOWN,
                     misfit if lobes.size else 0.0, lobes.min() if lobes.size else 1.0, bool(share)], np.float64)
    ambient = int(bool((terms == 0).all(axis=1).any()))
    g = np.empty((npx, 3), np.float32)
    conf, resid = np.empty(npx, np.float32), np.empty(npx, np.float32)
    iters, conv = np.empty(npx, np.int32), np.empty(npx, bool)
    lobe_share, code = np.empty(npx), np.empty(npx, np.int8) if outcome is None else outcome
    args = (i, np.ascontiguousarray(s, np.float32), np.ascontiguousarray(g0, np.float32),
            np.ascontiguousarray(valid, bool))
    basis = (np.ascontiguousarray(terms[:, 0]), np.ascontiguousarray(terms[:, 1]), *kernel.integer_powers(terms[:, 0]),
             ambient, opts, g, conf, resid, iters, conv, lobe_share, code)
    none2, none1 = np.zeros((0, 3)), np.zeros(0)
    if lights.near is None:
        if lights.matrix.shape != (k, 3):
            raise ValueError(f"light matrix {lights.matrix.shape} for {k} observations")
        geometry = (np.ascontiguousarray(lights.matrix, np.float32), none2, none1, none1, none2, none1, none1, 0.0)
    else:
        near = lights.near
        if near.k != k or lights.x_mm.shape != (npx,) or lights.y_mm.shape != (npx,):
            raise ValueError(f"{near.k} LEDs and {lights.x_mm.shape} pixel coordinates for {k} x {npx} intensities")
        f64 = lambda v: np.ascontiguousarray(v, np.float64)  # noqa: E731 (one type per argument: one compilation)
        geometry = (np.zeros((0, 3), np.float32), f64(near.positions_mm),
                    f64(near.intensities * near.working_distance_mm ** 2), f64(near.mu), f64(near.axes),
                    f64(lights.x_mm), f64(lights.y_mm), float(near.working_distance_mm))
    kernel.refit_block(*args, *geometry, *basis)
    return BlockOut(g, conf, resid, iters, conv), lobe_share, code == kernel.FITTED


def warm_up_refit() -> None:
    """Compile or load the refit kernels (distant and near-field, with and without an ambient term) on 2 pixels."""
    from algorithms.lights import ring_positions

    rng = np.random.default_rng(0)
    k = 24
    i = rng.uniform(0.2, 1.0, (k, 2)).astype(np.float32)
    s = np.sqrt(np.mean(i * i, axis=0)).astype(np.float32)
    g0 = np.float32([[0.1, 0.0], [0.0, 0.1], [1.0, 1.0]])
    near = NearFieldLights(ring_positions(k, 60.0, 80.0), 100.0, 0.05)
    for lights in (RefitLights(matrix=rng.normal(0, 0.5, (k, 3)).astype(np.float32) + np.float32([0, 0, 1])),
                   RefitLights.of(near, np.array([0, 1]), (4, 4))):
        for terms, exact in ((lobe_terms(DEFAULT_EXPONENTS), False), (lobe_terms(DEFAULT_EXPONENTS, ambient=True), True)):
            refine(i, s, g0, np.ones(2, bool), lights, terms=terms, max_iter=2, shadow_threshold=0.05, outlier_band=0.25,
                   saturation=np.inf, inlier_threshold=0.1, exact=exact)


def gloss_block(i: np.ndarray, lights: PixelLights, refit_lights: RefitLights,
                **opts) -> tuple[BlockOut, np.ndarray, np.ndarray]:
    """One block: robust start (``lights``), then :func:`refine` (``refit_lights``: the same lights); the
    :class:`BlockOut`, lobe share and ``fitted`` of valid pixels."""
    s, g, valid = robust_start(i, lights, opts["shadow_threshold"])
    out, share, fitted = refine(i, s, g, valid, refit_lights, **opts)
    return out, share[valid], fitted[valid]
