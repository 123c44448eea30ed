"""Shape bucketing: the arrays of a smoothing run padded to size classes, so that meshes of
nearby sizes share one compiled loop.

JAX compiles the smoothing loop (:func:`dmtjax._smoothing.loop.iterate`) once per shape of every
array that reaches it. Without bucketing each new mesh size compiles afresh (seconds),
which dominates many runs on small meshes (a test suite, a parameter sweep, a batch of
scans). :func:`dmtjax._smoothing.optimize.run` therefore runs such meshes on an internal, padded
copy: every dimension that reaches the compiled loop is rounded up to its
:func:`size_class`: the vertex count (``n``, with at least one padding vertex), the dual
edges (``m``), the ring slots (``k``) and the rings (``p``, with at least one padding
ring), and each part of a :class:`dmtjax._smoothing.projection.Split` projection.

The padding takes no part in anything computed:

- padding vertices copy the simplex of the last real vertex (of each part of a
  :class:`Split`, so that every part keeps its kind) and sit at its centroid, have no
  neighbours and ``simplex_ids == -1``; the criteria (:mod:`dmtjax.criteria`) leave out
  every vertex with ``simplex_ids < 0`` and divide their means by the number of real
  vertices (a traced count, so that it does not recompile), so their gradient there is 0
  and the vertices never move;
- padding edges join the last padding vertex to itself; padding ring slots form one open
  ring of the last padding vertex, followed by empty rings; both only touch the padding;
- the projection is the unpadded mesh's own (the padding does not change which simplices
  are orthoschemes), with rows for the padding vertices copied from their sources.

This is the one padding contract: padding rows come after the real ones and have
``simplex_ids < 0``; a sharded layout pads to a multiple of its devices by the same rule
(:mod:`dmtjax._smoothing.shard`), and :func:`on_real_rows` gives a criterion that does not
keep it only the real rows there.

What a user sees: nothing. ``Result.mesh`` has the user's ``n`` rows, and the history,
step count and stop reason are those of the unpadded run. Positions after Jacobi
relaxation with the exact projection agree bit for bit (the arithmetic is per vertex).
Sums over the vertices (the criteria, the Frank-Wolfe gap, the solvers' dot products and
line searches) may differ in their last bits, because XLA sums a longer array in another
association, and so may the positions of the gradient solvers and of the thesis
projection (XLA vectorises its loops differently at another length): in float64 a few
units in the last place of the unpadded run; the tests allow 1e-10 (histories) and 1e-11
(positions of FISTA and PGD) in float64, and in float32 the same stopping step and
positions within 1e-5 of the mesh's size (fuzzed meshes). BFGS is not padded: its
quasi-Newton updates amplify those last bits (float32 runs that had not converged ended
far apart).

Size classes (:func:`size_class`): up to ``SMALL`` (4096) the next power of two, at least
``MIN`` (64): small meshes, whose steps cost well under a millisecond, share few classes,
at up to twice the memory and time per step (at most a few hundred kB); their edges, ring
slots and rings are sized from the vertex class alone, by bounds every dual mesh meets, so
that they add no classes of their own (a fuzz suite of meshes of 1 to 600 vertices
compiles for 11 signatures in 84 runs: the vertex class, the dimension, the dtype and the
kind of projection). Above, ``BITS`` (5) significant bits, each dimension on its own:
classes 1/16 apart (about 3% more memory and time per step on average, 6.25% at most).
Above ``LIMIT`` (2^20 vertices) there is no bucketing: such a run spends far longer
stepping than compiling, and its padding would cost tens of MB.
Bucketing applies to Jacobi relaxation (``relax``'s default) and to the gradient solvers
FISTA and PGD with the library's own criteria; Gauss-Seidel and SOR (their colour
classes have sizes of their own), criteria given as arbitrary callables or added by
``dmtjax.criteria.register`` (which would see the padding: see
``dmtjax._criteria.terms.paddable``), sharded meshes and traced meshes (under
``jax.grad``) run unpadded.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import numpy as np

#: Up to this many, the next power of two (at least MIN).
SMALL = 4096
MIN = 64
#: Above SMALL, classes keep this many significant bits (1/2^(BITS-1) apart).
BITS = 5
#: Above this many vertices, no bucketing.
LIMIT = 1 << 20


def size_class(n: int) -> int:
    """The size an array dimension of ``n`` is padded to: ``n`` rounded up to the next
    power of two (at least ``MIN``, 64) up to ``SMALL`` (4096), and to ``BITS`` (5)
    significant bits above."""
    n = int(n)
    if n <= MIN:
        return MIN
    if n <= SMALL:
        return 1 << (n - 1).bit_length()
    shift = (n - 1).bit_length() - BITS
    return -(-n >> shift) << shift


def applies(mesh, fn, terms, solver) -> bool:
    """Whether a run of ``solver`` on ``mesh`` with objective ``fn`` (None for relax) and
    recorded ``terms`` runs bucketed (see the module docstring)."""
    from .._criteria import terms as criteria
    from .solvers import FISTA, PGD, Relax

    n = mesh.n_vertices
    if not 0 < n <= LIMIT:
        return False
    # These solvers only: others (SOR, Gauss-Seidel, the sharded HaloJacobi, a user's
    # subclass) may hold tables of their own sizes; BFGS's quasi-Newton updates amplify
    # the last bits in which padded sums differ (float32 runs that had not converged
    # ended 1e-2 to 0.7 apart), so it runs unpadded.
    if type(solver) not in (Relax, FISTA, PGD):
        return False
    if isinstance(solver, Relax) and solver.schedule != "jacobi":
        return False
    return (fn is None or criteria.paddable(fn)) and all(criteria.paddable(t)
                                                         for _, t in terms)


class RealRows(eqx.Module):
    """A criterion that does not keep the padding contract (:func:`on_real_rows`), on the
    first ``n`` rows of a padded mesh: the padding rows take no part (means over the
    vertices divide by ``n``) and their gradient is zero. ``n`` is static: a layout of
    fixed size only (a sharded one), not the size classes, whose point is to share one
    compilation between sizes."""

    fn: Any
    n: int = eqx.field(static=True)

    def __call__(self, x, mesh):
        rows = ("positions", "simplices", "neighbors", "labels", "densities", "corners",
                "simplex_ids")
        trimmed = eqx.tree_at(lambda m: [getattr(m, f) for f in rows], mesh,
                              [getattr(mesh, f)[:self.n] for f in rows])
        return self.fn(x[:self.n], trimmed)


def on_real_rows(fn, n: int):
    """``fn`` on a mesh whose rows after the first ``n`` are padding (``simplex_ids < 0``,
    the one padding contract): ``fn`` itself where it keeps the contract
    (:func:`dmtjax._criteria.terms.paddable`), else :class:`RealRows`; None stays None
    (relax's objective)."""
    from .._criteria import terms as criteria

    if fn is None or criteria.paddable(fn):
        return fn
    return RealRows(fn, n)


def padded_rows(a, total: int, fill=None) -> np.ndarray:
    """``a`` (NumPy) grown to ``total`` rows: copies of its last row, or ``fill``. (The
    padding of size classes here and of a sharded layout, :mod:`dmtjax._smoothing.shard`.)"""
    a = np.asarray(a)
    extra = total - a.shape[0]
    tail = np.repeat(a[-1:], extra, axis=0) if fill is None else np.full(
        (extra, *a.shape[1:]), fill, a.dtype)
    return np.concatenate([a, tail])


def layout(proj, n: int) -> tuple[np.ndarray, object]:
    """The padding of ``n`` vertices whose projection data (NumPy, from
    :func:`dmtjax._smoothing.projection.prepare`) are ``proj``: per padding vertex the real vertex
    whose simplex it copies, and the projection data of the padded vertices.

    One part: ``size_class(n + 1)`` vertices, the padding copies of the last one. A
    :class:`Split` (orthoschemes and others): each part grown to its size class by copies
    of its last vertex (so that the padding keeps every part's kind), the second by one
    more if that left no padding vertex."""
    import jax

    from .projection import Split

    def grow(part, total):
        return jax.tree.map(lambda a: padded_rows(a, total), part)

    if not isinstance(proj, Split):
        big = size_class(n + 1)
        return np.full(big - n, n - 1), grow(proj, big)
    rows = [np.asarray(r) for r in proj.index]
    sizes = [size_class(len(r)) for r in rows]
    if sum(sizes) == n:
        sizes[-1] = size_class(len(rows[-1]) + 1)
    source, parts, index, start = [], [], [], n
    for part, r, size in zip(proj.parts, rows, sizes):
        extra = size - len(r)
        source.append(np.full(extra, r[-1]))
        parts.append(grow(part, size))
        index.append(np.concatenate([r, np.arange(start, start + extra, dtype=r.dtype)]))
        start += extra
    return np.concatenate(source), Split(tuple(parts), tuple(index))


def padded_mesh(mesh, source: np.ndarray):
    """``mesh`` (``n > 0`` vertices) with padding vertices that copy the simplices of the
    vertices ``source``, and its edges and rings padded to their size classes, as the
    module docstring describes (a :class:`DualMesh` of NumPy arrays)."""
    from .._mesh import DualMesh

    n = mesh.n_vertices
    big = n + len(source)
    last = big - 1

    def rows(a, fill=None):
        a = np.asarray(a)
        tail = a[source] if fill is None else np.full((len(source), *a.shape[1:]), fill,
                                                      a.dtype)
        return np.concatenate([a, tail])

    m = np.asarray(mesh.edges).reshape(-1, 2).shape[0]
    offsets = np.asarray(mesh.ring_offsets)
    k, p = int(offsets[-1]) if len(offsets) else 0, len(offsets) - 1
    edges, slots, rings = size_class(m), size_class(k), size_class(p + 1)
    if big <= SMALL:
        # Small meshes: the other dimensions follow from the vertex class alone, by the
        # bounds every dual mesh meets (at most d+1 neighbours a vertex; in 2D each vertex
        # in one ring, in 3D in at most 4, one per active edge of its tetrahedron), so
        # that they add no classes of their own; the memory is small at this size.
        d = mesh.dim
        bound = (big * (d + 1) // 2, big if d == 2 else 4 * big)
        edges = bound[0] if m <= bound[0] else edges
        if k < bound[1] and p < bound[1]:
            slots = rings = bound[1]
    simplices = rows(mesh.simplices)
    dtype = np.asarray(mesh.positions).dtype
    positions = np.concatenate([np.asarray(mesh.positions),
                                simplices[n:].mean(axis=1).astype(dtype)])
    ring_offsets = np.concatenate([offsets, np.full(rings - p, slots, offsets.dtype)])

    def ringpadded_rows(a, fill):
        a = np.asarray(a)
        return padded_rows(a, slots, fill) if a.shape[:1] == (k,) else a

    return DualMesh(
        positions=positions, simplices=simplices, neighbors=rows(mesh.neighbors, -1),
        edges=padded_rows(np.asarray(mesh.edges).reshape(-1, 2), edges, last),
        labels=rows(mesh.labels), densities=rows(mesh.densities),
        corners=rows(mesh.corners, -1), simplex_ids=rows(mesh.simplex_ids, -1),
        ring_offsets=ring_offsets, ring_vertices=ringpadded_rows(mesh.ring_vertices, last),
        ring_next=ringpadded_rows(mesh.ring_next, 0), ring_edge=ringpadded_rows(mesh.ring_edge, 0),
        ring_closed=padded_rows(np.asarray(mesh.ring_closed, bool), rings, False))


def bucketed(prep):
    """The :class:`dmtjax.PreparedMesh` of ``prep``'s mesh padded (built once per
    preparation and kept with it): its projection is ``prep``'s own, padded (so that the
    padding does not change which simplices are orthoschemes), its scale ``prep``'s."""
    from .problem import PreparedMesh

    def build():
        source, proj = layout(prep._host_projection(), prep.mesh.n_vertices)
        return PreparedMesh(padded_mesh(prep.mesh, source), prep.margin, prep.dtype,
                            parts={"host projection": proj, "scale": prep.scale()})

    return prep._part("bucket", build)
