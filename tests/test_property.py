"""The standing fuzz suite: random small volumes and point sets through ``extract``,
``relax`` and ``optimize``, each result checked by independent code here, not the
library's own verification:

- every vertex lies in its simplex (barycentric coordinates solved here; extraction's
  meshes are checked at random positions in the simplices too), and every simplex is
  active under labels computed here from the thresholds;
- the surface's triangles (segments in 2D) are consistently oriented, and closed exactly
  when the labels on the boundary of the tessellation's domain (the convex hull of the
  valid points, found here by Qhull) are all one;
- on a closed surface the generalised winding number (solid angles, angle sums) of every
  labelled point is its label plus a constant: 0 when the domain's boundary is outside,
  -1 when it is inside (the surface then bounds outside pockets).

Examples per run: the hypothesis profile (``tests/conftest.py``): by default the same 100
extractions and 4 smoothing runs (2 of them explicit) each time, within a minute;
``--hypothesis-profile=long`` (or ``DMTJAX_HYPOTHESIS=long``) for 2000 and 1000 new ones.
Smoothing pads each mesh to a size class (``dmtjax._smoothing.buckets``), so the runs compile once
per class, dimension, dtype and kind of projection (about a dozen classes by default),
not once per mesh.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull
from test_topology import winding_numbers

import dmtjax

EXAMPLES = settings().max_examples  # from the loaded profile
# Smoothing runs (compiled once per size class, see the docstring): 2 besides the two
# explicit ones by default (the suite's time budget), 1000 in the long profile.
SMOOTHING = 2 if EXAMPLES <= 100 else EXAMPLES // 2
SEEDS = st.integers(0, 2**32 - 1)


def _labels(d, t_in, t_out, t_max):
    """1 inside, 0 outside, -1 unknown, by the thresholds' definition, in float64."""
    d = np.asarray(d, np.float64)
    inside = (d >= t_in) & (d <= (np.inf if t_max is None else t_max))
    if t_out is None:
        return inside.astype(int)
    outside = (d <= t_out) | (d > (np.inf if t_max is None else t_max))
    return np.where(inside, 1, np.where(outside, 0, -1))


@st.composite
def thresholds(draw):
    t_in = draw(st.sampled_from([0.5, 0.25]) | st.floats(0.1, 0.9))
    t_out = draw(st.none() | st.floats(0, 0.3).map(lambda w: t_in - w))
    t_max = draw(st.none() | st.floats(0, 0.5).map(lambda w: t_in + w))
    return dict(t_in=t_in, t_out=t_out, t_max=t_max)


def _densities(draw, rng, n):
    """Uniform noise, or a few exact levels (ties with the thresholds 0.25 and 0.5)."""
    if draw(st.booleans()):
        return rng.random(n)
    return rng.integers(0, 5, n) / 4


def _boundary(draw, dens, boundary, t_in):
    """The densities, those on the boundary of the domain made outside or inside, or not:
    closed surfaces around inside regions or around outside pockets."""
    value = draw(st.sampled_from([None, -1.0, t_in]))
    return dens if value is None else np.where(boundary, value, dens)


def _on_hull(p):
    """Whether each point lies on the boundary of its convex hull (a vertex or on a face)."""
    eq = ConvexHull(p).equations
    return (p @ eq[:, :-1].T + eq[:, -1]).max(axis=1) >= -1e-9 * np.ptp(p, axis=0).max()


@st.composite
def volume_case(draw, small=False):
    """A random small volume (see :func:`_volume`)."""
    d = draw(st.sampled_from([2, 3]))
    hi = (5 if d == 2 else 4) if small else (7 if d == 2 else 5)
    shape = tuple(draw(st.lists(st.integers(2, hi), min_size=d, max_size=d)))
    rng = np.random.default_rng(draw(SEEDS))
    kw = draw(thresholds())
    vol = _densities(draw, rng, int(np.prod(shape))).reshape(shape)
    edge = ~np.pad(np.ones(np.subtract(shape, 2), bool), 1)
    vol = _boundary(draw, vol, edge, kw["t_in"])
    vol = vol.astype(draw(st.sampled_from([np.float64, np.float32])))
    spacing = np.array(draw(st.lists(st.floats(0.25, 4), min_size=d, max_size=d)))
    return _volume(vol, **kw, spacing=spacing, origin=rng.standard_normal(d),
                   pad=draw(st.booleans()))


def _volume(vol, **kw):
    """A volume's arguments to ``extract_volume``, and the points of its tessellation
    (padding last) with their labels."""
    d, shape = vol.ndim, vol.shape
    idx = np.indices(shape).reshape(d, -1).T
    lab = _labels(vol.ravel(), kw["t_in"], kw.get("t_out"), kw.get("t_max"))
    if kw.get("pad", True):
        ring = np.indices(np.add(shape, 2)).reshape(d, -1).T - 1
        ring = ring[np.any((ring < 0) | (ring >= shape), axis=1)]
        idx, lab = np.vstack([idx, ring]), np.r_[lab, np.zeros(len(ring), int)]
    return ("volume", vol, kw), kw.get("origin", 0) + idx * kw.get("spacing", 1), lab


@st.composite
def points_case(draw, small=False):
    """A random point set (uniform, lattice-like or clustered, with duplicates or not):
    its arguments to ``extract``, and the points with their labels."""
    d = draw(st.sampled_from([2, 3]))
    n = draw(st.integers(d + 3, 30 if small else 60))
    rng = np.random.default_rng(draw(SEEDS))
    layout = draw(st.sampled_from(["uniform", "lattice", "clustered"]))
    if layout == "uniform":
        pts = rng.random((n, d))
    elif layout == "lattice":  # exact lattice points: cocircular and cospherical ties
        side = draw(st.integers(2, 5))
        cells = np.indices((side,) * d).reshape(d, -1).T
        pts = cells[rng.permutation(len(cells))[:n]] * draw(st.sampled_from([1.0, 0.1, 3.0]))
    else:
        centres = rng.random((draw(st.integers(1, 4)), d))
        pts = centres[rng.integers(0, len(centres), n)] + 0.02 * rng.standard_normal((n, d))
    kw = draw(thresholds())
    dens = _densities(draw, rng, len(pts))
    if len(pts) > d and np.linalg.matrix_rank(pts - pts[0]) == d:
        dens = _boundary(draw, dens, _on_hull(pts), kw["t_in"])
    if draw(st.booleans()):  # duplicates with their densities: merged
        k = rng.integers(0, len(pts), draw(st.integers(1, 5)))
        pts, dens = np.vstack([pts, pts[k]]), np.r_[dens, dens[k]]
    return ("points", pts, dens, kw), pts, _labels(dens, **kw)


def _extract(args):
    if args[0] == "volume":
        return dmtjax.extract_volume(args[1], **args[2])
    return dmtjax.extract(args[1], args[2], **args[3])


def _expected(points, labels):
    """From the valid points alone: (degenerate, closed, label of the domain's boundary)."""
    p, lab = points[labels >= 0], labels[labels >= 0]
    if len(p) < p.shape[1] + 1 or np.linalg.matrix_rank(p - p[0]) < p.shape[1]:
        return True, True, int(lab[0]) if len(lab) else 0  # at most an empty mesh
    on_boundary = lab[_on_hull(p)]
    return False, on_boundary.min() == on_boundary.max(), int(on_boundary[0])


def _check(mesh, points, labels, expect):
    """The properties of the module docstring, by code independent of dmtjax."""
    closed, outer = expect
    x = np.asarray(mesh.positions, np.float64)
    s = np.asarray(mesh.simplices, np.float64)
    n, d = x.shape
    # Every vertex in its simplex: barycentric coordinates >= 0, up to the solve's rounding.
    t = np.swapaxes(s[:, 1:] - s[:, :1], 1, 2)
    lam = np.linalg.solve(t, (x - s[:, 0])[..., None])[..., 0] if n else np.zeros((0, d))
    lam = np.c_[1 - lam.sum(axis=1), lam]
    assert lam.min(initial=0) >= -1e-9, "a vertex outside its simplex"
    # Every simplex active: its corners (input points first, then padding) carry both labels.
    corners = np.asarray(mesh.corners)
    corner_labels = np.where(corners < 0, 0, labels[np.maximum(corners, 0)])
    assert np.all(corner_labels.min(axis=1, initial=1) == 0), "a simplex without outside"
    assert np.all(corner_labels.max(axis=1, initial=0) == 1), "a simplex without inside"
    # Orientation and closedness from the surface's own cells.
    pts, cells = mesh.surface()
    if d == 3:
        directed = np.concatenate([cells[:, [0, 1]], cells[:, [1, 2]], cells[:, [2, 0]]])
    else:
        directed = cells
    key = directed[:, 0] * len(pts) + directed[:, 1]
    assert len(np.unique(key)) == len(key), "a directed edge twice: inconsistent orientation"
    # Closed: each directed edge has its reverse (in 2D, as many segments in as out of each
    # point), and no dual vertex is missing (an open ring of one vertex has no cell).
    surface_closed = bool(np.isin(np.arange(n), cells).all())
    if d == 3:
        surface_closed &= bool(np.isin(directed[:, 1] * len(pts) + directed[:, 0], key).all())
    else:
        ins = np.bincount(cells[:, 1], minlength=len(pts))
        outs = np.bincount(cells[:, 0], minlength=len(pts))
        assert ins.max(initial=0) <= 1 and outs.max(initial=0) <= 1, "a branching curve"
        surface_closed &= bool(np.all(ins == outs))
    assert surface_closed == closed, f"the surface is {'closed' if surface_closed else 'open'}"
    assert dmtjax.is_closed(mesh) == closed
    if not closed:
        return
    # Winding numbers: the label plus -(the boundary's label), at every labelled point.
    known = labels >= 0
    w = winding_numbers(pts, cells, points[known]) if len(cells) else np.zeros(known.sum())
    assert np.abs(w - np.round(w)).max(initial=0) < 1e-6, "a point on the surface"
    np.testing.assert_array_equal(np.round(w), labels[known] - outer)
    # and the library's own checks agree.
    assert dmtjax.point_inclusion(mesh, points, labels) == (0, 0)
    assert dmtjax.is_manifold(mesh)
    if n:
        assert np.sign(dmtjax.signed_volume(mesh)) == (1 if outer == 0 else -1)


def _extracted(case):
    args, points, labels = case
    degenerate, closed, outer = _expected(points, labels)
    try:
        mesh = _extract(args)
    except ValueError as e:
        assert degenerate, f"unexpected error: {e}"
        event("degenerate: ValueError")
        return None
    both = np.isin([0, 1], labels).all()
    if degenerate and both and args[0] == "volume":
        # Known, for the extraction issue: where unknowns leave too few or flat valid
        # voxels, extract_volume returns an empty mesh (extract raises ValueError).
        assert mesh.n_vertices == 0
        event("degenerate volume: empty mesh")
        return None
    assert not (degenerate and both), "no error for a degenerate point set"
    assert (mesh.n_vertices > 0) == both
    padded = " padded" if args[0] == "volume" and args[2].get("pad", True) else ""
    kind = "empty" if not both else "open" if not closed else \
        "closed around outside pockets" if outer == 1 else "closed"
    event(f"{points.shape[1]}D {args[0]}{padded}, {kind}")
    return mesh, (closed, outer)


@settings(max_examples=EXAMPLES, deadline=None)
@given(case=volume_case() | points_case())
def test_extraction(case):
    got = _extracted(case)
    if got is not None:
        mesh = got[0]
        _check(mesh, *case[1:], got[1])
        # and at random positions inside the simplices, often near their faces
        s = np.asarray(mesh.simplices, np.float64)
        lam = np.random.default_rng(len(s)).dirichlet(np.full(s.shape[1], 0.3), len(s))
        _check(mesh.with_positions(np.einsum("nk,nkd->nd", lam, s)), *case[1:], got[1])


def _pocket():
    v = np.ones((3, 3, 3))
    v[1, 1, 1] = -1
    return v


@settings(max_examples=SMOOTHING, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=volume_case(small=True) | points_case(small=True))
@example(case=_volume(np.random.default_rng(0).random((4, 4, 4)), t_in=0.5, t_out=0.3))
@example(case=_volume(_pocket(), t_in=0.0, pad=False))  # a surface around an outside pocket
def test_smoothing(case):
    got = _extracted(case)
    assume(got is not None and got[0].n_vertices > 0)
    mesh, expect = got
    _check(dmtjax.relax(mesh, 20, record=()).mesh, *case[1:], expect)
    _check(dmtjax.optimize(mesh, "energy", max_steps=50, record=()).mesh, *case[1:], expect)


# --- The preparation cache (dmtjax.prepare): never stale, never holding a tracer -----------


def _cache_mesh():
    """A small lattice mesh without padding (so that ``with_points`` applies), its points
    and their densities."""
    from helpers import ball, grid

    v, _ = ball(5)
    return dmtjax.extract_volume(v, t_in=0.0, pad=False), grid(v.shape), v.ravel()


def _permuted(mesh, rng):
    """``mesh`` with its vertices renumbered and its rings reversed in order: the same
    surface, every array of the same shape, (almost) every one with other values."""
    n = mesh.n_vertices
    p = rng.permutation(n)  # new vertex i is old vertex p[i]
    q = np.empty(n, np.int64)
    q[p] = np.arange(n)
    nb = np.asarray(mesh.neighbors)[p]
    e = np.sort(q[np.asarray(mesh.edges)], axis=1)
    e = e[np.lexsort((e[:, 1], e[:, 0]))]
    rings = mesh.rings()[::-1]
    offsets = np.asarray(mesh.ring_offsets)
    slots = np.concatenate([np.arange(a, b) for a, b in zip(offsets[:-1], offsets[1:])][::-1])
    fields = {f: np.asarray(getattr(mesh, f))[p] for f in
              ("positions", "simplices", "labels", "densities", "corners", "simplex_ids")}
    return dmtjax.DualMesh(
        **fields, neighbors=np.where(nb >= 0, q[np.maximum(nb, 0)], -1).astype(nb.dtype),
        edges=e.astype(mesh.edges.dtype),
        ring_offsets=np.r_[0, np.cumsum([len(r) for r in rings])].astype(offsets.dtype),
        ring_vertices=q[np.asarray(mesh.ring_vertices)[slots]].astype(np.int32),
        ring_next=np.asarray(mesh.ring_next)[slots], ring_edge=np.asarray(mesh.ring_edge)[slots],
        ring_closed=np.asarray(mesh.ring_closed)[::-1])


def _fresh(mesh):
    """A copy of ``mesh`` that shares no array with it (so no preparation either)."""
    import jax

    return jax.tree.map(np.array, mesh)


def test_cache_follows_every_field():
    """Issue 27 A: a mesh that differs from a prepared one in any array but its positions
    (here each field in turn from a renumbered copy, the densities among them: the
    reproducer) is prepared afresh, and smoothing it gives what a fresh copy gives; a mesh
    that differs in its positions only shares the preparation."""
    import equinox as eqx

    from dmtjax.criteria import term

    mesh = _cache_mesh()[0]
    other = _permuted(mesh, np.random.default_rng(0))
    crit = term("energy") + term("area") + 2 * term("data", t_iso=0.0)

    def run(m):
        r = dmtjax.optimize(m, crit, max_steps=30, record_every=10, record=())
        return np.asarray(r.mesh.positions), np.asarray(r.history["objective"])

    base = run(mesh)
    s = np.asarray(mesh.simplices)
    moved = mesh.with_positions(0.9 * s.mean(axis=1) + 0.1 * s[:, 0])
    assert dmtjax.prepare(moved)._parts is dmtjax.prepare(mesh)._parts
    np.testing.assert_array_equal(run(moved)[0], run(_fresh(moved))[0])
    changed = 0
    for field in mesh.__dataclass_fields__:
        if field == "positions":
            continue
        m2 = eqx.tree_at(lambda m, f=field: getattr(m, f), mesh, getattr(other, field))
        assert dmtjax.prepare(m2)._parts is not dmtjax.prepare(mesh)._parts, field
        got, want = run(m2), run(_fresh(m2))
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b, err_msg=field)
        changed += not np.array_equal(got[0], base[0])
    assert changed >= 5  # the fields the run reads changed its result


def _no_tracer_cached():
    import jax

    from dmtjax._smoothing import problem as _problem
    for _, parts, _ in _problem._cache.values():
        leaves = jax.tree.leaves(list(parts.values()), is_leaf=lambda a: isinstance(
            a, dmtjax.PreparedMesh))
        assert not any(isinstance(a, jax.core.Tracer) for a in leaves)


def test_cache_keeps_no_tracer():
    """Issue 27 B: after a gradient (or a trace) with respect to each traced input in
    turn (positions through Gauss-Seidel and Jacobi relaxation: the reproducers; the input
    points; their densities) on a mesh not prepared before, no cached preparation holds a
    tracer, and plain calls on that mesh run and give what they give on another copy (a
    cached tracer raised UnexpectedTracerError)."""
    import jax
    import jax.numpy as jnp

    mesh, points, dens = _cache_mesh()

    def objective(x, m):
        return jnp.sum((x - 1.0) ** 2)

    calls = {
        "gauss-seidel": lambda m: dmtjax.relax(m, 3, schedule="gauss-seidel"),
        "sor": lambda m: dmtjax.optimize(m, "energy", solver="sor", max_steps=20),
        "record area": lambda m: dmtjax.relax(m, 3, record=("area",)),
        "thesis": lambda m: dmtjax.relax(m, 3, schedule="gauss-seidel", projection="thesis",
                                         record=()),
        "callable": lambda m: dmtjax.optimize(m, objective, max_steps=20, record=()),
    }
    want = {name: np.asarray(call(mesh).mesh.positions) for name, call in calls.items()}
    traces = {  # (Traced, the gradients too: the same parts reached, no compilation.)
        "positions, Gauss-Seidel": lambda m: jax.make_jaxpr(jax.grad(lambda x: dmtjax.relax(
            m.with_positions(x), 3, schedule="gauss-seidel", record=()
        ).mesh.positions.sum()))(jnp.asarray(m.positions)),
        "positions, Jacobi": lambda m: jax.make_jaxpr(jax.grad(lambda x: dmtjax.relax(
            m.with_positions(x), 3, record=("area",)).mesh.positions.sum()))(
                jnp.asarray(m.positions)),
        "points": lambda m: jax.make_jaxpr(lambda p: dmtjax.relax(
            m.with_points(p), 3, record=("area",)).mesh.positions)(points),
        "densities": lambda m: jax.make_jaxpr(lambda d: dmtjax.relax(
            m.with_points(points, d), 3, schedule="gauss-seidel").mesh.positions)(dens),
    }
    for traced, trace in traces.items():
        m = _fresh(mesh)
        trace(m)
        _no_tracer_cached()
        for name, call in calls.items():
            np.testing.assert_array_equal(call(m).mesh.positions, want[name],
                                          err_msg=f"{name} after a trace: {traced}")


def test_relax_under_jit_and_vmap():
    """Issue 27 H: relax composes with jax.jit and jax.vmap (traced positions take the
    XLA loop, never the CPU pass or the cache), with the eager result (the CPU pass on
    this lattice mesh); a mesh whose topology is traced gets a clear error, and so does
    optimize (whose step count depends on the values)."""
    import jax
    import jax.numpy as jnp

    mesh = _cache_mesh()[0]
    s = np.asarray(mesh.simplices)
    starts = np.stack([s.mean(axis=1), 0.7 * s.mean(axis=1) + 0.3 * s[:, 0]])

    def smoothed(x):
        r = dmtjax.relax(mesh.with_positions(x), 4, record=("energy",), record_every=2)
        return r.mesh.positions, r.history["energy"]

    eager = [[np.asarray(a) for a in smoothed(x)] for x in starts]
    for got, want in zip(jax.jit(smoothed)(starts[1]), eager[1]):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    batched = jax.vmap(smoothed)(jnp.asarray(starts))
    for i in range(2):
        for got, want in zip(batched, eager[i]):
            np.testing.assert_allclose(got[i], want, rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="topology must be concrete"):
        jax.jit(lambda m: dmtjax.relax(m, 2).mesh.positions)(mesh)
    with pytest.raises(ValueError, match="optimize does not run under jax.jit"):
        jax.jit(lambda x: dmtjax.optimize(mesh.with_positions(x)).mesh.positions)(starts[0])




# --- Padding and input dtypes -----------------------------------------------------------


PAD_THRESHOLDS = [dict(t_in=0.5, t_out=0.1), dict(t_in=0.1, t_out=0.1), dict(t_in=0.5),
                  dict(t_in=0.3, t_out=0.1, t_max=0.8)]


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("kw", PAD_THRESHOLDS)
def test_padding_is_outside(dtype, kw):
    """Issue 27 C: padding densities are labelled outside (by segment, and by this suite's
    own comparison in float64) in every dtype: a float32 0.1 (0.100000001) was unknown at
    t_out=0.1, and inside at t_out == t_in or in an all-inside binary volume."""
    noise = np.random.default_rng(1).random((4, 4, 4))
    for vol in (noise, np.full((3, 3, 3), 0.6)):  # with unknowns (or not), all inside
        mesh = dmtjax.extract_volume(vol.astype(dtype), **kw)
        assert mesh.n_vertices > 0
        pad = np.asarray(mesh.densities)[np.asarray(mesh.corners) < 0]
        assert len(pad) and pad.dtype == (np.float64 if dtype == np.float64 else np.float32)
        assert np.all(dmtjax.segment(pad, **kw) == 0)
        assert np.all(_labels(pad, kw["t_in"], kw.get("t_out"), kw.get("t_max")) == 0)


def _same_mesh(a, b):
    for f in a.__dataclass_fields__:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.dtype == y.dtype and x.dtype.isnative, f
        np.testing.assert_array_equal(x, y, err_msg=f)


@pytest.mark.parametrize("dtype", [np.float16, ">f4", ">f8", ">i2"])
def test_float16_and_big_endian_input(dtype):
    """Issue 27 E: float16 and big-endian volumes, points and meshes (as NIfTI files hold)
    crashed in the compiled passes; they give what the same numbers give as native
    float32 (float16) or in native byte order: extraction without and with unknown voxels,
    scattered points, and relax on positions (and mesh arrays) of that dtype."""
    rng = np.random.default_rng(2)
    vol = (rng.random((5, 5, 5)) * 100).astype(dtype)
    native = vol.astype(np.float32 if vol.dtype == np.float16 else vol.dtype.newbyteorder("="))
    for kw in (dict(t_in=50.0), dict(t_in=50.0, t_out=30.0)):
        _same_mesh(dmtjax.extract_volume(vol, **kw), dmtjax.extract_volume(native, **kw))
    pts = (rng.random((30, 3)) * 1000).astype(dtype)
    _same_mesh(dmtjax.extract(pts, vol.ravel()[:30], t_in=50.0),
               dmtjax.extract(pts.astype(native.dtype), native.ravel()[:30], t_in=50.0))
    if vol.dtype.kind != "f":
        return
    mesh = dmtjax.extract_volume(native, t_in=50.0)
    odd = dmtjax.DualMesh(**{f: np.asarray(getattr(mesh, f)).astype(
        vol.dtype if f in ("positions", "simplices", "densities") else
        np.asarray(getattr(mesh, f)).dtype.newbyteorder(">")) for f in
        mesh.__dataclass_fields__})
    want = dmtjax.relax(dmtjax.DualMesh(**{f: np.asarray(
        getattr(odd, f), native.dtype if f in ("positions", "simplices", "densities") else
        getattr(mesh, f).dtype) for f in mesh.__dataclass_fields__}), 5, record=())
    _same_mesh(dmtjax.relax(odd, 5, record=()).mesh, want.mesh)
