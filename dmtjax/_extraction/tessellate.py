"""Tessellations: Delaunay of scattered points, Kuhn cells of a lattice, user simplices.

Every function returns simplices as point indices, ordered positively
(``det(p1 - p0, ..., pd - p0) > 0``), and ``neighbors[t, j]``: the simplex across the
facet opposite corner ``j`` (-1 on the boundary).
"""

from __future__ import annotations

import functools
import itertools

import numba
import numpy as np

from .._util.threads import CPUS, in_parallel, pieces, pool
from .fill import (
    MAX_EXTENT,
    Triangulation,
    _orient,
    conflict_ball,
    insertion_order,
    regular_tetrahedra,
)


@numba.njit(cache=True, nogil=True)
def _empty(shape, dtype):
    """``np.empty`` from numba's allocator (malloc), for the outputs that kernels fill on
    the pool's threads (``threads.in_parallel``). NumPy's own asks for huge pages, which
    on a machine whose memory is shared with other processes (a VM) can cost much system
    time in page faults, at random."""
    return np.empty(shape, dtype)


def orientations(coords: np.ndarray) -> np.ndarray:
    """Signed volume (times d!) of simplices given as ``(t, d+1, d)`` corner coordinates."""
    return np.linalg.det(coords[:, 1:] - coords[:, :1])


def orient(simplices: np.ndarray, neighbors: np.ndarray, det: np.ndarray):
    """Swap the last two corners (and facets) of negatively oriented simplices."""
    neg = det < 0
    for a in (simplices, neighbors):
        a[neg, -2:] = a[neg, -1:-3:-1]
    return simplices, neighbors


def lattice_weights(flat: np.ndarray) -> np.ndarray:
    """Tie-breaking weights of lattice points, a function of their flat index alone (so
    that any subset of a lattice is tessellated consistently): 1e-3 * hash in [0, 1).

    The hash (splitmix64) must be non-linear: with a linear one, the four corners of a
    lattice rectangle keep w_a + w_c = w_b + w_d and their tie survives.
    """
    z = flat.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return 1e-3 * (z >> np.uint64(11)).astype(np.float64) / 2.0**53


def delaunay(points: np.ndarray, weights: np.ndarray | None = None, strict: bool = True
             ) -> tuple[np.ndarray, np.ndarray]:
    """A Delaunay tessellation of ``(N, d)`` distinct points with no degenerate simplex.

    Lattice-like data is full of co-spherical points, where Qhull's Delaunay returns
    zero-volume simplices (38,851 of 217,597 on the 32^3 lattice). We instead take the
    lower convex hull of the points lifted onto the paraboloid, with each lift lowered by a
    deterministic amount below a thousandth of the squared distance to the point's nearest
    neighbour. That is a regular triangulation for tiny weights: it breaks every
    co-spherical tie, is Delaunay wherever the Delaunay tessellation is unique, and has no
    flat simplex (a lower facet of a lifted point set never projects to a flat one). An
    apex above the paraboloid replaces the vertical hull facets (as Qhull's ``Qz`` does),
    which otherwise break Qhull on flat hull faces.

    Nearly flat simplices can remain only on a nearly flat hull (a jittered lattice's
    faces); those with volume below 1e-4 of the median are peeled off from the hull
    inwards, which leaves a tessellation of a region just inside the hull. A simplex
    below 1e-8 of the median that cannot be peeled is an error.

    Args:
        points: ``(N, d)`` distinct points.
        weights: optional ``(N,)`` lift perturbations in squared units of ``points``
            (default: the rule above, which depends on the order of the points).
        strict: raise ValueError for a flat simplex or a point left out; ``False`` leaves
            those checks to a caller that keeps only some of the simplices.
    """
    # Imported here: only scattered points need Qhull (a volume's run never imports it).
    from scipy.spatial import ConvexHull, QhullError, cKDTree

    n, d = points.shape
    c = points.mean(axis=0)
    u = (points - c) / np.abs(points - c).max()
    if weights is None:
        nn = cKDTree(u).query(u, k=2)[0][:, 1]
        # A fixed seed: the same input gives the same mesh.
        weights_u = 1e-3 * nn**2 * np.random.default_rng(0).random(n)
    else:
        weights_u = weights / np.abs(points - c).max() ** 2
    lift = np.einsum("ij,ij->i", u, u) - weights_u
    lifted = np.vstack([np.column_stack([u, lift]), np.r_[np.zeros(d), lift.max() + 1]])
    try:
        hull = ConvexHull(lifted, qhull_options="Qt")
    except QhullError as e:  # pragma: no cover - inputs are validated before
        raise ValueError(f"degenerate geometry: Qhull failed ({str(e).splitlines()[0]})") from e
    lower = hull.equations[:, d] < -1e-6  # vertical facets (normal ~1e-16) are not lower
    simplices = hull.simplices[lower].astype(np.int64)
    local = np.full(len(lower), -1, np.int64)
    local[lower] = np.arange(lower.sum())
    neighbors = local[hull.neighbors[lower]]
    det = orientations(u[simplices])  # normalised: no overflow or underflow at any scale
    rel = np.abs(det) / np.median(np.abs(det))
    thin = rel <= 1e-4  # peeled where exposed on the hull
    while True:
        peel = thin & np.any(neighbors < 0, axis=1)
        if not peel.any():
            break
        thin &= ~peel
        gone = np.flatnonzero(peel)
        neighbors[np.isin(neighbors, gone)] = -1
        neighbors[gone] = -2  # marks removed rows
    if strict and np.any(thin & (rel <= 1e-8)):
        raise ValueError("degenerate geometry: the tessellation has a flat simplex")
    keep = neighbors[:, 0] != -2
    remap = np.cumsum(keep) - 1
    simplices, det = simplices[keep], det[keep]
    neighbors = np.where(neighbors[keep] >= 0, remap[np.maximum(neighbors[keep], 0)], -1)
    if strict and len(np.unique(simplices)) != n:
        raise ValueError("degenerate geometry: some points are not vertices of the tessellation")
    return orient(simplices, neighbors, det)


def neighbors_from_simplices(simplices: np.ndarray, want: np.ndarray | None = None,
                             n_points: int | None = None) -> np.ndarray:
    """``neighbors[t, j]`` of a simplicial complex given only as ``(t, d+1)`` point indices.

    ``want``: optional ``(t, d+1)`` bool, the facets to match with one another (default
    all); the others, and those on the complex' boundary, get -1. ``n_points``: optional,
    the point indices are known to lie in ``[0, n_points)`` (so they are not checked).
    Raises ValueError when a facet is shared by more than two simplices (among the wanted
    facets).
    """
    s = simplices if n_points is not None else np.ascontiguousarray(simplices, dtype=np.int64)
    if s.size == 0:
        return np.full(s.shape, -1, np.int32)
    low, high = (0, n_points - 1) if n_points is not None else (int(s.min()), int(s.max()))
    if low < 0 or high >= 2**31 or s.size >= 2**31:
        raise ValueError("simplices must be fewer than 2^31 / (d+1), their point indices in "
                         "[0, 2^31)")
    want = np.ones(s.shape, bool) if want is None else want
    span = high - low + 1
    nb = np.full(s.shape, -1, np.int32)
    # The buckets are independent: on the pool's threads.
    if not all(in_parallel(_facet_match, pieces(0, span), s, want, low, span,
                           *_facet_buckets(s, want, low, span), nb)):
        raise ValueError("simplices do not form a manifold complex: a facet is in 3 or more")
    return nb


@numba.njit(cache=True, nogil=True, inline="always")
def _insert_sorted(a, r, c, v):
    """Insert v into the sorted ``a[r, :c]`` (with room at ``a[r, c]``)."""
    while c > 0 and a[r, c - 1] > v:
        a[r, c] = a[r, c - 1]
        c -= 1
    a[r, c] = v


@numba.njit(cache=True, nogil=True, inline="always")
def _facet_key(s, i, j, skip, span):
    """The points of simplex i's facet j (all but corner j) but point ``skip``, in
    increasing order, as one number (digits in base ``span``)."""
    x, y = -1, -1
    for q in range(s.shape[1]):
        p = s[i, q]
        if q != j and p != skip:
            if x < 0:
                x = p
            elif p < x:
                x, y = p, x
            else:
                y = p
    return x if y < 0 else x * span + y


# Compiled (numba): a lexicographic sort of all facets took a second on a brain's band.
@numba.njit(cache=True, nogil=True)
def _facet_buckets(s, want, low, span):
    """The ``want`` facets bucketed by their smallest point (a counting sort), for
    ``_facet_match``; point indices in ``[low, low + span)``, span < 2^31.

    A simplex's facets other than the one opposite its smallest point are in that point's
    bucket: the simplex goes there once for all of them, the facet opposite its smallest
    point on its own, so that 2 items per simplex are sorted rather than d+1 facets (on the
    brain's band the join costs less than a sort of the facets). Returns each simplex's
    corner of
    its smallest point, where each bucket ends, the items (2 i: simplex i, 2 i + 1 its
    facet) and the largest bucket's size.
    """
    t, k = s.shape
    end = np.zeros(span + 1, np.int32)  # per bucket, then where its items end
    corner = np.empty(t, np.int8)
    item, most = np.empty(0, np.int64), 0
    for rep in range(2):  # count, then place
        for i in range(t):
            if rep == 0:
                c = 0
                for q in range(1, k):
                    if s[i, q] < s[i, c]:
                        c = q
                corner[i] = c
            c = corner[i]
            rest = False
            for j in range(k):
                rest |= want[i, j] and j != c
            if rest:
                b = s[i, c] - low
                if rep:
                    item[end[b]] = 2 * i
                end[b + 1 - rep] += 1
            if want[i, c]:
                b = s[i, 1] if c == 0 else s[i, 0]
                for q in range(k):
                    if q != c:
                        b = min(b, s[i, q])
                b -= low
                if rep:
                    item[end[b]] = 2 * i + 1
                end[b + 1 - rep] += 1
        if rep == 0:
            for b in range(span):
                most = max(most, end[b + 1])
                end[b + 1] += end[b]  # where bucket b + 1 starts
            item = np.empty(end[span], np.int64)
    return corner, end, item, most


@numba.njit(cache=True, nogil=True)
def _facet_match(s, want, low, span, corner, end, item, most, nb, lo, hi):
    """The neighbours across the facets of buckets ``[lo, hi)`` (see ``_facet_buckets``),
    matched by their other points, into ``nb``; whether no facet is in 3 simplices."""
    k = s.shape[1]
    facet = np.empty(k * most, np.int64)  # a bucket's facets (k i + j) and their keys
    key = np.empty(k * most, np.int64)
    for b in range(lo, hi):
        n = 0
        for x in range(end[b - 1] if b else 0, end[b]):
            i = item[x] >> 1
            c = corner[i]
            if item[x] & 1:
                facet[n], key[n] = k * i + c, _facet_key(s, i, c, b + low, span)
                n += 1
                continue
            for j in range(k):
                if want[i, j] and j != c:
                    facet[n], key[n] = k * i + j, _facet_key(s, i, j, b + low, span)
                    n += 1
        for x in range(n):
            if facet[x] < 0:
                continue
            found = False
            for y in range(x + 1, n):
                if key[x] == key[y]:
                    if found:
                        return False
                    found = True
                    ix, jx, iy, jy = facet[x] // k, facet[x] % k, facet[y] // k, facet[y] % k
                    nb[ix, jx], nb[iy, jy] = iy, ix
                    facet[y] = -1
    return True


# --- Kuhn (Freudenthal) cells ---------------------------------------------------------
# Cell c of a lattice splits into d! simplices, one per permutation s of the axes: the path
# c, c + e_s0, c + e_s0 + e_s1, ..., c + (1, ..., 1). Neighbouring cells split their common
# face the same way, and the result is a Delaunay tessellation of the lattice.


@functools.cache
def _kuhn_tables(d: int):
    """Per permutation: corner offsets within the cell ``(d!, d+1, d)``, and across each
    facet the neighbour's cell offset ``(d!, d+1, d)`` and permutation ``(d!, d+1)``.

    Odd permutations have their last two corners (and facets) swapped, which orders every
    simplex positively. The arrays are shared (cached), hence read-only.
    """
    perms = list(itertools.permutations(range(d)))
    index = {p: i for i, p in enumerate(perms)}
    eye = np.eye(d, dtype=np.int64)
    steps = np.array([[np.zeros(d, np.int64)] + [eye[p[i]] for i in range(d)] for p in perms])
    offsets = np.cumsum(steps, axis=1)
    nb_cell = np.zeros((len(perms), d + 1, d), np.int64)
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
    odd = np.array([np.linalg.det(eye[list(p)]) for p in perms]) < 0
    for a in (offsets, nb_cell, nb_perm):
        a[odd, -2:] = a[odd, -1:-3:-1]
        a.flags.writeable = False
    return offsets, nb_cell, nb_perm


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
    offsets, nb_cell, nb_perm = _kuhn_tables(d)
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
    return ids, simplices, nb_ids


def kuhn_active(labels: np.ndarray, cells: np.ndarray):
    """The active Kuhn simplices (corners of two labels or more, none unknown) of some
    cells.

    Unlike ``kuhn`` this never builds all d! simplices of a cell in full, nor searches
    for neighbours by simplex id: a neighbour lies in the same cell or in a face-adjacent
    one, found among ``cells`` by one sorted search per direction.

    Args:
        labels: the lattice's point labels (ordered codes, -1 unknown).
        cells: sorted flat C-order indices (over the ``shape - 1`` cells) of the cells.

    Returns:
        ``(ids, perm, corner, corner_labels, neighbors, coords)``. For the n active
        simplices, sorted by id: ``ids`` (as in ``kuhn``); ``perm``, their permutation
        index (int8); ``corner`` ``(n, d+1)`` (int32, as ``neighbors``, for fewer than
        2^31 cell corners), their corners (ordered as in ``kuhn``) as ``2^d * i + b``,
        corner b of ``cells[i]`` (b's binary digits, most significant
        first, are its offsets along the axes); ``corner_labels`` ``(n, d+1)``;
        ``neighbors`` ``(n, d+1)``, the index among the n of the simplex across each facet,
        valid where that facet has two labels or more (elsewhere anything). ``coords``: the cells'
        ``(K, d)`` lattice coordinates.
    """
    d, shape = labels.ndim, np.array(labels.shape)
    offsets, nb_cell, nb_perm = _kuhn_tables(d)
    stride = np.r_[np.cumprod(shape[:0:-1])[::-1], 1]
    cube_off = np.indices((2,) * d).reshape(d, -1).T @ stride
    in_cube = offsets @ 2 ** np.arange(d - 1, -1, -1)  # (d!, d+1) corners' b
    coords = np.stack(np.unravel_index(cells, shape - 1), axis=-1)
    cstride = np.r_[np.cumprod(shape[:0:-1] - 1)[::-1], 1]
    ncell = _cell_neighbours(cells, coords, cstride, shape - 1)
    nz = nb_cell != 0
    direction = np.where(nz.any(-1), 2 * np.argmax(nz, -1) + (nb_cell.sum(-1) < 0), 2 * d)
    nperm, m, base = len(offsets), d + 1, coords @ stride
    local = _empty(len(cells) * nperm, np.int64)
    n = _kuhn_active_count(labels.ravel(), base, cube_off, in_cube, local)
    small = np.int32 if len(cells) * 2**d < 2**31 else np.int64  # corners, neighbours
    out = (_empty(n, np.int64), _empty(n, np.int8), _empty((n, m), small),
           _empty((n, m), labels.dtype), _empty((n, m), small))  # written on the pool's threads
    in_parallel(_kuhn_active_rows, pieces(0, len(cells)), labels.ravel(), base, cells, cube_off,
                in_cube, direction, nb_perm, ncell, local, out)
    return *out, coords


# Compiled (numba): a sorted search per direction took a tenth of a brain's extraction.
@numba.njit(cache=True, nogil=True)
def _cell_neighbours(cells, coords, cstride, cell_shape):
    """Each cell's face neighbour in direction 2a (+e_a) and 2a+1 (-e_a) as an index into
    the sorted ``cells``, -1 where it is not listed; direction 2d is the cell itself. The
    neighbours' indices grow with the cells', so one pointer per direction finds them."""
    k, d = coords.shape
    ncell = np.full((k, 2 * d + 1), -1, np.int64)
    for a in range(d):
        for side in range(2):
            step = -cstride[a] if side else cstride[a]
            j = 0
            for i in range(k):
                c = coords[i, a] + (-1 if side else 1)
                if c < 0 or c >= cell_shape[a]:
                    continue
                q = cells[i] + step
                while j < k - 1 and cells[j] < q:
                    j += 1
                if cells[j] == q:
                    ncell[i, 2 * a + side] = j
    for i in range(k):
        ncell[i, 2 * d] = i
    return ncell


# The per-simplex work of kuhn_active, compiled (numba): in NumPy it took a dozen
# gathers over all d! simplices of every cell (a quarter of a brain's extraction).
@numba.njit(cache=True, nogil=True)
def _kuhn_active_count(labels, base, cube_off, in_cube, local):
    """Per (cell, permutation): its index among the active simplices (two labels or more,
    no unknown corner), or -1, into ``local``; their count."""
    nperm, m = in_cube.shape
    nc = len(cube_off)
    cl = np.empty(nc, labels.dtype)
    n = 0
    for i in range(len(base)):
        for b in range(nc):
            cl[b] = labels[base[i] + cube_off[b]]
        for p in range(nperm):
            least = most = cl[in_cube[p, 0]]
            for j in range(1, m):
                least, most = min(least, cl[in_cube[p, j]]), max(most, cl[in_cube[p, j]])
            if least >= 0 and least != most:  # two labels or more, none unknown
                local[i * nperm + p] = n
                n += 1
            else:
                local[i * nperm + p] = -1
    return n


@numba.njit(cache=True, nogil=True)
def _kuhn_active_rows(labels, base, cells, cube_off, in_cube, direction, nb_perm, ncell,
                      local, out, lo, hi):
    """The active simplices of cells ``[lo, hi)`` into ``out``."""
    ids, perm, corner, lab, neighbors = out
    nperm, m = in_cube.shape
    nc = len(cube_off)
    for i in range(lo, hi):
        for p in range(nperm):
            t = local[i * nperm + p]
            if t < 0:
                continue
            ids[t] = cells[i] * nperm + p
            perm[t] = p
            for j in range(m):
                b = in_cube[p, j]
                corner[t, j] = i * nc + b
                lab[t, j] = labels[base[i] + cube_off[b]]
                c = ncell[i, direction[p, j]]
                neighbors[t, j] = local[c * nperm + nb_perm[p, j]] if c >= 0 else -1


# --- Holes of unknown points in a lattice ---------------------------------------------
# The Kuhn tessellation is the Delaunay tessellation of the lattice compressed along its
# main diagonal (by 0.8 here), with all co-spherical ties broken the Kuhn way; the tiny
# ``lattice_weights`` break the ties that removing points creates.
_SQUEEZE = 0.8


def _compressed(p: np.ndarray) -> np.ndarray:
    d = p.shape[1]
    diag = np.ones(d) / np.sqrt(d)
    return p - (1 - _SQUEEZE) * np.outer(p @ diag, diag)


def _kuhn_neighbours(mask: np.ndarray) -> np.ndarray:
    """Point mask of the points joined by a Kuhn edge (an offset in {0, 1}^d, either way)
    to a point of ``mask``, and of ``mask`` itself: the vertices of the mask's star. Built
    from the mask's points (a band's are a few percent of the lattice's)."""
    out = mask.copy()
    idx = np.argwhere(mask)
    for off in itertools.product((0, 1), repeat=mask.ndim):
        for sgn in (1, -1):
            q = idx + sgn * np.array(off)
            q = q[np.all((q >= 0) & (q < mask.shape), axis=1)]
            out[tuple(q.T)] = True
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _centroid_in_star(total, k, unknown, shape):
    """Whether the centroid ``total / k`` (``total`` ``(d,)`` integer sums of corner
    coordinates, overwritten) lies in a Kuhn simplex with a corner in ``unknown`` (flat, C
    order over ``shape``). The Kuhn simplex of the centroid's cell that holds it follows
    the axes in the order of its fractional parts, largest first (the lower axis first
    among equal ones)."""
    d = len(total)
    at = 0
    for a in range(d):
        cell = min(total[a] // k, shape[a] - 2)
        total[a] -= k * cell  # k times the fractional part
        at = at * shape[a] + cell
    hit = unknown[at]
    for _ in range(d):
        best = -1
        for a in range(d):
            if total[a] >= 0 and (best < 0 or total[a] > total[best]):
                best = a
        total[best] = -1  # used
        stride = 1
        for a in range(best + 1, d):
            stride *= shape[a]
        at += stride
        hit |= unknown[at]
    return hit


# Compiled (numba): as NumPy, the centroids and the walk through each centroid's cell took
# a dozen gathers over all simplices of the triangulation (a second on a brain's band).
@numba.njit(cache=True, nogil=True)
def _in_star(simp, pts, flat, unknown, shape):
    """The simplices (rows of indices into lattice points ``pts``) whose centroid lies in
    a Kuhn simplex with a corner in ``unknown`` (``_centroid_in_star``), as rows of
    ``flat`` point indices, each row sorted."""
    m, k = simp.shape
    d = pts.shape[1]
    total = np.empty(d, np.int64)
    keep = np.zeros(m, np.bool_)
    for t in range(m):
        for a in range(d):
            total[a] = 0
            for j in range(k):
                total[a] += pts[simp[t, j], a]
        keep[t] = _centroid_in_star(total, k, unknown, shape)
    out = np.empty((keep.sum(), k), np.int64)
    r = 0
    for t in range(m):
        if keep[t]:
            for j in range(k):
                _insert_sorted(out, r, j, flat[simp[t, j]])
            r += 1
    return out


# --- The 3D fill in certified blocks ----------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _star_points(unknown, shape):
    """Flat mask of Q: the valid points joined by a Kuhn edge (an offset in {0, 1}^3,
    either way) to a point of ``unknown`` (flat, C order over the 3D ``shape``)."""
    n0, n1, n2 = shape[0], shape[1], shape[2]
    q = np.zeros(n0 * n1 * n2, np.bool_)
    for i in range(n0):
        for j in range(n1):
            for k in range(n2):
                if not unknown[(i * n1 + j) * n2 + k]:
                    continue
                for off in range(1, 8):
                    for sgn in (1, -1):
                        a, b, c = (i + sgn * (off >> 2), j + sgn * ((off >> 1) & 1),
                                   k + sgn * (off & 1))
                        if 0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2:
                            f = (a * n1 + b) * n2 + c
                            q[f] = not unknown[f]
    return q


@numba.njit(cache=True, nogil=True)
def _box_points(q, shape, low, high, old_low, old_high):
    """The points of the flat mask ``q`` in the box ``[low, high)`` but not in the box
    ``[old_low, old_high)``: coordinates ``(n, 3)`` int16, and flat indices ``(n,)``."""
    pts, flat = np.empty((0, 3), np.int16), np.empty(0, np.int64)
    n = 0
    for rep in range(2):  # count, then fill
        for i in range(low[0], high[0]):
            for j in range(low[1], high[1]):
                f = (i * shape[1] + j) * shape[2]
                old = old_low[0] <= i < old_high[0] and old_low[1] <= j < old_high[1]
                for k in range(low[2], high[2]):
                    if q[f + k] and not (old and old_low[2] <= k < old_high[2]):
                        if rep:
                            pts[n, 0], pts[n, 1], pts[n, 2] = i, j, k
                            flat[n] = f + k
                        n += 1
        if rep == 0:
            pts = np.empty((n, 3), np.int16)
            flat = np.empty(n, np.int64)
            n = 0
    return pts, flat


@numba.njit(cache=True, nogil=True)
def _star_volume(unknown, shape, masks, lo, hi):
    """The count of Kuhn simplices with an unknown corner among the cells ``[lo, hi)``
    (clipped to the lattice's cells): S's volume there, 1/6 each. ``masks`` ``(6,)``: each
    Kuhn simplex's corners as bits ``4x + 2y + z`` of the cell's corner offsets."""
    n1, n2 = shape[1], shape[2]
    count = 0
    for i in range(lo[0], min(hi[0], shape[0] - 1)):
        for j in range(lo[1], min(hi[1], shape[1] - 1)):
            for k in range(lo[2], min(hi[2], shape[2] - 1)):
                f = (i * n1 + j) * n2 + k
                bits = 0
                for b in range(8):
                    bits |= unknown[f + (b >> 2) * n1 * n2 + ((b >> 1) & 1) * n2 + (b & 1)] << b
                if bits:
                    for m in masks:
                        count += (bits & m) != 0
    return count


@numba.njit(cache=True, nogil=True)
def _block_kept(tets, P, W, flat, lo, hi, low, high, unknown, shape, labels, active):
    """Of a block's triangulation ``tets`` ``(m, 4)`` (positively ordered indices into
    lattice points ``P``, with weights ``W`` and flat indices ``flat``): those with their
    centroid in the block ``[lo, hi)`` and in the star, as rows of flat indices, each
    sorted (with ``active``, only those whose corners carry two ``labels`` or more, flat), and
    the volume of all of them (6 times, an integer). Also how far ``(2, 3)`` the box
    ``[low, high)`` (clipped to the lattice) must grow below and above along each axis to
    certify every tetrahedron with its centroid in the star that meets the closed block
    (its bounding box does): all zeros when it certifies them."""
    m = len(tets)
    total = np.empty(3, np.int64)
    keep = np.zeros(m, np.bool_)
    grow = np.zeros((2, 3), np.int64)
    volume = 0
    for t in range(m):
        inside, near = True, True
        for a in range(3):
            total[a], least, most = 0, 1 << 30, -1
            for j in range(4):
                x = P[tets[t, j], a]
                total[a] += x
                least, most = min(least, x), max(most, x)
            inside &= 4 * lo[a] <= total[a] < 4 * hi[a]
            near &= least <= hi[a] and most >= lo[a]
        if not near or not _centroid_in_star(total, 4, unknown, shape):
            continue
        ball = conflict_ball(P, W, tets, t)
        for a in range(3):
            # A point of Q outside the box has a coordinate below low or at least high,
            # except beyond the lattice's border; the ball's are in (x - h, x + h).
            x = ball[a]
            if low[a] > 0:
                grow[0, a] = max(grow[0, a], low[a] - np.int64(np.floor(x - ball[3])))
            if high[a] < shape[a]:
                grow[1, a] = max(grow[1, a], np.int64(np.floor(x + ball[3])) + 1 - high[a])
        volume += inside * _orient(P, tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3])
        if inside and active:  # (corners of Q: none unknown)
            least = most = labels[flat[tets[t, 0]]]
            for j in range(1, 4):
                c = labels[flat[tets[t, j]]]
                least, most = min(least, c), max(most, c)
            inside = least != most
        keep[t] = inside
    out = np.empty((keep.sum(), 4), np.int64)
    r = 0
    for t in range(m):
        if keep[t]:
            for j in range(4):
                _insert_sorted(out, r, j, flat[tets[t, j]])
            r += 1
    return out, volume, grow



def _block_fill(labels: np.ndarray, block: int, margin: int, active: bool = False):
    """The 3D fill (``hole_fill``'s) of the unknown points (``labels`` -1) assembled from
    blocks of about ``block`` cells a side, on two threads; None where it cannot vouch for
    the result (the caller then builds the global one). With ``active``, only the active
    tetrahedra (corners of two labels or more).

    Soundness. The blocks ``B = [lo, hi)`` tile the lattice's cells (half-open: each point
    of space in exactly one). Block B triangulates ``Q_B``, the points of Q in a box
    around B (first B dilated by ``margin``, clipped to the lattice), and keeps the
    tetrahedra with their centroid in B and in the star S (``_block_kept``). It certifies
    each with ``fill.conflict_ball``: every point of Q that could conflict with it lies in
    the box, hence in ``Q_B``, where none does; so it is a tetrahedron of the regular
    triangulation of all of Q, with its centroid in S: one of the global fill's. Where one
    is not certified (or ``Q_B`` spans no volume) the box grows on the sides that its ball
    crosses (by a margin more, at most doubling), the new points are inserted into the
    same triangulation (``fill.Triangulation``: the result does not depend on the order),
    and the block is checked again; the box that is the whole lattice needs no
    certificate. The tetrahedra with their centroid in S that only meet the closed block
    are certified too, which grows the box where a block's triangulation is not yet the
    global one along its border.

    Completeness, by volume. The kept tetrahedra are distinct tetrahedra of the global
    fill (each kept by the one block that holds its centroid), so their interiors are
    disjoint. When no unknown point lies on the lattice's border, every border point is
    valid, S lies in the valid points' hull and the global fill tiles S exactly. Then the
    kept tetrahedra are all of it when their volumes (integer determinants) add up to S's,
    1/6 per Kuhn simplex with an unknown corner (``_star_volume``); otherwise (or with
    unknown points on the border) this returns None. A global tetrahedron ``t`` with its
    centroid in B has its corners in ``Q_B`` when its corners are in the box, and then is
    in ``Q_B``'s triangulation (removing points keeps an empty orthoball empty); its
    centroid lies in some tetrahedron of that triangulation, which is ``t`` itself when
    certified (two tetrahedra of the global triangulation with overlapping interiors are
    equal). So a tetrahedron can be missing only where one around its centroid is neither
    kept nor certified: one with its centroid outside S reaching into it (seen on 4^3
    blocks cutting a large hole), where the volumes tell.

    Cost: the global fill's, less the glue, plus the points in the margins. On the MNI152
    white-matter band (487k points of Q; the defaults give two blocks, 256k and 299k
    points, no box grown) the blocks take less CPU time than the one triangulation with
    its full power test at every conflict test, and less wall time where the cores are
    free; of a block's time most is the triangulation, the rest ``_block_kept`` (a
    conflict ball per tetrahedron in the star). On 4^3-32^3 blocks the margins' points
    cost more than the threads gain, and per point a small triangulation is barely
    faster. The global fill's tetrahedra reach up to 10 lattice units beyond their
    centroid there (99.9% within 6.5), hence the default margin of 8; cuts that share Q's
    points evenly between the blocks made a box grow, which costs more than the balance
    gains.

    Returns:
        ``(m, 4)`` flat point indices, each row sorted, the rows of each block sorted (in
        the block's thread: a sort of all rows after the blocks held up the
        extraction), the blocks in a fixed order.
    """
    unknown = labels < 0
    shape = np.array(unknown.shape)
    if unknown[0].any() or unknown[-1].any() or unknown[:, 0].any() or unknown[:, -1].any() \
            or unknown[:, :, 0].any() or unknown[:, :, -1].any() or shape.max() >= 1 << 15:
        return None  # (coordinates are int16)
    flat_unknown, flat_labels = unknown.ravel(), labels.ravel()
    q = _star_points(flat_unknown, shape)
    masks = (1 << (_kuhn_tables(3)[0] @ np.array([4, 2, 1]))).sum(1)
    # The blocks tile the cells, about ``block`` of them a side, evenly.
    cuts = [np.linspace(0, n - 1, max(1, round((n - 1) / block)) + 1).astype(np.int64)
            for n in shape]
    blocks = [tuple(np.array(b) for b in zip(*lo_hi))  # (lo, hi)
              for lo_hi in itertools.product(*[list(zip(c[:-1], c[1:])) for c in cuts])]
    # Those with an unknown point in reach, the most first (the pool balances its threads).
    load = np.array([unknown[tuple(slice(max(a - 1, 0), b + 2) for a, b in zip(lo, hi))].sum()
                     for lo, hi in blocks])
    busy = [blocks[i] for i in np.argsort(-load, kind="stable") if load[i]]

    def one(lo_hi):
        lo, hi = lo_hi
        low, high = np.maximum(lo - margin, 0), np.minimum(hi + margin, shape)
        tri, flat, old = None, None, (low, low)
        while True:
            if (high - low >= MAX_EXTENT).any():
                return None
            pts, more = _box_points(q, shape, low, high, *old)
            order = insertion_order(pts - low)
            pts, more = pts[order], more[order]
            if tri is not None:
                tri.insert(pts, lattice_weights(more))
                flat = np.concatenate([flat, more])
            elif len(pts) > 3 and np.linalg.matrix_rank(pts - pts[0]) == 3:
                tri, flat = Triangulation(pts, lattice_weights(more)), more
            if tri is not None:
                rows, vol, grow = _block_kept(tri.tetrahedra(), tri.P, tri.W, flat, lo, hi,
                                              low, high, flat_unknown, shape, flat_labels,
                                              active)
                if not grow.any():
                    return (_sorted_rows(rows, threads=False), vol,
                            _star_volume(flat_unknown, shape, masks, lo, hi))
            elif (low == 0).all() and (high == shape).all():
                return np.zeros((0, 4), np.int64), 0, _star_volume(flat_unknown, shape, masks,
                                                                   lo, hi)
            else:
                grow, old = np.full((2, 3), margin), (low, low)  # the points span no volume
            # Grown where some ball reaches out, by a margin more (new points move the
            # box's own long tetrahedra, so at most doubling its reach), the new points in.
            if tri is not None:
                old = (low, high)
            step = np.minimum(grow + margin, np.maximum([lo - low, high - hi], margin))
            low = np.maximum(low - np.where(grow[0] > 0, step[0], 0), 0)
            high = np.minimum(high + np.where(grow[1] > 0, step[1], 0), shape)

    parts = list(pool("blocks", CPUS).map(one, busy))
    if any(p is None for p in parts) or sum(p[1] for p in parts) != sum(p[2] for p in parts):
        return None
    return np.concatenate([p[0] for p in parts] + [np.zeros((0, 4), np.int64)])


def hole_fill(labels: np.ndarray, qhull: bool = False, *, active: bool = False,
              _block: int = 150, _margin: int = 8) -> np.ndarray:
    """The simplices that fill the holes left in the Kuhn tessellation of a lattice by its
    unknown points (labels -1): exactly the simplices of the tessellation of the valid
    points (Kuhn's, with ``lattice_weights`` for the new ties) that lie in the star of an
    unknown point (the Kuhn simplices with an unknown corner).

    Why it is exact. Removing points from a Delaunay (regular) tessellation changes only
    the simplices in their star S; every other Kuhn simplex with valid corners stays. A new
    simplex lies in S, its corners are valid vertices Q of S's simplices, and its
    orthosphere (the weighted circumsphere) is empty of all valid points, so it is also a
    simplex of the tessellation of Q alone. Conversely a simplex of that tessellation with
    its centroid in S lies in the hull of the valid points, where the new simplices tile S,
    so it is one of them. When Q spans no volume (``pad=False`` with unknown points on the
    volume's last slices) S holds no simplex of the tessellation.

    The tessellation of Q is, in 3D, ``fill.regular_tetrahedra``: an incremental regular
    triangulation, compiled, with exact predicates in lattice coordinates, the same lift
    and the same weights, an order of magnitude cheaper per point of Q than Qhull
    (``fill``'s docstring). In 2D (images are small), where Q spans 1024
    points or more along an axis (beyond the exact predicates' integer range), and with
    ``qhull``, it is Qhull's lifted hull (``delaunay``), the reference the compiled one is
    tested against (``tests/test_fill.py``), as costly per point of Q as for random
    points.

    In 3D the compiled fill is assembled from certified blocks of about ``_block`` cells a
    side (``_block_fill``, two threads; margin ``_margin`` to start with), which falls
    back on the single global triangulation (``_block=0``, the blocks' test reference)
    where it cannot vouch for its result: unknown points on the lattice's border, or a
    block triangulation that misses a global tetrahedron.

    With ``active``, only the active simplices (corners of two labels or more): half of them
    on a brain's band, and all that an extraction keeps.

    Returns:
        ``(m, d+1)`` flat C-order point indices, each row sorted; the rows sorted, or from
        the block fill sorted within each block, the blocks in a fixed order.
    """
    d = labels.ndim
    unknown = labels < 0
    if d == 3 and not qhull and _block:
        s = _block_fill(labels, _block, _margin, active)
        if s is not None:
            return s
    pts = np.argwhere(_kuhn_neighbours(unknown) & ~unknown)
    if len(pts) <= d or np.linalg.matrix_rank(pts - pts[0]) < d:
        return np.zeros((0, d + 1), np.int64)
    flat = np.ravel_multi_index(pts.T, labels.shape)
    w = lattice_weights(flat)
    rel = pts - pts.min(axis=0)
    if d == 3 and not qhull and rel.max() < MAX_EXTENT:
        order = insertion_order(rel)
        simp = order[regular_tetrahedra(rel[order].astype(np.int16), w[order])]
    else:
        simp, _ = delaunay(_compressed(pts.astype(np.float64)), w, strict=False)
    s = _in_star(simp, pts, flat, unknown.ravel(), np.array(labels.shape))
    if active:  # (the star's valid points: no unknown corner)
        lab = labels.ravel()[s]
        s = s[lab.min(axis=1) != lab.max(axis=1)]
    return _sorted_rows(s)


def _sorted_rows(s: np.ndarray, threads: bool = True) -> np.ndarray:
    """Distinct rows ``(m, d+1)`` of point indices in lexicographic order (the runs of
    rows with the same first point sorted on the pool's threads, or in this one)."""
    if len(s) == 0:
        return s
    low, high = int(s[:, 0].min()), int(s[:, 0].max())
    if high - low > 8 * len(s):  # a counting sort would walk the span (a block of 512^3's
        out = s[np.argsort(s[:, 0], kind="stable")]  # band: 44M for 100k rows)
    else:
        out = _by_first_point(s, low, high - low + 1)
    if threads:
        in_parallel(_sort_runs, pieces(0, len(out)), out)
    else:
        _sort_runs(out, 0, len(out))
    return out


# Compiled (numba): a counting sort by the first point, then an insertion sort of each
# run of rows with the same first point (4 rows on average on a brain's band); there
# faster than an argsort by the first two points and an insertion sort of the ties.
@numba.njit(cache=True, nogil=True)
def _by_first_point(s, low, span):
    """``s``'s rows (fewer than 2^31), their first points in ``[low, low + span)``,
    sorted by their first point (a counting sort)."""
    m, k = s.shape
    start = np.zeros(span + 1, np.int32)
    out = np.empty_like(s)
    for i in range(m):
        start[s[i, 0] - low + 1] += 1
    for a in range(len(start) - 1):
        start[a + 1] += start[a]
    for i in range(m):  # now start[a]: where the next row that starts with low + a goes
        r = start[s[i, 0] - low]
        start[s[i, 0] - low] = r + 1
        for j in range(k):
            out[r, j] = s[i, j]
    return out


@numba.njit(cache=True, nogil=True)
def _sort_runs(out, lo, hi):
    """The runs of rows with the same first point that start in ``[lo, hi)``, each sorted
    by its other points (insertion sort)."""
    m, k = out.shape
    first = lo
    while first > 0 and first < hi and out[first - 1, 0] == out[first, 0]:
        first += 1  # a run that started before lo
    if first >= hi:
        return
    for i in range(first + 1, m + 1):
        if i < m and out[i, 0] == out[first, 0]:
            continue
        for x in range(first + 1, i):  # insertion sort of the run [first, i)
            y = x
            while y > first:
                c = 1
                while c < k - 1 and out[y - 1, c] == out[y, c]:
                    c += 1
                if out[y - 1, c] < out[y, c]:
                    break
                for j in range(1, k):
                    out[y, j], out[y - 1, j] = out[y - 1, j], out[y, j]
                y -= 1
        first = i
        if first >= hi:
            break
