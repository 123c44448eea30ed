"""Criteria and energies on tiny hand-built dual meshes: hand values, finite differences,
degenerate input, composition, dtypes."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmtjax import criteria
from dmtjax._mesh import DualMesh

# --------------------------------------------------------------------------------------
# Hand-built meshes


def make_mesh(positions, edges, rings=(), closed=(), simplices=None, labels=None, densities=None):
    """A DualMesh with the given graph and rings; unused fields get plausible arrays."""
    x = np.asarray(positions, float)
    n, d = x.shape
    e = np.sort(np.asarray(edges, np.int32).reshape(-1, 2), axis=1)
    e = e[np.lexsort((e[:, 1], e[:, 0]))]
    neighbors = -np.ones((n, d + 1), np.int32)
    fill = np.zeros(n, int)
    for i, j in e:
        neighbors[i, fill[i]], neighbors[j, fill[j]] = j, i
        fill[i] += 1
        fill[j] += 1
    if simplices is None:  # a small simplex around each vertex, centroid at the vertex
        base = np.vstack([np.zeros(d), np.eye(d)])
        simplices = x[:, None, :] + 0.1 * (base - base.mean(0))
    if labels is None:
        labels = np.zeros((n, d + 1), np.int8)
        labels[:, 0] = 1
    if densities is None:
        densities = np.asarray(labels, float)
    rings = [np.asarray(r, np.int32) for r in rings]
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rings])]).astype(np.int32)
    verts = np.concatenate(rings).astype(np.int32) if rings else np.zeros(0, np.int32)
    return DualMesh(
        positions=x,
        simplices=np.asarray(simplices, float),
        neighbors=neighbors,
        edges=e,
        labels=np.asarray(labels, np.int8),
        densities=np.asarray(densities, float),
        corners=-np.ones((n, d + 1), np.int64),
        simplex_ids=np.arange(n, dtype=np.int64),
        ring_offsets=offsets,
        ring_vertices=verts,
        ring_next=np.zeros(len(verts), np.int8),
        ring_edge=np.zeros((len(verts), 2), np.int8),
        ring_closed=np.asarray(closed, bool).reshape(len(rings)),
    )


def polygon(k, radius=1.0, phase=0.0):
    """2D closed curve: a regular k-gon, counter-clockwise."""
    t = 2 * np.pi * np.arange(k) / k + phase
    x = radius * np.stack([np.cos(t), np.sin(t)], 1)
    return make_mesh(x, [(i, (i + 1) % k) for i in range(k)], [np.arange(k)], [True])


def square(s):
    """The square of side s centred at 0, corners (s/2, s/2), (-s/2, s/2), ..."""
    return polygon(4, s / math.sqrt(2), math.pi / 4)


def polyline(x):
    """2D open curve through the points x."""
    k = len(x)
    return make_mesh(x, [(i, i + 1) for i in range(k - 1)], [np.arange(k)], [False])


def grid(k, h=1.0, height=None):
    """3D: a k x k grid of vertices in the plane z = 0 (or z = height(x, y)), with the
    (k-1)^2 square cells as closed rings, counter-clockwise seen from +z."""
    ix, iy = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    idx = ix * k + iy
    x = np.stack([h * ix.ravel(), h * iy.ravel(), np.zeros(k * k)], 1)
    if height is not None:
        x[:, 2] = height(x[:, 0], x[:, 1])
    edges = [(idx[a, b], idx[a + 1, b]) for a in range(k - 1) for b in range(k)]
    edges += [(idx[a, b], idx[a, b + 1]) for a in range(k) for b in range(k - 1)]
    rings = [
        [idx[a, b], idx[a + 1, b], idx[a + 1, b + 1], idx[a, b + 1]]
        for a in range(k - 1)
        for b in range(k - 1)
    ]
    return make_mesh(x, edges, rings, [True] * len(rings))


def cube():
    """3D closed surface: the unit-half-width cube, 6 squares oriented outwards."""
    x = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    edges = [(i, j) for i, j in itertools.combinations(range(8), 2) if np.sum(x[i] != x[j]) == 1]
    rings = []
    for axis, sign in itertools.product(range(3), [-1.0, 1.0]):
        face = np.flatnonzero(x[:, axis] == sign)
        normal = np.eye(3)[axis] * sign
        u = np.eye(3)[(axis + 1) % 3]
        v = np.cross(normal, u)
        ang = np.arctan2(x[face] @ v, x[face] @ u)
        rings.append(face[np.argsort(ang)])
    return make_mesh(x, edges, rings, [True] * 6)


def tetra_mesh(labels, densities):
    """3D, one vertex in the standard tetrahedron (no edges)."""
    corners = np.vstack([np.zeros(3), np.eye(3)])[None]
    return make_mesh(
        corners.mean(1), np.zeros((0, 2)), simplices=corners, labels=[labels], densities=[densities]
    )


ALL = ["angle", "vector", "energy", "area", "laplacian", "bending", "data"]
ALL_3D = [c for c in ALL if c != "angle"]


# Few distinct mesh shapes, so that few compilations are needed (each criterion is jitted,
# its compilations are cached by shape): 2D hexagon, square (4-gon), 5-point open curve; 3D
# cube, 4 x 4 grid. Gradients are only taken on the hexagon and the cube.
HEX = polygon(6, 2.0)
LINE = [[0, 0], [1, 0], [1, 1], [2, 1], [3, 1]]  # a 5-point polyline with two right angles


def fn(name):
    """Criterion as (x, mesh) -> scalar (data at t_iso = 0.3)."""
    return criteria.get(name, t_iso=0.3) if name == "data" else getattr(criteria, name)


def perturbed(mesh, scale=0.15, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(mesh.positions) + scale * rng.standard_normal(mesh.positions.shape)


def random_densities(mesh, seed=1):
    rng = np.random.default_rng(seed)
    n, c = mesh.labels.shape
    labels = (rng.random((n, c)) < 0.5).astype(np.int8)
    labels[:, 0], labels[:, 1] = 1, 0  # active
    dens = np.where(labels == 1, 0.6 + 0.4 * rng.random((n, c)), 0.4 * rng.random((n, c)))
    return labels, dens


# --------------------------------------------------------------------------------------
# The thesis' criteria: hand values


def test_square():
    m = square(2.0)
    x = m.positions
    np.testing.assert_allclose(x[0], [1, 1])
    assert float(criteria.angle(x, m)) == pytest.approx(90.0)
    assert float(criteria.vector(x, m)) == pytest.approx(math.sqrt(2) / 2)  # |(1,1)/2|
    assert float(criteria.energy(x, m)) == pytest.approx(4 * 2.0**2)
    assert float(criteria.area(x, m)) == pytest.approx(4 * 2.0)
    # each corner's neighbours average to the centre: 4 * |(1, 1)|^2
    assert float(criteria.laplacian(x, m)) == pytest.approx(8.0)


@pytest.mark.parametrize("k", [4, 6])
def test_regular_polygon(k):
    r = 2.0
    m = polygon(k, r)
    x = m.positions
    assert float(criteria.angle(x, m)) == pytest.approx(180 - 360 / k)
    # mean of two unit vectors at interior angle pi - 2pi/k: cos(pi/2 - pi/k)
    assert float(criteria.vector(x, m)) == pytest.approx(math.sin(math.pi / k))
    side = 2 * r * math.sin(math.pi / k)
    assert float(criteria.energy(x, m)) == pytest.approx(k * side**2)
    assert float(criteria.area(x, m)) == pytest.approx(k * side)
    # each vertex minus its neighbours' mean: r (1 - cos(2 pi / k)) radially
    lap = r * (1 - math.cos(2 * math.pi / k))
    assert float(criteria.laplacian(x, m)) == pytest.approx(k * lap**2)
    # the turning angle is 2 pi / k at every vertex
    assert float(criteria.bending(x, m)) == pytest.approx(k * (2 * math.pi / k) ** 2)


def test_straight_curve_is_smooth():
    t = np.array([0, 0.5, 1.5, 1.75, 3])
    m = polyline(np.stack([t, 0.5 * t], 1))
    x = m.positions
    assert float(criteria.angle(x, m)) == pytest.approx(3 * 180 / 5)
    assert float(criteria.vector(x, m)) == pytest.approx(0.0, abs=1e-15)
    assert float(criteria.bending(x, m)) == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("name", ["angle", "vector", "bending"])
def test_straight_vertex_gradient_is_finite(name):
    # arccos and |v - v'| are not differentiable at a straight vertex: guarded
    x = np.asarray(HEX.positions).copy()
    x[1] = (x[0] + x[2]) / 2  # vertex 1 is straight
    v, g = jax.value_and_grad(getattr(criteria, name))(jnp.asarray(x), HEX)
    assert np.isfinite(float(v)) and np.all(np.isfinite(np.asarray(g)))


def test_open_curve_normalisation():
    # 5 vertices; the 2 ends have one edge: they count in |V| but contribute nothing.
    # Vertices 1 and 2 are right angles, vertex 3 is straight.
    m = polyline(LINE)
    x = m.positions
    assert float(criteria.angle(x, m)) == pytest.approx((90 + 90 + 180) / 5)
    assert float(criteria.vector(x, m)) == pytest.approx(2 * (math.sqrt(2) / 2) / 5)
    assert float(criteria.energy(x, m)) == pytest.approx(4.0)
    assert float(criteria.area(x, m)) == pytest.approx(4.0)
    # ends: |x0 - x1|^2 = |x4 - x3|^2 = 1; vertices 1, 2: |(1/2, -1/2)|^2; vertex 3: 0
    assert float(criteria.laplacian(x, m)) == pytest.approx(1 + 1 + 0.5 + 0.5)
    assert float(criteria.bending(x, m)) == pytest.approx(2 * (math.pi / 2) ** 2)


def test_isolated_vertices_count_in_V():
    x = np.array([[0, 0], [1, 0], [1, 1], [5, 5], [6, 6]], float)
    m = make_mesh(x, [(0, 1), (1, 2)])  # vertices 3, 4 have no edge
    assert float(criteria.angle(x, m)) == pytest.approx(90 / 5)
    assert float(criteria.vector(x, m)) == pytest.approx(math.sqrt(2) / 2 / 5)
    assert float(criteria.laplacian(x, m)) == pytest.approx(1 + 0.5 + 1)


def test_angle_is_2d_only():
    m = cube()
    with pytest.raises(ValueError, match="2D"):
        criteria.angle(m.positions, m)


def test_flat_patch_3d():
    k, h = 4, 0.5
    m = grid(k, h)
    x = m.positions
    # interior vertices (4 edges along +-x, +-y) give 0; only the boundary contributes:
    # 4 corners with 2 perpendicular edges, 8 side vertices with 3 edges (mean 1/3)
    expected = (4 * math.sqrt(2) / 2 + 8 * (1 / 3)) / (k * k)
    assert float(criteria.vector(x, m)) == pytest.approx(expected, rel=1e-12)
    assert float(criteria.area(x, m)) == pytest.approx(((k - 1) * h) ** 2)
    assert float(criteria.energy(x, m)) == pytest.approx(2 * k * (k - 1) * h**2)
    assert float(criteria.bending(x, m)) == pytest.approx(0.0, abs=1e-15)
    # moving the plane rigidly changes none of these
    rot = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    y = x @ rot.T + np.array([1.0, -2.0, 0.5])
    assert float(criteria.vector(y, m)) == pytest.approx(expected, rel=1e-9)
    assert float(criteria.area(y, m)) == pytest.approx(((k - 1) * h) ** 2)
    assert float(criteria.bending(y, m)) == pytest.approx(0.0, abs=1e-12)


def test_area_3d_polygons():
    x = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    edges = [(0, 1), (1, 2), (2, 3), (0, 3)]
    closed = make_mesh(x, edges, [[0, 1, 2, 3]], [True])
    assert float(criteria.area(x, closed)) == pytest.approx(1.0)
    # open ring: fan from the vertex mean without the closing triangle (3 of 4 quarters)
    open_ = make_mesh(x, edges, [[0, 1, 2, 3]], [False])
    assert float(criteria.area(x, open_)) == pytest.approx(0.75)
    m = cube()
    assert float(criteria.area(m.positions, m)) == pytest.approx(6 * 4.0)


def test_energy_laplacian_vector_hand_values_3d():
    m = cube()
    x = m.positions
    assert float(criteria.energy(x, m)) == pytest.approx(12 * 4.0)
    # each corner's 3 neighbours average to corner / 3: 8 * |2/3 corner|^2
    assert float(criteria.laplacian(x, m)) == pytest.approx(8 * 4 / 9 * 3)
    # at a cube corner: |mean of 3 orthogonal unit vectors| = 1 / sqrt(3)
    assert float(criteria.vector(x, m)) == pytest.approx(1 / math.sqrt(3))


# --------------------------------------------------------------------------------------
# Bending


def test_bending_zero_flat_positive_bent():
    flat = grid(4)
    assert float(criteria.bending(flat.positions, flat)) == pytest.approx(0, abs=1e-15)
    bent = grid(4, height=lambda x, y: 0.3 * x**2)
    assert float(criteria.bending(bent.positions, bent)) > 1e-2
    # cube: 12 edges between perpendicular faces, |n_p - n_q|^2 = 2
    m = cube()
    assert float(criteria.bending(m.positions, m)) == pytest.approx(24.0)
    # fold the grid by a right angle along the line x = 1: the 3 edges on that line are
    # hinges between perpendicular squares, |n_p - n_q|^2 = 2 each
    x = flat.positions.copy()
    far = x[:, 0] > 1
    x[far, 2], x[far, 0] = x[far, 0] - 1, 1.0
    assert float(criteria.bending(x, flat)) == pytest.approx(3 * 2.0)
    assert float(criteria.area(x, flat)) == pytest.approx(9.0)


@pytest.mark.parametrize("mesh", [HEX, cube()], ids=["hexagon", "cube"])
def test_bending_does_not_shrink(mesh):
    """The membrane energy's descent direction points inwards at every vertex; bending's
    gradient vanishes on these symmetric shapes and never has a scaling component."""
    x = jnp.asarray(mesh.positions)
    g_energy = np.asarray(jax.grad(criteria.energy)(x, mesh))
    g_bend = np.asarray(jax.grad(criteria.bending)(x, mesh))
    assert np.all(np.sum(-g_energy * np.asarray(x), axis=1) < -1e-3)  # inwards
    np.testing.assert_allclose(g_bend, 0, atol=1e-12)
    # Euler: sum x . dE/dx = 0 for the scale-invariant bending, = 2 E for energy, anywhere
    y = jnp.asarray(perturbed(mesh, 0.1, seed=4))
    gb = jax.grad(criteria.bending)(y, mesh)
    ge = jax.grad(criteria.energy)(y, mesh)
    assert float(criteria.bending(y, mesh)) > 0.1
    assert float(jnp.sum(y * gb)) == pytest.approx(0, abs=1e-11)
    np.testing.assert_allclose(jnp.sum(gb, 0), 0, atol=1e-11)  # translation invariance
    assert float(jnp.sum(y * ge)) == pytest.approx(2 * float(criteria.energy(y, mesh)))
    # so a descent step of bending keeps the size to first order, while energy shrinks it
    size = lambda z: float(jnp.sum((z - z.mean(0)) ** 2))  # noqa: E731
    step = 1e-4
    assert size(y - step * gb) == pytest.approx(size(y), rel=1e-6)
    assert size(y - step * ge) < size(y) * (1 - 1e-4)


# --------------------------------------------------------------------------------------
# Data term


def test_data_term_2d_hand_values():
    corners = np.array([[[0, 0], [1, 0], [0, 1]]], float)

    def one(labels, densities):
        return make_mesh(
            np.zeros((1, 2)), np.zeros((0, 2)), simplices=corners, labels=[labels],
            densities=[densities],
        )  # fmt: skip

    m = one([1, 0, 0], [1.0, 0.0, 0.5])
    # edge 0-1 crosses 0.5 at t = 0.5 -> (0.5, 0); edge 0-2 at t = 1 -> (0, 1)
    iso = criteria.iso_points(m, 0.5)
    np.testing.assert_allclose(iso, [[0.25, 0.5]])
    assert float(criteria.data(iso, m, 0.5)) == pytest.approx(0.0, abs=1e-15)
    assert float(criteria.data(np.zeros((1, 2)), m, 0.5)) == pytest.approx(0.25**2 + 0.5**2)
    # t_iso = 0.8: edge 0-1 at t = 0.2 -> (0.2, 0); edge 0-2 at t = 0.4 -> (0, 0.4)
    np.testing.assert_allclose(criteria.iso_points(m, 0.8), [[0.1, 0.2]])
    # clipped: t_iso = 2 is beyond both corners' densities: both points at corner 0
    np.testing.assert_allclose(criteria.iso_points(m, 2.0), [[0.0, 0.0]])
    # equal densities on the active edges: their midpoints (0.5, 0) and (0.5, 0.5)
    m2 = one([1, 0, 1], [0.5, 0.5, 0.5])
    np.testing.assert_allclose(criteria.iso_points(m2, 0.5), [[0.5, 0.25]])
    g = jax.grad(criteria.data, argnums=(0, 2))(jnp.zeros((1, 2)), m2, 0.5)
    assert np.all(np.isfinite(g[0])) and float(g[1]) == 0.0


def test_data_term_3d():
    # labels (1, 1, 0, 0): 4 active edges 0-2, 0-3, 1-2, 1-3
    m = tetra_mesh([1, 1, 0, 0], [1.0, 0.8, 0.0, 0.2])
    corners, rho = m.simplices[0], m.densities[0]
    t = 0.5
    pts = []
    for a, b in [(0, 2), (0, 3), (1, 2), (1, 3)]:
        s = np.clip((t - rho[a]) / (rho[b] - rho[a]), 0, 1)
        pts.append(corners[a] + s * (corners[b] - corners[a]))
    np.testing.assert_allclose(criteria.iso_points(m, t), [np.mean(pts, 0)])
    x = m.positions  # the centroid
    assert float(criteria.data(x, m, t)) == pytest.approx(np.sum((x - np.mean(pts, 0)) ** 2))
    # (the gradient w.r.t. t_iso is checked in test_composition)


# --------------------------------------------------------------------------------------
# Gradients vs central finite differences (float64)

# The hexagon and the cube, perturbed, with random labels and densities.
MESHES = {"hexagon": lambda: HEX, "cube": cube}


def _with_data(mesh, seed):
    """The same mesh with random (active) labels and densities."""
    labels, dens = random_densities(mesh, seed)
    return make_mesh(
        mesh.positions, mesh.edges, mesh.rings(), mesh.ring_closed, simplices=mesh.simplices,
        labels=labels, densities=dens,
    )  # fmt: skip


def _check_fd(f, x, h=1e-6):
    """Full gradient against central differences, one coordinate at a time."""
    x = np.asarray(x, float)
    g = np.asarray(jax.grad(f)(jnp.asarray(x)))
    fd = np.empty(x.size)
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = h
        e = e.reshape(x.shape)
        fd[k] = (float(f(x + e)) - float(f(x - e))) / (2 * h)
    scale = max(1.0, abs(float(f(x))))
    np.testing.assert_allclose(g.ravel(), fd, rtol=1e-6, atol=1e-8 * scale)


@pytest.mark.parametrize(
    "name,mesh_name",
    [(c, "hexagon") for c in ALL] + [(c, "cube") for c in ALL_3D],
)
def test_gradients_match_finite_differences(name, mesh_name):
    mesh = _with_data(MESHES[mesh_name](), seed=2)
    x = perturbed(mesh, 0.15, seed=5)
    f = fn(name)
    _check_fd(lambda y: f(y, mesh), x)


@pytest.mark.parametrize("name", ["area", "bending"])
def test_ring_gradients_match_finite_differences_at_open_rings(name):
    """A ball cut by the volume's edge: open rings, 14 of two vertices, whose fan triangle
    is identically zero; compiled, rounding left it a cross product of some 1e-17, and
    the gradient a unit normal of noise times the edge (0.16 off the differences)."""
    from helpers import ball

    import dmtjax

    mesh = dmtjax.extract_volume(ball(6)[0][:, :, :4], t_in=0.0, pad=False)
    assert (np.diff(mesh.ring_offsets) == 2).sum() > 0
    x = perturbed(mesh, 0.2, seed=3)
    _check_fd(jax.jit(lambda y: fn(name)(y, mesh)), x)


# --------------------------------------------------------------------------------------
# Degenerate input: coincident vertices, collapsed polygons


def _assert_finite(f, x):
    v, g = jax.value_and_grad(f)(jnp.asarray(x))
    assert np.isfinite(float(v))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("name", ALL)
def test_zero_length_edge_2d(name):
    m = _with_data(HEX, seed=3)
    x = np.asarray(m.positions).copy()
    x[2] = x[1]  # edge (1, 2) has length exactly 0
    _assert_finite(lambda y: fn(name)(y, m), x)
    x[0] = x[1]  # vertex 1 now has two zero-length edges
    _assert_finite(lambda y: fn(name)(y, m), x)
    x[:] = 1.0  # everything at one point
    _assert_finite(lambda y: fn(name)(y, m), x)


@pytest.mark.parametrize("name", ALL_3D)
def test_zero_length_edge_3d(name):
    m = _with_data(cube(), seed=3)
    x = np.asarray(m.positions).copy()
    x[1] = x[0]  # one edge of length 0
    _assert_finite(lambda y: fn(name)(y, m), x)
    x[[1, 2, 3]] = x[0]  # the face (0, 1, 3, 2) collapses to a point
    _assert_finite(lambda y: fn(name)(y, m), x)
    x[:] = 0.0  # everything at one point
    _assert_finite(lambda y: fn(name)(y, m), x)


def test_degenerate_conventions():
    m = square(2.0)  # corners (1,1), (-1,1), (-1,-1), (1,-1)
    x = np.asarray(m.positions).copy()
    x[1] = x[0]
    # vertices 0 and 1 have a zero-length edge: they count as straight (180) for angle and
    # have no turn for bending; vertex 2 now has a 45 degree angle, vertex 3 stays at 90
    assert float(criteria.angle(x, m)) == pytest.approx((180 + 180 + 45 + 90) / 4)
    turn = (math.pi - math.pi / 4) ** 2 + (math.pi / 2) ** 2
    assert float(criteria.bending(x, m)) == pytest.approx(turn)
    # vector: the zero edge adds the zero vector but counts in |E_v|, so 1/2 at 0 and 1
    v2, v3 = math.cos(math.pi / 8), math.sqrt(2) / 2  # |mean| = cos(angle / 2)
    assert float(criteria.vector(x, m)) == pytest.approx((0.5 + 0.5 + v2 + v3) / 4)


# --------------------------------------------------------------------------------------
# Composition and registry


def test_composition():
    m = _with_data(cube(), seed=1)
    x = jnp.asarray(perturbed(m, 0.1, seed=6))
    E = criteria.term("energy") + 0.1 * criteria.term("data", t_iso=0.5)
    assert isinstance(E, criteria.Energy)
    expected = criteria.energy(x, m) + 0.1 * criteria.data(x, m, 0.5)
    assert float(E(x, m)) == pytest.approx(float(expected), rel=1e-14)
    # grad w.r.t. the weight
    g_w = jax.grad(lambda w: (criteria.get("energy") + w * criteria.get("data", t_iso=0.5))(x, m))
    assert float(g_w(0.1)) == pytest.approx(float(criteria.data(x, m, 0.5)))
    # grad w.r.t. the whole Energy pytree: every weight and t_iso at once
    g_E = jax.grad(lambda e: e(x, m))(E)
    assert float(g_E.terms[0].weight) == pytest.approx(float(criteria.energy(x, m)))
    assert float(g_E.terms[1].weight) == pytest.approx(float(criteria.data(x, m, 0.5)))
    h = 1e-6
    fd_t = (criteria.data(x, m, 0.5 + h) - criteria.data(x, m, 0.5 - h)) / (2 * h)
    assert float(g_E.terms[1].kwargs["t_iso"]) == pytest.approx(0.1 * float(fd_t), rel=1e-6)
    # grad w.r.t. positions
    g_x = jax.grad(criteria.energy)(x, m) + 0.1 * jax.grad(criteria.data)(x, m, 0.5)
    np.testing.assert_allclose(jax.grad(E)(x, m), g_x)
    # other operators
    three = sum([criteria.get("area"), 2 * criteria.get("bending"), criteria.get("energy") / 4])
    assert float(three(x, m)) == pytest.approx(
        float(criteria.area(x, m) + 2 * criteria.bending(x, m) + criteria.energy(x, m) / 4)
    )
    diff = 3 * (criteria.get("energy") - criteria.get("laplacian")) * jnp.asarray(0.5)
    assert float(diff(x, m)) == pytest.approx(
        1.5 * float(criteria.energy(x, m) - criteria.laplacian(x, m))
    )
    assert float(criteria.Energy()(x, m)) == 0.0
    custom = criteria.term(lambda y, mesh, p: jnp.sum(y**p), weight=2.0, p=2)
    assert float(custom(x, m)) == pytest.approx(2 * float(jnp.sum(x**2)))


def test_registry():
    assert set(criteria.names()) == set(ALL)
    for name in ALL:
        assert isinstance(fn(name) if name == "data" else criteria.get(name), criteria.Term)
    with pytest.raises(ValueError, match="known: angle, vector"):
        criteria.get("curvature")
    with pytest.raises(TypeError, match="t_iso"):
        criteria.get("data")
    with pytest.raises(TypeError):
        criteria.get("energy", t_iso=0.5)


def test_parse_is_the_hand_built_sum():
    """Expressions against the criteria called directly, at random positions; a registered
    criterion parses, and gets the keyword arguments it takes."""
    from dmtjax._criteria import terms

    m = _with_data(cube(), seed=1)

    def shifted(x, mesh, t_iso):
        return jnp.sum((x - t_iso) ** 2)

    criteria.register("shifted", shifted)
    try:
        cases = {
            "energy": lambda x: criteria.energy(x, m),
            " energy + 0.1*data ": lambda x: criteria.energy(x, m)
            + 0.1 * criteria.data(x, m, 0.5),
            "-vector": lambda x: -criteria.vector(x, m),
            "area - 1e-3 * bending + -2*laplacian": lambda x: criteria.area(x, m)
            - 1e-3 * criteria.bending(x, m) - 2 * criteria.laplacian(x, m),
            "+.5*shifted-energy": lambda x: 0.5 * shifted(x, m, 0.5) - criteria.energy(x, m),
        }
        for seed, (text, expected) in enumerate(cases.items()):
            parsed = criteria.parse(text, t_iso=0.5)
            for x in (perturbed(m, 0.1, seed=10 + seed), perturbed(m, 0.3, seed=20 + seed)):
                x = jnp.asarray(x)
                assert float(parsed(x, m)) == pytest.approx(float(expected(x)), rel=1e-12)
        assert criteria.parse("energy", t_iso=0.5) == criteria.Term(criteria.energy, 1.0)
        assert criteria.parse_terms("2*energy - data") == [(2.0, "energy"), (-1.0, "data")]
        with pytest.raises(ValueError, match=r"'shifted' in 'energy\+shifted' needs t_iso"):
            criteria.parse("energy+shifted")
    finally:
        del terms._REGISTRY["shifted"]
    with pytest.raises(ValueError, match="unknown criterion 'shifted'"):
        criteria.parse("shifted", t_iso=0.5)


@pytest.mark.parametrize("text, message", [
    ("", "empty criterion expression"), ("energy+", "name at the end"),
    ("*energy", "name at '\\*'"), ("energy area", "'\\+' or '-' before 'area'"),
    ("0.1 energy", "'\\*' after the weight '0.1'"), ("nan*energy", "bad weight 'nan'"),
    ("1e999*energy", "bad weight '1e999'"), ("energy + curvature", "unknown criterion "
     "'curvature' in 'energy \\+ curvature'; known: angle"), ("energy/2", "unknown criterion"),
    ("energy,area", "unexpected ','"), ("--energy", "name at '-'"), (None, "is a string"),
    ("data", "'data' in 'data' needs t_iso")])
def test_parse_errors(text, message):
    with pytest.raises(ValueError, match=message):
        criteria.parse(text)


# --------------------------------------------------------------------------------------
# jit (mesh closed over or as an argument) and dtypes


def test_jit():
    m = _with_data(cube(), seed=2)
    x = jnp.asarray(perturbed(m, 0.1, seed=7))
    E = criteria.get("energy") + 0.5 * criteria.get("data", t_iso=0.4)
    eager = float(E(x, m))
    closed_over = jax.jit(lambda y: E(y, m))
    as_argument = jax.jit(jax.value_and_grad(lambda y, mesh, e: e(y, mesh)))
    assert float(closed_over(x)) == pytest.approx(eager, rel=1e-12)
    v, g = as_argument(x, m, E)
    assert float(v) == pytest.approx(eager, rel=1e-12)
    np.testing.assert_allclose(g, jax.grad(E)(x, m), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_float32_in_float32_out(dim):
    m = _with_data(HEX if dim == 2 else cube(), seed=2)
    x64 = perturbed(m, 0.1, seed=8)
    x = jnp.asarray(x64, jnp.float32)
    w64 = jnp.asarray(0.1, jnp.float64)
    for name in ALL if dim == 2 else ALL_3D:  # dtypes by tracing only (no compilation)
        v, g = jax.eval_shape(jax.value_and_grad(fn(name)), x, m)
        assert v.dtype == jnp.float32 and g.dtype == jnp.float32, name
        kwargs = {"t_iso": 0.3} if name == "data" else {}
        v = jax.eval_shape(criteria.term(name, weight=w64, **kwargs), x, m)
        assert v.dtype == jnp.float32, name
    v = jax.eval_shape(criteria.data, x, m, jnp.asarray(0.5, jnp.float64))
    assert v.dtype == jnp.float32
    # and one computed value
    v = criteria.bending(x, m)
    assert v.dtype == jnp.float32
    assert float(v) == pytest.approx(float(criteria.bending(jnp.asarray(x64), m)), rel=1e-5)


def test_float64_numpy_input_without_x64():
    # As a user calls them, with JAX's x64 off: NumPy float64 positions give float64
    # values (computed with x64 on for the call), and x64 is off again afterwards.
    m = _with_data(cube(), seed=2)
    x = np.asarray(perturbed(m, 0.1, seed=9), np.float64)
    a, b = np.asarray(m.edges).T
    ref = np.sum((x[a] - x[b]) ** 2)  # the energy criterion in plain NumPy
    with jax.enable_x64(False):
        v = criteria.energy(x, m)
        assert v.dtype == np.float64 and float(v) == pytest.approx(ref, rel=1e-14)
        assert criteria.vector(x, m).dtype == np.float64
        assert criteria.iso_points(m, 0.3).dtype == np.float64
        # and through get / term / their sums, whose weighting ran in float32 once
        for e, r in [(criteria.get("energy"), ref), (criteria.term("energy", 0.5), ref / 2),
                     (criteria.get("energy") + criteria.term("energy"), 2 * ref)]:
            v = e(x, m)
            assert v.dtype == np.float64 and float(v) == pytest.approx(r, rel=1e-14)
        assert jnp.zeros(1).dtype == jnp.float32


def test_bending_3d_matches_brute_force():
    # Plain loops over rings and their segments, rings paired by the dual edge they share;
    # on a cut ball (open rings at the volume's edge) with perturbed positions.
    from helpers import ball

    import dmtjax

    mesh = dmtjax.extract_volume(ball(10)[0][3:, :, 2:], t_in=0.0, pad=False)
    assert not mesh.ring_closed.all()
    x = np.asarray(mesh.positions) + 0.1 * np.random.default_rng(4).standard_normal(
        mesh.positions.shape)
    normals, rings_of = [], {}
    for r, ring in enumerate(mesh.rings()):
        v = x[ring]
        c = v.mean(axis=0)
        segments = list(zip(ring, np.roll(ring, -1)))
        if not mesh.ring_closed[r]:
            segments = segments[:-1]
        area = sum(np.cross(x[a] - c, x[b] - c) for a, b in segments) / 2
        # An open ring of two vertices has no area (the criterion's convention: no normal).
        normals.append(area / np.linalg.norm(area) if len(ring) >= 3 else np.zeros(3))
        for a, b in segments:
            rings_of.setdefault((min(a, b), max(a, b)), []).append(r)
    ref = sum(np.sum((normals[p[0]] - normals[p[1]]) ** 2)
              for p in rings_of.values() if len(p) == 2)
    assert max(len(p) for p in rings_of.values()) == 2
    assert float(criteria.bending(jnp.asarray(x), mesh)) == pytest.approx(ref, rel=1e-12)


def test_padding_changes_no_criterion():
    """Every criterion on a mesh padded to its size classes (dmtjax._smoothing.buckets) has the
    unpadded value (to the rounding of a longer sum) and gradient, and zero gradient at
    the padding vertices."""
    import dmtjax
    from dmtjax._smoothing import buckets as _bucket
    rng = np.random.default_rng(0)
    for d in (2, 3):
        pts = rng.random((30, d))
        mesh = dmtjax.extract(pts, rng.random(30), t_in=0.5)
        mesh = mesh.with_positions(np.asarray(mesh.simplices).mean(1)
                                   + 0.01 * rng.standard_normal((mesh.n_vertices, d)))
        source, _ = _bucket.layout(dmtjax.prepare(mesh)._host_projection(),
                                   mesh.n_vertices)
        padded = _bucket.padded_mesh(mesh, source)
        assert padded.n_vertices > mesh.n_vertices and (padded.simplex_ids < 0).any()
        n = mesh.n_vertices
        # Each criterion where padding could reach it: 2D code paths on edges, 3D on the
        # neighbour table, rings and simplices.
        names = ("angle", "bending", "area", "laplacian", "vector") if d == 2 else (
            "vector", "energy", "area", "laplacian", "bending", "data")
        terms = [criteria.get(name, **({"t_iso": 0.5} if name == "data" else {}))
                 for name in names]
        # One compilation for all (each value and its gradient, on both meshes), not one
        # per criterion and mesh.
        every = jax.jit(lambda x, m, xp, mp: [(jax.value_and_grad(t)(x, m),
                                               jax.value_and_grad(t)(xp, mp)) for t in terms])
        results = every(jnp.asarray(mesh.positions), mesh, jnp.asarray(padded.positions),
                        padded)
        for name, ((want, gw), (got, gp)) in zip(names, results):
            np.testing.assert_allclose(got, want, rtol=1e-13, err_msg=name)
            np.testing.assert_allclose(gp[:n], gw, rtol=1e-12, atol=1e-14, err_msg=name)
            np.testing.assert_array_equal(gp[n:], 0, err_msg=name)


def test_written_out_gradients_match_the_plain_formulas():
    """The criteria's gradients are written out (custom_jvp: gathers and segment sums,
    not autodiff's scatters); against JAX's autodiff of the plain formulas over the edge
    list and the rings (tests/helpers.py, the 3D bending's ring pairs by brute force): the
    value, the gradient and a Hessian-vector product (forward over reverse, which FISTA's
    first step and the implicit gradient take), on curves and surfaces with open and
    closed rings and vertices of every degree, perturbed off their centroids."""
    from helpers import REFERENCE_CRITERIA, ball

    import dmtjax

    rng = np.random.default_rng(3)
    g = np.indices((14, 14)).astype(float)
    wave = 1 - np.sqrt(((g - 6.5) ** 2).sum(0)) / 5 + 0.4 * np.sin(g[0] / 2)
    cases = [dmtjax.extract_volume(wave, t_in=0.0, pad=False),  # open and closed curves
             dmtjax.extract_volume(ball(6)[0][:, :, :4], t_in=0.0, pad=False)]  # open rings
    for mesh in cases:
        x = jnp.asarray(np.asarray(mesh.positions)
                        + 0.2 * rng.standard_normal(mesh.positions.shape))
        v = jnp.asarray(rng.standard_normal(x.shape))
        # 2D: the paths of their own (vector and laplacian share the 3D code).
        names = ("angle", "bending", "area") if mesh.dim == 2 else (
            "vector", "area", "bending", "laplacian")
        # One compilation a mesh: per criterion and formula the value, and the gradient
        # with the Hessian-vector product (the primal and tangent of a jvp of the gradient).
        # (The mesh a constant: the reference bending pairs its rings in NumPy.)
        every = jax.jit(lambda x, v, m=mesh: [[
            (f(x, m), *jax.jvp(lambda y, f=f: jax.grad(f)(y, m), (x,), (v,)))
            for f in (getattr(criteria, name), REFERENCE_CRITERIA[name])] for name in names])
        for name, ((val, grad, hvp), (want, gwant, hwant)) in zip(names, every(x, v)):
            assert abs(float(want)) > 0 and float(jnp.max(jnp.abs(gwant))) > 0, name
            np.testing.assert_allclose(val, want, rtol=1e-12, err_msg=name)
            scale = float(jnp.max(jnp.abs(gwant)))
            np.testing.assert_allclose(grad, gwant, rtol=1e-10, atol=1e-12 * scale,
                                       err_msg=name)
            np.testing.assert_allclose(hvp, hwant, rtol=1e-9,
                                       atol=1e-11 * float(jnp.max(jnp.abs(hwant))),
                                       err_msg=name)
