"""Verification: closedness, manifoldness, Euler characteristic, components, inclusion."""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ._mesh import DualMesh
from ._surface import _bary, _ring_links, surface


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
    """Whether every ring is closed (no boundary). An empty mesh is closed."""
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
    if mesh.n_vertices == 0:
        return np.zeros(0, bool)
    lam = _bary(np.asarray(mesh.positions, np.float64), np.asarray(mesh.simplices, np.float64))
    return lam.min(axis=1) >= -tol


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
    p = p[cells]
    if pts.shape[1] == 2:
        return float(np.sum(p[:, 0, 0] * p[:, 1, 1] - p[:, 1, 0] * p[:, 0, 1]) / 2), e
    return float(np.einsum("ni,ni->n", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6), e


def _normalised(pts, *others):
    """``pts`` and ``others`` moved by the centre of the bounding box of ``pts`` and divided
    by ``2**e``, its half-size rounded up to a power of two: ``pts`` then lie in [-1, 1]^d,
    where products of coordinates neither over- nor underflow, whatever the input's scale.
    Returns the moved arrays, then ``e``."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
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


def _candidates(cmin, cmax, q):
    """(query, cell) pairs whose bounding boxes share a grid cell.

    ``cmin, cmax``: ``(c, k)`` box corners of the cells (segments or triangles) in the k
    coordinates transverse to the ray; ``q``: ``(N, k)`` queries. Returns index arrays.
    """
    k = cmin.shape[1]
    h = 2 * max(float(np.median(cmax - cmin)) if len(cmin) else 1.0, 1e-12)
    origin = np.minimum(cmin.min(axis=0), q.min(axis=0))
    c0 = np.floor((cmin - origin) / h).astype(np.int64)
    c1 = np.floor((cmax - origin) / h).astype(np.int64)
    qc = np.floor((q - origin) / h).astype(np.int64)
    dims = np.maximum(c1.max(axis=0), qc.max(axis=0)) + 1
    span = c1 - c0 + 1
    counts = np.prod(span, axis=1)
    cid = np.repeat(np.arange(len(cmin)), counts)
    r = np.arange(len(cid)) - np.repeat(np.cumsum(counts) - counts, counts)
    if k == 1:
        cell = c0[cid, 0] + r
        qcell = qc[:, 0]
    else:
        sy = span[cid, 1]
        cell = (c0[cid, 0] + r // sy) * dims[1] + c0[cid, 1] + r % sy
        qcell = qc[:, 0] * dims[1] + qc[:, 1]
    order = np.argsort(cell, kind="stable")
    cell, cid = cell[order], cid[order]
    lo = np.searchsorted(cell, qcell, side="left")
    n = np.searchsorted(cell, qcell, side="right") - lo
    qi = np.repeat(np.arange(len(q)), n)
    ci = cid[np.repeat(lo, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)]
    return qi, ci


def _winding_2d(pts, seg, q):
    """Winding numbers of the curves about the points: the signed crossings of the rays
    q + t (1, 0), t > 0, +1 where a segment crosses upwards.

    Half-open in y (a segment counts when min y <= qy < max y), so a vertex shared by two
    segments is counted once; whether the crossing is right of q is the sign of one
    orientation, without a division.
    """
    y = pts[seg][:, :, 1]
    qi, si = _candidates(y.min(axis=1)[:, None], y.max(axis=1)[:, None], q[:, 1:])
    a, b, qq = pts[seg[si, 0]], pts[seg[si, 1]], q[qi]
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    span = (lo <= qq[:, 1]) & (qq[:, 1] < hi)
    up = np.sign(b[:, 1] - a[:, 1])
    o = (b[:, 0] - a[:, 0]) * (qq[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (qq[:, 0] - a[:, 0])
    hit = span & (np.sign(o) == up)  # q left of an upward segment, right of a downward one
    return np.bincount(qi[hit], weights=up[hit], minlength=len(q)).astype(np.int64)


def _sign_orient(pm, pM, q):
    """Sign of orient(pm, pM, q) with exact zeros broken as for q moved by (-eta, 1)*eps."""
    dx, dy = pM[:, 0] - pm[:, 0], pM[:, 1] - pm[:, 1]
    o = dx * (q[:, 1] - pm[:, 1]) - dy * (q[:, 0] - pm[:, 0])
    tie = np.where(dx != 0, np.sign(dx), np.sign(dy))
    return np.where(o != 0, np.sign(o), tie)


def _winding_3d(pts, tri, q, chunk=2_000_000):
    """Winding numbers of the surface about the points: the signed crossings of the rays
    q + t (1, 0, 0), t > 0, +1 where the ray leaves through a triangle's front.

    Projected onto (y, z), a query is in a triangle when the three edge orientations agree,
    and their common sign is the triangle's orientation seen along the ray. Each edge's
    orientation is computed from its endpoints in index order, so two triangles sharing an
    edge see it identically and ties resolve the same way (simulation of simplicity for the
    query point): every crossing is counted once, with its sign.
    """
    yz = pts[:, 1:]
    qi_all, ti_all = _candidates(yz[tri].min(axis=1), yz[tri].max(axis=1), q[:, 1:])
    w = np.zeros(len(q), np.int64)
    for s in range(0, len(qi_all), chunk):
        qi, ti = qi_all[s:s + chunk], ti_all[s:s + chunk]
        t, qq = tri[ti], q[qi]
        signs = []
        for i, j in ((0, 1), (1, 2), (2, 0)):
            u, v = t[:, i], t[:, j]
            sgn = _sign_orient(yz[np.minimum(u, v)], yz[np.maximum(u, v)], qq[:, 1:])
            signs.append(np.where(u < v, sgn, -sgn))
        s0, s1, s2 = signs
        inside = (s0 == s1) & (s1 == s2) & (s0 != 0)
        p0, p1, p2 = pts[t[:, 0]], pts[t[:, 1]], pts[t[:, 2]]
        ahead = np.sign(np.einsum("ni,ni->n", np.cross(p1 - p0, p2 - p0), p0 - qq)) == s0
        hit = inside & ahead
        w += np.bincount(qi[hit], weights=s0[hit], minlength=len(q)).astype(np.int64)
    return w


def _winding(mesh: DualMesh, points, kind: str):
    """Integer winding numbers ``(N,)`` of the closed surface about ``points`` (checked),
    and the surface ``(pts, cells)``."""
    if not is_closed(mesh):
        raise ValueError("the surface is open: inside/outside is undefined "
                         f"({len(boundary_edges(mesh))} open rings)")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != mesh.dim:
        raise ValueError(f"points must have shape (N, {mesh.dim}), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number) or np.iscomplexobj(points):
        raise ValueError(f"points must be real numbers, got dtype {points.dtype}")
    points = points.astype(np.float64)
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or inf")
    pts, cells = surface(mesh, kind=kind)
    w = np.zeros(len(points), np.int64)
    if len(cells) == 0:
        return w, (pts, cells)
    if not np.isfinite(pts).all():
        raise ValueError("the surface has non-finite vertex positions")
    # Outside the bounding box the winding number is 0; inside it, normalised coordinates.
    near = np.all((points >= pts.min(axis=0)) & (points <= pts.max(axis=0)), axis=1)
    if near.any():
        p, q, _ = _normalised(pts, points[near])
        r = _R2 if mesh.dim == 2 else _R3
        p, q = p @ r.T, q @ r.T
        w[near] = (_winding_2d if mesh.dim == 2 else _winding_3d)(p, cells, q)
    return w, (pts, cells)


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
    labels = np.asarray(labels)
    if labels.shape != (len(points),):
        raise ValueError(f"labels must have shape ({len(points)},), got {labels.shape}")
    if len(labels) == 0:
        raise ValueError("no points to check")
    if not np.isin(labels, (-1, 0, 1)).all():
        raise ValueError("labels must be 1 (inside), 0 (outside) or -1 (unknown)")
    w, _ = _winding(mesh, points, kind)
    counts = [(int(np.sum((labels == 1) & (w != w_out + 1))),
               int(np.sum((labels == 0) & (w != w_out)))) for w_out in (0, -1)]
    return min(counts, key=sum)
