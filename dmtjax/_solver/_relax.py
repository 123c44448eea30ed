"""The thesis' relaxation as a solver, so that it appears in the same tables, and its
over-relaxed (SOR) variant."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from .._relax import neighbour_sum, padded, step_fn, topology
from ._base import AbstractSolver


class _RelaxState(eqx.Module):
    x: Any  # mesh order
    xc: Any  # Gauss-Seidel: class order (see dmtjax._relax.topology); else None
    topo: Any
    step_size: Any  # the relaxation factor omega used by the last step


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
        xc = x0[topo["order"]] if self.schedule == "gauss-seidel" else None
        return _RelaxState(x0, xc, topo, jnp.asarray(self.relaxation, x0.dtype))

    def step(self, problem, state):
        step = step_fn(self.schedule, "exact", self.relaxation, 0.0, ordered=True)
        if state.xc is None:
            return _RelaxState(step(state.x, state.topo), None, state.topo, state.step_size)
        xc = step(state.xc, state.topo)
        return _RelaxState(xc[state.topo["inverse"]], xc, state.topo, state.step_size)


class _SORState(eqx.Module):
    x: Any  # mesh order
    xc: Any  # class order
    xc_prev: Any  # class order, before the last step
    topo: Any
    table: Any  # (n, d+1) neighbours in class order, n for none
    deg: Any  # (n, 1) neighbour counts, class order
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
    Gauss-Seidel rather than like them (64³ ball: 21 against 122 sweeps to a 1e-6 gap).
    For other criteria this is still the energy's relaxation (a smoothing heuristic, as
    :class:`Relax` is): it does not minimise them.

    ``relaxation=None`` (default) chooses omega online: mu = 1 - ``quotient_scale`` * q,
    with q the smallest Rayleigh quotient ``(d^T H d) / (d^T D d)`` of the steps d taken
    so far (H the energy's Hessian, D its diagonal), estimated every other step. Once the
    active constraints settle, the steps move free coordinates only, so q is at least the
    smallest eigenvalue of ``D^-1 H`` there; but a step mixes several slow modes, and q
    came out about 2x that eigenvalue (64³ ball: 0.018 against 0.0096 from a sparse
    eigensolver), hence the default scale 0.5. Sweeps to a 1e-6 gap on the energy, scale
    1 against 0.5 (E* the best of 2000 steps): balls 64³ 31 / 25, 128³ 43 / 35; torus
    64³ 27 / 22; ellipsoid 64³ 32 / 25; 2D ellipse 400² 96 / 81; EPI scan with an
    unknown band 133 / 106; MNI152 template 23 / 18. A fixed omega does better only where
    it is tuned, and the optimum is sharp and moves from mesh to mesh (ball 64³: 1.6, 1.7,
    1.8, 1.9 take 30, 21, 29, 58 sweeps; the 2D ellipse 1.8, 1.85, 1.9, 1.95 take 144,
    99, 70, 105). omega starts at 1 (a Gauss-Seidel sweep); each estimate costs one more
    neighbour gather. (Hageman & Young, *Applied Iterative Methods*, 1981, ch. 9, adapt
    omega from ratios of successive step norms instead; on these meshes that lagged far
    behind.)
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

    def init(self, problem, x0):
        topo = topology(problem.mesh, "gauss-seidel", "exact", 0.0, x0.dtype, problem.prepared)
        table = topo["table"]
        deg = jnp.sum(table < table.shape[0], axis=1, keepdims=True).astype(x0.dtype)
        omega = 1.0 if self.relaxation is None else self.relaxation
        xc = x0[topo["order"]]
        no_estimate = jnp.full((), jnp.inf, x0.dtype)  # omega = 1 until the first one
        return _SORState(x0, xc, xc, topo, table, deg, no_estimate,
                         jnp.asarray(omega, x0.dtype), jnp.zeros((), jnp.int32))

    def step(self, problem, state):
        omega, quotient = state.step_size, state.quotient
        if self.relaxation is None:
            # Every other step: the estimate is one more gather (at every step, a 64^3
            # ball took 24 sweeps instead of 25, at 4.4 instead of 3.9 ms each).
            quotient = jax.lax.cond(state.count % 2 == 1, self._quotient,
                                    lambda s: s.quotient, state)
            q = jnp.clip(self.quotient_scale * quotient, 0.0, 1.0)
            omega = jnp.clip(2 / (1 + jnp.sqrt(q * (2 - q))), 1.0, self.max_relaxation)
            omega = omega.astype(state.xc.dtype)
        xc = step_fn("gauss-seidel", "exact", omega, 0.0, ordered=True)(state.xc, state.topo)
        return _SORState(xc[state.topo["inverse"]], xc, state.xc, state.topo, state.table,
                         state.deg, quotient, omega, state.count + 1)

    @staticmethod
    def _quotient(state):
        """min(state.quotient, Rayleigh quotient of the last step)."""
        # From the last step, both inputs here: computed after the sweep, XLA would fuse
        # the sweep into the gather below and recompute it per neighbour (2x slower).
        d = state.xc - state.xc_prev
        nsum = neighbour_sum(padded(d), state.table)
        # d^T L d / d^T deg d, both sums in one reduction (two measured 4x slower).
        dd, dnd = jnp.sum(jnp.stack([state.deg * d * d, d * nsum], -1), axis=(0, 1))
        q = (dd - dnd) / jnp.where(dd > 0, dd, 1)
        return jnp.where(dd > 0, jnp.minimum(state.quotient, q), state.quotient)
