"""Every bad input gets a ValueError naming the problem, before any work."""

import numpy as np
import pytest

import dmtjax

rng = np.random.default_rng(0)
P3 = rng.random((50, 3))
D = rng.random(50)


@pytest.mark.parametrize(
    "points, dens, kw, msg",
    [
        (P3, D[:10], {}, "shape"),
        (rng.random((50, 4)), D, {}, r"\(N, 2\) or \(N, 3\)"),
        (rng.random(50), D, {}, r"\(N, 2\) or \(N, 3\)"),
        (np.where(np.arange(150).reshape(50, 3) == 7, np.nan, P3), D, {}, "NaN"),
        (P3, np.where(np.arange(50) == 3, np.inf, D), {}, "NaN or inf"),
        (P3, D, dict(t_in=0.5, t_out=0.7), "t_out"),
        (P3, D, dict(t_in=0.5, t_max=0.2), "t_max"),
        (P3[:3], D[:3], {}, "too few"),
        (P3, D, dict(t_in=0.5, t_out=0.0), None),  # fine: no error
    ],
)
def test_extract_rejects(points, dens, kw, msg):
    kw = {"t_in": 0.5, **kw}
    if msg is None:
        dmtjax.extract(points, dens, **kw)
        return
    with pytest.raises(ValueError, match=msg):
        dmtjax.extract(points, dens, **kw)


def test_too_few_after_dropping_unknowns():
    with pytest.raises(ValueError, match="too few"):
        dmtjax.extract(P3[:6], np.array([0.0, 1, 0.5, 0.5, 0.5, 0.5]), t_in=0.9, t_out=0.1)


def test_collinear_and_coplanar():
    t = np.linspace(0, 1, 10)
    with pytest.raises(ValueError, match="collinear"):
        dmtjax.extract(np.stack([t, 2 * t], 1), np.r_[np.zeros(5), np.ones(5)], t_in=0.5)
    flat = np.column_stack([rng.random((20, 2)), np.zeros(20)])
    with pytest.raises(ValueError, match="coplanar"):
        dmtjax.extract(flat, rng.random(20), t_in=0.5)


def test_duplicates():
    p = np.vstack([P3, P3[:1]])
    with pytest.raises(ValueError, match="duplicate"):
        dmtjax.extract(p, np.r_[np.zeros(50), 1.0], t_in=0.5)
    d = np.r_[D, D[0]]
    m = dmtjax.extract(p, d, t_in=0.5)  # agreeing duplicates are merged
    assert m.n_vertices == dmtjax.extract(P3, D, t_in=0.5).n_vertices


def test_given_simplices():
    good = np.array([[0, 1, 2, 3]])
    with pytest.raises(ValueError, match="shape"):
        dmtjax.extract(P3, D, t_in=0.5, simplices=np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="out of range"):
        dmtjax.extract(P3, D, t_in=0.5, simplices=good + 100)
    p = P3.copy()
    p[3] = p[:3].mean(0)  # a flat tetrahedron
    with pytest.raises(ValueError, match="zero volume"):
        dmtjax.extract(p, D, t_in=0.5, simplices=good)
    tri = np.array([[0, 1, 2, 3], [0, 1, 2, 4], [0, 1, 2, 5]])
    with pytest.raises(ValueError, match="manifold"):
        dmtjax.extract(P3, D, t_in=0.5, simplices=tri)


@pytest.mark.parametrize(
    "vol, kw, msg",
    [
        (np.zeros(5), {}, "2D or 3D"),
        (np.zeros((3, 3, 3, 3)), {}, "2D or 3D"),
        (np.full((4, 4), np.nan), {}, "NaN"),
        (np.zeros((4, 4)), dict(spacing=0.0), "spacing"),
        (np.zeros((4, 4)), dict(spacing=(1.0, 2.0, 3.0)), "spacing"),
        (np.zeros((4, 4)), dict(origin=(0, np.nan)), "origin"),
        (np.zeros((4, 4)), dict(t_out=2.0), "t_out"),
        (np.zeros((1, 4)), dict(pad=False), "too small"),
    ],
)
def test_extract_volume_rejects(vol, kw, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.extract_volume(vol, **{"t_in": 1.0, **kw})


def test_with_positions_shape():
    m = dmtjax.extract(P3, D, t_in=0.5)
    with pytest.raises(ValueError, match="shape"):
        m.with_positions(np.zeros((1, 3)))


def test_surface_kind():
    m = dmtjax.extract(P3, D, t_in=0.5)
    with pytest.raises(ValueError, match="kind"):
        m.surface(kind="smooth")


def test_with_points_too_few():
    # JAX clamps out-of-range indices: points[:10] once gave a mesh, silently wrong.
    m = dmtjax.extract(P3, D, t_in=0.5)
    with pytest.raises(ValueError, match=r"shape \(N, 3\) with N >= 50"):
        m.with_points(P3[:10])
    with pytest.raises(ValueError, match="shape"):
        m.with_points(P3[:, :2])
    with pytest.raises(ValueError, match="densities"):
        m.with_points(P3, D[:10])


def test_thresholds_must_be_real():
    with pytest.raises(ValueError, match="t_in must be a finite number"):
        dmtjax.extract(P3, D, t_in=1j)
    with pytest.raises(ValueError, match="t_max must be a finite number"):
        dmtjax.extract_volume(np.zeros((4, 4)), t_in=0.5, t_max=True)


def test_empty_volume():
    with pytest.raises(ValueError, match="empty"):
        dmtjax.extract_volume(np.zeros((0, 4)), t_in=0.5)


def test_point_inclusion_rejects():
    closed = dmtjax.extract_volume(np.ones((3, 3)), t_in=0.5)
    g = np.indices((3, 3)).reshape(2, -1).T.astype(float)
    good = np.ones(9, np.int8)
    assert dmtjax.point_inclusion(closed, g, good) == (0, 0)
    with pytest.raises(ValueError, match="no points"):
        dmtjax.point_inclusion(closed, np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ValueError, match="NaN or inf"):
        dmtjax.point_inclusion(closed, np.where(g == 2, np.nan, g), good)
    with pytest.raises(ValueError, match="labels must be 1"):
        dmtjax.point_inclusion(closed, g, good * 2)
    with pytest.raises(ValueError, match=r"labels must have shape \(9,\)"):
        dmtjax.point_inclusion(closed, g, good[:3])
    with pytest.raises(ValueError, match=r"points must have shape \(N, 2\)"):
        dmtjax.point_inclusion(closed, g[:, :1], good)
    with pytest.raises(ValueError, match="open"):
        dmtjax.point_inclusion(dmtjax.extract(P3, D, t_in=0.5), P3, np.zeros(50))


def _small_mesh():
    v = np.hypot(*np.indices((7, 7)) - 3.0)
    return dmtjax.extract_volume(v, t_in=2.0)  # inside: the disc's outside ring


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), 2.5, -1, True, "3"])
def test_counts_must_be_integers(bad):
    """Issue 27 J: inf gave OverflowError, NaN Python's own message."""
    m = _small_mesh()
    with pytest.raises(ValueError, match=r"iterations must be a non-negative integer"):
        dmtjax.relax(m, bad)
    with pytest.raises(ValueError, match=r"max_steps must be a non-negative integer"):
        dmtjax.optimize(m, max_steps=bad)
    with pytest.raises(ValueError, match=r"record_every must be a positive integer"):
        dmtjax.relax(m, 3, record_every=bad)
    with pytest.raises(ValueError, match=r"record_every must be a positive integer"):
        dmtjax.optimize(m, record_every=bad)


def test_criterion_by_name_needs_its_arguments():
    with pytest.raises(ValueError, match=r"'data' cannot be given by name.*t_iso"):
        dmtjax.optimize(_small_mesh(), "data")


def test_affine_singular_at_any_scale():
    """Issue 27 J: a map of scales far apart or a shear (det 1) was refused as singular
    (an overflow, a threshold that grew with the largest entry); nearly dependent columns
    still are, whatever their scale."""
    v = np.random.default_rng(0).random((4, 4, 4))
    shear = np.eye(4)
    shear[0, 1] = 1e5
    mesh = dmtjax.extract_volume(v, t_in=0.5)
    mapped = dmtjax.extract_volume(v, t_in=0.5, affine=shear)
    np.testing.assert_allclose(mapped.simplices, np.asarray(mesh.simplices) @ shear[:3, :3].T)
    tiny = dmtjax.extract_volume(v, t_in=0.5, affine=np.diag([1e-100] * 3 + [1]))
    np.testing.assert_allclose(tiny.simplices, np.asarray(mesh.simplices) * 1e-100)
    with pytest.raises(ValueError, match="scales far apart") as e:
        dmtjax.extract_volume(v, t_in=0.5, affine=np.diag([1e200, 1, 1, 1]))
    assert "singular" not in str(e.value)
    for scale in (1e-100, 1.0, 1e100):
        near = np.eye(4)
        near[:3, :3] = scale * np.array([[1, 1, 0], [0, 1e-13, 0], [0, 0, 1]])
        with pytest.raises(ValueError, match="singular"):
            dmtjax.extract_volume(v, t_in=0.5, affine=near)


@pytest.mark.parametrize("spec", ["nan*energy", "inf*area", "1e999*energy", "x*energy"])
def test_cli_criterion_weights_finite(spec):
    from dmtjax.cli import CommandError, _parse_criterion

    with pytest.raises(CommandError, match="bad weight"):
        _parse_criterion(spec)
    assert _parse_criterion("0.5*energy+area") == [(0.5, "energy"), (1.0, "area")]


def test_gradient_of_an_unconverged_optimize_warns():
    """Issue 27 J: the implicit gradient holds at the optimum; PGD and BFGS runs that
    stopped at max_steps gave it silently."""
    import jax
    import jax.numpy as jnp

    from dmtjax.criteria import term

    m = _small_mesh()

    def f(t, solver, steps):
        r = dmtjax.optimize(m, term("energy") + term("data", t_iso=t), solver=solver,
                            max_steps=steps, record=())
        return jnp.sum(r.mesh.positions)

    # (One solver: the warning is the stop reason's, whatever the solver; BFGS's
    # compilation would double the test's time.)
    with pytest.warns(RuntimeWarning, match="without converging"):
        g = jax.grad(f)(2.0, "pgd", 2)
    assert np.isfinite(g)
