"""The CPU pass (dmtjax._smoothing.cpu) against the XLA path it replaces: the same positions bit for
bit on orthoschemes (Jacobi, Gauss-Seidel, damped or not, below and above the threads'
threshold), to rounding on general simplices (a band's filled holes) and for SOR's
estimated omega, the same records; 2D meshes lifted to the plane z = 0 likewise."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ball

import dmtjax
from dmtjax._smoothing import cpu as _host
from dmtjax._util import threads as _threads
from dmtjax._util.x64 import x64_for


def _runs(dtype, run, size=7, **band):
    """``run(prep, backend)`` (a list of results) forced on the host pass and on the XLA
    path, each checked to have run there; ``band``: ``t_out`` for a mesh with an unknown
    band."""
    mesh = dmtjax.extract_volume(ball(size)[0].astype(dtype), t_in=0.0, **band)
    out = []
    for backend in ("cpu", "xla"):
        with x64_for(mesh.positions):
            results = run(dmtjax.prepare(mesh), backend)
        assert {r.backend for r in results} == {backend}
        out.append(results)
    return out


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_relaxation_is_bit_identical(dtype):
    def run(prep, backend):  # "area": a criterion the host pass hands to JAX
        return [dmtjax.relax(prep, 13, schedule=s, record_every=5, backend=backend,
                             record=("vector", "energy", "area")[:3 if s == "jacobi" else 2])
                for s in ("jacobi", "gauss-seidel")]
    for a, b in zip(*_runs(dtype, run)):
        assert a.mesh.positions.dtype == dtype
        np.testing.assert_array_equal(a.mesh.positions, b.mesh.positions)
        np.testing.assert_array_equal(a.history["step"], [0, 5, 10, 13])
        assert a.history.keys() == b.history.keys()
        tol = 1e-13 if dtype == np.float64 else 1e-5  # float64 sums against dtype sums
        for k in set(a.history) - {"step", "time"}:
            assert a.history[k].dtype == dtype
            np.testing.assert_allclose(a.history[k], b.history[k], rtol=tol)


def test_sor_and_its_records_agree():
    def run(prep, backend):  # records after estimate steps (15, 25, 41)
        return [dmtjax.optimize(prep, "energy", solver="sor", max_steps=41, tol=0.0,
                                record_every=5, backend=backend)]
    (a,), (b,) = _runs(np.float64, run)
    assert a.steps == b.steps == 41
    # The quotient's sums run in another order, so omega differs in its last bits.
    np.testing.assert_allclose(a.mesh.positions, b.mesh.positions, atol=1e-12)
    np.testing.assert_allclose(a.history["step_size"], b.history["step_size"], rtol=1e-12)
    assert a.history["step_size"][-1] > 1.2  # over-relaxed: the estimate ran
    for k in ("objective", "energy", "vector"):
        np.testing.assert_allclose(a.history[k], b.history[k], rtol=1e-12)
    # The residual and the gap fall to rounding level: compare them on their scale.
    for k in ("residual", "gap"):
        h, r = np.asarray(a.history[k]), np.asarray(b.history[k])
        np.testing.assert_allclose(h, r, atol=1e-9 * np.abs(r).max())
        assert h[-1] < 1e-3 * h[0]


def test_the_pass_compiles_no_loop(monkeypatch):
    from test_optimize import _count_loop_traces

    count = _count_loop_traces(monkeypatch)
    mesh = dmtjax.extract_volume(ball(6)[0], t_in=0.0)
    seen = []
    res = dmtjax.relax(mesh, 7, record_every=3, callback=lambda k, v: seen.append(k))
    sor = dmtjax.optimize(mesh, "energy", solver="sor", max_steps=5, tol=0.0)
    assert count[0] == 0
    assert seen == [0, 3, 6, 7] and res.history["step"].tolist() == seen
    assert res.history["time"].dtype == jnp.float32 and res.history["step"].dtype == jnp.int32
    assert sor.steps == 5 and sor.stop == "max_steps"
    assert sor.history["energy"][-1] < sor.history["energy"][0]


def test_the_pass_applies_where_it_can():
    dens, _ = ball(6)
    assert dmtjax.prepare(dmtjax.extract_volume(dens, t_in=0.0)).host() is not None
    band = dmtjax.extract_volume(dens, t_in=0.1, t_out=-0.1)  # hole fills: not orthoschemes
    code = dmtjax.prepare(band).host().ortho[1]
    assert (code < 0).any() and (code >= 0).any()  # general rows among orthoschemes
    flat = dmtjax.prepare(dmtjax.extract_volume(ball(8, d=2)[0], t_in=0.0)).host()
    assert flat.dim == 2 and not flat.ortho[0][:, 2].any()  # 2D: lifted to z = 0
    res = dmtjax.relax(band, 3, record=())
    assert jnp.isfinite(res.mesh.positions).all()


def test_compact_rows_against_numpy_unique():
    """The orthoscheme rows split into v0, a row code and a table of distinct rows: the
    rows come back exactly, the table has NumPy's distinct rows, first appearances in
    order."""
    rng = np.random.default_rng(1)
    for n, m in [(1, 1), (50, 7), (5000, 3000)]:  # 3000: the hash table grows
        packed = rng.normal(size=(m, 18)).astype(np.float32)[rng.integers(0, m, n)]
        v0, code, table = _host._compact(packed)
        np.testing.assert_array_equal(np.c_[v0, table[code]], packed)
        u, first = np.unique(packed[:, 3:], axis=0, return_index=True)
        assert len(table) == len(u)
        np.testing.assert_array_equal(table, packed[np.sort(first), 3:])


def test_class_order_is_the_colours_stable_sort():
    mesh = dmtjax.extract_volume(ball(6)[0], t_in=0.0)
    t = dmtjax.prepare(mesh).host()
    c, colour, n = t.class_order(), np.asarray(t._colour()), mesh.n_vertices
    np.testing.assert_array_equal(c.order, np.argsort(colour, kind="stable"))
    np.testing.assert_array_equal(c.inverse[c.order], np.arange(n))
    np.testing.assert_array_equal(c.nb, np.r_[c.inverse, n][t.nb[c.order]])
    np.testing.assert_array_equal(c.bounds, np.r_[0, np.cumsum(np.bincount(colour))])
    assert len(c.ortho) == 4
    for a, b in zip(c.ortho, (t.ortho[0][c.order], t.ortho[1][c.order], *t.ortho[2:])):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c.inv_cnt, t.inv_cnt[c.order])


def test_vertices_cut_from_their_neighbours():
    """A vertex left with no neighbour stays, one with one or two moves to their centroid:
    on the host pass as on the XLA path, bit for bit (the pass adds a zero row for a
    missing neighbour instead of testing for one)."""
    import equinox as eqx

    mesh = dmtjax.extract_volume(ball(7)[0], t_in=0.0)
    nb = np.asarray(mesh.neighbors).copy()
    for i in (0, 40, 80):  # cut off: no neighbour left, and theirs lose one
        for j in nb[i][nb[i] >= 0]:
            nb[j][nb[j] == i] = -1
        nb[i] = -1
    count = (nb >= 0).sum(axis=1)
    assert (count == 0).sum() == 3 and 0 < (count == 2).sum()
    cut = eqx.tree_at(lambda m: m.neighbors, mesh, jnp.asarray(nb))
    out = [[dmtjax.relax(cut, 5, schedule=s, record=(), backend=b).mesh.positions
            for s in ("jacobi", "gauss-seidel")] for b in ("cpu", "xla")]
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a[count == 0], np.asarray(mesh.positions)[count == 0])


@pytest.fixture
def threaded(monkeypatch):
    """Every pass above the threads' threshold: small ranges, no row minimum, two cores at
    least; yields the count of calls that handed ranges to the pool."""
    calls = [0]
    pool = _threads.pool

    def counted(*a):
        calls[0] += 1
        return pool(*a)
    monkeypatch.setattr(_threads, "ROWS", 64)
    monkeypatch.setattr(_threads, "PARALLEL", 1)
    monkeypatch.setattr(_threads, "CPUS", max(_threads.CPUS, 2))
    monkeypatch.setattr(_threads, "pool", counted)
    return calls


def _relaxations(prep, backend, steps=9):
    return [dmtjax.relax(prep, steps, schedule=s, relaxation=r, record=(), backend=backend)
            for s in ("jacobi", "gauss-seidel") for r in (0.6, 1.0)]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("threads", [False, True])
def test_damped_relaxation_is_bit_identical(dtype, threads, request):
    """relaxation != 1 (and SOR's fixed omega): the damping contracted into fused
    multiply-adds as XLA:CPU does, on one thread and on the pool's (every pass in ranges
    of 64 rows)."""
    calls = request.getfixturevalue("threaded") if threads else None

    def run(prep, backend):  # and SOR with a fixed omega: the damped Gauss-Seidel step
        return _relaxations(prep, backend) + [dmtjax.optimize(
            prep, "energy", solver=dmtjax.solvers.SOR(relaxation=1.5), max_steps=9,
            tol=0.0, record=(), backend=backend)]
    for a, b in zip(*_runs(dtype, run)):
        np.testing.assert_array_equal(a.mesh.positions, b.mesh.positions)
    assert calls is None or calls[0] > 0


# float32, the users' dtype (float64 general rows: test_band_sor_agrees and the
# projection against the face enumeration below; each dtype is an XLA compilation).
@pytest.mark.parametrize("dtype", [np.float32])
def test_band_relaxation_agrees_to_rounding(dtype, threaded):
    """A band mesh (general simplices among orthoschemes) on the host pass, with the
    threads: after one Jacobi step every orthoscheme row is the XLA path's bit for bit
    and the general rows agree to rounding (XLA contracts their arithmetic as its fusion
    decides); after more steps (the differences spread through the neighbour sums) all
    rows agree to a few units in the last place."""
    def run(prep, backend):  # (few runs: each is a compilation of the XLA loop)
        return [dmtjax.relax(prep, 1, record=(), backend=backend),
                dmtjax.relax(prep, 12, relaxation=0.6, record=("energy", "vector"),
                             record_every=4, backend=backend),
                dmtjax.relax(prep, 12, schedule="gauss-seidel", relaxation=0.6, record=(),
                             backend=backend)]
    a, b = _runs(dtype, run, size=8, t_out=-0.1)
    code = dmtjax.prepare(a[0].mesh).host().ortho[1]
    assert (code < 0).sum() > 20 and (code >= 0).sum() > 20
    x, y = np.asarray(a[0].mesh.positions), np.asarray(b[0].mesh.positions)
    np.testing.assert_array_equal(x[code >= 0], y[code >= 0])
    ulps = 8 * np.finfo(dtype).eps * np.abs(y).max()
    for p, q in zip(a, b):
        assert p.mesh.positions.dtype == dtype
        np.testing.assert_allclose(p.mesh.positions, q.mesh.positions, rtol=0, atol=ulps)
    for k in ("energy", "vector"):
        np.testing.assert_allclose(a[1].history[k], b[1].history[k],
                                   rtol=1e-12 if dtype == np.float64 else 1e-5)
    assert threaded[0] > 0


@pytest.mark.parametrize("d", [3, 2])
def test_general_projection_against_the_face_enumeration(d):
    """The host pass' projection on a band mesh against dmtjax.project's exact closest
    point (every face's projection, the nearest feasible), an independent algorithm:
    points far outside, near, and inside their simplices; in 2D the triangles lifted to
    the plane z = 0 (``cpu._lifted``)."""
    mesh = dmtjax.extract_volume(ball(7)[0], t_in=0.0, t_out=-0.15) if d == 3 else \
        dmtjax.extract_volume(ball(20, d=2)[0], t_in=0.0, t_out=-0.2)
    tables = dmtjax.prepare(mesh, 0.01).host()
    s = np.asarray(mesh.simplices)
    rng = np.random.default_rng(3)
    g = s.mean(axis=1)
    for spread in (3.0, 0.5, 0.05):
        x = g + spread * rng.normal(size=g.shape)
        got = _host.project(tables, x)
        want = np.asarray(dmtjax.project(x, s, margin=0.01))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    general = tables.ortho[1] < 0
    assert general.sum() > 20 and tables.dim == d
    np.testing.assert_array_equal(_host.project(tables, g), g)  # centroids stay
    # Beyond each corner and each edge's midpoint, away from the centroid: the edge and
    # corner cases, where only the edges of facets with a negative coordinate are tried.
    ends = [s[:, a] for a in range(d + 1)] + [(s[:, a] + s[:, b]) / 2 for a in range(d + 1)
                                              for b in range(a + 1, d + 1)]
    on_edges = 0
    for e in ends:
        for far in (0.3, 2.0):
            x = e + far * (e - g) + 0.2 * rng.normal(size=g.shape)
            got = _host.project(tables, x)
            want = np.asarray(dmtjax.project(x, s, margin=0.01))
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
            lam = np.einsum("nij,nj->ni", np.linalg.inv(np.swapaxes(
                s[:, 1:] - s[:, :1], 1, 2)), want - s[:, 0])
            lam = np.column_stack([1 - lam.sum(axis=1), lam])
            on_edges += ((np.abs(lam - 0.01) < 1e-9).sum(axis=1) >= 2)[general].sum()
    # general rows whose closest point is on an edge or a corner (in 2D: a corner)
    assert on_edges > (100 if d == 3 else 20)


def test_band_sor_agrees(threaded):
    """optimize(solver="sor") on a band mesh on the host pass: its records (the gap's
    corners of general simplices included) and positions as the XLA path's, to rounding."""
    def run(prep, backend):
        return [dmtjax.optimize(prep, "energy", solver="sor", max_steps=30, tol=0.0,
                                record_every=5, backend=backend)]
    for a, b in zip(*_runs(np.float64, run, size=8, t_out=-0.1)):
        assert a.steps == b.steps == 30
        np.testing.assert_allclose(a.mesh.positions, b.mesh.positions, atol=1e-12)
        for k in ("objective", "energy", "vector", "step_size"):
            np.testing.assert_allclose(a.history[k], b.history[k], rtol=1e-12)
        for k in ("residual", "gap"):
            h, r = np.asarray(a.history[k]), np.asarray(b.history[k])
            np.testing.assert_allclose(h, r, atol=1e-9 * np.abs(r).max())


@pytest.mark.parametrize(("kind", "solver"), [("sum", "fista"), ("quadratic", "fista"),
                                              ("sum", "pgd")])  # (PGD: one path)
def test_descent_pass_agrees_to_rounding(threaded, kind, solver):
    """optimize(solver="fista"|"pgd") on the host pass, with the threads, against JAX's
    loop, on a band mesh in float64: on a sum of area, bending and vector (the kernels of
    dmtjax._criteria.host) and on laplacian plus energy (quadratic: FISTA's gradient-only
    steps). The
    same steps taken (step sizes: FISTA's Lipschitz estimate, its rejections and
    restarts; PGD's Armijo backtracking) and the positions and records to rounding.
    (Further on, the sum's two FISTA runs drift apart: it is not convex, and the momentum
    amplifies the rounding by some 10^2 every 4 steps on this mesh; the quadratic's are
    compared for 40.)"""
    term = dmtjax.criteria.term
    fn = term("area") + 0.3 * term("bending") + 100.0 * term("vector") if kind == "sum" \
        else 2.0 * term("laplacian") + 0.5 * term("energy")
    steps = 8 if kind == "sum" else 40

    def run(prep, backend):
        return [dmtjax.optimize(prep, fn, solver=solver, max_steps=steps, tol=0.0,
                                record_every=4, record=("energy", "vector", "area"),
                                backend=backend)]
    (a,), (b,) = _runs(np.float64, run, size=8, t_out=-0.1)
    assert a.steps == b.steps == steps and a.solver == b.solver == solver.upper()
    x, y = np.asarray(a.mesh.positions), np.asarray(b.mesh.positions)
    assert np.abs(x - np.asarray(dmtjax.extract_volume(ball(8)[0], t_in=0.0, t_out=-0.1)
                                 .positions)).max() > 0.1  # it moved
    np.testing.assert_allclose(x, y, rtol=0, atol=1e-10 * np.abs(y).max())
    assert a.history.keys() == b.history.keys()
    for k in ("objective", "area", "energy", "vector", "step_size"):
        np.testing.assert_allclose(a.history[k], b.history[k], rtol=1e-10, err_msg=k)
    for k in ("residual", "gap"):
        h, r = np.asarray(a.history[k]), np.asarray(b.history[k])
        np.testing.assert_allclose(h, r, atol=1e-9 * np.abs(r).max(), err_msg=k)
    assert threaded[0] > 0


def test_fista_pass_is_the_same_on_any_thread_count(threaded, monkeypatch):
    """The same FISTA run on the host pass (float32, the kernels' sums over fixed ranges)
    on one thread and on the pool's: the same positions and history, bit for bit."""
    mesh = dmtjax.extract_volume(ball(9)[0].astype(np.float32), t_in=0.0, t_out=-0.1)
    fn = dmtjax.criteria.term("bending") + 0.5 * dmtjax.criteria.term("vector")
    runs = []
    for cpus in (1, 2):
        monkeypatch.setattr(_threads, "CPUS", cpus)
        runs.append(dmtjax.optimize(mesh, fn, max_steps=30, tol=0.0, record_every=10))
    a, b = runs
    assert a.backend == b.backend == "cpu" and threaded[0] > 0
    np.testing.assert_array_equal(a.mesh.positions, b.mesh.positions)
    for k in set(a.history) - {"time"}:
        np.testing.assert_array_equal(a.history[k], b.history[k])


def test_planar_passes_agree(threaded):
    """A 2D band mesh (right triangles and general ones, float64) on the host pass, its
    positions with a third coordinate 0 (``cpu._lifted``), against JAX's 2D loop, with the
    threads: a Jacobi step bit for bit on the right triangles' rows and to rounding on the
    others; FISTA and PGD on a sum of the 2D kernels (angle, turning, length, vector) and
    FISTA on laplacian plus energy, the same steps and records to rounding. From positions
    spread through their triangles: at the lattice's symmetric start ``vector`` and
    ``angle`` have kinks (a zero vector sum, a straight corner), where the two paths'
    rounding picks different sides."""
    mesh = dmtjax.extract_volume(ball(20, d=2)[0], t_in=0.0, t_out=-0.2)
    s = np.asarray(mesh.simplices)
    w = np.random.default_rng(2).dirichlet(np.ones(3), len(s))
    mesh = mesh.with_positions(np.einsum("nk,nkd->nd", w, s))
    term = dmtjax.criteria.term
    curve = -0.01 * term("angle") + 0.3 * term("bending") + term("area") + 5.0 * term("vector")
    quadratic = 2.0 * term("laplacian") + 0.5 * term("energy")

    def run(prep, backend):
        return [dmtjax.relax(prep, 1, record=(), backend=backend)] + [
            dmtjax.optimize(prep, fn, solver=solver, max_steps=steps, tol=0.0, record_every=4,
                            record=("energy", "vector", "angle"), backend=backend)
            for fn, solver, steps in [(curve, "fista", 8), (curve, "pgd", 8),
                                      (quadratic, "fista", 40)]]
    a, b = [], []
    for backend, out in (("cpu", a), ("xla", b)):
        out += run(dmtjax.prepare(mesh), backend)
        assert {r.backend for r in out} == {backend}
    code = dmtjax.prepare(mesh).host().ortho[1]
    assert (code < 0).sum() > 20 and (code >= 0).sum() > 20
    x, y = np.asarray(a[0].mesh.positions), np.asarray(b[0].mesh.positions)
    np.testing.assert_array_equal(x[code >= 0], y[code >= 0])
    for p, q in zip(a, b):
        x, y = np.asarray(p.mesh.positions), np.asarray(q.mesh.positions)
        assert x.shape == y.shape == (mesh.n_vertices, 2) and p.steps == q.steps
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-10 * np.abs(y).max())
        assert p.history.keys() == q.history.keys()
        for k in set(p.history) - {"step", "time", "residual", "gap"}:
            np.testing.assert_allclose(p.history[k], q.history[k], rtol=1e-10, err_msg=k)
        for k in {"residual", "gap"} & set(p.history):
            h, r = np.asarray(p.history[k]), np.asarray(q.history[k])
            np.testing.assert_allclose(h, r, atol=1e-9 * np.abs(r).max(), err_msg=k)
    assert np.abs(np.asarray(a[1].mesh.positions) - np.asarray(mesh.positions)).max() > 0.1
    assert threaded[0] > 0
