"""Compiled kernels (numba, ``nogil``) over row ranges, on all cores.

A kernel ``fn(*args, a, b)`` works on rows ``a:b`` (and returns partial sums, or
nothing). :func:`in_parallel` runs it over given row ranges, fixed ones
(:func:`pieces`, of ``ROWS`` rows) where it sums, so that sums over them come out the same
on every machine and thread count.

The calling thread takes ranges itself, one after the other, and so do the pool's threads
once they are awake: no range waits for a thread that is still asleep (a wake-up costs
about as much as a relaxation step on 1e5 rows). Fewer than ``PARALLEL`` rows in a call run
in the calling thread alone. :func:`in_turn` runs several phases (the colour classes of
Gauss-Seidel steps, the steps between two records) for one wake-up. The thread count is
the machine's (:data:`CPUS`; ``NUMBA_NUM_THREADS`` caps it).

Tried and left: numba's OpenMP layer (its threads spin between calls) was several times
slower than one thread whenever other processes kept the cores busy.
"""

from __future__ import annotations

import concurrent.futures
import os
import sys
import threading

import numpy as np

ROWS = 1 << 13


def _cpus() -> int:
    """The threads to use: ``NUMBA_NUM_THREADS`` where set (numba's own setting, so one
    variable caps both), else the cores this process may run on (its affinity mask, which
    containers, ``taskset`` and batch schedulers narrow), else ``os.cpu_count()``."""
    if os.environ.get("NUMBA_NUM_THREADS", "").strip():
        return max(1, int(os.environ["NUMBA_NUM_THREADS"]))
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


CPUS = _cpus()  # read once (a call costs tens of microseconds)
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
    Jacobi step slower: each range costs a hand-off.)"""
    a = np.arange(lo, hi, ROWS) if hi > lo else np.array([lo])
    return np.stack([a, np.minimum(a + ROWS, hi)], axis=1)


def read_only(a, dtype=None) -> np.ndarray:
    """``a`` as a C-contiguous read-only NumPy array (a view where it is one already): a
    kernel's input, so that it compiles one numba signature whether the caller's array is
    writable or not (arrays from JAX and the memoised surface are read-only) and
    whatever its layout."""
    a = np.ascontiguousarray(a, dtype)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def in_parallel(fn, ranges: np.ndarray, *args) -> list:
    """``fn(*args, a, b)`` over the row ranges ``ranges`` ``(m, 2)``, on all cores; the
    results in the ranges' order."""
    return in_turn([(fn, ranges, args)])[0]


class _Phase:
    """One phase's ranges, handed out one at a time under a lock, and an event set when the
    last of them is done (no reliance on the GIL, no spinning)."""

    def __init__(self, count: int):
        self._lock = threading.Lock()
        self._next, self._left = 0, count
        self.done = threading.Event()

    def take(self) -> int:
        with self._lock:
            self._next += 1
            return self._next - 1

    def finished(self) -> None:
        with self._lock:
            self._left -= 1
            last = self._left == 0
        if last:
            self.done.set()


def in_turn(phases: list) -> list:
    """Phases ``[(fn, ranges, args), ...]`` one after the other, each as
    :func:`in_parallel` (``fn(*args, a, b)`` over its ranges, on all cores), every range
    of a phase done before the next begins; per phase, its results in order. A phase with
    ``ranges`` None is ``fn(results, *args)``, called once by the calling thread (the
    others wait) with the results of the phases before it: a decision between two phases
    (SOR's omega from the quotient of the step before). A pool thread awake for one phase
    stays for the next ones (it waits for the phase's last range on an event), so that one
    wake-up serves all of them: the colour classes of a Gauss-Seidel step, or the steps
    between two records."""
    ranges = [None if r is None else r.tolist() for _, r, _ in phases]
    rows = sum(b - a for rs in ranges if rs is not None for a, b in rs)
    helpers = min(max((len(rs) for rs in ranges if rs is not None), default=0), CPUS) - 1
    out = [[None] * (1 if rs is None else len(rs)) for rs in ranges]
    if helpers < 1 or rows < PARALLEL:
        for p, ((fn, _, args), rs) in enumerate(zip(phases, ranges)):
            out[p] = [fn(out[:p], *args)] if rs is None else [fn(*args, a, b) for a, b in rs]
        return out
    helping = pool("ranges", CPUS - 1)
    state = [_Phase(1 if rs is None else len(rs)) for rs in ranges]
    errors = []

    def guarded(res, i, fn, *args):
        try:
            res[i] = fn(*args)
        except BaseException as e:  # re-raised in the calling thread
            errors.append(e)

    def work(calling: bool):
        for p, ((fn, _, args), rs, phase, res) in enumerate(zip(phases, ranges, state, out)):
            if rs is None and calling:
                guarded(res, 0, fn, out[:p], *args)
                phase.finished()
            while rs is not None and (i := phase.take()) < len(rs):
                guarded(res, i, fn, *args, *rs[i])
                phase.finished()
            phase.done.wait()
            if errors:
                return

    for _ in range(helpers):
        helping.submit(work, False)
    work(True)
    if errors:
        raise errors[0]
    return out
