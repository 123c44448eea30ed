import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dmtjax
from dmtjax._smoothing.projection import prepare, project_prepared


def brute_force(x, s):
    """Closest point by enumerating every face's affine hull (plain NumPy, lstsq)."""
    import itertools

    k = len(s)
    best, by = np.inf, None
    for m in range(1, k + 1):
        for f in itertools.combinations(range(k), m):
            c = s[list(f)]
            a = (c[1:] - c[0]).T
            if m == 1:
                y = c[0]
            else:
                t = np.linalg.lstsq(a, x - c[0], rcond=None)[0]
                lam = np.r_[1 - t.sum(), t]
                if lam.min() < 0:
                    continue
                y = c[0] + a @ t
            dist = np.sum((y - x) ** 2)
            if dist < best - 1e-15:
                best, by = dist, y
    return by


@pytest.mark.parametrize("d", [2, 3])
def test_matches_brute_force(d):
    rng = np.random.default_rng(d)
    s = rng.standard_normal((400, d + 1, d))
    s = s[np.abs(np.linalg.det(s[:, 1:] - s[:, :1])) > 1e-2]
    x = rng.standard_normal((len(s), d)) * 2
    got = np.asarray(project_prepared(jnp.asarray(x), prepare(s)))
    ref = np.array([brute_force(xi, si) for xi, si in zip(x, s)])
    np.testing.assert_allclose(got, ref, atol=1e-9)  # float64: lstsq vs closed forms


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("margin", [0.0, 0.01])
def test_matches_project(d, margin):
    rng = np.random.default_rng(10 + d)
    s = rng.standard_normal((5000, d + 1, d))
    s = s[np.abs(np.linalg.det(s[:, 1:] - s[:, :1])) > 1e-3]
    x = np.concatenate([rng.standard_normal((len(s) // 2, d)) * 3,
                        np.einsum("nk,nkd->nd", rng.dirichlet(np.ones(d + 1), len(s) - len(s) // 2),
                                  s[len(s) // 2:])])
    got = np.asarray(project_prepared(jnp.asarray(x), prepare(s, margin)))
    np.testing.assert_allclose(got, np.asarray(dmtjax.project(x, s, margin=margin)), atol=1e-10)
    lam = np.asarray(dmtjax.barycentric(got, s))
    assert lam.min() >= margin - 1e-10


def test_float32_far_from_origin():
    rng = np.random.default_rng(3)
    s = 1000 + rng.standard_normal((2000, 4, 3))
    x = 1000 + rng.standard_normal((2000, 3)) * 2
    ref = np.asarray(project_prepared(jnp.asarray(x), prepare(s)))
    p32 = prepare(s, 0.0, np.float32)
    got = np.asarray(project_prepared(jnp.asarray(x, jnp.float32), p32))
    assert got.dtype == np.float32
    # float32 spacing at 1000 is 6e-5: the result is as good as its representation.
    assert np.abs(got - ref).max() < 5e-4


def orthoschemes(rng, n, d):
    """Random orthoschemes: a random rotation of a path of orthogonal steps of random
    lengths, corners shuffled, far from the origin."""
    q = np.linalg.qr(rng.standard_normal((n, d, d)))[0]
    steps = q * rng.uniform(0.2, 3.0, (n, d, 1))
    path = np.concatenate([np.zeros((n, 1, d)), np.cumsum(steps, axis=1)], axis=1)
    path += rng.uniform(-50, 50, (n, 1, d))
    order = rng.permuted(np.tile(np.arange(d + 1), (n, 1)), axis=1)
    return np.take_along_axis(path, order[..., None], axis=1)


def kuhn_simplices(shape, spacing):
    """Every Kuhn simplex of a small lattice with anisotropic spacing."""
    from dmtjax._extraction.tessellate import kuhn

    cells = np.indices(shape).reshape(len(shape), -1).T
    _, simplices, _ = kuhn(cells, tuple(n + 1 for n in shape))
    return simplices * spacing


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("margin", [0.0, 0.01])
def test_orthoscheme_matches_general(d, margin):
    rng = np.random.default_rng(20 + d)
    s = np.concatenate([orthoschemes(rng, 3000, d),
                        kuhn_simplices((4,) * d, np.array([0.7, 1.3, 2.1][:d]))])
    p = prepare(s, margin)
    assert type(p).__name__ == "Orthoscheme"
    g = s.mean(axis=1)
    x = np.concatenate([g[: len(s) // 2] + 3 * rng.standard_normal((len(s) // 2, d)),
                        np.einsum("nk,nkd->nd", rng.dirichlet(np.ones(d + 1), len(s) - len(s) // 2),
                                  s[len(s) // 2:])])
    got = np.asarray(project_prepared(jnp.asarray(x), p))
    np.testing.assert_allclose(got, np.asarray(dmtjax.project(x, s, margin=margin)), atol=1e-10)
    # Points already inside (the shrunk simplex) come back bit for bit.
    lam = np.asarray(dmtjax.barycentric(x, s))
    inside = lam.min(axis=1) > margin + 1e-9
    assert inside.sum() > 100 and np.array_equal(got[inside], x[inside])


def test_kind_per_simplex_and_split():
    rng = np.random.default_rng(5)
    ortho = orthoschemes(rng, 300, 3)
    other = rng.standard_normal((200, 4, 3))
    other = other[np.abs(np.linalg.det(other[:, 1:] - other[:, :1])) > 1e-2]
    from dmtjax._smoothing.projection import orthoscheme_paths

    assert (orthoscheme_paths(ortho)[:, 0] >= 0).all()
    assert (orthoscheme_paths(other)[:, 0] < 0).all()
    # A skewed lattice simplex is no orthoscheme.
    skew = kuhn_simplices((2, 2, 2), 1.0) @ np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]])
    assert (orthoscheme_paths(skew)[:, 0] < 0).all()
    order = rng.permutation(len(ortho) + len(other))
    s = np.concatenate([ortho, other])[order]
    p = prepare(s, 0.01)
    assert type(p).__name__ == "Split"
    x = s.mean(axis=1) + 2 * rng.standard_normal((len(s), 3))
    ref = np.asarray(dmtjax.project(x, s, margin=0.01))
    np.testing.assert_allclose(np.asarray(p.project(jnp.asarray(x))), ref, atol=1e-10)
    # Corners: the shrunk simplices, up to corner order.
    g = s.mean(axis=1, keepdims=True)
    shrunk = g + (1 - 4 * 0.01) * (s - g)
    np.testing.assert_allclose(np.sort(np.asarray(p.corners()), axis=1), np.sort(shrunk, axis=1),
                               atol=1e-12)
    # The least g . v over the corners (the Frank-Wolfe gap's), against the corners in NumPy.
    grad = rng.standard_normal((len(s), 3))
    np.testing.assert_allclose(np.asarray(p.min_dot(jnp.asarray(grad))),
                               np.einsum("nd,nkd->nk", grad, shrunk).min(axis=1), atol=1e-12)
    # A subset (as Gauss-Seidel takes by colour class) projects as the whole does.
    rows = np.flatnonzero(rng.random(len(s)) < 0.3)
    np.testing.assert_allclose(np.asarray(p.take(rows).project(jnp.asarray(x[rows]))), ref[rows],
                               atol=1e-10)


def test_orthoscheme_gradient_and_traced_simplices():
    import jax

    rng = np.random.default_rng(6)
    s = kuhn_simplices((2, 2, 2), 1.0)
    x = s.mean(axis=1) + rng.standard_normal((len(s), 3))
    p = prepare(s, 1e-3)
    g = jax.grad(lambda y: jnp.sum(p.project(y) ** 2))(jnp.asarray(x))
    assert np.isfinite(np.asarray(g)).all()
    # Under differentiation with respect to the simplices the general formula is used:
    # the gradient matches finite differences in a direction that breaks orthogonality.
    ds = rng.standard_normal(s.shape)

    def f(t):
        return jnp.sum(project_prepared(jnp.asarray(x), prepare(jnp.asarray(s) + t * ds)) ** 2)

    h = 1e-6
    fd = (f(h) - f(-h)) / (2 * h)
    np.testing.assert_allclose(float(jax.grad(f)(0.0)), float(fd), rtol=1e-5)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_compiled_preparation_is_the_numpy_one(d, dtype):
    # _orthoscheme_rows against orthoscheme_paths + shrink + _orthoscheme, bit for bit:
    # random orthoschemes, lattice simplices (anisotropic) and general simplices, mixed.
    from dmtjax._smoothing.projection import _orthoscheme, orthoscheme_paths, shrink

    rng = np.random.default_rng(7 + d)
    lattice = kuhn_simplices((3,) * d, np.array([0.7, 1.3, 2.0][:d]))
    other = rng.standard_normal((50, d + 1, d))
    s = np.concatenate([orthoschemes(rng, 100, d), lattice, other])[rng.permutation(
        100 + len(lattice) + 50)]
    p = prepare(s, 0.01, dtype)
    paths = orthoscheme_paths(s)
    found = paths[:, 0] >= 0
    assert found.sum() >= 100 + len(lattice) and type(p).__name__ == "Split"
    np.testing.assert_array_equal(np.sort(np.asarray(p.index[0])), np.flatnonzero(found))
    shrunk = shrink(s.astype(dtype), 0.01)[found]
    ref = _orthoscheme(np.take_along_axis(shrunk, paths[found][:, :, None], axis=1))
    for got, want in zip(jax.tree.leaves(p.parts[0]), jax.tree.leaves(ref)):
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, want)
