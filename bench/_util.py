"""Timing and memory helpers for benchmarks (never used by tests)."""

from __future__ import annotations

import gc
import statistics
import time
import tracemalloc
from typing import Callable


def measure(fn: Callable[[], object], *, repeat: int = 5, warmup: int = 1) -> dict:
    """Median/min wall time (s) of ``fn()`` and its peak traced allocation (bytes).

    numpy registers its buffers with ``tracemalloc``, so ``peak_bytes`` is the
    largest extra memory ``fn`` held at once (inputs allocated before the call
    are not counted).
    """
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        gc.collect()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return {"median_s": statistics.median(times), "min_s": min(times), "repeat": repeat, "peak_bytes": peak}
