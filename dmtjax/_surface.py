"""Geometric surfaces drawn on the dual complex, and their export."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: DualMesh.surface() calls this module
    from ._mesh import DualMesh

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
    facet >= ``_FACET_EPS``); elsewhere it is moved towards the facet's centroid until it
    is that far inside.
    """
    return _crossings(mesh, np.asarray(mesh.positions if x is None else x, np.float64))[0]


def _crossings(mesh: DualMesh, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`edge_points` ``(m, d)``, and whether each is the crossing itself ``(m,)``: on
    the segment between the edge's vertices, and inside the facet by the margin."""
    e = np.asarray(mesh.edges)
    if len(e) == 0:
        return np.zeros((0, mesh.dim)), np.zeros(0, bool)
    s = np.asarray(mesh.simplices, np.float64)[e[:, 0]]
    j = np.argmax(np.asarray(mesh.neighbors)[e[:, 0]] == e[:, 1:2], axis=1)
    r = np.arange(len(e))
    la, lb = barycentric_np(x[e[:, 0]], s), barycentric_np(x[e[:, 1]], s)
    ja, jb = la[r, j], lb[r, j]  # >= 0 and <= 0 when the vertices lie in their simplices
    den = ja - jb
    w = np.where(den > 1e-300, ja / np.where(den > 1e-300, den, 1.0), 0.5)
    lam = la + np.clip(w, 0.0, 1.0)[:, None] * (lb - la)
    lam[r, j] = 0.0
    tot = lam.sum(axis=1, keepdims=True)
    d1 = mesh.dim  # the facet has d corners
    c = np.where(np.arange(d1 + 1) == j[:, None], 0.0, 1.0 / d1)  # the facet's centroid
    lam = np.where(tot > 0, lam / np.where(tot > 0, tot, 1.0), c)
    # Towards the centroid, just far enough that every facet coordinate is >= the margin.
    low = (lam < _FACET_EPS) & (c > 0)
    scale = np.where(low, (c - _FACET_EPS) / np.where(low, c - lam, 1.0), 1.0).min(axis=1)
    inside = (ja >= 0) & (jb <= 0) & (tot[:, 0] > 0) & (scale >= 1.0)
    lam = c + scale[:, None] * (lam - c)
    return np.einsum("nk,nkd->nd", lam, s), inside


def _edge_index(mesh: DualMesh, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = np.asarray(mesh.edges, np.int64)
    n = max(mesh.n_vertices, 1)
    keys = e[:, 0] * n + e[:, 1]
    return np.searchsorted(keys, np.minimum(a, b) * n + np.maximum(a, b))


def surface(mesh: DualMesh, kind: str = "conforming", x=None):
    """A triangle surface (3D) or segment curve (2D) on the dual complex.

    ``kind="conforming"`` (default): every triangle lies inside a single simplex or in
    two neighbouring ones, which keeps every inside point inside and every outside point
    outside for any vertex positions inside their simplices. Points are the ``n`` dual
    vertices, then (3D) one *hub* per ring on its active edge (the vertex mean of the ring
    projected onto the edge), then the facet points (:func:`edge_points`) that are needed.
    Two consecutive ring vertices ``u, v`` across facet ``F`` give the triangles
    ``(hub, u, f)`` and ``(hub, f, v)``, ``f`` the facet point, in 3D, and the segments
    ``u -> f -> v`` in 2D; where the segment ``uv`` crosses the plane of ``F`` inside
    ``F`` (facet coordinates >= ``_FACET_EPS``), ``f`` is that crossing, the two
    triangles are exactly the one ``(hub, u, v)`` (the segment ``u -> v``), and that is
    what is drawn, without ``f``. Each half still lies in one simplex: the hub is on the
    active edge, which both simplices contain, ``u`` is in its simplex, ``f`` on the
    facet they share, and a simplex is convex. So the surface is the same set, with the
    same orientation, as with every facet point; only its triangulation is coarser.

    ``kind="fan"``: each polygon as a plain fan of its own vertices (3D) or the polyline
    through the vertices (2D): lighter, for display, but not guaranteed to keep point
    inclusion (see docs).

    Both are oriented outwards: triangles counter-clockwise seen from outside; 2D
    segments with the inside on their left. Open rings (at the boundary) stay open.

    Args:
        mesh: the dual mesh.
        kind: "conforming" or "fan".
        x: optional ``(n, d)`` positions to use instead of ``mesh.positions``.

    Returns:
        ``(points (p, d), cells)``: triangles ``(t, 3)`` in 3D or segments ``(s, 2)`` in
        2D, indices into points. The first ``n`` points are the positions, then (3D) the
        ``mesh.n_rings`` hubs, then the facet points kept, in the order of ``mesh.edges``.
    """
    if kind not in ("conforming", "fan"):
        raise ValueError(f"kind must be 'conforming' or 'fan', got {kind!r}")
    x = np.asarray(mesh.positions if x is None else x, np.float64)
    n, d = mesh.n_vertices, mesh.dim
    entry, nxt, ring = _ring_links(mesh)
    verts = np.asarray(mesh.ring_vertices, np.int64)
    u, v = verts[entry], verts[nxt]
    if kind == "fan":
        if d == 2:
            return x, np.stack([u, v], axis=1)
        first = verts[np.asarray(mesh.ring_offsets)[:-1]][ring]
        tri = np.stack([first, u, v], axis=1)
        return x, tri[(u != first) & (v != first)]
    fp, straight = _crossings(mesh, x)
    keep = ~straight  # facet points that stay
    link = _edge_index(mesh, u, v)
    f = n + (0 if d == 2 else mesh.n_rings) + (np.cumsum(keep) - 1)[link]
    s, k = straight[link], keep[link]
    if d == 2:
        pts = np.concatenate([x, fp[keep]])
        return pts, np.concatenate([np.stack([u, v], 1)[s], np.stack([u, f], 1)[k],
                                    np.stack([f, v], 1)[k]])
    pts = np.concatenate([x, _hubs(mesh, x), fp[keep]])
    h = n + ring
    tri = np.concatenate([np.stack([h, u, v], 1)[s], np.stack([h, u, f], 1)[k],
                          np.stack([h, f, v], 1)[k]])
    return pts, tri


def _hubs(mesh: DualMesh, x: np.ndarray) -> np.ndarray:
    """One point per 3D ring on its active edge: the ring's vertex mean projected onto it."""
    offsets = np.asarray(mesh.ring_offsets)
    verts = np.asarray(mesh.ring_vertices)
    first = verts[offsets[:-1]]
    ab = np.asarray(mesh.ring_edge)[offsets[:-1]]
    s = np.asarray(mesh.simplices, np.float64)[first]
    a = s[np.arange(len(first)), ab[:, 0]]
    b = s[np.arange(len(first)), ab[:, 1]]
    mean = np.add.reduceat(x[verts], offsets[:-1], axis=0) / np.diff(offsets)[:, None]
    t = np.einsum("nd,nd->n", mean - a, b - a) / np.einsum("nd,nd->n", b - a, b - a)
    t = np.clip(t, _EPS, 1 - _EPS)
    return a + t[:, None] * (b - a)
