"""Geometric surfaces drawn on the dual complex, and their export."""

from __future__ import annotations

import contextlib
import threading
from typing import TYPE_CHECKING

import numba
import numpy as np

from .._util.threads import in_parallel, pieces, read_only

if TYPE_CHECKING:  # annotations only: DualMesh.surface() calls this module
    from .._mesh import DualMesh

# Hubs are kept this far (in barycentric coordinates) from the ends of their edge, so that
# no corner of the tessellation ends on the surface.
_EPS = 1e-3
# Facet points, and the crossings that let the conforming surface go straight from one
# vertex to the next, are kept this far (barycentric coordinates in the facet) from the
# facet's boundary: far above the rounding of the coordinates (about the float64 epsilon
# times the simplex's condition number), far below the smoothing's margin (``MARGIN``),
# where vertices held at that margin put their crossings.
_FACET_EPS = 1e-6


def _ring_links(mesh: DualMesh):
    """For each ring entry with a successor: (entry, next entry, ring id)."""
    offsets = np.asarray(mesh.ring_offsets)
    k = int(offsets[-1])
    ring = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    nxt = np.arange(1, k + 1)
    last = offsets[1:] - 1
    nxt[last] = np.where(np.asarray(mesh.ring_closed), offsets[:-1], -1)
    has = nxt >= 0
    return np.flatnonzero(has), nxt[has], ring[has]


def barycentric_np(x: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(n, d+1)`` of ``x`` ``(n, d)`` in ``(n, d+1, d)``, in NumPy
    (the host-side checks; :func:`dmtjax.barycentric` is the JAX one)."""
    t = np.swapaxes(corners[:, 1:] - corners[:, :1], 1, 2)
    lam = np.linalg.solve(t, (x - corners[:, 0])[..., None])[..., 0]
    return np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def edge_points(mesh: DualMesh, x: np.ndarray | None = None) -> np.ndarray:
    """One point per dual edge on the facet it crosses, ``(m, d)``.

    The point where the segment between the edge's two vertices meets the plane of the
    shared facet where that crossing lies inside the facet (barycentric coordinates in the
    facet >= 1e-6); elsewhere it is moved towards the facet's centroid until it
    is that far inside.
    """
    return _crossings(mesh, np.asarray(mesh.positions if x is None else x, np.float64))[0]


def _crossings(mesh: DualMesh, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`edge_points` ``(m, d)``, and whether each is the crossing itself ``(m,)``: on
    the segment between the edge's vertices, and inside the facet by the margin."""
    e = np.asarray(mesh.edges)
    m, d = len(e), mesh.dim
    points, inside = np.empty((m, d)), np.empty(m, bool)
    if m:
        in_parallel(_crossing_rows, pieces(0, m), read_only(x, np.float64),
                    read_only(mesh.simplices, np.float64), read_only(e, np.int32),
                    read_only(mesh.neighbors, np.int32), _FACET_EPS, points, inside)
    return points, inside


@numba.njit(cache=True, nogil=True)
def _barycentric(s, x, lam, a):
    """Barycentric coordinates ``lam`` (d+1,) of ``x`` (d,) in the simplex ``s`` (d+1, d):
    Gaussian elimination with partial pivoting on ``a`` (d, d+1), as LAPACK's solve."""
    d = x.shape[0]
    for r in range(d):
        for c in range(d):
            a[r, c] = s[c + 1, r] - s[0, r]
        a[r, d] = x[r] - s[0, r]
    for c in range(d):
        p = c
        for r in range(c + 1, d):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        for q in range(c, d + 1):
            a[c, q], a[p, q] = a[p, q], a[c, q]
        for r in range(c + 1, d):
            f = a[r, c] / a[c, c]
            for q in range(c, d + 1):
                a[r, q] -= f * a[c, q]
    lam[0] = 1.0
    for c in range(d - 1, -1, -1):
        v = a[c, d]
        for q in range(c + 1, d):
            v -= a[c, q] * lam[q + 1]
        lam[c + 1] = v / a[c, c]
        lam[0] -= lam[c + 1]


@numba.njit(cache=True, nogil=True)
def _crossing_rows(x, s, edges, neighbors, eps, points, inside, lo, hi):
    """Rows ``[lo, hi)`` of :func:`_crossings`: where the segment between the edge's
    vertices meets the plane of their shared facet (in facet coordinates of the first
    vertex's simplex), moved towards the facet's centroid until its coordinates are all
    >= ``eps``; ``inside`` where that moved nothing and the crossing is on the segment."""
    d = x.shape[1]
    la, lb, lam = np.empty(d + 1), np.empty(d + 1), np.empty(d + 1)
    a = np.empty((d, d + 1))
    centre = 1.0 / d
    for r in range(lo, hi):
        t, o = edges[r, 0], edges[r, 1]
        j = 0
        while neighbors[t, j] != o:  # the shared facet: opposite corner j of simplex t
            j += 1
        _barycentric(s[t], x[t], la, a)
        _barycentric(s[t], x[o], lb, a)
        ja, jb = la[j], lb[j]  # >= 0 and <= 0 when the vertices lie in their simplices
        w = ja / (ja - jb) if ja - jb > 1e-300 else 0.5
        w = min(max(w, 0.0), 1.0)
        tot = 0.0
        for c in range(d + 1):
            lam[c] = 0.0 if c == j else la[c] + w * (lb[c] - la[c])
            tot += lam[c]
        scale = 1.0
        for c in range(d + 1):
            if c != j:
                lam[c] = lam[c] / tot if tot > 0 else centre
                if lam[c] < eps:  # just far enough towards the centroid
                    scale = min(scale, (centre - eps) / (centre - lam[c]))
        inside[r] = ja >= 0 and jb <= 0 and tot > 0 and scale >= 1.0
        for q in range(d):
            v = 0.0
            for c in range(d + 1):
                if c != j:
                    v += (centre + scale * (lam[c] - centre)) * s[t, c, q]
            points[r, q] = v


def _edge_index(mesh: DualMesh, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = np.asarray(mesh.edges, np.int64)
    n = max(mesh.n_vertices, 1)
    keys = e[:, 0] * n + e[:, 1]
    return np.searchsorted(keys, np.minimum(a, b) * n + np.maximum(a, b))


def surface(mesh: DualMesh, kind: str = "conforming", x=None, *, labels: int | None = None,
            face_labels: bool = False):
    """A triangle surface (3D) or segment curve (2D) on the dual complex.

    ``kind="conforming"`` (default): every triangle lies inside a single simplex or in
    two neighbouring ones, which keeps every inside point inside and every outside point
    outside for any vertex positions inside their simplices. Points are the ``n`` dual
    vertices, then (3D) one *hub* per ring on its active edge (the vertex mean of the ring
    projected onto the edge), then the facet points (:func:`edge_points`) that are needed.
    Two consecutive ring vertices ``u, v`` across facet ``F`` give the triangles
    ``(hub, u, f)`` and ``(hub, f, v)``, ``f`` the facet point, in 3D, and the segments
    ``u -> f -> v`` in 2D; where the segment ``uv`` crosses the plane of ``F`` inside
    ``F`` (facet coordinates >= 1e-6), ``f`` is that crossing, the two
    triangles are exactly the one ``(hub, u, v)`` (the segment ``u -> v``), and that is
    what is drawn, without ``f``. Each half still lies in one simplex: the hub is on the
    active edge, which both simplices contain, ``u`` is in its simplex, ``f`` on the
    facet they share, and a simplex is convex. So the surface is the same set, with the
    same orientation, as with every facet point; only its triangulation is coarser. (A
    facet is shared by the two rings of its active edges, and both decide alike.) The
    hubs stay: a polygon's vertices need not be coplanar with its hub, so triangles
    without it would be another surface, and the simplices about an edge need not make a
    convex region that would hold them.

    ``kind="fan"``: each polygon as a plain fan of its own vertices (3D) or the polyline
    through the vertices (2D): lighter, for display, but not guaranteed to keep point
    inclusion (see docs).

    Both are oriented outwards: triangles counter-clockwise seen from outside; 2D
    segments with the inside on their left. Open rings (at the boundary) stay open.

    A label map's mesh (:func:`dmtjax.extract_labels`) gives the network of all its
    walls, each once, facing from the larger of its two labels to the smaller
    (``face_labels``: the pair of each cell); with ``labels=L``, label ``L``'s own
    surface: the cells of the walls with ``L`` on one side, turned where needed to face
    away from ``L``, closed where the mesh is (padded), with its points alone.

    Args:
        mesh: the dual mesh.
        kind: "conforming" or "fan".
        x: optional ``(n, d)`` positions to use instead of ``mesh.positions``.
        labels: optional, one label: that label's surface.
        face_labels: also return each cell's labels ``(c, 2)``: the labels it faces from
            and into (``mesh.ring_labels`` of its ring; ``L`` first with ``labels=L``).

    Returns:
        ``(points (p, d), cells)`` (and the cells' labels): triangles ``(t, 3)`` in 3D or
        segments ``(s, 2)`` in 2D, indices into points. The first ``n`` points are the
        positions, then (3D) the ``mesh.n_rings`` hubs, then the facet points kept, in
        the order of ``mesh.edges`` (with ``labels``, those of them that the label's
        cells use, in that order).
    """
    pts, cells, ring = _network(mesh, kind, x)
    if labels is None and not face_labels:
        return pts, cells
    pairs = np.asarray(mesh.ring_labels)[ring]
    if labels is not None:
        pts, cells, pairs = _one_label(pts, cells, pairs, labels)
    return (pts, cells, pairs) if face_labels else (pts, cells)


def _one_label(pts, cells, pairs, label):
    """Label ``label``'s cells of a network ``(pts, cells)`` with the cells' ``pairs``:
    those with ``label`` on one side, reversed where it is the second (so that all face
    away from it), on the points they use alone."""
    cells, pairs, used = walls(cells, pairs, [label])
    return pts[used], cells, pairs


def walls(cells, pairs, selected):
    """The cells of a network with a ``selected`` label on one side, turned where only
    the second is selected (so that each faces away from a selected label), renumbered to
    the points they use: ``(cells, pairs, used)``, ``used`` the points' indices into the
    network's."""
    keep = np.isin(pairs, selected)
    turn = ~keep[:, 0]
    keep = keep.any(axis=1)
    cells, pairs, turn = cells[keep], pairs[keep], turn[keep]
    cells[turn], pairs[turn] = cells[turn, ::-1], pairs[turn, ::-1]
    used, inverse = np.unique(cells, return_inverse=True)
    return inverse.reshape(cells.shape), pairs, used


_reuse = threading.local()


@contextlib.contextmanager
def reusing():
    """Within the block (on this thread), :func:`surface` of one mesh object at its own
    positions is built once, and its arrays are returned read-only: the command line
    checks a mesh and then writes it, and nothing changes the mesh in between (a mesh's
    NumPy positions could be changed in place, so nothing is kept outside the block)."""
    outer = getattr(_reuse, "memo", None)  # (a block inside another shares its memo)
    _reuse.memo = {} if outer is None else outer
    try:
        yield
    finally:
        _reuse.memo = outer


def _network(mesh: DualMesh, kind: str, x):
    """:func:`surface`'s points and cells, and each cell's ring (once per mesh and kind
    inside :func:`reusing`)."""
    if kind not in ("conforming", "fan"):
        raise ValueError(f"kind must be 'conforming' or 'fan', got {kind!r}")
    memo = getattr(_reuse, "memo", None)
    if memo is None or x is not None:
        return _built(mesh, kind, x)
    key = (id(mesh), kind)
    if key not in memo:  # the mesh is kept with its entry: its id is not reused
        out = tuple(a.view() for a in _built(mesh, kind, None))
        for a in out:  # (views: the positions may be the mesh's own array)
            a.setflags(write=False)
        memo[key] = (mesh, out)
    return memo[key][1]


def _built(mesh: DualMesh, kind: str, x):
    x = np.asarray(mesh.positions if x is None else x, np.float64)
    n, d = mesh.n_vertices, mesh.dim
    entry, nxt, ring = _ring_links(mesh)
    verts = np.asarray(mesh.ring_vertices, np.int64)
    u, v = verts[entry], verts[nxt]
    if kind == "fan":
        if d == 2:
            return x, np.stack([u, v], axis=1), ring
        first = verts[np.asarray(mesh.ring_offsets)[:-1]][ring]
        tri = np.stack([first, u, v], axis=1)
        fan = (u != first) & (v != first)
        return x, tri[fan], ring[fan]
    fp, straight = _crossings(mesh, x)
    keep = ~straight  # facet points that stay
    link = _edge_index(mesh, u, v)
    f = n + (0 if d == 2 else mesh.n_rings) + (np.cumsum(keep) - 1)[link]
    s, k = straight[link], keep[link]
    rings = np.concatenate([ring[s], ring[k], ring[k]])
    if d == 2:
        pts = np.concatenate([x, fp[keep]])
        return pts, np.concatenate([np.stack([u, v], 1)[s], np.stack([u, f], 1)[k],
                                    np.stack([f, v], 1)[k]]), rings
    pts = np.concatenate([x, _hubs(mesh, x), fp[keep]])
    h = n + ring
    tri = np.concatenate([np.stack([h, u, v], 1)[s], np.stack([h, u, f], 1)[k],
                          np.stack([h, f, v], 1)[k]])
    return pts, tri, rings


def _hubs(mesh: DualMesh, x: np.ndarray) -> np.ndarray:
    """One point per 3D ring on its active edge: the ring's vertex mean projected onto it."""
    offsets = np.asarray(mesh.ring_offsets)
    verts = np.asarray(mesh.ring_vertices)
    first = verts[offsets[:-1]]
    ab = np.asarray(mesh.ring_edge)[offsets[:-1]]
    s = np.asarray(mesh.simplices)  # (the two corners gathered, then in float64)
    a = s[first, ab[:, 0]].astype(np.float64)
    ba = s[first, ab[:, 1]].astype(np.float64) - a
    mean = np.add.reduceat(x[verts], offsets[:-1], axis=0) / np.diff(offsets)[:, None]
    t = np.einsum("nd,nd->n", mean - a, ba) / np.einsum("nd,nd->n", ba, ba)
    t = np.clip(t, _EPS, 1 - _EPS)
    return a + t[:, None] * ba
