import numpy as np
from helpers import ball, grid

import dmtjax


def winding_numbers(pts, tri, q):
    """Generalized winding number by solid angles (Van Oosterom & Strackee), brute force."""
    a = pts[tri[:, 0]][None] - q[:, None]
    b = pts[tri[:, 1]][None] - q[:, None]
    c = pts[tri[:, 2]][None] - q[:, None]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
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
    pts, seg = mesh.surface()
    q = np.concatenate([np.random.default_rng(1).random((2000, 2)) * 21 - 0.5, grid((20, 20))])
    a, b = pts[seg[:, 0]][None] - q[:, None], pts[seg[:, 1]][None] - q[:, None]
    ang = np.arctan2(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], (a * b).sum(-1))
    w = ang.sum(axis=1) / (2 * np.pi)
    np.testing.assert_array_equal(dmtjax.inside_surface(mesh, q), w > 0.5)


def test_conforming_triangles_lie_in_one_simplex():
    pts = np.random.default_rng(2).random((4000, 3))
    dens = 0.3 - np.linalg.norm(pts - 0.5, axis=1)
    mesh = dmtjax.extract(pts, dens, t_in=0.0)
    rng = np.random.default_rng(3)
    lam = rng.dirichlet(np.full(4, 0.3), mesh.n_vertices)  # near faces and corners
    mesh = mesh.with_positions(np.einsum("nk,nkd->nd", lam, mesh.simplices))
    p, tri = mesh.surface()
    # Each triangle contains exactly one dual vertex; all its corners lie in that
    # vertex's simplex (barycentric >= -1e-12: the tolerance of a 3x3 solve).
    owner = tri.min(axis=1)
    assert np.all(owner < mesh.n_vertices) and np.all(np.sort(tri, 1)[:, 1] >= mesh.n_vertices)
    s = np.asarray(mesh.simplices)[owner]
    for k in range(3):
        x = p[tri[:, k]]
        m = np.linalg.solve(np.swapaxes(s[:, 1:] - s[:, :1], 1, 2), (x - s[:, 0])[..., None])
        lam = np.concatenate([1 - m[..., 0].sum(1, keepdims=True), m[..., 0]], axis=1)
        assert lam.min() >= -1e-12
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
