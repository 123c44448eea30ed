"""Smoothness criteria and smoothing energies on the dual mesh.

Every criterion is a pure function ``(positions, mesh, ...) -> scalar``: ``positions`` are
the ``(n, d)`` vertex positions (the variables), ``mesh`` a :class:`~dmtjax.DualMesh`
whose other fields give the fixed topology. The criteria are written with ``jnp``
operations on static shapes only and are ``jax.jit``-compiled with the mesh as a (traced)
argument, so they compile once per mesh shape and work inside a user's ``jit``, ``grad``
or ``vmap`` whether the mesh is closed over or passed in. They are differentiable with
respect to ``positions``; the result has the dtype of ``positions`` (float64 NumPy input
runs with JAX's x64 on for the call, as everywhere in dmtjax).

The thesis' criteria (chapter 4) are measurements: ``angle`` (larger is smoother),
``vector`` and ``energy`` (smaller is smoother). ``area``, ``laplacian``, ``bending`` and
``data`` are energies for optimisation (smaller is better). ``Term``/``Energy`` combine
them into weighted sums; ``get`` looks them up by name.

Padding: vertices with ``simplex_ids < 0`` (the internal padding of size classes,
:mod:`dmtjax._smoothing.buckets`) take no part in any criterion, and means (``angle``, ``vector``)
divide by the number of the others, so a padded mesh has the unpadded values (to the
rounding of a longer sum) and zero gradient at its padding.

Gradients: ``angle``, ``vector``, ``area``, ``laplacian`` and ``bending`` have theirs
written out once, in the same pass as the value (``jax.custom_jvp``): gathers over the
neighbour table (which lists every dual edge from both its ends) and over the rings,
sorted segment sums per ring, one scatter into the vertices at most, where autodiff would
scatter-add at every gather (the smoothing loop's cost per step). XLA fuses a value's
computation into each gather of it, so what a gather reads is computed once first: the
positions (the solvers' projection would otherwise run again at every gathered slot), and
per-ring coefficients (written by a scatter, which XLA does not fuse into its consumers).
Forward-over-reverse (Hessian-vector products) differentiates the written gradient; the
plain formulas they replace are the tests' reference (``tests/helpers.py``). The fixed
tables (the rings' slots, the pairs of rings at each dual edge) are computed from the
mesh's arrays: inside the smoothing loop they are loop-invariant (XLA hoists them out of
the loop), and they cost integer gathers and a few scatters, less than the gradient.

Degenerate input: two vertices may coincide (both projected onto the same point of a
shared facet), which gives zero-length edges. Every normalisation and norm here is
guarded with a double ``where``, so values and gradients stay finite there; the
convention each criterion takes for such an edge is written in its docstring.
"""

from __future__ import annotations

import functools
import inspect
import itertools
import math
import re
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Shaped

from .._mesh import DualMesh
from .._util.x64 import x64_for
from .._util.xla import materialised


def _float64_in_float64_out(fn):
    """Run ``fn`` with JAX's x64 on when ``positions`` (or, for :func:`iso_points`, the
    mesh) is float64, so that NumPy float64 input is not silently computed in float32."""

    @functools.wraps(fn)
    def call(first, *args, **kwargs):
        with x64_for(first.positions if isinstance(first, DualMesh) else first):
            return fn(first, *args, **kwargs)

    return call


# --------------------------------------------------------------------------------------
# Guarded helpers


class _Corners(NamedTuple):
    """2D: per vertex its two neighbours ``j0``, ``j1`` where it has exactly two dual
    edges and is real (``two``; elsewhere both are the vertex itself). Found from the
    neighbour table as the largest neighbour and the sum of the neighbours minus it."""

    j0: Int[Array, " n"]
    j1: Int[Array, " n"]
    two: Bool[Array, " n"]


def _corners(mesh: DualMesh) -> _Corners:
    nb = jnp.asarray(mesh.neighbors)
    valid = nb >= 0
    two = (jnp.sum(valid, axis=1) == 2) & _real(mesh)
    largest = jnp.max(nb, axis=1)
    own = jnp.arange(nb.shape[0], dtype=nb.dtype)
    other = jnp.sum(jnp.where(valid, nb, 0), axis=1) - largest
    return _Corners(jnp.where(two, largest, own), jnp.where(two, other, own), two)


def _corner_terms(x: Float[Array, "n 2"], corners: _Corners):
    """At each vertex the edges ``e0 = x_j0 - x``, ``e1 = x_j1 - x`` (zero where it has not
    two), ``cross(e0, e1)``, ``dot(e0, e1)`` and whether both edges have nonzero length
    (``ok``; ``cross`` and ``dot`` are 0 elsewhere)."""
    x = jax.lax.optimization_barrier(x)  # computed once, not inside the gathers
    e0, e1 = x[corners.j0] - x, x[corners.j1] - x
    cross = e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]
    dot = jnp.sum(e0 * e1, axis=-1)
    ok = corners.two & (cross * cross + dot * dot > 0)  # = |e0|^2 |e1|^2 > 0
    return e0, e1, jnp.where(ok, cross, 0), jnp.where(ok, dot, 0), ok


def _corner_gradient(d_cross, d_dot, e0, e1, corners: _Corners) -> Float[Array, "n 2"]:
    """The gradient with respect to the positions of ``sum_v (d_cross_v cross_v + d_dot_v
    dot_v)``: per vertex the parts along ``e0`` and ``e1``, added at ``j0`` and ``j1`` and
    taken from the vertex itself (one scatter per coordinate)."""
    g0 = jnp.stack([d_cross * e1[:, 1], -d_cross * e1[:, 0]], 1) + d_dot[:, None] * e1
    g1 = jnp.stack([-d_cross * e0[:, 1], d_cross * e0[:, 0]], 1) + d_dot[:, None] * e0
    n = e0.shape[0]
    return _vertex_sums([g0[:, 0], g0[:, 1], g1[:, 0], g1[:, 1]], [corners.j0, corners.j1],
                        n, 2) - g0 - g1


class _Rings(NamedTuple):
    """The fixed ring tables of a 3D mesh (integers, from the mesh's arrays: inside the
    smoothing loop they are loop-invariant). Per ring slot
    ``k``: its ring, its vertex ``a``, the vertex ``b`` of the next slot of the ring
    (cyclically), whether the segment ``(a, b)`` exists (not the missing closing segment
    of an open ring, nor padding), whether it has a fan triangle (``fan``: it exists and
    its ring has three slots or more; the triangle of a ring of two is identically zero,
    but computed, rounding would give it a unit normal of noise); per ring: its number
    of slots."""

    ring: Int[Array, " k"]
    a: Int[Array, " k"]
    b: Int[Array, " k"]
    active: Bool[Array, " k"]
    fan: Bool[Array, " k"]
    count: Int[Array, " p"]


def _rings(mesh: DualMesh) -> _Rings:
    offsets = jnp.asarray(mesh.ring_offsets)
    verts = jnp.asarray(mesh.ring_vertices)
    closed = jnp.asarray(mesh.ring_closed, dtype=bool)
    k = jnp.arange(verts.shape[0])
    count = jnp.diff(offsets)
    # Ring ids by repeating each id over its ring's slots (faster than a search).
    ring = jnp.repeat(jnp.arange(offsets.shape[0] - 1), count, total_repeat_length=k.shape[0])
    last = k + 1 == offsets[ring + 1]
    b = verts[jnp.where(last, offsets[ring], k + 1)]
    active = (~last | closed[ring]) & _real(mesh)[verts]  # padding slots: padding vertices
    return _Rings(ring, verts, b, active, active & (count[ring] >= 3), count)


def _ring_sums(v: Shaped[Array, "k ..."], rings: _Rings) -> Shaped[Array, "p ..."]:
    """Per ring, the sum of ``v`` over its slots (a sorted segment sum: the slots of a
    ring are contiguous)."""
    v = jax.lax.optimization_barrier(v)
    return jax.ops.segment_sum(v, rings.ring, rings.count.shape[0], indices_are_sorted=True)


def _ring_means(v: Float[Array, "k ..."], rings: _Rings) -> Float[Array, "k ..."]:
    """Per slot, the mean of ``v`` (a column, or rows) over the slots of its ring."""
    count = jnp.maximum(rings.count, 1).astype(v.dtype)
    return (_ring_sums(v, rings) / count.reshape(-1, *(1,) * (v.ndim - 1)))[rings.ring]


def _cross(p: list[Array], q: list[Array]) -> list[Array]:
    return [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]


# The fan's arrays are gathered as rows (one gather of a vertex's three coordinates costs
# about half of three gathers of one) and computed on as coordinate columns (k,): XLA:CPU
# vectorises arithmetic on (k, 3) arrays and reductions over their axis of 3 poorly.
def _fan(x: Float[Array, "n 3"], rings: _Rings):
    """Per ring slot, the vector area ``(x_a - c) x (x_b - c) / 2`` of the fan triangle
    of the segment ``(a, b)`` to the next slot, ``c`` the vertex mean of its ring (zero
    for a missing segment and in a ring of two), and the arms ``x_a - c``, ``x_b - c``
    (columns)."""
    x = jax.lax.optimization_barrier(x)  # computed once, not inside the gathers
    xa, xb = x[rings.a], x[rings.b]
    c = _ring_means(xa, rings)  # b is in a's ring
    pa = [xa[:, i] - c[:, i] for i in range(3)]
    pb = [xb[:, i] - c[:, i] for i in range(3)]
    tri = [jnp.where(rings.fan, 0.5 * v, 0) for v in _cross(pa, pb)]
    return tri, pa, pb


def _fan_gradient(g: list[Array], pa, pb, rings: _Rings, n: int) -> Float[Array, "n 3"]:
    """The gradient with respect to the positions of ``sum_k g_k . tri_k`` (``g`` zero on
    missing segments): ``tri = (x_a - c) x (x_b - c) / 2`` gives ``(x_b - c) x g / 2`` at
    ``a``, ``g x (x_a - c) / 2`` at ``b`` and minus their sum at ``c``, which spreads over
    the ring's vertices. Per slot (in columns), the parts at ``a`` (with the centre's) and
    at ``b``, then one scatter into the vertices (no gather of a computed part: XLA would
    recompute it at each gathered slot)."""
    at_a = [0.5 * v for v in _cross(pb, g)]
    at_b = [0.5 * v for v in _cross(g, pa)]
    at_a = [u - _ring_means(u + v, rings) for u, v in zip(at_a, at_b)]
    return _vertex_sums(at_a + at_b, [rings.a, rings.b], n)


def _vertex_sums(cols: list[Array], index: list[Array], n: int, d: int = 3) -> Array:
    """Columns of d-vectors (``d len(index)`` of them, ``d`` per index array) summed into
    ``n`` rows at each of ``index``, as an ``(n, d)`` array: one scatter of all the rows
    (one scatter per column, or per index array, costs two to three times as much on the
    CPU)."""
    rows = jnp.concatenate([jnp.stack(cols[i * d:(i + 1) * d], axis=1)
                            for i in range(len(index))])
    return jnp.zeros((n, d), cols[0].dtype).at[jnp.concatenate(index)].add(
        rows, mode="promise_in_bounds")


def _norm_cols(v: list[Array]) -> Array:
    """``|v|`` of columns; 0 with zero gradient at 0."""
    sq = sum(c * c for c in v)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1)), 0)


def _unit_cols(v: list[Array]) -> list[Array]:
    """``v / |v|`` of columns; 0 at 0."""
    sq = sum(c * c for c in v)
    inv = jnp.where(sq > 0, jax.lax.rsqrt(jnp.where(sq > 0, sq, 1)), 0)
    return [c * inv for c in v]


def _zero(positions: Array) -> Float[Array, ""]:
    return jnp.zeros((), positions.dtype)


def _real(mesh: DualMesh) -> Bool[Array, " n"]:
    """The real vertices: those with ``simplex_ids >= 0``. Padding vertices (``-1``: the
    size classes of :mod:`dmtjax._smoothing.buckets`, the device blocks of :func:`dmtjax.shard`)
    take no part in any criterion; on a mesh without padding this is all true, and
    masking with it changes no value."""
    return jnp.asarray(mesh.simplex_ids) >= 0


def _n_real(mesh: DualMesh, dtype) -> Array:
    """The number of real vertices (see :func:`_real`), traced: means divide by it, not by
    the (static) row count, so that a padded mesh compiles once per size class."""
    return jnp.sum(_real(mesh)).astype(dtype)


# --------------------------------------------------------------------------------------
# The thesis' criteria (chapter 4)


@_float64_in_float64_out
@jax.jit
def angle(positions: Float[Array, "n 2"], mesh: DualMesh) -> Float[Array, ""]:
    r"""2D angle criterion (thesis 4, 3.1 a): mean non-reflex angle, in degrees.

    .. math:: \mathrm{smoothness} = \frac{1}{|V|} \sum_{v:\,|E_v| = 2} c(v), \qquad
              c(v) = \cos^{-1}\frac{e_0 \cdot e_1}{|e_0|\,|e_1|}

    with ``e0, e1`` the two edges at ``v`` pointing away from it. ``|V|`` counts *all*
    vertices, so vertices with fewer than two edges (ends of open curves) lower the mean.
    Each ``c(v)`` lies in [0, 180]; a straight vertex has 180, so **larger is smoother**.

    ``c(v)`` is computed as ``atan2(|e0 x e1|, e0 . e1)`` (equal to the arccos, but with
    finite derivatives at 0 and 180 degrees). A vertex with a zero-length edge has no
    defined angle; it counts as straight (180) with zero gradient.

    Args:
        positions: ``(n, 2)`` vertex positions.
        mesh: a 2D :class:`DualMesh` (its ``neighbors``, the dual edges, define ``E_v``).

    Returns:
        Scalar in [0, 180], dtype of ``positions``.

    Raises:
        ValueError: if the mesh is not 2D.
    """
    if positions.shape[-1] != 2:
        raise ValueError(f"angle() is a 2D criterion; got {positions.shape[-1]}D positions")
    if positions.shape[0] == 0:
        return _zero(positions)
    return _angle(positions, _corners(mesh), _n_real(mesh, positions.dtype))


# Value and gradient written out: d atan2(y, x) = (x dy - y dx) / (x^2 + y^2) through
# cross and dot, where autodiff would scatter-add at every gather (also for bending).
@jax.custom_jvp
def _angle(x, corners, n_real):
    _, _, cross, dot, ok = _corner_terms(x, corners)
    phi = jnp.arctan2(jnp.abs(cross), jnp.where(ok, dot, -1))  # pi where not ok
    return jnp.sum(jnp.where(corners.two, jnp.degrees(phi), 0)) / n_real


@_angle.defjvp
def _angle_jvp(primals, tangents):
    x, corners, n_real = primals
    e0, e1, cross, dot, ok = _corner_terms(x, corners)
    phi = jnp.arctan2(jnp.abs(cross), jnp.where(ok, dot, -1))
    value = jnp.sum(jnp.where(corners.two, jnp.degrees(phi), 0)) / n_real
    unit = jnp.where(ok, (180 / jnp.pi) / (n_real * jnp.where(ok, cross**2 + dot**2, 1)), 0)
    grad = _corner_gradient(jnp.sign(cross) * dot * unit, -jnp.abs(cross) * unit, e0, e1,
                            corners)
    return value, jnp.vdot(grad, tangents[0])


@_float64_in_float64_out
@jax.jit
def vector(positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
    r"""Vector criterion (thesis 4, 3.1 b and 3.2 a), 2D and 3D.

    .. math:: \mathrm{smoothness} = \frac{1}{|V|} \sum_{v:\,|E_v| \ge 2} c(v), \qquad
              c(v) = |v - v'|, \quad v' = v + \frac{1}{|E_v|}\sum_{(v, w) \in E_v}
              \frac{w - v}{|w - v|}

    i.e. the length of the mean of the unit vectors along ``v``'s edges. ``|V|`` counts
    all vertices. ``c(v) = 0`` at a straight vertex (2D) or a flat, symmetric one (3D), and
    ``c(v) <= 1``; **smaller is smoother**. (In 2D ``|E_v| <= 2``, so ``>= 2`` and the
    thesis' ``= 2`` agree.)

    A zero-length edge contributes the zero vector to the mean but still counts in
    ``|E_v|``; ``c`` has zero gradient where the mean is exactly zero.

    Args:
        positions: ``(n, d)`` vertex positions.
        mesh: the :class:`DualMesh` (its ``neighbors``, the dual edges, define ``E_v``).

    Returns:
        Scalar in [0, 1], dtype of ``positions``.
    """
    if positions.shape[0] == 0:
        return _zero(positions)
    return _vector(positions, jnp.asarray(mesh.neighbors), _n_real(mesh, positions.dtype))


def _vector_terms(x, nb):
    """Per vertex: the unit edge vectors ``u`` and reciprocal lengths ``inv`` per
    neighbour slot (lists over the slots of ``d`` coordinate columns; 0 for an empty slot
    or a zero-length edge), the sum of the unit vectors ``total``, ``|E_v|`` and
    ``|total|`` (0 with zero gradient at 0)."""
    units, invs = [], []
    for diff in _neighbor_columns(x, nb):
        sq = sum(v * v for v in diff)
        inv = jnp.where(sq > 0, jax.lax.rsqrt(jnp.where(sq > 0, sq, 1)), 0)  # 0 at v = 0
        units.append([v * inv for v in diff])
        invs.append(inv)
    total = [sum(u[c] for u in units) for c in range(x.shape[1])]
    deg = jnp.sum(nb >= 0, axis=1)  # |E_v|
    sq = sum(t * t for t in total)
    length = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1)), 0)
    return units, invs, total, deg, length


# Over the neighbour table (the dual edges at v are its active facets), one coordinate
# column at a time: faster on CPU than over the edge list (a scatter) or over
# (n, d+1, d) arrays (XLA:CPU vectorises reductions over an axis of 3 poorly). The
# gradient is written out as gathers over the same table (the table is symmetric: the
# edge (i, j) is in i's row and in j's), where autodiff would scatter-add.
@jax.custom_jvp
def _vector(x, nb, n_real):
    _, _, _, deg, length = _vector_terms(x, nb)
    # Padding vertices have no neighbours (deg 0): only the count needs them left out.
    return jnp.sum(jnp.where(deg >= 2, length / jnp.maximum(deg, 1), 0)) / n_real


@_vector.defjvp
def _vector_jvp(primals, tangents):
    x, nb, n_real = primals
    units, invs, total, deg, length = _vector_terms(x, nb)
    mean = jnp.where(deg >= 2, length / jnp.maximum(deg, 1), 0)
    value = jnp.sum(mean) / n_real
    # d value / d total_v = total_v / (|total_v| |E_v| |V|), then through each unit
    # vector u = e / |e| of an edge e = x_j - x_v: du = (I - u u^T) de / |e|, which the
    # edge's two ends share: grad_v = sum_j (I - u u^T) (w_j - w_v) / |e|.
    scale = jnp.where((deg >= 2) & (length > 0),
                      1 / (jnp.where(length > 0, length, 1) * jnp.maximum(deg, 1) * n_real), 0)
    w = jnp.stack([t * scale for t in total], axis=1)
    cols = _neighbor_columns(w, nb)
    grad = [0.0] * x.shape[1]
    for u, inv, dw in zip(units, invs, cols):
        along = sum(a * b for a, b in zip(u, dw))
        grad = [g + (b - along * a) * inv for g, a, b in zip(grad, u, dw)]
    return value, jnp.vdot(jnp.stack(grad, axis=1), tangents[0])


@_float64_in_float64_out
@jax.jit
def energy(positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
    r"""Energy criterion (thesis 4, 3.1 c and 3.2 b; Gibson's Surface Nets energy).

    .. math:: \mathrm{smoothness} = \sum_{(v_0, v_1) \in E} |v_1 - v_0|^2

    Not normalised, not scale invariant; **smaller is smoother**. As an optimisation
    energy this is the membrane (spring) energy, which shrinks the surface.

    Args:
        positions: ``(n, d)`` vertex positions.
        mesh: the :class:`DualMesh` (its ``neighbors``: each dual edge is the neighbour
            relation across an active facet, seen from both ends).

    Returns:
        Scalar >= 0, dtype of ``positions``.
    """
    return _energy(positions, jnp.asarray(mesh.neighbors))


def _neighbor_columns(x, nb) -> list[list[Array]]:
    """Per neighbour slot k, the d coordinates ``(n,)`` of x_j - x_i for the neighbour j
    of i in that slot (0 where there is none)."""
    n, d = x.shape
    x = jax.lax.optimization_barrier(x)  # computed once, not inside the gather
    g = jnp.concatenate([x, jnp.zeros((1, d), x.dtype)]).at[jnp.where(nb >= 0, nb, n)].get(
        mode="promise_in_bounds")
    # Materialised: fused into its many uses, XLA would gather again at each (inside the
    # smoothing loop, several times slower).
    g = jax.lax.optimization_barrier(g)
    return [[jnp.where(nb[:, k] >= 0, g[:, k, c] - x[:, c], 0) for c in range(d)]
            for k in range(nb.shape[1])]


def _neighbor_differences(x, nb):
    """``(n, d+1, d)``: x_j - x_i for each neighbour j of i (0 where there is none)."""
    d = x[jnp.maximum(nb, 0)] - x[:, None]
    return jnp.where((nb >= 0)[..., None], d, 0)


# Summed over the (n, d+1) neighbour table, each edge twice, rather than over the edge
# list; the gradient is given as a gather too (2 sum_j (x_i - x_j), the table being
# symmetric), where autodiff would scatter-add: faster on CPU. The value alone is
# fastest over the (n, d+1, d) table, the value with the gradient one coordinate column
# at a time.
@jax.custom_jvp
def _energy(x, nb):
    d = _neighbor_differences(x, nb)
    return 0.5 * jnp.sum(d * d)


@_energy.defjvp
def _energy_jvp(primals, tangents):
    x, nb = primals
    cols = _neighbor_columns(x, nb)
    value = 0.5 * jnp.sum(sum(v * v for diff in cols for v in diff))
    grad = -2 * jnp.stack([sum(diff[c] for diff in cols) for c in range(x.shape[1])], axis=1)
    return value, jnp.vdot(grad, tangents[0])


# --------------------------------------------------------------------------------------
# Energies for optimisation


@_float64_in_float64_out
@jax.jit
def area(positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
    r"""Surface area (3D) or curve length (2D).

    3D: each ring (polygon) ``p = (v_0, ..., v_{k-1})`` is triangulated as a fan from its
    vertex mean ``c_p``:

    .. math:: A = \sum_p \sum_{a} \tfrac12 \left| (v_a - c_p) \times (v_{a+1} - c_p) \right|

    where ``a + 1`` wraps around for a closed ring and the closing triangle is left out
    for an open ring. 2D: :math:`L = \sum_{(i, j) \in E} |x_j - x_i|`. Exact for planar
    convex polygons; degenerate triangles and zero-length edges have zero gradient.

    Args:
        positions: ``(n, d)`` vertex positions.
        mesh: the :class:`DualMesh` (rings in 3D, ``neighbors`` in 2D).

    Returns:
        Scalar >= 0, dtype of ``positions``.
    """
    if positions.shape[-1] == 2:
        return _length(positions, jnp.asarray(mesh.neighbors))
    if mesh.ring_vertices.shape[0] == 0:
        return _zero(positions)
    return _area_3d(positions, _rings(mesh))


# Value and gradient written out (the gradient per ring slot, one scatter into the
# vertices), where autodiff would scatter-add at every gather.
@jax.custom_jvp
def _area_3d(x, rings):
    return jnp.sum(_norm_cols(_fan(x, rings)[0]))


@_area_3d.defjvp
def _area_3d_jvp(primals, tangents):
    x, rings = primals
    tri, pa, pb = _fan(x, rings)
    grad = _fan_gradient(_unit_cols(tri), pa, pb, rings, x.shape[0])
    return jnp.sum(_norm_cols(tri)), jnp.vdot(grad, tangents[0])


# Over the neighbour table, each edge seen from both ends (so halved); the gradient
# -sum_j u_ij per row, where autodiff would scatter-add.
@jax.custom_jvp
def _length(x, nb):
    return 0.5 * jnp.sum(sum(_norm_cols(diff) for diff in _neighbor_columns(x, nb)))


@_length.defjvp
def _length_jvp(primals, tangents):
    x, nb = primals
    cols = _neighbor_columns(x, nb)
    value = 0.5 * jnp.sum(sum(_norm_cols(diff) for diff in cols))
    units = [_unit_cols(diff) for diff in cols]
    grad = -jnp.stack([sum(u[c] for u in units) for c in range(x.shape[1])], axis=1)
    return value, jnp.vdot(grad, tangents[0])


@_float64_in_float64_out
@jax.jit
def laplacian(positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
    r"""Squared umbrella (uniform Laplacian) energy.

    .. math:: E = \sum_{i:\,|N_i| > 0} \Big| x_i - \frac{1}{|N_i|}\sum_{j \in N_i} x_j \Big|^2

    with ``N_i`` the dual-edge neighbours of ``i``; vertices without neighbours give 0.
    Zero exactly where every vertex is the mean of its neighbours.

    Args:
        positions: ``(n, d)`` vertex positions.
        mesh: the :class:`DualMesh` (its ``neighbors``, the dual edges).

    Returns:
        Scalar >= 0, dtype of ``positions``.
    """
    if positions.shape[0] == 0:
        return _zero(positions)
    return _laplacian(positions, jnp.asarray(mesh.neighbors), _real(mesh))


def _umbrella(x, nb, real):
    """Per vertex, ``x_i - mean_j x_j`` (columns), its neighbour count and the mask of
    the vertices that count (real, with neighbours)."""
    cols = _neighbor_columns(x, nb)
    deg = jnp.sum(nb >= 0, axis=1)
    inv = (1 / jnp.maximum(deg, 1)).astype(x.dtype)
    lap = [-sum(diff[c] for diff in cols) * inv for c in range(x.shape[1])]
    return lap, deg, (deg > 0) & real


# Over the neighbour table; the gradient 2 lap_i - sum_j 2 lap_j / |N_j| gathered over
# the same (symmetric) table, where autodiff would scatter-add.
@jax.custom_jvp
def _laplacian(x, nb, real):
    lap, _, counts = _umbrella(x, nb, real)
    return jnp.sum(jnp.where(counts, sum(v * v for v in lap), 0))


@_laplacian.defjvp
def _laplacian_jvp(primals, tangents):
    x, nb, real = primals
    lap, deg, counts = _umbrella(x, nb, real)
    value = jnp.sum(jnp.where(counts, sum(v * v for v in lap), 0))
    own = jnp.stack([jnp.where(counts, 2 * v, 0) for v in lap], axis=1)
    w = own / jnp.maximum(deg, 1)[:, None].astype(x.dtype)
    # sum_j w_j = sum_j (w_j - w_i) + |N_i| w_i
    spread = [sum(diff[c] for diff in _neighbor_columns(w, nb)) for c in range(x.shape[1])]
    grad = own - jnp.stack(spread, axis=1) - deg[:, None].astype(x.dtype) * w
    return value, jnp.vdot(grad, tangents[0])


@_float64_in_float64_out
@jax.jit
def bending(positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
    r"""Scale-invariant hinge bending energy.

    3D: with :math:`n_p` the unit normal of polygon ``p`` (its fan vector area, see
    :func:`area`, normalised; the Newell normal for a closed ring),

    .. math:: E = \sum_{\text{dual edges } e = p \cap q} |n_p - n_q|^2
              = \sum_e 4 \sin^2(\theta_e / 2)

    over the dual edges shared by two polygons, :math:`\theta_e` the dihedral (normal)
    angle at ``e``. 2D: :math:`E = \sum_{v:\,|E_v| = 2} \theta_v^2` with
    :math:`\theta_v = \pi - c(v)` the turning angle at ``v`` (zero when straight).

    Why this one: it is the hinge (dihedral-angle) energy of discrete shells (Grinspun,
    Hirani, Desbrun & Schröder, "Discrete Shells", SCA 2003, which weights
    :math:`\theta_e^2` by the dimensionless :math:`|e|/\bar h_e`) and the turning-angle
    bending energy of discrete elastic rods (Bergou, Wardetzky, Robinson, Audoly & Grinspun,
    "Discrete Elastic Rods", SIGGRAPH 2008), here without length or area weights. Its terms
    depend only on angles, so it is invariant under translation, rotation **and scaling**:
    :math:`\sum_i x_i \cdot \partial E/\partial x_i = 0`, so its gradient has no
    component that shrinks (or inflates) the surface, whereas the membrane ``energy`` has
    :math:`\sum_i x_i \cdot \partial E/\partial x_i = 2E > 0` and shrinks every convex
    region. By symmetry a regular polygon or a cube is a critical point (zero gradient).
    On a uniform 3D mesh :math:`\sum_e \theta_e^2` behaves like a multiple of the
    scale-invariant :math:`\int \kappa^2 \, dA` (Willmore-type); in 2D
    :math:`\sum_v \theta_v^2 \approx h \int \kappa^2 \, ds` for edges of length ``h``.

    Zero on a straight curve or a flat patch. A polygon with zero vector area (and an open
    ring of two vertices, whose fan has none) has the zero normal, and a 2D vertex with a
    zero-length edge has no turn; both stay finite with finite gradients. Each dual edge
    lies in at most two rings (the dual mesh is manifold), which pairs them.

    Args:
        positions: ``(n, d)`` vertex positions.
        mesh: the :class:`DualMesh` (rings in 3D, ``neighbors`` in 2D).

    Returns:
        Scalar >= 0, dtype of ``positions``.
    """
    n = positions.shape[0]
    if n == 0:
        return _zero(positions)
    if positions.shape[-1] == 2:
        return _turning(positions, _corners(mesh))
    if mesh.ring_vertices.shape[0] < 2:
        return _zero(positions)
    rings = _rings(mesh)
    return _bending_3d(positions, rings, _partners(mesh, rings))


@jax.custom_jvp
def _turning(x, corners):
    _, _, cross, dot, ok = _corner_terms(x, corners)
    theta = jnp.arctan2(cross, jnp.where(ok, -dot, 1))  # 0 where not ok
    return jnp.sum(theta * theta)


@_turning.defjvp
def _turning_jvp(primals, tangents):
    x, corners = primals
    e0, e1, cross, dot, ok = _corner_terms(x, corners)
    theta = jnp.arctan2(cross, jnp.where(ok, -dot, 1))
    twice = jnp.where(ok, 2 * theta / jnp.where(ok, cross**2 + dot**2, 1), 0)
    grad = _corner_gradient(-dot * twice, cross * twice, e0, e1, corners)
    return jnp.sum(theta * theta), jnp.vdot(grad, tangents[0])


def _partners(mesh: DualMesh, rings: _Rings) -> Int[Array, " k"]:
    """Per ring slot, the other ring of the dual edge from its vertex to the next (a dual
    mesh is manifold: at most two rings share an edge), or -1 where there is none.

    The edge is named by its lower end and the neighbour slot of the other end there,
    ``lo * (d+1) + slot``, and its rings found by a scatter-min and -max on that name: no
    sort (a lexsort was slower). Fixed topology: loop-invariant in the smoothing loop."""
    nb = jnp.asarray(mesh.neighbors)
    n, k = nb.shape
    a, b = rings.a, rings.b
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    slot = jnp.argmax(nb[lo] == hi[:, None], axis=1)
    key = jnp.where(rings.active, lo * k + slot, n * k)  # missing segments: a dummy
    p = rings.count.shape[0]
    first = jnp.full(n * k + 1, p, rings.ring.dtype).at[key].min(rings.ring)[key]
    second = jnp.full(n * k + 1, -1, rings.ring.dtype).at[key].max(rings.ring)[key]
    other = jnp.where(first == rings.ring, second, first)
    return jnp.where(rings.active & (first < second), other, -1)


def _ring_normals(x, rings):
    """The unit normal of each ring (its fan's vector area normalised; zero for a ring
    of fewer than three vertices, whose "normal" would be rounding noise), the vector
    area, the fan's arms (columns)."""
    tri, pa, pb = _fan(x, rings)
    area = [_ring_sums(v, rings) for v in tri]
    # Materialised: gathered per slot (the jumps), a normal would be recomputed there.
    normal = [materialised(jnp.where(rings.count >= 3, v, 0)) for v in _unit_cols(area)]
    return normal, area, pa, pb


def _normal_jumps(normal, rings, partner):
    """Per slot, ``n_p - n_q`` for its ring p and the partner ring q (0 without one)."""
    has, q = partner >= 0, jnp.maximum(partner, 0)
    return [jnp.where(has, v[rings.ring] - v[q], 0) for v in normal]


# Summed per ring slot (each shared edge seen from both its rings, so halved); value and
# gradient written out as gathers and sorted segment sums over the rings, one scatter
# into the vertices.
@jax.custom_jvp
def _bending_3d(x, rings, partner):
    jump = _normal_jumps(_ring_normals(x, rings)[0], rings, partner)
    return 0.5 * jnp.sum(sum(v * v for v in jump))


@_bending_3d.defjvp
def _bending_3d_jvp(primals, tangents):
    x, rings, partner = primals
    normal, area, pa, pb = _ring_normals(x, rings)
    jump = _normal_jumps(normal, rings, partner)
    value = 0.5 * jnp.sum(sum(v * v for v in jump))
    # d/dn_p: 2 (n_p - n_q) over p's shared edges; then through n = A / |A|:
    # (I - n n^T) / |A| (zero where the normal is).
    g_normal = [2 * _ring_sums(v, rings) for v in jump]
    along = sum(g * v for g, v in zip(g_normal, normal))
    sq = sum(v * v for v in area)
    inv = jnp.where((rings.count >= 3) & (sq > 0), jax.lax.rsqrt(jnp.where(sq > 0, sq, 1)), 0)
    # Materialised: gathered per slot, a per-ring column would be recomputed there.
    coef = [materialised((g - along * v) * inv) for g, v in zip(g_normal, normal)]
    g_tri = [jnp.where(rings.active, c[rings.ring], 0) for c in coef]
    grad = _fan_gradient(g_tri, pa, pb, rings, x.shape[0])
    return value, jnp.vdot(grad, tangents[0])


# --------------------------------------------------------------------------------------
# Data term (thesis chapter 7, future work)


@_float64_in_float64_out
@jax.jit
def iso_points(mesh: DualMesh, t_iso: ArrayLike) -> Float[Array, "n d"]:
    r"""For each vertex, the mean of the iso-crossings on its simplex's active edges.

    For every edge ``(a, b)`` of the vertex's simplex whose corners have different
    ``labels`` (an inside and an outside corner), the linear interpolation of
    ``densities`` reaches ``t_iso`` at

    .. math:: p_{ab} = c_a + t\,(c_b - c_a), \qquad
              t = \mathrm{clip}\Big(\frac{t_\mathrm{iso} - \rho_a}{\rho_b - \rho_a}, 0, 1\Big)

    (``t = 1/2`` where ``rho_a = rho_b``). :math:`x^\mathrm{iso}_i` is the mean of these
    points; a simplex without active edges gets its centroid. Differentiable in ``t_iso``.

    Args:
        mesh: the :class:`DualMesh` (``simplices``, ``labels``, ``densities``).
        t_iso: scalar iso-density (or anything broadcasting against ``(n,)``).

    Returns:
        ``(n, d)`` points, dtype of ``mesh.simplices`` (float).
    """
    corners = jnp.asarray(mesh.simplices)
    if not jnp.issubdtype(corners.dtype, jnp.floating):
        corners = corners.astype(float)
    rho = jnp.asarray(mesh.densities).astype(corners.dtype)
    labels = jnp.asarray(mesh.labels)
    t_iso = jnp.asarray(t_iso).astype(corners.dtype)
    total = jnp.zeros(corners.shape[:1] + corners.shape[2:], corners.dtype)
    count = jnp.zeros(corners.shape[:1], corners.dtype)
    for a, b in itertools.combinations(range(corners.shape[1]), 2):
        active = labels[:, a] != labels[:, b]
        step = rho[:, b] - rho[:, a]
        flat = step == 0
        t = jnp.where(flat, 0.5, (t_iso - rho[:, a]) / jnp.where(flat, 1, step))
        t = jnp.clip(t, 0, 1)
        point = corners[:, a] + t[:, None] * (corners[:, b] - corners[:, a])
        total = total + jnp.where(active[:, None], point, 0)
        count = count + active
    centroid = jnp.mean(corners, axis=1)
    mean = total / jnp.maximum(count, 1)[:, None]
    return jnp.where(count[:, None] > 0, mean, centroid)


@_float64_in_float64_out
@jax.jit
def data(positions: Float[Array, "n d"], mesh: DualMesh, t_iso: ArrayLike) -> Float[Array, ""]:
    r"""Data term: squared distance to the iso-crossing points (thesis chapter 7).

    .. math:: E = \sum_i |x_i - x^\mathrm{iso}_i|^2

    with :math:`x^\mathrm{iso}` from :func:`iso_points`. Blend it with a smoothing energy
    (``energy + w * data``) to trade smoothness against fidelity to the densities.
    Differentiable in ``positions`` and ``t_iso``.

    Args:
        positions: ``(n, d)`` vertex positions.
        mesh: the :class:`DualMesh`.
        t_iso: scalar iso-density.

    Returns:
        Scalar >= 0, dtype of ``positions``.
    """
    d = positions - iso_points(mesh, t_iso).astype(positions.dtype)
    return jnp.sum(jnp.where(_real(mesh)[:, None], d * d, 0))


# --------------------------------------------------------------------------------------
# Composition


def _is_scalar(x: Any) -> bool:
    return isinstance(x, (int, float)) or (
        hasattr(x, "shape") and hasattr(x, "dtype") and tuple(x.shape) == ()
    )


class _Combinable(eqx.Module):
    """Sums and scalar multiples of terms: ``a + b``, ``w * a``, ``a * w``, ``-a``, ``a - b``."""

    def _terms(self) -> tuple[Term, ...]:
        raise NotImplementedError

    def _scaled(self, w) -> _Combinable:
        raise NotImplementedError

    def __add__(self, other):
        if isinstance(other, _Combinable):
            return Energy(self._terms() + other._terms())
        return NotImplemented

    def __radd__(self, other):
        if isinstance(other, int) and other == 0:  # so that sum([...]) works
            return self
        return NotImplemented

    def __mul__(self, w):
        return self._scaled(w) if _is_scalar(w) else NotImplemented

    __rmul__ = __mul__

    def __truediv__(self, w):
        return self._scaled(1 / w) if _is_scalar(w) else NotImplemented

    def __neg__(self):
        return self._scaled(-1)

    def __sub__(self, other):
        if isinstance(other, _Combinable):
            return self + (-other)
        return NotImplemented


class Term(_Combinable):
    """One weighted criterion: ``Term(fn, weight, kwargs)(x, mesh)`` is
    ``weight * fn(x, mesh, **kwargs)``.

    ``fn`` is static; ``weight`` and the values of ``kwargs`` are pytree leaves, so they
    may be JAX values to differentiate (e.g. ``t_iso`` of :func:`data`). The weight is cast
    to the dtype of the criterion's value. Build one with :func:`term` or :func:`get`.
    """

    fn: Callable[..., Array] = eqx.field(static=True)
    weight: Any = 1.0
    kwargs: dict[str, Any] = eqx.field(default_factory=dict)

    def __call__(self, positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
        with x64_for(positions):  # a float64 value stays float64 through the weighting
            value = self.fn(positions, mesh, **self.kwargs)
            return jnp.asarray(self.weight).astype(value.dtype) * value

    @property
    def quadratic(self) -> bool:
        """Whether the value is a quadratic function of the positions (its gradient
        affine), which solvers may use: true for ``energy``, ``laplacian`` and ``data``."""
        return self.fn in _QUADRATIC

    def _terms(self) -> tuple[Term, ...]:
        return (self,)

    def _scaled(self, w) -> Term:
        return Term(self.fn, w * self.weight, self.kwargs)


class Energy(_Combinable):
    """A weighted sum of terms: ``Energy(terms)(x, mesh) = sum(t(x, mesh) for t in terms)``.

    Usually made by adding terms: ``term("energy") + 0.1 * term("data", t_iso=0.5)``.
    An empty sum is 0.
    """

    terms: tuple[Term, ...] = ()

    def __call__(self, positions: Float[Array, "n d"], mesh: DualMesh) -> Float[Array, ""]:
        with x64_for(positions):
            total = _zero(positions)
            for t in self.terms:
                total = total + t(positions, mesh)
            return total

    @property
    def quadratic(self) -> bool:
        """Whether every term is quadratic (see :attr:`Term.quadratic`)."""
        return all(t.quadratic for t in self.terms)

    def _terms(self) -> tuple[Term, ...]:
        return self.terms

    def _scaled(self, w) -> Energy:
        return Energy(tuple(t._scaled(w) for t in self.terms))


#: The criteria by name: the library's, then those added by :func:`register`.
_REGISTRY: dict[str, Callable[..., Array]] = {
    "angle": angle,
    "vector": vector,
    "energy": energy,
    "area": area,
    "laplacian": laplacian,
    "bending": bending,
    "data": data,
}

_QUADRATIC = (energy, laplacian, data)

#: The criteria written to the padding contract of size classes (see :func:`paddable`):
#: the library's own.
_PADDABLE = frozenset(_REGISTRY.values())

#: A criterion name: a letter or ``_``, then anything but spaces and the characters that
#: criterion expressions (:func:`parse`) and the command line's lists give a meaning to.
NAME = re.compile(r"[A-Za-z_][^\s+\-*,=]*")


def names() -> tuple[str, ...]:
    """The names known to :func:`get`: the library's criteria, then the registered ones."""
    return tuple(_REGISTRY)


def register(name: str, fn: Callable[..., Array]) -> None:
    """Add the criterion ``fn(positions, mesh) -> scalar`` under ``name``: the one place a
    criterion is added. From then on ``name`` works wherever a criterion name does:
    :func:`get` and :func:`term`, ``dmtjax.optimize(mesh, name)`` and its ``record=``,
    ``dmtjax relax/compare --criteria name`` through :func:`dmtjax.cli.main`.

    ``fn`` takes the ``(n, d)`` positions and the :class:`DualMesh` and returns a scalar,
    differentiable in the positions for the gradient solvers (any JAX function is).

    Padding: the library's criteria leave out the padding vertices of size classes
    (``simplex_ids < 0``, :mod:`dmtjax._smoothing.buckets`), which lets meshes of nearby
    sizes share one compiled loop. A registered criterion is not assumed to: runs with it
    (as objective or recorded) are never padded, so it always sees the user's mesh as it
    is (one compilation per mesh size instead).

    Raises:
        ValueError: if ``name`` does not start with a letter or ``_`` or holds one of
            ``+-*,=`` or a space (:func:`parse`'s expressions and the command line's lists
            use them), is taken already, or ``fn`` is not callable.
    """
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise ValueError(f"a criterion name must start with a letter or '_' and hold no "
                         f"'+', '-', '*', ',', '=' or spaces, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"criterion {name!r} exists already; known: {', '.join(_REGISTRY)}")
    if not callable(fn):
        raise ValueError(f"criterion {name!r} must be a callable (positions, mesh) -> "
                         f"scalar, got {fn!r}")
    _REGISTRY[name] = fn


def paddable(fn) -> bool:
    """Whether the criterion ``fn`` (a :class:`Term`, an :class:`Energy`, or anything
    callable) keeps the padding contract of size classes: every padding vertex
    (``simplex_ids < 0``) takes no part, and means divide by the real vertices. True for
    sums of the library's criteria only (:func:`register`-ed ones are not assumed to)."""
    if isinstance(fn, Term):
        return fn.fn in _PADDABLE
    return isinstance(fn, Energy) and all(paddable(t) for t in fn.terms)


def term(fn: str | Callable[..., Array], weight: Any = 1.0, **kwargs: Any) -> Term:
    """A :class:`Term` from a criterion name (see :func:`names`) or any function
    ``fn(positions, mesh, **kwargs) -> scalar``.

    Raises:
        ValueError: for an unknown name.
        TypeError: if ``kwargs`` do not fit ``fn``'s signature (e.g. ``data`` without ``t_iso``).
    """
    if isinstance(fn, str):
        if fn not in _REGISTRY:
            raise ValueError(f"unknown criterion {fn!r}; known: {', '.join(_REGISTRY)}")
        fn = _REGISTRY[fn]
    try:
        inspect.signature(fn).bind(None, None, **kwargs)
    except TypeError as e:
        name = getattr(fn, "__name__", repr(fn))
        raise TypeError(f"bad arguments for criterion {name}: {e}") from None
    except ValueError:  # no signature available (some builtins): check at call time
        pass
    return Term(fn, weight, dict(kwargs))


def get(name: str, **kwargs: Any) -> Term:
    """The criterion ``name`` as a :class:`Term` of weight 1 with keyword arguments ``kwargs``.

    Known names: ``angle``, ``vector``, ``energy``, ``area``, ``laplacian``, ``bending``,
    ``data`` (which needs ``t_iso``).

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ValueError(f"unknown criterion {name!r}; known: {', '.join(_REGISTRY)}")
    return term(name, **kwargs)


#: A weight in a criterion expression: a number without sign (the sign is the term's).
_NUMBER = r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_TOKEN = re.compile(rf"\s*(?:(?P<number>{_NUMBER})|(?P<name>{NAME.pattern})|(?P<op>[-+*])"
                    r"|(?P<other>\S))")


def parse_terms(text: str) -> list[tuple[float, str]]:
    """The weighted criterion names of the expression ``text`` (see :func:`parse` for the
    grammar): ``"energy + 0.1*data"`` -> ``[(1.0, "energy"), (0.1, "data")]``,
    ``"-angle"`` -> ``[(-1.0, "angle")]``.

    Raises:
        ValueError: naming the problem: not a string, an empty expression, a weight that
            is not a finite number, an unknown criterion name, a missing ``*``, name or
            operator, a character of no meaning.
    """
    if not isinstance(text, str):
        raise ValueError(f"a criterion expression is a string, got {text!r}")
    tokens = [(m.lastgroup, m.group(m.lastgroup)) for m in _TOKEN.finditer(text)]
    if not tokens:
        raise ValueError("empty criterion expression: give a criterion name such as 'energy'")
    for kind, value in tokens:
        if kind == "other":
            raise ValueError(f"unexpected {value!r} in criterion {text!r}")
    tokens.append(("end", ""))
    signs = (("op", "+"), ("op", "-"))
    out, i, sign = [], 0, 1.0
    while True:
        if tokens[i] in signs:  # the term's own sign
            sign *= -1.0 if tokens[i][1] == "-" else 1.0
            i += 1
        weight = 1.0
        if tokens[i][0] != "end" and tokens[i + 1] == ("op", "*"):
            w = tokens[i][1]
            weight = float(w) if tokens[i][0] == "number" else math.nan
            if not math.isfinite(weight):  # nan*energy, 1e999*energy, x*energy
                raise ValueError(f"bad weight {w!r} in criterion {text!r} (a finite number)")
            i += 2
        kind, name = tokens[i]
        if kind == "number":
            raise ValueError(f"expected '*' after the weight {name!r} in criterion {text!r}")
        if kind != "name":
            where = f"{name!r}" if name else "the end"
            raise ValueError(f"expected a criterion name at {where} in criterion {text!r}")
        if name not in _REGISTRY:
            raise ValueError(f"unknown criterion {name!r} in {text!r}; known: "
                             f"{', '.join(_REGISTRY)}")
        out.append((sign * weight, name))
        i += 1
        if tokens[i][0] == "end":
            return out
        if tokens[i] not in signs:
            raise ValueError(f"expected '+' or '-' before {tokens[i][1]!r} in criterion "
                             f"{text!r}")
        sign = -1.0 if tokens[i][1] == "-" else 1.0
        i += 1


def parse(text: str, **kwargs: Any) -> Term | Energy:
    """The criterion written as the expression ``text``: a weighted sum of criterion names,
    as the command line's ``--criterion`` and ``--criteria`` take them.

    Grammar (spaces between the parts are free):

        expression := term { ("+" | "-") term }
        term       := [ "+" | "-" ] [ weight "*" ] name
        weight     := a number without sign: 2, 0.1, .5, 1e-3 (finite)
        name       := a criterion name of names(), the registered ones included

    For example ``"energy"``, ``"energy + 0.1*data"``, ``"-angle"`` (angle is larger when
    smoother: minimise its negative), ``"area - 1e-3*bending"``. A sum of one term is a
    :class:`Term` of that weight, else an :class:`Energy` of the terms in order:
    ``parse("energy + 0.1*data", t_iso=0.5)`` is ``term("energy") + term("data", 0.1,
    t_iso=0.5)``.

    Args:
        text: the expression.
        **kwargs: arguments offered to the criteria: each term gets those its function
            takes by name (all, for a function with ``**kwargs``), e.g. ``t_iso`` for
            ``data``; an argument no term takes is not used.

    Raises:
        ValueError: for a bad expression (see :func:`parse_terms`), or a criterion in it
            whose required argument is not in ``kwargs`` (``data`` without ``t_iso``).
    """
    terms = []
    for weight, name in parse_terms(text):
        fn = _REGISTRY[name]
        try:
            params = list(inspect.signature(fn).parameters.values())[2:]
        except (TypeError, ValueError):  # no signature available: no arguments passed
            params = []
        if any(p.kind is p.VAR_KEYWORD for p in params):
            args = dict(kwargs)
        else:
            args = {p.name: kwargs[p.name] for p in params if p.name in kwargs}
        missing = [p.name for p in params if p.default is p.empty and p.name not in args
                   and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        if missing:
            raise ValueError(f"criterion {name!r} in {text!r} needs {', '.join(missing)}: "
                             f"pass it to parse, e.g. parse({text!r}, {missing[0]}=...)")
        terms.append(term(fn, weight, **args))
    return sum(terms)
