"""Normal solvers: one signature, one registry.

Every solver is ``fn(stack, **params) -> NormalResult`` and is registered by
name with :func:`register`, together with its parameter contract (a frozen
:class:`SolverParams` dataclass; see ``algorithms/normals/_params.py`` and
``docs/solvers.md``). Call :func:`solve` with a method name::

    from algorithms.normals import solve
    result = solve(stack, "l2", shadow_threshold=0.05)

:func:`get_params` gives a solver's contract (what the pipeline, the HTTP
API and the CLI validate against).

Importing this package imports every solver module, so the registry is full.
The compiled (numba) kernels are imported only when a solve needs them;
:func:`warm_up` compiles them (first run of a fresh install) or loads them
from numba's cache, so that a worker pays that before its first inspection.
"""

from __future__ import annotations

from algorithms.normals._params import ParamError, SolverParams, param
from algorithms.normals._registry import NormalResult, available, get_params, get_solver, register, solve

from algorithms.normals import l2  # noqa: E402,F401  (registers "l2")
from algorithms.normals import l1  # noqa: E402,F401  (registers "l1")
from algorithms.normals import sbl  # noqa: E402,F401  (registers "sbl")
from algorithms.normals import rpca  # noqa: E402,F401  (registers "rpca")
from algorithms.normals import robust  # noqa: E402,F401  (registers "robust")
from algorithms.normals import gloss  # noqa: E402,F401  (registers "gloss")
from algorithms.normals import auto  # noqa: E402,F401  (registers "auto")

__all__ = ["NormalResult", "ParamError", "SolverParams", "available", "get_params", "get_solver", "param", "register",
           "solve", "warm_up"]


def warm_up() -> float:
    """Compile or load the solvers' compiled kernels now; returns the seconds it took.

    The first call of a fresh install compiles them (about 10-40 s of CPU,
    docs/solvers.md) and writes numba's cache next to the modules (or under
    ``NUMBA_CACHE_DIR``); later processes load that cache (about 1-3 s with
    numba's import). Each kernel is run once on a tiny block, in both array
    layouts the solvers hand it (a contiguous block and a strided view of
    the stack), so no solve compiles anything afterwards.
    """
    import time

    import numpy as np

    from algorithms.normals.auto import auto_block
    from algorithms.normals.gloss import warm_up_refit
    from algorithms.normals.robust import robust_fit

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    lights = rng.normal(size=(6, 3)).astype(np.float32)
    lights[:, 2] = np.abs(lights[:, 2]) + 1
    block = np.abs(rng.normal(size=(6, 8))).astype(np.float32)
    for i in (block, block[:, ::2]):
        robust_fit(i, lights)
        auto_block(i, lights)
    warm_up_refit()
    return time.perf_counter() - t0
