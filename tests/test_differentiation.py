"""Gradients of final criterion values with respect to the inputs, against central finite
differences: through relax (unrolled) and through optimize (implicit, at the projected
fixed point)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ball, grid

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

    # Under jax.jit: one compilation of the loop and its gradient (eager, jax.grad compiles
    # the forward and the backward loop apart; test_relax_gradient_through_the_thesis_bounding
    # takes the eager path).
    gp, gt = jax.jit(jax.grad(f, argnums=(0, 1)))(jnp.asarray(pts), -0.01)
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


@pytest.fixture(scope="module")
def padded():
    """The default mesh of a volume (``pad=True``) whose surface the padding closes, and
    the volume's lattice points (C order: the mesh's corners index them)."""
    dens, _ = ball(6, radius=0.5)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    assert (np.asarray(mesh.corners) < 0).any()
    return mesh, grid(dens.shape)


def test_with_points_keeps_padding_corners_fixed(padded):
    mesh, pts = padded
    moved = mesh.with_points(pts)  # the same lattice: the same simplices, padding included
    np.testing.assert_array_equal(np.asarray(moved.simplices), np.asarray(mesh.simplices))
    shifted = np.asarray(mesh.with_points(pts + 0.25).simplices)
    pad = np.asarray(mesh.corners) < 0
    np.testing.assert_array_equal(shifted[pad], np.asarray(mesh.simplices)[pad])
    np.testing.assert_array_equal(shifted[~pad], np.asarray(mesh.simplices)[~pad] + 0.25)


def test_padded_volume_gradients_unrolled_and_implicit(padded):
    """Gradients w.r.t. the points of a padded volume: through relax (unrolled,
    checkpointed) and through optimize (implicit), against central differences, and
    against each other where both reach the energy's constrained minimum."""
    mesh, pts = padded
    rng = np.random.default_rng(1)
    # A fixed linear read-out (the energy itself would test little: at its optimum its
    # gradient is normal to the face, and the face's solve gets zero).
    w = jnp.asarray(rng.standard_normal(mesh.positions.shape))

    def relaxed(p):
        return jnp.vdot(w, dmtjax.relax(mesh.with_points(p), 400, record=()).mesh.positions)

    def optimised(p):
        r = dmtjax.optimize(mesh.with_points(p), "energy", solver="fista", max_steps=5000,
                            tol=1e-13, record=())
        return jnp.vdot(w, r.mesh.positions)

    g_relax = jax.jit(jax.grad(relaxed))(jnp.asarray(pts))  # (one compilation, as above)
    g_opt = jax.grad(optimised)(jnp.asarray(pts))
    dp = rng.standard_normal(pts.shape) * 1e-6
    np.testing.assert_allclose(float(jnp.vdot(g_relax, dp)), central(relaxed, pts, dp),
                               rtol=1e-5)
    np.testing.assert_allclose(float(jnp.vdot(g_opt, dp)), central(optimised, pts, dp),
                               rtol=1e-4)
    # 400 Jacobi steps converge to the minimum, and their derivative to the implicit one.
    np.testing.assert_allclose(np.asarray(g_relax), np.asarray(g_opt), rtol=1e-6,
                               atol=1e-6 * float(jnp.max(jnp.abs(g_opt))))
    # Points no corner reads (the lattice far from the surface) get nothing.
    used = np.zeros(len(pts), bool)
    used[np.asarray(mesh.corners)[np.asarray(mesh.corners) >= 0]] = True
    assert not np.asarray(g_opt)[~used].any() and np.asarray(g_opt)[used].any()


def test_relax_gradient_memory_grows_as_sqrt_k(padded):
    """The checkpointed segments: the compiled gradient's scratch memory (XLA's own
    count, nothing run) grows about as sqrt(k): 4x from 25 to 400 iterations, where
    every iteration's intermediates kept would grow it 16x."""
    mesh, _ = padded
    x0 = jnp.asarray(mesh.positions)

    def scratch(k):
        def f(x):
            return C.energy(dmtjax.relax(mesh.with_positions(x), k, record=()).mesh.positions,
                            mesh)
        return jax.jit(jax.grad(f)).lower(x0).compile().memory_analysis().temp_size_in_bytes

    assert scratch(400) < 6 * scratch(25)
