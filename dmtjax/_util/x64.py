"""float64 where the input is float64, without turning JAX's x64 mode on globally."""

import contextlib

import jax
import numpy as np


def x64_for(*arrays) -> contextlib.AbstractContextManager:
    """Enable JAX's x64 for the duration of a call when any input is float64."""
    wide = any((getattr(a, "dtype", None) or np.asarray(a).dtype) == np.float64 for a in arrays)
    return jax.enable_x64(True) if wide else contextlib.nullcontext()
