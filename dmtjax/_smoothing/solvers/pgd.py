"""Projected gradient descent with an Armijo backtracking search, in the optimistix idiom.

``ProjectedGradientDescent`` is an ``optimistix.AbstractGradientDescent`` whose descent
step for size alpha is ``P(y - alpha * grad) - y``: Armijo along that projection arc is the
classical projected-gradient line search (Bertsekas, Nonlinear Programming, 2.3). It runs
under ``optimistix.minimise`` with the stock ``BacktrackingArmijo``. It terminates on the
projected-gradient norm ``max|P(y - grad) - y| <= atol``: the stock Cauchy test on f- and
y-differences stalls near the optimum (f differences in rounding noise, every trial
rejected) and then runs to ``max_steps``.
Optimistix sees the positions ``(n, d)`` as the tuple of their d columns ``(n,)``: its
search's dot products then reduce columns, which XLA:CPU fuses with their products, where
it handed each reduction of an ``(n, 3)`` array to YNNPACK, several times slower inside
the compiled loop (experiments/bench_optimize.py times the steps).
Projected gradient converges linearly at a rate set by the conditioning: on a 10^3 ball
it reaches the optimal energy to 1e-14 within 6000 steps while the residual is still ~1e-7.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from .. import cpu as _host
from .base import AbstractSolver


class _ArcState(eqx.Module):
    y: Any
    grad: Any


class ProjectedSteepestDescent(optx.AbstractDescent):
    """The descent ``alpha -> P(y - alpha * grad) - y`` (the projection arc), of any pytree
    ``y`` that ``project`` maps."""

    project: Callable  # a bound method of the Problem: a pytree, not static

    def init(self, y, f_info_struct):
        return _ArcState(y, y)

    def query(self, y, f_info, state):
        return _ArcState(y, f_info.grad)

    def step(self, step_size, state):
        return _arc(self.project, state.y, state.grad, step_size), optx.RESULTS.successful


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
        residual = self.norm(_arc(self.descent.project, y, state.f_info.grad, 1.0))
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

    On the CPU, for ``energy``, ``vector``, ``area``, ``bending``, ``laplacian``, ``angle`` and
    weighted sums of them, the same steps run as a compiled pass
    (:class:`dmtjax._smoothing.cpu.Descent`).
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
        m = ProjectedGradientDescent(_OnColumns(problem.project), atol=0.0,
                                     step_init=step_init)
        f = jnp.zeros((), x0.dtype)
        inner = m.init(_fn, _columns(x0), problem, {}, _struct(f), None, frozenset())
        return _PGDState(x0, inner, step_init, step_init)

    def step(self, problem, state):
        m = ProjectedGradientDescent(_OnColumns(problem.project), atol=0.0,
                                     step_init=state.step_init)
        y, inner, _ = m.step(_fn, _columns(state.x), problem, {}, state.inner, frozenset())
        return _PGDState(_rows(y), inner, inner.search_state.step_size, state.step_init)

    def on_host(self, tables, x0, terms=None):
        if terms is None:  # (relax's steps)
            return None
        return _host.Descent(tables, x0, self, terms)


def _fn(y, problem):
    return problem.value(_rows(y)), None


def _arc(project, y, grad, step_size):
    """``P(y - step_size grad) - y`` of a pytree ``y`` that ``project`` maps, or of PGD's
    columns (:class:`_OnColumns`)."""
    if isinstance(project, _OnColumns):
        return project.arc(y, grad, step_size)
    trial = jax.tree.map(lambda a, g: a - step_size * g, y, grad)
    return jax.tree.map(jnp.subtract, project(trial), y)


class _OnColumns(eqx.Module):
    """The projection of positions ``(n, d)`` for PGD, which hands optimistix their columns
    (see the module docstring). Its arc is computed on the rows (computed column by
    column, then stacked for the projection, the step was slower)."""

    project: Callable  # a bound method of the Problem: a pytree, not static

    def arc(self, y, grad, step_size):
        x = _rows(y)
        return _columns(self.project(x - step_size * _rows(grad)) - x)


def _columns(x: Float[Array, "n d"]) -> tuple[Float[Array, " n"], ...]:
    return tuple(x[:, c] for c in range(x.shape[1]))


def _rows(columns: tuple[Float[Array, " n"], ...]) -> Float[Array, "n d"]:
    return jnp.stack(columns, axis=1)


def _struct(f):
    return jax.ShapeDtypeStruct(f.shape, f.dtype)
