"""Compiled kernels (numba, ``nogil``) over row ranges, on all cores.

A kernel ``fn(*args, a, b)`` works on rows ``a:b`` (and returns partial sums, or
nothing). :func:`in_parallel` runs it over given row ranges, fixed ones
(:func:`pieces`, of ``ROWS`` rows) where it sums, so that sums over them come out the same
on every machine.

The calling thread takes ranges itself, one after the other, and so do the pool's threads
once they are awake: no range waits for a thread that is still asleep (waking one took
about 0.5 ms on the 2-core development VM, half a relaxation step on 1e5 rows; given a
fixed share, the second core saved nothing there). Measured idle on that VM, a Jacobi
step on the EPI's 1e5 vertices: 1.5 ms on one thread, 1.0-1.27 ms this way; on MNI152's
1.5M, 21.6 against 15-15.7 ms. Fewer than ``PARALLEL`` rows run in the calling thread:
a Gauss-Seidel class of the EPI (50k rows, 0.9 ms) gained nothing on two.

Tried and left: numba's OpenMP layer (its threads spin between calls) halved the EPI step
on an idle machine but was 5-10x slower than one thread whenever other processes kept
the cores busy; helpers that spin a millisecond (yielding) before they sleep matched the
pool on the EPI and lost 15% on MNI152 (their GIL hand-offs).
"""

from __future__ import annotations

import concurrent.futures
import itertools
import os
import threading

import numpy as np

ROWS = 1 << 13
PARALLEL = 1 << 16  # fewer rows run in the calling thread alone
_pool = None
_lock = threading.Lock()


def _forked() -> None:  # a fork keeps the calling thread only: a pool without threads
    global _pool
    _pool = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forked)


def pieces(lo: int, hi: int) -> np.ndarray:
    """``[lo, hi)`` as ranges ``(m, 2)`` of ``ROWS`` rows (the last shorter)."""
    a = np.arange(lo, hi, ROWS) if hi > lo else np.array([lo])
    return np.stack([a, np.minimum(a + ROWS, hi)], axis=1)


def in_parallel(fn, ranges: np.ndarray, *args) -> list:
    """``fn(*args, a, b)`` over the row ranges ``ranges`` ``(m, 2)``, on all cores; the
    results in the ranges' order."""
    global _pool
    rows = int((ranges[:, 1] - ranges[:, 0]).sum())
    ranges = ranges.tolist()
    helpers = min(len(ranges), os.cpu_count() or 1) - 1
    if helpers < 1 or rows < PARALLEL:
        return [fn(*args, a, b) for a, b in ranges]
    with _lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(os.cpu_count() - 1)
    out = [None] * len(ranges)
    take = itertools.count().__next__  # atomic: it runs under the GIL
    done = threading.Condition()
    state = {"mine": 0, "theirs": 0, "error": None}

    def work(helper: bool):
        while (p := take()) < len(ranges):
            try:
                out[p] = fn(*args, *ranges[p])
            except BaseException as e:  # re-raised in the calling thread
                state["error"] = e
            if not helper:
                state["mine"] += 1
                continue
            with done:
                state["theirs"] += 1
                done.notify()

    for _ in range(helpers):
        _pool.submit(work, True)
    work(False)
    with done:  # for the ranges that the helpers took; not for those still asleep
        done.wait_for(lambda: state["mine"] + state["theirs"] == len(ranges))
    if state["error"] is not None:
        raise state["error"]
    return out
