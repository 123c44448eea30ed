"""The dual mesh of the active simplices (thesis 3.c): vertices, edges and rings."""

from __future__ import annotations

import functools

import numpy as np

from ._mesh import DualMesh
from ._tessellate import kuhn

# The 6 edges (i, j) of a tetrahedron with its two other corners (k, l), each row an even
# permutation of (0, 1, 2, 3): for a positively ordered tetrahedron det(pj-pi, pk-pi, pl-pi)
# > 0, so turning from k to l is counter-clockwise about the edge i -> j.
_TET_EDGES = np.array(
    [(0, 1, 2, 3), (0, 2, 3, 1), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 2, 0), (2, 3, 0, 1)]
)
# _ABC[edge, i is outside]: corners (a, b, c) of a ring entry: a inside, b outside, c the
# corner across whose opposite facet the ring continues (swapping i, j and k, l keeps the
# permutation even).
_ABC = np.stack([_TET_EDGES[:, :3], _TET_EDGES[:, [1, 0, 3]]], axis=1)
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


def _walk_rings(nxt: np.ndarray, closed_start: np.ndarray, key):
    """Order entries into rings by following ``nxt`` (-1 ends an open ring).

    A ring starts at its entry without predecessor, or where closed at its entry marked in
    ``closed_start`` (one per closed ring; marks on open rings are ignored). Rings are
    sorted by ``key(start entries)``. Returns the entries ring after ring, the ring offsets
    and whether each ring is closed.
    """
    n = len(nxt)
    has_pred = np.zeros(n + 1, bool)
    has_pred[nxt] = True  # nxt = -1 marks the spare last slot
    has_pred = has_pred[:-1]
    if has_pred.sum() != n - (nxt < 0).sum():  # an entry with two predecessors
        raise ValueError(_NON_CONFORMING)
    start = np.flatnonzero(~has_pred | closed_start)
    steps = []  # (ring, entry) at each rank
    cur, live = start, np.arange(len(start))
    closed = np.zeros(len(start), bool)
    size = np.zeros(len(start), np.int64)
    while len(cur):
        steps.append((live, cur))
        size[live] += 1
        cur = nxt[cur]
        back = cur == start[live]
        closed[live[back]] = True
        keep = (cur >= 0) & ~back
        cur, live = cur[keep], live[keep]
    # Walks from marks on open rings reach the end without being a start: drop them.
    valid = closed | ~has_pred[start]
    if size[valid].sum() != n:
        raise ValueError(_NON_CONFORMING)
    ring = np.flatnonzero(valid)
    k = key(start[ring])
    order = np.argsort(k)
    if np.any(k[order[1:]] == k[order[:-1]]):  # two rings about one edge
        raise ValueError(_NON_CONFORMING)
    ring = ring[order]
    offsets = np.r_[0, np.cumsum(size[ring])]
    at = np.full(len(start), -1, np.int64)  # each ring's offset in the output
    at[ring] = offsets[:-1]
    out = np.empty(n, np.int64)
    for r, (live, cur) in enumerate(steps):
        pos = at[live]
        if len(ring) < len(start):
            pos, cur = pos[pos >= 0], cur[pos >= 0]
        out[pos + r] = cur
    return out, offsets.astype(np.int32), closed[ring]


@functools.cache
def _kuhn_ring_tables():
    """Tables for the rings of the 3D Kuhn tetrahedra, with corners ordered as ``kuhn``
    orders them, by permutation index p, facet c and edge e (a row of _TET_EDGES):

    - ``next_edge[p, 2 * e + s]``: the row of the same edge in the tetrahedron across the
      facet that a ring entry with code ``2 * e + s`` continues through (see ``build``);
    - ``first[p, 2 * e + s]``: whether p's tetrahedron has the smallest id of those about
      edge e (where a closed ring starts).

    Read off the centre cell of a 3^3-cell lattice, which holds every tetrahedron that
    shares an edge with the centre cell's.
    """
    ids, coords, nb_ids = kuhn(np.argwhere(np.ones((3, 3, 3))), (4, 4, 4))
    next_edge = np.zeros((6, 4, 6), np.int64)
    first = np.zeros((6, 6), bool)
    for p in range(6):
        t = 13 * 6 + p  # the centre cell's tetrahedra
        for e, (i, j) in enumerate(_TET_EDGES[:, :2]):
            has = [np.all(coords == coords[t, c], axis=2).any(axis=1) for c in (i, j)]
            first[p, e] = ids[has[0] & has[1]].min() == ids[t]
            for c in range(4):
                q = coords[nb_ids[t, c]]
                ends = [np.flatnonzero(np.all(q == coords[t, c2], axis=1)) for c2 in (i, j)]
                if c not in (i, j):
                    next_edge[p, c, e] = _SLOT[ends[0][0], ends[1][0]]
    c = _ABC[:, :, 2].ravel()  # by code, the facet the ring continues through
    return next_edge[:, c, np.arange(12) // 2], first[:, np.arange(12) // 2]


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
    labels = labels.astype(np.int8)
    # Facet j is active when the corners other than j carry both labels.
    lsum = labels.sum(axis=1, keepdims=True) - labels
    active_facet = (lsum > 0) & (lsum < d)
    nb = np.where(active_facet, neighbors, -1).astype(np.int32)
    # Dual edges (i, j), i < j, sorted: rows are i, and each row's j sorted.
    big = np.iinfo(np.int32).max
    row_j = np.where(nb > np.arange(n, dtype=np.int32)[:, None], nb, big)
    for i, j in [(0, 1), (1, 2), (0, 1)] if k == 3 else [(0, 1), (2, 3), (0, 2), (1, 3), (1, 2)]:
        row_j[:, i], row_j[:, j] = np.minimum(row_j[:, i], row_j[:, j]), \
            np.maximum(row_j[:, i], row_j[:, j])  # a sorting network for the rows
    i, slot = np.nonzero(row_j < big)
    edges = np.stack([i.astype(np.int32), row_j[i, slot]], axis=1)

    if d == 3:
        # One ring entry per (simplex, edge) whose edge joins an inside and an outside
        # corner; entries numbered in (simplex, edge) order. Each entry's code is
        # 2 * edge + (whether the edge's first corner is the outside one).
        li = labels[:, _TET_EDGES[:, 0]]
        is_entry = (li != labels[:, _TET_EDGES[:, 1]]).ravel()
        f = np.flatnonzero(is_entry)
        t = f // 6
        code = 2 * (f - 6 * t) + (li.ravel()[f] == 0)
        abc = _ABC.reshape(12, 3)
        nxt_corner = abc[code, 2]
        nt = nb.ravel()[t * 4 + nxt_corner]  # the next simplex
        has_next = nt >= 0
        point_ids = point_ids.ravel()

        def ends(e):  # point ids (inside, outside) of entries e's edge
            return point_ids[t[e] * 4 + abc[code[e], 0]], point_ids[t[e] * 4 + abc[code[e], 1]]

        # The next simplex's edge with the same endpoints.
        if kuhn_perm is not None:
            next_edge, first = _kuhn_ring_tables()
            pc = kuhn_perm[t] * 12 + code
            next_edge = next_edge.ravel()[pc]
        else:
            pa, pb = ends(slice(None))
            q = point_ids.reshape(n, 4)[np.maximum(nt, 0)]
            qa, qb = np.argmax(q == pa[:, None], axis=1), np.argmax(q == pb[:, None], axis=1)
            rows = np.arange(len(t))
            if np.any(has_next & ((q[rows, qa] != pa) | (q[rows, qb] != pb))):
                raise ValueError(_NON_CONFORMING)
            next_edge = _SLOT[qa, qb]
        entry_of = np.cumsum(is_entry) - 1  # (simplex, edge) -> entry
        nxt = np.where(has_next, entry_of[nt * 6 + next_edge], -1)  # (nt = -1 wraps around)
        if kuhn_perm is not None:
            # A closed ring starts at the first of its simplices: a Kuhn table lookup.
            closed_start = first.ravel()[pc]
        else:
            m, end = _chain_minima(nxt)
            closed_start = (m == np.arange(len(nxt))) & ~end
        span = int(point_ids.max()) + 1

        def key(e):
            pa, pb = ends(e)
            return pa * span + pb

        perm, offsets, closed = _walk_rings(nxt, closed_start, key)
        t, code = t[perm], code[perm]
        ring_next, ring_edge = abc[code, 2], abc[code, :2]
    else:
        # Triangles: the curve leaves through the counter-clockwise edge (j+1 -> j+2) that
        # goes from an outside to an inside corner; that keeps the inside on its left.
        j = np.arange(3)
        exits = (labels[:, (j + 1) % 3] == 0) & (labels[:, (j + 2) % 3] == 1)
        nxt_corner = np.argmax(exits, axis=1)
        t = np.arange(n)
        nt = nb[t, nxt_corner]
        nxt = nt.astype(np.int64)
        # Curves are sorted by their smallest vertex and a closed one starts there.
        m, end = _chain_minima(nxt)
        perm, offsets, closed = _walk_rings(nxt, (m == t) & ~end, lambda e: m[e])
        t, nxt_corner = perm, nxt_corner[perm]
        ring_next = nxt_corner
        ring_edge = np.stack([(nxt_corner + 2) % 3, (nxt_corner + 1) % 3], axis=1)

    # The centroids, summed in the order np.mean uses (and cheaper than it).
    positions = coords[:, 0] + coords[:, 1]
    for i in range(2, k):
        positions += coords[:, i]
    positions /= k
    return DualMesh(
        positions=positions,
        simplices=coords,
        neighbors=nb,
        edges=edges,
        labels=labels,
        densities=np.asarray(densities, coords.dtype),
        corners=np.asarray(corners, np.int64),
        simplex_ids=np.asarray(simplex_ids, np.int64),
        ring_offsets=offsets,
        ring_vertices=t.astype(np.int32),
        ring_next=ring_next.astype(np.int8),
        ring_edge=ring_edge.astype(np.int8),
        ring_closed=closed,
    )
