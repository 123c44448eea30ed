"""The thesis' relaxation as a solver, so that it appears in the same tables, and its
over-relaxed (SOR) variant."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ..._criteria import host as _kernels
from .. import cpu as _host
from ..neighbours import neighbour_sum, padded, step_fn
from ..schedules import estimate_due, omega_from
from .base import AbstractSolver

SCHEDULES = ("jacobi", "gauss-seidel")
PROJECTIONS = ("exact", "thesis")


def check_relaxation(schedule: str, projection: str, relaxation) -> None:
    """ValueError unless the schedule and projection are known and the relaxation factor
    converges: in (0, 1] for Jacobi (its iteration has eigenvalues down to 1 - 2 omega on
    a bipartite dual graph, so omega > 1 diverges), in (0, 2) for Gauss-Seidel (SOR)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
    hi = 1.0 if schedule == "jacobi" else 2.0
    try:
        ok = 0.0 < float(relaxation) < hi or (hi == 1.0 and float(relaxation) == 1.0)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        interval = "(0, 1]" if hi == 1.0 else "(0, 2)"
        raise ValueError(f"relaxation must be in {interval} for schedule {schedule!r}, got "
                         f"{relaxation!r}")


class _RelaxState(eqx.Module):
    x: Any  # Jacobi: mesh order; Gauss-Seidel: class order (see neighbours.topology)
    step_size: Any  # the relaxation factor omega


class Relax(AbstractSolver):
    """Constrained relaxation (``solver="relax"``), see :func:`dmtjax.relax`.

    It moves vertices to their neighbours' centroid whatever the criterion: it is the
    baseline. Its defaults are :func:`dmtjax.relax`'s (the thesis' Jacobi schedule); with
    ``schedule="gauss-seidel"`` and the exact projection it is exact block-coordinate
    descent on the ``energy`` criterion.

    Fields: ``schedule`` (``"jacobi"``, default, or ``"gauss-seidel"``), ``relaxation`` (the
    factor omega: (0, 1] for Jacobi, (0, 2) for Gauss-Seidel), ``projection``
    (``"exact"`` or ``"thesis"``).
    """

    schedule: str = eqx.field(static=True, default="jacobi")
    relaxation: float = eqx.field(static=True, default=1.0)
    projection: str = eqx.field(static=True, default="exact")

    def __check_init__(self):
        check_relaxation(self.schedule, self.projection, self.relaxation)

    def tables(self):
        return ((self.schedule, self.projection),)

    def _topo(self, problem):
        return problem.tables[self.schedule, self.projection]

    def init(self, problem, x0):
        x = x0 if self.schedule == "jacobi" else x0[self._topo(problem)["order"]]
        return _RelaxState(x, jnp.asarray(self.relaxation, x0.dtype))

    def step(self, problem, state):
        step = step_fn(self.schedule, self.projection, float(self.relaxation), ordered=True)
        return _RelaxState(step(state.x, self._topo(problem)), state.step_size)

    def on_host(self, tables, x0, terms=None):
        if self.projection != "exact" or not _kernels.energy_only(terms):
            return None
        return _host.Relaxation(tables, x0, self.schedule, self.relaxation)

    def positions(self, problem, state):
        if self.schedule == "jacobi":
            return state.x
        return state.x[self._topo(problem)["inverse"]]


class _SORState(eqx.Module):
    xc: Any  # class order
    xc_prev: Any  # class order, before the last step
    quotient: Any  # the smallest Rayleigh quotient of a step so far
    step_size: Any  # the omega of the last step
    count: Any  # steps taken


class SOR(AbstractSolver):
    r"""Projected successive over-relaxation (``solver="sor"``): the Gauss-Seidel
    relaxation with every move lengthened by a factor omega in [1, 2),
    ``x_i <- P_i(x_i + omega (centroid_i - x_i))``, one colour class at a time.

    On the ``energy`` criterion each update with omega = 1 is the exact minimum over
    vertex i; over-relaxing it is Young's SOR, projected as in Cryer (SIAM J. Control 9,
    1971, doi:10.1137/0309028) for obstacle problems. With Young's factor
    ``omega* = 2 / (1 + sqrt(1 - mu^2))``, mu the spectral radius of the Jacobi relaxation
    on the free coordinates, the steps needed grow like the square root of those of
    Gauss-Seidel rather than like them.
    For other criteria this is still the energy's relaxation (a smoothing heuristic, as
    :class:`Relax` is): it does not minimise them.

    ``relaxation=None`` (default) chooses omega online: mu = 1 - ``quotient_scale`` * q,
    with q the smallest Rayleigh quotient ``(d^T H d) / (d^T D d)`` of the steps d taken
    so far (H the energy's Hessian, D its diagonal), estimated every other step for the
    first 24 steps and every 8th after: each estimate costs one more neighbour gather, and
    the smallest quotient is mostly found early. Once the active constraints settle, the
    steps move free coordinates only, so q is at least the smallest eigenvalue of
    ``D^-1 H`` there; but a step mixes several slow modes, and q came out well above that
    eigenvalue (against a sparse eigensolver), hence the default scale 0.5, which took
    fewer sweeps to a 1e-6 gap on the energy than 1 on every mesh tried (balls, a torus,
    an ellipsoid, a 2D ellipse, the EPI scan with an unknown band, the MNI152 template).
    A fixed omega does better only where it is tuned, and the optimum is sharp and moves
    from mesh to mesh. omega starts at 1 (a Gauss-Seidel sweep). (Hageman & Young,
    *Applied Iterative Methods*, 1981, ch. 9, adapt omega from ratios of successive step
    norms instead; on these meshes that lagged far behind.)
    A fixed ``relaxation`` in (0, 2) skips the estimate.
    """

    relaxation: float | None = eqx.field(static=True, default=None)
    max_relaxation: float = eqx.field(static=True, default=1.98)
    quotient_scale: float = eqx.field(static=True, default=0.5)

    def __check_init__(self):
        if self.relaxation is not None and not 0.0 < self.relaxation < 2.0:
            raise ValueError(f"relaxation must be in (0, 2) or None, got {self.relaxation}")
        if not 0.0 < self.quotient_scale <= 1.0:
            raise ValueError(f"quotient_scale must be in (0, 1], got {self.quotient_scale}")
        if not 1.0 <= self.max_relaxation < 2.0:
            raise ValueError(f"max_relaxation must be in [1, 2), got {self.max_relaxation}")

    def tables(self):
        return (("gauss-seidel", "exact"),)

    def init(self, problem, x0):
        topo = problem.tables["gauss-seidel", "exact"]
        omega = 1.0 if self.relaxation is None else self.relaxation
        xc = x0[topo["order"]]
        no_estimate = jnp.full((), jnp.inf, x0.dtype)  # omega = 1 until the first one
        return _SORState(xc, xc, no_estimate, jnp.asarray(omega, x0.dtype),
                         jnp.zeros((), jnp.int32))

    def positions(self, problem, state):
        return state.xc[problem.tables["gauss-seidel", "exact"]["inverse"]]

    def on_host(self, tables, x0, terms=None):
        if not _kernels.energy_only(terms):
            return None
        return _host.SuccessiveOverRelaxation(tables, x0, self)

    def step(self, problem, state):
        omega, quotient = state.step_size, state.quotient
        if self.relaxation is None:
            topo = problem.tables["gauss-seidel", "exact"]
            quotient = jax.lax.cond(estimate_due(state.count), self._quotient,
                                    lambda s, t, g: s.quotient, state, topo["table"],
                                    topo["deg"])
            dtype = state.xc.dtype
            omega = omega_from(quotient.astype(dtype), jnp.asarray(self.quotient_scale, dtype),
                               jnp.asarray(self.max_relaxation, dtype))
        topo = problem.tables["gauss-seidel", "exact"]
        xc = step_fn("gauss-seidel", "exact", omega, ordered=True)(state.xc, topo)
        return _SORState(xc, state.xc, quotient, omega, state.count + 1)

    @staticmethod
    def _quotient(state, table, deg):
        """min(state.quotient, Rayleigh quotient of the last step); ``table`` the
        neighbours in class order (n for none), ``deg`` their counts."""
        # From the last step, both inputs here: computed after the sweep, XLA would fuse
        # the sweep into the gather below and recompute it per neighbour (slower).
        d = state.xc - state.xc_prev
        nsum = neighbour_sum(padded(d), table)
        # d^T L d / d^T deg d, both sums in one reduction (two are several times slower).
        dd, dnd = jnp.sum(jnp.stack([deg * d * d, d * nsum], -1), axis=(0, 1))
        q = (dd - dnd) / jnp.where(dd > 0, dd, 1)
        return jnp.where(dd > 0, jnp.minimum(state.quotient, q), state.quotient)
