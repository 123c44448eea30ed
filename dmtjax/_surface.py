"""Geometric surfaces drawn on the dual complex, and their export."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: DualMesh.surface() calls this module
    from ._mesh import DualMesh

# Extra points are kept this far (in barycentric coordinates) from the boundary of the
# edge or facet they lie on, so that no corner of the tessellation ends on the surface.
_EPS = 1e-3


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


def _bary(x: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(n, d+1)`` of ``x`` ``(n, d)`` in ``(n, d+1, d)``."""
    t = np.swapaxes(corners[:, 1:] - corners[:, :1], 1, 2)
    lam = np.linalg.solve(t, (x - corners[:, 0])[..., None])[..., 0]
    return np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def edge_points(mesh: DualMesh, x: np.ndarray | None = None) -> np.ndarray:
    """One point per dual edge on the facet it crosses, ``(m, d)``.

    The point where the segment between the edge's two vertices meets the plane of the
    shared facet, clamped into the facet's interior (barycentric coordinates >= 1e-3).
    """
    x = np.asarray(mesh.positions if x is None else x, np.float64)
    e = np.asarray(mesh.edges)
    if len(e) == 0:
        return np.zeros((0, mesh.dim))
    s = np.asarray(mesh.simplices, np.float64)[e[:, 0]]
    j = np.argmax(np.asarray(mesh.neighbors)[e[:, 0]] == e[:, 1:2], axis=1)
    a, b = x[e[:, 0]], x[e[:, 1]]
    la, lb = _bary(a, s), _bary(b, s)
    ja, jb = la[np.arange(len(e)), j], lb[np.arange(len(e)), j]  # >= 0 and <= 0 ideally
    den = ja - jb
    w = np.where(den > 1e-300, ja / np.where(den > 1e-300, den, 1.0), 0.5)
    lam = la + np.clip(w, 0.0, 1.0)[:, None] * (lb - la)
    lam[np.arange(len(e)), j] = 0.0
    lam = np.maximum(lam, 0.0)
    lam /= lam.sum(axis=1, keepdims=True)
    d1 = mesh.dim  # the facet has d corners; clamp them away from its boundary
    lam = np.where(np.arange(d1 + 1) == j[:, None], 0.0, _EPS + (1 - d1 * _EPS) * lam)
    return np.einsum("nk,nkd->nd", lam, s)


def _edge_index(mesh: DualMesh, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = np.asarray(mesh.edges, np.int64)
    n = max(mesh.n_vertices, 1)
    keys = e[:, 0] * n + e[:, 1]
    return np.searchsorted(keys, np.minimum(a, b) * n + np.maximum(a, b))


def surface(mesh: DualMesh, kind: str = "conforming", x=None):
    """A triangle surface (3D) or segment curve (2D) on the dual complex.

    ``kind="conforming"`` (default): every triangle lies inside a single simplex, which
    keeps every inside point inside and every outside point outside for any vertex
    positions inside their simplices. Points are the ``n`` dual vertices, then (3D) one
    *hub* per ring on its active edge (the vertex mean of the ring projected onto the
    edge), then one point per dual edge on the facet it crosses (:func:`edge_points`).
    Each pair of consecutive ring vertices ``u, v`` across facet point ``f`` gives the
    triangles ``(hub, u, f)`` and ``(hub, f, v)``. In 2D the curve runs
    ``u -> f -> v`` through the edge points.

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
        2D, indices into points. The first ``n`` points are the positions.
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
    f = n + (0 if d == 2 else mesh.n_rings) + _edge_index(mesh, u, v)
    if d == 2:
        pts = np.concatenate([x, edge_points(mesh, x)])
        return pts, np.stack([np.r_[u, f], np.r_[f, v]], axis=1)
    hubs = _hubs(mesh, x)
    pts = np.concatenate([x, hubs, edge_points(mesh, x)])
    h = n + ring
    tri = np.concatenate([np.stack([h, u, f], axis=1), np.stack([h, f, v], axis=1)])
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
