"""Accelerated projected gradient: FISTA with backtracking and adaptive restart.

Beck & Teboulle, SIAM J. Imaging Sci. 2 (2009), doi:10.1137/080716542; the gradient restart
of O'Donoghue & Candès, Found. Comput. Math. 15 (2015), doi:10.1007/s10208-013-9150-3.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import cpu as _host
from .base import AbstractSolver


class _FISTAState(eqx.Module):
    x: Any
    y: Any
    t: Any
    lipschitz: Any
    step_size: Any
    grad_x: Any = None  # quadratic criteria only: the gradients at x and y
    grad_y: Any = None


class FISTA(AbstractSolver):
    """FISTA (``solver="fista"``).

    Per step one trial: from the extrapolated point y, the projected step
    ``x = P(y - D^-1 g / L)``. If the quadratic upper bound (in the metric D) holds at x,
    the step is taken and L relaxed by ``shrink`` (so it can fall); otherwise x is
    rejected and L doubled, and the next step retries (as optimistix' searches do: one
    evaluation per step, no inner loop, which XLA runs slower). Momentum restarts whenever
    the step and the momentum disagree. The bound is tested with a tolerance of
    100 eps |f| (|g . dx| for quadratic criteria), so that in float32 rounding noise does
    not inflate L forever.

    For a quadratic criterion (``criterion.quadratic``: ``energy``, ``laplacian``,
    ``data`` and their sums) each step costs one gradient and no function value: the
    gradient is affine, so the gradient at ``y = x + beta (x - x_prev)`` is the same
    combination of the gradients at x and x_prev, and the bound's slack
    ``f(x) - f(y) - g_y . dx`` is exactly ``(g_x - g_y) . dx / 2``.

    ``precondition=True`` (default) takes D_i = 2 * (number of neighbours of vertex i), the
    diagonal of the energy criterion's Hessian. It is one number per vertex, so the
    projection in the metric D is still each vertex's Euclidean projection; for the energy
    the plain step with L = 1 is then exactly the Jacobi relaxation, and FISTA accelerates
    it (L <= 2 for the normalised graph Laplacian).

    On the CPU, for ``energy``, ``vector``, ``area``, ``bending``, ``laplacian``, ``angle`` and
    weighted sums of them, the same steps run as a compiled pass
    (:class:`dmtjax._smoothing.cpu.Accelerated`).

    ``lipschitz0`` is the first L; the default (None) is the curvature of the criterion
    along the first step, as a secant over a move of about one simplex edge (see
    ``init``), so that criteria of any scale (``vector`` is normalised by the number of
    vertices, ``energy`` is not) start with a useful step.
    An L too small costs one rejected step per doubling, one too large many slow steps
    (it falls by ``shrink`` per step), so the estimate is not inflated. (On the energy,
    L = 2 is the bound for the preconditioned Laplacian.)
    """

    lipschitz0: float | None = None
    shrink: float = 0.95
    precondition: bool = True

    def __check_init__(self):
        if self.lipschitz0 is not None and not 0 < float(self.lipschitz0) < float("inf"):
            raise ValueError(f"lipschitz0 must be a positive number or None, got "
                             f"{self.lipschitz0!r}")
        if not 0 < float(self.shrink) <= 1:
            raise ValueError(f"shrink must be in (0, 1], got {self.shrink!r}")

    def init(self, problem, x0):
        fx, grad = problem.value_and_grad(x0)
        metric = self._metric(problem, x0)
        lip = self.lipschitz0
        if lip is None:
            # The curvature along the first (preconditioned) step -v, as the secant of the
            # gradient over a move of the fastest vertex by the mean simplex edge h:
            # <v, g(x0) - g(x0 - s v)> / (s <v, Dv>), s = h / max |v|. For a quadratic it
            # is <v, Hv> / <v, Dv>, the exact line minimum, in the criterion's own units;
            # for others it is the mean curvature over that move, not the curvature at
            # x0, which is unbounded where a criterion is not smooth (``vector`` at a
            # vertex whose unit edge vectors sum to 0, as at symmetric starts on a
            # lattice: the first step would be some 1e-6 of its size). Where it is not
            # positive, the step s itself (1 / L = s moves the fastest vertex by h).
            v = grad / metric
            most = jnp.max(jnp.abs(v))
            s = problem.mean_edge() / jnp.where(most > 0, most, 1)
            dg = grad - jax.grad(problem.value)(x0 - s * v)
            curv = jnp.vdot(v, dg) / (s * jnp.vdot(v, metric * v))
            lip = jnp.where(curv > 0, curv, jnp.where(most > 0, 1 / s, 1.0))
        lip = jnp.asarray(lip, x0.dtype)
        one = jnp.ones((), x0.dtype)
        if not getattr(problem.criterion, "quadratic", False):
            grad = None
        return _FISTAState(x0, x0, one, lip, 1 / lip, grad, grad)

    def _metric(self, problem, x):
        if not self.precondition:
            return jnp.ones((x.shape[0], 1), x.dtype)
        deg = jnp.sum(jnp.asarray(problem.mesh.neighbors) >= 0, axis=1)
        return 2.0 * jnp.maximum(deg, 1).astype(x.dtype)[:, None]

    def step(self, problem, state):
        y, lip = state.y, state.lipschitz
        eps = 100 * jnp.finfo(y.dtype).eps
        metric = self._metric(problem, y)
        if state.grad_y is None:
            fy, gy = problem.value_and_grad(y)
        else:
            gy = state.grad_y
        x = problem.project(y - gy / (metric * lip))
        dx = x - y
        gx = None if state.grad_y is None else problem.value_and_grad(x)[1]
        dots = [dx * metric * dx, gy * dx, (y - x) * (x - state.x)]
        if gx is not None:
            dots.append((gx - gy) * dx)
        dots = _sums(dots)
        model, slope, restart = 0.5 * lip * dots[0], dots[1], dots[2] > 0
        if gx is None:
            ok = problem.value(x) <= fy + slope + model + eps * jnp.abs(fy)
        else:
            ok = 0.5 * dots[3] <= model + eps * jnp.abs(slope)
        t_new = (1 + jnp.sqrt(1 + 4 * state.t**2)) / 2
        t_new = jnp.where(restart, jnp.ones_like(t_new), t_new)
        beta = jnp.where(restart, 0.0, (state.t - 1) / t_new)
        y_new = x + beta * (x - state.x)  # the extrapolated point need not be feasible
        keep = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
        grads = (None, None)
        if state.grad_y is not None:
            grads = (keep(gx, state.grad_x), keep(gx + beta * (gx - state.grad_x), gy))
        lip = jnp.where(ok, lip * self.shrink, 2 * lip)
        return _FISTAState(keep(x, state.x), keep(y_new, y), keep(t_new, state.t), lip,
                           1 / lip, *grads)

    def on_host(self, tables, x0, terms=None):
        if terms is None:  # (relax's steps)
            return None
        return _host.Accelerated(tables, x0, self, terms)


def _sums(arrays: list) -> list:
    """The sums of the ``(n, d)`` ``arrays``, column by column: reductions of ``(n,)``
    columns, which XLA:CPU fuses with the products they sum. (Stacked and summed in one
    reduction, the products were written out and read back; an ``(n, 3)`` array's
    reduction XLA:CPU hands to YNNPACK, slower still inside the compiled loop. One
    variadic reduction was as fast on one device, but XLA's SPMD partitioner all-gathered
    its operands.)"""
    return [sum(jnp.sum(a[:, c]) for c in range(a.shape[1])) for a in arrays]
