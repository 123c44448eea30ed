"""Compiled kernels (numba, ``nogil``) over row ranges, on all cores.

A kernel ``fn(*args, a, b)`` works on rows ``a:b`` (and returns partial sums, or
nothing). :func:`in_parallel` runs it over given row ranges, fixed ones
(:func:`pieces`, of ``ROWS`` rows) where it sums, so that sums over them come out the same
on every machine.

The calling thread takes ranges itself, one after the other, and so do the pool's threads
once they are awake: no range waits for a thread. Fewer than ``PARALLEL`` rows run in
the calling thread alone: waking a sleeping pool thread took about 0.5 ms on the 2-core
development VM, half a relaxation step on 1e5 rows, and the second core saved nothing
there. (numba's OpenMP layer, whose threads spin between calls, did halve that step on
an idle machine, but was 5-10x slower than one thread whenever other processes kept the
cores busy.)
"""

from __future__ import annotations

import collections
import itertools
import os
import threading
import time

import numpy as np

ROWS = 1 << 13
PARALLEL = 1 << 15  # fewer rows run in the calling thread alone
SPIN = 1e-3  # seconds a helper keeps looking for work (yielding its core) before it sleeps
_pool = None
_lock = threading.Lock()


class _Helpers:
    """Threads that run the jobs handed to them. Done with one, a helper looks for the
    next for ``SPIN`` seconds, yielding its core each time (``time.sleep(0)``), before it
    sleeps: a relaxation's steps follow each other within microseconds, and waking a
    sleeping thread took about 0.5 ms here."""

    def __init__(self, n: int):
        self.jobs = collections.deque()
        self.ready = threading.Condition()
        for _ in range(n):
            threading.Thread(target=self._loop, daemon=True).start()

    def submit(self, job) -> None:
        self.jobs.append(job)
        with self.ready:
            self.ready.notify()

    def _loop(self) -> None:
        while True:
            end = time.perf_counter() + SPIN
            while not self.jobs and time.perf_counter() < end:
                time.sleep(0)
            with self.ready:
                self.ready.wait_for(lambda: self.jobs)
                job = self.jobs.popleft()
            job()


def _forked() -> None:  # a fork keeps the calling thread only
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
            _pool = _Helpers(os.cpu_count() - 1)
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
        _pool.submit(lambda: work(True))
    work(False)
    with done:  # for the ranges that the helpers took; not for those still asleep
        done.wait_for(lambda: state["mine"] + state["theirs"] == len(ranges))
    if state["error"] is not None:
        raise state["error"]
    return out
