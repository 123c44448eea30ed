"""Gradients of final criterion values with respect to the inputs, against central finite
differences: through relax (unrolled) and through optimize (implicit, at the projected
fixed point)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dmtjax
from dmtjax import criteria as C


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.random((150, 3))
    dens = 0.32 - np.linalg.norm(pts - 0.5, axis=1)
    return pts, dmtjax.extract(pts, dens, t_in=0.0, t_out=-0.02), rng


def central(f, x, dx):
    """f(x + dx) - f(x - dx), halved: the directional derivative along dx, times |dx|."""
    return (f(x + dx) - f(x - dx)) / 2


def test_relax_gradient_wrt_points_and_iso(cloud):
    pts, mesh, rng = cloud

    def f(p, t_iso):
        r = dmtjax.relax(mesh.with_points(p), 10, record=())
        return C.energy(r.mesh.positions, mesh) + C.data(r.mesh.positions, mesh, t_iso)

    gp, gt = jax.grad(f, argnums=(0, 1))(jnp.asarray(pts), -0.01)
    dp = rng.standard_normal(pts.shape) * 1e-6
    fd = central(lambda p: f(p, -0.01), pts, dp)
    np.testing.assert_allclose(float(jnp.vdot(gp, dp)), fd, rtol=1e-5)
    np.testing.assert_allclose(float(gt), central(lambda t: f(pts, t), -0.01, 1e-6) / 1e-6,
                               rtol=1e-6)


def test_relax_gradient_through_the_thesis_bounding(cloud):
    pts, mesh, rng = cloud

    def f(p):
        r = dmtjax.relax(mesh.with_points(p), 5, projection="thesis", record=())
        return C.energy(r.mesh.positions, mesh)

    g = jax.grad(f)(jnp.asarray(pts))
    # A short difference step: the bounding is discontinuous where a point changes which
    # facets it violates, and here steps of 1e-6 already cross such a jump.
    dp = rng.standard_normal(pts.shape) * 1e-8
    np.testing.assert_allclose(float(jnp.vdot(g, dp)), central(f, pts, dp), rtol=1e-5)


def test_optimize_implicit_gradient(cloud):
    pts, mesh, rng = cloud

    def f(w, t_iso, p):
        crit = C.term("energy") + w * C.term("data", t_iso=t_iso)
        r = dmtjax.optimize(mesh.with_points(p), crit, max_steps=3000, tol=1e-12, record=())
        return C.energy(r.mesh.positions, mesh)

    w, t = 0.5, -0.01
    gw, gt, gp = jax.grad(f, argnums=(0, 1, 2))(w, t, jnp.asarray(pts))
    # Finite differences through a solve converged to 1e-12: agreement to ~1e-4 relative
    # (the active set is locally constant at these steps).
    np.testing.assert_allclose(float(gw), central(lambda a: f(a, t, pts), w, 1e-5) / 1e-5,
                               rtol=1e-4)
    np.testing.assert_allclose(float(gt), central(lambda a: f(w, a, pts), t, 1e-5) / 1e-5,
                               rtol=1e-4)
    dp = rng.standard_normal(pts.shape) * 1e-6
    np.testing.assert_allclose(float(jnp.vdot(gp, dp)), central(lambda p: f(w, t, p), pts, dp),
                               rtol=1e-3)
    assert float(gw) != 0.0  # the unconstrained condition grad E = 0 would give garbage here


def test_with_points_rejects_padding():
    mesh = dmtjax.extract_volume(np.ones((3, 3, 3)), t_in=0.5)  # padding closes it
    with pytest.raises(ValueError, match="padding"):
        mesh.with_points(np.zeros((10, 3)))
