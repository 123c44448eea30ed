import numpy as np
import pytest
from helpers import grid
from scipy.spatial import ConvexHull, Delaunay

from dmtjax._extraction.tessellate import (
    _sorted_rows,
    delaunay,
    kuhn,
    kuhn_active,
    neighbors_from_simplices,
    orientations,
)


def test_lattice_has_no_flat_simplex():
    pts = grid((32, 32, 32))
    ref = Delaunay(pts)  # the issue: Qhull's own output is full of flat tetrahedra
    flat_ref = np.abs(orientations(pts[ref.simplices])) < 1e-9
    assert flat_ref.sum() > 30_000
    simp, nb = delaunay(pts)
    det = orientations(pts[simp])
    assert det.min() > 0.5  # lattice tetrahedra have 6 * volume >= 1
    # A tessellation of the cube: volumes add up, every facet shared or on the hull.
    assert np.isclose(det.sum() / 6, 31**3)
    hull_facets = (nb < 0).sum()
    assert hull_facets == 6 * 31**2 * 2  # each boundary square in two triangles
    assert len(np.unique(simp)) == len(pts)


@pytest.mark.parametrize("d", [2, 3])
def test_random_points_match_scipy(d):
    pts = np.random.default_rng(3).random((1500, d))
    simp, nb = delaunay(pts)
    assert orientations(pts[simp]).min() > 0
    np.testing.assert_allclose(np.abs(orientations(pts[simp])).sum() / (2 if d == 2 else 6),
                               ConvexHull(pts).volume, rtol=1e-10)
    ours = set(map(tuple, np.sort(simp, 1)))
    theirs = set(map(tuple, np.sort(Delaunay(pts).simplices, 1)))
    # In general position the Delaunay tessellation is unique, but our weights (1e-3 of
    # the squared nearest-neighbour distance) decide near-ties: 35 of 9,614 differ in 3D.
    assert len(ours ^ theirs) <= 0.01 * len(theirs)


def test_delaunay_empty_circumspheres():
    pts = np.random.default_rng(5).random((300, 3))
    simp, _ = delaunay(pts)
    p = pts[simp]
    a = 2 * (p[:, 1:] - p[:, :1])
    b = (p[:, 1:] ** 2).sum(-1) - (p[:, :1] ** 2).sum(-1)
    c = np.linalg.solve(a, b[..., None])[..., 0]
    r2 = ((p[:, 0] - c) ** 2).sum(-1)
    dist2 = ((pts[None] - c[:, None]) ** 2).sum(-1)
    # Regular for weights below 1e-3 nn^2 (scale-free, so in these units too): the power
    # distance of every point to every circumsphere is >= -2 * max weight.
    nn = np.sort(np.sqrt(((pts[None] - pts[:, None]) ** 2).sum(-1)), axis=1)[:, 1]
    assert np.all(dist2 - r2[:, None] >= -2e-3 * nn.max() ** 2 - 1e-12)
    assert np.mean(dist2 - r2[:, None] >= -1e-12) > 0.999


def test_neighbors_are_mutual_and_share_facets():
    pts = np.random.default_rng(6).random((500, 3))
    simp, nb = delaunay(pts)
    np.testing.assert_array_equal(nb, neighbors_from_simplices(simp))
    want = np.random.default_rng(7).random(simp.shape) < 0.8  # only some facets matched
    t, j = np.nonzero(nb >= 0)
    back = np.argmax(nb[nb[t, j]] == t[:, None], axis=1)  # the same facet from nb's side
    both = np.zeros_like(want)
    both[t, j] = want[t, j] & want[nb[t, j], back]
    np.testing.assert_array_equal(np.where(both, nb, -1), neighbors_from_simplices(simp, want))
    with pytest.raises(ValueError, match="3 or more"):
        neighbors_from_simplices(np.r_[simp, simp[:1]])
    t, j = np.nonzero(nb >= 0)
    for ti, ji in zip(t[:200], j[:200]):
        other = nb[ti, ji]
        assert ti in nb[other]
        assert set(np.delete(simp[ti], ji)) <= set(simp[other])


@pytest.mark.parametrize("jitter", [0.0, 1e-9, 1e-6, 1e-3])
def test_jittered_lattice(jitter):
    pts = grid((12, 12, 12)) + np.random.default_rng(0).random((12**3, 3)) * jitter
    simp, nb = delaunay(pts)
    det = orientations(pts[simp])
    assert det.min() > 1e-8 * np.median(det)
    # Hull slivers may be peeled: the volume is that of the hull within the jitter.
    assert abs(det.sum() / 6 - 11**3) < 11**2 * 6 * 2 * jitter + 1e-9


@pytest.mark.parametrize("d", [2, 3])
def test_kuhn_cells_tile_and_match_neighbors(d):
    shape = (5,) * d
    cells = grid((4,) * d).astype(int)
    ids, coords, nb_ids = kuhn(cells, shape)
    assert np.all(np.diff(ids) > 0)
    det = orientations(coords.astype(float))
    assert np.all(np.isclose(det, 1.0))  # positively ordered, volume 1/d! each
    flat = np.ravel_multi_index(np.moveaxis(coords, -1, 0), shape)
    np.testing.assert_array_equal(nb_ids, np.where(neighbors_from_simplices(flat) >= 0,
                                                   ids[neighbors_from_simplices(flat)], -1))


@pytest.mark.parametrize("d", [2, 3])
def test_kuhn_active_matches_kuhn(d):
    """The active simplices of some cells, their corners and their neighbours across
    facets with both labels: as ``kuhn`` gives them, filtered."""
    shape = (6, 5, 7)[:d]
    labels = (np.random.default_rng(d).random(shape) < 0.4).astype(np.int8)
    cell_shape = np.array(shape) - 1
    cells = np.flatnonzero(np.random.default_rng(0).random(np.prod(cell_shape)) < 0.7)
    ids, perm, corner, lab, nb, coords = kuhn_active(labels, cells)
    ref_ids, ref_coords, ref_nb = kuhn(np.argwhere(np.ones(cell_shape))[cells], shape)
    ref_pts = np.ravel_multi_index(np.moveaxis(ref_coords, -1, 0), shape)
    ref_lab = labels.ravel()[ref_pts]
    act = (ref_lab.min(1) == 0) & (ref_lab.max(1) == 1)
    np.testing.assert_array_equal(ids, ref_ids[act])
    np.testing.assert_array_equal(perm, ids % (6 if d == 3 else 2))  # id = d! cell + perm
    np.testing.assert_array_equal(lab, ref_lab[act])
    cube = np.indices((2,) * d).reshape(d, -1).T  # corner b of a cell, binary digits
    np.testing.assert_array_equal(coords[corner // 2**d] + cube[corner % 2**d],
                                  ref_coords[act])
    # Neighbours across the facets with both labels, as indices among the active ones.
    pos = np.searchsorted(ids, ref_nb[act])
    ref_local = np.where(np.isin(ref_nb[act], ids), pos, -1)
    lsum = lab.sum(1, keepdims=True) - lab
    both = (lsum > 0) & (lsum < d)
    np.testing.assert_array_equal(nb[both], ref_local[both])


@pytest.mark.parametrize("k", [3, 4])
def test_sorted_rows_are_lexicographic(k, monkeypatch):
    from dmtjax._util import threads as _threads
    rng = np.random.default_rng(k)
    rows = np.unique(np.sort(rng.integers(5, 40, (3000, k)), axis=1), axis=0)
    shuffled = rows[rng.permutation(len(rows))]
    np.testing.assert_array_equal(_sorted_rows(shuffled), rows)
    np.testing.assert_array_equal(_sorted_rows(shuffled, threads=False), rows)
    np.testing.assert_array_equal(_sorted_rows(1000 * shuffled), 1000 * rows)  # sparse
    assert _sorted_rows(rows[:0]).shape == (0, k)
    # Runs sorted on threads in pieces of 7 rows: runs straddle the pieces.
    monkeypatch.setattr(_threads, "ROWS", 7)
    monkeypatch.setattr(_threads, "PARALLEL", 1)
    np.testing.assert_array_equal(_sorted_rows(shuffled), rows)
