"""The relaxation's kernel: neighbour tables, the dual graph's colouring, and the map of
one relaxation step (Jacobi, or Gauss-Seidel one colour class at a time)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numba
import numpy as np
from jaxtyping import Int

from .._mesh import DualMesh
from .project import project
from .projection import prepare, project_prepared, shrink


def padded_neighbors(mesh: DualMesh) -> tuple[np.ndarray, np.ndarray]:
    """``(n, d+1)`` neighbour indices with -1 replaced by ``n`` (a dummy row), and counts."""
    nb = np.asarray(mesh.neighbors)
    n = nb.shape[0]
    return np.where(nb >= 0, nb, n), (nb >= 0).sum(axis=1)


def first_neighbors(nb: np.ndarray) -> np.ndarray:
    """A neighbour table ``(n, k)`` (``n`` for none) with each row's neighbours first, in
    their order, then ``n``, as wide as the most neighbours of a row (in 2D two of the
    three slots): the same sums over a row, the empty slots' zero rows left out."""
    n = len(nb)
    real = nb < n
    first = np.argsort(~real, axis=1, kind="stable")
    width = int(real.sum(1).max(initial=0))
    return np.ascontiguousarray(np.take_along_axis(nb, first, 1)[:, :width])


def colouring(mesh: DualMesh) -> Int[np.ndarray, " n"]:
    """A deterministic colouring of the dual graph: no two neighbours share a colour.

    Two colours where the graph is bipartite, as it is for every Kuhn mesh of a lattice
    (face-adjacent tetrahedra alternate in permutation parity plus cell-coordinate sum;
    triangles in 2D likewise); Delaunay meshes, and volumes with an unknown band, mostly
    are not. Colour 0 holds the vertices at an even distance from the first vertex of
    their component. Otherwise greedy Jones–Plassmann
    rounds: an uncoloured vertex whose (fixed) priority beats all its uncoloured
    neighbours takes the smallest colour its neighbours do not use; at most
    ``max degree + 1`` colours (4 in 2D, 5 in 3D).
    """
    nb, cnt = padded_neighbors(mesh)
    n = nb.shape[0]
    two = _two_colouring(nb)
    if two is not None:
        return two
    # Larger degree first, ties by a fixed hash (Welsh-Powell order): on the 64³ and 128³
    # balls' graphs this gave 4 classes where random priorities give 5 (the last of 5 to
    # 15 vertices), and each class is one more pass per sweep.
    prio = cnt * n + np.random.default_rng(0).permutation(n)
    prio_p = np.r_[prio, -1]
    colour = np.full(n + 1, -1)
    k = nb.shape[1] + 1
    while (colour[:n] < 0).any():
        free = colour[:n] < 0
        nbc = colour[nb]
        beats = np.all((nbc >= 0) | (prio_p[nb] < prio[:, None]), axis=1)
        cand = np.flatnonzero(free & beats)
        used = np.zeros((len(cand), k + 1), bool)
        c = nbc[cand]
        used[np.arange(len(cand))[:, None], np.where(c >= 0, c, k)] = True
        colour[cand] = np.argmin(used, axis=1)
    return colour[:n]


def _two_colouring(nb: Int[np.ndarray, "n k"]) -> Int[np.ndarray, " n"] | None:
    """The parity of each vertex's graph distance to its component's first vertex, or
    None if some edge joins two vertices of equal parity (the graph is not bipartite)."""
    side, ok = _bfs_parity(np.ascontiguousarray(nb, np.int32 if len(nb) < 2**31 else np.int64))
    return side if ok else None


# A breadth-first search, compiled (numba): one pass, where scipy's csgraph (components,
# then distances from every component's first vertex) dominated a brain's preparation.
@numba.njit(cache=True, nogil=True)
def _bfs_parity(nb):
    """Breadth-first from each lowest-numbered unvisited vertex over ``nb`` (``n``: none);
    the parities, and whether every edge joins two parities."""
    n = nb.shape[0]
    side = np.full(n, -1, np.int64)
    queue = np.empty(n, np.int64)
    ok = True
    for root in range(n):
        if side[root] >= 0:
            continue
        side[root] = 0
        queue[0], head, tail = root, 0, 1
        while head < tail:
            i = queue[head]
            head += 1
            for k in range(nb.shape[1]):
                j = nb[i, k]
                if j < n:
                    if side[j] < 0:
                        side[j] = 1 - side[i]
                        queue[tail] = j
                        tail += 1
                    elif side[j] == side[i]:
                        ok = False
    return side, ok


def reciprocal_counts(cnt: Int[np.ndarray, " n"], dtype) -> np.ndarray:
    """``1 / cnt`` per vertex in ``dtype``, 0 for a vertex without neighbours (which every
    pass keeps in place): the centroid's factor, for both backends."""
    return np.where(cnt > 0, 1.0 / np.maximum(cnt, 1), 0).astype(dtype)


def topology(mesh: DualMesh, schedule: str, projection: str | None, margin: float, dtype,
             prepared=None, colour=None) -> dict:
    """The fixed arrays one relaxation step needs, as NumPy arrays (JAX ones where the
    simplices are traced), to pass to jit as inputs, not bake in as constants
    (:func:`dmtjax.prepare` moves them to the device once). ``prepared`` (from
    :func:`dmtjax._smoothing.projection.prepare`) is used for the exact projection instead of
    preparing it anew. ``colour`` replaces :func:`colouring`'s classes (``dmtjax.shard``
    keeps the one-device colouring).

    Neighbour indices point into the positions with one zero row appended (index ``n``
    for "no neighbour"), so that the gather needs no bounds test or mask: XLA:CPU
    otherwise materialises the masked ``(n, d+1, d)`` table (a slower step).

    Gauss-Seidel works in *class order*: the vertices renumbered so that each colour class
    is one contiguous block, each block in mesh order (``order``: class order -> mesh
    index; ``inverse``: mesh index -> class order). A class then reads and writes slices,
    not scattered rows (faster than scattering into mesh order). ``"classes"`` holds
    per class its neighbour table (in class order) and its simplices' data, ``"table"``
    the whole neighbour table in class order. ``colour`` (default :func:`colouring`) is the
    colouring to use (:func:`dmtjax.shard` passes the user-order mesh's, renumbered)."""
    nb, cnt = padded_neighbors(mesh)
    n = nb.shape[0]
    if projection == "exact" and prepared is None:
        prepared = prepare(mesh.simplices, margin, dtype)

    def arrays(rows, table):
        topo = {
            "nb": table.astype(np.int32),
            "inv_cnt": reciprocal_counts(cnt[rows], dtype)[:, None],
            "has": (cnt[rows] > 0)[:, None],
        }
        if projection == "exact":
            topo["prepared"] = prepared if rows is ... else prepared.take(rows)
        elif projection == "thesis":
            # Shrunk here once (the step bounds into them with margin 0); they may be
            # traced (gradients through with_points).
            s = mesh.simplices
            s = s.astype(dtype) if isinstance(s, jax.Array | jax.core.Tracer) \
                else np.asarray(s, np.float64)
            topo["simplices"] = shrink(s, margin)[rows].astype(dtype)
        return topo

    if schedule == "jacobi":
        return arrays(..., nb)
    order, inverse, table, bounds = class_order(mesh, colour)
    starts, ends = bounds[:-1], bounds[1:]
    local = table.copy()
    if len(ends) == 2:
        # Two classes: each class's neighbours all lie in the other one, and its table
        # indexes that class's block directly (its size for none), so that a class reads
        # the other block, not the whole array rebuilt (see step_fn).
        k = ends[0]
        local[:k] = np.where(table[:k] < n, table[:k] - k, n - k)
        local[k:] = np.where(table[k:] < n, table[k:], k)
    return {"classes": [arrays(order[a:b], local[a:b]) for a, b in zip(starts, ends)],
            "table": table.astype(np.int32),
            "deg": cnt[order].astype(dtype)[:, None],
            "order": order.astype(np.int32),
            "inverse": inverse.astype(np.int32)}


def class_order(mesh: DualMesh, colour=None):
    """The Gauss-Seidel class order (see :func:`topology`) of ``mesh`` with ``colour``
    (default :func:`colouring`): :func:`class_order_of` its neighbour table."""
    nb, _ = padded_neighbors(mesh)
    return class_order_of(nb, colouring(mesh) if colour is None else colour)


def class_order_of(nb, colour):
    """The class order of the neighbour table ``nb`` ``(n, k)`` (``n`` for none) with the
    colours ``colour`` ``(n,)``, for both backends: ``order`` (class order -> mesh index),
    ``inverse`` (mesh index -> class order), the neighbour table in class order (``n`` for
    none), and the class bounds (class ``c`` the rows ``bounds[c]:bounds[c+1]``)."""
    colour = np.asarray(colour, np.int64)
    n = nb.shape[0]
    order = np.argsort(colour, kind="stable")
    inverse = np.empty(n + 1, np.int64)
    inverse[order], inverse[n] = np.arange(n), n
    return order, inverse[:n], inverse[nb[order]], np.r_[0, np.cumsum(np.bincount(colour))]


def padded(x):
    """``x`` with one zero row appended, for neighbour tables that use ``n`` for none."""
    return jnp.concatenate([x, jnp.zeros((1, x.shape[1]), x.dtype)])


def neighbour_sum(x_padded, nb):
    """``(m, d)``: per row of ``nb`` the sum of its neighbours' rows of ``x_padded``."""
    t = x_padded.at[nb].get(mode="promise_in_bounds")
    # The d+1 slices added, not a reduction over the table's axis: XLA:CPU hands such
    # reductions to a YNNPACK kernel, slower on large meshes than the one fused loop
    # this gives.
    return sum(t[:, k] for k in range(t.shape[1]))


def move(x, full, topo, projection: str, relaxation):
    """New positions of the rows of ``topo`` (now at ``x``; ``full``: the positions its
    neighbour table indexes, with the zero row): centroid, relaxation, projection."""
    c = neighbour_sum(full, topo["nb"]) * topo["inv_cnt"]
    if not (isinstance(relaxation, float) and relaxation == 1.0):
        c = x + relaxation * (c - x)
    target = jnp.where(topo["has"], c, x)
    if projection == "exact":
        return project_prepared(target, topo["prepared"])
    return project(target, topo["simplices"], method=projection)


def step_fn(schedule: str, projection: str, relaxation, ordered: bool = False):
    """The map ``(x, topology) -> x'`` of one relaxation iteration (pure, jit-able); the
    margin is in the topology's (shrunk) simplices.

    ``relaxation`` may be traced (the over-relaxation of :class:`dmtjax.solvers.SOR`).
    For Gauss-Seidel with ``ordered=True``, ``x`` is in the topology's class order
    (cheaper: no renumbering per step); otherwise in mesh order."""

    def update(x, full, topo):
        return move(x, full, topo, projection, relaxation)

    def sweep(x, topo):
        """One Gauss-Seidel sweep in class order: each class from the current positions."""
        if len(topo["classes"]) == 2:  # red-black: each half from the other half alone
            red, black = topo["classes"]
            k = red["nb"].shape[0]
            a = update(x[:k], padded(x[k:]), red)
            return jnp.concatenate([a, update(x[k:], padded(a), black)])
        parts, start = [], 0
        for cls in topo["classes"]:
            parts.append(x[start:start + cls["nb"].shape[0]])
            start += cls["nb"].shape[0]
        for i, cls in enumerate(topo["classes"]):
            parts[i] = update(parts[i], padded(jnp.concatenate(parts)), cls)
        return jnp.concatenate(parts)

    def step(x, topo):
        if schedule == "jacobi":
            return update(x, padded(x), topo)
        if ordered:
            return sweep(x, topo)
        return sweep(x[topo["order"]], topo)[topo["inverse"]]

    return step
