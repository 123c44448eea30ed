import errno
import json
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest
from helpers import ball

import dmtjax
from dmtjax import io


@pytest.fixture(scope="module")
def ball3():
    dens, _ = ball(8)
    return dmtjax.extract_volume(dens, t_in=0.0, spacing=(1.0, 0.5, 2.0), origin=(1, 2, 3))


@pytest.fixture(scope="module")
def disc():
    dens, _ = ball(10, d=2)
    return dmtjax.extract_volume(dens, t_in=0.0)


# ------------------------------------------------------------------------------------------
# volumes


def test_npy_and_npz_volumes_round_trip(tmp_path):
    vol = np.random.default_rng(0).random((4, 5, 6))
    np.save(tmp_path / "v.npy", vol)
    v, s, o = io.load_volume(tmp_path / "v.npy")
    np.testing.assert_array_equal(v, vol)
    np.testing.assert_array_equal(s, [1, 1, 1])
    np.testing.assert_array_equal(o, [0, 0, 0])
    np.savez(tmp_path / "v.npz", volume=vol.astype(np.int16), spacing=0.5, origin=[1, 2, 3])
    v, s, o = io.load_volume(tmp_path / "v.npz")
    assert v.dtype == np.float64
    np.testing.assert_array_equal(v, vol.astype(np.int16))
    np.testing.assert_array_equal(s, [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(o, [1, 2, 3])


def test_volume_dtype(tmp_path):
    """dtype=None keeps the file's precision: float32 for float32 and integers of up to 16
    bits (exact in float32), float64 for wider ones; float32/float64 force one; the
    default stays float64; anything else is refused by name."""
    vol = np.random.default_rng(0).integers(-3000, 3000, (3, 4, 5))
    cases = [(vol.astype(np.float32), np.float32), (vol.astype(np.int16), np.float32),
             (vol.astype(np.uint8), np.float32), (vol.astype(np.int32), np.float64),
             (vol.astype(np.float64), np.float64)]
    for i, (a, want) in enumerate(cases):
        np.save(tmp_path / f"{i}.npy", a)
        v = io.load_volume(tmp_path / f"{i}.npy", dtype=None)[0]
        assert v.dtype == want, a.dtype
        np.testing.assert_array_equal(v, a)
        assert io.load_volume(tmp_path / f"{i}.npy")[0].dtype == np.float64
        assert io.load_volume(tmp_path / f"{i}.npy", dtype=np.float32)[0].dtype == np.float32
    for bad in (np.int16, "nonsense"):
        with pytest.raises(ValueError, match="dtype must be float32, float64 or None"):
            io.load_volume(tmp_path / "0.npy", dtype=bad)


def test_nifti_round_trip(tmp_path):
    nib = pytest.importorskip("nibabel")
    vol = np.random.default_rng(1).random((4, 5, 6)).astype(np.float32)
    affine = np.diag([0.5, 0.75, 2.0, 1.0])
    affine[:3, 3] = [-10, 20, 5]
    for name in ("v.nii", "v.nii.gz"):
        nib.save(nib.Nifti1Image(vol, affine), tmp_path / name)
        v, s, o = io.load_volume(tmp_path / name)
        np.testing.assert_array_equal(v, vol)
        np.testing.assert_allclose(s, [0.5, 0.75, 2.0])
        np.testing.assert_allclose(o, [-10, 20, 5])


def test_nifti_rotation_is_not_applied_and_says_so(tmp_path):
    nib = pytest.importorskip("nibabel")
    c, s = np.cos(0.3), np.sin(0.3)
    affine = np.array([[c, -s, 0, 1], [s, c, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1]])
    nib.save(nib.Nifti1Image(np.zeros((3, 3, 3), np.float32), affine), tmp_path / "r.nii")
    with pytest.warns(UserWarning, match="r.nii: the orientation .* is not applied"):
        _, spacing, origin = io.load_volume(tmp_path / "r.nii")
    np.testing.assert_allclose(spacing, [1, 1, 2])
    np.testing.assert_allclose(origin, [1, 2, 3])


def _rotated_flipped(d=3):
    """A voxel-to-world affine with a rotation, a flip (det < 0) and unequal voxel sizes."""
    c, s = np.cos(0.4), np.sin(0.4)
    lin = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([-0.8, 1.1, 2.5])
    a = np.eye(4)
    a[:3, :3], a[:3, 3] = lin, [-30.0, 12.0, 7.5]
    return a if d == 3 else a[np.ix_([0, 1, 3], [0, 1, 3])]


def test_nifti_affine_and_4d_series(tmp_path):
    nib = pytest.importorskip("nibabel")
    series = np.random.default_rng(5).random((3, 4, 5, 2)).astype(np.float32)
    affine = _rotated_flipped()
    nib.save(nib.Nifti1Image(series, affine), tmp_path / "s.nii.gz")
    v, a = io.load_volume(tmp_path / "s.nii.gz", volume=1, return_affine=True)
    np.testing.assert_array_equal(v, series[..., 1])
    np.testing.assert_allclose(a, affine, atol=1e-6)  # stored as float32
    with pytest.raises(ValueError, match=r"s.nii.gz: a 4D series of 2 volumes .* volume=K "
                                         r"\(on the command line --volume K\)"):
        io.load_volume(tmp_path / "s.nii.gz")
    with pytest.raises(ValueError, match="volume=2 is out of range: the series has 2"):
        io.load_volume(tmp_path / "s.nii.gz", volume=2)
    nib.save(nib.Nifti1Image(series[..., 0], affine), tmp_path / "v.nii")
    with pytest.raises(ValueError, match=r"volume=0 picks one volume of a 4D series, but "
                                         r"the data has shape \(3, 4, 5\)"):
        io.load_volume(tmp_path / "v.nii", volume=0)


def test_affines_of_the_other_formats(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((2, 3)))
    np.testing.assert_array_equal(io.load_volume(tmp_path / "v.npy", return_affine=True)[1],
                                  np.eye(3))
    np.savez(tmp_path / "v.npz", volume=np.zeros((2, 3, 4)), spacing=[1, 2, 3], origin=-1)
    np.testing.assert_array_equal(io.load_volume(tmp_path / "v.npz", return_affine=True)[1],
                                  [[1, 0, 0, -1], [0, 2, 0, -1], [0, 0, 3, -1], [0, 0, 0, 1]])
    import matplotlib.image

    matplotlib.image.imsave(tmp_path / "p.png", np.zeros((4, 6)), cmap="gray")
    v, a = io.load_volume(tmp_path / "p.png", return_affine=True)
    # row 0 is the top of the picture: pixel (row 0, column 5) is at x = 5, y = 3 (up)
    np.testing.assert_array_equal(a @ [0, 5, 1], [5, 3, 1])
    np.testing.assert_array_equal(a @ [3, 0, 1], [0, 0, 1])


@pytest.mark.parametrize("flip", [1.0, -1.0])
def test_extract_volume_in_world_coordinates(disc, flip):
    dens, _ = ball(10, d=2)
    a = _rotated_flipped(d=2) @ np.diag([flip, 1.0, 1.0])  # det < 0 without the flip
    mesh = dmtjax.extract_volume(dens, t_in=0.0, affine=a)
    lin, t = a[:2, :2], a[:2, 2]
    np.testing.assert_allclose((mesh.positions - t) @ np.linalg.inv(lin).T, disc.positions,
                               atol=1e-12)
    order = [0, 1, 2] if np.linalg.det(lin) > 0 else [0, 2, 1]  # the last two swapped
    np.testing.assert_allclose(np.asarray(mesh.simplices)[:, order],
                               np.asarray(disc.simplices) @ lin.T + t, atol=1e-12)
    assert dmtjax.is_closed(mesh)  # still oriented: inside on the left, positive area
    assert dmtjax.signed_volume(mesh) == pytest.approx(
        dmtjax.signed_volume(disc) * abs(np.linalg.det(lin)), rel=1e-12)
    assert np.all(np.linalg.det(np.asarray(mesh.simplices)[:, 1:] - mesh.simplices[:, :1]) > 0)
    grid = np.indices(dens.shape).reshape(2, -1).T @ lin.T + t
    assert dmtjax.point_inclusion(mesh, grid, dmtjax.segment(dens.ravel(), 0.0)) == (0, 0)


def _rings(mesh) -> set:
    """Each ring as (vertices, next corners, edge corners), a closed one from its smallest
    vertex: the rings whatever order they are stored in and wherever a closed one starts."""
    out, off = set(), np.asarray(mesh.ring_offsets)
    for r, (a, b) in enumerate(zip(off[:-1], off[1:])):
        v, nx = np.asarray(mesh.ring_vertices)[a:b], np.asarray(mesh.ring_next)[a:b]
        e = np.asarray(mesh.ring_edge)[a:b]
        k = int(np.argmin(v)) if mesh.ring_closed[r] else 0
        out.add((*np.roll(v, -k).tolist(), *np.roll(nx, -k).tolist(),
                 *map(tuple, np.roll(e, -k, axis=0).tolist())))
    return out


@pytest.mark.parametrize("case", ["padded", "open", "unknown band", "2d open"])
def test_flipping_affine_gives_the_rings_built_from_scratch(case):
    from dmtjax._extraction.dual import build

    vol = {"padded": ball(6)[0], "open": ball(6)[0][1:], "unknown band": ball(7)[0],
           "2d open": ball(9, d=2)[0][2:]}[case]
    kw = {"padded": {}, "open": {"pad": False}, "unknown band": {"t_out": -0.3},
          "2d open": {"pad": False}}[case]
    d = vol.ndim
    a = np.eye(d + 1)
    a[0, 0], a[:d, d] = -1.5, 3.0
    mesh = dmtjax.extract_volume(vol, t_in=0.0, affine=a, **kw)
    # The reference: the same (reordered) simplices, their rings built by _dual.build
    _, ids = np.unique(mesh.simplices.reshape(-1, d), axis=0, return_inverse=True)
    ref = build(mesh.simplices, ids.reshape(-1, d + 1), mesh.labels, mesh.densities,
                mesh.neighbors, mesh.simplex_ids, mesh.corners)
    assert np.all(np.linalg.det(mesh.simplices[:, 1:] - mesh.simplices[:, :1]) > 0)
    np.testing.assert_array_equal(mesh.edges, ref.edges)
    np.testing.assert_array_equal(mesh.neighbors, ref.neighbors)
    assert _rings(mesh) == _rings(ref)
    assert dmtjax.is_closed(mesh) == (case in ("padded", "unknown band"))


def test_extract_volume_bad_affine():
    v = np.zeros((3, 3))
    v[1, 1] = 1
    for a, problem in [(np.eye(4), r"\(3, 3\) matrix"), (np.diag([1, 0, 1]), "singular"),
                       (np.ones((3, 3)), "last row"), (np.full((3, 3), np.nan), "NaN")]:
        with pytest.raises(ValueError, match=problem):
            dmtjax.extract_volume(v, t_in=0.5, affine=a)
    with pytest.raises(ValueError, match="either affine or spacing"):
        dmtjax.extract_volume(v, t_in=0.5, affine=np.eye(3), spacing=2)


def test_png_is_read_as_grey(tmp_path):
    import matplotlib.image

    rgb = np.random.default_rng(2).integers(0, 256, (5, 7, 3)).astype(np.uint8)
    matplotlib.image.imsave(tmp_path / "c.png", rgb)  # 8 bits per channel, stored exactly
    v, s, o = io.load_volume(tmp_path / "c.png")
    assert v.shape == (5, 7) and s.shape == o.shape == (2,)
    np.testing.assert_allclose(v, rgb / 255 @ [0.299, 0.587, 0.114], atol=1e-6)


def _dicom_slice(path, img, z, spacing=(0.5, 0.8), thickness=2.0):
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=[str(path)])
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.Rows, ds.Columns = img.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    ds.PixelSpacing = list(spacing)
    ds.SliceThickness = thickness
    ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    ds.ImagePositionPatient = [-3.0, 4.0, z]
    ds.RescaleSlope, ds.RescaleIntercept = 1, -1024
    ds.PixelData = img.astype(np.int16).tobytes()
    pydicom.dcmwrite(path, ds, enforce_file_format=True)


def test_dicom_series_sorted_by_position(tmp_path):
    pytest.importorskip("pydicom")
    rng = np.random.default_rng(3)
    imgs = rng.integers(0, 2000, (3, 4, 5))  # (slice, row, column)
    for name, k in (("b.dcm", 2), ("c.dcm", 0), ("a.dcm", 1)):  # file order != slice order
        _dicom_slice(tmp_path / name, imgs[k], z=10.0 + 2.5 * k)
    v, s, o = io.load_volume(tmp_path)
    assert v.shape == (5, 4, 3)  # (column, row, slice): x, y, z
    np.testing.assert_array_equal(v, imgs.transpose(2, 1, 0) - 1024.0)
    # int16 with an integer rescale: Hounsfield units, exact in float32
    v32 = io.load_volume(tmp_path, dtype=None)[0]
    assert v32.dtype == np.float32
    np.testing.assert_array_equal(v32, v)
    np.testing.assert_allclose(s, [0.8, 0.5, 2.5])
    np.testing.assert_allclose(o, [-3, 4, 10])


def test_dicom_affine_is_patient_space(tmp_path):
    pytest.importorskip("pydicom")
    imgs = np.zeros((2, 4, 5))
    for k in range(2):
        _dicom_slice(tmp_path / f"{k}.dcm", imgs[k], z=10.0 + 2.5 * k)
    v, a = io.load_volume(tmp_path, return_affine=True)
    # voxel (column i, row j, slice k) at ImagePositionPatient + (0.8 i, 0.5 j, 2.5 k)
    np.testing.assert_allclose(a @ [4, 3, 1, 1], [-3 + 3.2, 4 + 1.5, 12.5, 1])


def test_bad_dicom_folders(tmp_path):
    pytest.importorskip("pydicom")
    with pytest.raises(ValueError, match="no.*dcm|found none"):
        io.load_volume(tmp_path)
    (tmp_path / "junk.dcm").write_text("not dicom")
    with pytest.raises(ValueError, match="junk.dcm: cannot read as a DICOM slice"):
        io.load_volume(tmp_path)
    (tmp_path / "junk.dcm").unlink()
    _dicom_slice(tmp_path / "a.dcm", np.zeros((2, 2)), z=0.0)
    _dicom_slice(tmp_path / "b.dcm", np.zeros((2, 2)), z=0.0)
    with pytest.raises(ValueError, match="share one position"):
        io.load_volume(tmp_path)


@pytest.mark.parametrize("make, problem", [
    (lambda p: np.save(p / "v.npy", np.zeros(5)), "2D or 3D array"),
    (lambda p: np.save(p / "v.npy", np.full((2, 2), np.nan)), "NaN or inf"),
    (lambda p: np.save(p / "v.npy", np.array([["a", "b"]])), "real numbers"),
    (lambda p: (p / "v.npy").write_bytes(b"garbage"), "cannot read as .npy"),
    (lambda p: np.savez(p / "v.npz", vol=np.zeros((2, 2))), "no array 'volume'"),
    (lambda p: np.savez(p / "v.npz", volume=np.zeros((2, 2)), spacing=[1, 2, 3]),
     "spacing must be a number or have length 2"),
    (lambda p: np.savez(p / "v.npz", volume=np.zeros((2, 2)), spacing=-1), "positive"),
    (lambda p: (p / "v.npz").write_bytes(b"garbage"), "cannot read as .npz"),
    (lambda p: (p / "v.nii").write_bytes(b"garbage"), "cannot read as NIfTI"),
    (lambda p: (p / "v.png").write_bytes(b"garbage"), "cannot read as PNG"),
    (lambda p: (p / "v.xyz").write_bytes(b""), "unknown volume extension '.xyz'"),
    (lambda p: np.savez(p / "v.npz", volume=np.zeros((2, 2)), spacing="1.5"),
     r"spacing must hold numbers, got '1.5'"),
    (lambda p: np.save(p / "v.npy", np.zeros((2, 2, 2, 3))), "a 4D series of 3 volumes"),
])
def test_bad_volume_files(tmp_path, make, problem):
    make(tmp_path)
    (path,) = tmp_path.iterdir()
    with pytest.raises(ValueError, match=problem) as e:
        io.load_volume(path)
    assert str(e.value).startswith(str(path))


def test_truncated_and_complex_nifti(tmp_path):
    nib = pytest.importorskip("nibabel")
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.float32), np.eye(4)), tmp_path / "t.nii")
    data = (tmp_path / "t.nii").read_bytes()
    (tmp_path / "t.nii").write_bytes(data[:-50])
    with pytest.raises(ValueError, match=r"t.nii: cannot read as NIfTI: .*") as e:
        io.load_volume(tmp_path / "t.nii")
    assert "\n" not in str(e.value)
    nib.save(nib.Nifti1Image(np.ones((2, 2, 2), np.complex64), np.eye(4)), tmp_path / "c.nii")
    with pytest.raises(ValueError, match=r"c.nii: complex voxel data \(complex64\)"):
        io.load_volume(tmp_path / "c.nii")


def test_missing_files():
    with pytest.raises(FileNotFoundError, match="nowhere.npy: no such file"):
        io.load_volume("nowhere.npy")
    with pytest.raises(FileNotFoundError, match="nowhere.csv"):
        io.load_points("nowhere.csv")
    with pytest.raises(FileNotFoundError, match="nowhere.json"):
        io.load_history("nowhere.json")


# ------------------------------------------------------------------------------------------
# points


@pytest.fixture
def cloud():
    rng = np.random.default_rng(4)
    return rng.random((20, 3)), rng.standard_normal(20)


@pytest.mark.parametrize("header", [None, "x,y,z,density", "density,z,id,y,x"])
def test_csv_points(tmp_path, cloud, header):
    pts, dens = cloud
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "density": dens,
            "id": np.arange(20)}
    names = (header or "x,y,z,density").split(",")
    table = np.column_stack([cols[c] for c in names])
    rows = [",".join(repr(float(v)) for v in r) for r in table]
    (tmp_path / "p.csv").write_text("\n".join(([header] if header else []) + rows) + "\n")
    p, d = io.load_points(tmp_path / "p.csv")
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(d, dens)


def test_csv_with_a_byte_order_mark(tmp_path):
    (tmp_path / "p.csv").write_bytes("x,y,density\n1,2,3\n".encode("utf-8-sig"))
    p, d = io.load_points(tmp_path / "p.csv")
    np.testing.assert_array_equal(p, [[1, 2]])
    np.testing.assert_array_equal(d, [3])


def test_csv_2d_points(tmp_path, cloud):
    pts, dens = cloud
    np.savetxt(tmp_path / "p.csv", np.column_stack([pts[:, :2], dens]), delimiter=",",
               fmt="%.17g")
    p, d = io.load_points(tmp_path / "p.csv")
    assert p.shape == (20, 2)
    np.testing.assert_array_equal(p, pts[:, :2])
    np.testing.assert_array_equal(d, dens)


def test_npy_and_ply_points(tmp_path, cloud):
    pts, dens = cloud
    np.save(tmp_path / "p.npy", np.column_stack([pts, dens]))
    p, d = io.load_points(tmp_path / "p.npy")
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(d, dens)
    for binary in (True, False):
        meshio.write(tmp_path / "p.ply", meshio.Mesh(pts, [], point_data={"density": dens}),
                     binary=binary)
        p, d = io.load_points(tmp_path / "p.ply")
        np.testing.assert_allclose(p, pts, rtol=1e-12)
        np.testing.assert_allclose(d, dens, rtol=1e-12)


def test_loaded_points_extract(tmp_path):
    g = np.indices((6, 6, 6)).reshape(3, -1).T.astype(float)
    dens = 2.0 - np.linalg.norm(g - 2.5, axis=1)
    np.savetxt(tmp_path / "p.csv", np.column_stack([g, dens]), delimiter=",",
               header="x,y,z,density", comments="")
    mesh = dmtjax.extract(*io.load_points(tmp_path / "p.csv"), t_in=0.0)
    assert dmtjax.is_closed(mesh) and dmtjax.euler_characteristic(mesh) == 2


@pytest.mark.parametrize("name, content, problem", [
    ("p.csv", "x,y,z\n1,2,3\n", "missing density column"),
    ("p.csv", "x,y,density\n1,2\n", "header names 3 columns|cannot read"),
    ("p.csv", "1,2,3,4,5\n", "expected 3 or 4 columns"),
    ("p.csv", "1,2,3\n1,two,3\n", "cannot read as CSV numbers"),
    ("p.csv", "1,2,nan\n", "densities contain NaN"),
    ("p.csv", "x,y,density\n", "no points"),
    ("p.ply", "garbage", "cannot read as PLY"),
    ("p.ply", "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int "
     "vertex_indices\nend_header\n3 0 1 2\n", "no vertices"),
    ("p.txt", "1,2,3", "unknown points extension '.txt'"),
])
def test_bad_point_files(tmp_path, name, content, problem):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(ValueError, match=problem) as e:
        io.load_points(path)
    assert str(e.value).startswith(str(path))


def test_bad_point_arrays(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"a.npy: points must be .* got shape \(5, 2\)"):
        io.load_points(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", np.array([[0, 0, np.inf, 1.0]]))
    with pytest.raises(ValueError, match="b.npy: coordinates contain NaN"):
        io.load_points(tmp_path / "b.npy")
    meshio.write(tmp_path / "c.ply", meshio.Mesh(np.zeros((3, 3)), []))
    with pytest.raises(ValueError, match="c.ply: missing vertex property 'density'"):
        io.load_points(tmp_path / "c.ply")


# ------------------------------------------------------------------------------------------
# meshes and curves


MESH_EXTS = [".obj", ".ply", ".stl", ".vtk", ".vtu"]


def _corners(points, cells):
    """Each cell's corner coordinates, rows sorted: the same for any numbering of points
    (STL has none: meshio merges its corners)."""
    c = points[cells].reshape(len(cells), -1)
    return c[np.lexsort(c.T[::-1])]


@pytest.mark.parametrize("ext", MESH_EXTS)
@pytest.mark.parametrize("kind", ["conforming", "fan"])
def test_3d_mesh_round_trip(tmp_path, ball3, ext, kind):
    pts, tri = dmtjax.surface(ball3, kind=kind)
    path = tmp_path / f"m{ext}"
    io.write_mesh(ball3, path, kind=kind)
    m = meshio.read(path)
    (block,) = m.cells
    assert block.type == "triangle" and len(block.data) == len(tri)
    x32 = pts.astype(np.float32)  # the stated precision: float32, every format
    got = m.points.astype(np.float32)  # (OBJ's nine digits, read as float64, round to it)
    assert m.points.dtype.kind == "f" and m.points.itemsize == (8 if ext == ".obj" else 4)
    np.testing.assert_array_equal(_corners(got, block.data), _corners(x32, tri))
    if ext != ".stl":
        np.testing.assert_array_equal(got, x32)
        np.testing.assert_array_equal(block.data, tri)
    assert m.point_data == {}  # the plain mesh
    ball3.write(tmp_path / f"again{ext}", kind=kind)  # same input, same bytes
    assert (tmp_path / f"again{ext}").read_bytes() == path.read_bytes()


def _check_attributes(m, mesh, displacement_dims=3):
    n = mesh.n_vertices
    np.testing.assert_array_equal(m.point_data["vertex"][:n], np.arange(n))
    assert np.all(m.point_data["vertex"][n:] == -1)
    np.testing.assert_array_equal(m.point_data["simplex_id"][:n], mesh.simplex_ids)
    assert np.all(m.point_data["simplex_id"][n:] == -1)
    disp = (np.column_stack([m.point_data[f"displacement_{c}"] for c in "xyz"])
            if "displacement_x" in m.point_data else m.point_data["displacement"])
    centroid = np.asarray(mesh.simplices).mean(axis=1)
    d = mesh.dim
    np.testing.assert_allclose(disp[:n, :d], np.asarray(mesh.positions) - centroid,
                               atol=1e-12)
    assert np.all(disp[:n, d:] == 0) and np.isnan(disp[n:]).all()


@pytest.mark.parametrize("ext", [".ply", ".vtk", ".vtu"])
def test_3d_mesh_attributes_round_trip(tmp_path, ball3, ext):
    pts, tri = dmtjax.surface(ball3)
    io.write_mesh(ball3, tmp_path / f"m{ext}", attributes=True)
    m = meshio.read(tmp_path / f"m{ext}")
    np.testing.assert_array_equal(m.points, pts)  # float64, as the mesh has them
    np.testing.assert_array_equal(m.cells[0].data, tri)
    _check_attributes(m, ball3)


@pytest.mark.parametrize("ext", [".ply", ".vtk", ".vtu"])
@pytest.mark.parametrize("attributes", [False, True])
def test_2d_mesh_round_trip_through_meshio(tmp_path, disc, ext, attributes):
    pts, seg = dmtjax.surface(disc)
    io.write_mesh(disc, tmp_path / f"c{ext}", attributes=attributes)
    m = meshio.read(tmp_path / f"c{ext}")
    assert m.cells[0].type == "line"
    np.testing.assert_array_equal(m.cells[0].data, seg)
    np.testing.assert_array_equal(m.points[:, :2], pts if attributes else pts.astype(np.float32))
    assert np.all(m.points[:, 2] == 0)
    if attributes:
        _check_attributes(m, disc)
    else:
        assert m.point_data == {}


def test_ply_and_stl_read_by_trimesh(tmp_path, ball3):
    trimesh = pytest.importorskip("trimesh")
    pts, tri = dmtjax.surface(ball3)
    x32 = pts.astype(np.float32)
    for attributes in (False, True):
        io.write_mesh(ball3, tmp_path / "m.ply", attributes=attributes)
        t = trimesh.load(tmp_path / "m.ply", process=False)
        np.testing.assert_array_equal(t.vertices, pts if attributes else x32)
        np.testing.assert_array_equal(t.faces, tri)
    io.write_mesh(ball3, tmp_path / "m.stl")
    t = trimesh.load(tmp_path / "m.stl", process=False)
    np.testing.assert_array_equal(_corners(t.vertices, t.faces), _corners(x32, tri))
    # the stored normals: unit, outward (the triangles are counter-clockwise from outside)
    rec = np.fromfile(tmp_path / "m.stl", [("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                           ("a", "<u2")], offset=84)
    c = np.cross(x32[tri[:, 1]] - x32[tri[:, 0]], x32[tri[:, 2]] - x32[tri[:, 0]])
    np.testing.assert_allclose(rec["n"], c / np.linalg.norm(c, axis=1, keepdims=True),
                               atol=1e-6)
    np.testing.assert_array_equal(rec["v"], x32[tri])


def test_vtu_and_vtk_read_by_vtk(tmp_path, ball3):
    vtk = pytest.importorskip("vtk")  # ParaView's readers
    from vtk.util.numpy_support import vtk_to_numpy

    pts, tri = dmtjax.surface(ball3)
    for attributes in (False, True):
        for ext, reader in ((".vtu", vtk.vtkXMLUnstructuredGridReader),
                            (".vtk", vtk.vtkUnstructuredGridReader)):
            io.write_mesh(ball3, tmp_path / f"m{ext}", attributes=attributes)
            r = reader()
            r.SetFileName(str(tmp_path / f"m{ext}"))
            r.Update()
            g = r.GetOutput()
            np.testing.assert_array_equal(vtk_to_numpy(g.GetPoints().GetData()),
                                          pts if attributes else pts.astype(np.float32))
            cells = vtk_to_numpy(g.GetCells().GetConnectivityArray()).reshape(-1, 3)
            np.testing.assert_array_equal(cells, tri)
            assert {g.GetCellType(i) for i in range(g.GetNumberOfCells())} == {5}  # triangles
            pd = g.GetPointData()
            assert pd.GetNumberOfArrays() == (3 if attributes else 0)
            if attributes:
                np.testing.assert_array_equal(vtk_to_numpy(pd.GetArray("simplex_id"))[
                    :ball3.n_vertices], ball3.simplex_ids)


def test_obj_numbers_are_nine_digit_g_and_read_back_exactly():
    from dmtjax._files import write as _write
    rng = np.random.default_rng(3)
    bits = rng.integers(0, 2**32, 30000, dtype=np.uint64).astype(np.uint32)
    anything = bits.view(np.float32)  # every exponent, subnormals too
    anything = anything[np.isfinite(anything)]
    mm = (rng.random(30000) * 2e3 - 1e3).astype(np.float32)
    edges = np.array([0, -0.0, 1, -1, 513 / 512, 1e-4, 9.9999997e-5, 1e9, 999999936, 1e-5,
                      123456792, 1.4e-45, 3.4028235e38, 0.1, 12.5, 1e8, -np.inf, np.nan],
                     np.float32)
    x = np.concatenate([edges, mm, anything])
    x = np.concatenate([x, np.zeros(-len(x) % 3, np.float32)]).reshape(-1, 3)
    text = bytes(_write._obj_points(x, 0, len(x))).decode("ascii")
    rows = [r.split() for r in text.splitlines()]
    assert len(rows) == len(x) and all(r[0] == "v" and len(r) == 4 for r in rows)
    got = np.array([r[1:] for r in rows]).ravel()
    v = x.ravel()
    back = got.astype(np.float64).astype(np.float32)
    np.testing.assert_array_equal(back, v)  # float32 read back exactly (NaN as NaN)
    # Python's correctly rounded %.9g, exact where the kernel's scaling is ([1e-4, 1e9))
    proven = (np.abs(v) >= 1e-4) & (np.abs(v) < 1e9) | ~np.isfinite(v) | (v == 0)
    ref = np.array([f"{float(a):.9g}" for a in v])
    np.testing.assert_array_equal(got[proven], ref[proven])
    assert proven.sum() > 30000


def test_failed_write_keeps_the_file_it_would_replace(tmp_path, ball3, monkeypatch):
    from dmtjax._files import write as _write
    old = tmp_path / "m.ply"
    old.write_bytes(b"the earlier mesh")

    def disk_full(f, *_):
        f.write(b"part of a mesh")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_write, "ply", disk_full)
    with pytest.raises(OSError, match=r"m.ply: cannot write: No space left on device"):
        io.write_mesh(ball3, old)
    assert old.read_bytes() == b"the earlier mesh" and list(tmp_path.iterdir()) == [old]
    monkeypatch.undo()

    h = tmp_path / "h.json"
    h.write_text("{}")

    def no_rename(*_):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(io.os, "replace", no_rename)
    with pytest.raises(PermissionError, match=r"h.json: cannot write: Permission denied"):
        io.write_history({"e": [1.0]}, h)
    assert h.read_text() == "{}" and sorted(tmp_path.iterdir()) == [h, old]
    monkeypatch.undo()

    link = tmp_path / "link.ply"  # written through, as open() would
    link.symlink_to(old)
    io.write_mesh(ball3, link)
    assert link.is_symlink() and meshio.read(old).points.shape == meshio.read(link).points.shape
    assert sorted(tmp_path.iterdir()) == [h, link, old]


def test_bad_mesh_writes(tmp_path, ball3, disc):
    with pytest.raises(ValueError, match="unknown mesh extension '.xyz'"):
        io.write_mesh(ball3, tmp_path / "m.xyz")
    with pytest.raises(ValueError, match="unknown mesh extension '.none.'"):
        io.write_mesh(ball3, tmp_path / "m")
    with pytest.raises(ValueError, match="m.csv: .csv holds 2D curves"):
        io.write_mesh(ball3, tmp_path / "m.csv")
    with pytest.raises(ValueError, match="c.stl: .stl holds triangles only"):
        io.write_mesh(disc, tmp_path / "c.stl")
    for name in ("m.obj", "m.stl"):
        with pytest.raises(ValueError, match=f"{name}: .{name[-3:]} holds no per-point data"):
            io.write_mesh(ball3, tmp_path / name, attributes=True)
    with pytest.raises(ValueError, match="c.svg: .svg holds no per-point data"):
        io.write_mesh(disc, tmp_path / "c.svg", attributes=True)
    with pytest.raises(ValueError, match="kind must be"):
        io.write_mesh(ball3, tmp_path / "m.ply", kind="smooth")
    with pytest.raises(ValueError, match=r"nodir/m.ply: cannot write there: the folder "
                                         r".*nodir does not exist"):
        io.write_mesh(ball3, tmp_path / "nodir" / "m.ply")
    (tmp_path / "d.vtu").mkdir()
    with pytest.raises(ValueError, match="d.vtu: is a folder, not a file"):
        io.write_mesh(ball3, tmp_path / "d.vtu")
    with pytest.raises(ValueError, match="d.vtu: is a folder"):
        ball3.write(tmp_path / "d.vtu")
    (tmp_path / "d.vtu").rmdir()
    empty = dmtjax.extract_volume(np.zeros((3, 3, 3)), t_in=0.5)
    with pytest.raises(ValueError, match="the mesh is empty"):
        io.write_mesh(empty, tmp_path / "e.ply")
    with pytest.raises(ValueError, match="for 2D meshes"):
        io.curves(ball3)
    pts, tri = dmtjax.surface(ball3)  # (the compiled writers index points by the cells)
    with pytest.raises(ValueError, match=f"x.stl: cell indices outside the {len(pts)} points"):
        io._write_cells(tmp_path / "x.stl", ".stl", pts, tri + 1)
    assert list(tmp_path.iterdir()) == []


def _segments(lines):
    s = np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p in lines])
    return np.sort(s.reshape(len(s), -1), axis=0)


def test_curves_are_the_surface_segments(disc):
    for kind in ("conforming", "fan"):
        pts, seg = dmtjax.surface(disc, kind=kind)
        lines = io.curves(disc, kind)
        assert len(lines) == disc.n_rings
        assert all(np.array_equal(p[0], p[-1]) for p in lines)  # the disc's curve is closed
        np.testing.assert_array_equal(_segments(lines),
                                      np.sort(pts[seg].reshape(len(seg), -1), axis=0))


def test_curves_csv_and_svg_round_trip(tmp_path, disc):
    lines = io.curves(disc)
    io.write_mesh(disc, tmp_path / "c.csv")
    rows = np.loadtxt(tmp_path / "c.csv", delimiter=",", skiprows=1)
    assert (tmp_path / "c.csv").read_text().startswith("curve,x,y\n")
    np.testing.assert_array_equal(rows[:, 0], np.repeat(np.arange(len(lines)),
                                                        [len(p) for p in lines]))
    np.testing.assert_array_equal(rows[:, 1:], np.concatenate(lines))
    io.write_mesh(disc, tmp_path / "c.svg")
    ns = {"s": "http://www.w3.org/2000/svg"}
    root = ET.parse(tmp_path / "c.svg").getroot()
    x0, y0, w, h = (float(v) for v in root.get("viewBox").split())
    allp = np.concatenate(lines)  # drawn with y up: the view box holds (x, -y)
    assert np.all((allp[:, 0] > x0) & (allp[:, 0] < x0 + w))
    assert np.all((-allp[:, 1] > y0) & (-allp[:, 1] < y0 + h))
    polys = root.findall(".//s:polyline", ns)
    assert [p.get("id") for p in polys] == [f"curve-{i}" for i in range(len(lines))]
    for p, line in zip(polys, lines):
        xy = np.array([[float(v) for v in pair.split(",")] for pair in p.get("points").split()])
        np.testing.assert_array_equal(xy, line)


# ------------------------------------------------------------------------------------------
# histories


@pytest.mark.parametrize("ext", [".json", ".npz"])
def test_history_round_trip(tmp_path, ext):
    h = {"energy": np.linspace(3, 1, 5), "steps": np.arange(5),
         "bad": np.array([1.0, np.nan, np.inf]), "grid": np.eye(2)}
    io.write_history(h, tmp_path / f"h{ext}")
    back = io.load_history(tmp_path / f"h{ext}")
    assert set(back) == set(h)
    np.testing.assert_array_equal(back["energy"], h["energy"])
    np.testing.assert_array_equal(back["steps"], h["steps"])
    np.testing.assert_array_equal(back["grid"], h["grid"])
    expect_bad = [1.0, np.nan, np.nan] if ext == ".json" else h["bad"]  # JSON: null
    np.testing.assert_array_equal(back["bad"], expect_bad)


def test_history_json_is_strict_json(tmp_path):
    io.write_history({"e": [np.nan, 1.0]}, tmp_path / "h.json")
    assert json.loads((tmp_path / "h.json").read_text(),
                      parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}")) == {
        "e": [None, 1.0]}


def test_bad_histories(tmp_path):
    with pytest.raises(ValueError, match="h.txt: unknown history extension"):
        io.write_history({"e": [1.0]}, tmp_path / "h.txt")
    with pytest.raises(ValueError, match="mapping name -> array"):
        io.write_history([1.0, 2.0], tmp_path / "h.json")
    with pytest.raises(ValueError, match="must hold real numbers"):
        io.write_history({"e": ["a"]}, tmp_path / "h.json")
    (tmp_path / "b.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="b.json: a history must be a JSON object"):
        io.load_history(tmp_path / "b.json")
    (tmp_path / "c.json").write_text("{")
    with pytest.raises(ValueError, match="c.json: cannot read as JSON"):
        io.load_history(tmp_path / "c.json")
