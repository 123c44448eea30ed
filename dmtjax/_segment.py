"""Segmentation: densities to labels (thesis 3.a)."""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int8

INSIDE, OUTSIDE, UNKNOWN = 1, 0, -1


def check_thresholds(t_in, t_out=None, t_max=None) -> tuple[float, float | None, float | None]:
    """Validate the thresholds; return them as floats (or None)."""
    vals = {"t_in": t_in, "t_out": t_out, "t_max": t_max}
    for name, v in vals.items():
        if v is None:
            if name == "t_in":
                raise ValueError("t_in is required")
            continue
        if not np.isscalar(v) or not np.isfinite(float(v)):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    t_in = float(t_in)
    t_out = None if t_out is None else float(t_out)
    t_max = None if t_max is None else float(t_max)
    if t_out is not None and t_out > t_in:
        raise ValueError(f"thresholds out of order: t_out={t_out} > t_in={t_in}")
    if t_max is not None and t_max < t_in:
        raise ValueError(f"thresholds out of order: t_max={t_max} < t_in={t_in}")
    return t_in, t_out, t_max


def segment(
    densities: Float[np.ndarray, "..."], t_in: float, t_out: float | None = None,
    t_max: float | None = None,
) -> Int8[np.ndarray, "..."]:
    """Label each density inside (1), outside (0) or unknown (-1).

    - inside: ``d >= t_in`` (and ``d <= t_max`` when ``t_max`` is given);
    - outside: ``d <= t_out``, or ``d > t_max`` (too dense counts as outside);
    - unknown: ``t_out < d < t_in``.

    ``t_out=None`` means a binary segmentation: ``d >= t_in`` inside, otherwise outside.
    When ``t_out == t_in`` a density equal to both is inside.

    Args:
        densities: array of any shape, finite.
        t_in: densities ``>= t_in`` are inside.
        t_out: densities ``<= t_out`` are outside (``None``: binary, below ``t_in``).
        t_max: densities ``> t_max`` are outside too (``None``: no upper threshold).

    Returns:
        int8 array of the same shape.
    """
    t_in, t_out, t_max = check_thresholds(t_in, t_out, t_max)
    d = np.asarray(densities)
    if not np.issubdtype(d.dtype, np.number) or np.issubdtype(d.dtype, np.complexfloating):
        raise ValueError(f"densities must be real numbers, got dtype {d.dtype}")
    if d.size and not (np.isfinite(d.min()) and np.isfinite(d.max())):  # NaN propagates
        raise ValueError("densities contain NaN or inf")
    inside = np.asarray(d >= t_in)
    if t_max is not None:
        inside &= d <= t_max
    labels = inside.view(np.int8)  # INSIDE 1, else OUTSIDE 0
    if t_out is not None:
        outside = d <= t_out
        if t_max is not None:
            outside |= d > t_max
        labels[~(inside | outside)] = UNKNOWN
    return labels
