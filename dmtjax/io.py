"""Files: volumes and scattered points in; meshes, curves and histories out.

Readers return NumPy arrays ready for :func:`dmtjax.extract_volume` and
:func:`dmtjax.extract`; writers take a :class:`~dmtjax.DualMesh` or a history mapping.
Every reader checks what it read: a file that cannot be read (truncated, say), or that
holds the wrong kind of data (wrong shape, complex numbers, NaN or inf, a missing density
column, no vertices, an unknown extension), raises one ``ValueError`` on one line whose
message starts with the file name and names the problem;
a missing file raises ``FileNotFoundError``.

Formats:

- volumes (:func:`load_volume`): ``.npy``; ``.npz`` with key ``volume`` and optional
  ``spacing``, ``origin``; NIfTI ``.nii`` / ``.nii.gz`` (needs nibabel, the ``nifti``
  extra); 2D images ``.png`` (converted to grey); a folder of DICOM ``.dcm`` slices (needs
  pydicom, the ``dicom`` extra). With ``return_affine=True`` it also gives each file's
  voxel-to-world matrix, for ``extract_volume(..., affine=...)``; ``volume=K`` picks one
  volume of a 4D series.
- scattered points (:func:`load_points`): ``.csv`` (columns ``x, y, [z,] density``, with or
  without a header row), ``.npy`` (an ``(N, d+1)`` array), ``.ply`` (vertex properties
  ``x, y, z, density``).
- meshes (:func:`write_mesh`): ``.obj .ply .stl .vtk .vtu`` (binary where the format has
  it; float32 points unless per-point data are asked for); 2D curves also as ``.csv`` and
  ``.svg``.
- histories (:func:`write_history`, :func:`load_history`): ``.json`` and ``.npz``.
"""

from __future__ import annotations

import json
import os
import secrets
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # imported where used: reading files and checking paths need no JAX
    from ._mesh import DualMesh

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


def load_volume(path, *, volume: int | None = None, return_affine: bool = False,
                dtype=np.float64):
    """Read a 2D image or 3D volume of densities.

    With ``return_affine=True`` it returns ``(volume, affine)``: the ``(d+1, d+1)``
    voxel-to-world matrix of the file, for ``dmtjax.extract_volume(volume,
    affine=affine, ...)``, which puts the mesh in the file's world coordinates. What
    *world* is, by format:

    - ``.npy``: the array indices (the identity).
    - ``.npz``: key ``volume``, optional keys ``spacing`` and ``origin`` (a number or one
      per axis): ``origin + index * spacing``.
    - NIfTI ``.nii`` / ``.nii.gz``: the file's affine (``img.affine``, the sform or qform):
      RAS+ millimetres, as FreeSurfer, nilearn and nibabel use them. The data are the
      scaled voxel values. A 4D series needs ``volume=K``: its ``K``-th volume (from 0).
    - ``.png``: the picture as it is seen: ``x`` the column, ``y`` up (``y = rows - 1 -
      row``), in pixels, so curves come out in the picture's orientation. Grey levels are
      the stored ones scaled to [0, 1] (colour as Rec. 601 luma, alpha dropped).
    - a folder of DICOM ``.dcm`` files, one slice each: the patient coordinates of DICOM
      (LPS+ millimetres: x to the patient's left, y to the back, z to the head; not
      NIfTI's RAS+) from ``ImageOrientationPatient``, ``ImagePositionPatient``,
      ``PixelSpacing`` and the distance between slices. The slices are sorted by their
      position along the slice normal, ``RescaleSlope`` / ``RescaleIntercept`` applied
      (Hounsfield units for CT), and the volume is indexed ``(column, row, slice)``.

    Without ``return_affine`` it returns ``(volume, spacing, origin)`` as earlier
    versions did: index ``(i, j[, k])`` is the point ``origin + (i, j[, k]) * spacing``
    (for :func:`dmtjax.extract_volume`'s ``spacing`` and ``origin``): spacing the voxel
    sizes and origin the affine's translation (the first slice's position along the
    slice axes for DICOM; the indices for ``.png``). A rotation or axis flip of the file
    is then **not applied**, and a ``UserWarning`` says so.

    Args:
        path: the file or DICOM folder.
        volume: which volume of a 4D series (NIfTI, or a 4D ``.npy`` / ``.npz`` array,
            the last axis the series); ``None`` for a 3D file or a series of one.
        return_affine: return ``(volume, affine)`` instead of ``(volume, spacing,
            origin)``.
        dtype: the floating dtype of the volume: float64 (the default), float32, or None
            for the file's own precision: float32 where the values are stored as float32
            or as integers of up to 16 bits (which float32 holds exactly: most scans, CT
            in Hounsfield units with an integer rescale), else float64. Smoothing runs in
            the mesh's dtype, so a float32 volume smooths in float32 (faster, half the
            memory). The command line reads volumes with None (``--dtype``).

    Returns:
        ``(volume, affine)`` or ``(volume, spacing, origin)``: a ``(n0, n1[, n2])`` array of
        ``dtype`` and a float64 ``(d+1, d+1)`` matrix, or two float64 arrays of length
        ``d``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown extension, an unreadable file, data that is not a finite
            real 2D or 3D array (or a 4D series without ``volume``) with positive finite
            spacing and finite origin.
        ImportError: NIfTI without nibabel, DICOM without pydicom.
    """
    path = _existing(path)
    if volume is not None and (isinstance(volume, bool)
                               or not isinstance(volume, int | np.integer)):
        raise _bad(path, f"volume must be an integer, got {volume!r}")
    if dtype is not None and not _is_float_dtype(dtype):
        raise _bad(path, f"dtype must be float32, float64 or None, got {dtype!r}")
    if path.is_dir():
        vol, spacing, origin, affine, axes = _read_dicom(path, volume)
    else:
        readers = {".npy": _read_npy_volume, ".npz": _read_npz, ".nii": _read_nifti,
                   ".nii.gz": _read_nifti, ".png": _read_png}
        suffix = _suffix(path)
        if suffix not in readers:
            raise _unknown(path, "volume", VOLUME_FORMATS)
        vol, spacing, origin, affine, axes = readers[suffix](path, volume)
    vol, spacing, origin = _checked_volume(path, vol, spacing, origin, dtype)
    if return_affine:
        return vol, _affine_of(spacing, origin) if affine is None else affine
    if axes is not None:
        _warn_orientation(path, axes)
    return vol, spacing, origin


def _is_float_dtype(dtype) -> bool:
    """Whether ``dtype`` names float32 or float64 (False for anything numpy cannot read)."""
    try:
        return np.dtype(dtype) in (np.float32, np.float64)
    except TypeError:
        return False


def _affine_of(spacing, origin) -> np.ndarray:
    d = len(spacing)
    a = np.eye(d + 1)
    a[:d, :d] = np.diag(spacing)
    a[:d, d] = origin
    return a


def _pick(path, data, volume):
    """``data`` (an array or nibabel's array proxy) as one 2D or 3D volume: a 4D series'
    ``volume``-th (the only one if it has one)."""
    return np.asarray(data[_index(path, data.shape, volume)])


def _index(path, shape, volume) -> tuple:
    """The index into data of ``shape`` that picks ``volume`` (see ``_pick``)."""
    shape = tuple(shape)
    if len(shape) != 4:
        if volume is not None:
            raise _bad(path, f"volume={volume} picks one volume of a 4D series, but the data "
                             f"has shape {shape}")
        return (...,)
    n = shape[3]
    if volume is None and n > 1:
        raise _bad(path, f"a 4D series of {n} volumes (shape {shape}): choose one with "
                         f"volume=K (on the command line --volume K), K from 0 to {n - 1}")
    volume = 0 if volume is None else int(volume)
    if not 0 <= volume < n:
        raise _bad(path, f"volume={volume} is out of range: the series has {n} volumes "
                         f"(0 to {n - 1})")
    return (..., volume)


def _checked_volume(path, vol, spacing, origin, dtype=np.float64):
    """The volume in ``dtype`` (None: float32 for float32 and integers of up to 16 bits,
    float64 else; see :func:`load_volume`) and its spacing and origin, checked."""
    vol = np.asarray(vol)
    if vol.dtype.kind not in "biuf":
        raise _bad(path, f"volume must hold real numbers, got dtype {vol.dtype}")
    if vol.ndim not in (2, 3):
        raise _bad(path, f"volume must be a 2D or 3D array, got shape {vol.shape}")
    if vol.size == 0:
        raise _bad(path, f"volume is empty (shape {vol.shape})")
    vol = vol.astype(np.result_type(vol.dtype, np.float32) if dtype is None else dtype)
    if not np.all(np.isfinite(vol)):
        raise _bad(path, f"volume contains NaN or inf ({int((~np.isfinite(vol)).sum())} "
                         "voxels)")
    d = vol.ndim
    out = []
    for name, v, default in (("spacing", spacing, 1.0), ("origin", origin, 0.0)):
        v = np.asarray(default if v is None else v)
        if v.dtype.kind not in "biuf":
            raise _bad(path, f"{name} must hold numbers, got {v.tolist()!r} (dtype {v.dtype})")
        a = v.astype(np.float64)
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


def _load_npy(path, mmap_mode=None):
    try:
        return np.load(path, allow_pickle=False, mmap_mode=mmap_mode)
    except (OSError, ValueError, EOFError) as e:
        raise _bad(path, f"cannot read as .npy: {e}") from e


def _read_npy_volume(path, volume):
    return _pick(path, _load_npy(path, "r"), volume), None, None, None, None


def _read_npz(path, volume):
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise _bad(path, f"cannot read as .npz: {e}") from e
    if "volume" not in arrays:
        raise _bad(path, f"no array 'volume' in the .npz (has: {', '.join(arrays) or 'none'})")
    return (_pick(path, arrays["volume"], volume), arrays.get("spacing"),
            arrays.get("origin"), None, None)


def _warn_orientation(path, axes: np.ndarray) -> None:
    """``axes``: rows the unit direction of each array axis in world coordinates."""
    if not np.allclose(axes, np.eye(len(axes)), atol=1e-6):
        warnings.warn(f"{path}: the orientation (rotation or flip) "
                      f"{np.round(axes, 6).tolist()} is not applied; coordinates are the "
                      "array axes scaled by the spacing, shifted by the origin (ask for "
                      "the affine, return_affine=True, to apply it)", stacklevel=3)


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split())


def _read_nifti(path, volume):
    try:
        import nibabel
        from nibabel.filebasedimages import ImageFileError
    except ImportError as e:
        raise ImportError(f"{path}: reading NIfTI needs nibabel "
                          "(pip install 'dmtjax[nifti]')") from e
    try:
        img = nibabel.load(path)
    except (ImageFileError, OSError, EOFError, ValueError, zlib.error) as e:
        raise _bad(path, f"cannot read as NIfTI: {_one_line(e)}") from e
    dtype = img.get_data_dtype()
    if dtype.kind == "c":
        raise _bad(path, f"complex voxel data ({dtype}): densities must be real; save the "
                         "magnitude (np.abs) or the real part as a file of its own")
    index = _index(path, img.shape, volume)
    try:
        data = np.asarray(img.dataobj[index])  # as stored, scaled (float64 if scaled)
    except (OSError, EOFError, ValueError, zlib.error) as e:
        raise _bad(path, f"cannot read as NIfTI: {_one_line(e)}") from e
    if data.ndim not in (2, 3):
        raise _bad(path, f"volume must be a 2D or 3D array, got shape {data.shape}")
    d = data.ndim
    a = np.asarray(img.affine, np.float64)
    keep = [*range(d), 3]
    affine = a[np.ix_(keep, keep)]
    zooms = np.asarray(img.header.get_zooms()[:d], np.float64)
    lin = affine[:d, :d]
    with np.errstate(divide="ignore", invalid="ignore"):
        axes = (lin / np.linalg.norm(lin, axis=0)).T
    return data, zooms, affine[:d, d], affine, axes


def _read_png(path, volume):
    import matplotlib.image

    if volume is not None:
        raise _bad(path, f"volume={volume} picks one volume of a 4D series; a PNG holds one "
                         "picture")
    try:
        img = np.asarray(matplotlib.image.imread(path), np.float64)
    except (OSError, ValueError, SyntaxError) as e:
        raise _bad(path, f"cannot read as PNG: {e}") from e
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3] @ np.array([0.299, 0.587, 0.114])
    elif img.ndim == 3 and img.shape[2] in (1, 2):  # grey (+ alpha)
        img = img[..., 0]
    # index (row, column) -> (x, y) = (column, rows - 1 - row): the picture, y up
    affine = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, img.shape[0] - 1.0], [0.0, 0.0, 1.0]])
    return img, None, None, affine, None


def _read_dicom(folder: Path, volume):
    try:
        import pydicom
        from pydicom.errors import InvalidDicomError
    except ImportError as e:
        raise ImportError(f"{folder}: reading DICOM needs pydicom "
                          "(pip install 'dmtjax[dicom]')") from e
    if volume is not None:
        raise _bad(folder, f"volume={volume} picks one volume of a 4D series; a DICOM folder "
                           "is read as one volume")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".dcm")
    if not files:
        raise _bad(folder, "a folder must hold DICOM slices (.dcm files); found none")
    slices = []
    for f in files:
        try:
            ds = pydicom.dcmread(f)
            img = ds.pixel_array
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
        if slope.is_integer() and intercept.is_integer() and img.dtype.kind in "biu" \
                and img.dtype.itemsize <= 2 and abs(slope) * 2**16 + abs(intercept) < 2**24:
            # integer values below 2^24: float32 holds them exactly
            slope, intercept = np.float32(slope), np.float32(intercept)
            img = img.astype(np.float32)
        else:
            img = img.astype(np.float64)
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
    spacing = np.array([ps[1], ps[0], dz])
    affine = np.eye(4)
    affine[:3, :3] = axes.T * spacing
    affine[:3, 3] = first
    return vol, spacing, axes @ first, affine, axes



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
        with open(path, encoding="utf-8-sig") as f:  # -sig: a BOM is dropped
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

    n = _ply_vertex_count(path)
    if n == 0:
        raise _bad(path, "no vertices (the header declares no 'element vertex' or zero of "
                         "them): points need vertices with x, y, z and density")
    try:  # meshio.read would print and sys.exit(1) on a bad file
        m = ply.read(str(path))
    except (meshio.ReadError, OSError, ValueError, KeyError, IndexError,
            UnicodeDecodeError) as e:
        raise _bad(path, f"cannot read as PLY: {type(e).__name__}: {e}") from e
    if "density" not in m.point_data:
        raise _bad(path, "missing vertex property 'density' (has: "
                         f"{', '.join(['x', 'y', 'z', *m.point_data]) })")
    return m.points, np.asarray(m.point_data["density"]).reshape(-1)


def _ply_vertex_count(path) -> int | None:
    """The vertex count a PLY header declares (0 if none; None if there is no header to
    read, which meshio then reports)."""
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply") or b"end_header" not in head:
        return None
    for line in head[:head.index(b"end_header")].decode("ascii", "replace").splitlines():
        w = line.split()
        if len(w) == 3 and w[:2] == ["element", "vertex"] and w[2].isdigit():
            return int(w[2])
    return 0


# ------------------------------------------------------------------------------------------
# meshes and curves


def curves(mesh: DualMesh, kind: str = "conforming") -> list[np.ndarray]:
    """2D only: each curve as an ``(k, 2)`` array of points, in order.

    ``kind="conforming"``: through the vertices and, between two consecutive vertices
    whose segment does not cross their shared facet inside it, the facet point
    (:func:`dmtjax.edge_points`): the same segments as :func:`dmtjax.surface`;
    ``kind="fan"``: through the vertices only. A closed curve repeats its first point at
    the end. Curves run with the inside on their left.
    """
    if mesh.dim != 2:
        raise ValueError(f"curves are for 2D meshes, got a {mesh.dim}D mesh")
    from ._verification.surface import _crossings, _edge_index

    if kind not in ("conforming", "fan"):
        raise ValueError(f"kind must be 'conforming' or 'fan', got {kind!r}")
    x = np.asarray(mesh.positions, np.float64)
    lines = mesh.polylines()
    if kind == "fan":
        return [x[line] for line in lines]
    fp, straight = _crossings(mesh, x)
    out = []
    for line in lines:
        f = _edge_index(mesh, line[:-1].astype(np.int64), line[1:].astype(np.int64))
        keep = ~straight[f]
        out.append(np.insert(x[line], np.flatnonzero(keep) + 1, fp[f[keep]], axis=0))
    return out


def write_mesh(mesh: DualMesh, path, kind: str = "conforming", *,
               attributes: bool = False, labels=None) -> None:
    """Write the surface (3D) or curves (2D) of ``mesh``.

    The points and cells of :func:`dmtjax.surface`: triangles in 3D, line segments in 2D
    (with z = 0; ``.obj`` and ``.stl`` hold triangles only), written from whole arrays:

    - ``.ply``: binary little-endian PLY, 32-bit ``int`` indices;
    - ``.stl``: binary STL (per triangle its unit normal and three corners);
    - ``.vtu``: VTK XML ``UnstructuredGrid``, arrays appended raw (not compressed);
    - ``.vtk``: legacy VTK 4.2, binary (the legacy version every VTK reads);
    - ``.obj``: Wavefront text, ``v`` rows with nine significant digits, then ``f`` rows.

    By default the file holds the mesh alone, points as float32: what a viewer (ParaView,
    MeshLab, Blender, 3D Slicer) opens, in the coordinates of ``mesh`` (world
    millimetres for a NIfTI read with its affine). float32 keeps a relative precision of
    2**-24 (6e-8) per coordinate: under 1e-5 mm for coordinates within 256 mm. ``.obj``
    writes each float32 with nine significant digits, which read back to the same
    float32, so every format holds the same points; STL is float32 by definition.

    ``attributes=True`` (``.ply .vtk .vtu``, the formats with per-point data) writes the
    points as float64, exactly as ``mesh`` has them, and these per-point data:

    - ``vertex``: the dual vertex index (-1 for the extra points of the conforming surface);
    - ``simplex_id``: ``mesh.simplex_ids`` of the vertex's simplex (-1 for extra points);
    - ``displacement``: the position minus its simplex's centroid (NaN for extra points);
      a 3-vector in ``.vtk .vtu``, the scalars ``displacement_x``, ``displacement_y``,
      ``displacement_z`` in ``.ply``.

    They are off by default because they are for analysis (all of them can be had from
    ``mesh`` in Python) and make the file several times larger and slower to open than
    the mesh alone.

    ``labels`` (a label map's mesh, :func:`dmtjax.extract_labels`) writes its walls with
    each cell's pair of labels, the per-cell data ``labels``: an ``(m, 2)`` integer array
    in ``.vtu`` and ``.vtk`` (Int32 where the labels fit, else Int64), the int properties
    ``labels_in`` and ``labels_out`` of each face in ``.ply`` (double beyond int32);
    ``.obj`` and ``.stl`` hold the cells alone. The pair is (inside, outside): each
    cell faces from its first label to its second (3D: counter-clockwise seen from the
    second; 2D: the first on its left).

    - ``labels=True``: the whole network, each wall once, from the larger label to the
      smaller (``mesh.surface(face_labels=True)``).
    - ``labels=L`` or ``labels=[L1, L2, ...]``: the walls with a selected label on one
      side, each once, turned to face away from a selected label (from the larger where
      both sides are selected): for one label, its own closed surface
      (``mesh.surface(labels=L)``); for several, the union of their surfaces with each
      shared wall once, and each selected label's closed surface is the cells whose pair
      holds it. Only the points those cells use are written, in the network's order.

    2D curves only: ``.csv`` with the header ``curve,x,y`` and one row per point of
    :func:`curves` (closed curves repeat their first point), and ``.svg`` with one
    ``<polyline>`` per curve (ids ``curve-0``, ...), in the mesh's coordinates with y up.

    The file is written beside ``path`` under a temporary name and then renamed onto it:
    a write that fails (a full disk, say) leaves an existing ``path`` as it was.

    Raises:
        ValueError: an unknown extension, a format that cannot hold this dimension (or
            ``attributes``, or ``labels``: ``.csv`` and ``.svg``), a folder that does not
            exist or a ``path`` that is a folder, an empty mesh, an unknown ``kind``, or
            ``labels`` neither True nor integers, or naming a label without walls (all
            before any work).
        OSError: the write failed; its message starts with ``path``.
    """
    path = Path(path)
    if kind not in ("conforming", "fan"):
        raise ValueError(f"kind must be 'conforming' or 'fan', got {kind!r}")
    suffix = check_mesh_path(path, mesh.dim)
    if attributes and suffix not in (".ply", ".vtk", ".vtu"):
        raise _bad(path, f"{suffix} holds no per-point data; attributes=True needs .ply, "
                         ".vtk or .vtu")
    if labels is not None and suffix in CURVE_FORMATS:
        raise _bad(path, f"{suffix} holds curves without labels; write labelled walls as "
                         ".ply, .vtk or .vtu")
    _check_target(path)
    if mesh.n_vertices == 0:
        raise _bad(path, "the mesh is empty (no active simplex): nothing to write")
    selected = False if labels is None else _selected_labels(mesh, labels, path)
    if suffix in CURVE_FORMATS:
        text = (_csv if suffix == ".csv" else _svg)(curves(mesh, kind))
        _replace(path, lambda f: f.write(text.encode("utf-8")))
    else:
        _write_surface(mesh, path, kind, suffix, attributes, selected)


def _selected_labels(mesh, labels, path) -> np.ndarray | None:
    """``write_mesh``'s ``labels`` checked: None for all (True), else the selected label
    values, each of which has walls in ``mesh``."""
    if labels is True:
        return None
    values = np.atleast_1d(np.asarray(labels))
    if (labels is False or values.ndim != 1 or values.size == 0
            or not np.issubdtype(values.dtype, np.integer)):
        raise _bad(path, f"labels must be True (all) or one or more integer labels, got "
                         f"{labels!r}")
    present = np.unique(mesh.ring_labels)
    missing = values[~np.isin(values, present)]
    if missing.size:
        raise _bad(path, f"label {missing[0]} has no walls in the mesh (its labels: "
                         f"{_listed(present)})")
    return values


def _listed(values, most: int = 20) -> str:
    """The first ``most`` of ``values``, comma-separated (``...`` for the rest)."""
    return ", ".join(map(str, values[:most].tolist())) + (", ..." if len(values) > most else "")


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


def _check_target(path: Path) -> None:
    if path.is_dir():
        raise _bad(path, "is a folder, not a file")
    if not path.absolute().parent.is_dir():
        raise _bad(path, f"cannot write there: the folder {path.absolute().parent} does not "
                         "exist")


def _replace(path: Path, write) -> None:
    """``write(f)`` into a new binary file ``f`` beside ``path`` (same folder, so same
    file system), then that file renamed onto ``path``: an existing ``path`` is replaced
    whole or, if anything fails, left as it was (the new file removed). A symbolic link
    is written through, as ``open(path, "w")`` would."""
    target = path.resolve() if path.is_symlink() else path
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp")
    made = False
    try:
        with open(tmp, "xb") as f:  # (mode 0o666 less the umask, as open(path, "w"))
            made = True
            write(f)
        os.replace(tmp, target)
    except BaseException as e:
        if made:
            tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            msg = f"{path}: cannot write: {e.strerror or e}"
            raise (OSError(e.errno, msg) if e.errno else OSError(msg)) from e
        raise


def _write_surface(mesh, path, kind, suffix, attributes, selected=False):
    """``selected``: False (no labels), None (all), or the label values of the walls."""
    from ._verification.surface import surface, walls

    pts, cells, *pairs = surface(mesh, kind=kind, face_labels=selected is not False)
    data = None
    if attributes:
        centroid = np.asarray(mesh.simplices, np.float64).mean(axis=1)
        data = _point_data(pts, mesh.n_vertices, centroid, np.asarray(mesh.simplex_ids))
    cell_data = None
    if pairs:
        pairs = pairs[0]
        if selected is not None:
            cells, pairs, used = walls(cells, pairs, selected)
            pts = pts[used]
            data = None if data is None else {k: v[used] for k, v in data.items()}
        if suffix in (".ply", ".vtk", ".vtu"):
            cell_data = {"labels": pairs}
    _write_cells(path, suffix, pts, cells, data, cell_data)


def _point_data(pts, n, centroid, simplex_ids) -> dict[str, np.ndarray]:
    """The per-point data of :func:`write_mesh` (``attributes=True``); the first ``n``
    points are the dual vertices."""
    d = pts.shape[1]
    disp = np.full((len(pts), 3), np.nan)
    disp[:n, :d] = pts[:n] - centroid
    disp[:n, d:] = 0.0
    vertex = np.full(len(pts), -1, np.int64)
    vertex[:n] = np.arange(n)
    sid = np.full(len(pts), -1, np.int64)
    sid[:n] = simplex_ids
    return {"vertex": vertex, "simplex_id": sid, "displacement": disp}


def _write_cells(path, suffix, pts, cells, data=None, cell_data=None):
    """Points ``(p, d)`` and cells to ``path``: float32 points when ``data`` is None, else
    float64 points and ``data``; and the per-cell ``cell_data`` (.ply .vtk .vtu)."""
    from ._files import write as _write

    cells = np.asarray(cells, np.int64)
    if cells.size and not 0 <= cells.min() <= cells.max() < len(pts):  # (compiled code reads)
        raise ValueError(f"{path}: cell indices outside the {len(pts)} points")
    x = np.zeros((len(pts), 3), np.float32 if data is None else np.float64)
    x[:, :pts.shape[1]] = pts
    writer = {".ply": _write.ply, ".stl": _write.stl, ".vtu": _write.vtu,
              ".vtk": _write.vtk, ".obj": _write.obj}[suffix]
    extra = () if cell_data is None else (cell_data,)
    _replace(path, lambda f: writer(f, x, cells, data or {}, *extra))


def _csv(lines) -> str:
    rows = ["curve,x,y"]
    for c, p in enumerate(lines):
        rows.extend(f"{c},{x!r},{y!r}" for x, y in p.tolist())
    return "\n".join(rows) + "\n"


def _svg(lines) -> str:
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
    return "\n".join(out) + "\n"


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
    JSON has neither) and read back as NaN. ``.npz``: one array per name. Written as
    :func:`write_mesh` writes: a failed write leaves an existing file as it was.
    """
    path = Path(path)
    suffix = check_history_path(path)
    h = _checked_history(history, path)
    _check_target(path)
    if suffix == ".npz":
        _replace(path, lambda f: np.savez(f, **h))
        return
    obj = {k: _finite_or_none(a.tolist()) for k, a in h.items()}
    text = json.dumps(obj, indent=1, allow_nan=False) + "\n"
    _replace(path, lambda f: f.write(text.encode("utf-8")))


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
