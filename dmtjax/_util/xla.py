"""What XLA:CPU's fusion needs told: where an array must be computed once."""

import jax.numpy as jnp
from jaxtyping import Array


def materialised(a: Array) -> Array:
    """``a`` as it is, computed once: written by a scatter, which XLA does not fuse into
    its consumers. Fused into each of several consumers (a gather, a reduction, another
    elementwise expression), an expensive array is recomputed in every one, from all its
    inputs, and compiled into each. (``jax.lax.optimization_barrier`` on the projection's
    result left the compiled loop as it was: XLA:CPU still fused it into each consumer.)"""
    idx = jnp.arange(a.shape[0])
    return jnp.zeros_like(a).at[idx].set(a, unique_indices=True, indices_are_sorted=True)
