"""The compiled regular triangulation of lattice points (the 3D hole fill) against Qhull's
lifted hull of the same points and weights (``_tessellate.delaunay``), as sets."""

import numpy as np
import pytest
from scipy import ndimage

import dmtjax
from dmtjax._extraction.fill import Triangulation, _exact_sign, insertion_order, regular_tetrahedra
from dmtjax._extraction.tessellate import (
    _compressed,
    delaunay,
    hole_fill,
    lattice_weights,
    orientations,
)


def _as_set(s):
    return set(map(tuple, np.sort(s, axis=1)))


@pytest.mark.parametrize("case", ["dense", "sparse", "shell", "full"])
def test_regular_tetrahedra_equal_qhull(case):
    """Lattice subsets, tie-ridden (the full lattice: every cell's 8 corners co-spherical)
    or not, in the lattice order and in the insertion order."""
    rng = np.random.default_rng(7)
    g = np.indices((14, 15, 13))
    r = np.sqrt(((g - 6.5) ** 2).sum(0))
    mask = {"dense": rng.random(r.shape) < 0.9, "sparse": rng.random(r.shape) < 0.15,
            "shell": (r > 4) & (r < 6.2), "full": np.ones(r.shape, bool)}[case]
    pts = np.argwhere(mask).astype(np.int16)  # the dtype the hole fill passes
    w = lattice_weights(np.ravel_multi_index(pts.T, mask.shape))
    ref, _ = delaunay(_compressed(pts.astype(float)), w, strict=False)
    ours = regular_tetrahedra(pts, w)
    assert orientations(pts[ours].astype(float)).min() > 0.5  # positive, never flat
    assert _as_set(ours) == _as_set(ref)
    order = insertion_order(pts)
    assert _as_set(order[regular_tetrahedra(pts[order], w[order])]) == _as_set(ref)


def test_exact_sign_of_sums_that_cancel():
    from fractions import Fraction

    for terms in ([1e20, 1.0, -1e20], [1e-30, -1e20, 3.0, 1e20, -3.0], [0.1, 0.2, -0.3],
                  [2.0, -1.0, -1.0], [-1e-300, 1e300, -1e300]):
        scratch = np.r_[terms, np.zeros(len(terms))]
        assert _exact_sign(scratch, len(terms)) == np.sign(sum(map(Fraction, terms)))


def test_cached_power_test_is_the_exact_one():
    """The power test from a tetrahedron's cached form (its float filter) has the sign of
    the exact test's, 0 included (a tetrahedron's corners), on the triangulation of half
    the points against all of them."""
    from dmtjax._extraction.fill import _power, _power_cached

    rng = np.random.default_rng(2)
    pts = np.argwhere(rng.random((8, 9, 7)) < 0.5).astype(np.int16)
    w = lattice_weights(np.ravel_multi_index(pts.T, (8, 9, 7)))
    tri = Triangulation(pts[::2], w[::2])
    pts, w = np.r_[pts[::2], pts[1::2]], np.r_[w[::2], w[1::2]]
    V, s = tri._T[:, :4], np.zeros(24)
    live = np.flatnonzero((V[:tri._counts[0], 0] >= 0) & (tri._H[:tri._counts[0], 0] > 0))
    signs = set()
    for t in rng.choice(live, 40, replace=False):
        for e in range(len(pts)):
            exact = _power(pts, w, V, t, e, s)
            signs.add(exact)
            assert _power_cached(pts, w, V, tri._H, t, e, *map(int, pts[e]), w[e], s) == exact
    assert signs == {-1, 0, 1}


def _band(rng, shape):
    """A smooth random field, a box of zeros (unknown for every band) and a random band
    width: holes that touch each other and the volume's border."""
    f = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5)
    f /= f.std()
    f[tuple(slice(a, a + 5) for a in rng.integers(0, np.array(shape) - 4))] = 0
    return f, rng.uniform(0.05, 0.5)


@pytest.mark.parametrize("pad", [False, True])
def test_hole_fill_equals_the_qhull_construction(pad):
    rng = np.random.default_rng(11)
    for trial in range(5):
        f, th = _band(rng, (14, 13, 12))
        if trial == 4:  # a large hole: a whole region unknown
            f[2:11, 1:12, :] = 0
        labels = dmtjax.segment(f, th, -th)
        labels = np.pad(labels, 1) if pad else labels
        ours = hole_fill(labels)
        assert len(ours) > 100
        np.testing.assert_array_equal(ours, hole_fill(labels, qhull=True))


def test_triangulation_takes_more_points():
    """Points inserted in two batches give the triangulation of all of them."""
    rng = np.random.default_rng(3)
    pts = np.argwhere(rng.random((9, 10, 8)) < 0.4).astype(np.int16)
    w = lattice_weights(np.ravel_multi_index(pts.T, (9, 10, 8)))
    first = pts[:, 0] < 5
    tri = Triangulation(pts[first], w[first])
    tri.insert(pts[~first], w[~first])
    both = np.r_[np.flatnonzero(first), np.flatnonzero(~first)]
    assert _as_set(both[tri.tetrahedra()]) == _as_set(regular_tetrahedra(pts, w))


def test_block_fill_equals_the_global_construction(monkeypatch):
    """The fill from certified blocks equals the single global triangulation's, on blocks
    small enough that their borders cut the holes and the boxes grow (counted), holes that
    touch each other and the volume's border, and one hole larger than the blocks."""
    import dmtjax._extraction.tessellate as tess

    grown = []
    insert = Triangulation.insert
    monkeypatch.setattr(Triangulation, "insert",
                        lambda self, p, w: (grown.append(len(p)), insert(self, p, w)))
    rng = np.random.default_rng(5)
    for trial in range(3):
        f, th = _band(rng, (18, 17, 16))
        if trial == 2:
            f[2:14, 3:13, 1:15] = 0
        labels = np.pad(dmtjax.segment(f, th, -th), 1)
        ref = hole_fill(labels, _block=0)
        lab = labels.ravel()[ref]
        active = ref[(lab.min(axis=1) == 0) & (lab.max(axis=1) == 1)]
        for block, margin, only_active in ((4, 1, False), (7, 2, False), (7, 2, True)):
            ours = tess._block_fill(labels, block, margin, only_active)
            if trial < 2 or ours is not None:  # the large hole may fall back on the global
                np.testing.assert_array_equal(tess._sorted_rows(ours),
                                              active if only_active else ref)
                assert 0 < len(active) < len(ref)
    assert len(grown) > 10
