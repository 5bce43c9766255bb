"""Solver parameters from a request body, checked against each solver's signature.

``params`` in ``POST /v1/inspections`` and ``POST /v1/analyses`` is
``{method: {name: value}}``. :class:`algorithms.pipeline.Options` refuses
names a solver does not take; this module refuses *values* a job could not
run with, so they are a 422 before the job is accepted rather than a failed
job (or a stuck worker: ``workers=NaN`` passes ``workers < 1`` checks).
The rules come from the keyword-only parameters of
``algorithms.normals.get_solver(method)``, in one place for every solver:

- the annotation gives the type: ``int`` takes JSON integers only (not
  ``true``, not ``1e9`` or ``1.5``), ``float`` takes finite numbers,
  ``tuple[float, ...]`` a list of 1..16 finite numbers, ``... | None`` also
  ``null``; any other annotation cannot be set over the API;
- counts (``int``) are at least 1 and at most :data:`INT_LIMITS` (by name,
  ``workers`` at most the host's cores), else at most 1e6;
- numbers (``float``) are in [0, 1e6]: every solver threshold, tolerance
  and weight is non-negative;
- then the solver's own rules (``tol > 0``, ``rho > 1``, ``min_observations
  >= 3``, ...): the solver is run once with the parameters on a tiny
  synthetic stack (:func:`_dry_run`), and the ``ValueError`` it raises
  becomes the reason;
- ``min_observations`` is at most the stack's number of frames (more would
  leave every pixel unsolved).
"""

from __future__ import annotations

import inspect
import math
import os
import types
import typing

__all__ = ["INT_LIMITS", "check_solver_params"]

#: Upper bounds of integer parameters, by name: memory (pixels per block) and time.
INT_LIMITS = {
    "workers": max(1, os.cpu_count() or 1),
    "chunk_pixels": 1 << 22,
    "tile": 4096,
    "max_iter": 10_000,
    "min_observations": 1024,
}
_INT_DEFAULT_MAX = 1_000_000
_FLOAT_MAX = 1e6
_SEQ_MAX = 16


def check_solver_params(params: dict[str, dict], *, frames: int) -> dict[str, dict]:
    """Check every value of ``params`` against its solver's signature.

    Parameters
    ----------
    params : dict
        ``{method: {name: value}}`` with known methods and parameter names
        (checked first by :class:`algorithms.pipeline.Options`).
    frames : int
        Frames of the stack the job will solve (the profile's lights, or the
        uploaded frames).

    Returns
    -------
    dict
        The same parameters, JSON-safe (sequences as lists).

    Raises
    ------
    ValueError
        Naming ``params.<method>.<name>``, the value and what is allowed.
    """
    from algorithms.normals import get_solver

    out = {}
    for method, values in params.items():
        sig = inspect.signature(get_solver(method), eval_str=True)
        out[method] = {}
        for name, value in values.items():
            p = sig.parameters.get(name)
            if p is None:  # a **kwargs solver: the solver checks it
                out[method][name] = value
                continue
            out[method][name] = _check(f"params.{method}.{name}", name, p.annotation, value)
        need = out[method].get("min_observations")
        if isinstance(need, int) and need > frames:
            raise ValueError(f"params.{method}.min_observations: {need} is more than the stack's {frames} frames; "
                             "no pixel could be solved")
        _dry_run(method, out[method])
    return out


def _tiny_stack():
    """6 distant lights on a 4 x 4 patch of one tilted Lambertian plane (albedo 0.8)."""
    import numpy as np

    from algorithms.lights import DistantLights
    from algorithms.stack import ImageStack

    d = np.array([[0, 0, 1], [0.5, 0, 1], [0, 0.5, 1], [-0.5, 0, 1], [0, -0.5, 1], [0.4, 0.4, 1]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])
    shading = (0.8 * np.clip(d @ n, 0, None)).astype(np.float32)
    return ImageStack(np.broadcast_to(shading[:, None, None], (6, 4, 4)).copy(), DistantLights(d))


def _dry_run(method: str, params: dict) -> None:
    """Run ``method`` with ``params`` on :func:`_tiny_stack`; its ``ValueError`` -> ours, with the method named.

    Iteration counts run as 1 (their range is checked above), so a dry run
    takes milliseconds whatever ``max_iter`` says.
    """
    if not params:
        return
    from algorithms.normals import solve

    trial = {**params, **({"max_iter": 1} if "max_iter" in params else {})}
    try:
        solve(_tiny_stack(), method, **trial)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"params.{method}: {exc}") from None


def _check(where: str, name: str, annotation, value):
    base, optional = _unwrap(annotation)
    if value is None:
        if optional:
            return None
        raise ValueError(f"{where}: null is not allowed")
    if base is int:
        hi = INT_LIMITS.get(name, _INT_DEFAULT_MAX)
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= hi:
            raise ValueError(f"{where}: must be an integer from 1 to {hi}, got {value!r}")
        return value
    if base is float:
        return _number(where, value)
    if typing.get_origin(base) is tuple and typing.get_args(base)[1:] == (Ellipsis,) \
            and typing.get_args(base)[0] is float:
        if not isinstance(value, list) or not 1 <= len(value) <= _SEQ_MAX:
            raise ValueError(f"{where}: must be a list of 1 to {_SEQ_MAX} numbers, got {value!r}")
        return [_number(f"{where}[{i}]", v) for i, v in enumerate(value)]
    if base is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: must be true or false, got {value!r}")
        return value
    if base is str:
        if not isinstance(value, str) or len(value) > 200:
            raise ValueError(f"{where}: must be a string of at most 200 characters, got {value!r}")
        return value
    raise ValueError(f"{where}: cannot be set over the API")


def _number(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or not 0 <= value <= _FLOAT_MAX:
        raise ValueError(f"{where}: must be a finite number from 0 to {_FLOAT_MAX:g}, got {value!r}")
    return float(value)


def _unwrap(annotation) -> tuple[object, bool]:
    """``int | None`` -> ``(int, True)``; ``float`` -> ``(float, False)``."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = len(args) < len(typing.get_args(annotation))
        return (args[0] if len(args) == 1 else annotation), optional
    return annotation, False
