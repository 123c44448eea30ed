"""The thesis' relaxation as a solver, so that it appears in the same tables."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp

from .._relax import step_fn, topology
from ._base import AbstractSolver


class _RelaxState(eqx.Module):
    x: Any
    topo: Any
    step_size: Any


class Relax(AbstractSolver):
    """Constrained relaxation (``solver="relax"``), see :func:`dmtjax.relax`.

    It moves vertices to their neighbours' centroid whatever the criterion: it is the
    baseline, and with ``schedule="gauss-seidel"`` exact block-coordinate descent on the
    ``energy`` criterion.
    """

    schedule: str = eqx.field(static=True, default="gauss-seidel")
    relaxation: float = eqx.field(static=True, default=1.0)

    def init(self, problem, x0):
        # The problem's prepared projection (with its margin), by colour class if need be.
        topo = topology(problem.mesh, self.schedule, "exact", 0.0, x0.dtype, problem.prepared)
        return _RelaxState(x0, topo, jnp.ones((), x0.dtype))

    def step(self, problem, state):
        step = step_fn(self.schedule, "exact", self.relaxation, 0.0)
        return _RelaxState(step(state.x, state.topo), state.topo, state.step_size)
