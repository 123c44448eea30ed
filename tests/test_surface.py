"""The conforming surface against the construction with every facet point
(``helpers.conforming_with_every_facet_point``): the same triangles where a facet point is
kept, the union of two of them where it is left out, and the same inclusion."""

import functools

import numpy as np
import pytest
from helpers import ball, conforming_with_every_facet_point, grid
from test_topology import winding_numbers

import dmtjax
from dmtjax._smoothing.problem import MARGIN
from dmtjax._verification.surface import _FACET_EPS, barycentric_np


def _positions(mesh, how, seed=0):
    """Vertex positions inside their simplices: the centroids, random near faces and
    corners, or held at the smoothing's margin as relax leaves many of them."""
    s = np.asarray(mesh.simplices, np.float64)
    n, k = s.shape[:2]
    rng = np.random.default_rng(seed)
    if how == "centroid":
        lam = np.full((n, k), 1 / k)
    elif how == "random":
        lam = rng.dirichlet(np.full(k, 0.3), n)
    else:
        lam = rng.dirichlet(np.ones(k), n)
        lam[lam < 0.2] = 0
        lam = MARGIN + (1 - k * MARGIN) * lam / lam.sum(axis=1, keepdims=True)
    return mesh.with_positions(np.einsum("nk,nkd->nd", lam, s))


@functools.cache
def _cases():
    """The meshes, built on first use (not at collection: every xdist worker collects
    every file, and would compile the extraction's kernels for these)."""
    dens, _ = ball(7)
    disc, _ = ball(14, d=2)
    rng = np.random.default_rng(4)
    p3, p2 = rng.random((600, 3)), rng.random((300, 2))
    return {
        "ball": (dmtjax.extract_volume(dens, t_in=0.0), grid(dens.shape), dens.ravel(), {}),
        "ball with a band": (dmtjax.extract_volume(dens, t_in=0.05, t_out=-0.05),
                             grid(dens.shape), dens.ravel(), dict(t_out=-0.05, t_in=0.05)),
        "points 3D": (dmtjax.extract(p3, 0.3 - np.linalg.norm(p3 - 0.5, axis=1), t_in=0.0),
                      p3, 0.3 - np.linalg.norm(p3 - 0.5, axis=1), {}),
        "disc": (dmtjax.extract_volume(disc, t_in=0.0), grid(disc.shape), disc.ravel(), {}),
        "points 2D": (dmtjax.extract(p2, 0.3 - np.linalg.norm(p2 - 0.5, axis=1), t_in=0.0),
                      p2, 0.3 - np.linalg.norm(p2 - 0.5, axis=1), {}),
    }


CASES = ("ball", "ball with a band", "points 3D", "disc", "points 2D")


def _normalise(cell):
    """A cell as a tuple, rotated to start at its smallest index (keeps the orientation)."""
    i = int(np.argmin(cell))
    return tuple(int(c) for c in np.roll(cell, -i))


def _as_reference(mesh):
    """The new surface's cells in the reference's point indices, split into those that are
    reference cells and those that merge two; checks the points on the way."""
    pts, cells = dmtjax.surface(mesh)
    ref_pts, ref = conforming_with_every_facet_point(mesh)
    base = mesh.n_vertices + (mesh.n_rings if mesh.dim == 3 else 0)
    np.testing.assert_array_equal(pts[:base], ref_pts[:base])
    where = {tuple(p): base + i for i, p in enumerate(ref_pts[base:].tolist())}
    index = np.r_[np.arange(base), [where[tuple(p)] for p in pts[base:].tolist()]]
    return index[cells], ref, ref_pts


@pytest.mark.parametrize("how", ["centroid", "random", "margin"])
@pytest.mark.parametrize("name", CASES)
def test_each_cell_is_a_reference_cell_or_the_union_of_two(name, how):
    mesh = _positions(_cases()[name][0], how, seed=len(name))
    cells, ref, ref_pts = _as_reference(mesh)
    n, d = mesh.n_vertices, mesh.dim
    base = n + (mesh.n_rings if d == 3 else 0)
    edge = {(int(a), int(b)): i for i, (a, b) in enumerate(np.asarray(mesh.edges))}
    left = {}
    for c in map(_normalise, ref):
        left[c] = left.get(c, 0) + 1
    assert max(left.values()) == 1
    merged = 0
    for c in cells:
        key = _normalise(c)
        if key in left:
            del left[key]
            continue
        # (hub, u, v) in 3D, (u, v) in 2D: the reference's two cells across the facet
        # point f of (u, v), with f on the segment u-v.
        u, v = (int(c[1]), int(c[2])) if d == 3 else (int(c[0]), int(c[1]))
        assert u < n and v < n and (d == 2 or n <= c[0] < base)
        f = base + edge[min(u, v), max(u, v)]
        halves = [(u, f), (f, v)] if d == 2 else [(int(c[0]), u, f), (int(c[0]), f, v)]
        for h in map(_normalise, halves):
            del left[h]  # a KeyError: not the union of two reference cells
        a, b, p = ref_pts[u], ref_pts[v], ref_pts[f]
        t = np.dot(p - a, b - a) / np.dot(b - a, b - a)
        assert -1e-12 <= t <= 1 + 1e-12
        assert np.linalg.norm(a + t * (b - a) - p) <= 1e-12 * np.abs(ref_pts).max()
        merged += 1
    assert not left, "reference cells not covered"
    assert merged > 0  # facet points left out
    if how == "random" and name != "disc":  # the disc's triangle pairs are convex: there
        assert len(cells) > merged  # every crossing is inside. Elsewhere some are kept.


def _measure(pts, cells):
    """Total area (3D) or length (2D), and the vector area or the summed segment vector."""
    p = pts[cells]
    if pts.shape[1] == 2:
        s = p[:, 1] - p[:, 0]
        return np.linalg.norm(s, axis=1).sum(), s.sum(axis=0)
    a = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) / 2
    return np.linalg.norm(a, axis=1).sum(), a.sum(axis=0)


def _euler(pts, cells):
    e = np.concatenate([cells[:, [i, (i + 1) % cells.shape[1]]] for i in range(cells.shape[1])])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return len(np.unique(cells)) - len(e) + (len(cells) if cells.shape[1] == 3 else 0)


@pytest.mark.parametrize("name", CASES)
def test_same_surface_fewer_points(name):
    mesh = _positions(_cases()[name][0], "margin", seed=1)
    pts, cells = dmtjax.surface(mesh)
    ref_pts, ref = conforming_with_every_facet_point(mesh)
    assert len(pts) < len(ref_pts) and len(cells) < len(ref)
    assert np.isin(np.arange(len(pts)), cells).all()  # no unused point
    (a, va), (b, vb) = _measure(pts, cells), _measure(ref_pts, ref)
    np.testing.assert_allclose(a, b, rtol=1e-12)
    np.testing.assert_allclose(va, vb, atol=1e-12 * b)
    assert _euler(pts, cells) == _euler(ref_pts, ref)
    # closed and oriented: each directed edge once, and its reverse there too
    k = cells.shape[1]
    if k == 3:
        directed = np.concatenate([cells[:, [i, (i + 1) % 3]] for i in range(3)])
        keys = directed[:, 0] * len(pts) + directed[:, 1]
        assert len(np.unique(keys)) == len(keys)
        assert np.isin(directed[:, 1] * len(pts) + directed[:, 0], keys).all()
    else:
        np.testing.assert_array_equal(np.bincount(cells[:, 0], minlength=len(pts)),
                                      np.bincount(cells[:, 1], minlength=len(pts)))


@pytest.mark.parametrize("how", ["random", "margin"])
@pytest.mark.parametrize("name", CASES)
def test_inclusion_as_with_every_facet_point(name, how):
    mesh, points, dens, kw = _cases()[name]
    mesh = _positions(mesh, how, seed=2)
    labels = dmtjax.segment(dens, kw.get("t_in", 0.0), kw.get("t_out"))
    # The corners of the active simplices: the points next to the surface (the rest are
    # far from it, and the brute-force winding numbers cost points x triangles).
    c = np.unique(np.asarray(mesh.corners))
    c = c[(c >= 0) & (labels[np.maximum(c, 0)] >= 0)]
    w = winding_numbers(*dmtjax.surface(mesh), points[c])
    w_ref = winding_numbers(*conforming_with_every_facet_point(mesh), points[c])
    np.testing.assert_allclose(w, w_ref, atol=1e-9)
    np.testing.assert_array_equal(np.round(w), labels[c])
    assert dmtjax.point_inclusion(mesh, points, labels) == (0, 0)


@pytest.mark.parametrize("name", ["ball with a band", "points 3D"])
def test_facet_points_inside_their_facets(name):
    mesh = _positions(_cases()[name][0], "random", seed=3)
    x = np.asarray(mesh.positions)
    e = np.asarray(mesh.edges)
    s = np.asarray(mesh.simplices, np.float64)[e[:, 0]]
    j = np.argmax(np.asarray(mesh.neighbors)[e[:, 0]] == e[:, 1:2], axis=1)
    lam = barycentric_np(dmtjax.edge_points(mesh), s)
    np.testing.assert_allclose(lam[np.arange(len(e)), j], 0, atol=1e-12)
    lam[np.arange(len(e)), j] = 1
    assert lam.min() >= _FACET_EPS - 1e-12
    # The crossing of the segment between the two vertices with the facet's plane, solved
    # here: the point is that crossing where it lies inside by the margin, else on the
    # margin.
    a, b = x[e[:, 0]], x[e[:, 1]]
    c = np.stack([np.delete(t, k, axis=0) for t, k in zip(s, j)])  # the facet's corners
    if mesh.dim == 3:
        normal = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    else:
        normal = (c[:, 1] - c[:, 0]) @ np.array([[0, -1], [1, 0]])
    t = np.einsum("nd,nd->n", normal, c[:, 0] - a) / np.einsum("nd,nd->n", normal, b - a)
    q = a + t[:, None] * (b - a)
    mq = barycentric_np(q, s)
    mq[np.arange(len(e)), j] = 1
    inside, outside = mq.min(axis=1) > 2 * _FACET_EPS, mq.min(axis=1) < _FACET_EPS / 2
    assert inside.sum() > 0 and outside.sum() > 0
    np.testing.assert_allclose(dmtjax.edge_points(mesh)[inside], q[inside], atol=1e-12)
    np.testing.assert_allclose(lam[outside].min(axis=1), _FACET_EPS, atol=1e-12)


def test_curves_are_the_conforming_segments():
    mesh = _positions(_cases()["points 2D"][0], "random", seed=len("points 2D"))
    pts, seg = dmtjax.surface(mesh)
    assert len(pts) > mesh.n_vertices  # some facet points kept
    lines = dmtjax.io.curves(mesh)
    got = np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p in lines])
    np.testing.assert_array_equal(np.sort(got.reshape(len(got), -1), axis=0),
                                  np.sort(pts[seg].reshape(len(seg), -1), axis=0))


def test_reusing_builds_a_meshs_surface_once(monkeypatch):
    """Inside ``reusing()`` the same mesh's surface is built once and handed out read-only
    (a view: the mesh's own positions stay writable); outside it, afresh each time."""
    from dmtjax._verification import surface as surf

    mesh = _cases()["disc"][0].with_positions(np.array(_cases()["disc"][0].positions))
    other = _positions(mesh, "random")
    calls, built = [], surf._built
    monkeypatch.setattr(surf, "_built", lambda *a: calls.append(a[0]) or built(*a))
    with surf.reusing():
        first, again = dmtjax.surface(mesh), dmtjax.surface(mesh)
        moved = dmtjax.surface(other)
        at_x = dmtjax.surface(mesh, x=np.asarray(other.positions))
        dmtjax.surface(mesh, kind="fan")
    assert [c is mesh for c in calls] == [True, False, True, True]
    assert all(a is b for a, b in zip(first, again))
    assert not first[0].flags.writeable and not first[1].flags.writeable
    assert mesh.positions.flags.writeable
    for a, b in zip(moved, at_x):
        np.testing.assert_array_equal(a, b)
    fresh = dmtjax.surface(mesh)
    assert len(calls) == 5 and fresh[0].flags.writeable
    for a, b in zip(first, fresh):
        np.testing.assert_array_equal(a, b)
