"""optimize: vertex positions minimising a criterion, every vertex kept in its simplex."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import criteria
from .._criteria import host as _kernels
from .._mesh import DualMesh
from .._util import threads as _threads
from .._util.x64 import x64_for
from . import buckets as bucket
from . import cpu as _host
from .loop import Result, auto_record_every, iterate, iterate_host, objective_as, record_steps
from .problem import MARGIN, PreparedMesh, _is_traced, prepare, to_device
from .projection import shrink
from .registry import resolve as _solver  # solver names: dmtjax.solvers.register
from .shard import ShardedMesh, run_sharded
from .solvers import AbstractSolver, Problem


def fastest(fn) -> str:
    """``solver="auto"``'s choice for the objective ``fn``: ``"sor"`` for the energy
    criterion (times a weight), whose exact minimiser it is and which it reaches in the
    fewest sweeps; ``"fista"`` for every other objective."""
    return "sor" if _host_term(fn) == "energy" else "fista"


def check_count(name: str, value, least: int = 0) -> int:
    """``value`` as an int ``>= least`` (0 or 1), else a ValueError naming ``name``: also for
    bools, strings, fractions, NaN and inf (which ``int`` refuses with other errors)."""
    try:
        ok = not isinstance(value, bool | np.bool_ | str) and int(value) == value >= least
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        kind = "non-negative" if least == 0 else "positive"
        raise ValueError(f"{name} must be a {kind} integer, got {value!r}")
    return int(value)


#: What ``relax`` records as its objective: the energy, which its steps descend.
RELAXED = criteria.get("energy")

#: Criteria where larger is smoother: minimising them would roughen the surface.
MAXIMISED = ("angle",)


def _criterion(criterion):
    if isinstance(criterion, str):
        if criterion in MAXIMISED:
            raise ValueError(f"criterion {criterion!r} is larger when smoother: optimize "
                             "minimises, so pass e.g. -dmtjax.criteria.term('angle')")
        try:
            return criterion, criteria.get(criterion)
        except TypeError as e:  # a criterion that needs arguments: data's t_iso
            raise ValueError(f"criterion {criterion!r} cannot be given by name: {e}; pass "
                             f"criteria.term({criterion!r}, ...) with its arguments") from None
    if callable(criterion):
        return "objective", criterion
    raise ValueError(f"criterion must be a name ({', '.join(criteria.names())}) or a "
                     f"callable (positions, mesh) -> scalar, got {criterion!r}")


def recorded_terms(record) -> tuple:
    """``record`` (criterion names) as ``((name, Term), ...)``, checked."""
    if isinstance(record, str):
        record = (record,)
    terms = []
    for name in record:
        if name == "data":
            raise ValueError("the 'data' criterion needs t_iso and cannot be recorded by "
                             "name; put criteria.term('data', t_iso=...) in the objective")
        terms.append((name, criteria.get(name)))
    return tuple(terms)


def residual_step(scale, most, xp=jnp):
    """The gradient step t of the stationarity residual: the mean simplex edge ``scale``
    over ``most``, the start's largest gradient coordinate (1 where that is 0). In NumPy
    with ``xp=np``."""
    return xp.where(most > 0, scale / xp.where(most > 0, most, 1), 1)


class Diagnostics(eqx.Module):
    """What the history records at ``x``: the criteria ``terms``; the objective's value,
    the stationarity residual, the Frank-Wolfe gap and the solver's step size.

    The residual is scale-free: ``max |x - P(x - t grad f(x))| / h``, h the mean simplex
    edge and ``t = h / max |grad f(x0)|`` fixed at the start x0 (:meth:`start`), a step
    that moves the start's fastest coordinate by h. So it is the largest move of a
    projected-gradient step, in units of the largest move the start's gradient asked for:
    the same when the mesh is scaled or the objective multiplied by a constant, and in
    every dtype; of order 1 at a start that is not stationary, 0 at a stationary one.
    (With the step 1, ``P(x - grad f(x))`` took the criterion's units for lengths: the
    ``vector`` criterion, whose gradients are O(1 / n), looked converged from the start.)"""

    terms: tuple

    def start(self, problem: Problem, x0) -> Problem:
        """``problem`` with the residual's step t from the start ``x0``."""
        most = jnp.max(jnp.abs(problem.value_and_grad(x0)[1]))
        step = residual_step(problem.scale, most).astype(x0.dtype)
        return eqx.tree_at(lambda p: p.step, problem, step)

    def __call__(self, problem: Problem, x, state) -> dict:
        out = {name: fn(x, problem.mesh) for name, fn in self.terms}
        f, g = problem.value_and_grad(x)
        out["objective"] = f
        out["residual"] = jnp.max(jnp.abs(x - problem.project(x - problem.step * g))) \
            / problem.scale
        # Frank-Wolfe gap: sum_i max over corners v of g_i . (x_i - v) >= f(x) - f*
        # (convex f); coordinate by coordinate (no (n, d+1, d) array of corners).
        gx = sum(g[:, c] * x[:, c] for c in range(x.shape[1]))
        out["gap"] = jnp.sum(gx - problem.prepared.min_dot(g))
        out["step_size"] = jnp.asarray(state.step_size, x.dtype)
        return out

    def start_on_host(self, run, weight, scale) -> float:
        """:meth:`start`'s step for a CPU pass ``run`` at its start, its objective
        ``weight`` times the energy (or its own criterion, :meth:`on_host`)."""
        return float(residual_step(scale, run.diagnostics(weight)[5], np))

    def on_host(self, run, weight, scale, step, device_mesh) -> dict:
        """The same values from a CPU pass ``run`` (:class:`dmtjax._smoothing.cpu.Pass`), its
        objective ``weight`` times the energy (relax, SOR) or its own criterion (FISTA's
        :class:`dmtjax._smoothing.cpu.Accelerated`), the residual's step ``step``:
        ``energy`` and ``vector`` from one compiled pass, ``area`` and ``bending`` from
        their kernels (:mod:`dmtjax._criteria.host`), other criteria from the compiled
        JAX criterion on ``device_mesh()``."""
        f, e, v, r, g, _ = run.diagnostics(weight, step)
        host = {"energy": e, "vector": v}
        dtype = run.x.dtype.type
        out = {}
        for name, fn in self.terms:
            kind, kernels = _host_term(fn), _kernels.terms(fn)
            if kind:
                out[name] = dtype(float(fn.weight) * host[kind])
            elif kernels:
                out[name] = dtype(run.value(kernels))
            else:
                out[name] = dtype(_criterion_value(fn, jnp.asarray(run.positions()),
                                                   device_mesh()))
        out.update(objective=dtype(f), residual=dtype(r / scale), gap=dtype(g),
                   step_size=run.step_size)
        return out


@eqx.filter_jit
def _criterion_value(fn, x, mesh):
    return fn(x, mesh)


def _host_term(fn) -> str | None:
    """``"energy"`` or ``"vector"`` where ``fn`` is that criterion (times a weight), which
    :meth:`dmtjax._smoothing.cpu.Pass.records` computes; else None."""
    if isinstance(fn, criteria.Term) and not fn.kwargs:
        return {criteria.energy: "energy", criteria.vector: "vector"}.get(fn.fn)
    return None


def optimize(
    mesh: DualMesh | PreparedMesh,
    criterion="energy",
    *,
    solver="auto",
    max_steps: int = 1000,
    tol: float | None = None,
    margin: float = MARGIN,
    record=("energy", "vector"),
    record_every: int | None = None,
    callback: Callable[[int, dict], None] | None = None,
    backend: str = "auto",
) -> Result:
    """Minimise a criterion over the vertex positions, each vertex kept in its simplex.

    The solver runs in one compiled loop on the device (see :mod:`dmtjax._smoothing.loop`): the
    stopping test and the history are evaluated inside it, every ``record_every`` steps.
    For the library's criteria and the solvers ``fista`` and ``pgd`` the loop
    runs on the mesh padded to a size class (:mod:`dmtjax._smoothing.buckets`), so that meshes of
    nearby sizes compile once; the result is that of the unpadded run (to the rounding
    of sums).

    Args:
        mesh: the dual mesh, or a :func:`dmtjax.prepare`-d one; its positions are the
            start (they must lie in the simplices shrunk by ``margin``; they are projected
            there first). Preparation and compilation are paid once per mesh and reused.
        criterion: a name (``"energy"``, ``"vector"``, ``"area"``, ``"laplacian"``,
            ``"bending"``, ...; see :mod:`dmtjax.criteria`) or any callable
            ``(positions, mesh) -> scalar``, such as ``criteria.term("energy") +
            0.1 * criteria.term("data", t_iso=0.5)``.
        solver: ``"auto"`` (the default: the fastest exact method for the objective,
            :func:`fastest`: ``"sor"`` for ``energy`` times a weight, ``"fista"``
            otherwise), ``"fista"`` (accelerated projected gradient), ``"pgd"``
            (projected gradient with Armijo backtracking, in the optimistix idiom),
            ``"lbfgs"`` (or ``"bfgs"``: optimistix' limited-memory BFGS on a softmax
            reparametrisation), ``"relax"`` (the thesis' relaxation, Jacobi as in
            :func:`dmtjax.relax`; ``dmtjax.solvers.Relax(schedule="gauss-seidel")`` for
            the colour-ordered one), ``"sor"`` (the Gauss-Seidel relaxation
            over-relaxed, omega chosen online: the fastest on ``energy``, and it minimises
            ``energy`` only), a name added by :func:`dmtjax.solvers.register`, or an
            instance of one of ``dmtjax.solvers``. ``Result.solver`` names the one that
            ran.
        max_steps: the most steps to take.
        tol: stop at the first record where the stationarity residual is at most
            ``tol``. The residual is relative, so ``tol`` means the same at every scale,
            criterion weight and dtype: ``max |x - P(x - t grad f(x))| / h`` with h the
            mean edge of the simplices and ``t = h / max |grad f(x0)|``, the step that
            moves the start's fastest coordinate by h: the projected-gradient step's
            largest move, in units of the largest move asked for at the start (of order 1
            there unless the start is stationary). The default (None): the larger of
            1e-10 (float64) or 1e-5 (float32) and 64 times the residual's rounding floor
            ``eps R / h``, R the largest absolute coordinate (positions are rounded to
            ``eps R``, and no solver's residual goes below some 30 times that floor;
            :func:`default_tol`). In float32 the floor is the larger wherever R exceeds
            about 1.3 h; in float64 it passes 1e-10 only at R beyond some 7000 h.
        margin: every barycentric coordinate stays ``>= margin`` (default 1e-3).
        record: names of criteria recorded, besides the objective.
        record_every: record (and test for convergence) every this many steps; the
            default (None) every 20 steps, or about 10 times in a longer ``max_steps``.
            ``1``: every step.
        callback: ``callback(step, values)``, called on the host at every record.
        backend: where the steps run: ``"auto"`` (default), the compiled CPU pass
            (``"cpu"``, :mod:`dmtjax._smoothing.cpu`) wherever it can run and JAX's default device
            is the CPU, else JAX's compiled loop (``"xla"``: any device, differentiation,
            sharding, every solver and criterion); ``"cpu"`` or ``"xla"`` force one
            (``"cpu"`` raises a ValueError where it cannot run: a traced run, a
            solver and objective without a pass (relax with the exact projection and
            sor have one on the energy, fista and pgd on ``energy``, ``area``,
            ``bending``, ``vector``, ``laplacian``, ``angle`` and weighted sums of
            them), a sharded mesh). ``Result.backend`` says
            which ran; the two agree bit for bit where their arithmetic is the same
            (relax and sor on orthoschemes), else to rounding (general simplices;
            fista, whose runs on these non-convex criteria drift apart as rounding
            grows over tens of steps).

    Returns:
        :class:`Result`, as :func:`dmtjax.relax`'s: ``.mesh`` and ``.history`` with, at
        the recorded steps ``history["step"]``, ``objective`` (also under the criterion's
        name), each recorded criterion, ``residual`` (the stationarity residual that
        ``tol`` tests), ``gap`` (the Frank-Wolfe gap, in the objective's units: an upper
        bound on objective - optimum when the criterion is convex, as ``energy``,
        ``laplacian`` and ``data`` are; divide by the objective for a relative one),
        ``step_size`` and ``time`` (seconds since the loop started, the history's
        evaluations included, compilation not); ``.stop`` is ``"converged"`` or
        ``"max_steps"``. Differentiable: under ``jax.grad`` the gradient with respect to
        criterion weights, iso-values, input points and densities
        (``mesh.with_points``) comes from the implicit function theorem on the optimum's
        face: one conjugate-gradient solve with the criterion's Hessian restricted to the
        coordinates off the active facets (:func:`_implicit_vjp`), compiled once per
        mesh size and criterion. A RuntimeWarning where the run stopped at
        ``max_steps`` without converging (the gradient then holds only approximately),
        or where that solve did not reach its tolerance.
    """
    name, fn = _criterion(criterion)
    solver = _solver(fastest(fn) if isinstance(solver, str) and solver == "auto" else solver)
    terms = recorded_terms(record)
    max_steps = check_count("max_steps", max_steps)
    if tol is not None and not float(tol) >= 0:
        raise ValueError(f"tol must be a non-negative number or None, got {tol}")
    every = auto_record_every(max_steps) if record_every is None else record_every
    # A recorded criterion that is the objective is the objective's record, not a second
    # evaluation.
    terms = tuple((r, t) for r, t in terms if r != name)
    job = Job(fn, solver, max_steps, tol, margin, terms, every, objective_as(name, callback),
              backend)
    base = mesh.mesh if isinstance(mesh, PreparedMesh) else mesh
    if _is_traced((fn, base)):
        return _implicit(mesh, job, name)
    return run(mesh, job).objective_as(name)


#: The backends of a run (``backend=`` of :func:`dmtjax.relax` and :func:`dmtjax.optimize`),
#: chosen by :func:`plan`.
BACKENDS = ("auto", "cpu", "xla")

#: The default ``tol`` by dtype, and the factor of the residual's rounding floor that it
#: never goes below (:func:`default_tol`).
TOL = {"float32": 1e-5, "float64": 1e-10}
ROUNDING = 64


def default_tol(prep) -> float:
    """``optimize``'s default tolerance on ``prep``: :data:`TOL` of its dtype, or, where
    larger, :data:`ROUNDING` times the residual's rounding floor ``eps R / h`` (R the
    largest absolute coordinate, h the mean simplex edge). Positions are stored rounded
    to ``eps R``, so the gradient, and the residual with it, carry an error of some
    ``eps R / h`` that no solver removes (a projected Gauss-Seidel sweep jitters by tens
    of times that): below it a run would go on to ``max_steps``. The floor
    is unchanged when the mesh is scaled or the objective weighted."""
    dtype = np.dtype(prep.dtype)
    return max(TOL[dtype.name], ROUNDING * float(np.finfo(dtype).eps) * prep.extent()
               / prep.scale())


@dataclasses.dataclass(frozen=True)
class Job:
    """What a run is asked: the objective ``fn`` (None: :func:`dmtjax.relax`, which
    starts from the positions as given, tests no stopping and records the energy as the
    objective, :data:`RELAXED`), the solver, at most ``max_steps`` steps, the tolerance
    (None: :func:`default_tol` for an objective), the margin, the recorded ``terms``,
    the record spacing, the host ``callback`` and the ``backend`` asked for."""

    fn: Any
    solver: Any  # an AbstractSolver
    max_steps: int
    tol: float | None
    margin: float
    terms: tuple
    record_every: int
    callback: Callable[[int, dict], None] | None = None
    backend: str = "auto"

    def replace(self, **changes) -> Job:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a job runs, decided by :func:`plan`: on which ``backend`` (``"cpu"``, the
    solver's compiled host pass ``host_pass``; ``"xla"``, JAX's compiled loop;
    ``"none"``, nothing to run on a mesh without vertices), on which ``layout`` of the
    mesh (``"plain"``; ``"padded"`` to a size class, :mod:`dmtjax._smoothing.buckets`;
    ``"sharded"`` over devices, :mod:`dmtjax._smoothing.shard`), the preparation
    ``prep`` it runs on (None for ``"sharded"``: the layout's own) and the tolerance."""

    backend: str
    layout: str
    prep: PreparedMesh | None
    tol: float | None = None
    host_pass: Any = None


def plan(mesh, job: Job) -> Plan:
    """The one place where a run's execution is chosen (:class:`Plan`).

    The backend: ``"auto"`` takes the CPU pass wherever it can run and JAX's default
    device is the CPU; ``"xla"`` always the loop; ``"cpu"`` the pass, or a ValueError
    saying why it cannot run (the two agree bit for bit where their arithmetic is the
    same: see :mod:`dmtjax._smoothing.cpu`). The layout: a :class:`ShardedMesh` runs
    sharded (in the loop); the loop runs padded where :func:`dmtjax._smoothing.buckets.applies`
    (so that meshes of nearby sizes share one compilation; the result has the real rows
    only), else plain."""
    if job.backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got "
                         f"{job.backend!r}")
    base = mesh.mesh if isinstance(mesh, PreparedMesh) else mesh
    if isinstance(base, ShardedMesh):
        if job.backend == "cpu":
            raise ValueError("backend='cpu' cannot run a sharded mesh (dmtjax.shard): its "
                             "steps run in JAX's loop on the layout's devices")
        return Plan("xla", "sharded", None)
    prep = prepare(mesh, job.margin)
    tol = job.tol
    if tol is None and job.fn is not None:
        tol = default_tol(prep)
    if prep.mesh.n_vertices == 0:
        return Plan("none", "plain", prep, tol)
    if job.backend == "cpu" or (job.backend == "auto" and jax.default_backend() == "cpu"):
        why, host_pass = _no_host_pass(prep, job.fn, job.solver)
        if why and job.backend == "cpu":
            raise ValueError(f"backend='cpu' cannot run this: {why}; use backend='auto' or "
                             "'xla'")
        if not why:
            return Plan("cpu", "plain", prep, tol, host_pass)
    # (Not for a preparation laid out by dmtjax.shard: place or colour are its own.)
    padded = prep.place is None and prep.colour is None and not _is_traced(
        (prep.mesh, job.fn)) and bucket.applies(prep.mesh, job.fn, job.terms, job.solver)
    return Plan("xla", "padded" if padded else "plain", prep, tol)


def _no_host_pass(prep, fn, solver):
    """``(why not, None)`` where the CPU pass cannot run, else ``(None, its pass)``."""
    if _is_traced((fn, prep.mesh)):
        return "the run is traced (jax.jit, jax.vmap or jax.grad): JAX's loop traces", None
    terms = None if fn is None else _kernels.terms(fn)
    if fn is not None and terms is None:
        return ("the CPU pass minimises weighted sums of energy, area, bending, vector, "
                "laplacian and angle only"), None
    if prep.place is not None:
        return "the mesh is laid out on devices (dmtjax.shard)", None
    tables = prep.host()
    if tables is None:
        return "the mesh's projection is not prepared on the host", None
    if type(solver).on_host is AbstractSolver.on_host:  # (before projecting the start)
        return _no_pass(solver), None
    x0 = np.asarray(prep.mesh.positions, prep.dtype)
    run = solver.on_host(tables, x0 if fn is None else _host.project(tables, x0), terms)
    if run is None:
        return _no_pass(solver), None
    return None, run


def _no_pass(solver) -> str:
    return (f"the solver {type(solver).__name__} has none for this objective (relax with "
            "the exact projection and SOR have one on the energy, FISTA and PGD on "
            "energy, area, bending, vector, laplacian and angle)")


def run(mesh, job: Job) -> Result:
    """The spine: :func:`plan` the job, then execute the plan: the steps and records on
    its backend (:func:`_on_host`: :func:`dmtjax._smoothing.loop.iterate_host` around the CPU
    pass, no XLA compilation, no copies between steps; :func:`_on_xla`: the compiled
    loop of :func:`dmtjax._smoothing.loop.iterate`), on its layout."""
    _threads.check_fork()
    job = job.replace(record_every=check_count("record_every", job.record_every, 1))
    base = mesh.mesh if isinstance(mesh, PreparedMesh) else mesh
    with x64_for(base.positions):
        how = plan(mesh, job)
        if how.layout == "sharded":  # the same spine on the layout's internal mesh
            res = run_sharded(base, job, run)
        else:
            execute = {"none": _empty, "cpu": _on_host, "xla": _on_xla}[how.backend]
            res = execute(how, job.replace(tol=how.tol))
    return dataclasses.replace(res, solver=type(job.solver).__name__)


def _on_host(how: Plan, job: Job) -> Result:
    """The run of the plan's CPU pass on the host loop
    (:func:`dmtjax._smoothing.loop.iterate_host`)."""
    prep, run, fn = how.prep, how.host_pass, job.fn
    # The energy's weight (relax: RELAXED); FISTA's pass has its criterion's in it.
    weight = float(fn.weight) if _host_term(fn) == "energy" else 1.0
    scale = prep.scale()
    diagnostics = Diagnostics(job.terms)
    step = diagnostics.start_on_host(run, weight, scale)
    tol = job.tol
    x, hist, k, stop = iterate_host(
        run, lambda r: diagnostics.on_host(r, weight, scale, step, prep.device_mesh),
        max_steps=job.max_steps, record_every=job.record_every, callback=job.callback,
        terminate=lambda values: tol is not None and bool(job.solver.terminate(
            None, run, values, tol)))
    return Result(prep.mesh.with_positions(to_device(x)),
                  {key: to_device(v) for key, v in hist.items()}, k, stop, "cpu")


def _on_xla(how: Plan, job: Job) -> Result:
    """The run of JAX's compiled loop (:func:`dmtjax._smoothing.loop.iterate`) on the plan's
    layout: padded (:func:`dmtjax._smoothing.buckets.bucketed`, the user sees the real rows)
    or plain."""
    prep, fn = how.prep, job.fn
    mesh, dtype, n = prep.mesh, prep.dtype, prep.mesh.n_vertices
    if how.layout == "padded":
        prep = bucket.bucketed(prep)
        x0 = _concat(mesh.positions, np.asarray(prep.mesh.positions)[n:], dtype)
    else:
        x0 = to_device(np.asarray(mesh.positions, dtype)) \
            if isinstance(mesh.positions, np.ndarray) else jnp.asarray(mesh.positions, dtype)
    # Python numbers in the criterion (weights, t_iso) become arrays: traced, not static,
    # so that a new weight does not recompile.
    objective = jax.tree.map(lambda v: jnp.asarray(v, dtype) if isinstance(v, float)
                             else v, RELAXED if fn is None else fn)
    problem = Problem(objective, prep.device_mesh(), prep.projection(),
                      {key: prep.tables(*key) for key in job.solver.tables()},
                      jnp.asarray(prep.scale(), dtype), materialise=prep.place is None)
    # An objective's run starts from x0 projected (in the loop's program: no compilation
    # of its own); relax's starts where the mesh is.
    x, hist, k, stop = iterate(job.solver, problem, x0, max_steps=job.max_steps,
                               record_every=job.record_every, tol=job.tol,
                               diagnostics=Diagnostics(job.terms), callback=job.callback,
                               project_start=fn is not None)
    return Result(mesh.with_positions(x[:n] if x.shape[0] != n else x), hist, k, stop,
                  "xla")


def _concat(x, tail, dtype):
    """``x`` with the rows ``tail`` appended, in ``dtype`` (in NumPy when ``x`` is NumPy:
    no compilation per shape)."""
    if isinstance(x, jax.Array):
        return jnp.concatenate([x.astype(dtype), jnp.asarray(tail, dtype)])
    return to_device(np.concatenate([np.asarray(x, dtype), np.asarray(tail, dtype)]))


def _empty(how: Plan, job: Job) -> Result:
    """The result on a mesh without vertices: nothing moves, every value is 0."""
    if job.fn is None:  # relax: the records of a run
        steps, k, stop = record_steps(job.max_steps, job.record_every), job.max_steps, \
            "max_steps"
    else:
        steps, k, stop = np.zeros(1, np.int64), 0, "converged"
    keys = ["objective", "residual", "gap", "step_size", *(n for n, _ in job.terms)]
    hist = {key: jnp.zeros(len(steps)) for key in (*keys, "time")}
    return Result(how.prep.mesh, {"step": jnp.asarray(steps, jnp.int32), **hist}, k, stop,
                  "none")


#: The relative tolerance of the implicit gradient's linear solve, by dtype: the conjugate
#: gradients stop when the residual's largest entry is at most this times the largest
#: entry of the cotangent (in barycentric coordinates).
IMPLICIT_RTOL = {"float32": 1e-5, "float64": 1e-10}

#: The most conjugate-gradient steps of the implicit gradient's solve (in exact
#: arithmetic it ends within the number of free coordinates; in floating point a
#: stagnating solve stops here, with a RuntimeWarning).
IMPLICIT_MAX_STEPS = 10_000


def _implicit(mesh, job: Job, name: str) -> Result:
    """``optimize`` under differentiation: the solve runs on the primal values, and the
    gradient comes from the implicit function theorem on the optimum's face
    (:func:`_implicit_vjp`)."""
    if isinstance(mesh, PreparedMesh):
        mesh = mesh.mesh
    fn, margin, max_steps = job.fn, job.margin, job.max_steps
    diff, static = eqx.partition((fn, mesh), eqx.is_inexact_array)
    ran = {}  # the backend the solve took (argmin runs on the primal values)

    @jax.custom_vjp
    def argmin(diff):
        if _is_traced(diff):  # jax.grad gives the values here; jit and vmap give tracers
            raise ValueError("optimize does not run under jax.jit or jax.vmap (its step "
                             "count and history depend on the values): call it outside "
                             "them (jax.grad works); relax runs under all three")
        f, m = eqx.combine(diff, static)
        res = run(m, job.replace(fn=f))
        ran.update(backend=res.backend, solver=res.solver)
        # The history and the step count ride along as outputs (no gradient).
        return jnp.asarray(res.mesh.positions), (res.history, jnp.asarray(res.steps),
                                                 jnp.asarray(res.stop == "converged"))

    def fwd(diff):
        x, aux = argmin(diff)
        if not bool(aux[2]):  # concrete here: fwd runs on the values (see argmin)
            warnings.warn(f"differentiating an optimize run that stopped at max_steps "
                          f"({max_steps}) without converging: the implicit gradient holds "
                          "at the optimum only; raise max_steps (or tol)", RuntimeWarning,
                          stacklevel=2)
        return (x, aux), (x, diff)

    def bwd(res, cotangents):
        x, diff = res
        # As arrays: a Python number differentiated arrives as a scalar that
        # filter_jit would take for a static value (and give no gradient).
        f, m = eqx.combine(jax.tree.map(jnp.asarray, diff), static)
        grads, ok, steps = _implicit_vjp(f, m, x, cotangents[0], margin)
        if not bool(ok):  # concrete here, as in fwd
            warnings.warn(f"the implicit gradient's conjugate gradients did not reach their "
                          f"tolerance in {int(steps)} steps (the Hessian on the optimum's "
                          "face is singular or ill-conditioned): the gradient is "
                          "approximate", RuntimeWarning, stacklevel=2)
        return (grads,)

    argmin.defvjp(fwd, bwd)
    x, (history, steps, converged) = argmin(diff)
    history = {**history, name: history["objective"]}
    return Result(mesh.with_positions(x), history, int(steps),
                  "converged" if bool(converged) else "max_steps", ran["backend"], ran["solver"])


@eqx.filter_jit
def _implicit_vjp(fn, mesh, x, x_bar, margin):
    """The cotangents of ``(fn, mesh)``'s floating arrays from ``x_bar``, the cotangent
    of the optimum ``x`` of ``fn`` over the simplices of ``mesh`` shrunk by ``margin``;
    whether the linear solve converged, and its steps.

    In barycentric coordinates z of the shrunk simplices, ``x = X(z, theta) = sum_k z_k
    c_k(theta)``, the feasible set ``z >= 0, sum z = 1`` does not move with theta (the
    criterion's weights and iso-values, the mesh's points and densities). At the optimum
    z* the active set (the coordinates at 0, read off z*) is locally constant, and the
    gradient of ``F(z, theta) = fn(X(z, theta))`` is 0 along the face: with Pi the
    orthogonal projection onto the face's directions (zero on the active coordinates,
    summing to zero), ``Pi H Pi dz = -Pi F_z,theta dtheta``. So the adjoint is one
    symmetric positive (semi)definite solve on the free coordinates,
    ``Pi H Pi mu = Pi X_z^T x_bar``, by conjugate gradients (:func:`conjugate_gradients`,
    matrix-free: each product a Hessian-vector product of ``fn``, linearised once at x*;
    relative tolerance :data:`IMPLICIT_RTOL`), and
    ``theta_bar = d/dtheta [x_bar . X(z*, theta) - mu . F_z(z*, theta)]``.
    The projection and its tables take no part: the face is the converged active set.
    Compiled once per mesh size, dtype and criterion structure (the mesh's arrays are
    inputs)."""
    dtype = x.dtype
    diff, static = eqx.partition((fn, mesh), eqx.is_inexact_array)

    def corners(diff):
        """The shrunk simplices' corners, and the same relative to their centroids (for
        the directions along a face, whose coordinates sum to 0; accurate in float32 far
        from the origin)."""
        c = shrink(jnp.asarray(eqx.combine(diff, static)[1].simplices, dtype), margin)
        return c, c - jnp.mean(c, axis=1, keepdims=True)

    c, rel = corners(diff)
    edges = jnp.swapaxes(rel[:, 1:] - rel[:, :1], 1, 2)  # (n, d, d): columns c_k - c_0
    w = jnp.linalg.solve(edges, (x - c[:, 0])[..., None])[..., 0]
    z = jnp.concatenate([1 - jnp.sum(w, axis=1, keepdims=True), w], axis=1)
    free = z > jnp.sqrt(jnp.finfo(dtype).eps)  # the coordinates off the active facets
    count = jnp.maximum(jnp.sum(free, axis=1, keepdims=True), 1)

    def along_face(v):  # Pi: onto the face's directions, orthogonally in z
        v = jnp.where(free, v, 0)
        return jnp.where(free, v - jnp.sum(v, axis=1, keepdims=True) / count, 0)

    _, hvp = jax.linearize(jax.grad(lambda y: fn(y, mesh)), x)

    def operator(v):  # Pi X_z^T H X_z Pi v
        return along_face(jnp.einsum("nkd,nd->nk", rel, hvp(
            jnp.einsum("nk,nkd->nd", along_face(v), rel))))

    b = jnp.einsum("nkd,nd->nk", rel, x_bar.astype(dtype))
    # The tolerance relative to the cotangent's largest entry before the projection onto
    # the face. (Not the projected one's: where the cotangent is normal to the face, as
    # the objective's own gradient is at its optimum, the projection leaves rounding,
    # which is zero to this tolerance, not a system to solve.)
    tol = IMPLICIT_RTOL[jnp.dtype(dtype).name] * jnp.max(jnp.abs(b))
    mu, ok, steps = conjugate_gradients(operator, along_face(b), tol, IMPLICIT_MAX_STEPS)
    mu = jax.lax.stop_gradient(mu)
    z = jax.lax.stop_gradient(z)

    def lagrangian(diff):
        f, m = eqx.combine(diff, static)
        c, rel = corners(diff)
        xs = jnp.einsum("nk,nkd->nd", z, c)
        gz = jnp.einsum("nkd,nd->nk", rel, jax.grad(lambda y: f(y, m))(xs))
        return jnp.vdot(x_bar.astype(dtype), xs) - jnp.vdot(mu, gz)

    return jax.grad(lagrangian)(diff), ok, steps


def conjugate_gradients(operator, b, tol, max_steps: int):
    """``y`` with ``operator(y) = b`` by conjugate gradients from 0, ``operator`` symmetric
    positive semidefinite (matrix-free), until the residual's largest entry is at most
    ``tol``; and whether it got there, and the steps taken. A direction of zero curvature
    ends it (b then has a part in the null space).

    Not lineax' ``CG``: its breakdown test, ``p.Ap > 100 eps size r.r``, scales with the
    number of unknowns, and in float32 on a mesh of 10^5-10^6 vertices it takes every
    step whose curvature is below about 10 for a breakdown (NaN)."""
    def cond(c):
        _, r, _, _, k, curved = c
        return (k < max_steps) & curved & (jnp.max(jnp.abs(r)) > tol)

    def body(c):
        y, r, p, rr, k, _ = c
        q = operator(p)
        pq = jnp.vdot(p, q)
        curved = pq > 0
        alpha = jnp.where(curved, rr / jnp.where(curved, pq, 1), 0)
        y, r = y + alpha * p, r - alpha * q
        rr_new = jnp.vdot(r, r)
        return y, r, r + rr_new / jnp.where(rr > 0, rr, 1) * p, rr_new, k + 1, curved

    zero = jnp.zeros_like(b)
    y, r, _, _, k, _ = jax.lax.while_loop(
        cond, body, (zero, b, b, jnp.vdot(b, b), jnp.asarray(0), jnp.asarray(True)))
    return y, jnp.max(jnp.abs(r)) <= tol, k
