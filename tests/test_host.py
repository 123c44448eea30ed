"""The CPU pass (dmtjax._host) against the XLA path it replaces: the same positions bit for
bit (Jacobi, Gauss-Seidel), the same SOR run to rounding, the same records."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ball

import dmtjax
from dmtjax import _host
from dmtjax._x64 import x64_for


def _runs(dtype, monkeypatch, run):
    """``run(mesh)`` on the host pass and on the XLA path, each on its own new mesh (the
    preparation is cached per mesh)."""
    dens, _ = ball(7)
    out = []
    for host in (True, False):
        mesh = dmtjax.extract_volume(dens.astype(dtype), t_in=0.0)
        with monkeypatch.context() as m:
            if not host:
                m.setattr(_host, "eligible", lambda *a: False)
            with x64_for(mesh.positions):
                prep = dmtjax.prepare(mesh)
                assert (prep.host() is not None) == host
                out.append(run(prep))
    return out


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_relaxation_is_bit_identical(dtype, monkeypatch):
    def run(prep):  # "area": a criterion the host pass hands to JAX
        return [dmtjax.relax(prep, 13, schedule=s, record_every=5,
                             record=("vector", "energy", "area")[:3 if s == "jacobi" else 2])
                for s in ("jacobi", "gauss-seidel")]
    for a, b in zip(*_runs(dtype, monkeypatch, run)):
        assert a.mesh.positions.dtype == dtype
        np.testing.assert_array_equal(a.mesh.positions, b.mesh.positions)
        np.testing.assert_array_equal(a.history["step"], [0, 5, 10, 13])
        assert a.history.keys() == b.history.keys()
        tol = 1e-13 if dtype == np.float64 else 1e-5  # float64 sums against dtype sums
        for k in set(a.history) - {"step", "time"}:
            assert a.history[k].dtype == dtype
            np.testing.assert_allclose(a.history[k], b.history[k], rtol=tol)


def test_sor_and_its_records_agree(monkeypatch):
    def run(prep):
        return dmtjax.optimize(prep, "energy", solver="sor", max_steps=41, tol=0.0,
                               record_every=5)  # records after estimate steps (15, 25, 41)
    a, b = _runs(np.float64, monkeypatch, run)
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
    assert dmtjax.prepare(band).host() is None
    flat = dmtjax.extract_volume(ball(8, d=2)[0], t_in=0.0)  # 2D stays on XLA
    assert dmtjax.prepare(flat).host() is None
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
    for a, b in zip(c.ortho, (t.ortho[0][c.order], t.ortho[1][c.order], t.ortho[2])):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c.inv_cnt, t.inv_cnt[c.order])


def test_vertices_cut_from_their_neighbours(monkeypatch):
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
    out = []
    for host in (True, False):
        cut = eqx.tree_at(lambda m: m.neighbors, mesh, jnp.asarray(nb))
        with monkeypatch.context() as m:
            if not host:
                m.setattr(_host, "eligible", lambda *a: False)
            assert (dmtjax.prepare(cut).host() is not None) == host
            out.append([dmtjax.relax(cut, 5, schedule=s, record=()).mesh.positions
                        for s in ("jacobi", "gauss-seidel")])
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a[count == 0], np.asarray(mesh.positions)[count == 0])
