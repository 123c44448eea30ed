"""Compiled kernels (numba, ``nogil``) over row ranges, on a thread pool."""

from __future__ import annotations

import concurrent.futures
import os
import threading

# Rows per task: a fixed split (not one per thread), so that sums over the pieces come out
# the same on every machine. Fewer rows than PARALLEL run in the calling thread: waking the
# pool's threads cost more than it saved at 1e5 rows on a loaded 2-core machine.
ROWS = 1 << 16
PARALLEL = 1 << 18
_pool = None
_lock = threading.Lock()


def in_parallel(fn, lo: int, hi: int, *args) -> list:
    """``fn(*args, a, b)`` over ``[lo, hi)`` in pieces of ``ROWS`` rows, on a thread pool
    for large ranges (the kernels release the GIL); their results in order."""
    global _pool
    bounds = list(range(lo, hi, ROWS)) + [hi]
    pieces = list(zip(bounds[:-1], bounds[1:])) or [(lo, hi)]
    if hi - lo < PARALLEL or (os.cpu_count() or 1) == 1:
        return [fn(*args, a, b) for a, b in pieces]
    with _lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(os.cpu_count())
    return list(_pool.map(lambda ab: fn(*args, *ab), pieces))
