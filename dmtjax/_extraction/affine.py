"""A dual mesh carried through an affine map (voxel indices to world coordinates)."""

from __future__ import annotations

import numpy as np

from .._mesh import DualMesh


def check_affine(affine, d: int) -> np.ndarray:
    """``affine`` as a float64 ``(d+1, d+1)`` matrix ``[[L, t], [0, 1]]`` with ``L``
    invertible (judged at any scale: its unit columns span more than 1e-12) and everything
    finite; else ``ValueError``."""
    a = np.asarray(affine, dtype=np.float64)
    if a.shape != (d + 1, d + 1):
        raise ValueError(f"affine must be a ({d + 1}, {d + 1}) matrix for a {d}D volume, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("affine contains NaN or inf")
    if not np.array_equal(a[d], np.r_[np.zeros(d), 1.0]):
        raise ValueError(f"affine's last row must be (0, ..., 0, 1), got {a[d].tolist()}")
    lin = a[:d, :d]
    # Scale-free: the volume spanned by the columns made unit vectors (1 for orthogonal
    # columns, 0 for dependent ones), whatever the scales along the axes; each column
    # divided by its largest entry first, so that its norm cannot overflow.
    big = np.abs(lin).max(axis=0)
    unit = lin / np.where(big > 0, big, 1.0)
    unit = unit / np.where(big > 0, np.linalg.norm(unit, axis=0), 1.0)
    if abs(np.linalg.det(unit)) <= 1e-12:
        raise ValueError(f"affine is singular (its columns are linearly dependent, or "
                         f"nearly): {lin.tolist()}")
    return a


def mapped(mesh: DualMesh, affine: np.ndarray) -> DualMesh:
    """``mesh`` with every coordinate ``x`` replaced by ``L x + t`` (``affine`` checked by
    :func:`check_affine`).

    An affine map keeps simplices simplices and vertices inside them. A map that turns
    space over (``det L < 0``) would leave the corners negatively ordered and the surface
    facing inwards, so then the last two corners of every simplex are swapped (with their
    facets, as ``tessellate.orient`` does) and every ring is walked the other way round:
    the surface faces outwards, as :class:`DualMesh` promises.
    """
    d = mesh.dim
    lin, t = affine[:d, :d], affine[:d, d]
    fields = {k: getattr(mesh, k) for k in DualMesh.__dataclass_fields__}
    fields["simplices"] = np.asarray(mesh.simplices, np.float64) @ lin.T + t
    fields["positions"] = np.asarray(mesh.positions, np.float64) @ lin.T + t
    if np.linalg.det(lin) < 0 and mesh.n_vertices:
        fields.update(_turned_over(mesh, fields["simplices"]))
    return DualMesh(**fields)


def _turned_over(mesh: DualMesh, coords: np.ndarray) -> dict:
    """The fields that change when the last two corners of every simplex swap places and
    every ring is reversed (a closed ring keeps its first vertex).

    In the reversed ring a vertex's next one is its old predecessor, across its other
    active facet: in 3D the facet opposite the corner that is neither an end of the ring's
    edge nor the old ``ring_next``; in 2D the other of the two facets the curve crosses
    (a label map's junction keeps its entries' facets: a curve that started there now
    ends there, and the other way round).
    """
    d = mesh.dim
    swap = np.r_[np.arange(d - 1), d, d - 1]  # old corner c is new corner swap[c]
    offsets = np.asarray(mesh.ring_offsets, np.int64)
    size = np.diff(offsets)
    ring = np.repeat(np.arange(len(size)), size)
    start, n, at = offsets[ring], size[ring], np.arange(offsets[-1]) - offsets[ring]
    src = np.where(np.asarray(mesh.ring_closed)[ring], start + (n - at) % n,
                   start + n - 1 - at)  # the old entry that each new entry takes
    verts = np.asarray(mesh.ring_vertices)[src]
    old_next = np.asarray(mesh.ring_next, np.int64)[src]
    labels = np.asarray(mesh.labels)
    if d == 3:
        edge = np.asarray(mesh.ring_edge, np.int64)[src]
        nxt = swap[6 - edge[:, 0] - edge[:, 1] - old_next]
        edge = swap[edge]
    else:
        lab = labels[verts]
        crossed = lab[:, [1, 2, 0]] != lab[:, [2, 0, 1]]  # corner j: its facet has two labels
        # A junction's (three labels) entries keep their facet: a curve's start becomes
        # its end, across the same facet, and the other way round.
        three = crossed.all(axis=1)
        nxt = swap[np.where(three, old_next, crossed @ np.arange(3) - old_next)]
        edge = np.where(three[:, None], swap[np.asarray(mesh.ring_edge, np.int64)[src]],
                        np.stack([(nxt + 2) % 3, (nxt + 1) % 3], axis=1))
    return {"simplices": coords[:, swap], "labels": labels[:, swap],
            "densities": np.asarray(mesh.densities)[:, swap],
            "corners": np.asarray(mesh.corners)[:, swap],
            "neighbors": np.asarray(mesh.neighbors)[:, swap],
            "ring_vertices": verts.astype(np.int32), "ring_next": nxt.astype(np.int8),
            "ring_edge": edge.astype(np.int8)}
