"""extract and extract_volume: densities to the unsmoothed dual mesh."""

from __future__ import annotations

import itertools
import math

import equinox as eqx
import numba
import numpy as np
from jaxtyping import Float, Int

from .._mesh import DualMesh
from .._util.threads import in_turn, pieces, pool
from .affine import check_affine, mapped
from .dual import build, empty_mesh
from .segment import as_native, check_thresholds, segment
from .tessellate import (
    _empty,
    delaunay,
    hole_fill,
    kuhn_active,
    neighbors_from_simplices,
    orient,
    orientations,
)


def _finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contain NaN or inf")


def _out_dtype(a: np.ndarray):
    """The mesh's float dtype: float32 for float32 (or float16) input, else float64."""
    return np.float32 if a.dtype in (np.float16, np.float32) else np.float64


def _active(labels: np.ndarray) -> np.ndarray:
    """Which simplices (rows of corner labels) have corners of two labels or more and no
    unknown one."""
    low = labels.min(axis=1)
    return (low >= 0) & (low != labels.max(axis=1))


def _mesh_of(points, labels, densities, simplices, neighbors, corners, dtype, ids=None
             ) -> DualMesh:
    """Keep the active simplices of a full tessellation and build their dual mesh.

    ``ids`` are the simplices' indices to report (default: their row in ``simplices``).
    """
    act = np.flatnonzero(_active(labels[simplices]))
    local = np.full(len(simplices) + 1, -1, np.int64)  # index -1 maps to -1
    local[act] = np.arange(len(act))
    s = simplices[act]
    ids = act if ids is None else ids[act]
    return build(points[s].astype(dtype), s, labels[s], densities[s], local[neighbors[act]],
                 ids, corners[s])


def _mixed_cells(labels: np.ndarray, unknown: bool) -> np.ndarray:
    """Flat C-order indices of the lattice cells whose valid corners carry two labels or
    more (``unknown``: some labels are -1, which do not count)."""
    least = labels
    if unknown:  # as the largest label, for the least valid one
        least = np.where(labels < 0, np.iinfo(labels.dtype).max, labels)
    most = labels
    for ax in range(labels.ndim):
        lo = tuple(slice(None, -1) if a == ax else slice(None) for a in range(labels.ndim))
        hi = tuple(slice(1, None) if a == ax else slice(None) for a in range(labels.ndim))
        least = np.minimum(least[lo], least[hi])
        most = np.maximum(most[lo], most[hi])
    return np.flatnonzero(least < most)


def _check_spans(n: int, d: int, flat: bool) -> None:
    """Refuse n valid (not unknown, distinct) points in d dimensions that span no
    d-dimensional region (too few, or ``flat``): no simplex can tessellate them."""
    if n < d + 1:
        raise ValueError(f"too few points: {n} valid (not unknown, distinct) points, need at "
                         f"least {d + 1} in {d}D")
    if flat:
        raise ValueError("degenerate geometry: all valid (not unknown) points are "
                         + ("collinear" if d == 2 else "coplanar"))


def _points_flat(p: np.ndarray) -> bool:
    """Whether scattered points ``(n, d)``, n > d, lie on one hyperplane (to 1e-12)."""
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return bool(sv[-1] <= 1e-12 * sv[0])


def _lattice_flat(mask: np.ndarray) -> bool:
    """Whether the points of a lattice mask lie on one hyperplane: whether their scatter
    matrix ``n sum(p p^T) - sum(p) sum(p)^T`` is singular, in exact integers, from the
    mask's projections onto its axes and pairs of axes (a list of a volume's points would
    take GiBs)."""
    d = mask.ndim
    idx = [np.arange(k, dtype=np.int64) for k in mask.shape]

    def counts(*axes):  # points per row of the given (increasing) axes
        return mask.sum(axis=tuple(a for a in range(d) if a not in axes), dtype=np.int64)

    n = int(mask.sum())
    s1 = [int(counts(a) @ idx[a]) for a in range(d)]
    s2 = [[int(counts(a) @ idx[a] ** 2) if a == b else
           int(idx[min(a, b)] @ counts(min(a, b), max(a, b)) @ idx[max(a, b)])
           for b in range(d)] for a in range(d)]
    m = [[n * s2[a][b] - s1[a] * s1[b] for b in range(d)] for a in range(d)]  # Python ints
    if d == 2:
        return m[0][0] * m[1][1] - m[0][1] * m[1][0] == 0
    return m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) \
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0]) \
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]) == 0


def extract(
    points: Float[np.ndarray, "N d"],
    densities: Float[np.ndarray, " N"] | None = None,
    *,
    t_in: float | None = None,
    t_out: float | None = None,
    t_max: float | None = None,
    simplices: Int[np.ndarray, "T d+1"] | None = None,
    labels: Int[np.ndarray, " N"] | None = None,
) -> DualMesh:
    """The dual mesh of scattered points that each carry a density (or an integer label).

    Points are segmented (see :func:`dmtjax.segment`); unknown points are dropped. Without
    ``simplices`` the remaining points are tessellated by Delaunay (a regular triangulation
    with tiny weights that breaks co-spherical ties, so no simplex is degenerate, see
    ``tessellate.delaunay``); duplicate points that agree on their label are merged (the
    first one is kept). With ``simplices`` (a triangle or tetrahedral mesh from TetGen,
    gmsh or meshio) that tessellation is used as given; simplices with an unknown corner
    are dropped, which leaves the surface open around them.

    Where the surface reaches the convex hull of the points (or the boundary of the given
    mesh) its rings stay open: see :func:`dmtjax.boundary_edges`; there, and where given
    simplices with an unknown corner break up an edge's star, an edge may have several
    open rings.

    The mesh's floats (positions, simplices, densities) are float32 when ``points`` are
    float32 (or float16), float64 otherwise; the tessellation is computed in float64.

    Args:
        points: ``(N, 2)`` or ``(N, 3)`` finite coordinates.
        densities: ``(N,)`` finite densities.
        t_in: the inside threshold, see :func:`dmtjax.segment`.
        t_out: the outside threshold (``None``: binary).
        t_max: the upper threshold (``None``: none).
        simplices: optional ``(T, d+1)`` point indices.
        labels: ``(N,)`` integer labels instead of ``densities`` and thresholds: the walls
            between every pair of labels, as :func:`dmtjax.extract_labels` builds them on
            a lattice (the mesh's ``labels`` are these values, its ``densities`` the same
            values as floats; no point is unknown).

    Returns:
        The :class:`DualMesh`, its vertices at the centroids; empty when no simplex is active.
        ``corners`` index ``points``; ``simplex_ids`` index the Delaunay simplices (or
        ``simplices``).
    """
    if labels is not None:
        if densities is not None or t_in is not None or t_out is not None \
                or t_max is not None:
            raise ValueError("give labels, or densities with thresholds, not both")
        values = np.asarray(labels)
        if not np.issubdtype(values.dtype, np.integer):
            raise ValueError(f"labels must be integers, got dtype {values.dtype}")
        densities = values
    elif densities is None:
        raise ValueError("extract needs densities (with t_in) or labels")
    else:
        t_in, t_out, t_max = check_thresholds(t_in, t_out, t_max)
    points = as_native(np.asarray(points))
    dtype = _out_dtype(points)
    points = points.astype(np.float64)
    densities = as_native(np.asarray(densities))
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {points.shape}")
    n, d = points.shape
    if densities.shape != (n,):
        raise ValueError(f"{'labels' if labels is not None else 'densities'} must have "
                         f"shape ({n},) to match points, got {densities.shape}")
    _finite("points", points)
    if labels is None:
        labels = segment(densities, t_in, t_out, t_max)
        values = None
    else:
        values, labels = _codes(densities, [], None)
        values = values.astype(densities.dtype)  # the labels' own dtype, as given
    densities = densities.astype(dtype)
    mesh = _extract_points(points, labels, densities, simplices, dtype)
    if values is None or mesh.n_vertices == 0:
        return mesh
    return eqx.tree_at(lambda m: m.labels, mesh, values[np.asarray(mesh.labels)])


def _extract_points(points, labels, densities, simplices, dtype) -> DualMesh:
    """:func:`extract` after its checks: ``labels`` ordered codes (-1 unknown)."""
    d = points.shape[1]
    if simplices is not None:
        return _extract_given(points, labels, densities, simplices, dtype)

    valid = np.flatnonzero(labels >= 0)
    uniq, first, inverse = np.unique(points[valid], axis=0, return_index=True,
                                     return_inverse=True)
    inverse = inverse.ravel()
    lab = labels[valid]
    if np.any(lab != lab[first][inverse]):
        raise ValueError("duplicate points with different labels")
    keep = valid[first]
    p = points[keep]
    _check_spans(len(p), d, len(p) > d and _points_flat(p))
    lab = labels[keep]
    if lab.min() == lab.max():
        return empty_mesh(d, dtype)
    simp, nb = delaunay(p)
    return _mesh_of(p, lab, densities[keep], simp, nb, keep, dtype)


def _extract_given(points, labels, densities, simplices, dtype) -> DualMesh:
    n, d = points.shape
    s = np.asarray(simplices)
    if s.ndim != 2 or s.shape[1] != d + 1 or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"simplices must be an integer array of shape (T, {d + 1}), got "
                         f"{s.shape} {s.dtype}")
    if s.size and (s.min() < 0 or s.max() >= n):
        raise ValueError(f"simplices index points out of range [0, {n})")
    s = s.astype(np.int64)
    c = points.mean(axis=0) if n else 0.0
    spread = np.abs(points - c).max() if n else 1.0
    # In coordinates normalised by the points' extent: no overflow or underflow at any scale.
    u = (points - c) / (spread if spread > 0 else 1.0)
    det = orientations(u[s])
    scale = np.abs(det).max() if len(det) else 1.0
    # Flat: tiny against the largest simplex, or against its own longest edge (cubed).
    longest = np.zeros(len(s))
    for i, j in itertools.combinations(range(d + 1), 2):
        longest = np.maximum(longest, np.linalg.norm(u[s[:, i]] - u[s[:, j]], axis=1))
    if np.any((np.abs(det) <= 1e-12 * scale) | (np.abs(det) <= 1e-12 * longest ** d)):
        raise ValueError("degenerate geometry: some simplices have zero volume")
    ids = np.arange(len(s))
    known = np.all(labels[s] >= 0, axis=1)
    s, det, ids = s[known], det[known], ids[known]
    nb = neighbors_from_simplices(s)
    s, nb = orient(s.copy(), nb, det)
    return _mesh_of(points, labels, densities, s, nb, np.arange(n), dtype, ids)


def _check_rounding(far, step, dtype, what: str,
                    advice: str = "extract at origin 0 and translate the mesh afterwards"
                    ) -> None:
    """Refuse coordinates (up to ``far`` per axis) that ``dtype`` would round by more than
    1e-3 of the smallest lattice step."""
    if np.finfo(dtype).eps * far.max() > 1e-3 * step.min():
        raise ValueError(f"{what} is too far from 0 for {np.dtype(dtype).name} coordinates "
                         f"at this spacing (they would round by more than 1e-3 of it): "
                         f"{advice}")


def _per_axis(name: str, v, d: int) -> np.ndarray:
    # A writable C-contiguous array either way: the compiled kernels take it as an
    # argument, and a broadcast (read-only, strided) one would compile another copy of each.
    a = np.full(d, v, np.float64) if np.ndim(v) == 0 else np.array(v, dtype=np.float64)
    if a.shape != (d,):
        raise ValueError(f"{name} must be a number or have length {d}, got shape {np.shape(v)}")
    _finite(name, a)
    return a


def extract_volume(
    volume: Float[np.ndarray, "*shape"],
    *,
    t_in: float,
    t_out: float | None = None,
    t_max: float | None = None,
    spacing: float | tuple[float, ...] = 1.0,
    origin: float | tuple[float, ...] = 0.0,
    affine: Float[np.ndarray, "d+1 d+1"] | None = None,
    pad: bool = True,
) -> DualMesh:
    """The dual mesh of a 2D image or 3D volume.

    Array index ``(i, j, k)`` is the point ``origin + (i, j, k) * spacing``. Each lattice
    cell is split into Kuhn simplices (2 triangles about the (0,0)-(1,1) diagonal, or 6
    tetrahedra about the (0,0,0)-(1,1,1) diagonal), consistently between neighbours: a
    Delaunay tessellation of the lattice. Only the cells with both labels are built, so
    the cost follows the surface, not the volume.

    Unknown voxels (``t_out < d < t_in``) leave holes in the lattice, filled with exactly
    the tessellation that removing the unknown points from the (Delaunay, Kuhn) lattice
    tessellation leaves, computed from the valid points of the unknown points' star alone
    (see ``tessellate.hole_fill``): the cost follows the holes and the surface. Where
    unknown voxels leave fewer than d+1 valid points, or only flat ones (possible with
    ``pad=False``), there is nothing to tessellate: ValueError, as from :func:`extract`.

    The mesh's floats (positions, simplices, densities) are float32 when ``volume`` is
    float32 (or float16), float64 otherwise (integer volumes included), whatever the
    volume's byte order (the mesh's is native). Positions are computed as ``origin +
    index * spacing`` (or through ``affine``) in float64 and then rounded, so each is
    within half a unit in the last place of its dtype; a volume whose coordinates would
    round by more than 1e-3 of the smallest spacing (an origin far from
    0, such as 1e16, or ~1e4 spacings in float32) is refused with a ValueError rather than
    given flat simplices. Labels and the tessellation come from lattice indices, exactly.

    Args:
        volume: ``(n0, n1)`` or ``(n0, n1, n2)`` finite densities.
        t_in: the inside threshold, see :func:`dmtjax.segment`.
        t_out: the outside threshold (``None``: binary).
        t_max: the upper threshold (``None``: none).
        spacing: positive grid spacing, a number or one per axis.
        origin: coordinates of index 0, a number or one per axis.
        affine: instead of ``spacing`` and ``origin``, a ``(d+1, d+1)`` voxel-to-world
            matrix ``[[L, t], [0, 1]]`` (as NIfTI's, or :func:`dmtjax.io.load_volume`'s
            with ``return_affine=True``): index ``(i, j, k)`` is the point
            ``L (i, j, k) + t``. The mesh is the voxel-space mesh with every coordinate
            mapped; under a map with ``det L < 0`` (a flip) its simplices are reordered
            so that the surface still faces outwards.
        pad: surround the volume by one layer of outside points, which closes the surface
            where the object touches the volume's edge. Padding points have ``corners``
            -1 and a density labelled outside.

    Returns:
        The :class:`DualMesh`; ``corners`` are flat C-order indices into ``volume``,
        ``simplex_ids`` index the Kuhn simplices of the (padded) lattice, ``d! * cell + p``
        for cell ``cell`` (flat C order over the cells) and permutation ``p`` (in
        ``itertools.permutations`` order); simplices that fill the holes of unknown voxels
        are numbered after all of those.
    """
    t_in, t_out, t_max = check_thresholds(t_in, t_out, t_max)
    vol = as_native(np.asarray(volume))
    if vol.ndim not in (2, 3):
        raise ValueError(f"volume must be a 2D or 3D array, got shape {vol.shape}")
    if vol.size == 0:
        raise ValueError(f"volume is empty: shape {vol.shape}")
    d = vol.ndim
    dtype = _out_dtype(vol)
    n = np.array(vol.shape) + 1  # padding included
    if affine is not None:
        a = _checked_affine(affine, spacing, origin, d, n, dtype)
        m = mapped(extract_volume(vol, t_in=t_in, t_out=t_out, t_max=t_max, pad=pad), a)
        return eqx.tree_at(lambda m: (m.positions, m.simplices), m,
                           (m.positions.astype(dtype), m.simplices.astype(dtype)))
    spacing, origin = _checked_grid(spacing, origin, d, n, dtype)
    labels = segment(vol, t_in, t_out, t_max)
    fill = _padding_density(vol, t_in, t_out, t_max, dtype) if pad else 0.0
    return _lattice_mesh(labels, vol, pad, 0, fill, spacing, origin, dtype)


def _checked_affine(affine, spacing, origin, d: int, n, dtype) -> np.ndarray:
    """The checked ``(d+1, d+1)`` affine of a volume of ``n - 1`` points per axis (given
    with neither spacing nor origin), which ``dtype`` coordinates must not round."""
    if np.any(np.asarray(spacing) != 1.0) or np.any(np.asarray(origin) != 0.0):
        raise ValueError("give either affine or spacing/origin, not both")
    a = check_affine(affine, d)
    lin = a[:d, :d]
    big = np.abs(lin).max(axis=0)  # (column norms that cannot overflow)
    _check_rounding(np.abs(a[:d, d]) + np.abs(lin) @ n,
                    big * np.linalg.norm(lin / np.where(big > 0, big, 1), axis=0), dtype,
                    "the volume mapped by the affine (by its translation, or by scales "
                    "far apart)", "extract in voxel coordinates (no affine) instead")
    return a


def _checked_grid(spacing, origin, d: int, n, dtype):
    """The checked per-axis spacing and origin of a volume of ``n - 1`` points per axis."""
    spacing = _per_axis("spacing", spacing, d)
    origin = _per_axis("origin", origin, d)
    if np.any(spacing <= 0):
        raise ValueError(f"spacing must be positive, got {spacing}")
    _check_rounding(np.abs(origin) + n * spacing, spacing, dtype, f"origin {origin}")
    return spacing, origin


def _lattice_mesh(labels, vol, pad: bool, pad_label: int, fill: float, spacing, origin,
                  dtype) -> DualMesh:
    """The dual mesh of a lattice's point ``labels`` (ordered integer codes, -1 unknown;
    a volume's labels by :func:`segment`, or a label map's codes), the densities ``vol``
    (of the same shape) at its points; with ``pad``, one more layer of points labelled
    ``pad_label`` with density ``fill`` around it."""
    d = labels.ndim
    if pad:
        labels = np.pad(labels, 1, constant_values=pad_label)
        origin = origin - spacing
    # C order, as the flat point indices below are: no copy for each flat view (a NIfTI
    # volume, so its labels, is often in Fortran order).
    labels = np.ascontiguousarray(labels)
    shape = labels.shape
    if min(shape) < 2:
        raise ValueError(f"volume too small: shape {vol.shape} has fewer than 2 points on "
                         "an axis (use pad=True)")
    unknown = bool((labels < 0).any())
    if unknown and not pad:  # unknown voxels may leave a flat set of valid ones
        valid = labels >= 0
        n_valid = int(valid.sum())
        _check_spans(n_valid, d, n_valid > d and _lattice_flat(valid))
        del valid
    valid = labels[labels >= 0] if unknown else labels
    if valid.size == 0 or valid.min() == valid.max():  # one label: nothing to separate
        return empty_mesh(d, dtype)
    del valid
    if unknown:
        return _volume_with_unknowns(labels, vol, pad, fill, spacing, origin, dtype)

    ids, perm, corner, lab, nb, cell_coords = kuhn_active(labels, _mixed_cells(labels, False))
    del labels
    xyz, pts, dens, inputs = _kuhn_corner_data(
        corner, cell_coords, np.array(shape), *_in_memory_order(vol), np.array(vol.shape),
        int(pad), fill, origin, spacing, dtype)
    del corner
    return build(xyz, pts, lab, dens, nb, ids, inputs, kuhn_perm=perm if d == 3 else None)


def _padding_density(vol, t_in, t_out, t_max, dtype) -> float:
    """The density of padding points: ``t_out`` (binary: the volume's least density, or
    ``t_in``), as a number of the mesh's ``dtype`` that :func:`segment` labels outside
    there (rounding to ``dtype`` can land on or above a threshold: stepped down until)."""
    start = t_out if t_out is not None else min(float(vol.min()), t_in)
    with np.errstate(over="ignore"):
        f = np.asarray(start, dtype)
    while np.isfinite(f) and segment(f, t_in, t_out, t_max) != 0:
        f = np.nextafter(f, dtype(-np.inf))
    if not np.isfinite(f):
        raise ValueError(f"no {np.dtype(dtype).name} density is labelled outside at "
                         f"t_out={t_out}: padding needs one (use pad=False or float64)")
    return float(f)


def _in_memory_order(vol: np.ndarray):
    """The volume's elements in memory order (no copy when it is C or Fortran contiguous,
    as NIfTI volumes often are) and its strides in elements."""
    if not (vol.flags.c_contiguous or vol.flags.f_contiguous):
        vol = np.ascontiguousarray(vol)
    return vol.ravel(order="K"), np.array(vol.strides) // vol.itemsize


# One gather per simplex corner; in NumPy the same took a dozen passes over the corners
# (a fifth of a brain's single-threshold extraction), so it is compiled (numba).
@numba.njit(cache=True, nogil=True, inline="always")
def _put_point(t, j, idx, xyz, inputs, vol_shape, pad, origin, spacing):
    """Corner j of simplex t is lattice point ``idx``: its position and input index (-1:
    padding)."""
    vflat, valid = 0, True
    for a in range(len(idx)):
        xyz[t, j, a] = origin[a] + idx[a] * spacing[a]
        vi = idx[a] - pad
        valid = valid and 0 <= vi < vol_shape[a]
        vflat = vflat * vol_shape[a] + vi
    inputs[t, j] = vflat if valid else -1


# The corners' densities apart from their positions, in a kernel of their own: it alone
# compiles once per volume dtype (uint8, int16, float32, ...), where the simplices'
# kernels compile once per mesh dtype.
@numba.njit(cache=True, nogil=True)
def _density_rows(vol, vol_strides, vol_shape, inv_shape, inputs, fill, dens, lo, hi):
    """Rows ``[lo, hi)`` of ``dens``: the volume's value at each corner's input index
    ``inputs`` (flat, C order; ``vol`` in memory order, its strides ``vol_strides`` in
    elements), ``fill`` at padding (-1)."""
    for t in range(lo, hi):
        for j in range(inputs.shape[1]):
            f = inputs[t, j]
            if f < 0:
                dens[t, j] = fill
                continue
            at = 0
            for a in range(len(vol_shape) - 1, -1, -1):
                f, r = _divmod(f, vol_shape[a], inv_shape[a])
                at += r * vol_strides[a]
            dens[t, j] = vol[at]


def _corner_phases(kernel, n, args, vol, vol_strides, vol_shape, fill, inputs, dens):
    """``kernel`` over simplices ``[0, n)``, then their corners' densities
    (:func:`_density_rows`), on the pool's threads for one wake-up."""
    rows = pieces(0, n)
    in_turn([(kernel, rows, args), (_density_rows, rows, (
        vol, vol_strides, vol_shape, 1.0 / vol_shape, inputs, fill, dens))])


@numba.njit(cache=True, nogil=True)
def _kuhn_corner_rows(corner, cell_coords, shape, vol_shape, pad, origin, spacing, out, lo,
                      hi):
    """Simplices ``[lo, hi)`` of ``_kuhn_corner_data`` into ``out`` (but densities)."""
    xyz, pts, inputs = out
    k, d = corner.shape[1], cell_coords.shape[1]
    idx = np.empty(d, np.int64)
    for t in range(lo, hi):
        for j in range(k):
            c, b = corner[t, j] >> d, corner[t, j] & (2**d - 1)
            flat = 0
            for a in range(d):
                idx[a] = cell_coords[c, a] + ((b >> (d - 1 - a)) & 1)
                flat = flat * shape[a] + idx[a]
            pts[t, j] = flat
            _put_point(t, j, idx, xyz, inputs, vol_shape, pad, origin, spacing)


def _kuhn_corner_data(corner, cell_coords, shape, vol, vol_strides, vol_shape, pad, fill,
                      origin, spacing, dtype):
    """Position, lattice index, density and input index (-1: padding) of each simplex
    corner, given as ``corner`` = 2^d * cell + b, corner b of the cell (see ``kuhn_active``:
    b's binary digits, most significant first, are its offsets along the axes). ``vol``
    is the volume's data in memory order, ``vol_strides`` its strides in elements.
    Positions are ``origin + index * spacing`` in float64, then rounded to ``dtype``.
    The simplices are written on the pool's threads (``threads.in_turn``)."""
    (n, k), d = corner.shape, cell_coords.shape[1]
    ids = np.int32 if np.prod(shape) < 2**31 else np.int64
    xyz, pts, dens, inputs = (_empty((n, k, d), dtype), _empty((n, k), ids),
                              _empty((n, k), dtype), _empty((n, k), np.int64))
    _corner_phases(_kuhn_corner_rows, n, (corner, cell_coords, shape, vol_shape, pad, origin,
                                          spacing, (xyz, pts, inputs)),
                   vol, vol_strides, vol_shape, fill, inputs, dens)
    return xyz, pts, dens, inputs


@numba.njit(cache=True, nogil=True, inline="always")
def _det(x, d):
    """The determinant of the rows ``x[1:] - x[0]`` of ``(d+1, d)`` integers, exactly."""
    for j in range(1, d + 1):
        for a in range(d):
            x[j, a] -= x[0, a]
    if d == 2:
        return x[1, 0] * x[2, 1] - x[1, 1] * x[2, 0]
    return x[1, 0] * (x[2, 1] * x[3, 2] - x[2, 2] * x[3, 1]) \
        - x[1, 1] * (x[2, 0] * x[3, 2] - x[2, 2] * x[3, 0]) \
        + x[1, 2] * (x[2, 0] * x[3, 1] - x[2, 1] * x[3, 0])


@numba.njit(cache=True, nogil=True, inline="always")
def _divmod(f, n, inv):
    """``divmod(f, n)`` for ``0 <= f < 2^52``, ``inv = 1.0 / n``: a float product and a
    correction, several times faster than an integer division."""
    q = np.int64(f * inv)
    r = f - q * n
    if r < 0:
        q, r = q - 1, r + n
    elif r >= n:
        q, r = q + 1, r - n
    return q, r


# Compiled (numba): in NumPy the activity test, a float determinant per simplex, the
# reordering and the corners' data took a dozen passes over the holes' simplices (a
# fifth of a brain's band extraction, hole fill aside).
@numba.njit(cache=True, nogil=True)
def _band_rows(kuhn, rows, labels, shape, inv_shape, vol_shape, pad, origin, spacing, out,
               lo, hi):
    """Simplices ``[lo, hi)`` of a band (see ``_band_simplices``) into ``out`` (but
    densities)."""
    s, lab, facets, xyz, inputs = out
    nk, k = len(kuhn), kuhn.shape[1]
    d = k - 1
    x = np.empty((k, d), np.int64)
    for t in range(lo, hi):
        for j in range(k):
            f = s[t, j] = kuhn[t, j] if t < nk else rows[t - nk, j]
            for a in range(d - 1, -1, -1):
                f, x[j, a] = _divmod(f, shape[a], inv_shape[a])
            _put_point(t, j, x[j], xyz, inputs, vol_shape, pad, origin, spacing)
        if t >= nk and _det(x, d) < 0:
            s[t, d - 1], s[t, d] = s[t, d], s[t, d - 1]
            inputs[t, d - 1], inputs[t, d] = inputs[t, d], inputs[t, d - 1]
            for a in range(d):
                xyz[t, d - 1, a], xyz[t, d, a] = xyz[t, d, a], xyz[t, d - 1, a]
        for j in range(k):
            lab[t, j] = labels[s[t, j]]
        for j in range(k):  # the other corners carry two labels or more
            o = 1 if j == 0 else 0
            least = most = lab[t, o]
            for q in range(o + 1, k):
                if q != j:
                    least, most = min(least, lab[t, q]), max(most, lab[t, q])
            facets[t, j] = least != most


def _band_simplices(kuhn, rows, labels, shape, vol, vol_strides, vol_shape, pad, fill, origin,
                    spacing, dtype):
    """The simplices of a band, as flat C-order point indices into a lattice of ``shape``
    with point ``labels`` (flat): the Kuhn simplices ``kuhn`` ``(nk, d+1)``, positively
    ordered, then the holes' active ``rows`` ``(m, d+1)`` (``hole_fill(active=True)``),
    positively ordered (the last two corners swapped where the determinant of their
    lattice coordinates, exact in integers, is negative).

    Returns the n simplices ``(n, d+1)`` (int32 below 2^31 lattice points), their
    corners' labels, whether each facet is active (the corners other than its own carry
    two labels or more), and each corner's position, density and input index (see
    ``_kuhn_corner_data``). The simplices are independent: on the pool's
    threads (``threads.in_turn``).
    """
    (n, k), d = (len(kuhn) + len(rows), kuhn.shape[1]), kuhn.shape[1] - 1
    ids = np.int32 if np.prod(shape) < 2**31 else np.int64
    s, lab, facets = (_empty((n, k), ids), _empty((n, k), labels.dtype),
                      _empty((n, k), np.bool_))
    xyz, dens, inputs = (_empty((n, k, d), dtype), _empty((n, k), dtype),
                         _empty((n, k), np.int64))
    _corner_phases(_band_rows, n, (kuhn, rows, labels, shape, 1.0 / shape, vol_shape, pad,
                                   origin, spacing, (s, lab, facets, xyz, inputs)),
                   vol, vol_strides, vol_shape, fill, inputs, dens)
    return s, lab, facets, xyz, dens, inputs


def _volume_with_unknowns(labels, vol, pad, fill, spacing, origin, dtype) -> DualMesh:
    """The active Kuhn simplices without an unknown corner, and those that fill the holes
    left by the unknown points (``tessellate.hole_fill``)."""
    d = labels.ndim
    shape = np.array(labels.shape)
    # The Kuhn simplices while the holes are filled (on a thread of their own: the fill's
    # threads leave one idle at the end).
    rows = pool("hole fill", 1).submit(hole_fill, labels, active=True)
    # kuhn_active keeps the simplices of two labels or more without an unknown point; an
    # active one's cell has two valid labels, as has the neighbour across its active facets.
    ids, _, corner, _, kuhn_nb, coords = kuhn_active(labels, _mixed_cells(labels, True))
    stride = np.r_[np.cumprod(shape[:0:-1])[::-1], 1]
    cube_off = np.indices((2,) * d).reshape(d, -1).T @ stride
    kuhn_s = (coords @ stride)[corner >> d] + cube_off[corner & (2**d - 1)]  # positive
    del corner, coords
    s, lab, facets, xyz, dens, inputs = _band_simplices(
        kuhn_s, rows.result(), labels.ravel(), shape, *_in_memory_order(vol),
        np.array(vol.shape), int(pad), fill, origin, spacing, dtype)
    if len(s) == 0:
        return empty_mesh(d, dtype)
    # Hole simplices are numbered after all the lattice's Kuhn simplices, in row order.
    sim_ids = np.concatenate([ids, int(np.prod(shape - 1)) * math.factorial(d)
                              + np.arange(len(s) - len(kuhn_s))])
    # The Kuhn simplices' neighbours are known across their active facets, but where that
    # neighbour has an unknown corner (-1): there, and on the holes' simplices, the active
    # facets are matched.
    nk = len(kuhn_s)
    facets[:nk] &= kuhn_nb < 0
    nb = neighbors_from_simplices(s, facets, labels.size)
    nb[:nk] = np.where(facets[:nk], nb[:nk], kuhn_nb)
    return build(xyz, s, lab, dens, nb, sim_ids, inputs)



def _codes(lab: np.ndarray, extra: list[int], unknown: np.ndarray | None):
    """Ordered codes of a label map's values (and of ``extra``, but not of the
    ``unknown`` voxels): each voxel's code (-1 unknown) in int8 or int16 where they fit,
    so that the extraction's kernels compile once per code width whatever the label
    values, and the sorted values ``(k,)`` that codes ``0..k-1`` stand for. Over a range
    of fewer than 2^15 values the codes are the values less the least (one pass, no
    table); otherwise the values' ranks (int32 from 2^15 distinct values)."""
    known = lab if unknown is None else lab[~unknown]
    ends = [int(known.min()), int(known.max())] if known.size else []
    low, high = min(ends + extra), max(ends + extra)
    if high - low < 2**15 - 1:
        code = np.int8 if high - low < 2**7 - 1 else np.int16
        codes = np.subtract(lab, low, dtype=code, casting="unsafe")  # exact: in range
        values = np.arange(low, high + 1)
    else:
        values = np.union1d(np.unique(known), extra)
        code = np.int16 if len(values) < 2**15 else np.int32
        codes = np.searchsorted(values, lab).astype(code)
    if unknown is not None:
        codes[unknown] = -1
    return values, codes


def _label_value(name: str, v) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name} must be an integer label, got {v!r}")
    return int(v)


def extract_labels(
    labels: Int[np.ndarray, "*shape"],
    *,
    spacing: float | tuple[float, ...] = 1.0,
    origin: float | tuple[float, ...] = 0.0,
    affine: Float[np.ndarray, "d+1 d+1"] | None = None,
    pad: bool = True,
    background: int = 0,
    unknown: int | np.ndarray | None = None,
) -> DualMesh:
    """The dual mesh of a label map (a 2D or 3D integer array, one label per voxel): the
    walls between all its labels at once, on the Kuhn lattice of :func:`extract_volume`.

    A simplex is active when its corners carry two labels or more, an edge when its ends
    do; the polygon (3D) about an active edge, or the curve (2D) across active edges,
    separates its two labels, and every vertex inside its own simplex keeps every corner
    on its own label's side, for every pair of labels at once (:func:`dmtjax.label_inclusion`
    counts the voxels on a wrong side). Vertices of simplices with three or four labels
    are the *junctions*.

    Smoothing treats a junction like any other vertex: its neighbours are the vertices
    across its active facets, whatever their labels (Frisken's SurfaceNets restricts a
    junction to junction neighbours, which keeps junction curves sharp). The guarantee
    needs no restriction, only each vertex in its own simplex; and :func:`dmtjax.relax`
    descends the energy over the dual edges (``criteria.energy``) that it records and
    that :func:`dmtjax.optimize` and the criteria share, which restricted neighbours
    would change. A junction curve rounds off, by no more than its simplices' width.

    Orientation, as :class:`DualMesh`'s for a binary segmentation with its inside the
    larger label: ``mesh.ring_labels[p] = (a, b)`` with ``a > b``, and polygon ``p``
    faces from ``a`` to ``b`` (its normal points into ``b``); a 2D curve has ``a`` on its
    left. A 2D curve ends at each junction it meets (``ring_closed`` is then false:
    each label's own surface, ``mesh.surface(labels=L)``, is closed). A map of labels 0
    and 1 gives :func:`extract_volume`'s mesh of it at ``t_in=1`` (labels in the map's
    dtype): the binary mesh is the two-label case of the same code.

    Args:
        labels: ``(n0, n1)`` or ``(n0, n1, n2)`` integer labels.
        spacing: the grid spacing, as for :func:`extract_volume`.
        origin: the coordinates of index 0, as for :func:`extract_volume`.
        affine: a voxel-to-world matrix instead of ``spacing`` and ``origin``, as for
            :func:`extract_volume`.
        pad: surround the map by one layer of ``background`` voxels, which closes every
            label's surface where it touches the map's edge. Padding corners have
            ``corners`` -1.
        background: the label of the padding, a label like the others.
        unknown: a label value, or a boolean mask of ``labels``' shape: those voxels drop
            out and their holes are filled as :func:`extract_volume` fills its unknown
            band's.

    Returns:
        The :class:`DualMesh`: ``labels`` the corners' label values (the map's dtype),
        ``densities`` the same values as floats, the rest as from
        :func:`extract_volume`; empty when the map (padding included) has one label.
    """
    lab = as_native(np.asarray(labels))
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be an integer array, got dtype {lab.dtype}")
    if lab.ndim not in (2, 3):
        raise ValueError(f"labels must be a 2D or 3D array, got shape {lab.shape}")
    if lab.size == 0:
        raise ValueError(f"labels is empty: shape {lab.shape}")
    background = _label_value("background", background)
    if not np.iinfo(lab.dtype).min <= background <= np.iinfo(lab.dtype).max:
        raise ValueError(f"background={background} is not a {lab.dtype} label")
    mask = None
    if unknown is not None:
        if np.ndim(unknown) == 0 and not isinstance(unknown, (bool, np.bool_)):
            value = _label_value("unknown", unknown)
            mask = lab == value
            if not mask.any():
                raise ValueError(f"unknown={value} is not a label of the map")
            if pad and value == background:
                raise ValueError(f"unknown={value} is the background, which pads the map")
        else:
            mask = np.asarray(unknown)
            if mask.dtype != np.bool_ or mask.shape != lab.shape:
                raise ValueError(f"unknown must be a label or a boolean mask of shape "
                                 f"{lab.shape}, got {mask.dtype} {mask.shape}")
        if mask.all() and not pad:
            raise ValueError("every voxel is unknown")
    d = lab.ndim
    n = np.array(lab.shape) + 1  # padding included
    if affine is not None:
        a = _checked_affine(affine, spacing, origin, d, n, np.float64)
        return mapped(extract_labels(lab, pad=pad, background=background, unknown=mask), a)
    spacing, origin = _checked_grid(spacing, origin, d, n, np.float64)
    values, codes = _codes(lab, [background] if pad else [], mask)
    mesh = _lattice_mesh(codes, lab, pad, int(np.searchsorted(values, background)),
                         float(background), spacing, origin, np.float64)
    return eqx.tree_at(lambda m: m.labels, mesh, values.astype(lab.dtype)[mesh.labels])
