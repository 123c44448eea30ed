import itertools
import math

import numpy as np
import pytest
from helpers import ball, epi, grid, naive_kuhn_active, torus

import dmtjax
from dmtjax._extraction.tessellate import orientations


def check_closed_surface(mesh, points, labels, volume=None, chi=2, ncomp=1):
    assert dmtjax.is_closed(mesh)
    assert dmtjax.is_manifold(mesh)
    assert dmtjax.euler_characteristic(mesh) == chi
    assert dmtjax.components(mesh)[0] == ncomp
    assert dmtjax.point_inclusion(mesh, points, labels) == (0, 0)
    if volume is not None:
        # The dual surface sits between the inside and outside lattice points, so its
        # volume is within a cell layer of the ball's; 10% holds from 8^3 up.
        assert abs(dmtjax.signed_volume(mesh) / volume - 1) < 0.10


@pytest.mark.parametrize("n", [8, 32, 64])
def test_ball_volume(n):
    dens, radius = ball(n)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    labels = dmtjax.segment(dens.ravel(), 0.0)
    check_closed_surface(mesh, grid(dens.shape), labels, 4 / 3 * np.pi * radius**3)
    assert dmtjax.vertices_in_simplices(mesh).all()


def test_ball_scattered_points():
    pts = np.random.default_rng(0).random((20_000, 3))
    dens = 0.35 - np.linalg.norm(pts - 0.5, axis=1)
    mesh = dmtjax.extract(pts, dens, t_in=0.0)
    check_closed_surface(mesh, pts, dmtjax.segment(dens, 0.0), 4 / 3 * np.pi * 0.35**3)
    # Every corner maps back to an input point of the right label.
    np.testing.assert_array_equal(dmtjax.segment(dens, 0.0)[np.asarray(mesh.corners)],
                                  mesh.labels)
    np.testing.assert_allclose(pts[np.asarray(mesh.corners)], mesh.simplices)


def test_torus_and_two_balls():
    dens = torus(40)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    check_closed_surface(mesh, grid(dens.shape), dmtjax.segment(dens.ravel(), 0.0), chi=0)
    g = np.indices((30, 20, 20)).astype(float)
    r1 = np.sqrt((g[0] - 8) ** 2 + (g[1] - 10) ** 2 + (g[2] - 10) ** 2)
    r2 = np.sqrt((g[0] - 21) ** 2 + (g[1] - 10) ** 2 + (g[2] - 10) ** 2)
    dens = 5.5 - np.minimum(r1, r2)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    check_closed_surface(mesh, grid(dens.shape), dmtjax.segment(dens.ravel(), 0.0), chi=4,
                         ncomp=2)


def test_ball_cut_by_the_volume_edge_without_padding():
    dens, _ = ball(16, radius=0.4)
    cut = dens[:8]  # half the ball: inside points on the volume's face
    closed = dmtjax.extract_volume(cut, t_in=0.0)
    assert dmtjax.is_closed(closed) and dmtjax.euler_characteristic(closed) == 2
    open_ = dmtjax.extract_volume(cut, t_in=0.0, pad=False)
    assert not dmtjax.is_closed(open_)
    b = dmtjax.boundary_edges(open_)
    assert len(b) > 0 and b.shape[1] == 2
    # A hemisphere is a disc: V - E + F (open rings closed by their boundary edge) = 1.
    assert dmtjax.euler_characteristic(open_) == 1
    # Every open ring's vertices touch the cut face (index 7 on axis 0).
    cut_face = np.isclose(np.asarray(open_.simplices)[..., 0], 7).any(axis=1)
    assert cut_face[b].all()
    with pytest.raises(ValueError, match="open"):
        dmtjax.point_inclusion(open_, grid(cut.shape), dmtjax.segment(cut.ravel(), 0.0))


def test_disk_and_annulus_2d():
    dens, radius = ball(40, d=2)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    lines = mesh.polylines()
    assert len(lines) == 1 and lines[0][0] == lines[0][-1]
    labels = dmtjax.segment(dens.ravel(), 0.0)
    assert dmtjax.point_inclusion(mesh, grid(dens.shape), labels) == (0, 0)
    area = dmtjax.signed_volume(mesh)
    assert abs(area / (np.pi * radius**2) - 1) < 0.05  # positive: counter-clockwise
    ring = np.minimum(dens, 0.5 - dens)  # inside where 0 <= dens <= 0.5
    ann = dmtjax.extract_volume(ring, t_in=0.0)
    lines = ann.polylines()
    assert len(lines) == 2 and all(line[0] == line[-1] for line in lines)
    assert dmtjax.point_inclusion(ann, grid(ring.shape), dmtjax.segment(ring.ravel(), 0.0)) \
        == (0, 0)
    # Inner curve is clockwise (negative area), outer counter-clockwise.
    x = np.asarray(ann.positions)
    areas = sorted(
        np.sum(x[line[:-1], 0] * x[line[1:], 1] - x[line[1:], 0] * x[line[:-1], 1]) / 2
        for line in lines
    )
    assert areas[0] < 0 < areas[1]


@pytest.mark.parametrize("d", [2, 3])
def test_vertex_count_matches_brute_force(d):
    dens, _ = ball(7 if d == 3 else 15, d=d)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    labels = np.pad(dmtjax.segment(dens, 0.0), 1)  # the outside padding layer
    assert mesh.n_vertices == naive_kuhn_active(labels)
    # Vertices start at their simplex's centroid; corners map back to the input.
    np.testing.assert_allclose(mesh.positions, np.asarray(mesh.simplices).mean(axis=1))
    c = np.asarray(mesh.corners)
    assert np.all(np.asarray(mesh.labels)[c >= 0] == dmtjax.segment(dens, 0.0).ravel()[c[c >= 0]])


@pytest.mark.parametrize("pad", [True, False])
def test_kuhn_ring_tables_match_corner_matching(pad):
    """extract_volume's rings (from Kuhn tables) equal the generic rings of build (from
    matching corners) of the same simplices, open rings at the volume's edge included."""
    from dmtjax._extraction.dual import build

    dens = np.random.default_rng(1).random((9, 8, 10)) - 0.5
    m = dmtjax.extract_volume(dens, t_in=0.0, pad=pad)
    pts = np.asarray(m.simplices) @ np.array([100**2, 100, 1]) + 10**5  # distinct ids
    g = build(m.simplices, pts.astype(np.int64), m.labels, m.densities, m.neighbors,
              m.simplex_ids, m.corners)
    for f in ("neighbors", "edges", "ring_offsets", "ring_vertices", "ring_next", "ring_edge",
              "ring_closed"):
        np.testing.assert_array_equal(getattr(g, f), getattr(m, f))
    assert pad == bool(np.all(m.ring_closed))


@pytest.mark.parametrize("d", [2, 3])
def test_structured_and_delaunay_agree_on_the_lattice(d):
    dens, _ = ball(12 if d == 3 else 24, d=d)
    a = dmtjax.extract_volume(dens, t_in=0.0, pad=False)
    b = dmtjax.extract(grid(dens.shape), dens.ravel(), t_in=0.0)
    for f in (dmtjax.is_closed, dmtjax.euler_characteristic, lambda m: dmtjax.components(m)[0]):
        assert f(a) == f(b)
    if d == 2:
        assert len(a.polylines()) == len(b.polylines())
    assert np.sign(dmtjax.signed_volume(a)) == np.sign(dmtjax.signed_volume(b)) == 1


def test_unknown_band():
    dens, _ = ball(24)
    labels = dmtjax.segment(dens.ravel(), 0.05, -0.05)
    assert (labels < 0).sum() > 100
    mesh = dmtjax.extract_volume(dens, t_in=0.05, t_out=-0.05)
    c = np.asarray(mesh.corners)
    assert np.all(labels[c[c >= 0]] >= 0)  # unknown points are gone
    check_closed_surface(mesh, grid(dens.shape), labels)
    pts = np.random.default_rng(1).random((5000, 3))
    d = 0.35 - np.linalg.norm(pts - 0.5, axis=1)
    m = dmtjax.extract(pts, d, t_in=0.02, t_out=-0.02)
    lab = dmtjax.segment(d, 0.02, -0.02)
    assert np.all(lab[np.asarray(m.corners)] >= 0)
    check_closed_surface(m, pts, lab)


def test_t_max_makes_a_shell():
    dens, _ = ball(24)
    mesh = dmtjax.extract_volume(dens, t_in=0.0, t_max=0.5)  # the core is too dense
    check_closed_surface(mesh, grid(dens.shape), dmtjax.segment(dens.ravel(), 0.0, t_max=0.5),
                         chi=4, ncomp=2)


def test_given_simplices_match_the_delaunay_path():
    pts = np.random.default_rng(2).random((3000, 3))
    dens = 0.3 - np.linalg.norm(pts - 0.5, axis=1)
    ref = dmtjax.extract(pts, dens, t_in=0.0)
    from scipy.spatial import Delaunay

    given = dmtjax.extract(pts, dens, t_in=0.0, simplices=Delaunay(pts).simplices)
    assert dmtjax.euler_characteristic(given) == 2 and dmtjax.is_manifold(given)
    assert dmtjax.point_inclusion(given, pts, dmtjax.segment(dens, 0.0)) == (0, 0)
    assert abs(given.n_vertices - ref.n_vertices) <= 0.01 * ref.n_vertices


def test_empty_results():
    for dens in (np.ones((5, 5, 5)), np.zeros((5, 5, 5))):
        m = dmtjax.extract_volume(dens, t_in=0.5, pad=False)
        assert m.n_vertices == 0 and m.positions.shape == (0, 3) and dmtjax.is_closed(m)
        pts, tri = m.surface()
        assert pts.shape == (0, 3) and tri.shape == (0, 3)
    m = dmtjax.extract(np.random.default_rng(0).random((10, 2)), np.ones(10), t_in=0.5)
    assert m.n_vertices == 0 and m.polylines() == []


def test_spacing_and_origin():
    dens, radius = ball(16)
    m = dmtjax.extract_volume(dens, t_in=0.0, spacing=(0.5, 1.0, 2.0), origin=(1.0, 2.0, 3.0))
    ref = dmtjax.extract_volume(dens, t_in=0.0)
    np.testing.assert_allclose(m.positions, np.array([1.0, 2.0, 3.0]) + ref.positions * [0.5, 1, 2])
    assert abs(dmtjax.signed_volume(m) / dmtjax.signed_volume(ref) - 1.0) < 1e-12


@pytest.mark.parametrize("d", [2, 3])
def test_unknown_holes_match_the_global_tessellation(d):
    """Local hole filling equals the tessellation of all valid lattice points (compressed
    along the diagonal, where Kuhn is Delaunay), restricted to the active simplices."""
    from dmtjax._extraction.tessellate import delaunay, lattice_weights

    n = 9 if d == 3 else 16
    dens, _ = ball(n, d=d)
    rng = np.random.default_rng(0)
    dens = dens + 0.15 * rng.standard_normal(dens.shape)  # scattered unknowns
    t_in, t_out = 0.05, -0.05
    mesh = dmtjax.extract_volume(dens, t_in=t_in, t_out=t_out, pad=False)
    labels = dmtjax.segment(dens.ravel(), t_in, t_out)
    pts = grid(dens.shape)
    valid = np.flatnonzero(labels >= 0)
    diag = np.ones(d) / np.sqrt(d)
    p = pts[valid]
    simp, _ = delaunay(p - 0.2 * np.outer(p @ diag, diag), lattice_weights(valid))
    simp = valid[simp]
    lab = labels[simp]
    ref = simp[(lab.min(1) == 0) & (lab.max(1) == 1)]
    ours = np.asarray(mesh.corners)
    assert set(map(tuple, np.sort(ours, 1))) == set(map(tuple, np.sort(ref, 1)))


def test_real_scan_epi_brain():
    vol, zooms = epi()
    t_in, t_out = 300.0, 200.0  # EPI intensities: background ~0, brain 400-1100
    labels = dmtjax.segment(vol.ravel(), t_in, t_out)
    assert (labels < 0).sum() > 1000
    mesh = dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out, spacing=zooms)
    assert mesh.n_vertices > 50_000
    assert dmtjax.is_closed(mesh) and dmtjax.is_manifold(mesh)
    assert dmtjax.point_inclusion(mesh, grid(vol.shape) * zooms, labels) == (0, 0)


def _random_band(rng, shape):
    """A smooth random field with a band of unknowns around 0 and a box of them, which
    touch each other and the volume's border."""
    from scipy import ndimage

    f = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5)
    f /= f.std()
    f[tuple(slice(a, a + 5) for a in rng.integers(0, np.array(shape) - 4))] = 0
    return f


@pytest.mark.parametrize("d", [2, 3])
def test_hole_fill_equals_the_global_construction(d):
    """The fill from the unknown points' star equals the first, global construction (all
    valid corners of all hole cells at once), simplex for simplex; both pad settings, an
    unknown corner of the volume in every other trial."""
    from helpers import global_lattice_tessellation

    rng = np.random.default_rng(d)
    shape = (40, 37) if d == 2 else (14, 13, 12)
    for trial in range(4):
        f = _random_band(rng, shape)
        th = rng.uniform(0.05, 0.5)
        if trial % 2:
            f[(0,) * d] = 0
        for pad in (False, True):
            m = dmtjax.extract_volume(f, t_in=th, t_out=-th, pad=pad)
            labels = dmtjax.segment(f, th, -th)
            labels = np.pad(labels, 1) if pad else labels
            idx = np.rint(np.asarray(m.simplices)).astype(int) + pad  # lattice indices
            flat = np.ravel_multi_index(np.moveaxis(idx, -1, 0), labels.shape)
            ours = set(map(tuple, np.sort(flat, axis=1)))
            assert len(ours) == m.n_vertices > 100
            assert ours == global_lattice_tessellation(labels)


def _small_lattice_tessellation(d, pad, unknown_bits):
    """The Kuhn simplices without an unknown corner and the hole fill of a 2x2x2 volume or
    3x3 image (padded or not) with these unknown points: flat point indices."""
    from dmtjax._extraction.tessellate import hole_fill, kuhn

    n = 2 if d == 3 else 3
    shape = (n + 2 * pad,) * d
    unknown = np.zeros(shape, bool)
    unknown[(slice(pad, pad + n),) * d] = np.reshape(unknown_bits, (n,) * d)
    _, coords, _ = kuhn(np.argwhere(np.ones(np.array(shape) - 1)), shape)
    kuhn_s = np.ravel_multi_index(np.moveaxis(coords, -1, 0), shape)
    labels = np.where(unknown, -1, 0).astype(np.int8)
    return np.concatenate([kuhn_s[~unknown.ravel()[kuhn_s].any(1)], hole_fill(labels)]), \
        unknown


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("pad", [False, True])
def test_every_unknown_pattern_tessellates_exactly(d, pad):
    """Every pattern of unknown points on a 2x2x2 volume and a 3x3 image (which fixes the
    tessellation of all its labellings): the Kuhn simplices without an unknown corner and
    the hole fill form the regular triangulation of the valid points. Checked
    independently: every simplex has an orthosphere empty of the other valid points, and
    the volumes add up to the valid points' hull (scipy; 0 where they are flat)."""
    from scipy.spatial import ConvexHull

    from dmtjax._extraction.tessellate import _compressed, lattice_weights

    n = 2 if d == 3 else 3
    pts = grid((n + 2 * pad,) * d)
    z = _compressed(pts)
    w = lattice_weights(np.arange(len(pts)))
    for bits in itertools.product((False, True), repeat=n**d):
        s, unknown = _small_lattice_tessellation(d, pad, bits)
        valid = np.flatnonzero(~unknown.ravel())
        det = orientations(pts[s])
        assert np.all(np.abs(det) > 0.5)  # lattice simplices: d! volume >= 1
        full = len(valid) > d and np.linalg.matrix_rank(pts[valid] - pts[valid[0]]) == d
        hull = ConvexHull(pts[valid]).volume if full else 0.0
        assert np.isclose(np.abs(det).sum() / math.factorial(d), hull)
        zc, wc = z[s], w[s]
        a = 2 * (zc[:, 1:] - zc[:, :1])
        b = (zc[:, 1:] ** 2).sum(-1) - (zc[:, :1] ** 2).sum(-1) - wc[:, 1:] + wc[:, :1]
        c = np.linalg.solve(a, b[..., None])[..., 0]
        r2 = ((zc[:, 0] - c) ** 2).sum(-1) - wc[:, 0]
        power = ((z[valid][None] - c[:, None]) ** 2).sum(-1) - w[valid] - r2[:, None]
        corner = (s[:, :, None] == valid).any(1)
        assert np.all(power[~corner] > 1e-9)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("pad", [False, True])
def test_small_labellings_extract_their_active_simplices(d, pad):
    """About 500 labellings of a 2x2x2 volume and a 3x3 image by default, every one of them
    (52,488, ~100 s) in the long hypothesis profile (``--hypothesis-profile=long`` or
    ``DMTJAX_HYPOTHESIS=long``): extract_volume gives the active simplices of the
    tessellation above, as a valid mesh (pad=True: closed); unpadded, a ValueError where
    the valid points span no volume."""
    from hypothesis import settings

    n, step = (2, 13) if d == 3 else (3, 41)
    if settings().max_examples > 100:  # the long profile
        step = 1
    shape = (n + 2 * pad,) * d
    tess = {}
    for lab in itertools.islice(itertools.product((-1, 0, 1), repeat=n**d), 5, None, step):
        lab = np.reshape(lab, (n,) * d)  # labels -1, 0, 1 as densities 0, -1, 1
        dens = np.choose(lab + 1, [0.0, -1.0, 1.0])
        valid = np.argwhere(lab >= 0)
        if not pad and (len(valid) <= d or np.linalg.matrix_rank(valid - valid[0]) < d):
            with pytest.raises(ValueError, match="too few|collinear|coplanar"):
                dmtjax.extract_volume(dens, t_in=0.5, t_out=-0.5, pad=pad)
            continue
        m = dmtjax.extract_volume(dens, t_in=0.5, t_out=-0.5, pad=pad)
        bits = tuple(lab.ravel() < 0)
        s, _ = tess.setdefault(bits, _small_lattice_tessellation(d, pad, bits))
        padded = np.pad(lab, int(pad))
        ls = padded.ravel()[s]
        ref = set(map(tuple, np.sort(s[(ls.min(1) == 0) & (ls.max(1) == 1)], 1)))
        idx = np.rint(np.asarray(m.simplices)).astype(int) + pad
        ours = np.ravel_multi_index(np.moveaxis(idx, -1, 0), shape).reshape(-1, d + 1)
        assert set(map(tuple, np.sort(ours, 1))) == ref
        if pad:
            assert m.ring_closed.all()


def test_unknown_slice_on_the_unpadded_edge():
    """The issue's failing case, and a ball touching the volume's last slice, that slice
    unknown: the valid points are the volume without it, tessellated by Kuhn."""
    with pytest.raises(ValueError, match="coplanar"):  # the valid points are flat
        dmtjax.extract_volume(np.array([[[1.0, -1], [-1, -1]], [[0, 0], [0, 0]]]), t_in=0.5,
                              t_out=-0.5, pad=False)
    dens, _ = ball(12, radius=0.45)
    dens = dens[:9]
    assert (dens[-1] > 0).any()
    t_in, t_out = 0.0, -0.2
    dens[-1] = -0.1
    m = dmtjax.extract_volume(dens, t_in=t_in, t_out=t_out, pad=False)
    ref = dmtjax.extract_volume(dens[:-1], t_in=t_in, t_out=t_out, pad=False)
    assert set(map(tuple, np.sort(m.corners, 1))) == set(map(tuple, np.sort(ref.corners, 1)))
    assert m.n_vertices == ref.n_vertices > 0 and not dmtjax.is_closed(m)


@pytest.mark.parametrize("lab, msg", [
    ([[[1, 0], [0, -1]], [[-1, -1], [-1, -1]]], "too few points: 3 valid"),
    ([[[-1, -1], [0, 1]], [[0, 1], [-1, -1]]], "coplanar"),
    ([[-1, -1, -1], [0, 1, 0]], "collinear"),
])
def test_unknowns_that_leave_nothing_to_tessellate(lab, msg):
    """Issue #15's leftover: where unknown voxels leave too few or flat valid ones,
    extract_volume (unpadded) raises as extract does on the same lattice points."""
    dens = np.choose(np.array(lab) + 1, [0.0, -1.0, 1.0])  # labels -1, 0, 1
    for f in (lambda: dmtjax.extract_volume(dens, t_in=0.5, t_out=-0.5, pad=False),
              lambda: dmtjax.extract(grid(dens.shape), dens.ravel(), t_in=0.5, t_out=-0.5)):
        with pytest.raises(ValueError, match=msg):
            f()
    assert dmtjax.extract_volume(dens, t_in=0.5, t_out=-0.5).n_vertices > 0  # padded


def test_given_simplices_with_unknown_corners_leave_open_rings():
    """The fuzzing pass' minimal case: 6 tetrahedra about one edge, two non-adjacent ring
    points unknown, which cuts the edge's ring in two open ones."""
    th = np.arange(6) * np.pi / 3
    p = np.r_[[[0, 0, -1.0], [0, 0, 1.0]], np.c_[np.cos(th), np.sin(th), np.zeros(6)]]
    dens = np.array([1.0, -1, 0, -1, -1, 0, -1, -1])
    t = np.array([[0, 1, 2 + i, 2 + (i + 1) % 6] for i in range(6)])
    known = dmtjax.extract(p, np.where(dens == 0, -1, dens), t_in=0.5, t_out=-0.5, simplices=t)
    assert known.n_vertices == 6 and known.ring_closed.sum() == 1  # the edge's ring
    m = dmtjax.extract(p, dens, t_in=0.5, t_out=-0.5, simplices=t)
    np.testing.assert_array_equal(m.simplex_ids, [1, 4])  # those without ring points 2, 5
    assert not m.ring_closed.any() and not dmtjax.is_closed(m)
    ends = m.ring_edge[m.ring_offsets[:-1]]
    edge = np.asarray(m.corners)[m.ring_vertices[m.ring_offsets[:-1]][:, None], ends]
    assert (edge == [0, 1]).all(1).sum() == 2  # two open rings about edge 0-1
    from scipy.spatial import Delaunay

    for seed in range(5):  # random data: 26 of 40 seeds failed before
        rng = np.random.default_rng(seed)
        q = rng.random((300, 3))
        m = dmtjax.extract(q, rng.uniform(-1, 1, 300), t_in=0.3, t_out=-0.3,
                           simplices=Delaunay(q).simplices)
        assert m.n_vertices > 0 and not dmtjax.is_closed(m)


def test_far_origin_is_refused_not_flattened():
    dens, _ = ball(10)
    with pytest.raises(ValueError, match="origin"):
        dmtjax.extract_volume(dens, t_in=0.0, origin=1e16)
    with pytest.raises(ValueError, match="origin"):
        dmtjax.extract_volume(dens.astype(np.float32), t_in=0.0, origin=1e5)
    with pytest.raises(ValueError, match="translation"):
        dmtjax.extract_volume(dens, t_in=0.0, affine=np.r_[np.c_[np.eye(3), [1e16, 0, 0]],
                                                            [[0, 0, 0, 1]]])
    ref = dmtjax.extract_volume(dens, t_in=0.0)
    m = dmtjax.extract_volume(dens, t_in=0.0, origin=1e9)
    np.testing.assert_allclose(m.positions - 1e9, ref.positions, atol=1e-6)
    assert orientations(np.asarray(m.simplices) - 1e9).min() > 0.5


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_mesh_dtype_follows_the_input(dtype):
    dens, _ = ball(12)
    dens = dens.astype(dtype)
    pts = grid(dens.shape).astype(dtype)
    meshes = [dmtjax.extract_volume(dens, t_in=0.0), dmtjax.extract_volume(
        dens, t_in=0.05, t_out=-0.05), dmtjax.extract(pts, dens.ravel(), t_in=0.0),
        dmtjax.extract_volume(dens, t_in=0.0, affine=np.diag([2.0, -1, 1, 1])),
        dmtjax.extract_volume(dens, t_in=5.0)]  # the last one empty
    for m in meshes:
        for f in ("positions", "simplices", "densities"):
            assert getattr(m, f).dtype == dtype, f
    ref = dmtjax.extract_volume(dens.astype(np.float64), t_in=0.0)
    np.testing.assert_allclose(meshes[0].positions, ref.positions, rtol=1e-6)


@pytest.mark.parametrize("scale", [1e120, 1e-110])
def test_extreme_scales_give_the_same_mesh(scale):
    # Orientation tests in coordinates normalised by the points' extent: no overflow at
    # 1e120 and no "not a conforming simplicial complex" at 1e-110.
    rng = np.random.default_rng(0)
    p = rng.random((60, 3))
    d = 0.3 - np.linalg.norm(p - 0.5, axis=1)
    ref = dmtjax.extract(p, d, t_in=0.0)
    m = dmtjax.extract(p * scale, d, t_in=0.0)
    np.testing.assert_array_equal(m.simplex_ids, ref.simplex_ids)
    np.testing.assert_allclose(np.asarray(m.positions) / scale, ref.positions, rtol=1e-12)
    from scipy.spatial import Delaunay

    tets = Delaunay(p).simplices  # given simplices: the same check of their volumes
    given = dmtjax.extract(p * scale, d, t_in=0.0, simplices=tets)
    assert given.n_vertices == dmtjax.extract(p, d, t_in=0.0, simplices=tets).n_vertices
    assert dmtjax.point_inclusion(m, p * scale, dmtjax.segment(d, 0.0)) == (0, 0)
