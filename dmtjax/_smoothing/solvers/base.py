"""What every solver sees: the problem (criterion, mesh, projection) and the interface."""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..._mesh import DualMesh
from ..._util.xla import materialised
from ..projection import project_prepared


class Problem(eqx.Module):
    """Minimise ``criterion(x, mesh)`` over positions with every vertex in its (shrunk)
    simplex. ``prepared`` holds the projection (:func:`dmtjax._smoothing.projection.prepare`),
    ``tables`` the relaxation's neighbour tables by ``(schedule, projection)`` (those the
    solver's :meth:`AbstractSolver.tables` names), ``scale`` the mean simplex edge h,
    ``step`` the gradient step of the stationarity residual (``Diagnostics.start``),
    ``materialise`` whether :meth:`project` writes its result once (off for a sharded
    mesh: under XLA's SPMD partitioner the scatter that does so all-gathers)."""

    criterion: Any  # (x, mesh) -> scalar, e.g. a dmtjax.criteria.Term
    mesh: DualMesh
    prepared: Any  # from dmtjax._smoothing.projection.prepare
    tables: dict = eqx.field(default_factory=dict)
    scale: Any = 1.0
    step: Any = 1.0
    materialise: bool = eqx.field(static=True, default=True)

    def value(self, x: Float[Array, "n d"]) -> Float[Array, ""]:
        return self.criterion(x, self.mesh)

    def value_and_grad(self, x):
        return jax.value_and_grad(self.value)(x)

    def project(self, x: Float[Array, "n d"]) -> Float[Array, "n d"]:
        """Each vertex projected into its simplex, materialised (see ``materialise``): a
        projection is many operations per row, and fused into each of its consumers (a
        step's new point and its move, a residual) it would be computed, and compiled,
        once per consumer."""
        y = project_prepared(x, self.prepared)
        return materialised(y) if self.materialise else y

    def corners(self) -> Float[Array, "n d+1 d"]:
        """Corners of the shrunk simplices (the feasible set of each vertex)."""
        return self.prepared.corners()

    def mean_edge(self) -> Float[Array, ""]:
        """The mean length of the shrunk simplices' edges from their corner 0, over the
        real vertices (``simplex_ids >= 0``: not the padding of ``buckets``)."""
        c = self.corners()
        lengths = jnp.linalg.norm(c[:, 1:] - c[:, :1], axis=-1)
        real = jnp.asarray(self.mesh.simplex_ids) >= 0
        count = jnp.sum(real).astype(lengths.dtype) * lengths.shape[1]
        return jnp.sum(jnp.where(real[:, None], lengths, 0)) / count


class AbstractSolver(eqx.Module):
    """A smoothing solver, run by the compiled loop of :func:`dmtjax.optimize` and
    :func:`dmtjax.relax`:

    - ``state = init(problem, x0)``: pure (traced inside the loop's compiled function);
    - ``state = step(problem, state)``: one step, pure; the state's types never change;
    - ``positions(problem, state)``: the current feasible positions, in mesh order
      (default ``state.x``);
    - ``terminate(problem, state, values, tol)``: whether to stop, from the recorded
      ``values`` (default: the stationarity residual ``<= tol``);
    - ``on_host(tables, x0, terms)``: its pass on the CPU, or None (see :meth:`on_host`).

    Every state has ``step_size``. Fields are validated at construction (``ValueError``).
    """

    @abc.abstractmethod
    def init(self, problem: Problem, x0: Float[Array, "n d"]) -> Any: ...

    @abc.abstractmethod
    def step(self, problem: Problem, state: Any) -> Any: ...

    def positions(self, problem: Problem, state: Any) -> Float[Array, "n d"]:
        return state.x

    def terminate(self, problem: Problem, state: Any, values: dict, tol) -> Bool[Array, ""]:
        if tol is None or "residual" not in values:
            return jnp.asarray(False)
        return values["residual"] <= tol

    def on_host(self, tables, x0: np.ndarray, terms=None):
        """The solver's pass on the CPU (:class:`dmtjax._smoothing.cpu.Pass`, compiled with numba)
        from ``x0`` ``(n, 3)`` on a mesh's host ``tables``, which
        :func:`dmtjax._smoothing.loop.iterate_host` runs, minimising ``terms`` (the
        objective's criteria with CPU kernels, ``dmtjax._criteria.host.terms``; None:
        relax's steps, no objective); None (the default): the solver has none, and runs
        in the compiled loop."""
        return None

    def tables(self) -> tuple[tuple[str, str], ...]:
        """The ``(schedule, projection)`` neighbour tables the solver reads from the
        problem (see :func:`dmtjax._smoothing.neighbours.topology`); none by default."""
        return ()
