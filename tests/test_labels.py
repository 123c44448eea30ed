"""Label maps (issue 25): extract_labels, the label surfaces and label_inclusion."""

import itertools

import numpy as np
import pytest
from helpers import ball, torus

import dmtjax
from dmtjax._verification.surface import barycentric_np

# Every field but densities (a label map's are its label values).
FIELDS = ("positions", "simplices", "neighbors", "edges", "labels", "corners", "simplex_ids",
          "ring_offsets", "ring_vertices", "ring_next", "ring_edge", "ring_closed")


def _same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def _points(shape):
    return np.indices(shape).reshape(len(shape), -1).T.astype(float)


def test_binary_map_is_extract_volume():
    vol, _ = ball(14, 0.35)
    vol = vol + 0.1 * np.sin(np.indices(vol.shape)[0])
    mesh = dmtjax.extract_labels((vol >= 0).astype(np.int16), spacing=(1, 2, 0.5))
    _same(dmtjax.extract_volume(vol, t_in=0.0, spacing=(1, 2, 0.5)), mesh)
    assert mesh.n_rings and (mesh.ring_labels == [1, 0]).all()
    binary = (vol >= 0).astype(np.int16)  # as densities too: the same densities
    np.testing.assert_array_equal(dmtjax.extract_volume(binary, t_in=1).densities,
                                  dmtjax.extract_labels(binary).densities)
    # An unknown band: the label of segment's unknown points, and the same as a mask.
    seg = dmtjax.segment(vol, 0.2, -0.2)
    band = dmtjax.extract_volume(vol, t_in=0.2, t_out=-0.2)
    _same(band, dmtjax.extract_labels(seg, unknown=-1))
    _same(band, dmtjax.extract_labels(seg, unknown=seg < 0))
    disc, _ = ball(15, 0.3, d=2)
    _same(dmtjax.extract_volume(disc, t_in=0.0), dmtjax.extract_labels((disc >= 0) * 1))


def kuhn_chi(mask):
    """The Euler characteristic of the full subcomplex of the Kuhn triangulation that the
    lattice points of ``mask`` span: each k-simplex is a point p and a chain of axis sets
    S1 < ... < Sk, its corners p, p + 1_S1, ..., p + 1_Sk, counted at p."""
    d = mask.ndim
    sets = [s for s in itertools.product((0, 1), repeat=d) if any(s)]
    chi = 0
    for k in range(d + 1):
        for chain in itertools.permutations(sets, k):
            if not all(np.all(np.array(a) <= b) and a != b for a, b in zip(chain, chain[1:])):
                continue
            hit = mask.copy()
            for off in chain:
                shifted = np.zeros_like(mask)
                shifted[tuple(slice(0, n - o) for n, o in zip(mask.shape, off))] = \
                    mask[tuple(slice(o, None) for o in off)]
                hit &= shifted
            chi += (-1) ** k * int(hit.sum())
    return chi


def surface_chi(mesh, label):
    p, c = mesh.surface(labels=label)
    e = np.unique(np.sort(c[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    return len(np.unique(c)) - len(e) + len(c)


def _shapes():
    g = np.indices((18,) * 3).astype(float) - 8.5
    r = np.sqrt((g ** 2).sum(0))
    nested = np.where(r < 7, 1, 0) + np.where(r < 3.5, 1, 0)
    cubes = np.zeros((18,) * 3, np.int64)
    cubes[3:9, 3:12, 4:13], cubes[9:15, 5:14, 3:11] = 1, 2  # sharing a face
    angle = np.arctan2(g[1], g[0])
    junction = np.where(r < 7, 1 + np.digitize(angle, [-2, 0.5]), 0)  # three sectors
    ring = np.where(torus(24, 0.3, 0.14) >= 0, 3, 0)
    ring[torus(24, 0.3, 0.06) >= 0] = 5  # a thinner torus inside the tube
    return {"nested": (nested, {0: 2, 1: 4, 2: 2}), "cubes": (cubes, {0: 2, 1: 2, 2: 2}),
            "junction": (junction, {0: 2, 1: 2, 2: 2, 3: 2}),
            "torus": (ring, {0: 0, 3: 0, 5: 0})}


@pytest.mark.parametrize("name", ["nested", "cubes", "junction", "torus"])
def test_euler_characteristic_of_each_label(name):
    lab, expect = _shapes()[name]
    mesh = dmtjax.extract_labels(lab)
    assert set(np.unique(mesh.ring_labels)) == set(expect)
    for label, chi in expect.items():
        # The side away from the padding: the label's own, the rest's for the background.
        region = lab != 0 if label == 0 else lab == label
        assert surface_chi(mesh, label) == chi == 2 * kuhn_chi(region), label
    assert dmtjax.label_inclusion(mesh, _points(lab.shape), lab.ravel())[1] == 0
    if name == "junction":  # junctions: simplices of three labels (four at the line's ends)
        assert {len(set(row)) for row in mesh.labels.tolist()} == {2, 3, 4}


def test_network_and_label_surfaces():
    lab, _ = _shapes()["junction"]
    mesh = dmtjax.extract_labels(lab)
    pts, cells, pairs = mesh.surface(face_labels=True)
    assert (pairs[:, 0] > pairs[:, 1]).all()
    np.testing.assert_array_equal(pairs, mesh.surface(face_labels=True)[2])
    # Each wall once in the network, twice among the label surfaces (once per side).
    total = sum(len(mesh.surface(labels=k)[1]) for k in np.unique(lab))
    assert total == 2 * len(cells)
    p, c, own = mesh.surface(labels=2, face_labels=True)
    assert (own[:, 0] == 2).all() and np.isin(own[:, 1], [0, 1, 3]).all()
    assert dmtjax.signed_volume(mesh) != 0 and len(p) == len(np.unique(c))


def _fuzzed(seed, shape, k):
    """A random map of ``k`` labels (voxel by voxel: junctions everywhere) and a blotchy
    one (labels of smoothed noise)."""
    rng = np.random.default_rng(seed)
    noise = rng.random(shape)
    for ax in range(len(shape)):
        noise = noise + np.roll(noise, 1, ax)
    blotchy = np.digitize(noise, np.quantile(noise, np.linspace(0, 1, k + 1)[1:-1]))
    return rng.integers(0, k, shape) * 3 - 2, blotchy


@pytest.mark.parametrize("shape", [(7, 6, 8), (13, 11)])
def test_label_inclusion_after_extract_and_relax(shape):
    for seed in range(2):
        for lab in _fuzzed(seed, shape, 4):
            mesh = dmtjax.extract_labels(lab, spacing=0.3, background=-2)
            pts, labels = _points(shape) * 0.3, lab.ravel()
            assert dmtjax.label_inclusion(mesh, pts, labels) == \
                ({v: 0 for v in np.unique(lab).tolist()}, 0)
            smooth = dmtjax.relax(mesh, 15).mesh
            assert dmtjax.vertices_in_simplices(smooth).all()
            assert dmtjax.label_inclusion(smooth, pts, labels)[1] == 0
    # Every criterion runs on a label mesh; optimize keeps the labels too.
    for name in ("vector", "energy", "area", "laplacian", "bending"):
        assert np.isfinite(float(getattr(dmtjax.criteria, name)(mesh.positions, mesh)))
    smooth = dmtjax.optimize(mesh, "vector", max_steps=20).mesh
    assert dmtjax.vertices_in_simplices(smooth).all()
    assert dmtjax.label_inclusion(smooth, pts, labels)[1] == 0
    # The check can fail: vertices thrown out of their simplices, or labels swapped.
    rng = np.random.default_rng(0)
    thrown = mesh.with_positions(mesh.positions + rng.normal(0, 0.6, mesh.positions.shape))
    assert dmtjax.label_inclusion(thrown, pts, labels)[1] > 0
    swapped = np.where(labels == labels.max(), labels.min(), labels)
    assert dmtjax.label_inclusion(mesh, pts, swapped)[1] > 0


def test_unknown_label_and_flip():
    lab = _fuzzed(3, (9, 10), 3)[1]
    lab[3:6, 4:7] = 9  # unknown
    mesh = dmtjax.extract_labels(lab, unknown=9)
    assert 9 not in mesh.labels
    known = lab.ravel() != 9
    pts = _points(lab.shape)
    assert dmtjax.label_inclusion(mesh, pts[known], lab.ravel()[known])[1] == 0
    _same(mesh, dmtjax.extract_labels(lab, unknown=lab == 9))
    # A flip (det < 0) reverses every curve, junctions' included.
    a = np.array([[-1.0, 0, 4], [0, 2, 1], [0, 0, 1]])
    flipped = dmtjax.extract_labels(lab, unknown=9, affine=a)
    assert dmtjax.label_inclusion(flipped, pts[known] @ a[:2, :2].T + a[:2, 2],
                                  lab.ravel()[known])[1] == 0


def test_junction_vertices_average_all_their_neighbours():
    """The chosen behaviour: a junction vertex relaxes towards the mean of all its
    neighbours across active facets, whatever their labels, like any vertex."""
    lab, _ = _shapes()["junction"]
    mesh = dmtjax.extract_labels(lab)
    x = np.asarray(mesh.positions)
    step = np.asarray(dmtjax.relax(mesh, 1, record=()).mesh.positions)
    nb = np.asarray(mesh.neighbors)
    has = nb >= 0
    mean = np.where(has[..., None], x[np.maximum(nb, 0)], 0).sum(1) / has.sum(1)[:, None]
    inside = barycentric_np(mean, np.asarray(mesh.simplices)).min(axis=1) > 0.01
    junction = np.array([len(set(r)) >= 3 for r in mesh.labels.tolist()])
    assert (inside & junction).sum() > 10
    np.testing.assert_allclose(step[inside], mean[inside], atol=1e-12)


def test_one_label_and_invalid_input():
    mesh = dmtjax.extract_labels(np.zeros((4, 5), np.int8))
    assert mesh.n_vertices == 0 and mesh.ring_labels.shape == (0, 2)
    assert dmtjax.label_inclusion(mesh, _points((4, 5)), np.zeros(20, int)) == ({0: 0}, 0)
    lab = np.arange(24).reshape(2, 3, 4)
    for bad, kw in [(lab.astype(float), {}), (lab[0, 0], {}), (np.zeros((0, 3), int), {}),
                    (lab, {"unknown": 99}), (lab, {"unknown": 0}),
                    (lab, {"unknown": np.ones((2, 3), bool)}), (lab, {"background": 1.5}),
                    (lab.astype(np.uint8), {"background": -1}),
                    (lab, {"affine": np.eye(4), "spacing": 2})]:
        with pytest.raises(ValueError):
            dmtjax.extract_labels(bad, **kw)
    mesh = dmtjax.extract_labels(lab)
    with pytest.raises(ValueError, match="integers"):
        dmtjax.label_inclusion(mesh, _points(lab.shape), lab.ravel() + 0.5)


@pytest.mark.parametrize("d", [2, 3])
def test_scattered_points_with_labels(d):
    """extract(points, labels=...): the binary map is the densities' mesh; the walls of
    three labels inside a background shell keep every point on its side, extracted and
    relaxed."""
    rng = np.random.default_rng(d)
    pts = rng.random((2500 if d == 3 else 700, d))
    r = np.linalg.norm(pts - 0.5, axis=1)
    binary = dmtjax.extract(pts, 0.3 - r, t_in=0.0)
    as_labels = dmtjax.extract(pts, labels=(r <= 0.3).astype(np.int32))
    for f in ("positions", "simplices", "neighbors", "edges", "corners", "ring_vertices"):
        np.testing.assert_array_equal(np.asarray(getattr(as_labels, f)),
                                      np.asarray(getattr(binary, f)))
    lab = np.where(r > 0.42, 0, np.where(r < 0.2, 7, np.where(pts[:, 0] < 0.5, 2, 5)))
    lab = lab.astype(np.int16)
    mesh = dmtjax.extract(pts, labels=lab)
    assert mesh.labels.dtype == np.int16
    assert {tuple(p) for p in np.asarray(mesh.ring_labels)} == {(2, 0), (5, 0), (5, 2),
                                                               (7, 2), (7, 5)}
    assert dmtjax.label_inclusion(mesh, pts, lab)[1] == 0
    assert dmtjax.label_inclusion(dmtjax.relax(mesh, 10).mesh, pts, lab)[1] == 0


@pytest.mark.parametrize("kwargs, msg", [
    ({"labels": np.zeros(5, int), "t_in": 0.0}, "not both"),
    ({"labels": np.zeros(5)}, "integers"),
    ({}, "densities \\(with t_in\\) or labels"),
    ({"labels": np.zeros(4, int)}, "labels must have shape")])
def test_scattered_labels_refused(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.extract(np.random.default_rng(0).random((5, 3)), **kwargs)
