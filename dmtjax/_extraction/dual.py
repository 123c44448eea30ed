"""The dual mesh of the active simplices (thesis 3.c): vertices, edges and rings.

Labels are ordered integers: a simplex is active when its corners carry two labels or
more, an edge when its ends do, and an active edge's *inside* end is its larger label (a
binary segmentation's 1, a label map's larger label), so that every polygon faces from
the larger of its two labels to the smaller.
"""

from __future__ import annotations

import functools

import numba
import numpy as np

from .._mesh import DualMesh
from .._util.threads import in_parallel, pieces
from .tessellate import _empty, kuhn

# The 6 edges (i, j) of a tetrahedron with its two other corners (k, l), each row an even
# permutation of (0, 1, 2, 3): for a positively ordered tetrahedron det(pj-pi, pk-pi, pl-pi)
# > 0, so turning from k to l is counter-clockwise about the edge i -> j.
_TET_EDGES = np.array(
    [(0, 1, 2, 3), (0, 2, 3, 1), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 2, 0), (2, 3, 0, 1)]
)
# _CORNERS[:, code]: corners (a, b, c) of a ring entry about edge (i, j) = _TET_EDGES[e],
# code = 2 e + (whether i is the outside end): a inside, b outside, c the corner across
# whose opposite facet the ring continues (swapping i, j and k, l keeps the permutation
# even, so (a, b, c, the fourth corner) is always (i, j, k, l) or (j, i, l, k)).
_CORNERS = np.stack([_TET_EDGES[:, :3], _TET_EDGES[:, [1, 0, 3]]], axis=1).reshape(12, 3).T \
    .astype(np.int8)
# _SLOT[i, j]: the edge (row of _TET_EDGES) between corners i and j.
_SLOT = np.zeros((4, 4), np.int64)
_SLOT[_TET_EDGES[:, 0], _TET_EDGES[:, 1]] = _SLOT[_TET_EDGES[:, 1], _TET_EDGES[:, 0]] = range(6)
_NON_CONFORMING = "the tessellation is not a conforming simplicial complex"


def empty_mesh(d: int, dtype=np.float64) -> DualMesh:
    i32 = np.int32
    return DualMesh(
        positions=np.zeros((0, d), dtype),
        simplices=np.zeros((0, d + 1, d), dtype),
        neighbors=np.zeros((0, d + 1), i32),
        edges=np.zeros((0, 2), i32),
        labels=np.zeros((0, d + 1), np.int8),
        densities=np.zeros((0, d + 1), dtype),
        corners=np.zeros((0, d + 1), np.int64),
        simplex_ids=np.zeros(0, np.int64),
        ring_offsets=np.zeros(1, i32),
        ring_vertices=np.zeros(0, i32),
        ring_next=np.zeros(0, np.int8),
        ring_edge=np.zeros((0, 2), np.int8),
        ring_closed=np.zeros(0, bool),
    )


# The rings are pointer chases, sequential within each ring; compiled (numba, a dependency
# for this), each is a pass or two over the entries (in NumPy, pointer doubling and a pass
# of gathers per ring rank took a fifth of a brain's band extraction).
@numba.njit(cache=True, nogil=True)
def _chains(nxt):
    """The rings of a successor map: ``nxt[i]`` is the entry after entry i (-1: its ring
    ends there). A ring starts at its entry without predecessor (an open ring), else at its
    smallest entry (a closed one). Returns the starts (increasing), their rings' sizes,
    whether each ring is closed, its smallest entry, and a status (1: an entry is two
    entries' successor, or a walk is caught in a cycle)."""
    n = len(nxt)
    has_pred = np.zeros(n, np.bool_)
    no = np.zeros(0, np.int64)
    for i in range(n):
        j = nxt[i]
        if j >= 0:
            if has_pred[j]:
                return no, no, np.zeros(0, np.bool_), no, 1
            has_pred[j] = True
    seen = np.zeros(n, np.bool_)
    # Per ring, in the order found: open rings, then closed ones, each by start (only the
    # rings' pages of these are touched).
    found = np.empty((n, 3), np.int64)  # start, size, smallest entry
    r = 0
    for closed in (False, True):  # open rings first: the rest are cycles
        if closed:
            n_open = r
        for i in range(n):
            if seen[i] or has_pred[i] != closed:
                continue
            j, k, lo = i, 0, i
            while True:
                seen[j] = True
                k += 1
                lo = min(lo, j)
                j = nxt[j]
                if j < 0 or j == i:
                    break
                if k > n:  # pragma: no cover - not without an entry of two predecessors
                    return no, no, np.zeros(0, np.bool_), no, 1
            found[r, 0], found[r, 1], found[r, 2] = i, k, lo
            r += 1
    start, size, low = np.empty(r, np.int64), np.empty(r, np.int64), np.empty(r, np.int64)
    is_closed = np.empty(r, np.bool_)
    a, b = 0, n_open  # the two runs merged by start
    for q in range(r):
        take_a = b == r or (a < n_open and found[a, 0] < found[b, 0])
        x = a if take_a else b
        start[q], size[q], low[q], is_closed[q] = found[x, 0], found[x, 1], found[x, 2], \
            not take_a
        if take_a:
            a += 1
        else:
            b += 1
    return start, size, is_closed, low, 0


@numba.njit(cache=True, nogil=True)
def _ring_keys(u, start, point_ids, corners, span):
    """Each ring's key: its edge's point ids, inside * span + outside."""
    key = np.empty(len(start), np.int64)
    for r in range(len(start)):
        t, code = u[start[r]] >> 4, u[start[r]] & 15
        key[r] = point_ids[t, corners[0, code]] * span + point_ids[t, corners[1, code]]
    return key


@numba.njit(cache=True, nogil=True)
def _write_ring_rows(start, offsets, nxt, u, corners, out, lo, hi):
    """Rings ``[lo, hi)`` of ``_write_rings`` into ``out``."""
    tet, nx, edge = out
    for r in range(lo, hi):
        e = start[r]
        for k in range(offsets[r], offsets[r + 1]):
            t, code = u[e] >> 4, u[e] & 15
            tet[k], nx[k] = t, corners[2, code]
            edge[k, 0], edge[k, 1] = corners[0, code], corners[1, code]
            e = nxt[e]


def _ring_arrays(n_entries: int) -> tuple:
    """The rings' entries, to be filled: simplex, corner across whose facet the ring goes
    on, and the edge's (inside, outside) corners."""
    return _empty(n_entries, np.int32), _empty(n_entries, np.int8), _empty((n_entries, 2), np.int8)


def _write_rings(start, offsets, nxt, u, corners):
    """Each ring walked from its start and written at its offset: per entry (``u`` = 16
    simplex + code) its simplex, the corner across whose facet the ring goes on and the
    edge's (inside, outside) corners, ``corners[2, code]`` and ``corners[:2, code]``. The
    rings are independent: on the pool's threads."""
    n_entries = int(offsets[-1])
    out = _ring_arrays(n_entries)
    in_parallel(_write_ring_rows, pieces(0, len(start)), start, offsets, nxt, u, corners, out)
    return out


def _sorted_rings(start, size, closed, key, n_entries: int):
    """The rings (given by increasing ``start``) sorted by ``key``, then by start; only
    open rings may share a key (an edge whose star missing simplices, given ones with an
    unknown corner, break up). Returns the starts, offsets and closed in that order."""
    order = np.argsort(key, kind="stable")
    twice = np.flatnonzero(key[order[1:]] == key[order[:-1]])
    if size.sum() != n_entries or np.any(closed[order[twice]] | closed[order[twice + 1]]):
        raise ValueError(_NON_CONFORMING)
    start, size, closed = start[order], size[order], closed[order]
    return start, np.r_[0, np.cumsum(size)].astype(np.int32), closed


@functools.cache
def _kuhn_ring_tables():
    """Tables for the rings of the 3D Kuhn tetrahedra (corners ordered as ``kuhn`` orders
    them), by permutation index p:

    - ``next_code[12 p + code]``: the code (see ``_rings_3d``) of the same edge in the
      tetrahedron that a ring entry with this code continues to;
    - ``first[p, e]``: whether p's tetrahedron has the smallest id of those about its edge
      e (a row of _TET_EDGES): where a closed ring starts.

    Read off the centre cell of a 3^3-cell lattice, which holds every tetrahedron that
    shares an edge with the centre cell's.
    """
    ids, coords, nb_ids = kuhn(np.argwhere(np.ones((3, 3, 3))), (4, 4, 4))
    next_code = np.zeros((6, 12), np.int64)
    first = np.zeros((6, 6), bool)
    for p in range(6):
        t = 13 * 6 + p  # the centre cell's tetrahedra
        for e, (i, j) in enumerate(_TET_EDGES[:, :2]):
            has = [np.all(coords == coords[t, k], axis=2).any(axis=1) for k in (i, j)]
            first[p, e] = ids[has[0] & has[1]].min() == ids[t]
        for code, (a, b, c) in enumerate(_CORNERS.T):
            q = coords[nb_ids[t, c]]
            qa, qb = (np.flatnonzero(np.all(q == coords[t, k], axis=1))[0] for k in (a, b))
            e = _SLOT[qa, qb]
            next_code[p, code] = 2 * e + (_TET_EDGES[e, 0] == qb)
    return next_code.ravel(), first


# The Kuhn ring walk is a pointer chase, sequential within each ring. In NumPy it took one
# pass of gathers over all live rings per ring rank (a large part of a brain's extraction
# at a single threshold); compiled (numba, a dependency for this), it is one pass over the
# entries, twice: once to size the rings, once to write them in their sorted order (the
# rings on the pool's threads).
@numba.njit(cache=True, nogil=True)
def _kuhn_ring_starts(labels, nb, perm, first, tet_edges, corners, open_ends):
    """Every ring start (16 t + code, see ``_rings_3d``): where a closed ring starts (its
    first simplex) or, when ``open_ends``, an open one does (no predecessor); whether each
    is an open start, and the number of entries."""
    n = labels.shape[0]
    starts = np.empty(6 * n, np.int64)
    is_open = np.empty(6 * n, np.bool_)
    m = 0
    n_entries = 0
    for t in range(n):
        for e in range(6):
            i, j = tet_edges[e, 0], tet_edges[e, 1]
            if labels[t, i] == labels[t, j]:
                continue
            n_entries += 1
            code = 2 * e + (1 if labels[t, i] < labels[t, j] else 0)
            other = 6 - corners[0, code] - corners[1, code] - corners[2, code]
            o = open_ends and nb[t, other] < 0
            if first[perm[t], e] or o:
                starts[m] = 16 * t + code
                is_open[m] = o
                m += 1
    return starts[:m], is_open[:m], n_entries


@numba.njit(cache=True, nogil=True)
def _kuhn_ring_sizes(starts, is_open, nb, perm, point_ids, span, next_code, corners,
                     n_entries, out, lo, hi):
    """The rings from starts ``[lo, hi)`` walked: into ``out`` their sizes, ``keep`` (1
    closed, 2 open ring from its open start, 0 a walk to drop: a closed-ring mark on an
    open ring) and keys (the edge's point ids, inside * span + outside). Returns a status
    (1: not conforming)."""
    size, keep, key = out
    for r in range(lo, hi):
        u = starts[r]
        t, code = u >> 4, u & 15
        key[r] = point_ids[t, corners[0, code]] * span + point_ids[t, corners[1, code]]
        k = 0
        while True:
            k += 1
            if k > n_entries:
                return 1
            t, code = u >> 4, u & 15
            nt = nb[t, corners[2, code]]
            if nt < 0:
                keep[r] = 2 if is_open[r] else 0
                break
            u = 16 * nt + next_code[12 * perm[t] + code]
            if u == starts[r]:
                keep[r] = 1
                break
        size[r] = k
    return 0


@numba.njit(cache=True, nogil=True)
def _kuhn_walk_rows(starts, offsets, nb, perm, next_code, corners, out, lo, hi):
    """Rings ``[lo, hi)`` of ``_kuhn_walk`` into ``out``."""
    tet, nxt, edge = out
    for r in range(lo, hi):
        u = starts[r]
        for k in range(offsets[r], offsets[r + 1]):
            t, code = u >> 4, u & 15
            tet[k], nxt[k] = t, corners[2, code]
            edge[k, 0], edge[k, 1] = corners[0, code], corners[1, code]
            u = 16 * nb[t, corners[2, code]] + next_code[12 * perm[t] + code]


def _kuhn_walk(starts, offsets, nb, perm, next_code, corners, n_entries):
    """Each ring walked from its start and written at its offset: per entry its simplex,
    the corner across whose facet the ring goes on, and the edge's (inside, outside)
    corners. The rings are independent: on the pool's threads."""
    out = _ring_arrays(n_entries)
    in_parallel(_kuhn_walk_rows, pieces(0, len(starts)), starts, offsets, nb, perm, next_code,
                corners, out)
    return out


# The per-vertex passes of build, compiled (numba): a dozen NumPy passes over (n, d+1)
# arrays before (a third of build on a brain). Rows are independent: on the pool's threads.
@numba.njit(cache=True, nogil=True)
def _active_facets(labels, neighbors, nb, count, lo, hi):
    """Rows ``[lo, hi)``: the neighbours across active facets (a facet is active when the
    corners other than its own carry two labels or more; -1 elsewhere) into ``nb``, each
    row's count of them with a larger index into ``count``; whether some active facet has
    none."""
    k = labels.shape[1]
    open_ends = False
    for t in range(lo, hi):
        c = 0
        for j in range(k):
            o = 1 if j == 0 else 0
            least = most = labels[t, o]
            for q in range(o + 1, k):
                if q != j:
                    least, most = min(least, labels[t, q]), max(most, labels[t, q])
            nb[t, j] = neighbors[t, j] if least != most else -1
            if least != most and neighbors[t, j] < 0:
                open_ends = True
            c += nb[t, j] > t
        count[t] = c
    return open_ends


@numba.njit(cache=True, nogil=True)
def _edges_centroids(coords, nb, offsets, edges, positions, lo, hi):
    """Rows ``[lo, hi)``: the dual edges (t, u), t < u, sorted, from ``offsets[t]`` on, and
    the centroids (summed corner by corner, as NumPy's mean does)."""
    n, k, d = coords.shape
    row = np.empty(k, np.int32)
    for t in range(lo, hi):
        c = 0
        for j in range(k):
            v = nb[t, j]
            if v > t:  # insertion into the sorted row
                i = c
                while i > 0 and row[i - 1] > v:
                    row[i] = row[i - 1]
                    i -= 1
                row[i] = v
                c += 1
        e = offsets[t]
        for i in range(c):
            edges[e + i, 0], edges[e + i, 1] = t, row[i]
        for a in range(d):
            x = coords[t, 0, a] + coords[t, 1, a]
            for j in range(2, k):
                x += coords[t, j, a]
            positions[t, a] = x / k


def _facets_edges_centroids(coords, labels, neighbors):
    """The neighbours across active facets (-1 elsewhere), whether some active facet has
    none, the dual edges (i, j), i < j, sorted, and the centroids."""
    n, k, d = coords.shape
    nb, count = _empty((n, k), np.int32), _empty(n, np.int32)
    open_ends = any(in_parallel(_active_facets, pieces(0, n), labels, neighbors, nb, count))
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(count, out=offsets[1:])
    edges, positions = _empty((int(offsets[-1]), 2), np.int32), _empty((n, d), coords.dtype)
    in_parallel(_edges_centroids, pieces(0, n), coords, nb, offsets, edges, positions)
    return nb, open_ends, edges, positions


@numba.njit(cache=True, nogil=True)
def _tet_entries(labels, tet_edges, first):
    """Each simplex's first ring entry (see ``_tet_successors``) into ``first``; their
    count."""
    m = 0
    for t in range(labels.shape[0]):
        first[t] = m
        for e in range(6):
            m += labels[t, tet_edges[e, 0]] != labels[t, tet_edges[e, 1]]
    return m


@numba.njit(cache=True, nogil=True)
def _tet_successor_rows(labels, nb, point_ids, tet_edges, corners, slot, first, u, nxt,
                        lo, hi):
    """The ring entries of simplices ``[lo, hi)`` and their successors (see
    ``_tet_successors``) into ``u`` and ``nxt``; a status (1: not conforming)."""
    for t in range(lo, hi):
        r = first[t]
        for e in range(6):
            i, j = tet_edges[e, 0], tet_edges[e, 1]
            if labels[t, i] == labels[t, j]:
                continue
            code = 2 * e + (labels[t, i] < labels[t, j])
            u[r] = 16 * t + code
            nxt[r] = -1
            nt = nb[t, corners[2, code]]
            if nt >= 0:
                pa, pb = point_ids[t, corners[0, code]], point_ids[t, corners[1, code]]
                qa, qb = -1, -1
                for q in range(4):
                    if qa < 0 and point_ids[nt, q] == pa:
                        qa = q
                    if qb < 0 and point_ids[nt, q] == pb:
                        qb = q
                if qa < 0 or qb < 0 or labels[nt, qa] == labels[nt, qb]:
                    return 1
                nxt[r] = first[nt]  # plus nt's entries before edge (qa, qb)
                for f in range(slot[qa, qb]):
                    nxt[r] += labels[nt, tet_edges[f, 0]] != labels[nt, tet_edges[f, 1]]
            r += 1
    return 0


def _tet_successors(labels, nb, point_ids):
    """The ring entries of tetrahedra, in (simplex, edge) order, as ``u`` = 16 t + code
    (see ``_rings_3d``), and each one's successor ``nxt``: the entry of the same edge (the
    same two point ids) in the simplex across facet ``_CORNERS[2, code]``, -1 where there
    is none; int32 where they fit. Raises ValueError where that simplex lacks the edge, or
    has it without an entry. Simplices are independent: on the pool's threads."""
    n = len(labels)
    first = _empty(n, np.int32 if 6 * n < 2**31 else np.int64)
    m = _tet_entries(labels, _TET_EDGES, first)
    u = _empty(m, np.int32 if 16 * n < 2**31 else np.int64)
    nxt = _empty(m, first.dtype)
    if any(in_parallel(_tet_successor_rows, pieces(0, n), labels, nb, point_ids, _TET_EDGES,
                       _CORNERS, _SLOT, first, u, nxt)):
        raise ValueError(_NON_CONFORMING)
    return u, nxt


def _rings_3d(labels, nb, point_ids, kuhn_perm, open_ends: bool):
    """The rings of tetrahedra: (vertices, next corner, edge corners, offsets, closed).

    Rings are sorted by their edge's point ids (inside, outside), then by their start
    entry, which is the entry without predecessor for an open ring and the smallest for a
    closed one. ``open_ends``: whether some active facet has no neighbour (so rings may be
    open).
    """
    # One ring entry per (simplex t, edge) whose edge joins an inside and an outside
    # corner, written u = 16 t + code with code = 2 edge + (whether the edge's first
    # corner is the outside one); _CORNERS[:, code] are its corners (a, b, c): the ring
    # goes on across the facet opposite c.
    span = int(point_ids.max()) + 1
    if kuhn_perm is not None:
        perm = kuhn_perm
        next_code, first = _kuhn_ring_tables()
        start, is_open, n_entries = _kuhn_ring_starts(labels, nb, perm, first, _TET_EDGES,
                                                      _CORNERS, open_ends)
        m = len(start)
        size, keep, key = out = _empty(m, np.int64), _empty(m, np.int8), _empty(m, np.int64)
        if any(in_parallel(_kuhn_ring_sizes, pieces(0, m), start, is_open, nb, perm, point_ids,
                           span, next_code, _CORNERS, n_entries, out)):  # rings on the threads
            raise ValueError(_NON_CONFORMING)
        ring = np.flatnonzero(keep)
        start, offsets, closed = _sorted_rings(start[ring], size[ring], keep[ring] == 1,
                                               key[ring], n_entries)
        return *_kuhn_walk(start, offsets, nb, perm, next_code, _CORNERS, n_entries), \
            offsets, closed
    u, nxt = _tet_successors(labels, nb, point_ids)
    start, size, closed, _, status = _chains(nxt)
    if status:
        raise ValueError(_NON_CONFORMING)
    key = _ring_keys(u, start, point_ids, _CORNERS, span)
    start, offsets, closed = _sorted_rings(start, size, closed, key, len(u))
    return *_write_rings(start, offsets, nxt, u, _CORNERS), offsets, closed


# _CORNERS_2D[:, code]: corners (a, b, c) of a triangle's curve entry. Code j < 3: the
# curve leaves across the edge opposite corner c = j, from inside corner a = j+2 to
# outside corner b = j+1. Code 3 + j (a junction: three labels, one edge per pair): the
# curve came in across that edge (inside a = j+1, outside b = j+2) and ends here.
_CORNERS_2D = np.array([[2, 0, 1, 1, 2, 0], [1, 2, 0, 2, 0, 1], [0, 1, 2, 0, 1, 2]], np.int8)


def _rings_2d(labels, nb):
    """The curves of triangles: (vertices, next corner, edge corners, offsets, closed).

    A triangle of two labels has one curve entry; a junction (three labels) one per pair
    of labels, where the curve of that pair starts or ends (so a curve that meets a
    junction is open there). Curves are sorted by their smallest entry (their smallest
    vertex, without junctions); one starts at its entry without predecessor, else
    (closed) at its smallest.
    """
    j = np.arange(3)
    # The curve leaves through the counter-clockwise edge (j+1 -> j+2) that goes from the
    # smaller label (outside) to the larger (inside); that keeps the inside on its left.
    exits = labels[:, (j + 1) % 3] < labels[:, (j + 2) % 3]
    three = (labels != labels[:, [1, 2, 0]]).all(axis=1)
    first = np.r_[0, np.cumsum(1 + 2 * three)]
    # Entries: a two-label triangle's exit edge; each edge of a junction.
    t, e = np.nonzero(np.where(three[:, None], True, j == np.argmax(exits, axis=1)[:, None]))
    leaves = exits[t, e]
    nt = nb[t, e].astype(np.int64)
    go = leaves & (nt >= 0)
    q = np.argmax(nb[nt[go]] == t[go, None], axis=1)  # the shared edge in the next triangle
    nxt = np.full(len(t), -1, np.int64)
    nxt[go] = first[nt[go]] + np.where(three[nt[go]], q, 0)
    start, size, closed, low, status = _chains(nxt)
    if status:
        raise ValueError(_NON_CONFORMING)
    start, offsets, closed = _sorted_rings(start, size, closed, low, len(t))
    return *_write_rings(start, offsets, nxt, 16 * t + np.where(leaves, e, 3 + e),
                         _CORNERS_2D), offsets, closed


def build(coords, point_ids, labels, densities, neighbors, simplex_ids, corners,
          kuhn_perm=None) -> DualMesh:
    """The dual mesh of the given active simplices.

    Args:
        coords: ``(n, d+1, d)`` positively ordered corner coordinates.
        point_ids: ``(n, d+1)`` int, the tessellation's point index of each corner.
        labels: ``(n, d+1)`` integer corner labels (ordered: an edge's inside end is its
            larger label), each simplex with two labels or more.
        densities: ``(n, d+1)`` corner densities.
        neighbors: ``(n, d+1)`` index (among these n) of the simplex across facet j, or -1;
            needed at least for the active facets.
        simplex_ids, corners: carried into the mesh (see DualMesh).
        kuhn_perm: 3D only, optional ``(n,)``: the simplices are the Kuhn tetrahedra
            (``tessellate.kuhn``) with these permutation indices; their rings then come from
            tables rather than from matching corners.
    """
    n, k, d = coords.shape
    if n == 0:
        return empty_mesh(d, coords.dtype)
    # One layout and index type from every tessellation: one compilation of each kernel.
    coords, labels = np.ascontiguousarray(coords), np.ascontiguousarray(labels)
    neighbors = np.ascontiguousarray(neighbors, np.int32 if n < 2**31 else np.int64)
    nb, open_ends, edges, positions = _facets_edges_centroids(coords, labels, neighbors)
    if d == 3:
        rings = _rings_3d(labels, nb, point_ids, kuhn_perm, open_ends)
    else:
        rings = _rings_2d(labels, nb)
    return DualMesh(
        positions=positions,
        simplices=coords,
        neighbors=nb,
        edges=edges,
        labels=labels,
        densities=np.asarray(densities, coords.dtype),
        corners=np.asarray(corners, np.int64),
        simplex_ids=np.asarray(simplex_ids, np.int64),
        ring_offsets=rings[3],
        ring_vertices=rings[0],
        ring_next=rings[1].astype(np.int8, copy=False),
        ring_edge=rings[2].astype(np.int8, copy=False),
        ring_closed=rings[4],
    )
