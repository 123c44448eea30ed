"""Accelerated projected gradient: FISTA with backtracking and adaptive restart.

Beck & Teboulle, SIAM J. Imaging Sci. 2 (2009), doi:10.1137/080716542; the gradient restart
of O'Donoghue & Candès, Found. Comput. Math. 15 (2015), doi:10.1007/s10208-013-9150-3.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ._base import AbstractSolver


class _FISTAState(eqx.Module):
    x: Any
    y: Any
    t: Any
    lipschitz: Any
    step_size: Any


class FISTA(AbstractSolver):
    """FISTA (``solver="fista"``).

    Per step: from the extrapolated point y, the projected step ``P(y - g/L)`` with the
    Lipschitz estimate L doubled until the quadratic upper bound holds (and relaxed by
    ``shrink`` each step so it can also fall); momentum restarts whenever the step and the
    momentum disagree. The bound is tested with a tolerance of 100 eps |f|, so that in
    float32 rounding noise does not inflate L forever.
    """

    lipschitz0: float = 1.0
    shrink: float = 0.9
    max_backtracks: int = 30

    def init(self, problem, x0):
        one = jnp.ones((), x0.dtype)
        return _FISTAState(x0, x0, one, self.lipschitz0 * one, one / self.lipschitz0)

    def step(self, problem, state):
        y = state.y
        fy, gy = problem.value_and_grad(y)
        eps = jnp.finfo(y.dtype).eps

        def trial(lip):
            x = problem.project(y - gy / lip)
            dx = x - y
            bound = fy + jnp.vdot(gy, dx) + 0.5 * lip * jnp.vdot(dx, dx)
            return x, problem.value(x) <= bound + 100 * eps * jnp.abs(fy)

        def cond(c):
            return (~c[2]) & (c[3] < self.max_backtracks)

        def body(c):
            lip = 2 * c[0]
            x, ok = trial(lip)
            return lip, x, ok, c[3] + 1

        lip = state.lipschitz * self.shrink
        x, ok = trial(lip)
        lip, x, _, _ = jax.lax.while_loop(cond, body, (lip, x, ok, 0))
        t_new = (1 + jnp.sqrt(1 + 4 * state.t**2)) / 2
        restart = jnp.vdot(y - x, x - state.x) > 0
        t_new = jnp.where(restart, jnp.ones_like(t_new), t_new)
        beta = jnp.where(restart, 0.0, (state.t - 1) / t_new)
        y_new = problem.project(x + beta * (x - state.x))
        return _FISTAState(x, y_new, t_new, lip, 1 / lip)
