"""Mesh files written from whole arrays: binary PLY, STL and VTU, legacy VTK (meshio's
binary writer, already whole-array), and OBJ text formatted by a compiled kernel.

Each writer takes an open binary file, the points ``(p, 3)`` (float32 or float64), the
cells ``(m, k)`` (triangles or segments, int64), per-point data (name -> ``(p,)`` or
``(p, 3)`` array) and, where the format has them (PLY, VTU, legacy VTK), per-cell data
(name -> ``(m,)`` or ``(m, c)`` integer array); both empty for a plain mesh. All byte
orders are fixed (little-endian, big for legacy VTK) and nothing varies between runs (no
dates), so the same mesh gives the same bytes.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .._util.threads import in_parallel, pieces

_INT32 = 2**31


def _index_dtype(top: int) -> np.dtype:
    return np.dtype("<i4" if top < _INT32 else "<i8")


# ------------------------------------------------------------------------------------------
# PLY (binary little-endian)

_PLY_TYPES = {np.dtype("<f4"): "float", np.dtype("<f8"): "double", np.dtype("<i4"): "int"}


def _ply_columns(data, names) -> dict[str, np.ndarray]:
    """Each datum as scalar properties: vectors as ``name`` + each of ``names`` (their
    components), integers as int32 where they fit, else exactly as double."""
    cols = {}
    for name, a in data.items():
        if a.ndim == 2:
            cols.update({f"{name}{c}": a[:, i] for i, c in enumerate(names)})
        else:
            cols[name] = a
    for name, a in cols.items():
        if a.dtype.kind in "iu":
            fits = len(a) == 0 or (a.min() >= -_INT32 and a.max() < _INT32)
            cols[name] = a.astype("<i4" if fits else "<f8")
    return cols


def _records(n: int, fields, cols) -> np.ndarray:
    """``n`` little-endian records: the ``fields`` ``[(name, dtype[, shape])]``, then one
    field per column of ``cols``; the columns filled in (the other fields are the
    caller's)."""
    rec = np.empty(n, [*fields, *((k, a.dtype.newbyteorder("<")) for k, a in cols.items())])
    for k, a in cols.items():
        rec[k] = a
    return rec


def ply(f, pts, cells, data, cell_data=None) -> None:
    """Vertices ``x y z`` then each datum as a scalar property (vectors as ``name_x``,
    ``name_y``, ``name_z``); cells as the element ``face`` with ``uchar`` counts and
    ``int`` indices (PLY's 32 bits), segments as faces of two (as meshio reads them),
    then each cell datum as a scalar property (pairs ``(m, 2)`` as ``name_in`` and
    ``name_out``)."""
    if len(pts) >= _INT32:
        raise ValueError(f"PLY indices are 32-bit: {len(pts)} points are too many")
    v = _records(len(pts), [], {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
                      **_ply_columns(data, ("_x", "_y", "_z"))})
    k = cells.shape[1]
    extra = _ply_columns(cell_data or {}, ("_in", "_out"))
    c = _records(len(cells), [("n", "u1"), ("i", "<i4", (k,))], extra)
    c["n"], c["i"] = k, cells
    props = [*(f"property {_PLY_TYPES[v.dtype[n]]} {n}" for n in v.dtype.names),
             f"element face {len(cells)}", "property list uchar int vertex_indices",
             *(f"property {_PLY_TYPES[c.dtype[n]]} {n}" for n in extra)]
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}", *props,
            "end_header"]
    f.write(("\n".join(head) + "\n").encode("ascii"))
    f.write(memoryview(v).cast("B"))
    f.write(memoryview(c).cast("B"))


# ------------------------------------------------------------------------------------------
# STL (binary)


@numba.njit(cache=True, nogil=True)
def _stl_records(x, t, out, a, b):
    """Triangles ``a:b`` as STL records (normal, three corners, a zero attribute: 25
    uint16 words each, 50 bytes) in ``out``, native byte order (little-endian on every
    platform numba runs on). The normal is computed in float64 from the float32 corners."""
    rec = np.empty(12, np.float32)
    words = rec.view(np.uint16)
    for i in range(a, b):
        p, q, r = x[t[i, 0]], x[t[i, 1]], x[t[i, 2]]
        u0, u1, u2 = float(q[0]) - p[0], float(q[1]) - p[1], float(q[2]) - p[2]
        v0, v1, v2 = float(r[0]) - p[0], float(r[1]) - p[1], float(r[2]) - p[2]
        n0, n1, n2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
        length = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if length > 0:  # (else the zero normal of a triangle of no area)
            n0, n1, n2 = n0 / length, n1 / length, n2 / length
        rec[0], rec[1], rec[2] = n0, n1, n2
        for j in range(3):
            rec[3 + j], rec[6 + j], rec[9 + j] = p[j], q[j], r[j]
        for j in range(24):  # (element by element: a slice assignment compiles its shape
            out[25 * i + j] = words[j]  # check's error message, seconds of compilation)
        out[25 * i + 24] = 0


def stl(f, pts, cells, data) -> None:
    """Triangles with their unit normals (zero for a triangle of no area), all float32 as
    the format has them. The 80-byte header does not start with ``solid`` (which readers
    take for ASCII STL)."""
    x = np.ascontiguousarray(pts, np.float32)
    t = np.ascontiguousarray(cells, np.int64)
    out = np.empty(25 * len(t), np.uint16)
    in_parallel(_stl_records, pieces(0, len(t)), x, t, out)
    f.write(b"binary STL written by dmtjax".ljust(80, b" "))
    f.write(np.array(len(t), "<u4").tobytes())
    f.write(out)


# ------------------------------------------------------------------------------------------
# VTU (XML, raw appended binary)

_VTU_TYPES = {"f4": "Float32", "f8": "Float64", "i4": "Int32", "i8": "Int64", "u1": "UInt8"}
_VTK_CELL = {2: 3, 3: 5}  # VTK_LINE, VTK_TRIANGLE


def vtu(f, pts, cells, data, cell_data=None) -> None:
    """An ``UnstructuredGrid`` with every array appended raw (``encoding="raw"``, a UInt64
    byte count before each), as ParaView and VTK's XML readers (and meshio) read it;
    integer cell data as Int32 where they fit, else Int64."""
    m, k = cells.shape
    arrays = [("Points", pts, "")]
    conn = cells.astype(_index_dtype(len(pts)))
    arrays += [("Cells", conn, "connectivity"),
               ("Cells", np.arange(k, k * m + 1, k, dtype=_index_dtype(k * m + 1)), "offsets"),
               ("Cells", np.full(m, _VTK_CELL[k], np.uint8), "types")]
    arrays += [("PointData", np.asarray(a), name) for name, a in data.items()]
    arrays += [("CellData", _fitted(a), name) for name, a in (cell_data or {}).items()]
    xml, blocks, offset = {"Points": [], "Cells": [], "PointData": [], "CellData": []}, [], 0
    for section, a, name in arrays:
        a = np.ascontiguousarray(a, a.dtype.newbyteorder("<"))
        named = f' Name="{name}"' if name else ""
        if a.ndim == 2 and section != "Cells":  # (one component, the default, unsaid)
            named += f' NumberOfComponents="{a.shape[1]}"'
        xml[section].append(f'<DataArray type="{_VTU_TYPES[a.dtype.str[1:]]}"{named} '
                            f'format="appended" offset="{offset}"/>')
        blocks.append(a)
        offset += 8 + a.nbytes
    body = "".join(f"<{s}>{''.join(v)}</{s}>" for s, v in xml.items()
                   if v or s in ("Points", "Cells"))
    f.write(('<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
             'byte_order="LittleEndian" header_type="UInt64">\n<UnstructuredGrid>\n'
             f'<Piece NumberOfPoints="{len(pts)}" NumberOfCells="{m}">\n{body}\n</Piece>\n'
             '</UnstructuredGrid>\n<AppendedData encoding="raw">\n_').encode("ascii"))
    for a in blocks:
        f.write(np.array(a.nbytes, "<u8").tobytes())
        f.write(memoryview(a).cast("B"))
    f.write(b"\n</AppendedData>\n</VTKFile>\n")


def _fitted(a: np.ndarray) -> np.ndarray:
    """Integers as int32 where they fit, else int64."""
    fits = a.size == 0 or (a.min() >= -_INT32 and a.max() < _INT32)
    return a.astype(np.int32 if fits else np.int64)


# ------------------------------------------------------------------------------------------
# legacy VTK


def vtk(f, pts, cells, data, cell_data=None) -> None:
    """Legacy VTK 4.2 (binary; 32-bit cell indices), through meshio's whole-array writer:
    version 4.2 is the one every VTK and ParaView reads. Cell data follow as ``FIELD``
    arrays of as many components as they have (integers as in :func:`vtu`; meshio's
    writer would pad pairs to 3-vectors)."""
    import meshio
    from meshio.vtk import _vtk_42

    cell_type = "triangle" if cells.shape[1] == 3 else "line"
    _vtk_42.write(f, meshio.Mesh(pts, [(cell_type, cells)], point_data=dict(data)), binary=True)
    if cell_data:
        f.write(f"CELL_DATA {len(cells)}\n".encode("ascii"))
        _vtk_42._write_field_data(f, {k: _fitted(a) for k, a in cell_data.items()}, True)


# ------------------------------------------------------------------------------------------
# OBJ (text)

# Longest row: "v" and three of " -1.23456789e-38" (sign, 9 digits, point, exponent); "f"
# and three of " " + the digits of the largest index (from 1).
_V_ROW = 1 + 3 * 16 + 1
_P10 = np.array([10.0**k for k in range(23)])  # exact in float64


@numba.njit(inline="always")
def _scaled(x, k):
    """``round(x * 10**k)`` for ``x > 0``: exact where ``x * 10**k`` is a float64 (so for
    float32 ``x`` in [1e-4, 1e9), as Python's correctly rounded ``%.9g``), else within a
    few float64 roundings."""
    while k > 22:
        x *= 1e22
        k -= 22
    while k < -22:
        x /= 1e22
        k += 22
    return np.rint(x * _P10[k] if k >= 0 else x / _P10[-k])


_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), np.uint8).copy()


@numba.njit(inline="always")
def _put_digits(buf, q, v):
    """The decimal digits of ``v >= 0`` into ``buf``, ending just before ``q``, two at a
    time (from ``_PAIRS``)."""
    v, hundred, two = np.uint64(v), np.uint64(100), np.uint64(2)  # (unsigned: cheaper)
    while v >= hundred:
        r = two * (v % hundred)
        v //= hundred
        q -= 2
        buf[q], buf[q + 1] = _PAIRS[r], _PAIRS[r + np.uint64(1)]
    if v >= np.uint64(10):
        buf[q - 2], buf[q - 1] = _PAIRS[two * v], _PAIRS[two * v + np.uint64(1)]
    else:
        buf[q - 1] = np.uint64(48) + v


@numba.njit(inline="always")
def _put_uint(buf, p, v):
    n, t = 1, v
    while t >= 100:
        t //= 100
        n += 2
    n += t >= 10
    _put_digits(buf, p + n, v)
    return p + n


@numba.njit(inline="always")
def _put_g9(buf, p, x):
    """``x`` as Python's ``"%.9g" % x``, at ``buf[p:]``; returns the end. Nine significant
    digits read back to the same float32 (for any float32 ``x``, the few roundings of
    ``_scaled`` included)."""
    if x != x:
        buf[p], buf[p + 1], buf[p + 2] = 110, 97, 110  # nan
        return p + 3
    if math.copysign(1.0, x) < 0:
        buf[p] = 45  # -
        p += 1
        x = -x
    if x == math.inf:
        buf[p], buf[p + 1], buf[p + 2] = 105, 110, 102  # inf
        return p + 3
    if x == 0:
        buf[p] = 48
        return p + 1
    e = int(math.floor(math.log10(x)))
    m = _scaled(x, 8 - e)
    while m >= 1e9:  # log10 rounded up, or the digits rounded up to 10**9
        e += 1
        m = _scaled(x, 8 - e)
    while m < 1e8:
        e -= 1
        m = _scaled(x, 8 - e)
    d, nz = np.uint64(m), 9
    for z, step in ((10000, 4), (10000, 4), (100, 2), (10, 1)):  # trailing zeros go (%g)
        if d % np.uint64(z) == 0:
            d //= np.uint64(z)
            nz -= step
    fixed = -4 <= e < 9
    if fixed and e < 0:  # 0.000ddd
        buf[p], buf[p + 1] = 48, 46
        for i in range(p + 2, p + 1 - e):
            buf[i] = 48
        _put_digits(buf, p + 1 - e + nz, d)
        return p + 1 - e + nz
    if fixed and nz <= e + 1:  # ddd000
        _put_digits(buf, p + nz, d)
        for i in range(p + nz, p + e + 1):
            buf[i] = 48
        return p + e + 1
    point = e + 1 if fixed else 1  # ddd.ddd or d.ddde+XX
    _put_digits(buf, p + nz, d)
    if point < nz:
        for i in range(p + nz, p + point, -1):
            buf[i] = buf[i - 1]
        buf[p + point] = 46
        p += 1
    p += nz
    if not fixed:
        buf[p], buf[p + 1] = 101, 43 if e >= 0 else 45  # e+ / e-
        p += 2
        if abs(e) < 10:
            buf[p] = 48
            p += 1
        p = _put_uint(buf, p, abs(e))
    return p


@numba.njit(cache=True, nogil=True)
def _obj_points(x, a, b):
    buf = np.empty((b - a) * _V_ROW, np.uint8)
    p = 0
    for i in range(a, b):
        buf[p] = 118  # v
        p += 1
        for j in range(3):
            buf[p] = 32
            p = _put_g9(buf, p + 1, np.float64(x[i, j]))
        buf[p] = 10
        p += 1
    return buf[:p]


@numba.njit(cache=True, nogil=True)
def _obj_faces(t, row, a, b):
    buf = np.empty((b - a) * row, np.uint8)
    p = 0
    for i in range(a, b):
        buf[p] = 102  # f
        p += 1
        for j in range(t.shape[1]):
            buf[p] = 32
            p = _put_uint(buf, p + 1, t[i, j] + 1)
        buf[p] = 10
        p += 1
    return buf[:p]


BLOCK = 1 << 20  # rows formatted at a time (in ranges of _threads.ROWS, on all cores)


def obj(f, pts, cells, data) -> None:
    """``v x y z`` rows with nine significant digits (``%.9g``: float32 read back
    exactly), then ``f a b c`` rows (from 1), formatted a block of rows at a time."""
    x = np.ascontiguousarray(pts, np.float32)
    t = np.ascontiguousarray(cells, np.int64)
    row = 2 + t.shape[1] * (1 + len(str(int(t.max(initial=0)) + 1)))
    for rows, fn, args in ((len(x), _obj_points, (x,)), (len(t), _obj_faces, (t, row))):
        for lo in range(0, rows, BLOCK):
            f.writelines(in_parallel(fn, pieces(lo, min(lo + BLOCK, rows)), *args))
