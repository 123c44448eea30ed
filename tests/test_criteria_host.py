"""The CPU kernels of ``area``, ``bending``, ``vector``, ``laplacian`` and ``energy``, and
in 2D of ``angle`` and the 2D forms (curve length, turning angles), (dmtjax._criteria.host)
against JAX's autodiff of the plain formulas (tests/helpers.py: the bending's ring pairs
by brute force), against their own central differences, against the written-out JAX
criteria in float32 and at degenerate positions; on the threads (every pass in ranges of
64 rings or rows, chunks of 64 rings)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import REFERENCE_CRITERIA, ball

import dmtjax
from dmtjax import criteria
from dmtjax._criteria import host
from dmtjax._smoothing.neighbours import padded_neighbors
from dmtjax._util import threads as _threads

KINDS = {3: ("area", "bending", "vector", "laplacian", "energy"),
         2: ("angle", "area", "bending", "vector", "laplacian", "energy")}


@pytest.fixture
def threaded(monkeypatch):
    monkeypatch.setattr(_threads, "ROWS", 64)
    monkeypatch.setattr(_threads, "PARALLEL", 1)
    monkeypatch.setattr(_threads, "CPUS", max(_threads.CPUS, 2))


def _meshes():
    """Open rings (rings of two among them: a ball cut by the volume's edge) and a band
    mesh (general simplices, rings of every length)."""
    return [dmtjax.extract_volume(ball(6)[0][:, :, :4], t_in=0.0, pad=False),
            dmtjax.extract_volume(ball(9)[0], t_in=0.0, t_out=-0.1)]


def _planar():
    """2D: open curves (a disc cut by the image's edge: ends with one edge) and a band
    mesh (general triangles among right ones)."""
    return [dmtjax.extract_volume(ball(14, d=2)[0][:, :6], t_in=0.0, pad=False),
            dmtjax.extract_volume(ball(20, d=2)[0], t_in=0.0, t_out=-0.2)]


def _rings(mesh):
    return host.HostRings(mesh.ring_offsets, mesh.ring_vertices, mesh.ring_closed,
                          mesh.n_vertices)


def _host(terms, mesh, x):
    """The value and gradient of ``terms`` at ``x`` ``(n, d)`` by the kernels (in 2D on
    positions with a third coordinate 0, which the gradient keeps)."""
    d = x.shape[1]
    f = host.HostCriterion(terms, _rings(mesh), padded_neighbors(mesh)[0], x.dtype, d)
    xp, g = np.zeros((len(x) + 1, 3), x.dtype), np.full((len(x) + 1, 3), np.nan, x.dtype)
    xp[:-1, :d] = x
    value = f.value_and_grad(xp, g)
    assert value == f.value_and_grad(xp)  # the value alone: the same sums
    assert not g[:-1, d:].any()
    return value, g[:-1, :d]


def test_kernels_match_the_plain_formulas(threaded):
    rng = np.random.default_rng(4)
    meshes = _meshes()
    lengths = np.concatenate([np.diff(m.ring_offsets) for m in meshes])
    assert (lengths == 2).any() and (lengths > 6).any() and not meshes[0].ring_closed.all()
    ends = (np.asarray(_planar()[0].neighbors) >= 0).sum(1)
    assert (ends == 1).any() and (ends == 2).any()
    assert (dmtjax.prepare(_planar()[1]).host().ortho[1] < 0).sum() > 20  # general ones
    for mesh in meshes + _planar():
        x = np.asarray(mesh.positions) + 0.2 * rng.standard_normal(mesh.positions.shape)
        for kind in KINDS[mesh.dim]:
            value, grad = _host(((kind, 1.5),), mesh, x)
            want, gwant = jax.jit(jax.value_and_grad(
                lambda y, k=kind: 1.5 * REFERENCE_CRITERIA[k](y, mesh)))(jnp.asarray(x))
            assert float(want) > 0
            np.testing.assert_allclose(value, float(want), rtol=1e-12, err_msg=kind)
            scale = float(jnp.max(jnp.abs(gwant)))
            np.testing.assert_allclose(grad, gwant, rtol=1e-10, atol=1e-12 * scale,
                                       err_msg=kind)


def test_sums_and_central_differences(threaded):
    """A weighted sum is the sum of its terms; its gradient against central differences
    of the kernels' own value (60 coordinates)."""
    for mesh, terms in [
            (_meshes()[0], (("area", 0.7), ("bending", 2.0), ("vector", 300.0),
                            ("laplacian", 0.2), ("energy", 0.05))),
            (_planar()[1], (("angle", -0.3), ("area", 0.7), ("bending", 2.0),
                            ("vector", 300.0), ("laplacian", 0.2), ("energy", 0.05)))]:
        _sums_and_differences(mesh, terms)


def _sums_and_differences(mesh, terms):
    rng = np.random.default_rng(5)
    x = np.asarray(mesh.positions) + 0.2 * rng.standard_normal(mesh.positions.shape)
    value, grad = _host(terms, mesh, x)
    parts = [_host((t,), mesh, x) for t in terms]
    np.testing.assert_allclose(value, sum(p[0] for p in parts), rtol=1e-14)
    np.testing.assert_allclose(grad, sum(p[1] for p in parts), rtol=1e-13, atol=1e-14)
    h = 1e-6
    for k in rng.choice(x.size, 60, replace=False):
        e = np.zeros(x.size)
        e[k] = h
        e = e.reshape(x.shape)
        fd = (_host(terms, mesh, x + e)[0] - _host(terms, mesh, x - e)[0]) / (2 * h)
        np.testing.assert_allclose(grad.ravel()[k], fd, rtol=1e-6, atol=1e-8 * value)


def test_float32_and_degenerate_positions():
    """float32 in, float32 gradients out, as JAX's criteria to their rounding. Degenerate
    positions give finite values and gradients: rings collapsed to a point (zero-length
    edges, and neighbouring rings with collinear arms, where rounding leaves a normal of
    noise: JAX's two formulas disagree there too, so only finiteness is compared); in 2D
    straight corners and zero edges (the values as JAX's); every vertex at one point:
    zero, with zero gradient (the criteria's convention; the angle's corners count 180)."""
    for mesh in (_meshes()[1], _planar()[1]):
        x = np.asarray(mesh.positions, np.float32)
        x = x + np.random.default_rng(6).uniform(-0.1, 0.1, x.shape).astype(np.float32)
        for kind in KINDS[mesh.dim]:
            value, grad = _host(((kind, 1.0),), mesh, x)
            want, gwant = jax.value_and_grad(lambda y, k=kind: getattr(criteria, k)(y, mesh))(
                jnp.asarray(x))
            assert grad.dtype == np.float32
            np.testing.assert_allclose(value, float(want), rtol=1e-5, err_msg=kind)
            np.testing.assert_allclose(grad, gwant, atol=1e-5 * float(jnp.max(jnp.abs(gwant))),
                                       err_msg=kind)
    for mesh in _planar():  # straight and folded-back corners, zero edges, one point
        x = np.asarray(mesh.positions).copy()
        nb = np.asarray(mesh.neighbors)
        two = np.flatnonzero((nb >= 0).sum(1) == 2)[::3]
        a, b = np.sort(nb[two], axis=1)[:, 1:].T
        x[two[::2]] = (x[a] + x[b])[::2] / 2  # straight (on their neighbours' segment)
        x[two[1::2]] = x[a[1::2]]  # a zero edge
        for kind in KINDS[2]:
            value, grad = _host(((kind, 1.0),), mesh, x)
            assert np.isfinite(grad).all()
            if kind in ("angle", "bending"):  # the corners' conventions, as JAX's
                np.testing.assert_allclose(value, float(getattr(criteria, kind)(x, mesh)),
                                           rtol=1e-12, err_msg=kind)
            value, grad = _host(((kind, 1.0),), mesh, np.ones_like(x))
            straight = 180 * np.mean((nb >= 0).sum(1) == 2) if kind == "angle" else 0
            np.testing.assert_allclose(value, straight, rtol=1e-14)
            assert not grad.any()
    mesh = _meshes()[1]
    x = np.asarray(mesh.positions).copy()
    offsets, verts = mesh.ring_offsets, mesh.ring_vertices
    for p in range(0, len(offsets) - 1, 7):  # every 7th ring collapsed
        x[verts[offsets[p]:offsets[p + 1]]] = x[verts[offsets[p]]]
    for kind in KINDS[3]:
        value, grad = _host(((kind, 1.0),), mesh, x)
        assert np.isfinite(value) and np.isfinite(grad).all()
        value, grad = _host(((kind, 1.0),), mesh, np.ones_like(x))
        assert value == 0 and not grad.any()


def test_tables(threaded):
    """The layout: chunks of at most ``lanes`` rings of one length and closedness, a
    permutation of the mesh's rings and slots; the vertex-to-slot table lists each slot
    once, and the tables of closed rings' slots (ring, vertices after and before) are the
    mesh's rings'; the partner table is JAX's (``terms._partners``: scatter-min and -max
    on edge names)."""
    from dmtjax._criteria.terms import _partners
    from dmtjax._criteria.terms import _rings as rings_of

    mesh = _meshes()[1]
    r = _rings(mesh)
    offsets, verts = np.asarray(mesh.ring_offsets), np.asarray(mesh.ring_vertices)
    assert r.lanes == 64 and len(r.chunk_m) > len(set(np.diff(offsets)))
    np.testing.assert_array_equal(np.sort(r.order), np.arange(len(mesh.ring_closed)))
    np.testing.assert_array_equal(np.sort(r.perm), np.arange(len(verts)))
    for c in range(len(r.chunk_m)):
        rings = r.order[r.chunk_ring[c]:r.chunk_ring[c + 1]]
        assert 0 < len(rings) <= r.lanes
        assert (np.diff(offsets)[rings] == r.chunk_m[c]).all()
        assert (np.asarray(mesh.ring_closed)[rings] == r.chunk_closed[c]).all()
        for i, p in enumerate(rings):  # slot j of lane i
            at = r.chunk_slot[c] + np.arange(r.chunk_m[c]) * len(rings) + i
            np.testing.assert_array_equal(r.perm[at], np.arange(offsets[p], offsets[p + 1]))
    np.testing.assert_array_equal(r.verts, verts[r.perm])
    assert (r.rings[:, 0] == np.r_[0, r.rings[:-1, 1]]).all()
    assert r.rings[-1, 1] == len(r.order) and np.isin(r.rings, r.chunk_ring).all()
    slots = r.slots()
    listed = np.sort(slots[slots >= 0])
    np.testing.assert_array_equal(listed, np.arange(len(verts)))
    for v in range(mesh.n_vertices):
        assert (r.verts[slots[v][slots[v] >= 0]] == v).all()
    for m in _meshes():  # the closed rings' slots by vertex, and the open ones'
        rm = _rings(m)
        ring, after, before, open_ = rm.turns()
        offs, vs = np.asarray(m.ring_offsets), np.asarray(m.ring_vertices)
        shut = np.asarray(m.ring_closed)
        want = sorted((int(vs[offs[p] + j]), p, int(vs[offs[p] + (j + 1) % (k - offs[p])]),
                       int(vs[offs[p] + (j - 1) % (k - offs[p])]))
                      for p, k in enumerate(offs[1:]) if shut[p]
                      for j in range(k - offs[p]))
        v, col = np.nonzero(ring < len(rm.order))
        got = sorted(zip(v.tolist(), rm.order[ring[v, col]].tolist(),
                         after[v, col].tolist(), before[v, col].tolist()))
        assert got == want and len(want) > 0
        none = ring == len(rm.order)
        assert (after[none] == np.nonzero(none)[0]).all() and (before == after)[none].all()
        listed = np.sort(rm.perm[open_[open_ >= 0]])
        np.testing.assert_array_equal(listed, np.flatnonzero(np.repeat(~shut, np.diff(offs))))
    assert not _meshes()[0].ring_closed.all()
    want = np.asarray(_partners(mesh, rings_of(mesh)))[r.perm]
    got = r.partner()
    np.testing.assert_array_equal(got >= 0, want >= 0)
    np.testing.assert_array_equal(r.order[got[got >= 0]], want[want >= 0])
    assert (got >= 0).sum() > len(verts) // 2


def test_which_criteria_have_kernels():
    term = criteria.term
    assert host.terms(term("area")) == (("area", 1.0),)
    assert host.terms(2 * term("bending") + term("area")) == (("bending", 2.0),
                                                              ("area", 1.0))
    assert host.terms(term("vector") - term("area")) == (("vector", 1.0), ("area", -1.0))
    assert host.terms(term("laplacian") + term("area")) == (("laplacian", 1.0),
                                                            ("area", 1.0))
    assert host.terms(term("area") + 3 * term("energy")) == (("area", 1.0), ("energy", 3.0))
    assert host.terms(-term("angle")) == (("angle", -1.0),)
    with pytest.raises(ValueError, match="angle.. is a 2D criterion"):
        host.HostCriterion((("angle", 1.0),), _rings(_meshes()[0]), None, np.float64, 3)
    assert host.energy_only(host.terms(2 * term("energy"))) and host.energy_only(None)
    assert not host.energy_only(host.terms(term("energy") + term("area")))
    for fn in (lambda x, m: 0.0, criteria.Energy(()),
               term("data", t_iso=0.5), term("energy") + term("data", t_iso=0.5)):
        assert host.terms(fn) is None
