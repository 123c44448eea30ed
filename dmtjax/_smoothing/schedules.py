"""The relaxations' scalar decisions, written once for both backends: the JAX loop calls
them with ``xp=jax.numpy`` inside its step, the CPU pass with ``xp=numpy`` between two
phases of its threads."""

import jax.numpy as jnp


def estimate_due(count, xp=jnp):
    """Whether SOR estimates the Rayleigh quotient at step ``count``: every other step for
    the first 24 steps, then every 8th (each estimate is one more gather and reduction,
    a fraction of a sweep, and the smallest quotient is mostly found early). The one
    schedule of both backends (``xp``: jax.numpy in the loop, numpy on the host)."""
    return (count % 2 == 1) & ((count < 24) | (count % 8 == 1))


def omega_from(quotient, scale, most, xp=jnp):
    """SOR's omega from the smallest Rayleigh quotient so far: Young's factor
    ``2 / (1 + sqrt(1 - mu^2))`` with ``mu = 1 - q``, ``q = scale * quotient`` clipped to
    [0, 1], omega clipped to [1, most]; in the dtype of ``quotient`` (both backends)."""
    one = xp.ones_like(quotient)
    q = xp.clip(scale * quotient, 0 * one, one)
    return xp.clip(2 * one / (one + xp.sqrt(q * (2 * one - q))), one, most * one)
