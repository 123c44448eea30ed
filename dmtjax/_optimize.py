"""optimize: vertex positions minimising a criterion, every vertex kept in its simplex."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import criteria
from ._mesh import DualMesh
from ._prepared import prepare
from ._relax import MARGIN, Result
from ._solver import BFGS, FISTA, PGD, SOR, AbstractSolver, Problem, Relax
from ._x64 import x64_for

SOLVERS = {"pgd": PGD, "fista": FISTA, "bfgs": BFGS, "relax": Relax, "sor": SOR}


def _solver(solver) -> AbstractSolver:
    if isinstance(solver, AbstractSolver):
        return solver
    if isinstance(solver, str) and solver in SOLVERS:
        return SOLVERS[solver]()
    raise ValueError(f"unknown solver {solver!r}; use one of {', '.join(SOLVERS)} or an "
                     "AbstractSolver instance")


#: Criteria where larger is smoother: minimising them would roughen the surface.
MAXIMISED = ("angle",)


def _criterion(criterion):
    if isinstance(criterion, str):
        if criterion in MAXIMISED:
            raise ValueError(f"criterion {criterion!r} is larger when smoother: optimize "
                             "minimises, so pass e.g. -dmtjax.criteria.term('angle')")
        return criterion, criteria.get(criterion)
    if callable(criterion):
        return "objective", criterion
    raise ValueError(f"criterion must be a name ({', '.join(criteria.names())}) or a "
                     f"callable (positions, mesh) -> scalar, got {criterion!r}")


@eqx.filter_jit
def _diagnostics(problem: Problem, x, record):
    """Objective, recorded criteria, stationarity residual and Frank-Wolfe gap at x."""
    f, g = problem.value_and_grad(x)
    out = {name: fn(x, problem.mesh) for name, fn in record}
    out["objective"] = f
    out["residual"] = jnp.max(jnp.abs(x - problem.project(x - g)))
    # Frank-Wolfe gap: sum_i max over corners v of g_i . (x_i - v) >= f(x) - f* (convex f).
    v = problem.corners()
    out["gap"] = jnp.sum(jnp.einsum("nd,nd->n", g, x) - jnp.min(jnp.einsum("nd,nkd->nk", g, v),
                                                                  axis=1))
    return out


@eqx.filter_jit
def _step_changed(solver, problem, state):
    old = {id(a): i for i, a in enumerate(jax.tree.leaves(state))}
    new, treedef = jax.tree.flatten(solver.step(problem, state))
    source = tuple(old.get(id(a), -1) for a in new)
    return [None if i >= 0 else a for a, i in zip(new, source)], (source, treedef)


def _step(solver, problem, state):
    """One solver step, jitted. The state's leaves that the step passes through (fixed
    tables such as the relaxation's) are not returned from the jitted function but reused:
    XLA would copy them at every step (+0.8 ms of 3 ms per step at 56k vertices)."""
    new, (source, treedef) = _step_changed(solver, problem, state)
    old = jax.tree.leaves(state)
    return jax.tree.unflatten(treedef, [a if i < 0 else old[i] for a, i in zip(new, source)])


def optimize(
    mesh: DualMesh,
    criterion="energy",
    *,
    solver="fista",
    max_steps: int = 1000,
    tol: float | None = None,
    margin: float = MARGIN,
    record=("energy", "vector"),
) -> Result:
    """Minimise a criterion over the vertex positions, each vertex kept in its simplex.

    Args:
        mesh: the dual mesh; its positions are the start (they must lie in the simplices
            shrunk by ``margin``; they are projected there first).
        criterion: a name (``"energy"``, ``"vector"``, ``"area"``, ``"laplacian"``,
            ``"bending"``, ...; see :mod:`dmtjax.criteria`) or any callable
            ``(positions, mesh) -> scalar``, such as ``criteria.term("energy") +
            0.1 * criteria.term("data", t_iso=0.5)``.
        solver: ``"fista"`` (accelerated projected gradient, the default), ``"pgd"``
            (projected gradient with Armijo backtracking, in the optimistix idiom),
            ``"bfgs"`` (optimistix BFGS on a softmax reparametrisation), ``"relax"`` (the
            thesis' relaxation, colour-ordered Gauss-Seidel), ``"sor"`` (that relaxation
            over-relaxed, omega chosen online: the fastest on ``energy``), or an instance
            of one of ``dmtjax.solvers``.
        max_steps: the most steps to take.
        tol: stop when the stationarity residual ``max |x - P(x - grad E(x))|``, divided by
            the mean edge length of the simplices, is at most ``tol`` (default 1e-10 in
            float64, 1e-5 in float32).
        margin: every barycentric coordinate stays ``>= margin`` (default 1e-3).
        record: names of criteria recorded at every step, besides the objective.

    Returns:
        :class:`Result` like :func:`dmtjax.relax`'s: ``.mesh`` and ``.history`` with, at
        steps 0..k, ``objective``, each recorded criterion, ``residual`` (the
        stationarity residual, relative as for ``tol``), ``gap`` (the Frank-Wolfe gap, an
        upper bound on objective - optimum when the criterion is convex, as ``energy``,
        ``laplacian`` and ``data`` are), ``step_size`` and ``time`` (seconds spent in solver
        steps since the start: compilation and the history's own diagnostics excluded);
        ``.stop`` is ``"converged"`` or ``"max_steps"``.
    """
    name, fn = _criterion(criterion)
    solver = _solver(solver)
    terms = tuple((r, criteria.get(r)) for r in record)
    if int(max_steps) != max_steps or max_steps < 0:
        raise ValueError(f"max_steps must be a non-negative integer, got {max_steps}")
    d = mesh.dim
    if not 0.0 <= margin < 1.0 / (d + 1):
        raise ValueError(f"margin must satisfy 0 <= margin < 1/(d+1), got {margin}")
    args = (mesh, name, solver, int(max_steps), tol, float(margin), terms)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((fn, mesh))):
        return _implicit(fn, *args)
    return _solve(fn, *args)


def _implicit(fn, mesh, name, solver, max_steps, tol, margin, terms) -> Result:
    """``optimize`` under differentiation: the solve runs on the primal values, and the
    gradient comes from the implicit function theorem at the projected fixed point
    ``x = P(x - t grad E(x))`` (not from ``grad E = 0``, which is false at a constrained
    optimum), solved by GMRES (lineax) with the transposed Jacobian of that map."""
    import lineax as lx

    diff, static = eqx.partition((fn, mesh), eqx.is_inexact_array)
    box = {}

    def fixed_point_map(x, diff, t):
        f, m = eqx.combine(diff, static)
        problem = Problem(f, m, prepare(m.simplices, margin, x.dtype))
        return problem.project(x - t * jax.grad(problem.value)(x))

    @jax.custom_vjp
    def argmin(diff):
        f, m = eqx.combine(diff, static)
        box["result"] = _solve(f, m, name, solver, max_steps, tol, margin, terms)
        return jnp.asarray(box["result"].mesh.positions)

    def fwd(diff):
        x = argmin(diff)
        return x, (x, diff)

    @eqx.filter_jit
    def bwd(res, x_bar):
        x, diff = res
        f, m = eqx.combine(diff, static)
        value = Problem(f, m, prepare(m.simplices, margin, x.dtype)).value
        # t = 1 / L, L from power iteration on the Hessian at x (any t > 0 has the same
        # fixed points; this one makes the map a contraction on the free directions).
        def hvp(v):
            return jax.jvp(jax.grad(value), (x,), (v,))[1]

        def power(_, v):
            w = hvp(v)
            return w / jnp.maximum(jnp.linalg.norm(w), jnp.finfo(x.dtype).tiny)

        v = jax.lax.fori_loop(0, 30, power, jnp.ones_like(x) / jnp.sqrt(x.size))
        t = 1.0 / jnp.maximum(jnp.vdot(v, hvp(v)), jnp.finfo(x.dtype).tiny)
        _, vjp_x = jax.vjp(lambda y: fixed_point_map(y, diff, t), x)
        op = lx.FunctionLinearOperator(lambda u: u - vjp_x(u)[0], jax.eval_shape(lambda: x))
        sol = lx.linear_solve(op, x_bar, lx.GMRES(rtol=1e-10, atol=1e-12, restart=50,
                                                  max_steps=5000), throw=False)
        _, vjp_theta = jax.vjp(lambda p: fixed_point_map(x, p, t), diff)
        return vjp_theta(sol.value)

    argmin.defvjp(fwd, bwd)
    x = argmin(diff)
    res = box["result"]
    return Result(mesh.with_positions(x), res.history, res.steps, res.stop)


def _solve(fn, mesh, name, solver, max_steps, tol, margin, terms) -> Result:
    if mesh.n_vertices == 0:
        hist = {k: np.zeros(1) for k in ("objective", "residual", "gap", "step_size", "time")}
        return Result(mesh, {**hist, **{r: np.zeros(1) for r, _ in terms}}, 0, "converged")
    with x64_for(mesh.positions):
        dtype = jnp.asarray(mesh.positions).dtype
        if tol is None:
            tol = 1e-10 if dtype == jnp.float64 else 1e-5
        s = np.asarray(mesh.simplices)
        scale = float(np.mean(np.linalg.norm(s[:, 1:] - s[:, :1], axis=-1)))
        jmesh = jax.tree.map(
            lambda a: jnp.asarray(a, dtype if np.asarray(a).dtype.kind == "f" else None), mesh)
        # Python numbers in the criterion (weights, t_iso) become arrays: traced, not static,
        # so that a new weight does not recompile.
        fn = jax.tree.map(lambda v: jnp.asarray(v, dtype) if isinstance(v, float) else v, fn)
        problem = Problem(fn, jmesh, prepare(s, margin, dtype))
        x0 = problem.project(jmesh.positions)
        state = solver.init(problem, x0)
        # Compile before the clock starts: for the initial state and for the states steps
        # return, which can differ in weak types (optimistix' solvers: a recompile at step 2).
        jax.block_until_ready(_step(solver, problem, _step(solver, problem, state)))
        hist: dict[str, list] = {}

        def log(diag, step_size, t):
            diag = jax.device_get(diag)
            diag["residual"] = diag["residual"] / scale
            for k, v in {**diag, "step_size": step_size, "time": t}.items():
                hist.setdefault(k, []).append(float(v))
            return diag["residual"]

        # The clock runs during solver steps only, not during the history's diagnostics.
        stop, k, elapsed = "max_steps", 0, 0.0
        residual = log(_diagnostics(problem, x0, terms), 0.0, 0.0)
        if residual <= tol:
            stop = "converged"
        while stop != "converged" and k < max_steps:
            t0 = time.perf_counter()
            state = jax.block_until_ready(_step(solver, problem, state))
            elapsed += time.perf_counter() - t0
            k += 1
            residual = log(_diagnostics(problem, state.x, terms), state.step_size, elapsed)
            if residual <= tol:
                stop = "converged"
        x = np.asarray(state.x)
    history = {key: np.asarray(v) for key, v in hist.items()}
    history[name] = history["objective"]
    return Result(mesh.with_positions(x), history, k, stop)
