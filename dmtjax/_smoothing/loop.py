"""The smoothing spine: one compiled loop that runs any solver and records its history.

:func:`dmtjax.relax` and :func:`dmtjax.optimize` both end here. The loop is compiled once
per solver, mesh size, dtype and recorded criteria (the mesh's arrays are inputs, not
constants), and runs on the device: ``record_every`` solver steps (an inner loop), then the
diagnostics of the history and the stopping test, until the test or ``max_steps`` ends it:
one ``lax.while_loop``. Under differentiation with no stopping test (``relax`` in
``jax.grad``) it is a ``lax.scan`` instead: gradients flow through the unrolled steps.
Where a solver has a compiled pass on the CPU (:mod:`dmtjax._smoothing.cpu`), :func:`iterate_host`
runs the same loop on the host instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import threading
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback
from jaxtyping import Array

from .._mesh import DualMesh


class Result(eqx.Module):
    """What a smoothing run (:func:`dmtjax.relax`, :func:`dmtjax.optimize`) returns.

    All arrays are JAX arrays, in the dtype the run computed in (that of the positions):
    float64 results stay float64 (take ``np.asarray`` of them, or enable JAX's x64, before
    computing with them in JAX, which would otherwise truncate them to float32).

    Fields:
        mesh: the smoothed :class:`DualMesh`.
        history: name -> ``(r,)`` array, one value per recorded step: ``step`` holds the
            step indices (0, ``record_every``, 2 ``record_every``, ..., and the last step);
            ``time`` the seconds since the loop started (NaN under differentiation); the
            recorded criteria; ``objective`` (for ``relax`` the energy, also under
            ``energy``), ``residual`` (the scale-free stationarity residual that ``tol``
            tests, see :func:`dmtjax.optimize`), ``gap`` (the Frank-Wolfe gap, in the
            objective's units) and ``step_size``, the same for every solver.
        steps: the number of steps taken.
        stop: why it stopped: ``"max_steps"`` or ``"converged"``.
        backend: where the steps ran (see ``backend=`` of :func:`dmtjax.relax`):
            ``"cpu"`` (the compiled host pass, :mod:`dmtjax._smoothing.cpu`), ``"xla"`` (JAX's
            compiled loop, :mod:`dmtjax._smoothing.loop`), or ``"none"`` for a mesh without
            vertices, where nothing runs.
        solver: the solver that ran, by its class name (``"SOR"``, ``"FISTA"``,
            ``"Relax"``, ...; ``optimize(solver="auto")`` chooses one).
    """

    mesh: DualMesh
    history: dict[str, Array]
    steps: int = eqx.field(static=True)
    stop: str = eqx.field(static=True, default="max_steps")
    backend: str = eqx.field(static=True, default="xla")
    solver: str = eqx.field(static=True, default="")

    def objective_as(self, name: str) -> Result:
        """This result with the history's objective also under ``name``."""
        return dataclasses.replace(self, history={**self.history,
                                                  name: self.history["objective"]})


def objective_as(name: str, callback):
    """``callback`` handed the objective also under ``name``, as the history holds it."""
    if callback is None:
        return None
    return lambda step, values: callback(step, {**values, name: values["objective"]})


#: The least length of the compiled loop's history arrays (see :func:`iterate`): every
#: run of up to this many records shares one compilation.
HISTORY_SLOTS = 64


def record_steps(max_steps: int, record_every: int) -> np.ndarray:
    """The steps at which the loop records: 0, every ``record_every``-th, and the last."""
    return np.unique(np.r_[np.arange(0, max_steps, record_every), max_steps])


def auto_record_every(max_steps: int, records: int = 10, apart: int = 20) -> int:
    """The default ``record_every``: about ``records`` records in a run of ``max_steps``,
    at least ``apart`` steps apart.

    A record evaluates the criteria, which costs about one relaxation step (the vector
    criterion's square roots, normals per ring; with an objective, its residual's
    projection and the gap, somewhat more): one every 20 steps keeps the history to a
    small part of a short run, ten in a long run to less."""
    return max(apart, math.ceil(max_steps / records))


class _Clock:
    """One run's host time and progress callback."""

    def __init__(self, callback):
        self.start = None
        self.callback = callback

    def now(self, values):
        """The seconds since the first record; hands ``values`` to the callback."""
        t = time.perf_counter()
        if self.start is None:
            self.start = t
        t = np.asarray(t - self.start, np.float32)
        if self.callback is not None:
            self.callback(int(values["step"]), {k: float(v) for k, v in values.items()}
                          | {"time": float(t)})
        return t


# The runs of the compiled loop in flight, by token. The loop is compiled once and calls
# the same host function in every run (from XLA's threads), so each run passes its own
# token, a traced argument: concurrent runs keep their callbacks and times apart, and a
# new callback compiles nothing.
_runs: dict[int, _Clock] = {}
_runs_lock = threading.Lock()


@contextlib.contextmanager
def _registered(callback):
    """A token for a new run's clock, released when the run ends."""
    with _runs_lock:
        token = next(i for i in itertools.count() if i not in _runs)
        _runs[token] = _Clock(callback)
    try:
        yield token
    finally:
        with _runs_lock:
            del _runs[token]


def _now(token, values):
    return _runs[int(token)].now(values)


def iterate(solver, problem, x0, *, max_steps: int, record_every: int, tol, diagnostics,
            callback=None, project_start: bool = False) -> tuple[Array, dict, int, str]:
    """Run ``solver`` from ``x0`` (with ``project_start``, from ``x0`` projected onto the
    feasible set) for at most ``max_steps`` steps.

    ``diagnostics(problem, x, state) -> dict`` of scalars is recorded every
    ``record_every`` steps (and at 0 and at the end), on the problem
    ``diagnostics.start(problem, x0)``; with ``tol`` not None, the run stops
    at the first record whose ``residual`` is ``<= tol``. ``callback(step, values)`` is
    called on the host at every record.

    Returns positions (mesh order), history (trimmed to the records made), steps, stop.
    """
    traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((problem, x0)))
    # tol an array, traced: a new tolerance compiles nothing.
    tol = None if tol is None else jnp.asarray(tol, jnp.result_type(x0))
    max_steps, record_every = int(max_steps), int(record_every)
    records = slots = len(record_steps(max_steps, record_every))
    if not traced or tol is not None:
        # The while loop: the step counts are inputs and the history has room for the next
        # power of two of records, at least HISTORY_SLOTS, so that runs of other lengths
        # compile nothing new (a few scalars per record: room costs next to nothing).
        slots = max(HISTORY_SLOTS, 1 << (slots - 1).bit_length())
        max_steps, record_every = jnp.asarray(max_steps), jnp.asarray(record_every)
        records = jnp.asarray(records)
    with _registered(callback) as token:
        out = _run(solver, problem, x0, max_steps, record_every, tol, diagnostics,
                   traced, jnp.asarray(token, jnp.int32), records, slots, project_start)
        if not traced:  # every callback of the run made before its token is released
            out = jax.block_until_ready(out)
    x, hist, k, done, r = out
    r = int(r)
    # Trimmed in NumPy where concrete (a JAX slice would compile per length).
    hist = {key: v[:r] if traced else jax.device_put(np.asarray(v)[:r])
            for key, v in hist.items()}
    stop = "converged" if bool(done) else "max_steps"
    return x, hist, int(k), stop


def iterate_host(run, values, *, max_steps: int, record_every: int, terminate,
                 callback=None) -> tuple[np.ndarray, dict, int, str]:
    """:func:`iterate`'s loop on the host, for a solver's CPU pass ``run``
    (:class:`dmtjax._smoothing.cpu.Pass`: steps compiled with numba, the state in NumPy in place):
    the same records at the same steps, the same stopping test and history, in a Python
    loop around the compiled steps; nothing is compiled by XLA. ``values(run) -> dict`` of
    the recorded scalars; ``terminate(values)`` whether to stop. Returns positions (mesh
    order) and history in NumPy, steps, stop."""
    clock = _Clock(callback)
    rows, k, done = [], 0, False
    for at in record_steps(max_steps, record_every):
        run.steps(int(at - k))
        k = int(at)
        row = {"step": np.int32(k), **values(run)}
        row["time"] = clock.now(row)
        rows.append(row)
        if terminate(row):
            done = True
            break
    hist = {key: np.array([r[key] for r in rows]) for key in rows[0]}
    return run.positions(), hist, k, "converged" if done else "max_steps"


def segment_length(steps: int) -> int:
    """The steps of one checkpointed segment of a differentiated run of ``steps`` steps:
    ``ceil(sqrt(steps))``, which makes the states kept (one per segment, and one
    segment's steps while its gradient is taken) about ``2 sqrt(steps)``, the least for
    one level of checkpoints."""
    return max(1, math.isqrt(max(steps - 1, 0)) + 1)


def checkpointed(steps, state, m: int, segment: int):
    """``steps(state, m)`` in segments of ``segment`` steps under ``jax.checkpoint``:
    reverse differentiation keeps the state at the start of each segment and recomputes
    a segment's steps from it when its gradient is taken (one more forward pass), instead
    of keeping every step's intermediates: O(m / segment + segment) states, not O(m).
    Where ``segment`` does not divide ``m``, the last segment's steps past ``m`` leave the
    state as it is (fewer than ``segment`` steps computed in vain): one copy of the step
    in the program, where a shorter last segment would be a second one to compile."""
    n = -(-m // segment)
    if m % segment == 0:
        one = jax.checkpoint(lambda s: steps(s, segment))
        return jax.lax.fori_loop(0, n, lambda _, s: one(s), state)

    def masked(i, s):
        def step(j, s):
            keep = i * segment + j < m
            return jax.tree.map(lambda a, b: jnp.where(keep, a, b), steps(s, 1), s)
        return jax.lax.fori_loop(0, segment, step, s)

    return jax.lax.fori_loop(0, n, jax.checkpoint(masked), state)


@eqx.filter_jit
def _run(solver, problem, x0, max_steps, record_every, tol, diagnostics, traced, token,
         records, slots, project_start):
    """The compiled loop; ``records`` the number of records (:func:`record_steps`),
    ``slots`` (static) the length of the history's arrays, at least ``records``;
    ``max_steps``, ``record_every`` and ``records`` Python ints (static) for the scan,
    arrays for the while loop."""
    if project_start:  # (kept apart: fused into its uses, it would be recomputed there)
        x0 = jax.lax.optimization_barrier(problem.project(x0))
    problem = diagnostics.start(problem, x0)
    state = solver.init(problem, x0)
    # The loop carries the state's arrays; the rest (optimistix' closure-converted
    # operators) is fixed, as in optimistix' own loop. The carry must keep its types: take
    # the dtypes a step returns (optimistix' states start with weakly typed scalars).
    dynamic, static = eqx.partition(state, eqx.is_array)
    out, _ = eqx.partition(eqx.filter_eval_shape(solver.step, problem, state),
                           lambda a: isinstance(a, jax.ShapeDtypeStruct))
    dynamic = jax.tree.map(lambda a, s: jnp.asarray(a, s.dtype), dynamic, out)

    def one_step(_, dynamic):
        new, _ = eqx.partition(solver.step(problem, eqx.combine(dynamic, static)), eqx.is_array)
        return new

    def positions(dynamic):
        return solver.positions(problem, eqx.combine(dynamic, static))

    def record(dynamic, k):
        state = eqx.combine(dynamic, static)
        # Materialised: fused into the criteria's gathers, XLA would recompute the last
        # step at each use (the vector criterion several times slower).
        x = jax.lax.optimization_barrier(solver.positions(problem, state))
        values = diagnostics(problem, x, state)
        values = {"step": jnp.asarray(k, jnp.int32), **values}
        if not traced:  # ordered: records reach the host in step order
            values["time"] = io_callback(_now, jax.ShapeDtypeStruct((), jnp.float32),
                                         token, values, ordered=True)
        else:
            values["time"] = jnp.full((), jnp.nan, jnp.float32)
        return values

    def steps(dynamic, m):
        return jax.lax.fori_loop(0, m, one_step, dynamic)

    state = dynamic  # from here on, "state" is the carried arrays
    if traced and tol is None:
        # Under differentiation, a fixed number of steps: scan over chunks of static
        # length (reverse-differentiable; a while loop is not), the steps in checkpointed
        # segments (see checkpointed) and the records recomputed from the states too.
        n_full, rest = divmod(max_steps, record_every)
        segment = segment_length(max_steps)

        def chunk(carry, _):
            state, k = carry
            state = checkpointed(steps, state, record_every, segment)
            return (state, k + record_every), jax.checkpoint(record)(state, k + record_every)

        first = record(state, 0)
        (state, k), hist = jax.lax.scan(chunk, (state, 0), None, length=n_full)
        hist = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, hist)
        if rest:
            state = checkpointed(steps, state, rest, segment)
            last = record(state, max_steps)
            hist = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), hist, last)
        # Python numbers (static outputs): known without the values, also under jax.jit.
        return positions(state), hist, max_steps, False, len(hist["step"])

    # One while loop whose body is traced once (the record at step 0 is its first pass,
    # with no steps): half the program to compile of a loop with a record before it.
    hist = jax.tree.map(lambda v: jnp.zeros((slots,), v.dtype),
                        jax.eval_shape(record, state, jnp.asarray(0)))

    def cond(carry):
        _, _, done, r, _ = carry
        return (r < records) & ~done

    def body(carry):
        state, k, _, r, hist = carry
        m = jnp.where(r == 0, 0, jnp.minimum(record_every, max_steps - k))
        state = steps(state, m)
        values = record(state, k + m)
        hist = jax.tree.map(lambda h, v: h.at[r].set(v), hist, values)
        done = solver.terminate(problem, eqx.combine(state, static), values, tol)
        return state, k + m, done, r + 1, hist

    state, k, done, r, hist = jax.lax.while_loop(
        cond, body, (state, jnp.asarray(0), jnp.asarray(False), jnp.asarray(0), hist))
    return positions(state), hist, k, done, r
