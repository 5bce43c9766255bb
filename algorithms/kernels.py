"""Every compiled (numba) kernel of :mod:`algorithms`, made ready in one call.

The kernels are compiled on first use and kept in numba's cache (next to
their modules, or under ``NUMBA_CACHE_DIR``). :func:`warm_up` compiles
them (a fresh install or a changed kernel: tens of CPU-seconds) or loads
them from the cache (about a second with numba's import), so that no
inspection pays it: ``make kernels`` runs it before the tests and the
daemon, and the worker pool's fork server runs it before it forks the
workers (:mod:`server.warm_kernels`).
"""

from __future__ import annotations

import time

__all__ = ["warm_up"]


def warm_up() -> float:
    """Compile or load the solvers' and the foil detector's kernels now; returns the seconds it took."""
    from algorithms import _foil_evidence_kernel
    from algorithms.normals import warm_up as solvers

    t0 = time.perf_counter()
    solvers()
    _foil_evidence_kernel.warm_up()
    return time.perf_counter() - t0
