"""A dual mesh carried through an affine map (voxel indices to world coordinates)."""

from __future__ import annotations

import numpy as np

from ._dual import build
from ._mesh import DualMesh


def check_affine(affine, d: int) -> np.ndarray:
    """``affine`` as a float64 ``(d+1, d+1)`` matrix ``[[L, t], [0, 1]]`` with ``L``
    invertible and everything finite; else ``ValueError``."""
    a = np.asarray(affine, dtype=np.float64)
    if a.shape != (d + 1, d + 1):
        raise ValueError(f"affine must be a ({d + 1}, {d + 1}) matrix for a {d}D volume, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("affine contains NaN or inf")
    if not np.array_equal(a[d], np.r_[np.zeros(d), 1.0]):
        raise ValueError(f"affine's last row must be (0, ..., 0, 1), got {a[d].tolist()}")
    lin = a[:d, :d]
    if abs(np.linalg.det(lin)) <= 1e-12 * max(np.abs(lin).max(), 1e-300) ** d:
        raise ValueError(f"affine is singular: {lin.tolist()}")
    return a


def mapped(mesh: DualMesh, affine: np.ndarray) -> DualMesh:
    """``mesh`` with every coordinate ``x`` replaced by ``L x + t`` (``affine`` checked by
    :func:`check_affine`).

    An affine map keeps simplices simplices and vertices inside them. A map that turns
    space over (``det L < 0``) would leave the corners negatively ordered and the surface
    facing inwards, so then the last two corners of every simplex are swapped (with their
    facets, as ``_tessellate.orient`` does) and the rings are built again from the
    reordered simplices: the surface faces outwards, as :class:`DualMesh` promises.
    """
    d = mesh.dim
    lin, t = affine[:d, :d], affine[:d, d]
    coords = np.asarray(mesh.simplices, np.float64) @ lin.T + t
    positions = np.asarray(mesh.positions, np.float64) @ lin.T + t
    if np.linalg.det(lin) > 0 or mesh.n_vertices == 0:
        return DualMesh(**{**_fields(mesh), "simplices": coords, "positions": positions})
    swap = np.r_[np.arange(d - 1), d, d - 1]
    coords = coords[:, swap]
    # Corners are the same point exactly when their coordinates are.
    _, ids = np.unique(coords.reshape(-1, d), axis=0, return_inverse=True)
    new = build(coords, ids.reshape(-1, d + 1), np.asarray(mesh.labels)[:, swap],
                np.asarray(mesh.densities)[:, swap], np.asarray(mesh.neighbors)[:, swap],
                np.asarray(mesh.simplex_ids), np.asarray(mesh.corners)[:, swap])
    return new.with_positions(positions)


def _fields(mesh: DualMesh) -> dict:
    return {k: getattr(mesh, k) for k in DualMesh.__dataclass_fields__}
