"""Tessellations: Delaunay of scattered points, Kuhn cells of a lattice, user simplices.

Every function returns simplices as point indices, ordered positively
(``det(p1 - p0, ..., pd - p0) > 0``), and ``neighbors[t, j]``: the simplex across the
facet opposite corner ``j`` (-1 on the boundary).
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree


def orientations(coords: np.ndarray) -> np.ndarray:
    """Signed volume (times d!) of simplices given as ``(t, d+1, d)`` corner coordinates."""
    return np.linalg.det(coords[:, 1:] - coords[:, :1])


def orient(simplices: np.ndarray, neighbors: np.ndarray, det: np.ndarray):
    """Swap the last two corners (and facets) of negatively oriented simplices."""
    neg = det < 0
    for a in (simplices, neighbors):
        a[neg, -2:] = a[neg, -1:-3:-1]
    return simplices, neighbors


def delaunay(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A Delaunay tessellation of ``(N, d)`` distinct points with no degenerate simplex.

    Lattice-like data is full of co-spherical points, where Qhull's Delaunay returns
    zero-volume simplices (38,851 of 217,597 on the 32^3 lattice). We instead take the
    lower convex hull of the points lifted onto the paraboloid, with each lift lowered by a
    deterministic amount below a thousandth of the squared distance to the point's nearest
    neighbour. That is a regular triangulation for tiny weights: it breaks every
    co-spherical tie, is Delaunay wherever the Delaunay tessellation is unique, and has no
    flat simplex (a lower facet of a lifted point set never projects to a flat one).
    """
    n, d = points.shape
    c = points.mean(axis=0)
    u = (points - c) / np.abs(points - c).max()
    nn = cKDTree(u).query(u, k=2)[0][:, 1]
    w = np.random.default_rng(0).random(n)  # fixed seed: the same input gives the same mesh
    lift = np.einsum("ij,ij->i", u, u) - 1e-3 * nn**2 * w
    try:
        hull = ConvexHull(np.column_stack([u, lift]), qhull_options="Qt Qbb")
    except QhullError as e:  # pragma: no cover - inputs are validated before
        raise ValueError(f"degenerate geometry: Qhull failed ({str(e).splitlines()[0]})") from e
    lower = hull.equations[:, d] < 0
    simplices = hull.simplices[lower].astype(np.int64)
    local = np.full(len(lower), -1, np.int64)
    local[lower] = np.arange(lower.sum())
    neighbors = local[hull.neighbors[lower]]
    det = orientations(points[simplices])
    scale = np.median(nn * np.abs(points - c).max()) ** d
    if np.any(np.abs(det) <= 1e-9 * scale):
        raise ValueError("degenerate geometry: the tessellation has a flat simplex")
    if len(np.unique(simplices)) != n:
        raise ValueError("degenerate geometry: some points are not vertices of the tessellation")
    return orient(simplices, neighbors, det)


def neighbors_from_simplices(simplices: np.ndarray) -> np.ndarray:
    """``neighbors[t, j]`` of a simplicial complex given only as ``(t, d+1)`` point indices.

    Raises ValueError when a facet is shared by more than two simplices.
    """
    t, k = simplices.shape
    facets = np.sort(
        np.stack([np.delete(simplices, j, axis=1) for j in range(k)], axis=1), axis=2
    ).reshape(t * k, k - 1)
    order = np.lexsort(facets.T[::-1])
    f = facets[order]
    same = np.all(f[1:] == f[:-1], axis=1)
    if np.any(same[1:] & same[:-1]):
        raise ValueError("simplices do not form a manifold complex: a facet is in 3 or more")
    nb = np.full(t * k, -1, np.int64)
    i = np.nonzero(same)[0]
    nb[order[i]] = order[i + 1] // k
    nb[order[i + 1]] = order[i] // k
    return nb.reshape(t, k)


# --- Kuhn (Freudenthal) cells ---------------------------------------------------------
# Cell c of a lattice splits into d! simplices, one per permutation s of the axes: the path
# c, c + e_s0, c + e_s0 + e_s1, ..., c + (1, ..., 1). Neighbouring cells split their common
# face the same way, and the result is a Delaunay tessellation of the lattice.


def _kuhn_tables(d: int):
    perms = list(itertools.permutations(range(d)))
    index = {p: i for i, p in enumerate(perms)}
    eye = np.eye(d, dtype=np.int64)
    steps = np.array([[np.zeros(d, np.int64)] + [eye[p[i]] for i in range(d)] for p in perms])
    offsets = np.cumsum(steps, axis=1)  # (d!, d+1, d) corner offsets within the cell
    nb_cell = np.zeros((len(perms), d + 1, d), np.int64)  # neighbour's cell offset
    nb_perm = np.zeros((len(perms), d + 1), np.int64)
    for i, p in enumerate(perms):
        nb_cell[i, 0] = eye[p[0]]
        nb_perm[i, 0] = index[p[1:] + p[:1]]
        nb_cell[i, d] = -eye[p[-1]]
        nb_perm[i, d] = index[p[-1:] + p[:-1]]
        for j in range(1, d):
            q = list(p)
            q[j - 1], q[j] = q[j], q[j - 1]
            nb_perm[i, j] = index[tuple(q)]
    parity = np.array([np.linalg.det(eye[list(p)]) for p in perms]) > 0
    return offsets, nb_cell, nb_perm, parity


def kuhn(cells: np.ndarray, shape: tuple[int, ...]):
    """Kuhn simplices of the given lattice cells.

    Args:
        cells: ``(K, d)`` integer corner-(0, ..., 0) coordinates of the cells, sorted by
            their flat C-order index.
        shape: the lattice's number of points per axis.

    Returns:
        ``(ids, simplices, nb_ids)``: the global simplex index ``d! * flat_cell + perm``
        ``(K*d!,)`` (sorted), point coordinates ``(K*d!, d+1, d)`` (positively ordered),
        and the global index of the simplex across each facet ``(K*d!, d+1)``, -1 outside
        the lattice.
    """
    d = len(shape)
    offsets, nb_cell, nb_perm, parity = _kuhn_tables(d)
    nperm = len(offsets)
    cell_shape = np.array(shape) - 1
    flat = np.ravel_multi_index(cells.T, cell_shape)
    ids = (flat[:, None] * nperm + np.arange(nperm)).ravel()
    simplices = (cells[:, None, None, :] + offsets[None]).reshape(-1, d + 1, d)
    ncells = cells[:, None, None, :] + nb_cell[None]  # (K, d!, d+1, d)
    inside = np.all((ncells >= 0) & (ncells < cell_shape), axis=-1)
    nflat = np.ravel_multi_index(np.moveaxis(np.where(inside[..., None], ncells, 0), -1, 0),
                                 cell_shape)
    nb_ids = np.where(inside, nflat * nperm + nb_perm[None], -1).reshape(-1, d + 1)
    odd = np.tile(~parity, len(cells))
    for a in (simplices, nb_ids):
        a[odd, -2:] = a[odd, -1:-3:-1]
    return ids, simplices, nb_ids
