import inspect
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
                         "--t-in", 0, "--json")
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


def test_smooth_relax_is_dmtjax_relax(files, tmp_path, capsys):
    code, out, _ = run(capsys, "smooth", files / "disc.npy", "-o", tmp_path / "s.vtu",
                       "--t-in", 0, "--steps", 4, "--criterion", "energy",
                       "--history", tmp_path / "h.json", "--json")
    assert code == 0
    s = json.loads(out)
    mesh = dmtjax.extract_volume(np.load(files / "disc.npy"), t_in=0.0)
    ref = dmtjax.relax(mesh, 4, record=("energy",))  # in one call; the command runs chunks
    m = meshio.read(tmp_path / "s.vtu")
    np.testing.assert_allclose(m.points[:mesh.n_vertices, :2], ref.mesh.positions, atol=1e-12)
    h = io.load_history(tmp_path / "h.json")
    np.testing.assert_allclose(h["energy"], ref.history["energy"], rtol=1e-12)
    assert s["steps"] == 4 and s["after"]["inclusion_violations"] == [0, 0]
    assert s["criterion_end"] == pytest.approx(h["energy"][-1], rel=1e-12)
    assert s["criterion_end"] < s["criterion_start"]


def test_compare_writes_figure_and_tables(files, tmp_path, capsys):
    # The same mesh, steps and recorded terms as the smooth test: relax compiles once.
    code, out, _ = run(capsys, "compare", files / "disc.npy", "-o", tmp_path / "cmp",
                       "--t-in", 0, "--steps", 4, "--solvers", "relax",
                       "--criteria", "energy,2*energy", "--json")
    assert code == 0
    s = json.loads(out)
    assert [r["run"] for r in s["runs"]] == ["start", "relax"]
    for f in ("convergence.png", "comparison.csv", "comparison.md", "histories.npz"):
        assert (tmp_path / "cmp" / f).stat().st_size > 0
    table = (tmp_path / "cmp" / "comparison.csv").read_text().splitlines()
    assert table[0].split(",")[:3] == ["run", "solver", "minimises"]
    assert len(table) == 3
    md = (tmp_path / "cmp" / "comparison.md").read_text().splitlines()
    assert len(md) == 4 and md[2].startswith("| start |")
    h = io.load_history(tmp_path / "cmp" / "histories.npz")
    np.testing.assert_allclose(h["relax/2*energy"], 2 * h["relax/energy"], rtol=1e-12)
    for c in ("energy", "2*energy"):  # the table's values are the history's first and last
        assert s["runs"][0][c] == pytest.approx(h[f"relax/{c}"][0], rel=1e-9)
        assert s["runs"][1][c] == pytest.approx(h[f"relax/{c}"][-1], rel=1e-9)
    assert s["runs"][1]["inclusion_violations"] == 0


def test_smooth_hands_other_solvers_to_optimize(files, tmp_path, capsys, monkeypatch):
    # dmtjax.optimize compiles for seconds; its own tests run it. Here a stand-in that
    # checks each call against optimize's real signature (when it exists) and returns a
    # Result as documented tests the command line's side of the contract.
    real = getattr(dmtjax, "optimize", None)
    calls = []

    def optimize(mesh, criterion, **kwargs):
        if real is not None:
            inspect.signature(real).bind(mesh, criterion, **kwargs)
        calls.append((criterion, kwargs))
        hist = {"objective": np.array([3.0, 2.0, 1.5]), "time": np.array([0.0, 0.1, 0.2]),
                "energy": np.array([3.0, 2.0, 1.5])}
        return dmtjax.Result(mesh, hist, 2, "converged")

    monkeypatch.setattr(dmtjax, "optimize", optimize, raising=False)
    monkeypatch.setattr(cli, "_solver_names", lambda: ["relax", "relax-gs", "pgd"])
    code, out, _ = run(capsys, "smooth", files / "disc.npy", "-o", tmp_path / "s.svg",
                       "--t-in", 0, "--solver", "pgd", "--steps", 7,
                       "--criterion", "energy+0.5*data", "--history", tmp_path / "h.npz",
                       "--json")
    assert code == 0
    s = json.loads(out)
    ((criterion, kwargs),) = calls
    assert kwargs["solver"] == "pgd" and kwargs["max_steps"] == 7
    assert list(kwargs["record"]) == ["energy"]  # data needs t_iso: only in the objective
    mesh = dmtjax.extract_volume(np.load(files / "disc.npy"), t_in=0.0)
    expect = dmtjax.criteria.energy(mesh.positions, mesh) + 0.5 * dmtjax.criteria.data(
        mesh.positions, mesh, t_iso=0.0)  # t_iso is --t-in
    assert criterion(mesh.positions, mesh) == pytest.approx(float(expect), rel=1e-6)
    assert s["steps"] == 2 and s["stop"] == "converged"
    h = io.load_history(tmp_path / "h.npz")
    np.testing.assert_array_equal(h["energy+0.5*data"], [3.0, 2.0, 1.5])  # the objective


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


def test_progress_bar_on_request(files, tmp_path, capsys):
    code, _, err = run(capsys, "extract", files / "disc.npy", "-o", tmp_path / "d.svg",
                       "--t-in", 0, "--progress")
    assert code == 0 and "extract" in err


def test_warnings_are_one_line(tmp_path, capsys):
    nib = pytest.importorskip("nibabel")
    vol, _ = ball(6)
    affine = np.diag([-1.0, 1, 1, 1])  # a flipped x axis: not applied, and said so
    nib.save(nib.Nifti1Image(vol.astype(np.float32), affine), tmp_path / "b.nii.gz")
    code, _, err = run(capsys, "extract", tmp_path / "b.nii.gz", "-o", tmp_path / "b.ply",
                       "--t-in", 0)
    assert code == 0
    assert err.startswith("dmtjax: warning: ") and "not applied" in err
    assert len(err.strip().splitlines()) == 1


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
    (["frobnicate"], 2, "invalid choice"),
])
def test_errors_are_one_line_with_an_exit_code(files, tmp_path, capsys, argv, code, message):
    argv = [a.format(d=files, t=tmp_path) for a in argv]
    got, out, err = run(capsys, *argv)
    assert got == code and out == ""
    assert err.startswith("dmtjax: error: ") and message in err
    assert len(err.strip().splitlines()) == 1


def test_console_script_help():
    exe = shutil.which("dmtjax")
    if exe is None:
        pytest.skip("the dmtjax console script is not installed")
    r = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for command in ("extract", "smooth", "compare", "demo"):
        assert command in r.stdout
