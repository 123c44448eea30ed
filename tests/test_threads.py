"""The row ranges and the thread pool of dmtjax._util.threads: every range once, results in
order, errors raised in the calling thread."""

import multiprocessing
import os
import threading
import time
import warnings

import numpy as np
import pytest

from dmtjax._util import threads as _threads


def test_pieces_tile_the_range():
    for lo, hi in [(0, 1), (3, 3), (0, _threads.ROWS), (5, 3 * _threads.ROWS + 7)]:
        p = _threads.pieces(lo, hi)
        assert p[0, 0] == lo and p[-1, 1] == hi
        assert (p[1:, 0] == p[:-1, 1]).all() and (np.diff(p, axis=1) <= _threads.ROWS).all()


def test_each_range_once_results_in_order():
    seen, lock = [], threading.Lock()

    def fn(scale, a, b):
        with lock:
            seen.append(a)
        return scale * a, b

    ranges = _threads.pieces(0, max(40 * _threads.ROWS, _threads.PARALLEL) + 3)
    out = _threads.in_parallel(fn, ranges, 2)
    assert out == [(2 * a, b) for a, b in ranges.tolist()]
    assert sorted(seen) == ranges[:, 0].tolist()


def test_an_error_in_a_range_is_raised():
    def fn(a, b):
        if a == 3 * _threads.ROWS:
            raise ValueError("range 3")
        return a

    with pytest.raises(ValueError, match="range 3"):
        _threads.in_parallel(fn, _threads.pieces(0, max(10 * _threads.ROWS, _threads.PARALLEL)))


def _sum_rows(a, b):
    return float(b - a)


def _child(q):
    fresh = not _threads._pools  # the parent's pools (threads gone) are not here
    ran = _threads.pool("test", 1).submit(_sum_rows, 0, 7).result(timeout=20)
    q.put((fresh, ran, sum(_threads.in_parallel(_sum_rows,
                                                _threads.pieces(0, 2 * _threads.PARALLEL)))))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork")
def test_a_forked_process_runs_without_the_parents_helpers():
    """The pools' threads do not survive a fork: the child makes its own, and a task
    handed to a pool the parent used runs."""
    _threads.in_parallel(_sum_rows, _threads.pieces(0, 2 * _threads.PARALLEL))
    _threads.pool("test", 1).submit(_sum_rows, 0, 1).result()
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(q,))
    with warnings.catch_warnings():  # JAX warns of fork in a threaded process
        warnings.simplefilter("ignore")
        p.start()
    p.join(60)
    assert p.exitcode == 0 and q.get(timeout=1) == (True, 7.0, 2 * _threads.PARALLEL)


def test_phases_in_turn():
    """Every range of a phase ends before any of the next phase starts; results per phase
    in order."""
    log, lock = [], threading.Lock()

    def fn(phase, a, b):
        with lock:
            log.append(("start", phase))
        total = sum(range(a, b))
        time.sleep(1e-3)  # (the GIL released: the threads interleave)
        with lock:
            log.append(("end", phase))
        return phase, a, total

    ranges = _threads.pieces(0, _threads.PARALLEL + 5)
    out = _threads.in_turn([(fn, ranges, (p,)) for p in range(4)])
    assert out == [[(p, a, sum(range(a, b))) for a, b in ranges.tolist()] for p in range(4)]
    last_end = {p: max(i for i, e in enumerate(log) if e == ("end", p)) for p in range(4)}
    first_start = {p: min(i for i, e in enumerate(log) if e == ("start", p)) for p in range(4)}
    assert all(last_end[p] < first_start[p + 1] for p in range(3))


def test_a_decision_between_phases():
    """A phase without ranges runs once, in the calling thread, after the phase before it
    and before the next, with the results so far."""
    box, calls = [1.0], []

    def fn(a, b):
        return box[0] * (b - a)

    def decide(results, factor):
        calls.append((threading.current_thread() is threading.main_thread(), len(results)))
        box[0] = factor * sum(results[-1])

    ranges = _threads.pieces(0, _threads.PARALLEL + 5)
    n = _threads.PARALLEL + 5.0
    out = _threads.in_turn([(fn, ranges, ()), (decide, None, (2.0,)), (fn, ranges, ())])
    assert calls == [(True, 1)] and out[1] == [None]
    assert sum(out[0]) == n and sum(out[2]) == 2 * n * n


_FORKED_RELAX = """
import os, warnings
import numpy as np, jax.numpy as jnp, dmtjax
g = np.indices((6, 6, 6)).astype(float)
mesh = dmtjax.extract_volume(1 - np.linalg.norm(g - 2.5, axis=0) / 2, t_in=0.0)
jnp.zeros(1).block_until_ready()  # JAX's runtime started in the parent
warnings.simplefilter("ignore")  # JAX warns of fork in a threaded process
pid = os.fork()
if pid == 0:
    try:
        dmtjax.relax(mesh, 1)
    except RuntimeError as e:
        os._exit(0 if "forked" in str(e) and "spawn" in str(e) else 2)
    os._exit(1)
_, status = os.waitpid(pid, 0)
raise SystemExit(os.waitstatus_to_exitcode(status))
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork")
def test_smoothing_in_a_child_forked_after_jax_raises():
    """JAX cannot run in a child forked after it started (it would hang): relax there
    raises at once, saying to use spawn."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FORKED_RELAX], timeout=120,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
