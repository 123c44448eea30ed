import numpy as np
import pytest
from helpers import ball, grid
from scipy.spatial import ConvexHull

import dmtjax


def winding_numbers(pts, cells, q):
    """Generalized winding numbers of a surface about the points q, brute force: solid
    angles of the triangles (Van Oosterom & Strackee) in 3D, angles of the segments in 2D,
    each in coordinates normalised by the points' bounding box."""
    lo, hi = np.minimum(pts.min(0), q.min(0)), np.maximum(pts.max(0), q.max(0))
    scale = np.max(hi - lo)
    pts, q = (pts - lo) / scale, (q - lo) / scale
    if len(q) > 64:  # in chunks, small enough for the cache
        return np.concatenate([winding_numbers(pts, cells, q[i:i + 64])
                               for i in range(0, len(q), 64)])
    v = [pts[cells[:, k]][None] - q[:, None] for k in range(cells.shape[1])]
    if pts.shape[1] == 2:
        a, b = v
        ang = np.arctan2(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], (a * b).sum(-1))
        return ang.sum(axis=1) / (2 * np.pi)
    a, b, c = v
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("qti,qti->qt", a, np.cross(b, c))
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return 2 * np.arctan2(num, den).sum(axis=1) / (4 * np.pi)


def test_inside_surface_matches_winding_numbers():
    dens, _ = ball(10)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    rng = np.random.default_rng(0)
    # Random positions inside each simplex, then random queries across the box, plus the
    # lattice points themselves (rays through them run along lattice lines).
    lam = rng.dirichlet(np.ones(4), mesh.n_vertices)
    mesh = mesh.with_positions(np.einsum("nk,nkd->nd", lam, mesh.simplices))
    q = np.concatenate([rng.random((1500, 3)) * 11 - 0.5, grid((10, 10, 10))])
    pts, tri = mesh.surface()
    w = winding_numbers(pts, tri, q)
    assert np.all(np.isclose(w, 0, atol=1e-6) | np.isclose(w, 1, atol=1e-6))
    np.testing.assert_array_equal(dmtjax.inside_surface(mesh, q), w > 0.5)


def test_inside_curve_matches_winding_numbers():
    dens, _ = ball(20, d=2)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    q = np.concatenate([np.random.default_rng(1).random((2000, 2)) * 21 - 0.5, grid((20, 20))])
    w = winding_numbers(*mesh.surface(), q)
    np.testing.assert_array_equal(dmtjax.inside_surface(mesh, q), w > 0.5)


def test_conforming_triangles_lie_in_one_simplex():
    pts = np.random.default_rng(2).random((4000, 3))
    dens = 0.3 - np.linalg.norm(pts - 0.5, axis=1)
    mesh = dmtjax.extract(pts, dens, t_in=0.0)
    rng = np.random.default_rng(3)
    lam = rng.dirichlet(np.full(4, 0.3), mesh.n_vertices)  # near faces and corners
    mesh = mesh.with_positions(np.einsum("nk,nkd->nd", lam, mesh.simplices))
    p, tri = mesh.surface()
    n = mesh.n_vertices
    s = np.asarray(mesh.simplices)

    def in_simplex(x, owner):  # barycentric >= -1e-12: the tolerance of a 3x3 solve
        t = np.swapaxes(s[owner, 1:] - s[owner, :1], 1, 2)
        m = np.linalg.solve(t, (x - s[owner, 0])[..., None])[..., 0]
        return np.concatenate([1 - m.sum(1, keepdims=True), m], axis=1).min() >= -1e-12

    # Each triangle holds one dual vertex and lies in its simplex, or (hub, u, v) with two
    # and lies in the two: split where the segment u-v crosses their shared facet.
    one = np.sort(tri, 1)[:, 1] >= n
    owner = tri[one].min(axis=1)
    assert np.all(owner < n)
    assert all(in_simplex(p[tri[one, k]], owner) for k in range(3))
    hub, u, v = tri[~one].T
    assert np.all(hub >= n) and np.all(u < n) and np.all(v < n) and (~one).sum() > 0
    e = np.asarray(mesh.edges)
    f = dmtjax.edge_points(mesh)[np.searchsorted(e[:, 0] * n + e[:, 1],
                                                 np.minimum(u, v) * n + np.maximum(u, v))]
    assert in_simplex(p[hub], u) and in_simplex(p[u], u) and in_simplex(f, u)
    assert in_simplex(p[hub], v) and in_simplex(p[v], v) and in_simplex(f, v)
    a, b = p[u], p[v]
    assert np.abs(np.cross(b - a, f - a)).max() < 1e-12  # f on the segment u-v
    assert np.all(np.einsum("nd,nd->n", f - a, b - f) >= 0)
    assert dmtjax.point_inclusion(mesh, pts, dmtjax.segment(dens, 0.0)) == (0, 0)


def test_fan_can_fail_where_conforming_does_not():
    pts = np.random.default_rng(0).random((20_000, 3))
    dens = 0.35 - np.linalg.norm(pts - 0.5, axis=1)
    labels = dmtjax.segment(dens, 0.0)
    mesh = dmtjax.extract(pts, dens, t_in=0.0)
    assert dmtjax.point_inclusion(mesh, pts, labels) == (0, 0)
    assert sum(dmtjax.point_inclusion(mesh, pts, labels, kind="fan")) > 0


def test_vertices_in_simplices_and_orientation():
    dens, _ = ball(8)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    assert dmtjax.vertices_in_simplices(mesh).all()
    x = np.asarray(mesh.positions).copy()
    x[0] += 10
    assert not dmtjax.vertices_in_simplices(mesh.with_positions(x))[0]
    # Every polygon turns counter-clockwise about its edge, seen from the outside end: its
    # vector area points from the edge's inside endpoint to its outside endpoint.
    x, sim = np.asarray(mesh.positions), np.asarray(mesh.simplices)
    for ring, k0 in zip(mesh.rings(), np.asarray(mesh.ring_offsets)[:-1]):
        ia, ib = np.asarray(mesh.ring_edge)[k0]
        a, b = sim[ring[0], ia], sim[ring[0], ib]
        p = x[ring] - a
        area = np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0) / 2
        assert area @ (b - a) > 0


def _hull_outside(n, d, seed):
    """n random points with random labels, the convex hull outside: a closed surface."""
    rng = np.random.default_rng(seed)
    pts = rng.random((n, d))
    dens = (rng.random(n) < 0.5).astype(float)
    dens[ConvexHull(pts).vertices] = 0.0
    return pts, dens


@pytest.mark.parametrize("d", [2, 3])
def test_inclusion_is_scale_free(d):
    # Issue 15: at 1e120 the ray-plane intersection overflowed ((4, 4) wrong points), at
    # 1e-110 its products underflowed. The same mesh, scaled, gives the same answers.
    pts, dens = _hull_outside(60, d, seed=0)
    labels = dmtjax.segment(dens, 0.5)
    mesh = dmtjax.extract(pts, dens, t_in=0.5)
    q = np.random.default_rng(1).random((500, d)) * 1.2 - 0.1
    ref = dmtjax.inside_surface(mesh, q)
    assert ref.any() and not ref.all()
    vol = dmtjax.signed_volume(mesh)
    for s in (1e120, 1e-110, 1e-100, 1e100):
        m = mesh.with_points(pts * s)
        assert dmtjax.point_inclusion(m, pts * s, labels) == (0, 0), s
        np.testing.assert_array_equal(dmtjax.inside_surface(m, q * s), ref, err_msg=str(s))
        if abs(np.log10(s)) * d < 300:  # the volume itself representable
            assert dmtjax.signed_volume(m) / s**d == pytest.approx(vol, rel=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_surface_around_an_outside_pocket(d):
    # Issue 15: unpadded, the volume's edge inside and its centre outside. The surface is
    # closed around the outside pocket and faces into it (from inside to outside): winding
    # number -1 there and 0 at the inside points, which is right (w_in = w_out + 1).
    v = np.ones((3,) * d)
    v[(1,) * d] = -1
    mesh = dmtjax.extract_volume(v, t_in=0, pad=False)
    g, labels = grid(v.shape), dmtjax.segment(v, 0).ravel()
    assert dmtjax.is_closed(mesh) and dmtjax.signed_volume(mesh) < 0
    w = winding_numbers(*mesh.surface(), g)  # independent: angles
    np.testing.assert_allclose(w, labels - 1, atol=1e-9)
    assert dmtjax.point_inclusion(mesh, g, labels) == (0, 0)
    np.testing.assert_array_equal(dmtjax.inside_surface(mesh, g), labels == 1)
    # The labels swapped do not fit either constant: the orientation is checked too.
    assert dmtjax.point_inclusion(mesh, g, 1 - labels) != (0, 0)
    padded = dmtjax.extract_volume(v, t_in=0)  # the same with padding: two surfaces
    assert dmtjax.point_inclusion(padded, g, labels) == (0, 0)
    assert dmtjax.point_inclusion(padded, g, 1 - labels) != (0, 0)


@pytest.mark.parametrize("d", [2, 3])
def test_measure_is_the_functions_summary(d):
    """dmtjax.measure gives what each verification function gives on its own; its default
    points are the active simplices' corners, each once, with their labels."""
    dens, radius = ball(8, d=d)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    m = dmtjax.measure(mesh)
    pts, labels = dmtjax.corner_points(mesh)
    corners = np.asarray(mesh.simplices).reshape(-1, d)
    assert len(pts) == len(np.unique(corners, axis=0)) and set(labels) == {0, 1}
    assert m == {
        "vertices": mesh.n_vertices, "edges": len(mesh.edges),
        ("polygons" if d == 3 else "curves"): mesh.n_rings, "closed": True,
        "manifold": dmtjax.is_manifold(mesh),
        "euler_characteristic": 2 if d == 3 else 0, "components": 1,
        ("volume" if d == 3 else "area"): dmtjax.signed_volume(mesh),
        "vertices_outside_simplex": 0, "inclusion_checked_points": len(pts),
        "inclusion_violations": [0, 0]}
    # A reversed labelling is found wrong, on the given points.
    assert sum(dmtjax.measure(mesh, pts, 1 - labels)["inclusion_violations"]) > 0
    with pytest.raises(ValueError, match="both points and labels"):
        dmtjax.measure(mesh, pts)
