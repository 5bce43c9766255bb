"""The worker pool's fork-server preload (:data:`server.workers.PRELOAD`); never imported by the daemon itself.

Importing it imports the pipeline and warms the compiled kernels (:mod:`server.warm_kernels`), the seconds
of work every worker then inherits, while a thread watches the daemon: the fork server only looks for
its parent's death in its own loop, which it enters after the preload, so a daemon killed during those
seconds left an orphan importing numpy and loading kernels on (2-4 s under load, 105 s when the kernels
were being compiled), holding the daemon's output pipe. The daemon is named by :data:`PARENT_ENV` (set
by :func:`server.workers._context` before the fork server starts), so a daemon that died before this
module was reached is seen too. The watch ends with the preload, so the fork server forks its workers
single-threaded.
"""

from __future__ import annotations

import os
import threading

#: seconds between two looks at the parent while the preload runs
POLL_S = 0.1
#: environment variable holding the pid of the process that started the fork server
PARENT_ENV = "RELIEF_FORK_PARENT"


def _watch(parent: int, done: threading.Event) -> None:
    while not done.wait(POLL_S):
        if os.getppid() != parent:
            os._exit(1)


def _preload() -> None:
    parent = int(os.environ.get(PARENT_ENV) or os.getppid())
    if os.getppid() != parent:
        os._exit(1)
    done = threading.Event()
    watch = threading.Thread(target=_watch, args=(parent, done), name="relief-preload-watch", daemon=True)
    watch.start()
    try:
        import algorithms.pipeline  # noqa: F401 - numpy, scipy, OpenCV, the solvers
        import server.warm_kernels  # noqa: F401 - the compiled kernels
        import server.workers  # noqa: F401
    finally:
        done.set()
        watch.join()


_preload()
