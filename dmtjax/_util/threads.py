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
1.5M, 21.6 against 15-15.7 ms. Fewer than ``PARALLEL`` rows in a call run in the calling
thread: one Gauss-Seidel class of the EPI (50k rows, 0.9 ms) gained nothing on two
threads, while :func:`in_turn`, one wake-up for all the classes and steps between two
records, took a Gauss-Seidel step there from 1.8 ms on one thread to 1.4-1.65 ms. SOR's
omega, set between two phases of the same call (a phase without ranges), put its 100 steps
there in 11 calls instead of 61: 5% less time (in-process A/B, nine runs each).

Tried and left: numba's OpenMP layer (its threads spin between calls) halved the EPI step
on an idle machine but was 5-10x slower than one thread whenever other processes kept
the cores busy; helpers that spin a millisecond (yielding) before they sleep matched the
pool on the EPI and lost 15% on MNI152 (their GIL hand-offs).
"""

from __future__ import annotations

import concurrent.futures
import itertools
import os
import sys
import threading
import time

import numpy as np

ROWS = 1 << 13
CPUS = os.cpu_count() or 1  # (read once: 60 us a call on the development VM)
PARALLEL = 1 << 16  # fewer rows run in the calling thread alone
_pools = {}
_lock = threading.Lock()


def pool(name: str, workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """The module-wide thread pool ``name`` of ``workers`` threads (made on first use;
    made anew in a forked process, where the parent's threads are gone and a task handed
    to its pool would never run)."""
    with _lock:
        if name not in _pools:
            _pools[name] = concurrent.futures.ThreadPoolExecutor(workers)
        return _pools[name]


#: Set in a process forked from one whose JAX runtime had started (its threads are gone).
_forked_after_jax = False


def _forked() -> None:
    global _forked_after_jax
    _pools.clear()
    bridge = sys.modules.get("jax._src.xla_bridge")  # None: JAX not even imported
    _forked_after_jax = bridge is not None and bridge.backends_are_initialized()


def check_fork() -> None:
    """Raise where this process was forked after JAX had started: JAX's runtime threads do
    not survive a fork, and a smoothing call in the child would hang for ever."""
    if _forked_after_jax:
        raise RuntimeError(
            "this process was forked from one that had already run JAX (a dmtjax smoothing "
            "call, or any JAX computation), and JAX cannot run in a forked child: it would "
            "deadlock. Start worker processes with multiprocessing.get_context('spawn') "
            "(or 'forkserver'), or run JAX only in the workers.")


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forked)


def pieces(lo: int, hi: int) -> np.ndarray:
    """``[lo, hi)`` as ranges ``(m, 2)`` of ``ROWS`` rows (the last shorter). (The last
    rows in smaller ranges, so that the threads would end a phase together, made a
    Jacobi step on the EPI 10-15% slower: each range costs a hand-off of the GIL.)"""
    a = np.arange(lo, hi, ROWS) if hi > lo else np.array([lo])
    return np.stack([a, np.minimum(a + ROWS, hi)], axis=1)


def in_parallel(fn, ranges: np.ndarray, *args) -> list:
    """``fn(*args, a, b)`` over the row ranges ``ranges`` ``(m, 2)``, on all cores; the
    results in the ranges' order."""
    return in_turn([(fn, ranges, args)])[0]


_TODO = object()


def in_turn(phases: list) -> list:
    """Phases ``[(fn, ranges, args), ...]`` one after the other, each as
    :func:`in_parallel` (``fn(*args, a, b)`` over its ranges, on all cores), every range
    of a phase done before the next begins; per phase, its results in order. A phase with
    ``ranges`` None is ``fn(results, *args)``, called once by the calling thread (the
    others wait) with the results of the phases before it: a decision between two phases
    (SOR's omega from the quotient of the step before). A pool thread awake for one phase
    stays for the next ones (it waits out the others' last ranges, yielding), so that one
    wake-up serves all of them: the colour classes of a Gauss-Seidel step, or the steps
    between two records."""
    ranges = [None if r is None else r.tolist() for _, r, _ in phases]
    rows = sum(b - a for rs in ranges if rs is not None for a, b in rs)
    helpers = min(max((len(rs) for rs in ranges if rs is not None), default=0), CPUS) - 1
    out = [[_TODO] * (1 if rs is None else len(rs)) for rs in ranges]
    if helpers < 1 or rows < PARALLEL:
        for p, ((fn, _, args), rs) in enumerate(zip(phases, ranges)):
            out[p] = [fn(out[:p], *args)] if rs is None else [fn(*args, a, b) for a, b in rs]
        return out
    helping = pool("ranges", CPUS - 1)
    takes = [itertools.count().__next__ for _ in ranges]  # atomic: they run under the GIL
    errors = []

    def work(calling: bool):
        for p, ((fn, _, args), rs, take, res) in enumerate(zip(phases, ranges, takes, out)):
            if rs is None and calling:
                try:
                    res[0] = fn(out[:p], *args)
                except BaseException as e:
                    errors.append(e)
                    res[0] = None
            while rs is not None and (i := take()) < len(rs):
                try:
                    res[i] = fn(*args, *rs[i])
                except BaseException as e:  # re-raised in the calling thread
                    errors.append(e)
                    res[i] = None
            while any(r is _TODO for r in res):  # the others' last ranges of the phase
                time.sleep(0)
            if errors:
                return

    for _ in range(helpers):
        helping.submit(work, False)
    work(True)
    if errors:
        raise errors[0]
    return out
