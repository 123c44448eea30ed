"""Tests of ``dmtjax._smoothing.project`` against a deliberately naive NumPy reference.

The reference (:func:`reference_project`) enumerates every corner subset with Python loops and
``np.linalg.lstsq``; it is itself checked against a generic QP solver (scipy SLSQP), and the
results of :func:`project` are also checked against the optimality certificate of a
projection onto a convex set, which needs no reference at all.

``PYTHONPATH=. python tests/test_project.py`` prints the thesis-method table of
``docs/projection.md`` (:func:`thesis_statistics`, fixed seed).
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import dmtjax
from dmtjax._smoothing.project import (
    _barycentric_rel,
    _onto_segment,
    _onto_triangle,
    _thesis_rel,
    barycentric,
    project,
)

CASES = ("inside", "face", "edge", "corner", "far")

# --- the reference, and random simplices and points ---------------------------------------


def reference_project(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Closest point of the simplex ``s`` ``(d+1, d)`` to ``x`` ``(d,)``, by brute force.

    For every corner subset (skipping affinely dependent ones, which Caratheodory says are
    not needed), project onto its affine hull by least squares; keep the projections whose
    barycentric weights are >= 0; return the nearest.
    """
    d = len(x)
    best, best_d2 = None, np.inf
    for k in range(1, d + 2):
        for f in itertools.combinations(range(d + 1), k):
            a = s[f[0]]
            edges = (s[list(f[1:])] - a).T  # (d, k-1)
            w, rank = np.zeros(0), 0
            if k > 1:
                w, _, rank, _ = np.linalg.lstsq(edges, x - a, rcond=None)
            if rank < k - 1:
                continue
            if np.any(w < 0) or w.sum() > 1:
                continue
            y = a + edges @ w
            if np.sum((x - y) ** 2) < best_d2:
                best, best_d2 = y, np.sum((x - y) ** 2)
    return best


def reference_all(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.array([reference_project(xi, si) for xi, si in zip(x, s)])


def random_simplices(rng, n: int, d: int, thin: float = 1.0, k_thin: int = 1) -> np.ndarray:
    """``(n, d+1, d)`` random simplices, positively ordered, mean edge length 1.

    ``thin < 1`` squashes each by that factor along ``k_thin`` random orthogonal directions:
    a flat sliver (``k_thin=1``) or, in 3D, a needle (``k_thin=2``).
    """
    s = rng.normal(size=(n, d + 1, d))
    if thin != 1.0:
        q = np.linalg.qr(rng.normal(size=(n, d, d)))[0][:, :, :k_thin]  # orthonormal columns
        coef = np.einsum("nkj,nji->nki", s - s.mean(1, keepdims=True), q)
        s = s - (1 - thin) * np.einsum("nki,nji->nkj", coef, q)
    det = np.linalg.det(s[:, 1:] - s[:, :1])
    s[det < 0, :2] = s[det < 0, 1::-1]
    pairs = itertools.combinations(range(d + 1), 2)
    size = np.mean([np.linalg.norm(s[:, i] - s[:, j], axis=-1) for i, j in pairs], axis=0)
    return s / size[:, None, None]


def kuhn_simplices(rng, n: int, d: int) -> np.ndarray:
    """Random ones of the d! Kuhn simplices of the unit cube (the volume-grid tessellation),
    corners 0, e_p0, e_p0 + e_p1, ..., positively ordered, scaled to mean edge length 1."""
    s = np.zeros((n, d + 1, d))
    for i in range(n):
        p = rng.permutation(d)
        for j in range(d):
            s[i, j + 1] = s[i, j]
            s[i, j + 1, p[j]] = 1
    det = np.linalg.det(s[:, 1:] - s[:, :1])
    s[det < 0, :2] = s[det < 0, 1::-1]
    pairs = itertools.combinations(range(d + 1), 2)
    return s / np.mean([np.linalg.norm(s[0, i] - s[0, j]) for i, j in pairs])


def sample_points(rng, s: np.ndarray, case: str) -> np.ndarray:
    """One point per simplex (mean edge length 1), of the kind ``case``:

    - ``inside``: uniform in the simplex;
    - ``face``: on a random facet, moved outwards along its normal by up to 0.2;
    - ``edge`` / ``corner``: a random point of an edge / a corner, moved by up to 0.2 in a
      random direction (some end up inside);
    - ``far``: at distance 2 to 20 from the centroid, random direction.
    """
    n, k, d = s.shape
    rows = np.arange(n)

    def offset(lo, hi):
        v = rng.normal(size=(n, d))
        return rng.uniform(lo, hi, (n, 1)) * v / np.linalg.norm(v, axis=1, keepdims=True)

    if case == "inside":
        return np.einsum("nk,nkd->nd", rng.dirichlet(np.ones(k), n), s)
    if case == "face":
        j = rng.integers(k, size=n)
        lam = rng.dirichlet(np.ones(k), n)
        lam[rows, j] = 0
        lam /= lam.sum(1, keepdims=True)
        inv = np.linalg.inv(s[:, 1:] - s[:, :1])  # column i: gradient of lam_{i+1}
        grads = np.concatenate([-inv.sum(2, keepdims=True), inv], axis=2)
        outward = -grads[rows, :, j]
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        return np.einsum("nk,nkd->nd", lam, s) + rng.uniform(0, 0.2, (n, 1)) * outward
    if case == "edge":
        ij = np.argsort(rng.uniform(size=(n, k)), axis=1)[:, :2]
        t = rng.uniform(size=(n, 1))
        return (1 - t) * s[rows, ij[:, 0]] + t * s[rows, ij[:, 1]] + offset(0, 0.2)
    if case == "corner":
        return s[rows, rng.integers(k, size=n)] + offset(0, 0.2)
    if case == "far":
        return s.mean(1) + offset(2, 20)
    raise ValueError(case)


def sample_all(rng, d: int, n: int, **simplex_kw) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points of every case in ``CASES``, each with its own random simplex."""
    s = random_simplices(rng, n * len(CASES), d, **simplex_kw)
    x = np.concatenate([sample_points(rng, s[i * n : (i + 1) * n], c) for i, c in enumerate(CASES)])
    return x, s


SHAPES = {  # name: keyword arguments of random_simplices
    "regular": {},
    "flat_1e-3": {"thin": 1e-3},
    "flat_1e-6": {"thin": 1e-6},
    "needle_1e-4": {"thin": 1e-4, "k_thin": 2},
}

# --- calling project with few compilations --------------------------------------------------


def run(x, s, **kw) -> np.ndarray:
    """``project`` on ``x, s`` padded to a multiple of 1024 points: one compilation per
    configuration instead of one per size (XLA takes ~1 s per compilation)."""
    return _padded(lambda x, s: project(x, s, **kw), x, s)


def grad_sum(x, s, margin=0.0, method="exact") -> np.ndarray:
    """The gradient of ``project(x, s, ...).sum()`` with respect to ``x`` (padded too)."""
    return _padded(_grad_fn(margin, method), x, s)


@functools.cache
def _grad_fn(margin, method):  # jitted as a whole: one compilation, not two
    return jax.jit(jax.grad(lambda x, s: project(x, s, margin=margin, method=method).sum()))


def _padded(f, x, s) -> np.ndarray:
    """``f(x, s)`` with ``x, s`` padded (by repeating the first row) to a multiple of 1024."""
    n = len(x)
    m = -(-n // 1024) * 1024

    def pad(a):
        return np.concatenate([a, np.broadcast_to(a[:1], (m - n, *a.shape[1:]))])

    return np.asarray(f(pad(x), pad(s)))[:n]


def bary(x, s) -> np.ndarray:
    """``barycentric``, padded like ``run``."""
    return _padded(barycentric, x, s)


def facet_distances(y: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``(n, d+1)`` signed distances of ``y`` to the facet planes, positive inside: unlike
    barycentric coordinates, not inflated by the thinness of the simplex."""
    lam = bary(y, s)
    inv = np.linalg.inv(s[:, 1:] - s[:, :1])  # column i: gradient of lam_{i+1}
    grads = np.concatenate([-inv.sum(2, keepdims=True), inv], axis=2)
    return lam / np.linalg.norm(grads, axis=1)


# --- the exact projection ------------------------------------------------------------------


def test_reference_agrees_with_a_qp_solver():
    """The reference itself, against scipy's SLSQP on the weights (w >= 0, sum w = 1)."""
    rng = np.random.default_rng(10)
    for d in (2, 3):
        x, s = sample_all(rng, d, 6)
        for xi, si in zip(x, s):
            res = scipy.optimize.minimize(
                lambda w: np.sum((w @ si - xi) ** 2),
                np.full(d + 1, 1 / (d + 1)),
                jac=lambda w: 2 * si @ (w @ si - xi),
                method="SLSQP",
                bounds=[(0, 1)] * (d + 1),
                constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1}],
                options={"ftol": 1e-12, "maxiter": 500},
            )
            assert res.success
            # SLSQP converges to ~1e-7 in the weights; the reference is exact to rounding.
            np.testing.assert_allclose(reference_project(xi, si), res.x @ si, atol=1e-5)


@pytest.mark.parametrize(
    "d, shape", [(d, k) for d in (2, 3) for k in SHAPES if d == 3 or "needle" not in k]
)
def test_exact_matches_reference(d, shape):
    """750 cases per dimension and shape: 2250 in 2D, 3000 in 3D."""
    rng = np.random.default_rng([d, list(SHAPES).index(shape)])
    x, s = sample_all(rng, d, 150, **SHAPES[shape])
    y = run(x, s)
    # Tolerance: both sides work in float64 on coordinates of size <= ~20; rounding is
    # amplified by the conditioning of thin simplices (aspect down to 1e-6). Observed: up to
    # 1e-15 for regular simplices, 1e-14 for flat, 1e-12 for needles (relative to `scale`).
    # 1e-9 leaves room for that, and is far below a real mistake (a wrong face or a wrong
    # formula is off by >~1e-3 on these samples).
    scale = 1 + np.abs(x - s[:, 0]).max(1, keepdims=True)
    err = np.abs(y - reference_all(x, s)) / scale
    assert err.max() <= 1e-9, err.max()

    # Independently of the reference: y is in the simplex, and is the projection, i.e.
    # (x - y) . (c_j - y) <= 0 for every corner c_j.
    assert facet_distances(y, s).min() >= -1e-10  # rounding, in the thinnest simplices
    vi = np.einsum("nd,nkd->nk", x - y, s - y[:, None])
    assert vi.max() <= 1e-9 * scale.max() ** 2


def test_inside_points_unchanged_bit_for_bit():
    rng = np.random.default_rng(2)
    for d in (2, 3):
        s = random_simplices(rng, 1000, d)
        x = sample_points(rng, s, "inside")
        for method in ("exact", "thesis"):
            np.testing.assert_array_equal(run(x, s, method=method), x)


def test_float32_far_from_origin():
    """Unit simplices around (1000, 1000, 1000): float32 keeps ~1e-4 of the simplex size.

    The float32 spacing at 1000 is 6e-5, so rounding the result alone costs up to 3e-5 per
    coordinate (observed max: 3.5e-5); everything before that is done relative to corner 0,
    in numbers of the simplex' size. Compared with the float64 projection of the same
    (float32) input."""
    rng = np.random.default_rng(3)
    for d in (2, 3):
        x, s = sample_all(rng, d, 100)
        x32, s32 = (x + 1000).astype(np.float32), (s + 1000).astype(np.float32)
        y32 = run(x32, s32)
        assert y32.dtype == np.float32
        ref = reference_all(x32.astype(np.float64), s32.astype(np.float64))
        assert np.abs(y32.astype(np.float64) - ref).max() <= 1e-4


def test_dtype_jit_and_orientation():
    rng = np.random.default_rng(4)
    jitted = jax.jit(project, static_argnames=("margin", "method"))
    for d in (2, 3):
        x, s = sample_all(rng, d, 200)
        y = run(x, s)
        assert run(x.astype(np.float32), s).dtype == np.float32  # the dtype of x
        assert run(x, s.astype(np.float32)).dtype == np.float64
        if d == 2:  # (one compilation is enough)
            np.testing.assert_allclose(_padded(jitted, x, s), y, rtol=0, atol=1e-12)
        for kw in ({}, {"margin": 0.05}, {"method": "thesis"}):
            flipped = s[:, [1, 0, *range(2, d + 1)]]  # negatively ordered
            np.testing.assert_allclose(run(x, flipped, **kw), run(x, s, **kw), atol=1e-12)


# --- margin --------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_margin(d):
    rng = np.random.default_rng(5 + d)
    x, s = sample_all(rng, d, 60)
    for margin in (0.01, 0.1, 0.9 / (d + 1)):
        y = run(x, s, margin=margin)
        assert bary(y, s).min() >= margin - 1e-12
        g = s.mean(1, keepdims=True)
        shrunk = g + (1 - (d + 1) * margin) * (s - g)
        np.testing.assert_allclose(y, reference_all(x, shrunk), rtol=0, atol=1e-9)
        np.testing.assert_allclose(y, run(x, shrunk), rtol=0, atol=1e-12)
        ythesis = run(x, s, margin=margin, method="thesis")
        np.testing.assert_allclose(  # the thesis method bounds to the same shrunk simplex
            ythesis, run(x, shrunk, method="thesis"), rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("d", [2, 3])
def test_margin_zero_is_the_closed_simplex(d):
    """Corners, edge midpoints and facet centroids are kept with margin 0 and moved inwards
    to barycentric coordinate >= margin otherwise."""
    rng = np.random.default_rng(7)
    s0 = random_simplices(rng, 1, d)[0]
    faces = [f for k in range(1, d + 1) for f in itertools.combinations(range(d + 1), k)]
    pts = [s0[list(f)].mean(0) for f in faces]
    x, s = np.array(pts), np.broadcast_to(s0, (len(pts), d + 1, d))
    for method in ("exact", "thesis"):
        np.testing.assert_allclose(run(x, s, method=method), x, atol=1e-12)
        y = run(x, s, margin=0.05, method=method)
        assert bary(y, s).min() >= 0.05 - 1e-12
        assert np.abs(y - x).max(1).min() > 1e-3


@pytest.mark.parametrize("d", [2, 3])
def test_margin_validation(d):
    x, s = np.zeros((1, d)), np.concatenate([np.zeros((1, 1, d)), np.eye(d)[None]], axis=1)
    for bad in (-0.01, 1 / (d + 1), 0.5):
        with pytest.raises(ValueError, match="margin must satisfy"):
            project(x, s, margin=bad)
    assert np.all(np.isfinite(run(x, s, margin=0.999 / (d + 1))))


def test_bad_input():
    s2, s3 = np.zeros((4, 3, 2)), np.zeros((4, 4, 3))
    with pytest.raises(ValueError, match=r"x must have shape \(n, d\)"):
        project(np.zeros(4), s2)
    with pytest.raises(ValueError, match="d = 2 or 3"):
        project(np.zeros((4, 4)), np.zeros((4, 5, 4)))
    with pytest.raises(ValueError, match="simplices must have shape"):
        project(np.zeros((4, 2)), s3)
    with pytest.raises(ValueError, match="simplices must have shape"):
        project(np.zeros((5, 3)), s3)
    with pytest.raises(ValueError, match="method must be one of"):
        project(np.zeros((4, 3)), s3, method="clip")
    with pytest.raises(ValueError, match="simplices must have shape"):
        barycentric(np.zeros((4, 3)), s2)


def test_barycentric():
    rng = np.random.default_rng(8)
    for d in (2, 3):
        x, s = sample_all(rng, d, 20)
        lam = bary(x, s)
        a = np.concatenate([np.transpose(s, (0, 2, 1)), np.ones((len(s), 1, d + 1))], axis=1)
        b = np.concatenate([x, np.ones((len(x), 1))], axis=1)
        ref = np.linalg.solve(a, b[..., None])[..., 0]
        np.testing.assert_allclose(lam, ref, atol=1e-12)
        np.testing.assert_allclose(lam.sum(1), 1, atol=1e-12)


# --- gradients -----------------------------------------------------------------------------


def _exact_boundary_points(d: int) -> tuple[np.ndarray, np.ndarray, int]:
    """A simplex with corners 0 and 2 e_i; first its corners and points exactly (in binary)
    on each edge and facet, then points inside and outside next to them. Returns the points,
    their simplices and the number of points exactly on the boundary."""
    s0 = np.concatenate([np.zeros((1, d)), 2 * np.eye(d)])
    weights = {1: [1.0], 2: [0.5, 0.5], 3: [0.25, 0.25, 0.5]}
    faces = [f for k in range(1, d + 1) for f in itertools.combinations(range(d + 1), k)]
    on = np.array([np.dot(weights[len(f)], s0[list(f)]) for f in faces])
    g = s0.mean(0)
    x = np.concatenate([on, g + 0.5 * (on - g), g + 3 * (on - g)])
    return x, np.broadcast_to(s0, (len(x), d + 1, d)), len(on)


@pytest.mark.parametrize("d", [2, 3])
def test_gradients_finite(d):
    rng = np.random.default_rng(9)
    xb, sb, n_on = _exact_boundary_points(d)
    lam = bary(xb, sb)
    assert np.all(np.any(lam[:n_on] == 0, axis=1))  # exactly on the boundary
    xr, sr = sample_all(rng, d, 20)
    xt, st = sample_all(rng, d, 20, thin=1e-6)
    for x, s in ((xb, sb), (xr, sr), (xt, st)):
        # (each configuration costs an XLA compilation of ~1 s, hence not all combinations)
        for kw, dtype in [
            ({}, np.float64),
            ({"margin": 0.05}, np.float64),
            ({"method": "thesis"}, np.float64),
            ({}, np.float32),
        ]:
            g = grad_sum(x.astype(dtype), s.astype(dtype), **kw)
            assert np.all(np.isfinite(g)), (kw, dtype)


@pytest.mark.parametrize("d", [2, 3])
def test_jacobian_matches_finite_differences(d):
    """At generic points the exact projection is smooth: I inside, I - n n^T on a facet,
    the projector onto the edge direction on an edge, 0 at a corner."""
    rng = np.random.default_rng(11)
    x, s = sample_all(rng, d, 20)
    h, jac = 1e-6, np.zeros((len(x), d, d))
    for i in range(d):
        dx = np.zeros(d)
        dx[i] = h
        jac[:, :, i] = _padded(lambda x, s: _jvp(x, s, jnp.asarray(dx / h)), x, s)
        fd = (run(x + dx, s) - run(x - dx, s)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, i], fd, atol=1e-6)
    ranks = np.round(np.trace(jac, axis1=1, axis2=2)).astype(int)  # projector: trace = rank
    assert set(ranks) == set(range(d + 1))  # every kind of face occurs


@pytest.mark.parametrize("d", [2, 3])
def test_nan_guards_at_degenerate_input(d):
    """Each zero-denominator guard, at exactly the input that makes the denominator 0."""
    r = jnp.ones((1, d))
    a = jnp.zeros((1, d))
    # _onto_segment: a zero-length edge (u . u == 0).
    (y, ok), g = _value_and_grad(lambda r: _onto_segment(r, a, a), r)
    assert not ok[0] and np.all(np.isfinite(y)) and np.all(np.isfinite(g))
    # _barycentric_rel: a flat simplex (det == 0).
    e = jnp.zeros((1, d + 1, d)).at[0, :, 0].set(jnp.arange(d + 1.0))  # corners on a line
    (lam, nonflat), g = _value_and_grad(lambda r: _barycentric_rel(r, e), r)
    assert not nonflat[0] and np.all(np.isfinite(lam)) and np.all(np.isfinite(g))
    if d == 3:  # _onto_triangle: three collinear corners (|u x v| == 0).
        b, c = jnp.asarray([[1.0, 0, 0]]), jnp.asarray([[2.0, 0, 0]])
        (y, ok), g = _value_and_grad(lambda r: _onto_triangle(r, a, b, c), r)
        assert not ok[0] and np.all(np.isfinite(y)) and np.all(np.isfinite(g))

    # End to end: simplices with coincident corners, collinear corners, all corners flat.
    rng = np.random.default_rng(12)
    good = random_simplices(rng, 1, d)[0]
    degenerate = []
    bad = good.copy()
    bad[1] = bad[0]  # coincident corners
    degenerate.append(bad)
    bad = good.copy()
    bad[2] = 2 * bad[1] - bad[0]  # collinear corners 0, 1, 2 (in 2D: the whole triangle)
    degenerate.append(bad)
    if d == 3:
        bad = good.copy()
        bad[3] = bad[0] + 0.3 * (bad[1] - bad[0]) + 0.5 * (bad[2] - bad[0])  # coplanar
        degenerate.append(bad)
    for s0 in degenerate:
        s = np.broadcast_to(s0, (30, d + 1, d))
        x = s0.mean(0) + rng.normal(size=(30, d))
        np.testing.assert_allclose(run(x, s), reference_all(x, s), atol=1e-9)
        for method in ("exact", "thesis"):
            assert np.all(np.isfinite(run(x, s, method=method)))
            assert np.all(np.isfinite(grad_sum(x, s, method=method)))
        assert np.all(np.isfinite(bary(x, s)))


@jax.jit
def _jvp(x, s, dx):
    """Column ``dx`` of each point's Jacobian (the points are independent)."""
    return jax.jvp(lambda x: project(x, s), (x,), (jnp.broadcast_to(dx, x.shape),))[1]


def _value_and_grad(f, r):
    """``f(r)`` and the gradient of the sum of its first (float) output."""
    return jax.jit(f)(r), np.asarray(jax.jit(jax.grad(lambda r: f(r)[0].sum()))(r))


# --- the thesis' bounding ------------------------------------------------------------------

KUHN = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1]])  # 1 >= x >= y >= z >= 0


def test_thesis_two_passes_can_end_outside_in_3d():
    """A concrete counterexample to "run the bounding a second time, which will pick up all
    possible violations". In the Kuhn tetrahedron 1 >= x >= y >= z >= 0, the point
    (-0.1, -0.2, -0.3) violates only z >= 0: pass 1 projects onto z = 0, giving
    (-0.1, -0.2, 0); that is on z = 0 and violates y >= z, so pass 2 projects onto the line
    y = z = 0, giving (-0.1, 0, 0), which violates x >= y. A third pass gives the corner."""
    x, s = np.array([[-0.1, -0.2, -0.3]]), KUHN[None]
    y = run(x, s, method="thesis")
    np.testing.assert_allclose(y, [[-0.1, 0, 0]], atol=1e-15)
    assert bary(y, s).min() == pytest.approx(-0.1)
    np.testing.assert_allclose(run(x, s), [[0, 0, 0]], atol=1e-15)
    third = _padded(lambda x, s: _thesis_passes(x, s, 3), x, s)
    np.testing.assert_allclose(third, [[0, 0, 0]], atol=1e-15)


def test_thesis_properties():
    """What does hold: d passes land inside (the violated set grows by one per pass that
    moves the point, and d violated facets give a corner): so two passes do in 2D, and
    three in 3D. Points inside are never moved (tested above), and when the thesis' point
    is inside it is never nearer than the exact projection."""
    rng = np.random.default_rng(13)
    for d in (2, 3):
        for kw in ({}, {"thin": 1e-6}):
            x, s = sample_all(rng, d, 200, **kw)
            yt = run(x, s, method="thesis")
            inward = facet_distances(yt, s).min(1)
            if d == 2:
                assert inward.min() >= -1e-9  # rounding, in the thinnest simplices
            elif not kw:
                assert np.mean(inward < -1e-3) > 0.005  # two passes are not enough in 3D
            if d == 3:  # (in 2D, d passes are what project does)
                y3 = _padded(lambda x, s: _thesis_passes(x, s, 3), x, s)
                assert facet_distances(y3, s).min() >= -1e-9
            ye = run(x, s)
            inside = inward >= 0
            de = np.linalg.norm(x - ye, axis=1)
            dt = np.linalg.norm(x - yt, axis=1)
            assert np.all(dt[inside] >= de[inside] - 1e-12)
            assert np.mean(dt - de > 1e-3) > 0.01  # and it is often not the closest point
            # Observed on these samples (and in thesis_statistics' 20000 per case): in 2D the
            # result differs from the exact one only when two sides were violated; in 3D it
            # ends outside only when exactly one facet was violated (pass 2 then projects
            # onto an edge's line, beyond the edge).
            violated = np.sum(bary(x, s) < 0, axis=1)
            if d == 2:
                assert np.all(np.abs(yt - ye)[violated == 1] <= 1e-9)
            else:
                assert np.all(violated[inward < -1e-9] == 1)


@functools.partial(jax.jit, static_argnums=2)
def _thesis_passes(x, s, passes: int):
    """``passes`` passes of the thesis' bounding (``project`` does two)."""
    return _thesis_rel(x - s[:, 0], s - s[:, :1], passes) + s[:, 0]


def thesis_statistics(n: int = 20000, seed: int = 0) -> list[dict]:
    """Two-pass thesis bounding vs the exact projection, ``n`` points per case and shape.

    Simplices: ``random`` (Gaussian corners) or ``kuhn`` (cube-grid simplices), mean edge
    length 1, so distances are in units of it. Per row: the fraction of points already
    inside; the fraction where the thesis' result is outside (a barycentric coordinate
    < -1e-9) and its most negative barycentric coordinate; the fraction where it differs
    from the exact projection (by > 1e-9), and the max and mean distance between the two;
    in 3D, the fraction outside after a third pass.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for shape in ("random", "kuhn"):
        for d in (2, 3):
            for case in CASES:
                s = random_simplices(rng, n, d) if shape == "random" else kuhn_simplices(rng, n, d)
                x = sample_points(rng, s, case)
                yt = run(x, s, method="thesis")
                dist = np.linalg.norm(yt - run(x, s), axis=1)
                lam = bary(yt, s).min(1)
                row = dict(shape=shape, d=d, case=case, x_inside=np.mean(bary(x, s).min(1) >= 0))
                row.update(outside=np.mean(lam < -1e-9), worst_lam=lam.min())
                row.update(not_exact=np.mean(dist > 1e-9), max_dist=dist.max())
                row.update(mean_dist=dist.mean(), outside_3=np.nan)
                if d == 3:
                    y3 = _padded(lambda x, s: _thesis_passes(x, s, 3), x, s)
                    row.update(outside_3=np.mean(bary(y3, s).min(1) < -1e-9))
                rows.append(row)
    return rows


def test_thesis_statistics_small():
    rows = {(r["shape"], r["d"], r["case"]): r for r in thesis_statistics(n=300, seed=1)}
    for (shape, d, case), r in rows.items():
        if d == 2 or case == "inside":
            assert r["outside"] == 0
        if case == "inside":
            assert r["max_dist"] == 0
        if d == 3:
            assert r["outside_3"] == 0
    assert rows["random", 3, "far"]["outside"] > 0


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    head = ["simplices", "d", "case", "x inside", "outside", "worst lam", "not exact"]
    print("| " + " | ".join(head + ["max dist", "mean dist", "outside, 3 passes"]) + " |")
    print("|---" * (len(head) + 3) + "|")
    for r in thesis_statistics():
        print(
            f"| {r['shape']} | {r['d']} | {r['case']} | {100 * r['x_inside']:.1f} % | "
            f"{100 * r['outside']:.2f} % | {r['worst_lam']:.3g} | {100 * r['not_exact']:.1f} % | "
            f"{r['max_dist']:.3g} | {r['mean_dist']:.3g} | "
            + ("-" if r["d"] == 2 else f"{100 * r['outside_3']:.2f} %")
            + " |"
        )


def test_float64_input_gives_float64_without_global_x64():
    s = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]], float) + 1000.0
    x = np.array([[1000.1, 1000.2, 1000.3]])
    with jax.enable_x64(False):
        lam = dmtjax.barycentric(x, s)
        y = dmtjax.project(x - [0.5, 0, 0], s, margin=1e-3)
        assert jnp.zeros(1).dtype == jnp.float32  # the global mode is untouched
    assert lam.dtype == np.float64 and y.dtype == np.float64
    np.testing.assert_allclose(lam, [[0.4, 0.1, 0.2, 0.3]], atol=1e-12)
