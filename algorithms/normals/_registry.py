"""The solver registry and the common result type."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from algorithms.errors import StackError
from algorithms.stack import ImageStack


@dataclass
class NormalResult:
    """What every normal solver returns.

    Attributes
    ----------
    normals : (h, w, 3) float32
        Unit surface normals (x right, y up, z towards the camera); zero
        outside the solved mask.
    albedo : (h, w) float32
        Diffuse albedo (relative to the light model's intensity scale); zero
        outside the mask.
    confidence : (h, w) float32
        In [0, 1]: the fraction of observations the solver trusted (inlier
        fraction) or a residual-based score; zero outside the mask.
    residual : (h, w) float32 or None
        RMS residual of the fit in intensity units.
    stats : dict
        Method name, parameters, iterations, convergence, timings (seconds).
    """

    normals: np.ndarray
    albedo: np.ndarray
    confidence: np.ndarray
    residual: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


class Solver(Protocol):
    def __call__(self, stack: ImageStack, **params) -> NormalResult: ...


_SOLVERS: dict[str, Solver] = {}


def register(name: str) -> Callable[[Solver], Solver]:
    """Decorator: register ``fn`` as the solver called ``name``."""

    def deco(fn: Solver) -> Solver:
        if name in _SOLVERS:
            raise ValueError(f"solver {name!r} registered twice")
        _SOLVERS[name] = fn
        return fn

    return deco


def available() -> list[str]:
    """Names of the registered solvers, sorted."""
    return sorted(_SOLVERS)


def get_solver(name: str) -> Solver:
    try:
        return _SOLVERS[name]
    except KeyError:
        raise ValueError(f"unknown normal method {name!r}; available: {', '.join(available())}") from None


def solve(stack: ImageStack, method: str = "l2", **params) -> NormalResult:
    """Run solver ``method`` on ``stack``; ``stats['timings']['solve']`` is its time in s."""
    fn = get_solver(method)
    if stack.lights is None:
        raise StackError("the stack has no light model (add lights.txt, a profile, or calibrate)")
    t0 = time.perf_counter()
    res = fn(stack, **params)
    res.stats.setdefault("method", method)
    res.stats.setdefault("timings", {})["solve"] = time.perf_counter() - t0
    return res
