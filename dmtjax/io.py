"""Files: volumes and scattered points in; meshes, curves and histories out.

Readers return NumPy arrays ready for :func:`dmtjax.extract_volume` and
:func:`dmtjax.extract`; writers take a :class:`~dmtjax.DualMesh` or a history mapping.
Every reader checks what it read: a file that cannot be read, or that holds the wrong
kind of data (wrong shape, NaN or inf, a missing density column, an unknown extension),
raises one ``ValueError`` whose message starts with the file name and names the problem;
a missing file raises ``FileNotFoundError``.

Formats:

- volumes (:func:`load_volume`): ``.npy``; ``.npz`` with key ``volume`` and optional
  ``spacing``, ``origin``; NIfTI ``.nii`` / ``.nii.gz`` (needs nibabel, the ``nifti``
  extra); 2D images ``.png`` (converted to grey); a folder of DICOM ``.dcm`` slices (needs
  pydicom, the ``dicom`` extra).
- scattered points (:func:`load_points`): ``.csv`` (columns ``x, y, [z,] density``, with or
  without a header row), ``.npy`` (an ``(N, d+1)`` array), ``.ply`` (vertex properties
  ``x, y, z, density``).
- meshes (:func:`write_mesh`): ``.obj .ply .stl .vtk .vtu`` through meshio; 2D curves also
  as ``.csv`` and ``.svg``.
- histories (:func:`write_history`, :func:`load_history`): ``.json`` and ``.npz``.
"""

from __future__ import annotations

import json
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._mesh import DualMesh
from ._surface import edge_points, surface

VOLUME_FORMATS = (".npy", ".npz", ".nii", ".nii.gz", ".png", "a folder of .dcm files")
POINT_FORMATS = (".csv", ".npy", ".ply")
MESH_FORMATS = (".obj", ".ply", ".stl", ".vtk", ".vtu")
CURVE_FORMATS = (".csv", ".svg")
HISTORY_FORMATS = (".json", ".npz")


def _suffix(path: Path) -> str:
    s = "".join(path.suffixes[-2:]).lower()
    return s if s == ".nii.gz" else path.suffix.lower()


def _bad(path, problem: str) -> ValueError:
    return ValueError(f"{path}: {problem}")


def _existing(path) -> Path:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    return path


def _unknown(path, kinds: str, known) -> ValueError:
    return _bad(path, f"unknown {kinds} extension {_suffix(Path(path)) or '(none)'!r}; "
                      f"known: {', '.join(known)}")


# ------------------------------------------------------------------------------------------
# volumes


def load_volume(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a 2D image or 3D volume of densities.

    Array index ``(i, j[, k])`` is the point ``origin + (i, j[, k]) * spacing``, as in
    :func:`dmtjax.extract_volume`:

    - ``.npy``: the array; spacing 1, origin 0.
    - ``.npz``: key ``volume``, optional keys ``spacing`` and ``origin`` (a number or one
      per axis).
    - NIfTI ``.nii`` / ``.nii.gz``: the scaled voxel data (``get_fdata``), a 4D file only
      with a single volume; spacing from the header's zooms, origin the affine's
      translation. **The affine's rotation or axis flips are not applied**: coordinates are
      the voxel axes scaled by the zooms. A ``UserWarning`` says so when the affine is not
      diagonal with positive entries.
    - ``.png``: grey levels in [0, 1] (colour as Rec. 601 luma, alpha dropped); index
      ``(row, column)``, row 0 the top of the picture.
    - a folder of DICOM ``.dcm`` files, one slice each: the slices sorted by their position
      along the slice normal (``ImagePositionPatient``), ``RescaleSlope`` /
      ``RescaleIntercept`` applied (Hounsfield units for CT). The volume is indexed
      ``(column, row, slice)``, so that for the usual axial orientation its axes are the
      patient's x, y, z; spacing ``PixelSpacing`` (column, row) and the distance between
      slice positions (``SliceThickness`` for a single slice); origin the first slice's
      position in those axes. As for NIfTI, an oblique orientation is not applied (warned).

    Returns:
        ``(volume, spacing, origin)``: a float64 ``(n0, n1[, n2])`` array and two float64
        arrays of length ``volume.ndim``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown extension, an unreadable file, or data that is not a finite
            2D or 3D array with positive finite spacing and finite origin.
        ImportError: NIfTI without nibabel, DICOM without pydicom.
    """
    path = _existing(path)
    if path.is_dir():
        vol, spacing, origin = _read_dicom(path)
    else:
        readers = {".npy": _read_npy_volume, ".npz": _read_npz, ".nii": _read_nifti,
                   ".nii.gz": _read_nifti, ".png": _read_png}
        suffix = _suffix(path)
        if suffix not in readers:
            raise _unknown(path, "volume", VOLUME_FORMATS)
        vol, spacing, origin = readers[suffix](path)
    return _checked_volume(path, vol, spacing, origin)


def _checked_volume(path, vol, spacing, origin):
    vol = np.asarray(vol)
    if vol.dtype.kind not in "biuf":
        raise _bad(path, f"volume must hold real numbers, got dtype {vol.dtype}")
    if vol.ndim not in (2, 3):
        raise _bad(path, f"volume must be a 2D or 3D array, got shape {vol.shape}")
    if vol.size == 0:
        raise _bad(path, f"volume is empty (shape {vol.shape})")
    vol = vol.astype(np.float64)
    if not np.all(np.isfinite(vol)):
        raise _bad(path, f"volume contains NaN or inf ({int((~np.isfinite(vol)).sum())} "
                         "voxels)")
    d = vol.ndim
    out = []
    for name, v, default in (("spacing", spacing, 1.0), ("origin", origin, 0.0)):
        a = np.asarray(default if v is None else v, dtype=np.float64)
        if a.ndim == 0:
            a = np.full(d, float(a))
        if a.shape != (d,):
            raise _bad(path, f"{name} must be a number or have length {d}, got shape "
                             f"{a.shape}")
        if not np.all(np.isfinite(a)):
            raise _bad(path, f"{name} contains NaN or inf: {a}")
        out.append(a)
    if np.any(out[0] <= 0):
        raise _bad(path, f"spacing must be positive, got {out[0]}")
    return vol, out[0], out[1]


def _load_npy(path):
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise _bad(path, f"cannot read as .npy: {e}") from e


def _read_npy_volume(path):
    return _load_npy(path), None, None


def _read_npz(path):
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise _bad(path, f"cannot read as .npz: {e}") from e
    if "volume" not in arrays:
        raise _bad(path, f"no array 'volume' in the .npz (has: {', '.join(arrays) or 'none'})")
    return arrays["volume"], arrays.get("spacing"), arrays.get("origin")


def _warn_orientation(path, axes: np.ndarray) -> None:
    """``axes``: rows the unit direction of each array axis in world coordinates."""
    if not np.allclose(axes, np.eye(len(axes)), atol=1e-6):
        warnings.warn(f"{path}: the orientation (rotation or flip) "
                      f"{np.round(axes, 6).tolist()} is not applied; coordinates are the "
                      "array axes scaled by the spacing, shifted by the origin", stacklevel=3)


def _read_nifti(path):
    try:
        import nibabel
        from nibabel.filebasedimages import ImageFileError
    except ImportError as e:
        raise ImportError(f"{path}: reading NIfTI needs nibabel "
                          "(pip install 'dmtjax[nifti]')") from e
    try:
        img = nibabel.load(path)
        data = img.get_fdata(dtype=np.float64)
    except (ImageFileError, OSError, EOFError, ValueError, zlib.error) as e:
        raise _bad(path, f"cannot read as NIfTI: {e}") from e
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim not in (2, 3):
        raise _bad(path, f"volume must be a 2D or 3D array, got shape {data.shape} "
                         "(a 4D series: save one volume)")
    d = data.ndim
    zooms = np.asarray(img.header.get_zooms()[:d], np.float64)
    a = np.asarray(img.affine, np.float64)
    lin = a[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        axes = (lin / np.linalg.norm(lin, axis=0)).T[:d, :d]
    _warn_orientation(path, axes)
    return data, zooms, a[:d, 3]


def _read_png(path):
    import matplotlib.image

    try:
        img = np.asarray(matplotlib.image.imread(path), np.float64)
    except (OSError, ValueError, SyntaxError) as e:
        raise _bad(path, f"cannot read as PNG: {e}") from e
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    elif img.ndim == 3 and img.shape[2] in (1, 2):  # grey (+ alpha)
        img = img[..., 0]
    return img, None, None


def _read_dicom(folder: Path):
    try:
        import pydicom
        from pydicom.errors import InvalidDicomError
    except ImportError as e:
        raise ImportError(f"{folder}: reading DICOM needs pydicom "
                          "(pip install 'dmtjax[dicom]')") from e
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".dcm")
    if not files:
        raise _bad(folder, "a folder must hold DICOM slices (.dcm files); found none")
    slices = []
    for f in files:
        try:
            ds = pydicom.dcmread(f)
            img = ds.pixel_array.astype(np.float64)
            iop = np.asarray(ds.ImageOrientationPatient, np.float64)
            ipp = np.asarray(ds.ImagePositionPatient, np.float64)
            ps = np.asarray(ds.PixelSpacing, np.float64)
        except (InvalidDicomError, OSError, ValueError, AttributeError, KeyError, RuntimeError,
                NotImplementedError) as e:  # the last two: compressed data, no decoder
            raise _bad(f, f"cannot read as a DICOM slice: {e}") from e
        if img.ndim != 2:
            raise _bad(f, f"a DICOM slice must be one 2D image, got shape {img.shape}")
        slope = float(getattr(ds, "RescaleSlope", 1.0))
        intercept = float(getattr(ds, "RescaleIntercept", 0.0))
        thickness = float(getattr(ds, "SliceThickness", 0.0) or 0.0)
        slices.append((img * slope + intercept, iop, ipp, ps, thickness))
    img0, iop, _, ps, thickness = slices[0]
    for f, (img, o, _, p, _) in zip(files, slices):
        if img.shape != img0.shape or not np.allclose(o, iop) or not np.allclose(p, ps):
            raise _bad(f, "slices differ in size, orientation or pixel spacing from "
                          f"{files[0].name}")
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    pos = np.array([s[2] @ normal for s in slices])
    order = np.argsort(pos, kind="stable")
    pos = pos[order]
    gaps = np.diff(pos)
    if len(gaps) and gaps.min() <= 1e-6 * max(abs(pos).max(), 1.0):
        raise _bad(folder, "two slices share one position")
    if len(gaps) and not np.allclose(gaps, gaps.mean(), rtol=1e-3):
        raise _bad(folder, f"slices are not evenly spaced (gaps {gaps.min():g} to "
                           f"{gaps.max():g})")
    dz = gaps.mean() if len(gaps) else thickness
    if not dz > 0:
        raise _bad(folder, "a single slice without a positive SliceThickness")
    vol = np.stack([slices[i][0] for i in order], axis=-1).transpose(1, 0, 2)  # (col, row, z)
    first = slices[order[0]][2]
    axes = np.stack([row, col, normal])
    _warn_orientation(folder, axes)
    return vol, np.array([ps[1], ps[0], dz]), axes @ first


# ------------------------------------------------------------------------------------------
# points


def load_points(path) -> tuple[np.ndarray, np.ndarray]:
    """Read scattered points that each carry a density.

    - ``.csv``: comma-separated columns ``x, y, density`` (2D) or ``x, y, z, density``
      (3D). With a header row (detected by a non-numeric first field) the columns are
      found by name (``x``, ``y``, optional ``z``, ``density``; others are ignored);
      without one they are taken in that order.
    - ``.npy``: an ``(N, 3)`` (2D) or ``(N, 4)`` (3D) array, the density last.
    - ``.ply``: 3D vertices with the vertex property ``density`` (read by meshio).

    Returns:
        ``(points, densities)``: float64 ``(N, d)`` and ``(N,)``, for :func:`dmtjax.extract`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown extension, an unreadable file, no density, a wrong shape,
            no points, or NaN / inf.
    """
    path = _existing(path)
    readers = {".csv": _read_csv, ".npy": _read_npy_points, ".ply": _read_ply}
    suffix = _suffix(path)
    if suffix not in readers:
        raise _unknown(path, "points", POINT_FORMATS)
    pts, dens = readers[suffix](path)
    pts, dens = np.asarray(pts, np.float64), np.asarray(dens, np.float64)
    if len(pts) == 0:
        raise _bad(path, "no points")
    for name, a in (("coordinates", pts), ("densities", dens)):
        if not np.all(np.isfinite(a)):
            raise _bad(path, f"{name} contain NaN or inf")
    return pts, dens


def _read_csv(path):
    try:
        with open(path, encoding="utf-8") as f:
            lines = [line for line in f if line.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise _bad(path, f"cannot read as CSV text: {e}") from e
    header = None
    if lines:
        fields = [c.strip().lower() for c in lines[0].split(",")]
        try:
            float(fields[0])
        except ValueError:  # a non-numeric first field: a header row
            header, lines = fields, lines[1:]
    if not lines:
        raise _bad(path, "no points")
    if header is not None:
        missing = [c for c in ("x", "y", "density") if c not in header]
        if missing:
            raise _bad(path, f"missing {' and '.join(missing)} column (header: "
                             f"{', '.join(header)})")
    try:
        a = np.loadtxt(lines, delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise _bad(path, f"cannot read as CSV numbers (rows counted from 0 after the "
                         f"header): {e}") from e
    if header is None:
        if a.shape[1] not in (3, 4):
            raise _bad(path, f"expected 3 or 4 columns (x, y, [z,] density), got "
                             f"{a.shape[1]}")
        return a[:, :-1], a[:, -1]
    if a.shape[1] != len(header):
        raise _bad(path, f"the header names {len(header)} columns, the rows have "
                         f"{a.shape[1]}")
    coords = ["x", "y"] + (["z"] if "z" in header else [])
    return a[:, [header.index(c) for c in coords]], a[:, header.index("density")]


def _read_npy_points(path):
    a = _load_npy(path)
    if a.ndim != 2 or a.shape[1] not in (3, 4) or a.dtype.kind not in "biuf":
        raise _bad(path, f"points must be a real (N, 3) or (N, 4) array (x, y, [z,] "
                         f"density), got shape {a.shape} dtype {a.dtype}")
    return a[:, :-1], a[:, -1]


def _read_ply(path):
    import meshio
    from meshio import ply

    try:  # meshio.read would print and sys.exit(1) on a bad file
        m = ply.read(str(path))
    except (meshio.ReadError, OSError, ValueError, KeyError, IndexError,
            UnicodeDecodeError) as e:
        raise _bad(path, f"cannot read as PLY: {type(e).__name__}: {e}") from e
    if "density" not in m.point_data:
        raise _bad(path, "missing vertex property 'density' (has: "
                         f"{', '.join(['x', 'y', 'z', *m.point_data]) })")
    return m.points, np.asarray(m.point_data["density"]).reshape(-1)


# ------------------------------------------------------------------------------------------
# meshes and curves


def curves(mesh: DualMesh, kind: str = "conforming") -> list[np.ndarray]:
    """2D only: each curve as an ``(k, 2)`` array of points, in order.

    ``kind="conforming"``: through the vertices and, between two consecutive vertices, the
    point where the curve crosses their shared facet (:func:`dmtjax.edge_points`), the same
    segments as :func:`dmtjax.surface`; ``kind="fan"``: through the vertices only. A closed
    curve repeats its first point at the end. Curves run with the inside on their left.
    """
    if mesh.dim != 2:
        raise ValueError(f"curves are for 2D meshes, got a {mesh.dim}D mesh")
    if kind not in ("conforming", "fan"):
        raise ValueError(f"kind must be 'conforming' or 'fan', got {kind!r}")
    x = np.asarray(mesh.positions, np.float64)
    lines = mesh.polylines()
    if kind == "fan":
        return [x[line] for line in lines]
    ep = edge_points(mesh, x)
    e = np.asarray(mesh.edges, np.int64)
    n = max(mesh.n_vertices, 1)
    keys = e[:, 0] * n + e[:, 1]
    out = []
    for line in lines:
        a, b = line[:-1].astype(np.int64), line[1:].astype(np.int64)
        f = np.searchsorted(keys, np.minimum(a, b) * n + np.maximum(a, b))
        p = np.empty((2 * len(line) - 1, 2))
        p[0::2], p[1::2] = x[line], ep[f]
        out.append(p)
    return out


def write_mesh(mesh: DualMesh, path, kind: str = "conforming") -> None:
    """Write the surface (3D) or curves (2D) of ``mesh``.

    Through meshio: ``.obj .ply .stl .vtk .vtu``, triangles in 3D and line segments in 2D
    (with z = 0; ``.obj`` and ``.stl`` hold triangles only), the points and cells of
    :func:`dmtjax.surface`. Per-point data, where the format holds it (``.ply .vtk .vtu``):

    - ``vertex``: the dual vertex index (-1 for the extra points of the conforming surface);
    - ``simplex_id``: ``mesh.simplex_ids`` of the vertex's simplex (-1 for extra points);
    - ``displacement``: the position minus its simplex's centroid (NaN for extra points);
      a 3-vector in ``.vtk .vtu``, the scalars ``displacement_x``, ``_y``, ``_z`` in
      ``.ply``.

    2D curves only: ``.csv`` with the header ``curve,x,y`` and one row per point of
    :func:`curves` (closed curves repeat their first point), and ``.svg`` with one
    ``<polyline>`` per curve (ids ``curve-0``, ...), in the mesh's coordinates with y up.

    Raises:
        ValueError: an unknown extension, a format that cannot hold this dimension, an
            empty mesh, or an unknown ``kind``.
    """
    path = Path(path)
    if kind not in ("conforming", "fan"):
        raise ValueError(f"kind must be 'conforming' or 'fan', got {kind!r}")
    suffix = check_mesh_path(path, mesh.dim)
    if mesh.n_vertices == 0:
        raise _bad(path, "the mesh is empty (no active simplex): nothing to write")
    if suffix in CURVE_FORMATS:
        (_write_csv if suffix == ".csv" else _write_svg)(curves(mesh, kind), path)
    else:
        _write_meshio(mesh, path, kind, suffix)


def check_mesh_path(path, dim: int | None = None) -> str:
    """The extension of ``path`` if :func:`write_mesh` can write a ``dim``-D mesh there
    (any dimension when ``dim`` is None); else ``ValueError``. For checking before work."""
    path = Path(path)
    suffix = _suffix(path)
    if suffix not in MESH_FORMATS + CURVE_FORMATS:
        raise _unknown(path, "mesh", MESH_FORMATS + CURVE_FORMATS)
    if dim == 3 and suffix in CURVE_FORMATS:
        raise _bad(path, f"{suffix} holds 2D curves; write a 3D mesh as one of "
                         f"{', '.join(MESH_FORMATS)}")
    if dim == 2 and suffix in (".obj", ".stl"):
        raise _bad(path, f"{suffix} holds triangles only; write 2D curves as one of "
                         ".ply, .vtk, .vtu, .csv, .svg")
    return suffix


def check_history_path(path) -> str:
    """The extension of ``path`` if :func:`write_history` can write there; else
    ``ValueError``."""
    suffix = _suffix(Path(path))
    if suffix not in HISTORY_FORMATS:
        raise _unknown(path, "history", HISTORY_FORMATS)
    return suffix


def _write_meshio(mesh, path, kind, suffix):
    import meshio

    pts, cells = surface(mesh, kind=kind)
    n, d = mesh.n_vertices, mesh.dim
    disp = np.full((len(pts), 3), np.nan)
    disp[:n, :d] = pts[:n] - np.asarray(mesh.simplices, np.float64).mean(axis=1)
    disp[:n, d:] = 0.0
    vertex = np.full(len(pts), -1, np.int64)
    vertex[:n] = np.arange(n)
    sid = np.full(len(pts), -1, np.int64)
    sid[:n] = np.asarray(mesh.simplex_ids)
    if d == 2:
        pts = np.column_stack([pts, np.zeros(len(pts))])
    if suffix == ".ply":  # PLY: 32-bit integers, scalar properties only
        cells = cells.astype(np.int32)
        big = sid.max() >= 2**31
        data = {"vertex": vertex.astype(np.int32),
                "simplex_id": sid.astype(np.float64 if big else np.int32),
                **{f"displacement_{c}": disp[:, i] for i, c in enumerate("xyz")}}
    elif suffix in (".vtk", ".vtu"):
        data = {"vertex": vertex, "simplex_id": sid, "displacement": disp}
    else:
        data = {}
    cell_type = "triangle" if cells.shape[1] == 3 else "line"
    m = meshio.Mesh(pts, [(cell_type, cells)], point_data=data)
    if suffix == ".stl":
        meshio.write(path, m, binary=True)  # meshio's ASCII STL reader trips on its own
    else:
        meshio.write(path, m)


def _write_csv(lines, path):
    rows = ["curve,x,y"]
    for c, p in enumerate(lines):
        rows.extend(f"{c},{x!r},{y!r}" for x, y in p.tolist())
    Path(path).write_text("\n".join(rows) + "\n", encoding="utf-8")


def _write_svg(lines, path):
    allp = np.concatenate(lines)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.05 * max(float((hi - lo).max()), 1e-12)
    (x0, y0), (x1, y1) = (lo - pad).tolist(), (hi + pad).tolist()
    w, h = x1 - x0, y1 - y0
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="{x0!r} {-y1!r} {w!r} {h!r}" '
           f'width="480" height="{480 * h / w:.0f}">',
           '<g transform="scale(1,-1)" fill="none" stroke="black" stroke-width="1.5" '
           'vector-effect="non-scaling-stroke">']
    for c, p in enumerate(lines):
        pts = " ".join(f"{x!r},{y!r}" for x, y in p.tolist())
        out.append(f'<polyline id="curve-{c}" vector-effect="non-scaling-stroke" '
                   f'points="{pts}"/>')
    out += ["</g>", "</svg>"]
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")


# ------------------------------------------------------------------------------------------
# histories


def _checked_history(history, path) -> dict[str, np.ndarray]:
    if not isinstance(history, Mapping):
        raise _bad(path, f"history must be a mapping name -> array, got "
                         f"{type(history).__name__}")
    out = {}
    for k, v in history.items():
        if not isinstance(k, str) or not k:
            raise _bad(path, f"history names must be non-empty strings, got {k!r}")
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise _bad(path, f"history {k!r} must hold real numbers, got dtype {a.dtype}")
        out[k] = a
    return out


def write_history(history: Mapping, path) -> None:
    """Write a history: a mapping name -> array, such as a :class:`dmtjax.Result`'s.

    ``.json``: an object of (nested) lists; NaN and inf are written as ``null`` (strict
    JSON has neither) and read back as NaN. ``.npz``: one array per name.
    """
    path = Path(path)
    suffix = check_history_path(path)
    h = _checked_history(history, path)
    if suffix == ".npz":
        np.savez(path, **h)
        return
    obj = {k: _finite_or_none(a.tolist()) for k, a in h.items()}
    path.write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n", encoding="utf-8")


def _finite_or_none(v):
    if isinstance(v, list):
        return [_finite_or_none(u) for u in v]
    return None if isinstance(v, float) and not np.isfinite(v) else v


def load_history(path) -> dict[str, np.ndarray]:
    """Read a history written by :func:`write_history` (``null`` in JSON becomes NaN)."""
    path = _existing(path)
    suffix = _suffix(path)
    if suffix not in HISTORY_FORMATS:
        raise _unknown(path, "history", HISTORY_FORMATS)
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as f:
                h = {k: f[k] for k in f.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise _bad(path, f"cannot read as .npz: {e}") from e
    else:
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise _bad(path, f"cannot read as JSON: {e}") from e
        if not isinstance(obj, dict):
            raise _bad(path, f"a history must be a JSON object, got {type(obj).__name__}")
        h = {}
        for k, v in obj.items():
            try:
                a = np.asarray(v)
                h[k] = np.array(v, dtype=np.float64) if a.dtype == object else a
            except (ValueError, TypeError) as e:
                raise _bad(path, f"history {k!r} is not a numeric array: {e}") from e
    return _checked_history(h, path)
