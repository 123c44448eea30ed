"""shard: a mesh laid out across devices, vertices in spatially coherent blocks.

The partition is a block split of the Morton (Z-order) curve through the vertices'
simplex centroids: device ``k`` of ``D`` holds the ``k``-th of ``D`` equal runs of that
order, so a device's vertices form a compact region of space and only edges near the
region's boundary cross devices (``experiments/bench_shard.py`` measures how many).

Smoothing a sharded mesh runs the one-device spine (:func:`dmtjax._smoothing.optimize.run`) on an
*internal* copy of the mesh: the vertices renumbered in that order, padded with
``pad`` isolated vertices to a multiple of ``D`` rows, every per-vertex array (and every
table the solvers build from them) laid out with ``NamedSharding`` over a 1-D device mesh
on the vertex axis. XLA's SPMD partitioner turns the compiled loop into one program per
device and inserts the communication that the neighbour gathers need, an all-gather of
the positions, except for Jacobi relaxation: :class:`HaloJacobi` runs its step in
``shard_map`` and exchanges only each device's boundary rows. Positions go into
that order on the way in and back to the user's order on the way out, so the user sees
vertex ``i`` at row ``i`` throughout.

Padding vertices have no neighbours, no edges and no rings, a simplex whose corners are
all outside (a copy of the last real vertex's simplex) and ``simplex_ids == -1``: the
padding contract of the size classes (:func:`dmtjax._smoothing.buckets.on_real_rows`), so
they do not move, the library's criteria leave them out, and any other criterion sees
the real rows only.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from .._mesh import DualMesh
from .._util.x64 import x64_for
from .buckets import on_real_rows, padded_rows
from .neighbours import move, padded_neighbors
from .projection import Split
from .solvers import AbstractSolver, Relax
from .solvers.relax import _RelaxState

AXIS = "vertices"


def morton_order(points: np.ndarray) -> np.ndarray:
    """The permutation that sorts ``(n, d)`` points along the Morton (Z-order) curve of
    their bounding box (``21`` bits per axis in 3D, ``31`` in 2D), ties in input order."""
    n, d = points.shape
    if n == 0:
        return np.zeros(0, np.int64)
    bits = 63 // d
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.where(hi > lo, hi - lo, 1) * (2**bits - 1)).astype(np.uint64)
    code = np.zeros(n, np.uint64)
    for b in range(bits):  # bit b of axis a goes to bit d*b + a of the code
        for a in range(d):
            code |= ((q[:, a] >> np.uint64(b)) & np.uint64(1)) << np.uint64(d * b + a)
    return np.argsort(code, kind="stable")


class Layout:
    """How a sharded mesh lies on its devices (compared and hashed by identity).

    Attributes:
        devices: the 1-D ``jax.sharding.Mesh`` (axis ``"vertices"``).
        order: ``(n,)`` internal row -> user vertex index (the Morton order).
        inverse: ``(n,)`` user vertex index -> internal row.
        pad: the number of padding rows after the ``n`` real ones.
        internal: the mesh in internal order, padded (NumPy arrays: the prepared problem
            built from it puts its own arrays on the devices).
        fixed: the user-order arrays it was built from, every field but the positions: a
            mesh with any other array (densities, labels, moved simplices) is not laid out
            here.
    """

    def __init__(self, devices, order, pad, fixed: dict):
        self.devices, self.order, self.pad = devices, order, pad
        self.fixed = fixed
        self.internal = None
        self.inverse = np.empty_like(order)
        self.inverse[order] = np.arange(len(order))
        self.rows = NamedSharding(devices, P(AXIS))
        self.replicated = NamedSharding(devices, P())

    def lays_out(self, mesh: DualMesh) -> bool:
        """Whether ``mesh`` holds the very arrays (but the positions) this layout is of."""
        return all(getattr(mesh, f) is a for f, a in self.fixed.items())

    def __repr__(self) -> str:
        return (f"Layout({len(self.order)} vertices + {self.pad} padding rows on "
                f"{self.n_devices} devices)")

    @property
    def n_devices(self) -> int:
        return int(self.devices.size)

    def sharding(self, shape) -> NamedSharding:
        """Rows split over the devices when their count divides evenly, else replicated."""
        if len(shape) and shape[0] and shape[0] % self.n_devices == 0:
            return self.rows
        return self.replicated

    def place(self, tree):
        """Every JAX array of ``tree`` laid out by :meth:`sharding` (traced ones
        constrained to it)."""
        def put(a):
            if isinstance(a, jax.core.Tracer):
                return jax.lax.with_sharding_constraint(a, self.sharding(a.shape))
            if isinstance(a, jax.Array) and a.sharding == self.sharding(a.shape):
                return a
            if isinstance(a, (jax.Array, np.ndarray)):
                # From the host: with several processes a sharding spans devices this
                # process cannot address, and only host data can be put there. A copy:
                # on the CPU np.asarray is a view that would keep the buffer alive.
                single = isinstance(a, jax.Array) and len(a.sharding.device_set) == 1
                return jax.device_put(np.array(a) if single else a, self.sharding(a.shape))
            return a
        return jax.tree.map(put, tree)

    def colour(self, mesh: DualMesh) -> np.ndarray:
        """The colouring of the one-device run (of ``mesh``, in user order), in internal
        order; padding rows colour 0. Within a class the order of updates does not
        matter, so Gauss-Seidel then gives the one-device answer."""
        if getattr(self, "_colour", None) is None:
            from .neighbours import colouring

            self._colour = np.r_[colouring(mesh)[self.order], np.zeros(self.pad, np.int64)]
        return self._colour

    def halo(self, nb: np.ndarray):
        """The explicit halo exchange of a neighbour table ``nb`` (internal order, ``N``
        for none), built once: ``send`` ``(D, D, H)``, per device ``j`` and destination
        ``k`` the local rows of ``j`` that ``k`` reads (padded with 0), and ``local``
        ``(N, d+1)``, the table in each device's local indices into ``[own rows;
        received (D * H, from device j at j * H); zero row]``; both on the devices."""
        if getattr(self, "_halo", None) is None:
            d, rows = self.n_devices, nb.shape[0] // self.n_devices
            me = np.arange(nb.shape[0])[:, None] // rows
            src = np.minimum(nb, nb.shape[0] - 1) // rows
            far = (nb < nb.shape[0]) & (src != me)
            local = np.where(nb < nb.shape[0], nb - me * rows, 0)
            need = {}
            for k in range(d):
                blk = slice(k * rows, (k + 1) * rows)
                for j in range(d):
                    hit = far[blk] & (src[blk] == j)
                    need[j, k] = rows_jk = np.unique(nb[blk][hit])
                    local[blk][hit] = np.searchsorted(rows_jk, nb[blk][hit])  # then + base
            h = max(1, max(len(v) for v in need.values()))
            send = np.zeros((d, d, h), np.int32)
            for (j, k), rows_jk in need.items():
                send[j, k, :len(rows_jk)] = rows_jk - j * rows
            local = np.where(far, rows + src * h + local, local)
            local = np.where(nb < nb.shape[0], local, rows + d * h).astype(np.int32)
            self._halo = self.place(send), self.place(local)
        return self._halo

    def owner(self) -> np.ndarray:
        """``(n,)`` the device (0 to D-1) that holds each user vertex."""
        rows = (len(self.order) + self.pad) // self.n_devices
        return self.inverse // rows

    def to_internal(self, x):
        """User-order ``(n, d)`` positions -> internal order, padded, on the devices."""
        xi = jnp.asarray(x)[jnp.asarray(self.order)]
        fill = jnp.asarray(self.internal.positions[len(self.order):], xi.dtype)
        return self.place(jnp.concatenate([xi, fill]))

    def to_user(self, x):
        """Internal ``(n + pad, d)`` positions -> user order ``(n, d)``."""
        return self.place(x[jnp.asarray(self.inverse)])


class ShardedMesh(DualMesh):
    """A :class:`DualMesh` laid out across devices by :func:`dmtjax.shard`: the same
    vertices in the same order, plus its :class:`Layout`. Smoothing it runs on the
    layout's devices and returns a ``ShardedMesh``."""

    layout: Layout = eqx.field(static=True)


def _internal(mesh: DualMesh, order: np.ndarray, pad: int) -> DualMesh:
    """``mesh`` renumbered so that internal row ``r`` is vertex ``order[r]``, with ``pad``
    isolated, all-outside vertices appended (NumPy arrays)."""
    n = len(order)
    inverse = np.empty(n, np.int64)
    inverse[order] = np.arange(n)

    def rows(a, fill=None):
        return padded_rows(np.asarray(a)[order], n + pad, fill)

    nb = np.asarray(mesh.neighbors)
    nb = np.where(nb >= 0, inverse[np.maximum(nb, 0)], -1).astype(nb.dtype)
    edges = np.sort(inverse[np.asarray(mesh.edges)], axis=1).astype(np.asarray(mesh.edges).dtype)
    edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))] if len(edges) else edges
    simplices = rows(mesh.simplices)
    positions = np.asarray(mesh.positions)
    positions = np.concatenate([positions[order], simplices[n:].mean(axis=1)
                                .astype(positions.dtype)])
    labels = rows(mesh.labels)
    labels[n:] = 0
    densities = rows(mesh.densities)
    densities[n:] = 0
    return DualMesh(
        positions=positions, simplices=simplices,
        neighbors=np.concatenate([nb[order], np.full((pad, nb.shape[1]), -1, nb.dtype)]),
        edges=edges, labels=labels, densities=densities, corners=rows(mesh.corners, -1),
        simplex_ids=rows(mesh.simplex_ids, -1), ring_offsets=np.asarray(mesh.ring_offsets),
        ring_vertices=inverse[np.asarray(mesh.ring_vertices)].astype(
            np.asarray(mesh.ring_vertices).dtype),
        ring_next=np.asarray(mesh.ring_next), ring_edge=np.asarray(mesh.ring_edge),
        ring_closed=np.asarray(mesh.ring_closed))


def shard(mesh: DualMesh, devices=None) -> ShardedMesh:
    """``mesh`` laid out across ``devices``, for smoothing on all of them at once.

    The vertices are split into ``D = len(devices)`` blocks of equal size along the
    Morton curve through their simplices' centroids (spatially coherent: few dual edges
    cross blocks). :func:`dmtjax.relax` and :func:`dmtjax.optimize` given the result run
    on the devices, with every per-vertex array of the problem split by rows
    (``NamedSharding`` over a 1-D device mesh, axis ``"vertices"``), and give the same
    positions as on one device up to the summation order of reductions.

    The order the user sees does not change: ``shard(mesh).positions[i]``, and
    ``relax(shard(mesh), k).mesh.positions[i]``, are vertex ``i``. The renumbering and
    the padding of the vertex count to a multiple of ``D`` are internal (see
    ``ShardedMesh.layout``). User-order positions are split by rows when ``D`` divides
    the vertex count, else replicated on the devices; the mesh's other user-order arrays
    stay as they are (on the host for an extracted mesh).

    Args:
        mesh: a :class:`DualMesh` (or a ``ShardedMesh``, laid out afresh).
        devices: the devices, default ``jax.devices()`` (every device of every process
            after ``jax.distributed.initialize``).

    Returns:
        a :class:`ShardedMesh`. A mesh derived from it by ``with_positions`` stays
        sharded; after ``with_points`` (moved simplices) smoothing falls back to the
        one-device layout.
    """
    if not isinstance(mesh, DualMesh):
        raise ValueError(f"expected a DualMesh, got {type(mesh).__name__}")
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    base = DualMesh(**{f: getattr(mesh, f) for f in DualMesh.__dataclass_fields__})
    n = base.n_vertices
    order = morton_order(np.asarray(base.simplices).mean(axis=1)) if n else np.zeros(0, int)
    pad = -n % len(devices) if n else len(devices)
    devmesh = jax.sharding.Mesh(np.array(devices), (AXIS,))
    with x64_for(base.positions):
        fixed = {f: getattr(base, f) for f in DualMesh.__dataclass_fields__ if f != "positions"}
        layout = Layout(devmesh, order, pad, fixed)
        layout.internal = _internal(base, order, pad) if n else base
        positions = jax.device_put(base.positions, layout.sharding(np.shape(base.positions)))
    fields = {f: getattr(base, f) for f in DualMesh.__dataclass_fields__}
    return ShardedMesh(**{**fields, "positions": positions}, layout=layout)


class HaloJacobi(AbstractSolver):
    """:class:`dmtjax.solvers.Relax` with the Jacobi schedule on a sharded layout, its
    neighbour gather in ``shard_map``: each step, one ``all_to_all`` brings every device
    the rows of others that its vertices read (the halo), instead of the all-gather of
    every position that XLA's SPMD partitioner inserts (orders of magnitude less traffic;
    ``experiments/bench_shard.py`` reads both from the compiled programs). The same
    arithmetic in the same order as on one device."""

    relaxation: float = eqx.field(static=True)
    projection: str = eqx.field(static=True)
    devices: Any = eqx.field(static=True)  # the layout's jax.sharding.Mesh
    send: Any  # (D, D, H) from Layout.halo
    local: Any  # (N, d+1) from Layout.halo

    def tables(self):
        return (("jacobi", self.projection),)

    def init(self, problem, x0):
        return _RelaxState(x0, jnp.asarray(self.relaxation, x0.dtype))

    def step(self, problem, state):
        topo = problem.tables["jacobi", self.projection]
        proj = topo["prepared"] if self.projection == "exact" else topo["simplices"]

        def local(x, send, nb, inv_cnt, has, proj):
            recv = jax.lax.all_to_all(x[send[0]], AXIS, 0, 0, tiled=True)
            full = jnp.concatenate([x, recv.reshape(-1, x.shape[1]), jnp.zeros_like(x[:1])])
            key = "prepared" if self.projection == "exact" else "simplices"
            return move(x, full, {"nb": nb, "inv_cnt": inv_cnt, "has": has, key: proj},
                        self.projection, self.relaxation)

        x = jax.shard_map(local, mesh=self.devices, in_specs=P(AXIS), out_specs=P(AXIS))(
            state.x, self.send, self.local, topo["inv_cnt"], topo["has"], proj)
        return _RelaxState(x, state.step_size)


def _halo_solver(solver, layout: Layout, prep):
    """``solver`` as a :class:`HaloJacobi` where that applies: Jacobi relaxation on
    several devices, with projection data that are row by row (not a
    :class:`dmtjax._smoothing.projection.Split`, whose parts index rows globally)."""
    if not (isinstance(solver, Relax) and solver.schedule == "jacobi"
            and layout.n_devices > 1):
        return solver
    topo = prep.tables("jacobi", solver.projection)
    if solver.projection == "exact" and isinstance(topo["prepared"], Split):
        return solver
    send, local = layout.halo(padded_neighbors(layout.internal)[0])  # topo["nb"], on the host
    return HaloJacobi(float(solver.relaxation), solver.projection, layout.devices, send,
                      local)


def run_sharded(mesh: ShardedMesh, job, run):
    """``run(prepared, job)`` (the spine, see :func:`dmtjax._smoothing.optimize.run`) on the
    layout's internal mesh from ``mesh``'s positions, the criteria on its real rows,
    Jacobi relaxation by :class:`HaloJacobi`; the result back in ``mesh``'s order."""
    from .loop import Result
    from .problem import prepare

    layout = mesh.layout
    if mesh.n_vertices == 0 or not layout.lays_out(mesh):
        return run(DualMesh(**{f: getattr(mesh, f) for f in DualMesh.__dataclass_fields__}),
                   job)
    if layout.pad:
        n = mesh.n_vertices
        job = job.replace(fn=on_real_rows(job.fn, n),
                          terms=tuple((name, on_real_rows(f, n)) for name, f in job.terms))
    with x64_for(mesh.positions):
        inner = layout.internal.with_positions(layout.to_internal(mesh.positions))
        # Every table built for it goes onto the devices; Gauss-Seidel in the one-device
        # class order.
        prep = prepare(inner, job.margin).placed(layout.place, layout.colour(mesh))
        res = run(prep, job.replace(solver=_halo_solver(job.solver, layout, prep)))
        x = layout.to_user(res.mesh.positions)
    return Result(mesh.with_positions(x), res.history, res.steps, res.stop, res.backend)
