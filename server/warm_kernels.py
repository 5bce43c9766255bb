"""Imported once by the worker pool's fork server (:data:`server.workers.PRELOAD`), never by the daemon itself.

Importing it runs :func:`algorithms.kernels.warm_up`: the solvers' and the foil detector's compiled (numba) kernels are loaded from
numba's cache, or compiled and cached on the first start of a fresh install, in the fork server, before it
forks the first worker. Every worker is a fork of that process, so it inherits the compiled code: no worker
imports numba or loads a kernel itself, and the first inspection after boot pays neither. The daemon's main
process never imports this module, so numba stays out of it (``import server.app`` does not import numba).

A kernel that cannot be compiled here is logged, not raised (an exception would stop the fork server, and
with it every worker): the first solve that needs it then compiles it, or reports why it cannot.
"""

from __future__ import annotations

import logging
import time

log = logging.getLogger("relief.workers")


def _warm() -> float | None:
    """Seconds :func:`algorithms.kernels.warm_up` took in this process, or None when it failed."""
    t0 = time.perf_counter()
    try:
        from algorithms.kernels import warm_up

        warm_up()
    except Exception as exc:  # noqa: BLE001 - see the module docstring
        log.warning("preparing the compiled kernels failed (the first solve that needs one compiles it): %s",
                    exc)
        return None
    return time.perf_counter() - t0


#: seconds the warm-up took in this process (None: it failed)
SECONDS = _warm()
