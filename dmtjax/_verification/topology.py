"""Verification: closedness, manifoldness, Euler characteristic, components, inclusion."""

from __future__ import annotations

import numba
import numpy as np
from jaxtyping import Bool, Float, Int
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .._mesh import DualMesh
from .._util.threads import in_parallel, pieces, pool, read_only
from .surface import _one_label, _ring_links, barycentric_np, surface


def boundary_edges(mesh: DualMesh) -> Int[np.ndarray, "b 2"]:
    """Where the surface is open: one ``(last, first)`` vertex pair per open ring.

    In 3D an open ring is a polygon whose active edge lies on the boundary of the
    tessellation; the pair names the two vertices between which the polygon has no edge.
    In 2D the pairs are the two ends of each open curve.
    """
    offsets = np.asarray(mesh.ring_offsets)
    verts = np.asarray(mesh.ring_vertices)
    open_ = ~np.asarray(mesh.ring_closed)
    return np.stack([verts[offsets[1:] - 1][open_], verts[offsets[:-1]][open_]], axis=1)


def is_closed(mesh: DualMesh) -> bool:
    """Whether every ring is closed (no boundary). An empty mesh is closed. (A 2D label
    map's curves end at its junctions: there each label's own surface is closed,
    ``mesh.surface(labels=L)``, which :func:`label_inclusion` checks.)"""
    return bool(np.all(np.asarray(mesh.ring_closed)))


def is_manifold(mesh: DualMesh) -> bool:
    """Whether every dual edge lies in exactly two polygons, once in each direction (3D),
    or every vertex has at most two edges (2D). Consecutive ring vertices are always dual
    edges by construction; this checks the converse and the orientation."""
    n = max(mesh.n_vertices, 1)
    edges = np.asarray(mesh.edges, np.int64)
    if mesh.dim == 2:
        return bool(np.bincount(edges.ravel(), minlength=n).max(initial=0) <= 2)
    entry, nxt, _ = _ring_links(mesh)
    verts = np.asarray(mesh.ring_vertices, np.int64)
    directed = verts[entry] * n + verts[nxt]
    fwd = edges[:, 0] * n + edges[:, 1]
    bwd = edges[:, 1] * n + edges[:, 0]
    ref = np.sort(np.concatenate([fwd, bwd]))
    return len(directed) == len(ref) and bool(np.all(np.sort(directed) == ref))


def euler_characteristic(mesh: DualMesh) -> int:
    """V - E + F of the dual complex (3D), each open ring closed by one boundary edge;
    V - E in 2D. 2 for a sphere, 0 for a torus, 1 for a disc."""
    v, e = mesh.n_vertices, len(mesh.edges)
    if mesh.dim == 2:
        return v - e
    b = int((~np.asarray(mesh.ring_closed)).sum())
    return v - e - b + mesh.n_rings


def components(mesh: DualMesh) -> tuple[int, Int[np.ndarray, " n"]]:
    """Connected components of the dual graph: ``(count, label of each vertex)``."""
    n = mesh.n_vertices
    e = np.asarray(mesh.edges)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)


def vertices_in_simplices(mesh: DualMesh, tol: float = 0.0) -> Bool[np.ndarray, " n"]:
    """Whether each vertex lies in its simplex: every barycentric coordinate >= -tol."""
    n = mesh.n_vertices
    x, s = np.asarray(mesh.positions), np.asarray(mesh.simplices)
    inside = np.empty(n, bool)
    for a in range(0, n, _CHUNK):  # in float64 by chunks: no float64 copy of the mesh
        b = min(a + _CHUNK, n)
        lam = barycentric_np(x[a:b].astype(np.float64), s[a:b].astype(np.float64))
        inside[a:b] = lam.min(axis=1) >= -tol
    return inside


#: Rows per chunk of :func:`vertices_in_simplices` (a few MiB of temporaries each).
_CHUNK = 1 << 16


def signed_volume(mesh: DualMesh, kind: str = "conforming") -> float:
    """Signed volume (3D) or area (2D) enclosed by the surface; positive when the surface
    is oriented outwards around the inside region, negative when it encloses the outside
    (an unpadded volume whose edge is inside). Computed in coordinates normalised by the
    surface's bounding box, so that only the final scaling can under- or overflow."""
    v, e = _normalised_volume(*surface(mesh, kind=kind))
    return float(np.ldexp(v, mesh.dim * e))


def _normalised_volume(pts, cells) -> tuple[float, int]:
    """``(v, e)``: the signed volume of the surface ``(pts, cells)`` is ``v * 2**(d * e)``."""
    if len(cells) == 0:
        return 0.0, 0
    p, e = _normalised(pts)
    # Coordinate by coordinate, ``(m, d)`` corners each: the triple products without
    # np.cross' temporaries (twice as fast on a brain's surface).
    x, y, *z = (p[:, k][cells] for k in range(pts.shape[1]))
    if pts.shape[1] == 2:
        return float(np.sum(x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]) / 2), e
    z = z[0]
    v = x[:, 0] * (y[:, 1] * z[:, 2] - z[:, 1] * y[:, 2]) \
        + y[:, 0] * (z[:, 1] * x[:, 2] - x[:, 1] * z[:, 2]) \
        + z[:, 0] * (x[:, 1] * y[:, 2] - y[:, 1] * x[:, 2])
    return float(v.sum() / 6), e


def _bounds(pts):
    """The bounding box ``(lo, hi)`` of ``(n, d)`` points (column by column: a reduction
    over the rows of an ``(n, 3)`` array runs an inner loop of 3)."""
    return (np.array([pts[:, k].min() for k in range(pts.shape[1])]),
            np.array([pts[:, k].max() for k in range(pts.shape[1])]))


def _normalised(pts, *others):
    """``pts`` and ``others`` moved by the centre of the bounding box of ``pts`` and divided
    by ``2**e``, its half-size rounded up to a power of two: ``pts`` then lie in [-1, 1]^d,
    where products of coordinates neither over- nor underflow, whatever the input's scale.
    Returns the moved arrays, then ``e``."""
    lo, hi = _bounds(pts)
    half = float(np.max(hi / 2 - lo / 2))
    e = int(np.ceil(np.log2(max(half, np.finfo(float).tiny))))
    centre = np.ldexp(lo / 2 + hi / 2, -e)
    return *(np.ldexp(a, -e) - centre for a in (pts, *others)), e


# Fixed rotations, so that axis-aligned rays through lattice data rarely meet an edge or a
# vertex of the surface exactly; the exact ties that remain are broken consistently below.
# Proper rotations (determinant +1), so that they keep the orientation.
_R3 = np.linalg.qr(np.random.default_rng(7).standard_normal((3, 3)))[0]
_R3 *= np.sign(np.linalg.det(_R3))
_R2 = np.array([[np.cos(0.4321), -np.sin(0.4321)], [np.sin(0.4321), np.cos(0.4321)]])


# The ray crossings, compiled. The queries are sorted into a uniform grid over their
# projection along the ray (y in 2D, (y, z) in 3D), in CSR form (grid cell -> queries), and
# each segment or triangle of the surface tests only the queries of the grid cells its
# projected box covers, and of those only the ones in the box (where, exactly, every
# crossing lies): the work grows with the points plus the surface, not their product, the
# surface is read once in its own order, and the result does not depend on the grid. The
# predicates are those of the NumPy reference (tests/helpers.py, ``winding_2d``,
# ``winding_3d``), operation for operation, so that the winding numbers are the same
# integers.


@numba.njit(cache=True, nogil=True)
def _sign(x):
    return 1 if x > 0 else (-1 if x < 0 else 0)


@numba.njit(cache=True, nogil=True, inline="always")
def _yz(p, i):
    """The coordinates transverse to the ray: (y, z) in 3D, (y, 0) in 2D."""
    return p[i, 1], (p[i, 2] if p.shape[1] == 3 else 0.0)


@numba.njit(cache=True, nogil=True, inline="always")
def _column(v, lo, h, n):
    """The grid column ``[0, n)`` of coordinate ``v``: monotone in ``v``, so that the
    columns of a box's ends bound those of every query inside it."""
    c = np.floor((v - lo) / h)
    return 0 if c < 0 else (n - 1 if c > n - 1 else int(c))


@numba.njit(cache=True, nogil=True)
def _query_grid(q, lo_y, lo_z, h, ny, nz):
    """The queries' grid cells ``(N,)`` and the CSR offsets ``(ny nz + 1,)`` of the
    queries sorted by cell."""
    cell = np.empty(len(q), np.int64)
    offsets = np.zeros(ny * nz + 1, np.int64)
    for i in range(len(q)):
        y, z = _yz(q, i)
        cell[i] = _column(y, lo_y, h, ny) * nz + _column(z, lo_z, h, nz)
        offsets[cell[i] + 1] += 1
    return cell, np.cumsum(offsets)


@numba.njit(cache=True, nogil=True, inline="always")
def _edge_sign(p, u, v, qy, qz):
    """The sign of the projected edge ``u -> v`` about ``(qy, qz)``: orient(pm, pM, q) of
    its endpoints in index order (exact zeros broken as for q moved by (-eta, 1) eps),
    negated when ``u > v``."""
    m, M = min(u, v), max(u, v)
    dx, dy = p[M, 1] - p[m, 1], p[M, 2] - p[m, 2]
    o = dx * (qz - p[m, 2]) - dy * (qy - p[m, 1])
    s = _sign(o) if o != 0 else (_sign(dx) if dx != 0 else _sign(dy))
    return s if u < v else -s


@numba.njit(cache=True, nogil=True, inline="always")
def _crossing_3d(p, t0, t1, t2, qx, qy, qz):
    """The ray from q crosses triangle ``(t0, t1, t2)``: +-1 (front, back), else 0. In
    the projected triangle when its three edge signs agree (their common sign is its
    orientation seen along the ray); ahead of q when the sign of normal . (p0 - q) is it."""
    s0 = _edge_sign(p, t0, t1, qy, qz)
    if s0 == 0 or _edge_sign(p, t1, t2, qy, qz) != s0 or _edge_sign(p, t2, t0, qy, qz) != s0:
        return 0
    ax, ay, az = p[t1, 0] - p[t0, 0], p[t1, 1] - p[t0, 1], p[t1, 2] - p[t0, 2]
    bx, by, bz = p[t2, 0] - p[t0, 0], p[t2, 1] - p[t0, 1], p[t2, 2] - p[t0, 2]
    dot = (ay * bz - az * by) * (p[t0, 0] - qx) + (az * bx - ax * bz) * (p[t0, 1] - qy) \
        + (ax * by - ay * bx) * (p[t0, 2] - qz)
    return s0 if _sign(dot) == s0 else 0


@numba.njit(cache=True, nogil=True)
def _crossings_rows(p, cells, qs, box, h, ny, nz, offsets, a, b):
    """The crossings of surface cells ``a:b`` with the rays of the sorted queries ``qs``:
    ``(query, sign)`` arrays. 2D: half-open in y (a segment counts when min y <= qy <
    max y, so a vertex shared by two segments counts once), right of q by the sign of one
    orientation; 3D: :func:`_crossing_3d`."""
    lo_y, hi_y, lo_z, hi_z = box
    hq, hs = np.empty(256, np.int64), np.empty(256, np.int64)
    m = 0
    for j in range(a, b):
        y0, z0 = _yz(p, cells[j, 0])
        y1, z1 = y0, z0
        for k in range(1, cells.shape[1]):
            y, z = _yz(p, cells[j, k])
            y0, y1, z0, z1 = min(y0, y), max(y1, y), min(z0, z), max(z1, z)
        if y1 < lo_y or y0 > hi_y or z1 < lo_z or z0 > hi_z:
            continue
        for cy in range(_column(y0, lo_y, h, ny), _column(y1, lo_y, h, ny) + 1):
            for cz in range(_column(z0, lo_z, h, nz), _column(z1, lo_z, h, nz) + 1):
                for i in range(offsets[cy * nz + cz], offsets[cy * nz + cz + 1]):
                    if p.shape[1] == 2:
                        u, v = cells[j, 0], cells[j, 1]
                        qy = qs[i, 1]
                        if not (y0 <= qy < y1):
                            continue
                        up = _sign(p[v, 1] - p[u, 1])
                        o = (p[v, 0] - p[u, 0]) * (qy - p[u, 1]) \
                            - (p[v, 1] - p[u, 1]) * (qs[i, 0] - p[u, 0])
                        s = up if _sign(o) == up else 0  # q left of an upward segment, ...
                    else:
                        if qs[i, 1] < y0 or qs[i, 1] > y1 or qs[i, 2] < z0 or qs[i, 2] > z1:
                            continue
                        s = _crossing_3d(p, cells[j, 0], cells[j, 1], cells[j, 2],
                                         qs[i, 0], qs[i, 1], qs[i, 2])
                    if s != 0:
                        if m == len(hq):
                            hq, hs = np.concatenate((hq, hq)), np.concatenate((hs, hs))
                        hq[m], hs[m] = i, s
                        m += 1
    return hq[:m], hs[:m]


def _crossings(p, cells, q):
    """Winding numbers ``(N,)`` of the closed surface ``(p, cells)`` (segments in 2D,
    triangles in 3D) about the queries ``q``: the signed crossings of the rays
    q + t (1, 0[, 0]), t > 0, +1 where the ray leaves through a triangle's front (3D) or a
    segment crosses upwards (2D).

    Each edge's orientation is computed from its endpoints in index order, so two
    triangles sharing an edge see it identically and ties resolve the same way
    (simulation of simplicity for the query point): every crossing is counted once, with
    its sign.

    The grid has about one query per cell (its side from the queries' projected box and
    count), no more cells than queries; the surface's cells run in fixed ranges on all
    cores, each returning its crossings."""
    p, q, cells = read_only(p, np.float64), read_only(q, np.float64), read_only(cells, np.int64)
    n = len(q)
    if n == 0 or len(cells) == 0:
        return np.zeros(n, np.int64)
    y, z = q[:, 1], q[:, 2] if p.shape[1] == 3 else np.zeros(1)
    box = (float(y.min()), float(y.max()), float(z.min()), float(z.max()))
    wy, wz = box[1] - box[0], box[3] - box[2]
    h = max(np.sqrt(wy * wz / n), max(wy, wz) / n) or 1.0
    ny, nz = int(wy / h) + 1, int(wz / h) + 1
    cell, offsets = _query_grid(q, box[0], box[2], h, ny, nz)
    order = np.argsort(cell, kind="stable")
    hits = in_parallel(_crossings_rows, pieces(0, len(cells)), p, cells,
                       read_only(q[order]), box, h, ny, nz, offsets)
    w = np.empty(n, np.int64)
    w[order] = np.bincount(np.concatenate([i for i, _ in hits]), minlength=n,
                           weights=np.concatenate([s for _, s in hits])).astype(np.int64)
    return w


@numba.njit(cache=True, nogil=True)
def _rotated(a, r):
    """``a @ r.T``, each row's sums in index order (the same on every machine, unlike a
    BLAS product, and without its threads)."""
    out = np.zeros(a.shape)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            for k in range(a.shape[1]):
                out[i, j] += r[j, k] * a[i, k]
    return out


def _winding(mesh: DualMesh, points, kind: str, count=_crossings, surf=None):
    """Integer winding numbers ``(N,)`` of the closed surface about ``points`` (checked),
    and the surface ``(pts, cells)`` (``surf``, where given). ``count(p, cells, q)``: the
    crossings in normalised, rotated coordinates (the tests pass the NumPy reference)."""
    if not is_closed(mesh):
        raise ValueError("the surface is open: inside/outside is undefined "
                         f"({len(boundary_edges(mesh))} open rings)")
    points = _checked_points(points, mesh.dim)
    pts, cells = surface(mesh, kind=kind) if surf is None else surf
    return _surface_winding(pts, cells, points, count), (pts, cells)


def _checked_points(points, d: int) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != d:
        raise ValueError(f"points must have shape (N, {d}), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number) or np.iscomplexobj(points):
        raise ValueError(f"points must be real numbers, got dtype {points.dtype}")
    points = points.astype(np.float64)
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or inf")
    return points


def _surface_winding(pts, cells, points, count=_crossings) -> np.ndarray:
    """The winding numbers ``(N,)`` of the closed surface ``(pts, cells)`` about the
    (checked, float64) ``points``."""
    w = np.zeros(len(points), np.int64)
    if len(cells) == 0:
        return w
    if not np.isfinite(pts).all():
        raise ValueError("the surface has non-finite vertex positions")
    # Outside the bounding box the winding number is 0; inside it, normalised coordinates.
    lo, hi = _bounds(pts)
    near = np.all((points >= lo) & (points <= hi), axis=1)
    if near.any():
        p, q, _ = _normalised(pts, points[near])
        r = _R2 if pts.shape[1] == 2 else _R3
        p, q = _rotated(p, r), _rotated(q, r)
        w[near] = count(p, cells, q)
    return w


def _cells_closed(cells: np.ndarray) -> bool:
    """Whether a triangle surface's every directed edge is matched by one the other way
    (3D), or every point of a curve ends as many segments as it starts (2D)."""
    if len(cells) == 0:
        return True
    n = int(cells.max()) + 1
    if cells.shape[1] == 2:
        return np.array_equal(np.bincount(cells[:, 0], minlength=n),
                              np.bincount(cells[:, 1], minlength=n))
    e = cells[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    return np.array_equal(np.sort(e[:, 0] * n + e[:, 1]), np.sort(e[:, 1] * n + e[:, 0]))


def label_inclusion(mesh: DualMesh, points: Float[np.ndarray, "N d"],
                    labels: Int[np.ndarray, " N"], kind: str = "conforming"
                    ) -> tuple[dict[int, int], int]:
    """Count the points on the wrong side of their own label's surface (a label map's
    mesh, :func:`dmtjax.extract_labels`).

    Label ``L``'s surface (``mesh.surface(labels=L)``) faces away from ``L``; the winding
    number ``w`` about a point of label ``L`` is right when it is ``w_in``: 1 where that
    surface encloses ``L`` (its signed volume is positive), 0 where it encloses the rest
    (``L`` is outside, as the background of a padded map is). As :func:`point_inclusion`:
    exact ray crossings in coordinates normalised by each surface's bounding box, so the
    result does not depend on the mesh's scale. A label without walls is wrong for all
    its points, unless the mesh has none at all and the points carry one label (a map
    of one label). Pass the points to check only (a map's unknown voxels left out).

    Returns:
        ``(per_label, total)``: ``{label: number of its points with w != w_in}`` for
        every label of ``labels``, and their sum.

    Raises:
        ValueError: for a label's open surface (``pad=False`` where it touches the
            map's edge), no points, labels not an integer array of shape ``(N,)``, or
            points not of shape ``(N, d)`` or not finite.
    """
    points = _checked_points(points, mesh.dim)
    labels = np.asarray(labels)
    if labels.shape != (len(points),) or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels must be integers of shape ({len(points)},), got "
                         f"{labels.dtype} {labels.shape}")
    if len(labels) == 0:
        raise ValueError("no points to check")
    pts, cells, pairs = surface(mesh, kind=kind, face_labels=True)
    values = np.unique(labels)
    wrong = {}
    for value in values.tolist():
        own = labels == value
        if not (pairs == value).any():
            wrong[value] = 0 if len(cells) == 0 and len(values) == 1 else int(own.sum())
            continue
        p, c, _ = _one_label(pts, cells, pairs, value)
        if not _cells_closed(c):
            raise ValueError(f"label {value}'s surface is open: inside/outside is undefined")
        w_in = 1 if _normalised_volume(p, c)[0] > 0 else 0
        wrong[value] = int(np.sum(_surface_winding(p, c, points[own]) != w_in))
    return wrong, sum(wrong.values())


def inside_surface(mesh: DualMesh, points: Float[np.ndarray, "N d"],
                   kind: str = "conforming") -> Bool[np.ndarray, " N"]:
    """Whether each point lies on the inside of the closed surface.

    From the surface's winding number ``w`` about the point (exact ray crossings, signed,
    with consistent tie-breaking, in coordinates normalised by the bounding box): inside
    is ``w > 0`` when the surface encloses the inside region (:func:`signed_volume` >= 0),
    and ``w >= 0`` when it encloses the outside (an unpadded volume whose edge is inside:
    outside pockets have ``w = -1``).

    Raises:
        ValueError: for an open surface, or points not of shape ``(N, d)`` or not finite.
    """
    w, surf = _winding(mesh, points, kind)
    return w >= 0 if _normalised_volume(*surf)[0] < 0 else w > 0


def point_inclusion(mesh: DualMesh, points: Float[np.ndarray, "N d"],
                    labels: Int[np.ndarray, " N"], kind: str = "conforming") -> tuple[int, int]:
    """Count the points on the wrong side of the closed surface.

    The surface is right when the winding number ``w`` about each point is ``w_out`` for
    outside points and ``w_in = w_out + 1`` for inside points (the polygons face from
    inside to outside). ``w_out`` is 0 when the surface encloses the inside region and -1
    when it encloses the outside (an unpadded volume whose edge is inside, around outside
    pockets); the one of the two that fits more points is taken, so a right surface gives
    ``(0, 0)`` either way, and a reversed one counts its points as wrong.

    Returns:
        ``(inside_wrong, outside_wrong)``: the number of points labelled inside (1) with
        ``w != w_in``, and of points labelled outside (0) with ``w != w_out``. Unknown
        points (-1) are ignored.

    Raises:
        ValueError: for an open surface, no points, labels not of shape ``(N,)`` or not in
            {-1, 0, 1}, or points not of shape ``(N, d)`` or not finite.
    """
    return _inclusion(mesh, points, labels, kind)


def _inclusion(mesh, points, labels, kind="conforming", surf=None) -> tuple[int, int]:
    labels = np.asarray(labels)
    if labels.shape != (len(points),):
        raise ValueError(f"labels must have shape ({len(points)},), got {labels.shape}")
    if len(labels) == 0:
        raise ValueError("no points to check")
    if not np.isin(labels, (-1, 0, 1)).all():
        raise ValueError("labels must be 1 (inside), 0 (outside) or -1 (unknown)")
    w, _ = _winding(mesh, points, kind, surf=surf)
    counts = [(int(np.sum((labels == 1) & (w != w_out + 1))),
               int(np.sum((labels == 0) & (w != w_out)))) for w_out in (0, -1)]
    return min(counts, key=sum)


def corner_points(mesh: DualMesh) -> tuple[Float[np.ndarray, "N d"],
                                            Int[np.ndarray, " N"]]:
    """The corners of the active simplices and their labels (the points nearest the
    surface, where inclusion can fail), deduplicated as ``np.unique(axis=0)`` does: rows in
    lexicographic order, each with the label of its first occurrence. (Corners of one input
    point are merged by index first, padding by coordinates only: ``unique``'s row sort
    was most of the check's time on a brain.)"""
    pts = np.asarray(mesh.simplices, np.float64).reshape(-1, mesh.dim)
    lab = np.asarray(mesh.labels).reshape(-1)
    ids = np.asarray(mesh.corners).reshape(-1)
    real = np.flatnonzero(ids >= 0)
    first = np.sort(np.r_[real[np.unique(ids[real], return_index=True)[1]],
                          np.flatnonzero(ids < 0)])
    order = first[np.lexsort(pts[first].T[::-1])]  # stable: first occurrences first
    s = pts[order]
    keep = np.r_[True, np.any(s[1:] != s[:-1], axis=1)]
    return s[keep], lab[order[keep]]


def measure(mesh: DualMesh, points: Float[np.ndarray, "N d"] | None = None,
            labels: Int[np.ndarray, " N"] | None = None) -> dict:
    """The summary of a mesh that the command line prints: counts, topology, volume, and
    inclusion of ``points`` with their ``labels`` (by default the corners of the active
    simplices, :func:`corner_points`: where inclusion can fail).

    Returns:
        ``vertices``, ``edges``, ``polygons`` (3D) or ``curves`` (2D), ``closed``,
        ``manifold``, ``euler_characteristic``, ``components``, ``volume`` (3D) or
        ``area`` (2D) (:func:`signed_volume`), ``vertices_outside_simplex`` (barycentric
        tolerance 1e-9), ``inclusion_checked_points`` and ``inclusion_violations``
        (:func:`point_inclusion`'s pair; None for an open surface, where inside and
        outside are undefined). The conforming surface is built once for the volume and
        the inclusion check.
    """
    if (points is None) != (labels is None):
        raise ValueError("give both points and labels, or neither")
    # The checks that do not need the surface run on threads of their own while this one
    # builds it (their NumPy and SciPy work releases the GIL: a quarter less time on a
    # brain's band on 2 cores); each is computed as it would be alone.
    work = pool("checks", 3)
    corners = work.submit(corner_points, mesh) if points is None else None
    graph = work.submit(lambda: (is_manifold(mesh), int(components(mesh)[0])))
    outside = work.submit(lambda: int((~vertices_in_simplices(mesh, 1e-9)).sum()))
    closed = is_closed(mesh)
    surf = surface(mesh)
    v, e = _normalised_volume(*surf)
    if corners is not None:
        points, labels = corners.result()
    manifold, count = graph.result()
    return {
        "vertices": mesh.n_vertices,
        "edges": int(len(mesh.edges)),
        ("polygons" if mesh.dim == 3 else "curves"): mesh.n_rings,
        "closed": closed,
        "manifold": manifold,
        "euler_characteristic": euler_characteristic(mesh),
        "components": count,
        ("volume" if mesh.dim == 3 else "area"): float(np.ldexp(v, mesh.dim * e)),
        "vertices_outside_simplex": outside.result(),
        "inclusion_checked_points": int(len(points)),
        "inclusion_violations": list(_inclusion(mesh, points, labels, surf=surf))
        if closed else None,
    }
