import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ball, epi, grid

import dmtjax
from dmtjax._smoothing.neighbours import _two_colouring, colouring, step_fn, topology


def naive_jacobi(mesh, iterations, margin):
    """The thesis' loop written plainly: every vertex to its neighbours' centroid, then the
    closest point of its (shrunk) simplex."""
    nb = np.asarray(mesh.neighbors)
    s = np.asarray(mesh.simplices)
    x = np.asarray(mesh.positions).copy()
    for _ in range(iterations):
        c = np.array([x[nb[i][nb[i] >= 0]].mean(0) if (nb[i] >= 0).any() else x[i]
                      for i in range(len(x))])
        x = np.asarray(dmtjax.project(c, s, margin=margin))
    return x


def naive_gauss_seidel(mesh, iterations, margin):
    """Gauss-Seidel written plainly: colour class after colour class, each vertex of the
    class to the centroid of its neighbours' current positions, then into its simplex."""
    nb = np.asarray(mesh.neighbors)
    s = np.asarray(mesh.simplices)
    x = np.asarray(mesh.positions).copy()
    colour = colouring(mesh)
    for _ in range(iterations):
        for c in range(colour.max() + 1):
            rows = colour == c
            cen = np.array([x[nb[i][nb[i] >= 0]].mean(0) for i in range(len(x))])
            x[rows] = np.asarray(dmtjax.project(cen, s, margin=margin))[rows]
    return x


@pytest.fixture(scope="module")
def ball8():
    dens, _ = ball(8)
    return dens, dmtjax.extract_volume(dens, t_in=0.0)


def test_jacobi_matches_the_plain_loop(ball8):
    _, mesh = ball8
    res = dmtjax.relax(mesh, 5, record=())
    np.testing.assert_allclose(res.mesh.positions, naive_jacobi(mesh, 5, 1e-3), atol=1e-12)


@pytest.mark.parametrize("tess", ["structured", "delaunay"])
@pytest.mark.parametrize("schedule", ["jacobi", "gauss-seidel"])
@pytest.mark.parametrize("projection", ["exact", "thesis"])
def test_every_iterate_stays_in_its_simplex(tess, schedule, projection):
    dens, _ = ball(8)
    if tess == "structured":
        mesh = dmtjax.extract_volume(dens, t_in=0.0)
    else:
        mesh = dmtjax.extract(grid(dens.shape), dens.ravel(), t_in=0.0)
    topo = topology(mesh, schedule, projection, 1e-3, jnp.float64)
    step = jax.jit(step_fn(schedule, projection, 1.0))
    x = jnp.asarray(mesh.positions)
    for _ in range(30):
        x = step(x, topo)
        lam = np.asarray(dmtjax.barycentric(x, mesh.simplices))
        assert lam.min() >= -1e-9
    if projection == "exact":
        assert lam.min() >= 1e-3 - 1e-9  # the margin holds


def test_gauss_seidel_never_increases_energy(ball8):
    _, mesh = ball8
    e = np.asarray(dmtjax.relax(mesh, 60, schedule="gauss-seidel", margin=0.0,
                                record=("energy",), record_every=1).history["energy"])
    assert np.all(np.diff(e) <= 1e-12 * e[0])
    assert e[-1] < 0.6 * e[0]


@pytest.mark.parametrize("tess", ["structured", "delaunay"])
def test_colouring_is_proper(tess):
    dens, _ = ball(8)
    mesh = (dmtjax.extract_volume(dens, t_in=0.0) if tess == "structured" else
            dmtjax.extract(grid(dens.shape), dens.ravel(), t_in=0.0))
    c = colouring(mesh)
    e = np.asarray(mesh.edges)
    assert np.all(c[e[:, 0]] != c[e[:, 1]])
    # Kuhn meshes of a lattice have bipartite dual graphs: red-black; Delaunay's do not.
    assert (c.max() + 1 == 2) if tess == "structured" else (3 <= c.max() + 1 <= 5)


def test_two_colouring_of_cycles():
    def cycle(n):  # (n, 2) neighbour table of an n-cycle, with two isolated vertices
        i = np.arange(n)
        return np.r_[np.c_[(i - 1) % n, (i + 1) % n], [[n + 2, n + 2]] * 2]
    assert _two_colouring(cycle(5)) is None
    np.testing.assert_array_equal(_two_colouring(cycle(6)), [0, 1, 0, 1, 0, 1, 0, 0])


@pytest.mark.parametrize("tess, classes", [("structured", 2), ("delaunay", 3)])
def test_gauss_seidel_matches_the_plain_loop(tess, classes):
    # Red-black (a 3D lattice mesh) and the general sweep (a 2D Delaunay mesh with an odd
    # cycle; 2D compiles faster).
    if tess == "structured":
        mesh = dmtjax.extract_volume(ball(6)[0], t_in=0.0)
    else:
        dens, _ = ball(16, d=2)
        mesh = dmtjax.extract(grid(dens.shape), dens.ravel(), t_in=0.0)
    assert colouring(mesh).max() + 1 == classes
    res = dmtjax.relax(mesh, 4, schedule="gauss-seidel", record=())
    np.testing.assert_allclose(res.mesh.positions, naive_gauss_seidel(mesh, 4, 1e-3),
                               atol=1e-12)


def test_history_and_inclusion_after_100(ball8):
    dens, mesh = ball8
    res = dmtjax.relax(mesh, 100)
    h = {k: np.asarray(v) for k, v in res.history.items()}
    assert set(h) == {"step", "time", "vector", "energy", "objective", "residual", "gap",
                      "step_size"}
    np.testing.assert_array_equal(h["step"], np.arange(0, 101, 20))  # the default: every 20
    assert np.all(np.diff(h["time"]) >= 0) and h["time"][0] == 0
    assert h["vector"][-1] < h["vector"][0] and h["energy"][-1] < h["energy"][0]
    np.testing.assert_allclose(h["energy"][-1], dmtjax.criteria.energy(res.mesh.positions, mesh))
    labels = dmtjax.segment(dens.ravel(), 0.0)
    assert dmtjax.point_inclusion(res.mesh, grid(dens.shape), labels) == (0, 0)
    assert dmtjax.vertices_in_simplices(res.mesh, 1e-9).all()
    assert res.mesh.positions.dtype == np.float64


def test_ball32_keeps_inclusion():
    dens, _ = ball(32)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    res = dmtjax.relax(mesh, 100, record=())
    labels = dmtjax.segment(dens.ravel(), 0.0)
    assert dmtjax.point_inclusion(res.mesh, grid(dens.shape), labels) == (0, 0)


def test_relaxation_factor(ball8):
    _, mesh = ball8
    a = dmtjax.relax(mesh, 1, relaxation=0.5, record=())
    x0 = np.asarray(mesh.positions)
    c = naive_jacobi(mesh, 1, 0.0)  # not the same point: omega = 1/2 moves half way first
    assert not np.allclose(a.mesh.positions, c)
    assert dmtjax.vertices_in_simplices(a.mesh).all()
    assert np.abs(np.asarray(a.mesh.positions) - x0).max() > 0


def test_2d_relax_keeps_inclusion():
    dens, _ = ball(24, d=2)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    res = dmtjax.relax(mesh, 50, record=("angle", "vector", "energy"))
    assert np.asarray(res.history["angle"])[-1] > np.asarray(res.history["angle"])[0]
    labels = dmtjax.segment(dens.ravel(), 0.0)
    assert dmtjax.point_inclusion(res.mesh, grid(dens.shape), labels) == (0, 0)


def test_history_is_that_of_optimize(ball8):
    """relax records the energy it descends as the objective, with the residual and the
    gap, by optimize's code: its history is that of optimize with the same solver."""
    _, mesh = ball8
    res = dmtjax.relax(mesh, 10, record=("vector",), record_every=5)
    opt = dmtjax.optimize(mesh, "energy", solver=dmtjax.solvers.Relax(schedule="jacobi"),
                          max_steps=10, tol=0.0, record=("vector",), record_every=5)
    assert res.history.keys() == opt.history.keys() >= {"objective", "residual", "gap"}
    for key in set(res.history) - {"time"}:
        np.testing.assert_allclose(res.history[key], opt.history[key], rtol=1e-12,
                                   err_msg=key)
    h = res.history
    np.testing.assert_array_equal(h["energy"], h["objective"])
    assert h["residual"][-1] < h["residual"][0] and h["gap"][-1] < h["gap"][0]


def test_dtype_follows_the_positions(ball8):
    _, mesh = ball8
    mesh32 = mesh.with_positions(np.asarray(mesh.positions, np.float32))
    res = dmtjax.relax(mesh32, 20, record=("energy",))
    assert res.mesh.positions.dtype == np.float32
    assert res.history["energy"].dtype == np.float32
    ref = dmtjax.relax(mesh, 20, record=())
    assert ref.mesh.positions.dtype == np.float64
    np.testing.assert_allclose(res.mesh.positions, ref.mesh.positions, atol=1e-4)
    opt = dmtjax.optimize(mesh32, "energy", solver="sor", max_steps=5, record=())
    assert opt.mesh.positions.dtype == np.float32 and opt.history["gap"].dtype == np.float32


def test_preparation_is_reused_and_progress_reported(ball8):
    _, mesh = ball8
    seen = []
    first = dmtjax.relax(mesh, 4, record=("energy",), record_every=2,
                         callback=lambda k, v: seen.append((k, v["energy"])))
    assert [k for k, _ in seen] == [0, 2, 4]
    np.testing.assert_allclose([e for _, e in seen], first.history["energy"], rtol=1e-6)
    # The result's mesh shares the arrays: the same preparation, not a new one.
    prep = dmtjax.prepare(first.mesh)
    # (On the CPU the run takes the host pass, whose tables are kept with the preparation.)
    assert prep._parts is dmtjax.prepare(mesh)._parts and prep._parts["host"] is not None
    again = dmtjax.relax(dmtjax.prepare(mesh), 4, record=())  # accepted as a mesh
    np.testing.assert_array_equal(again.mesh.positions, first.mesh.positions)
    assert dmtjax.prepare(mesh, margin=0.0)._parts is not prep._parts


@pytest.mark.parametrize(
    "kw, msg",
    [(dict(schedule="sor"), "schedule"), (dict(projection="clip"), "projection"),
     (dict(relaxation=1.5), "relaxation"), (dict(iterations=-1), "iterations"),
     (dict(record=("nope",)), "nope"), (dict(record=("data",)), "t_iso"),
     (dict(margin=0.5), "margin"), (dict(margin=-0.1), "margin"),
     (dict(margin=float("nan")), "margin"), (dict(record_every=0), "record_every"),
     (dict(schedule="gauss-seidel", relaxation=2.0), "relaxation")],
)
def test_bad_arguments(ball8, kw, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.relax(ball8[1], **kw)


@pytest.mark.parametrize("kw", [dict(schedule="jacobbi"), dict(relaxation=5.0),
                                dict(relaxation=0.0), dict(projection="closest")])
def test_solver_checks_its_fields(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        dmtjax.solvers.Relax(**kw)


def test_empty_mesh():
    mesh = dmtjax.extract_volume(np.zeros((4, 4, 4)), t_in=1.0)
    res = dmtjax.relax(mesh, 3, record_every=1)
    assert res.mesh.n_vertices == 0 and len(res.history["energy"]) == 4
    assert dmtjax.relax(mesh, 3).history["step"].tolist() == [0, 3]  # the default


def test_real_scan_after_relaxation():
    vol, zooms = epi()
    mesh = dmtjax.extract_volume(vol, t_in=300.0, t_out=200.0, spacing=zooms)
    res = dmtjax.relax(mesh, 100, record=("energy",))
    assert np.asarray(res.history["energy"])[-1] < np.asarray(res.history["energy"])[0]
    labels = dmtjax.segment(vol.ravel(), 300.0, 200.0)
    assert dmtjax.point_inclusion(res.mesh, grid(vol.shape) * zooms, labels) == (0, 0)


def test_the_cache_keeps_no_mesh_alive():
    import gc

    import dmtjax._smoothing.problem as problem

    mesh = dmtjax.extract_volume(ball(6)[0], t_in=0.0)
    res = dmtjax.relax(mesh, 2, record=())
    key = next(k for k, v in problem._cache.items() if v[0][0]() is mesh.simplices)
    del mesh, res
    gc.collect()
    assert key not in problem._cache
