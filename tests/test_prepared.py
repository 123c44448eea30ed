import jax.numpy as jnp
import numpy as np
import pytest

import dmtjax
from dmtjax._prepared import prepare, project_prepared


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
