"""The dual mesh: fixed index arrays (a JAX pytree) plus the variable vertex positions."""

from __future__ import annotations

import equinox as eqx
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Shaped

from ._verification.surface import surface as _surface


class DualMesh(eqx.Module):
    """The Dual Marching Tetrahedra mesh of a segmented tessellation.

    One vertex per *active* simplex (a triangle in 2D, a tetrahedron in 3D, with at least
    one inside and one outside corner; in a label map's mesh, :func:`dmtjax.extract_labels`,
    with corners of two labels or more). Everything except ``positions`` is fixed topology
    and geometry of the tessellation; ``positions`` are the variables that smoothing moves.
    All arrays are NumPy arrays as built by :func:`dmtjax.extract`; ``positions`` may be a
    JAX array after smoothing. Write ``n`` vertices, dimension ``d`` (2 or 3).

    Conventions:

    - Corners of every simplex are ordered positively: ``det(c1 - c0, ..., cd - c0) > 0``.
    - Facet ``j`` of a simplex is the facet opposite its corner ``j``.
    - Labels: 1 inside, 0 outside (unknown points take no part in the tessellation); a
      label map's labels are its own, and of an edge's two labels the larger plays
      inside, the smaller outside, in everything below.
    - *Polygons* are stored as rings in CSR form: ring ``p`` is
      ``ring_vertices[ring_offsets[p]:ring_offsets[p + 1]]``. In 3D there is one ring per
      active edge of the tessellation (an edge with an inside and an outside endpoint): the
      active tetrahedra around that edge, in cyclic order, counter-clockwise seen from the
      outside endpoint, so that polygon normals point from inside to outside. In 2D a ring
      is one connected curve, travelled with the inside region on its left (closed curves
      around an inside region run counter-clockwise). ``ring_next[k]`` is the corner of
      vertex ``ring_vertices[k]`` whose opposite facet is shared with the next vertex of
      its ring (``neighbors[v, ring_next[k]]`` is that vertex, or -1 at the end of an open
      ring). ``ring_edge[k]`` holds the corners (inside, outside) of that vertex's
      simplex that are the endpoints of the ring's active edge (2D: of the edge it leaves
      by). In 2D a label map's curve also ends at a *junction* (a triangle with three
      labels), open there: its ``ring_next`` is then the corner of the facet it came in
      by, and ``ring_edge`` that facet's ends.
    - A ring is *closed* when its last vertex connects back to its first; an open ring ends
      where the surface reaches the boundary of the tessellation (the convex hull of
      scattered points, or the edge of an unpadded volume).

    Fields:
        positions: ``(n, d)`` vertex positions; at extraction, the simplex centroids.
        simplices: ``(n, d+1, d)`` corner coordinates of each vertex's own simplex.
        neighbors: ``(n, d+1)`` int32, the vertex across facet ``j`` when that facet is
            active (has both labels), else -1.
        edges: ``(m, 2)`` int32 dual edges ``(i, j)`` with ``i < j``, one per active facet
            shared by two active simplices; sorted.
        labels: ``(n, d+1)`` int8 corner labels.
        densities: ``(n, d+1)`` corner densities (padding gets a value labelled outside).
        corners: ``(n, d+1)`` int64 input-point index of each corner (for volumes the flat
            C-order index into the input array; -1 for padding).
        simplex_ids: ``(n,)`` int64 index of each vertex's simplex in the tessellation;
            ``-1`` marks a padding vertex of an internal copy (size classes,
            :mod:`dmtjax._smoothing.buckets`; device blocks, :func:`dmtjax.shard`), which every
            criterion leaves out.
        ring_offsets, ring_vertices, ring_next, ring_edge, ring_closed: the rings above.
    """

    positions: Float[Array, "n d"]
    simplices: Float[Array, "n d+1 d"]
    neighbors: Int[Array, "n d+1"]
    edges: Int[Array, "m 2"]
    labels: Shaped[Array, "n d+1"]
    densities: Float[Array, "n d+1"]
    corners: Int[Array, "n d+1"]
    simplex_ids: Int[Array, " n"]
    ring_offsets: Int[Array, " p+1"]
    ring_vertices: Int[Array, " k"]
    ring_next: Int[Array, " k"]
    ring_edge: Int[Array, "k 2"]
    ring_closed: Bool[Array, " p"]

    @property
    def dim(self) -> int:
        """Spatial dimension d (2 or 3)."""
        return int(self.simplices.shape[-1])

    @property
    def n_vertices(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_rings(self) -> int:
        return int(self.ring_offsets.shape[0] - 1)

    @property
    def ring_labels(self) -> np.ndarray:
        """``(n_rings, 2)``: each ring's labels (inside, outside), the labels of its active
        edge's ends (2D: of an edge its curve crosses): the larger first, and the polygon
        faces from the first to the second (a binary mesh's: ``(1, 0)``)."""
        first = np.asarray(self.ring_offsets)[:-1]
        v = np.asarray(self.ring_vertices)[first].astype(np.int64)
        edge = np.asarray(self.ring_edge)[first].astype(np.int64)
        return np.asarray(self.labels)[v[:, None], edge]

    def rings(self) -> list[np.ndarray]:
        """Each ring's vertex indices, in order (without repeating the first)."""
        offsets = np.asarray(self.ring_offsets)
        verts = np.asarray(self.ring_vertices)
        return [verts[a:b] for a, b in zip(offsets[:-1], offsets[1:])]

    def with_positions(self, x: Float[Array, "n d"]) -> DualMesh:
        """The same mesh with other vertex positions (not checked to lie in the simplices)."""
        if tuple(np.shape(x)) != tuple(np.shape(self.positions)):
            raise ValueError(
                f"positions must have shape {tuple(np.shape(self.positions))}, got {np.shape(x)}"
            )
        return eqx.tree_at(lambda m: m.positions, self, x)

    def with_points(self, points: Float[Array, "N d"], densities=None) -> DualMesh:
        """The same topology on moved input points: ``simplices = points[corners]`` and the
        positions at the new centroids (``densities[corners]`` too when given).

        Differentiable: use it to take gradients with respect to the input points. The
        padding corners of a volume (``extract_volume`` with ``pad=True``, ``corners``
        -1) are no input points: they stay where they are, with their density, fixed
        (not variables: nothing flows to them, and the gradient with respect to
        ``points`` has the real corners' part only).

        Raises:
            ValueError: ``points`` (``densities``) not of shape ``(N, d)`` (``(N,)``) with
                every corner index below ``N``.
        """
        import jax.numpy as jnp

        corners = np.asarray(self.corners)
        padding = corners < 0
        # JAX clamps out-of-range indices: too few points would give a wrong mesh silently.
        need = int(corners.max(initial=-1)) + 1
        if np.ndim(points) != 2 or np.shape(points)[0] < need or np.shape(points)[1] != self.dim:
            raise ValueError(f"points must have shape (N, {self.dim}) with N >= {need} (the "
                             f"mesh's corners index them), got {np.shape(points)}")
        if densities is not None and (np.ndim(densities) != 1 or len(densities) < need):
            raise ValueError(f"densities must have shape (N,) with N >= {need}, got "
                             f"{np.shape(densities)}")
        index = np.where(padding, 0, corners)

        def gather(values, kept):  # values[corners], the padding corners' ``kept``
            got = jnp.asarray(values)[index]
            if not padding.any():
                return got
            mask = padding.reshape(padding.shape + (1,) * (got.ndim - padding.ndim))
            return jnp.where(mask, jnp.asarray(kept, got.dtype), got)

        s = gather(points, self.simplices)
        new = eqx.tree_at(lambda m: (m.simplices, m.positions), self, (s, s.mean(axis=1)))
        if densities is not None:
            new = eqx.tree_at(lambda m: m.densities, new, gather(densities, self.densities))
        return new

    def polylines(self) -> list[np.ndarray]:
        """2D only: the curves as ordered vertex indices into ``positions``.

        A closed curve repeats its first index at the end. Curves run with the inside region
        on their left (counter-clockwise around an inside region).
        """
        if self.dim != 2:
            raise ValueError("polylines() is for 2D meshes; use surface() in 3D")
        closed = np.asarray(self.ring_closed)
        return [np.append(r, r[0]) if c else r for r, c in zip(self.rings(), closed)]

    def surface(self, kind: str = "conforming", *, labels: int | None = None,
                face_labels: bool = False):
        """Triangles (3D) or segments (2D) drawn on the dual complex (with ``labels``, one
        label's closed surface); see :func:`dmtjax.surface`."""
        return _surface(self, kind=kind, labels=labels, face_labels=face_labels)

    def write(self, path, kind: str = "conforming", *, attributes: bool = False,
              labels=None) -> None:
        """Write the surface to a file; see :func:`dmtjax.io.write_mesh`."""
        from .io import write_mesh  # io reads meshes too (it imports this module)

        write_mesh(self, path, kind=kind, attributes=attributes, labels=labels)
