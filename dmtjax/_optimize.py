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
from ._solver import BFGS, FISTA, PGD, AbstractSolver, Problem, Relax
from ._x64 import x64_for

SOLVERS = {"pgd": PGD, "fista": FISTA, "bfgs": BFGS, "relax": Relax}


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
def _step(solver, problem, state):
    return solver.step(problem, state)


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
            thesis' relaxation, colour-ordered Gauss-Seidel), or an instance of one of
            ``dmtjax.solvers``.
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
        ``laplacian`` and ``data`` are), ``step_size`` and ``time`` (seconds since the
        start, compilation excluded); ``.stop`` is ``"converged"`` or ``"max_steps"``.
    """
    name, fn = _criterion(criterion)
    solver = _solver(solver)
    terms = tuple((r, criteria.get(r)) for r in record)
    if int(max_steps) != max_steps or max_steps < 0:
        raise ValueError(f"max_steps must be a non-negative integer, got {max_steps}")
    d = mesh.dim
    if not 0.0 <= margin < 1.0 / (d + 1):
        raise ValueError(f"margin must satisfy 0 <= margin < 1/(d+1), got {margin}")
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
        problem = Problem(fn, jmesh, prepare(s, margin, dtype))
        x0 = problem.project(jmesh.positions)
        state = solver.init(problem, x0)
        _step(solver, problem, state)  # compile before the clock starts
        _diagnostics(problem, x0, terms)
        hist: dict[str, list] = {}

        def log(x, step_size, t):
            diag = jax.device_get(_diagnostics(problem, x, terms))
            diag["residual"] = diag["residual"] / scale
            for k, v in {**diag, "step_size": step_size, "time": t}.items():
                hist.setdefault(k, []).append(float(v))
            return diag["residual"]

        stop, k = "max_steps", 0
        t0 = time.perf_counter()
        residual = log(x0, 0.0, 0.0)
        if residual <= tol:
            stop = "converged"
        while stop != "converged" and k < max_steps:
            state = _step(solver, problem, state)
            jax.block_until_ready(state.x)
            k += 1
            residual = log(state.x, state.step_size, time.perf_counter() - t0)
            if residual <= tol:
                stop = "converged"
        x = np.asarray(state.x)
    history = {key: np.asarray(v) for key, v in hist.items()}
    history[name] = history["objective"]
    return Result(mesh.with_positions(x), history, k, stop)
