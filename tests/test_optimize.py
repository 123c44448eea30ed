import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import ball, grid, qp_energy_optimum

import dmtjax
from dmtjax._smoothing.projection import prepare
from dmtjax.solvers import Problem, ProjectedGradientDescent


@pytest.fixture(scope="module")
def ball10():
    dens, _ = ball(10)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    return dens, mesh, qp_energy_optimum(mesh, 1e-3)[0]


@pytest.mark.parametrize("solver, steps", [("fista", 2000), ("fista-callable", 2000),
                                          ("relax", 2000), ("sor", 2000), ("pgd", 3000)])
def test_convergent_solvers_reach_the_qp_optimum(ball10, solver, steps):
    dens, mesh, e_star = ball10
    criterion = "energy"
    if solver == "fista-callable":
        # A plain function is not known to be quadratic: FISTA evaluates f at each trial
        # instead of reusing gradients (criterion.quadratic): both paths must converge.
        solver, criterion = "fista", lambda x, m: dmtjax.criteria.energy(x, m)
    res = dmtjax.optimize(mesh, criterion, solver=solver, max_steps=steps)
    h = res.history
    h["energy"] = h["objective"]
    assert abs(h["energy"][-1] - e_star) <= 1e-6 * e_star
    if solver == "pgd":  # linear convergence: the energy is there, the residual ~1e-7
        assert h["residual"][-1] <= 1e-5 * h["residual"][0]
    else:
        assert res.stop == "converged" and h["residual"][-1] <= 1e-8
    # The Frank-Wolfe gap bounds the suboptimality at every step (convex criterion).
    assert np.all(h["gap"] >= h["energy"] - e_star - 1e-9 * e_star)
    assert dmtjax.vertices_in_simplices(res.mesh).all()
    labels = dmtjax.segment(dens.ravel(), 0.0)
    assert dmtjax.point_inclusion(res.mesh, grid(dens.shape), labels) == (0, 0)


def test_quadratic_flag():
    c = dmtjax.criteria
    assert c.get("energy").quadratic and c.get("laplacian").quadratic
    assert (c.term("energy") + 0.1 * c.term("data", t_iso=0.5)).quadratic
    assert not c.get("vector").quadratic and not c.get("area").quadratic
    assert not (c.term("energy") + c.term("bending")).quadratic


@pytest.mark.parametrize("solver", ["fista", "sor"])
def test_2d_optimum(solver):
    dens, _ = ball(20, d=2)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    e_star, _ = qp_energy_optimum(mesh, 1e-3)
    res = dmtjax.optimize(mesh, "energy", solver=solver, max_steps=3000)
    assert abs(res.history["energy"][-1] - e_star) <= 1e-6 * e_star


@pytest.mark.parametrize("solver", ["fista", "pgd", "bfgs", "relax", "sor"])
def test_every_step_is_feasible(ball10, solver):
    _, mesh, _ = ball10
    s = dmtjax.solvers
    obj = {"fista": s.FISTA(), "pgd": s.PGD(), "bfgs": s.BFGS(), "relax": s.Relax(),
           "sor": s.SOR()}[solver]
    prep = dmtjax.prepare(mesh, 1e-3)
    problem = Problem(dmtjax.criteria.get("energy"), prep.device_mesh(), prep.projection(),
                      {key: prep.tables(*key) for key in obj.tables()})
    state = obj.init(problem, problem.project(jnp.asarray(mesh.positions)))
    step = eqx.filter_jit(obj.step)
    values = []
    for _ in range(15):
        state = step(problem, state)
        x = obj.positions(problem, state)
        lam = np.asarray(dmtjax.barycentric(x, mesh.simplices))
        assert lam.min() >= 1e-3 - 1e-9
        values.append(float(problem.value(x)))
    assert values[-1] < float(problem.value(jnp.asarray(mesh.positions)))


@pytest.mark.parametrize("criterion", ["vector", "area", "bending", "laplacian"])
def test_other_criteria_decrease(ball10, criterion):
    _, mesh, _ = ball10
    res = dmtjax.optimize(mesh, criterion, max_steps=60, record=())
    h = res.history[criterion]
    assert h[-1] < h[0]
    assert np.isfinite(res.history["residual"]).all()
    assert dmtjax.vertices_in_simplices(res.mesh).all()


def test_composite_energy_with_data(ball10):
    _, mesh, _ = ball10
    crit = dmtjax.criteria.term("energy") + 0.5 * dmtjax.criteria.term("data", t_iso=0.0)
    res = dmtjax.optimize(mesh, crit, max_steps=3000)
    assert res.stop == "converged"
    # Between the pure energy optimum and the iso points.
    e_only = dmtjax.optimize(mesh, "energy", max_steps=3000).history["energy"][-1]
    assert res.history["energy"][-1] > e_only
    assert "objective" in res.history and res.history["objective"][-1] < res.history[
        "objective"][0]


def test_projected_gradient_runs_under_optimistix_minimise(ball10):
    _, mesh, e_star = ball10
    problem = Problem(dmtjax.criteria.get("energy"), jax.tree.map(jnp.asarray, mesh),
                      prepare(mesh.simplices, 1e-3))
    solver = ProjectedGradientDescent(problem.project, atol=1e-6)
    sol = optx.minimise(lambda y, p: p.value(y), solver, problem.project(
        jnp.asarray(mesh.positions)), args=problem, max_steps=20_000,
        adjoint=optx.RecursiveCheckpointAdjoint())
    assert abs(float(problem.value(sol.value)) - e_star) <= 1e-6 * e_star
    # Stepping it ourselves reproduces minimise exactly.
    res = dmtjax.optimize(mesh, "energy", solver=dmtjax.solvers.PGD(step_init=1.0),
                          max_steps=50, tol=0.0, backend="xla")
    sol50 = optx.minimise(lambda y, p: p.value(y), ProjectedGradientDescent(
        problem.project, atol=0.0), problem.project(jnp.asarray(mesh.positions)),
        args=problem, max_steps=50, throw=False, adjoint=optx.RecursiveCheckpointAdjoint())
    np.testing.assert_allclose(res.mesh.positions, sol50.value, rtol=0, atol=1e-13)


def test_history_shape_and_time(ball10):
    _, mesh, _ = ball10
    res = dmtjax.optimize(mesh, "energy", solver="fista", max_steps=25, tol=0.0,
                          record=("vector",), record_every=1, backend="xla")
    assert res.steps == 25 and res.stop == "max_steps"
    for key in ("energy", "objective", "vector", "residual", "gap", "step_size", "time"):
        assert len(res.history[key]) == 26
    assert np.all(np.diff(res.history["time"]) >= 0)
    # By default every 20 steps or ten records a run, whichever are fewer, the last one
    # at the last step; the same values.
    sparse = dmtjax.optimize(mesh, "energy", solver="fista", max_steps=25, tol=0.0,
                             record=("vector",), backend="xla")
    np.testing.assert_array_equal(sparse.history["step"], [0, 20, 25])
    longer = dmtjax.optimize(mesh, "energy", max_steps=250, tol=0.0, record=(),
                             solver="sor")
    np.testing.assert_array_equal(longer.history["step"], np.r_[0:250:25, 250])
    np.testing.assert_allclose(sparse.history["energy"],
                               np.asarray(res.history["energy"])[sparse.history["step"]],
                               rtol=1e-12)


@pytest.mark.parametrize("criterion, tol, stop", [("energy", 1e-4, 50), ("vector", 0.45, 15)])
def test_stopping_is_scale_free(criterion, tol, stop):
    """The residual that tol tests is relative to the start's gradient: the same mesh at
    three scales, in float64 and float32, stops at the same step, not at the start. So
    does the default tolerance with the default solver (SOR on the energy, whose float32
    residual stalls at the rounding floor that the default tolerance accounts for)."""
    dens, _ = ball(10)
    run = lambda m, solver="fista", **kw: dmtjax.optimize(  # noqa: E731
        m, criterion, solver=solver, max_steps=60, record=(), record_every=5, **kw)
    for dtype in (np.float64, np.float32):
        default = set()
        for spacing in (1e-3, 1.0, 1e3):
            mesh = dmtjax.extract_volume(dens, t_in=0.0, spacing=spacing)
            mesh = mesh.with_positions(np.asarray(mesh.positions, dtype))
            res = run(mesh, tol=tol)
            assert (res.steps, res.stop) == (stop, "converged"), (dtype, spacing)
            if criterion == "energy":
                res = run(mesh, solver="auto")
                assert res.solver == "SOR" and res.stop == "converged" and res.steps > 0
                default.add(res.steps)
        assert len(default) <= 1, (dtype, default)
    if criterion == "energy":  # a start optimal to the tolerance stops there
        assert run(run(mesh, tol=0.0).mesh, tol=tol).steps == 0
    else:
        # The default float32 tol: the absolute residual was below it at the start, and
        # nothing moved. (Here the max-norm residual stays of order 1.)
        res = run(mesh)
        assert res.steps == 60 and res.history["vector"][-1] < 0.7 * res.history["vector"][0]


def test_fista_first_step_at_a_cusp(ball10):
    """FISTA's first step comes from the curvature over a move of about one simplex edge,
    not from the Hessian at the start, which is unbounded at a cusp: ``vector`` is a norm,
    and at a vertex whose unit edge vectors cancel to rounding (float64 starts on real
    scans) its Hessian is about 1 / rounding. Here a term with curvature 1e9 at the start
    and 1e-6 its size one edge away: the first step still moves the mesh, and the
    criterion falls as without the term."""
    _, mesh, _ = ball10
    x0 = jnp.asarray(mesh.positions)
    cusp = lambda x, m: 1e-6 * jnp.sqrt(jnp.sum((x[0] - x0[0]) ** 2) + 1e-30)  # noqa: E731
    runs = [dmtjax.optimize(mesh, crit, solver="fista", max_steps=10, record=("vector",),
                            record_every=10) for crit in
            (dmtjax.criteria.term("vector"),
             dmtjax.criteria.term("vector") + dmtjax.criteria.term(cusp))]
    first = [float(r.history["step_size"][0]) for r in runs]
    assert first[1] > 0.1 * first[0], first
    drop = [1 - float(r.history["vector"][-1] / r.history["vector"][0]) for r in runs]
    assert drop[1] > 0.5 * drop[0] > 0.05, drop


def test_new_tol_callback_and_length_compile_nothing(ball10):
    """tol, the callback and the run's length (within the history's room: at least
    loop.HISTORY_SLOTS records, else the next power of two) are inputs of the compiled
    loop, not constants."""
    _, mesh, _ = ball10
    def run(max_steps=25, **kw):
        return dmtjax.optimize(mesh, "energy", solver="fista", max_steps=max_steps,
                               record=("vector",), record_every=1, backend="xla", **kw)
    full = run(tol=0.0)  # (the loop of test_history_shape_and_time)
    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        seen = []
        early = run(tol=0.05, callback=lambda k, v: seen.append(k))
        longer = run(max_steps=30, tol=0.0)  # 31 records: the room of 26
        short = run(max_steps=2, tol=0.0)  # 3 records: the same room
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == []
    assert longer.steps == 30 and longer.history["step"].tolist() == list(range(31))
    assert short.history["step"].tolist() == [0, 1, 2]
    np.testing.assert_array_equal(longer.history["objective"][:26], full.history["objective"])
    assert early.stop == "converged" and 0 < early.steps < full.steps == 25
    assert seen == list(range(early.steps + 1))
    # The same run, stopped earlier.
    np.testing.assert_array_equal(early.history["objective"],
                                  full.history["objective"][:early.steps + 1])


@pytest.mark.parametrize("kw, msg", [(dict(solver="newton"), "solver"),
                                     (dict(criterion="smooth"), "smooth"),
                                     (dict(max_steps=-2), "max_steps"),
                                     (dict(margin=0.5), "margin")])
def test_bad_arguments(ball10, kw, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.optimize(ball10[1], **kw)


@pytest.mark.parametrize("make, msg", [
    (lambda s: s.FISTA(shrink=0.0), "shrink"), (lambda s: s.FISTA(lipschitz0=-1.0), "lipschitz0"),
    (lambda s: s.PGD(step_init=0.0), "step_init"), (lambda s: s.BFGS(history_length=0), "history"),
    (lambda s: s.SOR(max_relaxation=2.0), "max_relaxation"),
    (lambda s: s.Relax(schedule="jacobbi"), "schedule")])
def test_solvers_check_their_fields(make, msg):
    with pytest.raises(ValueError, match=msg):
        make(dmtjax.solvers)


def test_maximised_criterion_is_refused(ball10):
    with pytest.raises(ValueError, match="larger when smoother"):
        dmtjax.optimize(ball10[1], "angle")
    assert dmtjax.solvers.NAMES == ("pgd", "fista", "bfgs", "lbfgs", "relax", "sor")


def test_sor(ball10):
    _, mesh, e_star = ball10
    s = dmtjax.solvers
    run = lambda solver, k: dmtjax.optimize(mesh, "energy", solver=solver, max_steps=k,  # noqa: E731
                                            tol=0.0, record=(), record_every=1)
    # omega = 1 is the Gauss-Seidel relaxation, bit for bit.
    gauss_seidel = s.Relax(schedule="gauss-seidel")
    np.testing.assert_array_equal(run(s.SOR(relaxation=1.0), 7).mesh.positions,
                                  run(gauss_seidel, 7).mesh.positions)
    # The online omega starts at 1, never falls, stays below 2 ...
    auto = run(s.SOR(), 300)
    omega = auto.history["step_size"][1:]
    assert omega[0] == 1.0 and np.all(np.diff(omega) >= 0) and omega[-1] < 2.0
    assert omega[-1] > 1.2
    # ... and reaches the optimum in fewer sweeps than Gauss-Seidel.
    gap = lambda h: (h["objective"] - e_star) / e_star  # noqa: E731
    sweeps = lambda h: int(np.flatnonzero(gap(h) <= 1e-6)[0])  # noqa: E731
    assert sweeps(auto.history) < 0.7 * sweeps(run(gauss_seidel, 300).history)
    with pytest.raises(ValueError, match="relaxation"):
        s.SOR(relaxation=2.0)
    with pytest.raises(ValueError, match="quotient_scale"):
        s.SOR(quotient_scale=0.0)


# --------------------------------------------------------------------------------------
# Shape bucketing (dmtjax._smoothing.buckets): padded runs compile once per size class and give the
# unpadded answer.


def _unbucketed(monkeypatch):
    from dmtjax._smoothing import buckets as _bucket
    monkeypatch.setattr(_bucket, "LIMIT", 0)


def _signature(mesh):
    """What the compiled loop's shapes depend on: the padded shapes of ``mesh``."""
    from dmtjax._smoothing import buckets as _bucket
    source, proj = _bucket.layout(dmtjax.prepare(mesh)._host_projection(), mesh.n_vertices)
    padded = _bucket.padded_mesh(mesh, source)
    return (padded.n_vertices, len(padded.edges), len(padded.ring_vertices), padded.n_rings,
            jax.tree.structure(proj), tuple(a.shape for a in jax.tree.leaves(proj)))


@pytest.fixture(scope="module")
def same_class():
    """Three meshes of different sizes whose padded shapes are all the same."""
    groups = {}
    for seed in range(40):
        v = np.random.default_rng(seed).random((4, 4, 4))
        mesh = dmtjax.extract_volume(v, t_in=0.5)
        group = groups.setdefault(_signature(mesh), {})
        group.setdefault(mesh.n_vertices, mesh)
        if len(group) == 3:
            return list(group.values())
    raise AssertionError("no three sizes in one class")


def _count_loop_traces(monkeypatch):
    """A counter of the traces (so compilations) of the smoothing loop."""
    import equinox as eqx

    from dmtjax._smoothing import loop as _loop
    count = [0]
    inner = _loop._run.__wrapped__

    def counted(*args):
        count[0] += 1
        return inner(*args)

    monkeypatch.setattr(_loop, "_run", eqx.filter_jit(counted))
    return count


def test_one_compile_per_size_class(same_class, monkeypatch):
    assert len({m.n_vertices for m in same_class}) == 3
    # The compiled loop (on the CPU, relax would take the host pass on these meshes:
    # nothing to compile, see test_host.py).
    count = _count_loop_traces(monkeypatch)
    for mesh in same_class:
        res = dmtjax.relax(mesh, 3, record=(), backend="xla")
        assert res.mesh.n_vertices == mesh.n_vertices  # the user sees the real vertices
        dmtjax.optimize(mesh, "energy", solver="fista", max_steps=3, record=(),
                        backend="xla")
    assert count[0] == 2  # one relax loop, one FISTA loop
    # Not vacuous: unpadded, each size compiles its own loop.
    _unbucketed(monkeypatch)
    for mesh in same_class:
        dmtjax.relax(mesh, 3, record=(), backend="xla")
    assert count[0] == 5


def _bucket_cases():
    rng = np.random.default_rng(3)
    points = rng.random((40, 3))
    split = dmtjax.extract(points, rng.random(40), t_in=0.5)  # scattered: a Split
    dens, _ = ball(9, d=2)
    return {"3d-points": split, "2d-lattice": dmtjax.extract_volume(dens, t_in=0.0)}


@pytest.mark.parametrize("case", ["3d-points", "2d-lattice"])
def test_bucketed_runs_equal_unpadded(case, monkeypatch):
    """Positions, every history entry, steps and stop agree with the unpadded run: bit for
    bit for relaxation (per-vertex arithmetic), to rounding elsewhere (sums over a longer
    array, in another association)."""
    mesh = _bucket_cases()[case]
    # Every criterion's padding is tested on its own (test_padding_changes_no_criterion);
    # here those on the neighbour table and on the rings, and in 2D the angle.
    names = ("energy", "area") + (("vector", "angle") if mesh.dim == 2 else ())
    from dmtjax import criteria

    runs = {"relax": lambda: dmtjax.relax(mesh, 6, record=names, record_every=2)}
    if mesh.dim == 2:  # FISTA to convergence: 2D compiles faster
        runs["fista"] = lambda: dmtjax.optimize(mesh, "energy", max_steps=300, tol=1e-7,
                                                record=names, record_every=5)
    else:  # the other solvers and criteria, without records
        runs["pgd"] = lambda: dmtjax.optimize(
            mesh, criteria.term("laplacian") + 0.1 * criteria.term("data", t_iso=0.5),
            solver="pgd", max_steps=4, record=())
        runs["thesis"] = lambda: dmtjax.relax(mesh, 4, projection="thesis", record=())
    padded = {k: f() for k, f in runs.items()}
    _unbucketed(monkeypatch)
    for key, f in runs.items():
        want, got = f(), padded[key]
        assert (got.steps, got.stop) == (want.steps, want.stop), key
        assert got.mesh.positions.shape == want.mesh.positions.shape
        if key == "relax":
            np.testing.assert_array_equal(got.mesh.positions, want.mesh.positions)
        else:
            np.testing.assert_allclose(got.mesh.positions, want.mesh.positions, rtol=0,
                                       atol=1e-11, err_msg=key)
        assert got.history.keys() == want.history.keys()
        for name in want.history:
            if name != "time":
                np.testing.assert_allclose(got.history[name], want.history[name],
                                           rtol=1e-10, atol=1e-13, err_msg=f"{key} {name}")
    assert "fista" not in padded or padded["fista"].stop == "converged"


def test_unbucketed_cases(ball10):
    """Gauss-Seidel, SOR, BFGS and arbitrary callables run unpadded (their result is
    unchanged; a callable would see the padding)."""
    from dmtjax._smoothing import buckets as _bucket
    from dmtjax._smoothing.solvers import SOR, Relax

    mesh = ball10[1]
    assert _bucket.applies(mesh, None, (), Relax())  # Jacobi, relax's default
    assert not _bucket.applies(mesh, None, (), Relax(schedule="gauss-seidel"))
    assert not _bucket.applies(mesh, None, (), SOR())
    assert not _bucket.applies(mesh, lambda x, m: jnp.sum(x), (), dmtjax.solvers.FISTA())
    assert not _bucket.applies(mesh, dmtjax.criteria.term("energy"), (),
                               dmtjax.solvers.BFGS())  # amplifies the padded sums' bits
    assert _bucket.applies(mesh, 2.0 * dmtjax.criteria.term("energy"), (),
                           dmtjax.solvers.FISTA())
    assert [_bucket.size_class(n) for n in (0, 64, 65, 4096, 4097, 5000, 1 << 20)] == \
        [64, 64, 128, 4096, 4352, 5120, 1 << 20]


def test_backend_forced_and_recorded():
    """backend="auto" takes the CPU pass where it can run, "cpu" and "xla" force one:
    Result.backend says which ran, and Jacobi positions agree bit for bit; a forced "cpu"
    that cannot run says why, before any work."""
    mesh = dmtjax.extract_volume(ball(6)[0], t_in=0.0)
    auto, cpu, xla = (dmtjax.relax(mesh, 7, record=(), backend=b)
                      for b in ("auto", "cpu", "xla"))
    assert (auto.backend, cpu.backend, xla.backend) == ("cpu", "cpu", "xla")
    np.testing.assert_array_equal(cpu.mesh.positions, xla.mesh.positions)
    np.testing.assert_array_equal(auto.mesh.positions, xla.mesh.positions)
    assert dmtjax.optimize(mesh, "energy", solver="sor", max_steps=5).backend == "cpu"
    assert dmtjax.optimize(mesh, "area", max_steps=2).backend == "cpu"  # FISTA's pass
    assert dmtjax.optimize(mesh, "vector", max_steps=2).backend == "cpu"
    assert dmtjax.optimize(mesh, "laplacian", max_steps=2).backend == "cpu"
    assert dmtjax.optimize(mesh, "bending", solver="pgd", max_steps=2).backend == "cpu"
    assert dmtjax.optimize(mesh, "energy", solver="fista", max_steps=2).backend == "cpu"
    term = dmtjax.criteria.term
    no_kernel = term("energy") + 0.1 * term("data", t_iso=0.5)
    assert dmtjax.optimize(mesh, no_kernel, max_steps=2).backend == "xla"
    for kwargs, why in [({"projection": "thesis"}, "the solver Relax has none"),
                        ({"criterion": "area", "solver": "sor"},
                         "the solver SOR has none for this objective"),
                        ({"criterion": no_kernel},
                         "sums of energy, area, bending, vector, laplacian and angle"),
                        ({"criterion": "energy", "solver": "bfgs"},
                         "the solver BFGS has none")]:
        fn = dmtjax.relax if "criterion" not in kwargs else dmtjax.optimize
        with pytest.raises(ValueError, match=f"backend='cpu' cannot run this: .*{why}"):
            fn(mesh, backend="cpu", **kwargs)
    disc = dmtjax.extract_volume(ball(6, d=2)[0], t_in=0.0)  # 2D: its positions z = 0
    assert dmtjax.relax(disc, 2).backend == "cpu"
    assert dmtjax.optimize(disc, -dmtjax.criteria.get("angle"), max_steps=2).backend == "cpu"
    with pytest.raises(ValueError, match="angle.. is a 2D criterion"):
        dmtjax.optimize(mesh, -dmtjax.criteria.get("angle"), max_steps=2, backend="cpu")
    with pytest.raises(ValueError, match="backend must be one of"):
        dmtjax.relax(mesh, 2, backend="gpu")
    with pytest.raises(ValueError, match="the run is traced"):
        jax.grad(lambda x: dmtjax.relax(mesh.with_positions(x), 2, backend="cpu")
                 .mesh.positions.sum())(jnp.asarray(mesh.positions))


def test_padding_is_invisible_in_float32(monkeypatch):
    """Issue 27 I: on fuzzed float32 meshes, FISTA padded to a size class stops at the
    unpadded run's step, at its positions to 1e-5 of the mesh's size. (Two meshes of one
    size class: one padded compilation.)"""
    runs = []
    for seed in (0, 7):
        rng = np.random.default_rng(seed)
        pts = rng.random((int(rng.integers(60, 300)), 3)).astype(np.float32)
        mesh = dmtjax.extract(pts, 0.35 - np.linalg.norm(pts - 0.5, axis=1), t_in=0.0)
        runs.append((mesh, dmtjax.optimize(mesh, "energy", solver="fista", max_steps=150,
                                           record=(), backend="xla")))
    _unbucketed(monkeypatch)
    for mesh, padded in runs:
        want = dmtjax.optimize(mesh, "energy", solver="fista", max_steps=150, record=(),
                               backend="xla")
        assert padded.mesh.positions.dtype == np.float32
        assert (padded.steps, padded.stop) == (want.steps, want.stop)
        assert padded.stop == "converged"
        np.testing.assert_allclose(padded.mesh.positions, want.mesh.positions, rtol=0,
                                   atol=1e-5)
