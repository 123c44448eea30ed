"""The dual mesh of the active simplices (thesis 3.c): vertices, edges and rings."""

from __future__ import annotations

import functools

import numba
import numpy as np

from ._mesh import DualMesh
from ._tessellate import kuhn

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


def _chain_minima(nxt: np.ndarray):
    """For each entry, the smallest entry reached from it by following ``nxt`` (-1 ends a
    chain; a closed cycle is all reached) and whether its chain ends.

    Pointer doubling: after round r, ``m[i]`` is the minimum and ``end[i]`` whether the
    chain ends within the 2^r entries from i on. Once a round changes neither, no later
    round does (each entry already has the minimum and end of the window after it).
    """
    idx = np.arange(len(nxt), dtype=nxt.dtype)
    jump = np.where(nxt >= 0, nxt, idx)
    m, end = idx, nxt < 0
    while True:
        m2, end2 = np.minimum(m, m[jump]), end | end[jump]
        if np.array_equal(m2, m) and np.array_equal(end2, end):
            return m, end
        m, end, jump = m2, end2, jump[jump]


def _walk_rings(start, advance, open_start, n_entries: int, key):
    """Walk the rings from their start entries.

    Entries are integers; ``advance(u)`` gives the entries after entries ``u`` (negative
    where a ring ends). A walk stops where it ends or comes back to its start. Walks that
    end are kept only from ``open_start`` (marks meant for closed rings may also lie on
    open ones). Rings are sorted by ``key(start entries)``, then by start entry; only open
    rings may share a key (an edge whose star given simplices break up). Returns the
    entries ring after ring, the ring offsets and whether each ring is closed.
    """
    steps = []  # (ring, entry) at each rank
    cur, live = start, np.arange(len(start))
    closed = np.zeros(len(start), bool)
    size = np.zeros(len(start), np.int64)
    while len(cur):
        if len(steps) > n_entries:  # a walk caught in a cycle that misses its start
            raise ValueError(_NON_CONFORMING)
        steps.append((live, cur))
        cur = advance(cur)
        back = cur == start[live]
        keep = (cur >= 0) & ~back
        if not keep.all():
            closed[live[back]] = True
            size[live[~keep]] = len(steps)
            cur, live = cur[keep], live[keep]
    ring = np.flatnonzero(closed | open_start)
    if size[ring].sum() != n_entries:
        raise ValueError(_NON_CONFORMING)
    k = key(start[ring])
    order = np.lexsort((start[ring], k))
    # Two rings about one edge: only open ones, where missing simplices (given ones with an
    # unknown corner) break up the edge's star; never a closed one.
    twice = np.flatnonzero(k[order[1:]] == k[order[:-1]])
    if np.any(closed[ring[order[twice]]] | closed[ring[order[twice + 1]]]):
        raise ValueError(_NON_CONFORMING)
    ring = ring[order]
    offsets = np.r_[0, np.cumsum(size[ring])]
    at = np.full(len(start), -1, np.int64)  # each ring's offset in the output
    at[ring] = offsets[:-1]
    out = np.empty(n_entries, start.dtype)
    for r, (live, cur) in enumerate(steps):
        pos = at[live]
        if len(ring) < len(start):
            pos, cur = pos[pos >= 0], cur[pos >= 0]
        out[pos + r] = cur
    return out, offsets.astype(np.int32), closed[ring]


def _has_pred(nxt: np.ndarray) -> np.ndarray:
    """Whether each entry is some entry's ``nxt``; raises if one is two entries'."""
    has_pred = np.zeros(len(nxt) + 1, bool)
    has_pred[nxt] = True  # nxt = -1 marks the spare last slot
    if has_pred[:-1].sum() != (nxt >= 0).sum():
        raise ValueError(_NON_CONFORMING)
    return has_pred[:-1]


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
# pass of gathers over all live rings per ring rank (about 45% of a brain's extraction at
# a single threshold); compiled (numba, a dependency for this), it is one pass over the
# entries, twice: once to size the rings, once to write them in their sorted order.
@numba.njit(cache=True, nogil=True)
def _kuhn_walk_sizes(labels, nb, perm, point_ids, span, next_code, first, tet_edges,
                     corners, open_ends):
    """Every ring start (16 t + code, see ``_rings_3d``): where a closed ring starts (its
    first simplex) or, when ``open_ends``, an open one does (no predecessor). Returns the
    starts, their rings' sizes, ``keep`` (1 closed, 2 open ring from its open start, 0 a
    walk to drop: a closed-ring mark on an open ring), their keys (the edge's point ids,
    inside * span + outside), the number of entries and a status (1: not conforming)."""
    n = labels.shape[0]
    starts = np.empty(6 * n, np.int64)
    is_open = np.zeros(6 * n, np.bool_)
    m = 0
    n_entries = 0
    for t in range(n):
        for e in range(6):
            i, j = tet_edges[e, 0], tet_edges[e, 1]
            if labels[t, i] == labels[t, j]:
                continue
            n_entries += 1
            code = 2 * e + (1 if labels[t, i] == 0 else 0)
            other = 6 - corners[0, code] - corners[1, code] - corners[2, code]
            o = open_ends and nb[t, other] < 0
            if first[perm[t], e] or o:
                starts[m] = 16 * t + code
                is_open[m] = o
                m += 1
    size = np.zeros(m, np.int64)
    keep = np.zeros(m, np.int8)
    key = np.empty(m, np.int64)
    for r in range(m):
        u = starts[r]
        t, code = u >> 4, u & 15
        key[r] = point_ids[t, corners[0, code]] * span + point_ids[t, corners[1, code]]
        k = 0
        while True:
            k += 1
            if k > n_entries:
                return starts[:m], size, keep, key, n_entries, 1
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
    return starts[:m], size, keep, key, n_entries, 0


@numba.njit(cache=True, nogil=True)
def _kuhn_walk(starts, offsets, nb, perm, next_code, corners, n_entries):
    """Each ring walked from its start and written at its offset: per entry its simplex,
    the corner across whose facet the ring goes on, and the edge's (inside, outside)
    corners."""
    tet = np.empty(n_entries, np.int32)
    nxt = np.empty(n_entries, np.int8)
    edge = np.empty((n_entries, 2), np.int8)
    for r in range(len(starts)):
        u = starts[r]
        for k in range(offsets[r], offsets[r + 1]):
            t, code = u >> 4, u & 15
            tet[k], nxt[k] = t, corners[2, code]
            edge[k, 0], edge[k, 1] = corners[0, code], corners[1, code]
            u = 16 * nb[t, corners[2, code]] + next_code[12 * perm[t] + code]
    return tet, nxt, edge


# The per-vertex passes of build, compiled (numba): a dozen NumPy passes over (n, d+1)
# arrays before (a third of build on a brain).
@numba.njit(cache=True, nogil=True)
def _facets_edges_centroids(coords, labels, neighbors):
    """The neighbours across active facets (a facet is active when the corners other than
    its own carry both labels; -1 elsewhere), whether some active facet has none, the dual
    edges (i, j), i < j, sorted, and the centroids (summed corner by corner, as NumPy's
    mean does)."""
    n, k, d = coords.shape
    nb = np.empty((n, k), np.int32)
    open_ends = False
    m = 0
    for t in range(n):
        s = 0
        for j in range(k):
            s += labels[t, j]
        for j in range(k):
            r = s - labels[t, j]
            nb[t, j] = neighbors[t, j] if 0 < r < d else -1
            if 0 < r < d and neighbors[t, j] < 0:
                open_ends = True
            if nb[t, j] > t:
                m += 1
    edges = np.empty((m, 2), np.int32)
    row = np.empty(k, np.int32)
    e = 0
    for t in range(n):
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
        for i in range(c):
            edges[e, 0], edges[e, 1] = t, row[i]
            e += 1
    positions = np.empty((n, d), coords.dtype)
    for t in range(n):
        for a in range(d):
            x = coords[t, 0, a] + coords[t, 1, a]
            for j in range(2, k):
                x += coords[t, j, a]
            positions[t, a] = x / k
    return nb, open_ends, edges, positions


def _rings_3d(labels, nb, point_ids, kuhn_perm, open_ends: bool):
    """The rings of tetrahedra: (vertices, next corner, edge corners, offsets, closed).

    ``open_ends``: whether some active facet has no neighbour (so rings may be open).
    """
    n = len(labels)
    # One ring entry per (simplex t, edge) whose edge joins an inside and an outside
    # corner, written u = 16 t + code with code = 2 edge + (whether the edge's first
    # corner is the outside one); _CORNERS[:, code] are its corners (a, b, c).
    a, b, c = _CORNERS
    point_ids = point_ids.ravel()
    span = int(point_ids.max()) + 1

    def unpack(u):
        return u >> 4, u & 15

    def key(u):  # sorts rings by their edge's point ids (inside, outside)
        t, code = unpack(u)
        return point_ids[t * 4 + a[code]] * span + point_ids[t * 4 + b[code]]

    if kuhn_perm is not None:
        next_code, first = _kuhn_ring_tables()
        start, size, keep, k, n_entries, status = _kuhn_walk_sizes(
            labels, nb, kuhn_perm.astype(np.int64), point_ids.reshape(n, 4), span, next_code,
            first, _TET_EDGES, _CORNERS, open_ends)
        if status:
            raise ValueError(_NON_CONFORMING)
        ring = np.flatnonzero(keep)
        start, size, closed, k = start[ring], size[ring], keep[ring] == 1, k[ring]
        order = np.argsort(k, kind="stable")  # then by start, as the starts are sorted
        twice = np.flatnonzero(k[order[1:]] == k[order[:-1]])
        if size.sum() != n_entries or np.any(closed[order[twice]] | closed[order[twice + 1]]):
            raise ValueError(_NON_CONFORMING)
        start, size, closed = start[order], size[order], closed[order]
        offsets = np.r_[0, np.cumsum(size)].astype(np.int32)
        return *_kuhn_walk(start, offsets, nb, kuhn_perm.astype(np.int64), next_code,
                           _CORNERS, n_entries), offsets, closed
    else:
        li = np.take(labels, _TET_EDGES[:, 0], axis=1)
        is_entry = li != np.take(labels, _TET_EDGES[:, 1], axis=1)
        n_entries = int(is_entry.sum())
        # The successor: the next simplex's entry with the same edge end points.
        f = np.flatnonzero(is_entry)  # the entries in (t, edge) order
        u = 16 * (f // 6) + 2 * (f % 6) + (li.ravel()[f] == 0)
        t, code = unpack(u)
        nt = nb.ravel()[t * 4 + c[code]].astype(np.int64)
        pa, pb = point_ids[t * 4 + a[code]], point_ids[t * 4 + b[code]]
        q = np.take(point_ids.reshape(n, 4), np.maximum(nt, 0), axis=0)  # its corners
        qa, qb = np.argmax(q == pa[:, None], axis=1), np.argmax(q == pb[:, None], axis=1)
        rows = np.arange(len(u))
        if np.any((nt >= 0) & ((q[rows, qa] != pa) | (q[rows, qb] != pb))):
            raise ValueError(_NON_CONFORMING)
        entry_of = np.cumsum(is_entry) - 1  # (simplex, edge) -> entry
        nxt = np.where(nt >= 0, entry_of[nt * 6 + _SLOT[qa, qb]], -1)  # nt = -1 wraps
        # A ring starts at its entry without predecessor, else at its first entry.
        has_pred = _has_pred(nxt)
        m, end = _chain_minima(nxt)
        start = np.flatnonzero(~has_pred | ((m == rows) & ~end))
        ring, offsets, closed = _walk_rings(start, lambda e: nxt[e], ~has_pred[start],
                                            n_entries, lambda e: key(u[e]))
        t, code = unpack(u[ring])
        return t.astype(np.int32), np.take(c, code), \
            np.stack([np.take(a, code), np.take(b, code)], axis=1), offsets, closed


def _rings_2d(labels, nb):
    """The curves of triangles: (vertices, next corner, edge corners, offsets, closed)."""
    n = len(labels)
    # The curve leaves through the counter-clockwise edge (j+1 -> j+2) that goes from an
    # outside to an inside corner; that keeps the inside on its left.
    j = np.arange(3)
    exits = (labels[:, (j + 1) % 3] == 0) & (labels[:, (j + 2) % 3] == 1)
    nxt_corner = np.argmax(exits, axis=1)
    nxt = nb[np.arange(n), nxt_corner].astype(np.int64)
    # Curves are sorted by their smallest vertex; one starts at its vertex without
    # predecessor, else (closed) at its smallest.
    has_pred = _has_pred(nxt)
    m, end = _chain_minima(nxt)
    start = np.flatnonzero(~has_pred | ((m == np.arange(n)) & ~end))
    t, offsets, closed = _walk_rings(start, lambda e: nxt[e], ~has_pred[start], n,
                                     lambda e: m[e])
    ring_next = nxt_corner[t].astype(np.int8)
    ring_edge = np.stack([(ring_next + 2) % 3, (ring_next + 1) % 3], axis=1)
    return t.astype(np.int32), ring_next, ring_edge, offsets, closed


def build(coords, point_ids, labels, densities, neighbors, simplex_ids, corners,
          kuhn_perm=None) -> DualMesh:
    """The dual mesh of the given active simplices.

    Args:
        coords: ``(n, d+1, d)`` positively ordered corner coordinates.
        point_ids: ``(n, d+1)`` int, the tessellation's point index of each corner.
        labels: ``(n, d+1)`` corner labels, each simplex with both 0 and 1.
        densities: ``(n, d+1)`` corner densities.
        neighbors: ``(n, d+1)`` index (among these n) of the simplex across facet j, or -1;
            needed at least for the active facets.
        simplex_ids, corners: carried into the mesh (see DualMesh).
        kuhn_perm: 3D only, optional ``(n,)``: the simplices are the Kuhn tetrahedra
            (``_tessellate.kuhn``) with these permutation indices; their rings then come from
            tables rather than from matching corners.
    """
    n, k, d = coords.shape
    if n == 0:
        return empty_mesh(d, coords.dtype)
    labels = labels.astype(np.int8, copy=False)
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
