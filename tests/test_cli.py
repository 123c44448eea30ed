import json
import shutil
import subprocess

import matplotlib

matplotlib.use("Agg")

import meshio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import ball  # noqa: E402

import dmtjax  # noqa: E402
from dmtjax import cli, io  # noqa: E402


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("in")
    vol, _ = ball(8)
    np.save(d / "ball.npy", vol)
    disc, _ = ball(10, d=2)
    np.save(d / "disc.npy", disc)
    g = np.indices(disc.shape).reshape(2, -1).T.astype(float)
    np.savetxt(d / "disc.csv", np.column_stack([g, disc.ravel()]), delimiter=",",
               header="x,y,density", comments="")
    return d


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_extract_volume_writes_the_mesh_and_a_summary(files, tmp_path, capsys):
    code, out, err = run(capsys, "extract", files / "ball.npy", "-o", tmp_path / "b.vtu",
                         "--t-in", 0, "--json", "--quiet")
    assert code == 0 and err == ""
    s = json.loads(out)
    mesh = dmtjax.extract_volume(np.load(files / "ball.npy"), t_in=0.0)
    assert s["input_kind"] == "volume" and s["vertices"] == mesh.n_vertices
    assert s["closed"] and s["euler_characteristic"] == 2
    assert s["inclusion_violations"] == [0, 0] and s["inclusion_checked_points"] > 0
    m = meshio.read(tmp_path / "b.vtu")
    assert len(m.cells[0].data) == len(dmtjax.surface(mesh)[1])


def test_extract_points_to_2d_curves(files, tmp_path, capsys):
    code, out, _ = run(capsys, "extract", files / "disc.csv", "-o", tmp_path / "d.csv",
                       "--t-in", 0)
    assert code == 0
    assert "input_kind: points" in out and "curves: 1" in out
    pts, dens = io.load_points(files / "disc.csv")
    expect = io.curves(dmtjax.extract(pts, dens, t_in=0.0))
    rows = np.loadtxt(tmp_path / "d.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(rows[:, 1:], np.concatenate(expect))


def test_smooth_relax_is_dmtjax_relax(files, tmp_path, capsys, monkeypatch):
    from dmtjax._verification import surface

    built = []  # the conforming surface: once, for the check and the file
    monkeypatch.setattr(surface, "_built", lambda *a, f=surface._built: built.append(a[1])
                        or f(*a))
    code, out, _ = run(capsys, "smooth", files / "disc.npy", "-o", tmp_path / "s.vtu",
                       "--t-in", 0, "--steps", 4, "--criterion", "energy",
                       "--history", tmp_path / "h.json", "--json")
    assert code == 0 and built == ["conforming"]
    s = json.loads(out)
    mesh = dmtjax.extract_volume(np.load(files / "disc.npy"), t_in=0.0)
    ref = dmtjax.relax(mesh, 4, record=("energy",))  # the CLI: the library's spacing
    m = meshio.read(tmp_path / "s.vtu")
    np.testing.assert_array_equal(m.points[:mesh.n_vertices, :2],  # written as float32
                                  np.asarray(ref.mesh.positions).astype(np.float32))
    h = io.load_history(tmp_path / "h.json")
    np.testing.assert_allclose(h["energy"], ref.history["energy"], rtol=1e-12)
    assert s["steps"] == 4 and s["after"]["inclusion_violations"] == [0, 0]
    assert s["criterion_end"] == pytest.approx(h["energy"][-1], rel=1e-12)
    # (From the history: against the criterion evaluated at the two ends.)
    assert s["criterion_start"] == pytest.approx(
        float(dmtjax.criteria.energy(mesh.positions, mesh)), rel=1e-12)
    assert s["criterion_end"] == pytest.approx(
        float(dmtjax.criteria.energy(ref.mesh.positions, mesh)), rel=1e-12)
    assert s["criterion_end"] < s["criterion_start"]


def test_compare_writes_figure_and_tables(files, tmp_path, capsys):
    # The same mesh, steps and recorded terms as the smooth test (compare records every
    # step, for its figure).
    code, out, _ = run(capsys, "compare", files / "disc.npy", "-o", tmp_path / "cmp",
                       "--t-in", 0, "--steps", 4, "--solvers", "relax",
                       "--criteria", "energy,2*energy", "--json")
    assert code == 0
    s = json.loads(out)
    assert [r["run"] for r in s["runs"]] == ["start", "relax"]
    for f in ("convergence.png", "convergence_time.png", "comparison.csv", "comparison.md",
              "histories.npz"):
        assert (tmp_path / "cmp" / f).stat().st_size > 0
    table = (tmp_path / "cmp" / "comparison.csv").read_text().splitlines()
    assert table[0].split(",")[:3] == ["run", "solver", "minimises"]
    assert len(table) == 3
    md = (tmp_path / "cmp" / "comparison.md").read_text().splitlines()
    assert len(md) == 4 and md[2].startswith("| start |")
    h = io.load_history(tmp_path / "cmp" / "histories.npz")
    np.testing.assert_allclose(h["relax/2*energy"], 2 * h["relax/energy"], rtol=1e-12)
    t = h["relax/time"]  # relax is on the time axis too: per step, compilation left out
    assert len(t) == 5 and t[0] == 0 and np.all(np.diff(t) > 0)
    for c in ("energy", "2*energy"):  # the table's values are the history's first and last
        assert s["runs"][0][c] == pytest.approx(h[f"relax/{c}"][0], rel=1e-9)
        assert s["runs"][1][c] == pytest.approx(h[f"relax/{c}"][-1], rel=1e-9)
    assert s["runs"][1]["inclusion_violations"] == 0


def test_smooth_hands_other_solvers_to_optimize(files, tmp_path, capsys, monkeypatch):
    # The real dmtjax.optimize, watched: what the command line passes it, and that what it
    # reports and writes is the run's, checked against the criterion written out here.
    real, calls = dmtjax.optimize, []

    def optimize(mesh, criterion, **kwargs):
        calls.append((criterion, kwargs, real(mesh, criterion, **kwargs)))
        return calls[-1][2]

    monkeypatch.setattr(dmtjax, "optimize", optimize)
    code, out, _ = run(capsys, "smooth", files / "disc.npy", "-o", tmp_path / "s.svg",
                       "--t-in", 0, "--solver", "pgd", "--steps", 7,
                       "--criterion", "energy+0.5*data", "--history", tmp_path / "h.npz",
                       "--json")
    assert code == 0
    s = json.loads(out)
    ((criterion, kwargs, res),) = calls
    assert kwargs["solver"] == "pgd" and kwargs["max_steps"] == 7
    assert list(kwargs["record"]) == ["energy"]  # data needs t_iso: only in the objective

    def expect(x, mesh):  # t_iso is --t-in
        return float(dmtjax.criteria.energy(x, mesh) + 0.5 * dmtjax.criteria.data(
            x, mesh, t_iso=0.0))

    mesh = dmtjax.extract_volume(np.load(files / "disc.npy"), t_in=0.0)
    assert criterion(mesh.positions, mesh) == pytest.approx(expect(mesh.positions, mesh),
                                                            rel=1e-6)
    h = io.load_history(tmp_path / "h.npz")
    assert (s["steps"], s["stop"]) == (int(h["step"][-1]), "max_steps") == (7, res.stop)
    objective = h["energy+0.5*data"]  # the objective, under its expression
    assert objective[-1] == pytest.approx(expect(res.mesh.positions, mesh), rel=1e-9)
    assert objective[0] == pytest.approx(expect(mesh.positions, mesh), rel=1e-9)
    assert objective[-1] < objective[0]
    np.testing.assert_array_equal(h["energy"], res.history["energy"])


def test_demo_writes_meshes_picture_and_summary(tmp_path, capsys):
    code, out, _ = run(capsys, "demo", "-o", tmp_path, "--size", 6, "--json")
    assert code == 0
    s = json.loads(out)
    for f in ("demo.obj", "demo_smoothed.obj", "demo.png", "demo_history.json", "demo.json"):
        assert (tmp_path / f).stat().st_size > 0
    assert json.loads((tmp_path / "demo.json").read_text()) == s
    assert s["inclusion_violations"] == [0, 0] == s["smoothed"]["inclusion_violations"]
    assert s["smoothed"]["steps"] == 100
    assert s["smoothed"]["vector_end"] < s["smoothed"]["vector_start"]
    assert len(io.load_history(tmp_path / "demo_history.json")["vector"]) == 101


def test_progress_is_a_line_per_phase_off_a_terminal(files, tmp_path, capsys):
    code, _, err = run(capsys, "extract", files / "disc.npy", "-o", tmp_path / "d.svg",
                       "--t-in", 0, "--no-check")
    assert code == 0
    phases = [line.split(":")[1].strip() for line in err.splitlines()]
    assert phases == ["read disc.npy", "extract", "write d.svg"]
    assert all(line.startswith("dmtjax: ") and line.endswith(" s") for line in err.splitlines())
    code, out, err = run(capsys, "extract", files / "disc.npy", "-o", tmp_path / "d.svg",
                         "--t-in", 0, "--no-check", "--quiet", "--json")
    assert code == 0 and err == ""
    assert json.loads(out)["checked"] is False and "closed" not in json.loads(out)


def test_padding_box_warning_is_one_line(files, tmp_path, capsys):
    code, out, err = run(capsys, "extract", files / "ball.npy", "-o", tmp_path / "b.ply",
                         "--t-in", -1000, "--quiet", "--json")
    assert code == 0
    assert err.startswith("dmtjax: warning: ") and "the box of padding" in err
    assert len(err.strip().splitlines()) == 1
    vol = np.load(files / "ball.npy")
    assert f"from {vol.min():.6g} to {vol.max():.6g}" in err  # the data's range
    assert json.loads(out)["warnings"] == [err.strip().removeprefix("dmtjax: warning: ")]


@pytest.mark.parametrize("argv, code, message", [
    (["extract", "{d}/nothere.npy", "-o", "{t}/x.ply", "--t-in", "0"], 1,
     "nothere.npy: no such file"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.ply"], 2, "required: --t-in"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.xyz", "--t-in", "0"], 1,
     "unknown mesh extension"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "5"], 1, "no surface at t_in=5"),
    (["smooth", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--solver", "nope"], 1,
     "unknown solver 'nope'"),
    (["smooth", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--criterion", "foo"], 1,
     "unknown criterion 'foo'"),
    (["smooth", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--criterion", "angle"], 1,
     "angle criterion is 2D only"),
    (["smooth", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--criterion", "data"], 1,
     "cannot record 'data'"),
    (["smooth", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--steps", "-1"], 1,
     "--steps must be >= 0"),
    (["compare", "{d}/ball.npy", "-o", "{t}/c", "--t-in", "0", "--solvers", ""], 1,
     "need at least one"),
    (["compare", "{d}/ball.npy", "-o", "{t}/c", "--t-in", "0", "--solvers", "pgd",
      "--criteria", "angle"], 1, "an optimiser does not minimise angle"),
    (["smooth", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--history", "{t}/h.txt"],
     1, "unknown history extension"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.svg", "--t-in", "0"], 1, ".svg holds 2D curves"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.svg", "--t-in", "1000"], 1,
     ".svg holds 2D curves"),  # said before the extraction, which would find no surface
    (["frobnicate"], 2, "invalid choice"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "5%", "--t-out", "90%"], 1,
     "thresholds out of order"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "101%"], 2,
     "between 0% and 100%"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--volume", "1"], 1,
     "volume=1 picks one volume of a 4D series"),
    (["smooth", "{d}/disc.npy", "-o", "{t}/x.svg", "--t-in", "0", "--solver", "sor",
      "--criterion", "vector"], 1, "minimises 'energy' only"),
    (["extract", "{d}/ball.npy", "-o", "{t}/x.ply", "--t-in", "0", "--preview", "{t}/p.jpg"],
     1, "--preview writes a .png"),
    (["compare", "{d}/ball.npy", "-o", "{d}/ball.npy", "--t-in", "0"], 1,
     "exists and is not a folder"),
])
def test_errors_are_one_line_with_an_exit_code(files, tmp_path, capsys, argv, code, message):
    argv = [a.format(d=files, t=tmp_path) for a in argv]
    argv += ["--quiet"] * (argv[0] != "frobnicate")  # no progress lines before the error
    got, out, err = run(capsys, *argv)
    assert got == code and out == ""
    assert err.startswith("dmtjax: error: ") and message in err
    assert len(err.strip().splitlines()) == 1


def test_bad_output_path_fails_at_once_with_one_line(files, capsys):
    code, out, err = run(capsys, "smooth", files / "ball.npy", "-o", "/no/such/dir/x.ply",
                         "--t-in", 0)
    assert code == 1 and out == ""
    assert err == ("dmtjax: error: /no/such/dir/x.ply: cannot write there: the folder "
                   "/no/such/dir does not exist\n")  # no phase ran before it


def test_nothing_half_written(files, tmp_path, capsys, monkeypatch):
    code, _, _ = run(capsys, "smooth", files / "disc.npy", "-o", tmp_path / "sm.svg",
                     "--t-in", 0, "--history", tmp_path / "nodir" / "h.json")
    assert code == 1 and list(tmp_path.iterdir()) == []
    code, _, _ = run(capsys, "demo", "-o", tmp_path / "d", "--size", 2)
    assert code == 1 and list(tmp_path.iterdir()) == []

    def fail(*_):
        raise OSError("disk full")

    monkeypatch.setattr(io, "write_history", fail)  # after the mesh is written
    code, _, err = run(capsys, "smooth", files / "disc.npy", "-o", tmp_path / "sm.svg",
                       "--t-in", 0, "--steps", 4, "--history", tmp_path / "h.json", "-q")
    assert code == 1 and "disk full" in err and list(tmp_path.iterdir()) == []


def test_nifti_meshes_in_world_coordinates(tmp_path, capsys):
    # A rotated, flipped (det < 0), anisotropic affine and a 4D series of two volumes.
    nib = pytest.importorskip("nibabel")
    c, s = np.cos(0.5), np.sin(0.5)
    affine = np.eye(4)
    affine[:3, :3] = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]) @ np.diag([-1.5, 0.8, 2.0])
    affine[:3, 3] = [40.0, -20.0, 5.0]
    first, _ = ball(7)
    second, _ = ball(7, radius=0.3)
    series = np.stack([first, second], axis=-1).astype(np.float32)
    nib.save(nib.Nifti1Image(series, affine), tmp_path / "s.nii.gz")
    a = nib.load(tmp_path / "s.nii.gz").affine  # as stored (float32)
    for name, extra in (("w.ply", []), ("v.ply", ["--voxel-space"])):
        code, _, err = run(capsys, "extract", tmp_path / "s.nii.gz", "-o", tmp_path / name,
                           "--t-in", 0, "--volume", 1, "-q", *extra)
        assert code == 0 and err == ""
    world, voxel = meshio.read(tmp_path / "w.ply"), meshio.read(tmp_path / "v.ply")
    expect = dmtjax.extract_volume(series[..., 1], t_in=0.0)  # the second volume's mesh
    n = expect.n_vertices
    np.testing.assert_allclose(voxel.points[:n], expect.positions, atol=1e-6)
    back = (world.points - a[:3, 3]) @ np.linalg.inv(a[:3, :3]).T
    np.testing.assert_allclose(back[:n], voxel.points[:n], atol=1e-5)  # float32 world points
    for m, scale in ((voxel, 1.0), (world, abs(np.linalg.det(a[:3, :3])))):
        # signed volume by the divergence theorem (in float64, of the float32 points)
        p = m.points.astype(np.float64)[m.cells_dict["triangle"]]
        vol = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
        assert vol == pytest.approx(dmtjax.signed_volume(expect) * scale, rel=1e-6)
        assert vol > 0  # outward, although the affine flips


def test_volumes_smooth_in_the_files_precision(tmp_path, capsys):
    """A float32 NIfTI is read, extracted and smoothed in float32 (the library's result on
    the float32 volume, as written); --dtype float64 reads it in float64; both check
    0/0."""
    nib = pytest.importorskip("nibabel")
    vol = ball(7)[0].astype(np.float32)
    nib.save(nib.Nifti1Image(vol, np.eye(4)), tmp_path / "b.nii.gz")
    out = {}
    for dtype in ("auto", "float64"):
        code, text, _ = run(capsys, "smooth", tmp_path / "b.nii.gz", "-o",
                            tmp_path / f"{dtype}.ply", "--t-in", 0, "--steps", 4, "--json",
                            "-q", "--dtype", dtype)
        assert code == 0
        out[dtype] = json.loads(text)
        assert out[dtype]["after"]["inclusion_violations"] == [0, 0]
    assert (out["auto"]["dtype"], out["float64"]["dtype"]) == ("float32", "float64")
    ref = dmtjax.relax(dmtjax.extract_volume(vol, t_in=0.0), 4)
    n = ref.mesh.n_vertices
    np.testing.assert_array_equal(meshio.read(tmp_path / "auto.ply").points[:n],
                                  np.asarray(ref.mesh.positions))


def test_png_curves_in_picture_orientation(tmp_path, capsys):
    import matplotlib.image

    img = np.zeros((20, 30))
    img[2:6, 3:9] = 1.0  # a bright patch near the top left of the picture
    matplotlib.image.imsave(tmp_path / "p.png", img, cmap="gray")
    code, _, _ = run(capsys, "extract", tmp_path / "p.png", "-o", tmp_path / "p.csv",
                     "--t-in", 0.5, "-q", "--preview", tmp_path / "view.png")
    assert code == 0
    xy = np.loadtxt(tmp_path / "p.csv", delimiter=",", skiprows=1)[:, 1:]
    assert 2 < xy[:, 0].min() and xy[:, 0].max() < 9  # x: the columns 3 to 8
    assert 20 - 1 - 6 < xy[:, 1].min() and xy[:, 1].max() < 20 - 1 - 1  # y: up from the bottom
    assert matplotlib.image.imread(tmp_path / "view.png").shape[2] in (3, 4)


def test_percentile_and_otsu_thresholds(files, tmp_path, capsys):
    vol = np.load(files / "ball.npy")
    code, out, _ = run(capsys, "extract", files / "ball.npy", "-o", tmp_path / "b.ply",
                       "--t-in", "60%", "--t-out", "otsu", "--json", "-q", "--no-check")
    assert code == 0
    s = json.loads(out)
    assert s["t_in"] == np.percentile(vol, 60) and s["t_in_from"] == "60%"
    # Otsu, naively: the bin centre that maximises w0 w1 (mu0 - mu1)^2 over 256 bins.
    counts, edges = np.histogram(vol, bins=256, range=(vol.min(), vol.max()))
    centres = (edges[:-1] + edges[1:]) / 2
    best = max(range(255), key=lambda k: counts[:k + 1].sum() * counts[k + 1:].sum() * (
        np.average(centres[:k + 1], weights=counts[:k + 1] + 1e-300)
        - np.average(centres[k + 1:], weights=counts[k + 1:] + 1e-300)) ** 2)
    assert s["t_out"] == pytest.approx(centres[best], rel=1e-12)
    assert s["t_out_from"] == "otsu"
    assert s["data"]["min"] == vol.min() and s["data"]["max"] == vol.max()
    assert s["data"]["percentiles"]["50%"] == np.median(vol)


def test_negative_values_and_weights_parse():
    args = cli._parser().parse_args(cli._joined(
        ["smooth", "d.npy", "-o", "x.svg", "--t-in", "-1e3", "--criterion", "-1*angle"]))
    assert args.t_in == -1000.0 and args.criterion == "-1*angle"


def test_a_registered_criterion_runs_in_optimize_and_compare(files, tmp_path, capsys):
    """One register call: the criterion is known by name to optimize (objective and
    record) and to the command line; its runs are not padded to size classes (it does not
    leave the padding out: a mean over every row, which padding rows would move)."""
    import jax.numpy as jnp

    from dmtjax._criteria import terms
    from dmtjax._smoothing import buckets
    from dmtjax.solvers import FISTA

    def spread(x, mesh):  # squared distances to the mean of all the rows
        return jnp.sum((x - jnp.mean(x, axis=0)) ** 2)

    dmtjax.criteria.register("spread", spread)
    try:
        for bad in ("spread", "a+b", "", "two words"):
            with pytest.raises(ValueError, match="criterion"):
                dmtjax.criteria.register(bad, spread)
        with pytest.raises(ValueError, match="callable"):
            dmtjax.criteria.register("other", 1.0)
        assert dmtjax.criteria.names()[-1] == "spread"
        mesh = dmtjax.extract_volume(np.load(files / "disc.npy"), t_in=0.0)
        term = dmtjax.criteria.get("spread")
        assert not buckets.applies(mesh, term, (), FISTA())
        assert buckets.applies(mesh, dmtjax.criteria.get("energy"), (), FISTA())
        res = dmtjax.optimize(mesh, "spread", max_steps=20, tol=0.0, record=("energy",))
        h = res.history
        assert h["spread"][-1] < 0.9 * h["spread"][0]
        # The recorded values are the criterion's own on the user's mesh.
        np.testing.assert_allclose(np.asarray(h["spread"])[[0, -1]], [
            spread(jnp.asarray(m.positions), m) for m in (dmtjax.prepare(mesh).mesh, res.mesh)],
            rtol=1e-12)
        code, out, _ = run(capsys, "compare", files / "disc.npy", "-o", tmp_path / "cmp",
                           "--t-in", 0, "--steps", 20, "--solvers", "fista",
                           "--criteria", "spread,energy", "--json", "--no-check")
        assert code == 0
        runs = {r["run"]: r for r in json.loads(out)["runs"]}
        assert runs["fista (spread)"]["minimises"] == "spread"
        assert runs["fista (spread)"]["spread"] == pytest.approx(float(h["spread"][-1]),
                                                                 rel=1e-9)
        assert runs["fista (spread)"]["spread"] < runs["start"]["spread"]
    finally:
        del terms._REGISTRY["spread"]
    code, _, err = run(capsys, "compare", files / "disc.npy", "-o", tmp_path / "c2",
                       "--t-in", 0, "--solvers", "fista", "--criteria", "spread")
    assert code != 0 and "unknown criterion 'spread'" in err


def test_a_registered_solver_runs_in_optimize_and_compare(files, tmp_path, capsys):
    """One register call: a solver of its own step rule (projected gradient with a fixed
    step) is known by name to optimize and to the command line, and what runs is its
    iteration (the same iteration written out with dmtjax.project and jax.grad)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from dmtjax._smoothing import registry

    class State(eqx.Module):
        x: jax.Array
        step_size: jax.Array

    class FixedStep(dmtjax.solvers.AbstractSolver):
        step_length: float = eqx.field(static=True, default=0.05)

        def init(self, problem, x0):
            return State(x0, jnp.asarray(self.step_length, x0.dtype))

        def step(self, problem, state):
            g = jax.grad(problem.value)(state.x)
            return State(problem.project(state.x - state.step_size * g), state.step_size)

    dmtjax.solvers.register("fixed", FixedStep)
    dmtjax.solvers.register("fixed-i", FixedStep(0.01))
    try:
        for bad, msg in [("fista", "exists already"), ("a,b", "solver name"), ("", "solver name"),
                         ("two words", "solver name"), (3, "solver name")]:
            with pytest.raises(ValueError, match=msg):
                dmtjax.solvers.register(bad, FixedStep)
        for bad, msg in [(dict, "not a subclass"), (1.0, "zero-argument factory"),
                         (lambda: 1, "gave int"), (lambda k: FixedStep(k), "without arguments"),
                         (dmtjax.solvers.AbstractSolver, "without arguments")]:
            with pytest.raises(ValueError, match=msg):
                dmtjax.solvers.register("other", bad)
        assert dmtjax.solvers.names()[-2:] == ("fixed", "fixed-i") == dmtjax.solvers.NAMES[-2:]
        assert dmtjax.solvers.get("fixed-i") == FixedStep(0.01)
        assert cli._solver_names()[-2:] == ["fixed", "fixed-i"]
        mesh = dmtjax.extract_volume(np.load(files / "disc.npy"), t_in=0.0)
        res = dmtjax.optimize(mesh, "energy", solver="fixed", max_steps=20, record_every=1,
                              record=("energy",))
        assert res.steps == 20 and res.backend == "xla"
        with jax.enable_x64(True):
            simplices = jnp.asarray(mesh.simplices)
            x = dmtjax.project(jnp.asarray(mesh.positions), simplices, margin=1e-3)
            for _ in range(20):
                x = dmtjax.project(x - 0.05 * jax.grad(dmtjax.criteria.energy)(x, mesh),
                                   simplices, margin=1e-3)
            np.testing.assert_allclose(res.mesh.positions, x, rtol=1e-12, atol=1e-12)
        assert res.history["energy"][-1] < 0.9 * res.history["energy"][0]
        code, out, _ = run(capsys, "compare", files / "disc.npy", "-o", tmp_path / "cmp",
                           "--t-in", 0, "--steps", 20, "--solvers", "fixed",
                           "--criteria", "energy", "--json", "--no-check")
        assert code == 0
        row = {r["run"]: r for r in json.loads(out)["runs"]}["fixed (energy)"]
        assert row["solver"] == "fixed" and row["steps"] == 20
        assert row["energy"] == pytest.approx(float(res.history["energy"][-1]), rel=1e-9)
    finally:
        del registry._REGISTRY["fixed"], registry._REGISTRY["fixed-i"]
    with pytest.raises(ValueError, match="unknown solver 'fixed'"):
        dmtjax.optimize(mesh, solver="fixed")
    code, _, err = run(capsys, "compare", files / "disc.npy", "-o", tmp_path / "c2",
                       "--t-in", 0, "--solvers", "fixed")
    assert code != 0 and "unknown solver 'fixed'" in err


def test_help_does_not_import_jax(tmp_path):
    """--help imports neither JAX nor matplotlib, and a command that draws nothing does
    not import matplotlib."""
    import sys
    from pathlib import Path

    root = Path(dmtjax.__file__).parents[1]  # the package under test, not an installed one
    np.save(tmp_path / "b.npy", ball(5)[0])
    code = ("import sys; from dmtjax import cli; cli.main(['smooth', '--help']); "
            "print('jax' in sys.modules, 'matplotlib' in sys.modules); "
            "cli.main(['extract', 'b.npy', '-o', 'b.ply', '--t-in', '0', '-q']); "
            "print('matplotlib' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env={"PYTHONPATH": str(root), "PATH": ""})
    assert r.returncode == 0, r.stderr
    assert "--voxel-space" in r.stdout and "False False\n" in r.stdout
    assert r.stdout.splitlines()[-1] == "False" and (tmp_path / "b.ply").exists()


def test_console_script_help():
    exe = shutil.which("dmtjax")
    if exe is None:
        pytest.skip("the dmtjax console script is not installed")
    r = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for command in ("extract", "smooth", "compare", "demo"):
        assert command in r.stdout


def test_corner_points_are_numpys_unique_rows():
    # Corners shared by many simplices, and padding corners (index -1, told apart by
    # their coordinates): a volume inside up to its edge, with an outside pocket.
    from dmtjax import corner_points as _corner_points

    v = np.ones((5, 5, 5))
    v[1:4, 1:4, 1:4] = np.random.default_rng(0).random((3, 3, 3)) - 0.7
    mesh = dmtjax.extract_volume(v, t_in=0.0)
    assert (np.asarray(mesh.corners) < 0).any()
    flat = np.asarray(mesh.simplices, np.float64).reshape(-1, 3)
    ref, first = np.unique(flat, axis=0, return_index=True)
    got, labels = _corner_points(mesh)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(labels, np.asarray(mesh.labels).reshape(-1)[first])
