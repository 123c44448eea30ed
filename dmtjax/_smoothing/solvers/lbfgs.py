"""An unconstrained quasi-Newton solver on a reparametrisation that keeps vertices inside.

Each vertex is ``x_i = sum_k w_ik c_ik`` over the corners of its (shrunk) simplex with
``w_i = softmax(theta_i)``: every theta gives a feasible x, so optimistix' BFGS can run
unconstrained. A vertex on the boundary needs theta -> infinity, so this converges slowly
where constraints are active: it is here for comparison. Limited-memory BFGS: the dense
inverse Hessian of BFGS would be (4n)^2 numbers.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ..project import _barycentric
from .base import AbstractSolver


class _BFGSState(eqx.Module):
    x: Any
    theta: Any
    inner: Any
    step_size: Any
    scale: Any


def _positions(theta, corners):
    return jnp.einsum("nk,nkd->nd", jax.nn.softmax(theta, axis=-1), corners)


def _fn(theta, args):
    problem, scale = args
    return scale * problem.value(_positions(theta, problem.corners())), None


class BFGS(AbstractSolver):
    """Limited-memory BFGS on softmax barycentric coordinates (``solver="lbfgs"`` or
    ``"bfgs"``; also ``dmtjax.solvers.LBFGS``).

    The criterion is scaled by ``1 / max|d f / d theta|`` at the start, so that the first
    step (along the gradient, step 1) changes the logits theta by at most 1 whatever the
    criterion's units; without it normalised criteria such as ``vector`` barely move.
    """

    history_length: int = 10

    def __check_init__(self):
        if int(self.history_length) != self.history_length or self.history_length < 1:
            raise ValueError(f"history_length must be a positive integer, got "
                             f"{self.history_length!r}")

    def _minimiser(self):
        return optx.LBFGS(rtol=0.0, atol=0.0, history_length=self.history_length)

    def init(self, problem, x0):
        lam = _barycentric(x0, problem.corners())
        theta = jnp.log(jnp.clip(lam, jnp.finfo(x0.dtype).tiny, None))
        g = jnp.max(jnp.abs(jax.grad(lambda t: _fn(t, (problem, 1.0))[0])(theta)))
        scale = jnp.where(g > 0, 1 / jnp.where(g > 0, g, 1), 1.0).astype(x0.dtype)
        f = jnp.zeros((), x0.dtype)
        inner = self._minimiser().init(_fn, theta, (problem, scale), {}, jax.ShapeDtypeStruct(
            f.shape, f.dtype), None, frozenset())
        return _BFGSState(x0, theta, inner, jnp.ones((), x0.dtype), scale)

    def step(self, problem, state):
        theta, inner, _ = self._minimiser().step(_fn, state.theta, (problem, state.scale), {},
                                                 state.inner, frozenset())
        x = _positions(theta, problem.corners())
        return _BFGSState(x, theta, inner, inner.search_state.step_size, state.scale)
