"""The dual mesh of the active simplices (thesis 3.c): vertices, edges and rings."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ._mesh import DualMesh

# The 6 edges (i, j) of a tetrahedron with its two other corners (k, l), each row an even
# permutation of (0, 1, 2, 3): for a positively ordered tetrahedron det(pj-pi, pk-pi, pl-pi)
# > 0, so turning from k to l is counter-clockwise about the edge i -> j.
_TET_EDGES = np.array(
    [(0, 1, 2, 3), (0, 2, 3, 1), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 2, 0), (2, 3, 0, 1)]
)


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


def _order_rings(group: np.ndarray, nxt: np.ndarray):
    """Order entries into rings by following ``nxt`` (-1 ends an open ring).

    ``group[k]`` is entry k's ring (entries sorted by group). Returns the permutation that
    lists each ring from its start (the entry without predecessor, else its first entry),
    the ring offsets and whether each ring is closed.
    """
    k = len(group)
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    sizes = np.diff(np.r_[starts, k])
    has_pred = np.zeros(k, bool)
    has_pred[nxt[nxt >= 0]] = True
    key = np.where(has_pred, k, np.arange(k))
    first_open = np.minimum.reduceat(key, starts)
    closed = first_open == k
    start = np.where(closed, starts, first_open)
    rank = np.full(k, -1, np.int64)
    cur, live = start.copy(), np.arange(len(start))
    for r in range(sizes.max()):
        rank[cur] = r
        cur = nxt[cur]
        keep = (cur >= 0) & (cur != start[live])
        cur, live = cur[keep], live[keep]
    if len(live) or np.any(rank < 0):
        raise ValueError("the tessellation is not a conforming simplicial complex")
    order = np.lexsort((rank, group))
    return order, np.r_[0, np.cumsum(sizes)].astype(np.int32), closed


def build(coords, point_ids, labels, densities, neighbors, simplex_ids, corners) -> DualMesh:
    """The dual mesh of the given active simplices.

    Args:
        coords: ``(n, d+1, d)`` positively ordered corner coordinates.
        point_ids: ``(n, d+1)`` int, the tessellation's point index of each corner.
        labels: ``(n, d+1)`` corner labels, each simplex with both 0 and 1.
        densities: ``(n, d+1)`` corner densities.
        neighbors: ``(n, d+1)`` index (among these n) of the simplex across facet j, or -1;
            needed at least for the active facets.
        simplex_ids, corners: carried into the mesh (see DualMesh).
    """
    n, k, d = coords.shape
    if n == 0:
        return empty_mesh(d, coords.dtype)
    labels = labels.astype(np.int8)
    # Facet j is active when the corners other than j carry both labels.
    lsum = labels.sum(axis=1, keepdims=True) - labels
    active_facet = (lsum > 0) & (lsum < d)
    nb = np.where(active_facet, neighbors, -1).astype(np.int32)
    src = np.repeat(np.arange(n), k).reshape(n, k)
    pair = (nb >= 0) & (src < nb)
    edges = np.stack([src[pair], nb[pair]], axis=1).astype(np.int32)
    edges = edges[np.lexsort(edges.T[::-1])]

    if d == 3:
        e = _TET_EDGES
        li, lj = labels[:, e[:, 0]], labels[:, e[:, 1]]
        t, ei = np.nonzero(li != lj)
        row = e[ei]
        inside_first = (li[t, ei] == 1)[:, None]
        # (a, b, c, e): a inside, b outside, still an even permutation of the corners.
        abce = np.where(inside_first, row, row[:, [1, 0, 3, 2]])
        nxt_corner = abce[:, 2]  # the next tet counter-clockwise is across facet (a, b, e)
        pa, pb = point_ids[t, abce[:, 0]], point_ids[t, abce[:, 1]]
        key = pa * (int(point_ids.max()) + 1) + pb
        order = np.argsort(key, kind="stable")
        t, abce, nxt_corner, key = t[order], abce[order], nxt_corner[order], key[order]
        _, group = np.unique(key, return_inverse=True)
        nt = nb[t, nxt_corner]
        combined = group * n + t
        pos = np.minimum(np.searchsorted(combined, group * n + nt), len(t) - 1)
        if np.any((nt >= 0) & (combined[pos] != group * n + nt)):
            raise ValueError("the tessellation is not a conforming simplicial complex")
        nxt = np.where(nt >= 0, pos, -1)
        ring_edge = abce[:, :2]
    else:
        # Triangles: the curve leaves through the counter-clockwise edge (j+1 -> j+2) that
        # goes from an outside to an inside corner; that keeps the inside on its left.
        j = np.arange(3)
        exits = (labels[:, (j + 1) % 3] == 0) & (labels[:, (j + 2) % 3] == 1)
        nxt_corner = np.argmax(exits, axis=1)
        t = np.arange(n)
        nt = nb[t, nxt_corner]
        nxt = nt.astype(np.int64)
        graph = coo_matrix((np.ones(int((nt >= 0).sum())), (t[nt >= 0], nt[nt >= 0])), (n, n))
        _, comp = connected_components(graph, directed=True, connection="weak")
        # Renumber components by their smallest vertex so the order is deterministic.
        first = np.full(comp.max() + 1, n)
        np.minimum.at(first, comp, t)
        group = np.argsort(np.argsort(first))[comp]
        order = np.argsort(group, kind="stable")
        inv = np.empty(n, np.int64)
        inv[order] = np.arange(n)
        t, group, nxt_corner = t[order], group[order], nxt_corner[order]
        nxt = np.where(nxt[order] >= 0, inv[np.maximum(nxt[order], 0)], -1)
        ring_edge = np.stack([(nxt_corner + 2) % 3, (nxt_corner + 1) % 3], axis=1)

    perm, offsets, closed = _order_rings(group, nxt)
    return DualMesh(
        positions=coords.mean(axis=1),
        simplices=coords,
        neighbors=nb,
        edges=edges,
        labels=labels,
        densities=np.asarray(densities, coords.dtype),
        corners=np.asarray(corners, np.int64),
        simplex_ids=np.asarray(simplex_ids, np.int64),
        ring_offsets=offsets,
        ring_vertices=t[perm].astype(np.int32),
        ring_next=nxt_corner[perm].astype(np.int8),
        ring_edge=ring_edge[perm].astype(np.int8),
        ring_closed=closed,
    )
