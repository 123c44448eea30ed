"""Projected gradient descent with an Armijo backtracking search, in the optimistix idiom.

``ProjectedGradientDescent`` is an ``optimistix.AbstractGradientDescent`` whose descent
step for size alpha is ``P(y - alpha * grad) - y``: Armijo along that projection arc is the
classical projected-gradient line search (Bertsekas, Nonlinear Programming, 2.3). It runs
under ``optimistix.minimise`` with the stock ``BacktrackingArmijo``. It terminates on the
projected-gradient norm ``max|P(y - grad) - y| <= atol``: the stock Cauchy test on f- and
y-differences stalls near the optimum (f differences in rounding noise, every trial
rejected) and then runs to ``max_steps``.
Projected gradient converges linearly at a rate set by the conditioning: on a 10^3 ball
it reaches the optimal energy to 1e-14 within 6000 steps while the residual is still ~1e-7.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx

from .base import AbstractSolver


class _ArcState(eqx.Module):
    y: Any
    grad: Any


class ProjectedSteepestDescent(optx.AbstractDescent):
    """The descent ``alpha -> P(y - alpha * grad) - y`` (the projection arc)."""

    project: Callable  # a bound method of the Problem: a pytree, not static

    def init(self, y, f_info_struct):
        return _ArcState(y, y)

    def query(self, y, f_info, state):
        return _ArcState(y, f_info.grad)

    def step(self, step_size, state):
        return self.project(state.y - step_size * state.grad) - state.y, optx.RESULTS.successful


class ProjectedGradientDescent(optx.AbstractGradientDescent):
    """Projected gradient descent for ``optimistix.minimise``; see the module docstring."""

    rtol: float
    atol: float
    norm: Callable
    descent: ProjectedSteepestDescent
    search: optx.BacktrackingArmijo

    def __init__(self, project: Callable, atol: float, step_init: float = 1.0):
        self.rtol = 0.0
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = ProjectedSteepestDescent(project)
        self.search = optx.BacktrackingArmijo(decrease_factor=0.5, slope=0.1,
                                              step_init=step_init)

    def terminate(self, fn, y, args, options, state, tags):
        residual = self.norm(self.descent.project(y - state.f_info.grad) - y)
        done = ~state.first_step & (residual <= self.atol)
        return done, optx.RESULTS.successful


class _PGDState(eqx.Module):
    x: Any
    inner: Any
    step_size: Any
    step_init: Any


class PGD(AbstractSolver):
    """Projected gradient descent with Armijo backtracking (``solver="pgd"``).

    Each step is one optimistix step: one evaluation of the criterion and its gradient at
    a trial point, accepted or not. Every search starts from ``step_init``; the default
    (None) is scaled to the problem, ``h / max|grad f(x0)|`` with h the mean edge length
    of the simplices: a first trial that moves the fastest vertex by about one simplex.
    (A fixed 1.0 barely moves normalised criteria such as ``vector``, whose gradients are
    O(1/n), and overshoots ``energy`` on fine meshes.)
    """

    step_init: float | None = None

    def __check_init__(self):
        if self.step_init is not None and not 0 < float(self.step_init) < float("inf"):
            raise ValueError(f"step_init must be a positive number or None, got "
                             f"{self.step_init!r}")

    def init(self, problem, x0):
        step_init = self.step_init
        if step_init is None:
            h = problem.mean_edge()
            g = jnp.max(jnp.abs(problem.value_and_grad(x0)[1]))
            step_init = jnp.where(g > 0, h / jnp.where(g > 0, g, 1), 1.0)
        step_init = jnp.asarray(step_init, x0.dtype)
        m = ProjectedGradientDescent(problem.project, atol=0.0, step_init=step_init)
        f = jnp.zeros((), x0.dtype)
        inner = m.init(_fn, x0, problem, {}, _struct(f), None, frozenset())
        return _PGDState(x0, inner, step_init, step_init)

    def step(self, problem, state):
        m = ProjectedGradientDescent(problem.project, atol=0.0, step_init=state.step_init)
        y, inner, _ = m.step(_fn, state.x, problem, {}, state.inner, frozenset())
        return _PGDState(y, inner, inner.search_state.step_size, state.step_init)


def _fn(y, problem):
    return problem.value(y), None


def _struct(f):
    import jax

    return jax.ShapeDtypeStruct(f.shape, f.dtype)
