"""What every solver sees: the problem (criterion, mesh, projection) and the interface."""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
from jaxtyping import Array, Float

from .._mesh import DualMesh
from .._prepared import project_prepared


class Problem(eqx.Module):
    """Minimise ``criterion(x, mesh)`` over positions with every vertex in its (shrunk)
    simplex. ``prepared`` holds the projection (:func:`dmtjax._prepared.prepare`)."""

    criterion: Any  # (x, mesh) -> scalar, e.g. a dmtjax.criteria.Term
    mesh: DualMesh
    prepared: Any  # from dmtjax._prepared.prepare

    def value(self, x: Float[Array, "n d"]) -> Float[Array, ""]:
        return self.criterion(x, self.mesh)

    def value_and_grad(self, x):
        return jax.value_and_grad(self.value)(x)

    def project(self, x: Float[Array, "n d"]) -> Float[Array, "n d"]:
        return project_prepared(x, self.prepared)

    def corners(self) -> Float[Array, "n d+1 d"]:
        """Corners of the shrunk simplices (the feasible set of each vertex)."""
        return self.prepared.corners()


class AbstractSolver(eqx.Module):
    """A smoothing solver: ``state = init(problem, x0)`` (eager, may use NumPy), then
    ``state = step(problem, state)`` (pure, jitted by :func:`dmtjax.optimize`). Every
    state has ``x`` (the current feasible positions) and ``step_size``."""

    @abc.abstractmethod
    def init(self, problem: Problem, x0: Float[Array, "n d"]) -> Any: ...

    @abc.abstractmethod
    def step(self, problem: Problem, state: Any) -> Any: ...
