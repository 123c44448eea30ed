"""extract and extract_volume: densities to the unsmoothed dual mesh."""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import Float, Int

from ._affine import check_affine, mapped
from ._dual import build, empty_mesh
from ._mesh import DualMesh
from ._segment import check_thresholds, segment
from ._tessellate import (
    delaunay,
    kuhn,
    kuhn_active,
    lattice_weights,
    neighbors_from_simplices,
    orient,
    orientations,
)


def _finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contain NaN or inf")


def _active(labels: np.ndarray) -> np.ndarray:
    """Which simplices (rows of corner labels) have both an inside and an outside corner."""
    s = labels.sum(axis=1)
    return (s > 0) & (s < labels.shape[1])


def _mesh_of(points, labels, densities, simplices, neighbors, corners, ids=None) -> DualMesh:
    """Keep the active simplices of a full tessellation and build their dual mesh.

    ``ids`` are the simplices' indices to report (default: their row in ``simplices``).
    """
    act = np.flatnonzero(_active(labels[simplices]))
    local = np.full(len(simplices) + 1, -1, np.int64)  # index -1 maps to -1
    local[act] = np.arange(len(act))
    s = simplices[act]
    ids = act if ids is None else ids[act]
    return build(points[s], s, labels[s], densities[s], local[neighbors[act]], ids, corners[s])


def _cells(labels: np.ndarray):
    """Per lattice cell: whether some corner is inside, all are, and some is unknown."""
    any_in, all_in, unknown = labels == 1, labels == 1, labels < 0
    d = labels.ndim
    for ax in range(d):
        lo = tuple(slice(None, -1) if a == ax else slice(None) for a in range(d))
        hi = tuple(slice(1, None) if a == ax else slice(None) for a in range(d))
        any_in = any_in[lo] | any_in[hi]
        all_in = all_in[lo] & all_in[hi]
        unknown = unknown[lo] | unknown[hi]
    return any_in, all_in, unknown


def _mixed_cells(labels: np.ndarray) -> np.ndarray:
    """Flat C-order indices of the lattice cells with both labels (labels all 0 or 1)."""
    count = labels.view(np.uint8)  # per cell: its corners inside, summed axis by axis
    for ax in range(labels.ndim):
        lo = tuple(slice(None, -1) if a == ax else slice(None) for a in range(labels.ndim))
        hi = tuple(slice(1, None) if a == ax else slice(None) for a in range(labels.ndim))
        count = count[lo] + count[hi]
    return np.flatnonzero(count - 1 < 2**labels.ndim - 1)  # neither 0 (wraps) nor all


def extract(
    points: Float[np.ndarray, "N d"],
    densities: Float[np.ndarray, " N"],
    *,
    t_in: float,
    t_out: float | None = None,
    t_max: float | None = None,
    simplices: Int[np.ndarray, "T d+1"] | None = None,
) -> DualMesh:
    """The dual mesh of scattered points that each carry a density.

    Points are segmented (see :func:`dmtjax.segment`); unknown points are dropped. Without
    ``simplices`` the remaining points are tessellated by Delaunay (a regular triangulation
    with tiny weights that breaks co-spherical ties, so no simplex is degenerate, see
    ``_tessellate.delaunay``); duplicate points that agree on their label are merged (the
    first one is kept). With ``simplices`` (a triangle or tetrahedral mesh from TetGen,
    gmsh or meshio) that tessellation is used as given; simplices with an unknown corner
    are dropped, which leaves the surface open around them.

    Where the surface reaches the convex hull of the points (or the boundary of the given
    mesh) its rings stay open: see :func:`dmtjax.boundary_edges`.

    Args:
        points: ``(N, 2)`` or ``(N, 3)`` finite coordinates.
        densities: ``(N,)`` finite densities.
        t_in: the inside threshold, see :func:`dmtjax.segment`.
        t_out: the outside threshold (``None``: binary).
        t_max: the upper threshold (``None``: none).
        simplices: optional ``(T, d+1)`` point indices.

    Returns:
        The :class:`DualMesh`, its vertices at the centroids; empty when no simplex is active.
        ``corners`` index ``points``; ``simplex_ids`` index the Delaunay simplices (or
        ``simplices``).
    """
    t_in, t_out, t_max = check_thresholds(t_in, t_out, t_max)
    points = np.asarray(points, dtype=np.float64)
    densities = np.asarray(densities)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {points.shape}")
    n, d = points.shape
    if densities.shape != (n,):
        raise ValueError(f"densities must have shape ({n},) to match points, got "
                         f"{densities.shape}")
    _finite("points", points)
    labels = segment(densities, t_in, t_out, t_max)
    densities = densities.astype(np.float64)
    if simplices is not None:
        return _extract_given(points, labels, densities, simplices)

    valid = np.flatnonzero(labels >= 0)
    uniq, first, inverse = np.unique(points[valid], axis=0, return_index=True,
                                     return_inverse=True)
    inverse = inverse.ravel()
    lab = labels[valid]
    if np.any(lab != lab[first][inverse]):
        raise ValueError("duplicate points with different labels")
    keep = valid[first]
    if len(keep) < d + 1:
        raise ValueError(f"too few points: {len(keep)} valid (not unknown, distinct) points, "
                         f"need at least {d + 1} in {d}D")
    p = points[keep]
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[-1] <= 1e-12 * sv[0]:
        raise ValueError("degenerate geometry: all points are "
                         + ("collinear" if d == 2 else "coplanar"))
    lab = labels[keep]
    if lab.min() == lab.max():
        return empty_mesh(d)
    simp, nb = delaunay(p)
    return _mesh_of(p, lab, densities[keep], simp, nb, keep)


def _extract_given(points, labels, densities, simplices) -> DualMesh:
    n, d = points.shape
    s = np.asarray(simplices)
    if s.ndim != 2 or s.shape[1] != d + 1 or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"simplices must be an integer array of shape (T, {d + 1}), got "
                         f"{s.shape} {s.dtype}")
    if s.size and (s.min() < 0 or s.max() >= n):
        raise ValueError(f"simplices index points out of range [0, {n})")
    s = s.astype(np.int64)
    det = orientations(points[s])
    scale = np.abs(det).max() if len(det) else 1.0
    if np.any(np.abs(det) <= 1e-12 * scale):
        raise ValueError("degenerate geometry: some simplices have zero volume")
    ids = np.arange(len(s))
    known = np.all(labels[s] >= 0, axis=1)
    s, det, ids = s[known], det[known], ids[known]
    nb = neighbors_from_simplices(s)
    s, nb = orient(s.copy(), nb, det)
    return _mesh_of(points, labels, densities, s, nb, np.arange(n), ids)


def _per_axis(name: str, v, d: int) -> np.ndarray:
    a = np.broadcast_to(np.asarray(v, dtype=np.float64), (d,)) if np.ndim(v) == 0 else \
        np.asarray(v, dtype=np.float64)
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

    Unknown voxels (``t_out < d < t_in``) leave holes in the lattice: the cells with an
    unknown corner are filled with exactly the tessellation that removing the unknown
    points from the (Delaunay, Kuhn) lattice tessellation leaves, computed locally from
    the valid corners of those cells (see ``_volume_with_unknowns``); the cost follows
    the holes and the surface.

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
    vol = np.asarray(volume)
    if vol.ndim not in (2, 3):
        raise ValueError(f"volume must be a 2D or 3D array, got shape {vol.shape}")
    d = vol.ndim
    if affine is not None:
        if np.any(np.asarray(spacing) != 1.0) or np.any(np.asarray(origin) != 0.0):
            raise ValueError("give either affine or spacing/origin, not both")
        a = check_affine(affine, d)
        return mapped(extract_volume(vol, t_in=t_in, t_out=t_out, t_max=t_max, pad=pad), a)
    spacing = _per_axis("spacing", spacing, d)
    origin = _per_axis("origin", origin, d)
    if np.any(spacing <= 0):
        raise ValueError(f"spacing must be positive, got {spacing}")
    labels = segment(vol, t_in, t_out, t_max)
    fill = 0.0  # the density of padding (when pad)
    if pad:
        low = vol.min() if t_out is None else t_out
        fill = min(float(low), float(np.nextafter(t_in, -np.inf)))
        labels = np.pad(labels, 1, constant_values=0)
        origin = origin - spacing
    shape = labels.shape
    if min(shape) < 2:
        raise ValueError(f"volume too small: shape {vol.shape} has fewer than 2 points on "
                         "an axis (use pad=True)")
    if (labels == 1).all() or not (labels == 1).any():
        return empty_mesh(d)
    if (labels < 0).any():
        dens = vol.astype(np.float64)
        if pad:
            dens = np.pad(dens, 1, constant_values=fill)
        corners = np.arange(vol.size, dtype=np.int64).reshape(vol.shape)
        if pad:
            corners = np.pad(corners, 1, constant_values=-1)
        return _volume_with_unknowns(labels, dens, corners, spacing, origin)

    ids, perm, corner, lab, nb, cell_coords = kuhn_active(labels, _mixed_cells(labels))
    del labels
    xyz, pts, dens, inputs = _corner_data(corner, cell_coords, shape, vol, pad, fill,
                                          spacing, origin)
    del corner
    return build(xyz, pts, lab, dens, nb, ids, inputs, kuhn_perm=perm if d == 3 else None)


def _corner_data(corner, cell_coords, shape, vol, pad, fill, spacing, origin):
    """Position, lattice index, density and input index (-1: padding) of each simplex
    corner, given as ``corner`` = 2^d * cell + corner of the cell (see ``kuhn_active``)."""
    d = len(shape)
    # First per corner of the cells: axis a's lattice coordinates idx[a], (K, 2^d).
    bits = np.indices((2,) * d).reshape(d, -1)
    idx = [cell_coords[:, a, None] + bits[a] for a in range(d)]
    xyz = np.stack([origin[a] + idx[a] * spacing[a] for a in range(d)], axis=-1).reshape(-1, d)
    pts = np.ravel_multi_index(idx, shape).ravel()
    vidx = [i - 1 for i in idx] if pad else idx
    valid = np.logical_and.reduce([(i >= 0) & (i < n) for i, n in zip(vidx, vol.shape)]).ravel()
    inputs = np.ravel_multi_index(vidx, vol.shape, mode="clip").ravel()
    dens = np.ravel(vol)[inputs].astype(np.float64)  # a copy of vol only if not contiguous
    dens[~valid] = fill
    inputs[~valid] = -1
    # (np.take is much faster than fancy indexing for rows.)
    return np.take(xyz, corner, axis=0), pts[corner], dens[corner], inputs[corner]


def _volume_with_unknowns(labels, dens, corners, spacing, origin) -> DualMesh:
    """Kuhn cells where all corners are valid; the holes left by unknown points filled
    with the tessellation that removing those points from the lattice leaves.

    The Kuhn tessellation is the Delaunay tessellation of the lattice compressed along its
    main diagonal (here by 0.8, which breaks all of the lattice's co-spherical ties the
    Kuhn way). Removing points from a Delaunay (or regular) tessellation changes it only
    inside their stars, which lie in the cells with an unknown corner (the holes H). Every
    simplex of the new tessellation inside H has its corners among the valid corners of H,
    so it is also a simplex of the Delaunay tessellation of those corners alone: we take
    that local tessellation and keep its simplices whose centroid lies in H.
    """
    d = labels.ndim
    shape = labels.shape
    any_in, all_in, unknown = _cells(labels)
    hole_cells = np.argwhere(unknown)
    # Kuhn simplices of the active cells that are not holes.
    ids, coords, nb_ids = kuhn(np.argwhere(any_in & ~all_in & ~unknown), shape)
    flat = np.ravel_multi_index(np.moveaxis(coords, -1, 0), shape)
    act = _active(labels.ravel()[flat])
    kept = [flat[act]]
    kept_ids = [ids[act]]
    # The valid corners of the holes, tessellated alone in the compressed frame.
    offs = np.indices((2,) * d).reshape(d, -1).T
    pts = np.unique((hole_cells[:, None, :] + offs[None]).reshape(-1, d), axis=0)
    pflat = np.ravel_multi_index(pts.T, shape)
    valid = labels.ravel()[pflat] >= 0
    pts, pflat = pts[valid], pflat[valid]
    if len(pts) > d:
        diag = np.ones(d) / np.sqrt(d)
        simp, _ = delaunay(pts - 0.2 * np.outer(pts @ diag, diag), lattice_weights(pflat),
                           strict=False)
        centroid_cell = np.floor(pts[simp].mean(axis=1)).astype(np.int64)
        in_hole = unknown[tuple(np.minimum(centroid_cell, np.array(shape) - 2).T)]
        if np.any(np.abs(orientations(pts[simp[in_hole]].astype(np.float64))) < 1e-6):
            raise ValueError("degenerate geometry: a flat simplex in a hole of unknown voxels")
        local = pflat[simp[in_hole]]
        act = _active(labels.ravel()[local])
        kept.append(local[act])
        # Hole simplices are numbered after all the lattice's Kuhn simplices.
        n_kuhn = int(np.prod(np.array(shape) - 1)) * math.factorial(d)
        kept_ids.append(n_kuhn + np.flatnonzero(in_hole)[act])
    s = np.concatenate(kept)
    sim_ids = np.concatenate(kept_ids)
    if len(s) == 0:
        return empty_mesh(d)
    grid_pts = np.stack(np.unravel_index(s, shape), axis=-1)
    det = orientations(grid_pts.astype(np.float64))
    nb = neighbors_from_simplices(s)
    s, nb = orient(s.copy(), nb, det)
    idx = np.stack(np.unravel_index(s, shape), axis=-1)
    flat_l = labels.ravel()
    return build(origin + idx * spacing, s, flat_l[s], dens.ravel()[s], nb, sim_ids,
                 corners.ravel()[s])
