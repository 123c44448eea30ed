"""Keeping each vertex inside its own simplex: exact closest point, or the thesis' bounding.

Write ``n`` points in dimension ``d`` (2 or 3). Each point ``x[i]`` has its own simplex
``simplices[i]``, the ``(d+1, d)`` coordinates of its corners (a triangle in 2D, a
tetrahedron in 3D). Corner ``j`` has barycentric coordinate ``lam[j]``; facet ``j`` is the
facet opposite corner ``j`` (where ``lam[j] == 0``). Corners are normally ordered positively
(``det(c1 - c0, ..., cd - c0) > 0``) but nothing here depends on the orientation.

Everything is computed in coordinates relative to corner 0 of each simplex, so float32 stays
accurate for small simplices far from the origin. See ``docs/projection.md``.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

METHODS = ("exact", "thesis")


def barycentric(
    x: Float[ArrayLike, "n d"], simplices: Float[ArrayLike, "n d+1 d"]
) -> Float[Array, "n d+1"]:
    """Barycentric coordinates of each ``x[i]`` with respect to ``simplices[i]``.

    Returns ``(n, d+1)`` coordinates ``lam`` with ``sum(lam) == 1`` and
    ``x[i] == sum_j lam[i, j] * simplices[i, j]``. A degenerate simplex (zero volume) gets
    finite but meaningless coordinates (NaN-free, also under ``jax.grad``).
    """
    x, s = _check(x, simplices)
    c0 = s[:, 0]
    lam, _ = _barycentric_rel(x - c0, s - c0[:, None])
    return lam


def project(
    x: Float[ArrayLike, "n d"],
    simplices: Float[ArrayLike, "n d+1 d"],
    *,
    margin: float = 0.0,
    method: str = "exact",
) -> Float[Array, "n d"]:
    """Move each point ``x[i]`` into its own simplex ``simplices[i]``.

    Args:
        x: ``(n, d)`` points, d = 2 or 3.
        simplices: ``(n, d+1, d)`` corner coordinates of each point's simplex.
        margin: keep every barycentric coordinate ``>= margin``; a Python number with
            ``0 <= margin < 1/(d+1)``. The allowed region is the simplex shrunk about its
            centroid by the factor ``1 - (d+1) * margin``; ``margin=0`` is the closed simplex.
        method: ``"exact"``, the Euclidean closest point of the allowed region; or
            ``"thesis"``, the case-based bounding of the thesis (section 5.2) run twice, which
            is not the closest point and in 3D can end outside (see docs/projection.md).

    Returns:
        ``(n, d)`` points, in the floating dtype of ``x``. Jit-able (``margin`` and ``method``
        static) and differentiable: the gradient is finite everywhere for non-degenerate
        simplices, including points exactly inside, on facets, edges and corners.
    """
    x, s = _check(x, simplices)
    d = x.shape[1]
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    margin = float(margin)
    if not 0.0 <= margin < 1.0 / (d + 1):
        raise ValueError(
            f"margin must satisfy 0 <= margin < 1/(d+1) = {1 / (d + 1):.6g}, got {margin}"
        )
    return _project(x, s, margin, method)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _project(x: Float[Array, "n d"], s: Float[Array, "n d+1 d"], margin: float, method: str):
    d = x.shape[1]
    c0 = s[:, 0]
    r, e = x - c0, s - c0[:, None]  # relative to corner 0
    if margin > 0.0:  # shrink about the centroid: then lam >= margin <=> shrunk lam >= 0
        g = jnp.mean(e, axis=1, keepdims=True)
        e = g + (1.0 - (d + 1) * margin) * (e - g)
    if method == "exact":
        y = _closest_rel(r, e)
    else:
        y = _thesis_rel(_thesis_rel(r, e), e)  # "run the bounding a second time"
    return c0 + y


def _check(x, simplices) -> tuple[Array, Array]:
    x, s = jnp.asarray(x), jnp.asarray(simplices)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"x must have shape (n, d) with d = 2 or 3, got {x.shape}")
    n, d = x.shape
    if s.shape != (n, d + 1, d):
        raise ValueError(f"simplices must have shape (n, d+1, d) = {(n, d + 1, d)}, got {s.shape}")
    dtype = jnp.result_type(x, s, float)
    return x.astype(dtype), s.astype(dtype)


# --- the faces of a simplex and the projection onto each face's affine hull -----------------


@functools.cache
def _faces(d: int) -> tuple[tuple[int, ...], ...]:
    """All nonempty corner subsets, largest first: the simplex, its facets, ..., its corners.

    d=2: 1 + 3 + 3 = 7 faces; d=3: 1 + 4 + 6 + 4 = 15.
    """
    return tuple(f for k in range(d + 1, 0, -1) for f in itertools.combinations(range(d + 1), k))


def _safe(den: Array) -> Array:
    """``den`` with exact zeros replaced by 1 (the caller marks those results infeasible)."""
    return jnp.where(den == 0, 1, den)


def _barycentric_rel(
    r: Float[Array, "n d"], e: Float[Array, "n d+1 d"]
) -> tuple[Float[Array, "n d+1"], Bool[Array, " n"]]:
    """Barycentric coordinates ``(n, d+1)`` of ``r`` in the simplex ``e`` (``e[:, 0] == 0``),
    by Cramer's rule on the edge matrix; and ``(n,)`` True where the simplex is not flat."""
    if r.shape[1] == 2:
        u, v = e[:, 1], e[:, 2]
        det = _cross2(u, v)
        rest = jnp.stack([_cross2(r, v), _cross2(u, r)], axis=-1)
    else:
        u, v, w = e[:, 1], e[:, 2], e[:, 3]
        vw, wu, uv = jnp.cross(v, w), jnp.cross(w, u), jnp.cross(u, v)
        det = _dot(u, vw)
        rest = jnp.stack([_dot(r, vw), _dot(r, wu), _dot(r, uv)], axis=-1)
    rest = rest / _safe(det)[:, None]
    return jnp.concatenate([1 - rest.sum(-1, keepdims=True), rest], axis=-1), det != 0


def _candidates(
    r: Float[Array, "n d"], e: Float[Array, "n d+1 d"]
) -> tuple[Float[Array, "n m d"], Bool[Array, "n m"], Float[Array, "n d+1"]]:
    """Unclipped projection of ``r`` onto the affine hull of each face in ``_faces(d)``.

    Returns ``y`` ``(n, m, d)``; ``ok`` ``(n, m)``, True where that projection lies in its
    (closed, non-degenerate) face; and the barycentric coordinates ``(n, d+1)`` of ``r``.
    """
    n, d = r.shape
    faces = _faces(d)
    lam, flat_ok = _barycentric_rel(r, e)
    ys, oks = [r[:, None]], [(jnp.all(lam >= 0, axis=-1) & flat_ok)[:, None]]
    if d == 3:  # the 4 triangles: project onto the plane through a, along the normal u x v
        idx = np.array([f for f in faces if len(f) == 3])
        a = e[:, idx[:, 0]]
        u, v = e[:, idx[:, 1]] - a, e[:, idx[:, 2]] - a
        q = r[:, None] - a
        nrm = jnp.cross(u, v)
        nn = _dot(nrm, nrm)
        l1 = _dot(jnp.cross(q, v), nrm) / _safe(nn)
        l2 = _dot(jnp.cross(u, q), nrm) / _safe(nn)
        ys.append(a + l1[..., None] * u + l2[..., None] * v)
        oks.append((l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1) & (nn > 0))
    idx = np.array([f for f in faces if len(f) == 2])  # the edges a + t u, 0 <= t <= 1
    a, u = e[:, idx[:, 0]], e[:, idx[:, 1]] - e[:, idx[:, 0]]
    uu = _dot(u, u)
    t = _dot(r[:, None] - a, u) / _safe(uu)
    ys.append(a + t[..., None] * u)
    oks.append((t >= 0) & (t <= 1) & (uu > 0))
    ys.append(e)  # the corners
    oks.append(jnp.ones((n, d + 1), bool))
    return jnp.concatenate(ys, axis=1), jnp.concatenate(oks, axis=1), lam


def _closest_rel(r: Float[Array, "n d"], e: Float[Array, "n d+1 d"]) -> Float[Array, "n d"]:
    """Exact closest point: the nearest of the face projections that land in their face.

    The closest point lies in the relative interior of exactly one face, where it equals the
    projection onto that face's affine hull; every other feasible candidate is a point of
    the simplex, hence no nearer. Corners are always feasible. Ties (e.g. a point on a facet,
    candidate "the simplex" at distance 0) go to the larger face, which comes first.
    """
    y, ok, _ = _candidates(r, e)
    dist2 = jnp.where(ok, _dot(y - r[:, None], y - r[:, None]), jnp.inf)
    best = jnp.argmin(dist2, axis=1)
    return jnp.take_along_axis(y, best[:, None, None], axis=1)[:, 0]


@functools.cache
def _thesis_table(d: int) -> np.ndarray:
    """Face index in ``_faces(d)`` for each bit mask of violated facets (bit j: facet j).

    Violating facets V means projecting onto the affine hull of the corners not in V (one
    facet: its plane; two: the line where they meet; three: their common corner). Mask 0
    and the impossible all-violated mask map to face 0 (the point itself).
    """
    table = np.zeros(2 ** (d + 1), np.int32)
    for i, f in enumerate(_faces(d)):
        table[sum(1 << j for j in range(d + 1) if j not in f)] = i
    table[-1] = 0
    return table


def _thesis_rel(r: Float[Array, "n d"], e: Float[Array, "n d+1 d"]) -> Float[Array, "n d"]:
    """One pass of the thesis' bounding (section 5.2).

    A point outside the simplex (some ``lam < 0``) "violates" every facet it is outside of
    or *on*; "on" means ``lam[j] <= sqrt(eps)`` of the dtype, so that a point just projected
    onto a facet counts as on it despite rounding. It is then projected onto the affine
    hull of the unviolated corners (orthogonally, not clipped). Points inside are unchanged.
    """
    y, _, lam = _candidates(r, e)
    tol = float(np.sqrt(np.finfo(r.dtype).eps))
    bits = jnp.sum(jnp.where(lam <= tol, 1 << jnp.arange(lam.shape[1]), 0), axis=1)
    mask = jnp.where(jnp.any(lam < 0, axis=1), bits, 0)
    best = jnp.asarray(_thesis_table(r.shape[1]))[mask]
    return jnp.take_along_axis(y, best[:, None, None], axis=1)[:, 0]


def _dot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b, axis=-1)


def _cross2(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


__all__ = ["barycentric", "project"]
