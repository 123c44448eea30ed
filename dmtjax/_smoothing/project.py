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
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._util.x64 import x64_for
from .projection import shrink as shrunk

METHODS = ("exact", "thesis")


def barycentric(
    x: Float[ArrayLike, "n d"], simplices: Float[ArrayLike, "n d+1 d"]
) -> Float[Array, "n d+1"]:
    """Barycentric coordinates of each ``x[i]`` with respect to ``simplices[i]``.

    Returns ``(n, d+1)`` coordinates ``lam`` with ``sum(lam) == 1`` and
    ``x[i] == sum_j lam[i, j] * simplices[i, j]``. A degenerate simplex (zero volume) gets
    finite but meaningless coordinates (NaN-free, also under ``jax.grad``).
    """
    with x64_for(x, simplices):
        return _barycentric(*_check(x, simplices))


@jax.jit
def _barycentric(x: Float[Array, "n d"], s: Float[Array, "n d+1 d"]) -> Float[Array, "n d+1"]:
    return _barycentric_rel(x - s[:, 0], s - s[:, :1])[0]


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
    with x64_for(x, simplices):
        dtype = jnp.asarray(x).dtype
        x, s = _check(x, simplices)
        d = x.shape[1]
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        margin = float(margin)
        if not 0.0 <= margin < 1.0 / (d + 1):
            raise ValueError(
                f"margin must satisfy 0 <= margin < 1/(d+1) = {1 / (d + 1):.6g}, got {margin}"
            )
        y = _project(x, s, margin, method, margin > 0)
        return y.astype(dtype) if jnp.issubdtype(dtype, jnp.floating) else y


@functools.partial(jax.jit, static_argnums=(3, 4))  # margin is traced: one compile for all
def _project(x: Float[Array, "n d"], s: Float[Array, "n d+1 d"], margin, method: str, shrink: bool):
    c0 = s[:, 0]
    r, e = x - c0, s - c0[:, None]  # relative to corner 0
    o = jnp.zeros_like(c0)
    if shrink:  # shrink about the centroid: then lam >= margin <=> shrunk lam >= 0
        e = shrunk(e, margin)
        o = e[:, 0]  # relative to the shrunk corner 0 (at c0 + o)
        r, e = r - o, e - o[:, None]
    if method == "exact":
        y = _closest_rel(r, e)
    else:
        y = _thesis_rel(r, e, passes=2)  # "run the bounding a second time"
    lam, nonflat = _barycentric_rel(r, e)
    inside = jnp.all(lam >= 0, axis=1) & nonflat
    return jnp.where(inside[:, None], x, c0 + (o + y))  # points inside: bit for bit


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
    """Barycentric coordinates ``(n, d+1)`` of ``r`` in the simplex ``e``, by Cramer's rule on
    the edge matrix; and ``(n,)`` True where the simplex is not flat.

    Convention for all ``*_rel`` helpers: coordinates relative to corner 0, ``e[:, 0] == 0``.
    """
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


def _onto_segment(r: Float[Array, "... d"], a: Float[Array, "... d"], b: Float[Array, "... d"]):
    """Projection of ``r`` onto the line through ``a`` and ``b``; True where it is in [a, b]."""
    u = b - a
    uu = _dot(u, u)
    t = _dot(r - a, u) / _safe(uu)
    return a + t[..., None] * u, (t >= 0) & (t <= 1) & (uu > 0)


def _onto_triangle(r: Float[Array, "... 3"], a: Float[Array, "... 3"], b, c):
    """Projection of ``r`` onto the plane through ``a, b, c`` (3D); True where it is in the
    triangle. Uses the normal ``(b - a) x (c - a)`` rather than a Gram matrix: no squared
    condition number for thin triangles."""
    u, v, q = b - a, c - a, r - a
    nrm = jnp.cross(u, v)
    nn = _dot(nrm, nrm)
    l1, l2 = _dot(jnp.cross(q, v), nrm) / _safe(nn), _dot(jnp.cross(u, q), nrm) / _safe(nn)
    ok = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1) & (nn > 0)
    return a + l1[..., None] * u + l2[..., None] * v, ok


def _candidates(
    r: Float[Array, "n d"], e: Float[Array, "n d+1 d"]
) -> tuple[Float[Array, "n m d"], Bool[Array, "n m"], Float[Array, "n d+1"]]:
    """The (unclipped) orthogonal projection of ``r`` onto the affine hull of each of the
    ``m`` faces in ``_faces(d)``, ``(n, m, d)``; ``(n, m)`` True where that projection lies
    in the closed face (and the face is not degenerate); the barycentric coordinates of
    ``r``. Faces of one size are done together (a small graph, quick to compile)."""
    n, d = r.shape
    lam, nonflat = _barycentric_rel(r, e)
    ys, oks = [r[:, None]], [(jnp.all(lam >= 0, axis=1) & nonflat)[:, None]]
    for k in range(d, 1, -1):  # triangles (3D), then edges
        idx = np.array([f for f in _faces(d) if len(f) == k])
        corners = [e[:, idx[:, i]] for i in range(k)]  # each (n, faces of size k, d)
        y, ok = (_onto_triangle if k == 3 else _onto_segment)(r[:, None], *corners)
        ys.append(y)
        oks.append(ok)
    ys.append(e)  # the corners
    oks.append(jnp.ones((n, d + 1), bool))
    return jnp.concatenate(ys, axis=1), jnp.concatenate(oks, axis=1), lam


def _closest_rel(r: Float[Array, "n d"], e: Float[Array, "n d+1 d"]) -> Float[Array, "n d"]:
    """Exact closest point: the nearest of the face projections that land in their face.

    The closest point lies in the relative interior of one face, where it equals the
    projection onto that face's affine hull; every other feasible candidate is a point of
    the simplex, hence no nearer. Corners are always feasible. Ties (a point on a facet:
    "the simplex" and the facet both at distance 0) go to the larger face, which comes first.
    """
    y, ok, _ = _candidates(r, e)
    d2 = jnp.where(ok, _dot(y - r[:, None], y - r[:, None]), jnp.inf)
    return _take(y, jnp.argmin(d2, axis=1))


@functools.cache
def _thesis_table(d: int) -> np.ndarray:
    """Index into ``_faces(d)`` for each bit mask of violated facets (bit j: facet j): the
    face of the corners opposite no violated facet. Mask 0 and the impossible all-violated
    mask give face 0, the simplex itself (the point is kept)."""
    table = np.zeros(2 ** (d + 1), np.int32)
    for i, f in enumerate(_faces(d)[1:], start=1):
        table[sum(1 << j for j in range(d + 1) if j not in f)] = i
    return table


def _thesis_rel(r: Float[Array, "n d"], e: Float[Array, "n d+1 d"], passes: int):
    """The thesis' bounding (section 5.2), ``passes`` times.

    In each pass a point outside the simplex (some ``lam < 0``) "violates" every facet it is
    outside of or *on*, and is projected orthogonally, not clipped, onto the affine hull of
    the corners opposite no violated facet (one violated facet: its plane; two: the line
    where they meet; three: their common corner). Points inside are unchanged.

    "On" is ``lam[j] <= 0``, and also every facet the previous pass projected onto: the
    point is on those by construction (the thesis' own argument), while its computed
    coordinate there is only 0 up to rounding (which for a far point and a thin simplex
    can exceed any fixed tolerance).
    """
    on = jnp.zeros((r.shape[0], r.shape[1] + 1), bool)
    table = jnp.asarray(_thesis_table(r.shape[1]))
    for _ in range(passes):
        y, _, lam = _candidates(r, e)
        on = ((lam <= 0) | on) & jnp.any(lam < 0, axis=1, keepdims=True)
        mask = jnp.sum(jnp.where(on, 1 << jnp.arange(lam.shape[1]), 0), axis=1)
        r = _take(y, table[mask])
    return r


def _take(y: Float[Array, "n m d"], i: Int[Array, " n"]) -> Float[Array, "n d"]:
    return jnp.take_along_axis(y, i[:, None, None], axis=1)[:, 0]


def _dot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b, axis=-1)


def _cross2(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


__all__ = ["barycentric", "project"]
