"""Label maps out (issue 25): the walls with their label pairs in .vtu .vtk .ply, read back
by meshio, VTK and trimesh, and the command line's --labels on a NIfTI label map."""

import json

import matplotlib

matplotlib.use("Agg")

import meshio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import dmtjax  # noqa: E402
from dmtjax import cli  # noqa: E402


@pytest.fixture(scope="module")
def junction():
    """Three labels meeting along a line inside a ball of label 0's padding, on a 12^3 map
    (even values, so no label is its code)."""
    g = np.indices((12,) * 3).astype(float) - 5.5
    r, angle = np.sqrt((g ** 2).sum(0)), np.arctan2(g[1], g[0])
    lab = np.where(r < 4.5, 2 + 2 * np.digitize(angle, [-2, 0.5]), 0).astype(np.int16)
    return lab, dmtjax.extract_labels(lab)


def _read(path):
    """Points, cells and the (m, 2) label pairs of a written file: meshio for .vtu and
    .vtk, trimesh for .ply (meshio's binary PLY reader does not read face properties)."""
    if path.suffix == ".ply":
        import trimesh

        t = trimesh.load(path, process=False)
        face = t.metadata["_ply_raw"]["face"]["data"]
        return (np.asarray(t.vertices), np.asarray(t.faces),
                np.column_stack([face["labels_in"], face["labels_out"]]))
    m = meshio.read(path)
    (block,) = m.cells
    return m.points, block.data, m.cell_data["labels"][0]


def _expected(mesh, labels):
    """The network (``labels=True``) or one label's surface (an int), from
    :func:`dmtjax.surface`, with points as float32 as the files hold them."""
    pts, cells, pairs = mesh.surface(face_labels=True, labels=None if labels is True else labels)
    x = np.zeros((len(pts), 3), np.float32)
    x[:, :pts.shape[1]] = pts
    return x, cells, pairs


def _closed(cells) -> bool:
    """Every directed edge of a triangle surface matched by one the other way."""
    e = cells[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return sorted(map(tuple, e.tolist())) == sorted(map(tuple, e[:, ::-1].tolist()))


@pytest.mark.parametrize("ext", [".vtu", ".vtk", ".ply"])
def test_walls_and_label_surfaces_read_back(junction, tmp_path, ext):
    lab, mesh = junction
    for labels in (True, 4):  # the network; one label's closed surface
        mesh.write(tmp_path / f"w{ext}", labels=labels)
        pts, cells, pairs = _read(tmp_path / f"w{ext}")
        x, c, p = _expected(mesh, labels)
        np.testing.assert_array_equal(pts, x)
        np.testing.assert_array_equal(cells, c)
        np.testing.assert_array_equal(pairs, p)
    assert (pairs[:, 0] == 4).all() and _closed(cells)
    mesh.write(tmp_path / f"p{ext}")  # no labels asked for: none written
    assert b"labels" not in (tmp_path / f"p{ext}").read_bytes()
    # Two labels: each wall once (the 2|4 wall too), each label's closed surface the
    # cells whose pair holds it, turned to face away from it.
    mesh.write(tmp_path / f"s{ext}", labels=[2, 4])
    pts, cells, pairs = _read(tmp_path / f"s{ext}")
    net = _expected(mesh, True)[2]
    assert len(cells) == np.isin(net, [2, 4]).any(axis=1).sum()
    assert np.isin(pairs[:, 0], [2, 4]).all() and (pairs[:, 0] != pairs[:, 1]).all()
    for label in (2, 4):
        mine = (pairs == label).any(axis=1)
        own = np.where((pairs[mine, 0] == label)[:, None], cells[mine], cells[mine, ::-1])
        x, c, _ = _expected(mesh, label)
        assert _closed(own)
        assert sorted(map(tuple, pts[own].reshape(len(own), -1).tolist())) == \
            sorted(map(tuple, x[c].reshape(len(c), -1).tolist()))


def test_vtk_readers_and_attributes(junction, tmp_path):
    vtk = pytest.importorskip("vtk")  # ParaView's readers
    from vtk.util.numpy_support import vtk_to_numpy

    _, mesh = junction
    x, c, p = _expected(mesh, 6)
    for ext, reader in ((".vtu", vtk.vtkXMLUnstructuredGridReader),
                        (".vtk", vtk.vtkUnstructuredGridReader)):
        mesh.write(tmp_path / f"w{ext}", labels=6, attributes=True)
        r = reader()
        r.SetFileName(str(tmp_path / f"w{ext}"))
        r.Update()
        g = r.GetOutput()
        np.testing.assert_array_equal(vtk_to_numpy(g.GetPoints().GetData()), x)
        np.testing.assert_array_equal(
            vtk_to_numpy(g.GetCells().GetConnectivityArray()).reshape(-1, 3), c)
        np.testing.assert_array_equal(vtk_to_numpy(g.GetCellData().GetArray("labels")), p)
        # The per-point data of the points kept: the dual vertices' own indices.
        vertex = vtk_to_numpy(g.GetPointData().GetArray("vertex"))
        real = vertex >= 0
        np.testing.assert_array_equal(vtk_to_numpy(g.GetPoints().GetData())[real],
                                      np.asarray(mesh.positions)[vertex[real]])


def test_2d_walls_and_other_formats(tmp_path):
    lab = np.zeros((9, 10), np.int8)
    lab[2:7, 2:5], lab[2:7, 5:8] = 3, 5  # two squares sharing a side: two junctions
    mesh = dmtjax.extract_labels(lab)
    mesh.write(tmp_path / "c.vtu", labels=True)
    m = meshio.read(tmp_path / "c.vtu")
    pts, cells, pairs = mesh.surface(face_labels=True)
    np.testing.assert_array_equal(m.cells_dict["line"], cells)
    np.testing.assert_array_equal(m.cell_data["labels"][0], pairs)
    np.testing.assert_array_equal(m.points[:, :2], pts.astype(np.float32))
    # .obj and .stl hold the cells alone: one label's closed surface, say.
    _, mesh3 = _junction_small()
    mesh3.write(tmp_path / "w.obj", labels=2)
    np.testing.assert_array_equal(meshio.read(tmp_path / "w.obj").cells_dict["triangle"],
                                  mesh3.surface(labels=2)[1])


def _junction_small():
    lab = np.zeros((5, 5, 5), np.int8)
    lab[1:4, 1:4, 1:3], lab[1:4, 1:4, 3] = 2, 1
    return lab, dmtjax.extract_labels(lab)


def test_bad_label_writes(junction, tmp_path):
    _, mesh = junction
    for path, labels, problem in [("w.vtu", 7, "label 7 has no walls"),
                                  ("w.vtu", [2, 9], "label 9 has no walls"),
                                  ("w.vtu", "all", "labels must be True"),
                                  ("w.vtu", 2.0, "labels must be True"),
                                  ("w.vtu", [], "labels must be True"),
                                  ("w.vtu", False, "labels must be True")]:
        with pytest.raises(ValueError, match=problem):
            dmtjax.io.write_mesh(mesh, tmp_path / path, labels=labels)
    disc = dmtjax.extract_labels(np.pad(np.ones((3, 3), np.int8), 2))
    with pytest.raises(ValueError, match="curves without labels"):
        dmtjax.io.write_mesh(disc, tmp_path / "c.csv", labels=True)
    assert not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def atlas(tmp_path_factory, junction):
    """The junction map as a NIfTI file with a rotating, scaling affine."""
    nib = pytest.importorskip("nibabel")
    d = tmp_path_factory.mktemp("atlas")
    a = np.array([[0, -1.5, 0, 10], [1.25, 0, 0, -3], [0, 0, 0.5, 2], [0, 0, 0, 1.0]])
    nib.save(nib.Nifti1Image(junction[0], a), d / "atlas.nii.gz")
    return d / "atlas.nii.gz", a


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_extract_labels(atlas, junction, tmp_path, capsys):
    path, a = atlas
    lab, mesh = junction
    code, out, _ = run(capsys, "extract", path, "--labels", "-o", tmp_path / "w.vtu",
                       "--json", "-q")
    assert code == 0
    s = json.loads(out)
    values, counts = np.unique(lab, return_counts=True)
    assert s["labels"] == 4 and s["label_voxels"] == dict(zip(map(str, values.tolist()),
                                                             counts.tolist()))
    assert s["label_inclusion_wrong"] == 0 and s["label_surfaces_closed"]
    assert s["label_inclusion_checked_points"] > 0 and s["vertices_outside_simplex"] == 0
    world = dmtjax.extract_labels(lab, affine=a)  # world coordinates from the affine
    pts, cells, pairs = _read(tmp_path / "w.vtu")
    x, c, p = _expected(world, True)
    np.testing.assert_array_equal(pts, x)
    np.testing.assert_array_equal(cells, c)
    np.testing.assert_array_equal(pairs, p)
    assert s["vertices"] == world.n_vertices == mesh.n_vertices
    # Selected labels: their walls, each once; each label's closed surface in world space.
    code, out, _ = run(capsys, "extract", path, "--labels", "4,6", "-o", tmp_path / "s.ply",
                       "-q")
    assert code == 0 and "label_inclusion_wrong: 0" in out
    pts, cells, pairs = _read(tmp_path / "s.ply")
    net = _expected(world, True)[2]
    assert len(cells) == np.isin(net, [4, 6]).any(axis=1).sum()
    assert set(np.unique(pairs[:, 0]).tolist()) == {4, 6}


def test_cli_smooth_and_compare_labels(atlas, junction, tmp_path, capsys):
    path, a = atlas
    code, out, _ = run(capsys, "smooth", path, "--labels", "-o", tmp_path / "s.vtk",
                       "--steps", 5, "--json", "-q")
    assert code == 0
    s = json.loads(out)
    assert s["after"]["label_inclusion_wrong"] == 0 and s["after"]["label_surfaces_closed"]
    smoothed = dmtjax.relax(dmtjax.extract_labels(junction[0], affine=a), 5).mesh
    pts, cells, pairs = _read(tmp_path / "s.vtk")
    x, c, p = _expected(smoothed, True)
    np.testing.assert_array_equal(cells, c)
    np.testing.assert_array_equal(pairs, p)
    np.testing.assert_allclose(pts, x, rtol=1e-6, atol=1e-6)
    code, out, _ = run(capsys, "compare", path, "--labels", "-o", tmp_path / "c",
                       "--steps", 3, "--solvers", "relax", "--json", "-q")
    assert code == 0
    rows = json.loads(out)["runs"]
    assert [r["label_inclusion_wrong"] for r in rows] == [0, 0]


@pytest.mark.parametrize("argv, code, message", [
    (["extract", "{a}", "-o", "{t}/x.vtu"], 2, "required: --t-in (or --labels"),
    (["extract", "{a}", "--labels", "-o", "{t}/x.vtu", "--t-in", "1"], 2,
     "takes no thresholds: drop --t-in"),
    (["extract", "{a}", "--labels", "3,x", "-o", "{t}/x.vtu"], 2, "integer labels"),
    (["extract", "{a}", "--labels", "3", "-o", "{t}/x.vtu"], 1, "label 3 is not in the map"),
    (["extract", "{a}", "--labels", "-o", "{t}/x.csv"], 1, ".csv holds 2D curves"),
    (["smooth", "{a}", "--labels", "-o", "{t}/x.vtu", "--criterion", "data"], 1,
     "data criterion needs t_iso"),
    (["extract", "{f}", "--labels", "-o", "{t}/x.vtu"], 1, "not integers"),
])
def test_cli_label_errors(atlas, tmp_path, capsys, argv, code, message):
    nib = pytest.importorskip("nibabel")
    nib.save(nib.Nifti1Image(np.linspace(0, 1, 27).reshape(3, 3, 3), np.eye(4)),
             tmp_path / "f.nii")
    argv = [v.format(a=atlas[0], t=tmp_path, f=tmp_path / "f.nii") for v in argv]
    got, _, err = run(capsys, *argv, "-q")
    assert got == code and message in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.nii"]
