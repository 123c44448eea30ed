"""Segmentation: densities to labels (thesis 3.a)."""

from __future__ import annotations

import numbers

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
        if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real) \
                or not np.isfinite(float(v)):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    t_in = float(t_in)
    t_out = None if t_out is None else float(t_out)
    t_max = None if t_max is None else float(t_max)
    if t_out is not None and t_out > t_in:
        raise ValueError(f"thresholds out of order: t_out={t_out} > t_in={t_in}")
    if t_max is not None and t_max < t_in:
        raise ValueError(f"thresholds out of order: t_max={t_max} < t_in={t_in}")
    return t_in, t_out, t_max


def threshold(values: Float[np.ndarray, " ..."], spec: float | str, *, bins: int = 256) -> float:
    """A threshold for :func:`segment` computed from the densities ``values``.

    ``spec``: a number (returned as it is), a percentile of the values (``"60%"``), or
    ``"otsu"``: Otsu's threshold, the centre of the bin of a ``bins``-bin histogram over the
    values' range that maximises the variance between the values below and above it (as
    ``skimage.filters.threshold_otsu`` computes it for float images); a constant volume's
    value for a constant volume. NaNs in ``values`` are refused.
    """
    if isinstance(spec, numbers.Real) and not isinstance(spec, bool | np.bool_):
        if not np.isfinite(float(spec)):
            raise ValueError(f"a threshold must be finite, got {spec!r}")
        return float(spec)
    text = str(spec).strip().lower()
    v = np.asarray(values, np.float64).ravel()
    if v.size == 0 or np.isnan(v).any():
        raise ValueError("threshold needs densities without NaN (and at least one)")
    if text == "otsu":
        if v.min() == v.max():
            return float(v.min())
        counts, edges = np.histogram(v, bins=bins, range=(v.min(), v.max()))
        centres = (edges[:-1] + edges[1:]) / 2
        w1, w2 = np.cumsum(counts), np.cumsum(counts[::-1])[::-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            m1 = np.cumsum(counts * centres) / w1
            m2 = (np.cumsum((counts * centres)[::-1]) / w2[::-1])[::-1]
        between = w1[:-1] * w2[1:] * (m1[:-1] - m2[1:]) ** 2
        return float(centres[np.nanargmax(between)])
    if text.endswith("%"):
        try:
            q = float(text[:-1])
        except ValueError:
            q = np.nan
        if 0 <= q <= 100:
            return float(np.percentile(v, q))
    raise ValueError(f"threshold {spec!r}: a finite number, a percentile between 0% and "
                     "100% such as '60%', or 'otsu'")


def as_native(a: np.ndarray) -> np.ndarray:
    """``a`` in native byte order, float16 as float32 (``a`` itself when it is already):
    the compiled (numba) passes take neither float16 nor another byte order, as NIfTI and
    DICOM files may hold."""
    if a.dtype == np.float16:
        return a.astype(np.float32)
    return a if a.dtype.isnative else a.astype(a.dtype.newbyteorder("="))


def _threshold(t: float, dtype: np.dtype, up: bool):
    """``t`` in the densities' ``dtype`` when that is a float narrower than float64, rounded
    up (``up``) or down to a number of that dtype, so that ``d >= t`` (``d <= t``) compared
    there gives the float64 answer; otherwise ``t`` itself (NumPy compares in float64)."""
    if not np.issubdtype(dtype, np.floating) or np.finfo(dtype).bits >= 64:
        return t
    with np.errstate(over="ignore"):
        r = dtype.type(t)
    if (float(r) < t) if up else (float(r) > t):
        r = np.nextafter(r, dtype.type(np.inf if up else -np.inf))
    return r


def segment(
    densities: Float[np.ndarray, ...], t_in: float, t_out: float | None = None,
    t_max: float | None = None,
) -> Int8[np.ndarray, ...]:
    """Label each density inside (1), outside (0) or unknown (-1).

    - inside: ``d >= t_in`` (and ``d <= t_max`` when ``t_max`` is given);
    - outside: ``d <= t_out``, or ``d > t_max`` (too dense counts as outside);
    - unknown: ``t_out < d < t_in``.

    ``t_out=None`` means a binary segmentation: ``d >= t_in`` inside, otherwise outside.
    When ``t_out == t_in`` a density equal to both is inside.

    The numbers decide, not their dtype: densities and thresholds are compared as exact
    values (in float64), so a float32 density 0.7 (0.699999988) is below a threshold of 0.7.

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
    inside = np.asarray(d >= _threshold(t_in, d.dtype, up=True))
    if t_max is not None:
        t_max = _threshold(t_max, d.dtype, up=False)
        inside &= d <= t_max
    labels = inside.view(np.int8)  # INSIDE 1, else OUTSIDE 0
    if t_out is not None:
        outside = d <= _threshold(t_out, d.dtype, up=False)
        if t_max is not None:
            outside |= d > t_max
        labels[~(inside | outside)] = UNKNOWN
    return labels
