"""prepare: what smoothing needs of a mesh, built once and reused by every smoothing call."""

from __future__ import annotations

import collections
import threading
import types
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._criteria.host import HostRings
from .._extraction.segment import as_native
from .._mesh import DualMesh
from .._util.x64 import x64_for
from . import cpu as _host
from .neighbours import colouring, padded_neighbors, reciprocal_counts, topology
from .projection import prepare as prepare_projection

#: Default margin: every barycentric coordinate stays >= 1e-3. With margin 0 relaxation
#: puts vertices exactly on facets, edges and corners of their simplex, and a vertex on a
#: corner puts that data point on the surface (282 of 20,606 on a CT surface).
MARGIN = 1e-3

#: How many prepared meshes :func:`prepare` keeps (least recently used goes first).
CACHE_SIZE = 4

#: The mesh's fields a preparation may read, whose identities key the cache: all but the
#: positions.
FIXED = tuple(f for f in DualMesh.__dataclass_fields__ if f != "positions")


def check_margin(margin, d: int) -> float:
    """``margin`` as a float, or a ValueError unless ``0 <= margin < 1/(d+1)``."""
    try:
        m = float(margin)
    except (TypeError, ValueError):
        raise ValueError(f"margin must be a number, got {margin!r}") from None
    if not 0.0 <= m < 1.0 / (d + 1):  # False for NaN too
        raise ValueError(f"margin must satisfy 0 <= margin < 1/(d+1) = {1 / (d + 1):.6g}, "
                         f"got {margin}")
    return m


def to_device(a):
    """``a`` as a JAX array: NumPy arrays by ``jax.device_put`` (``jnp.asarray`` compiles a
    copy for every new shape and dtype, a tenth of a second for a mesh's dozen arrays)."""
    return jax.device_put(a) if isinstance(a, np.ndarray) else jnp.asarray(a)


def _is_traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


class PreparedMesh:
    """A mesh with what smoothing needs of it at one margin, in one dtype: the exact
    projection into the shrunk simplices, the neighbour tables of each schedule, the
    colouring of the dual graph, the mesh's arrays on the device. Built by
    :func:`dmtjax.prepare`; :func:`dmtjax.relax` and :func:`dmtjax.optimize` accept it
    wherever they accept a mesh. Parts are built on first use and then kept.

    Attributes:
        mesh: the mesh (its positions are the start of a smoothing run).
        margin: the barycentric margin.
        dtype: the floating dtype smoothing runs in (that of ``mesh.positions``).
    """

    def __init__(self, mesh: DualMesh, margin: float, dtype, *, parts: dict | None = None,
                 lock=None, shared: bool = False, place=None, colour=None):
        self.mesh, self.margin, self.dtype = mesh, margin, jnp.dtype(dtype)
        # Set here only (nothing outside writes a preparation): the parts built so far
        # (given: shared with the cache's other views of the same arrays, or seeded by
        # the size classes), whether they are shared with other calls, and for
        # dmtjax.shard the map that puts every part on the devices and its colouring.
        self._parts: dict = {} if parts is None else parts
        self._lock = threading.RLock() if lock is None else lock
        self._shared, self._place, self._colour = shared, place, colour

    @property
    def shared(self) -> bool:
        """Whether the parts are shared with other calls (cached by :func:`prepare`)."""
        return self._shared

    @property
    def place(self):
        """Applied to every part as it is built (``dmtjax.shard``: onto the devices)."""
        return self._place

    @property
    def colour(self):
        """The colouring of the dual graph, if not ``neighbours.colouring``'s."""
        return self._colour

    def placed(self, place, colour) -> PreparedMesh:
        """This preparation's view whose parts go through ``place`` and whose Gauss-Seidel
        uses ``colour`` (``dmtjax.shard``'s layout), sharing its parts."""
        return PreparedMesh(self.mesh, self.margin, self.dtype, parts=self._parts,
                            lock=self._lock, shared=self._shared, place=place, colour=colour)

    def __repr__(self) -> str:
        return (f"PreparedMesh({self.mesh.n_vertices} vertices, d={self.mesh.dim}, "
                f"margin={self.margin}, {self.dtype.name})")

    def _part(self, key, build):
        with self._lock, x64_for(np.zeros(0, self.dtype)):
            if key in self._parts:
                return self._parts[key]
            part = build()
            # NumPy, or for the host: the placed parts derive from it
            host = key in ("host projection", "host")
            part = part if self.place is None or host else self.place(part)
            # Parts outlive the call (the cache shares them between calls): never a tracer,
            # which would be stale in the next trace. (A preparation with traced arrays
            # is never cached, see prepare; its parts live and die with it.)
            if not (self._shared and _is_traced(part)):
                self._parts[key] = part
            return part

    def device_mesh(self) -> DualMesh:
        """The mesh with its floating arrays as JAX arrays in ``dtype`` (others as JAX
        integer arrays)."""
        def conv(a):
            if isinstance(a, jax.Array) or _is_traced(a):
                return a.astype(self.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
            a = np.asarray(a)
            # A copy: on the CPU an alias would keep the mesh's own array alive, and
            # with it the cache entry (see prepare).
            return jax.device_put(np.array(a, self.dtype if a.dtype.kind == "f" else None))
        # The fixed arrays are kept; the positions are this mesh's own (the parts are
        # shared by meshes with other positions, traced ones among them).
        fixed = self._part("mesh", lambda: jax.tree.map(conv, eqx.tree_at(
            lambda m: m.positions, self.mesh, np.zeros((0, self.mesh.dim)))))
        return eqx.tree_at(lambda m: m.positions, fixed, conv(self.mesh.positions))

    def _host_projection(self):
        """The projection's data in NumPy (see :func:`dmtjax._smoothing.projection.prepare`)."""
        return self._part("host projection", lambda: prepare_projection(
            self.mesh.simplices if _is_traced(self.mesh.simplices)
            else np.asarray(self.mesh.simplices), self.margin, self.dtype))

    def projection(self):
        """The exact projection into the simplices shrunk by ``margin``, on the device."""
        return self._part("projection", lambda: jax.tree.map(to_device,
                                                             self._host_projection()))

    def tables(self, schedule: str, projection: str = "exact") -> dict:
        """The fixed arrays of one relaxation step (see ``neighbours.topology``),
        on the device."""
        def build():
            exact = projection == "exact"
            topo = topology(self.mesh, schedule, projection, self.margin, self.dtype,
                            self._host_projection() if exact else None, self.colour)
            if exact and schedule == "jacobi":  # the whole projection: the device copy
                topo["prepared"] = self.projection()
            return jax.tree.map(to_device, topo)
        return self._part(("tables", schedule, projection), build)

    def host(self) -> _host.Tables | None:
        """This mesh's tables for the CPU pass of :mod:`dmtjax._smoothing.cpu` (relaxation and
        records compiled with numba), or None where that pass does not apply."""
        def build():
            proj = self._host_projection()
            if not _host.eligible(self.mesh, proj) or self.place is not None:
                return None
            nb, cnt = padded_neighbors(self.mesh)
            inv_cnt = reciprocal_counts(cnt, self.dtype)
            # Only the neighbours, not the mesh: the cache lets a preparation go with its
            # mesh, which its parts must then not keep alive.
            m = self.mesh
            graph, colour = types.SimpleNamespace(neighbors=m.neighbors), self.colour
            rings = (m.ring_offsets, m.ring_vertices, m.ring_closed, m.n_vertices)
            return _host.Tables(nb, inv_cnt, proj,
                                lambda: colouring(graph) if colour is None else colour,
                                lambda: HostRings(*rings), _host.mean_edge(proj))
        return self._part("host", build)

    def extent(self) -> float:
        """The largest absolute coordinate of the simplices' corners: the magnitude at
        which positions are rounded (the floor of the stationarity residual, see
        :func:`dmtjax._smoothing.optimize.default_tol`)."""
        def build():
            s = self.mesh.simplices
            return float(np.abs(np.asarray(s)).max()) if len(s) else 0.0
        return self._part("extent", build)

    def scale(self) -> float:
        """The mean edge length of the simplices (the unit of the stationarity residual)."""
        def build():
            s = self.mesh.simplices
            s = jax.lax.stop_gradient(s) if _is_traced(s) else s
            if len(s) == 0:
                return 1.0
            try:
                s = np.asarray(s)
            except jax.errors.TracerArrayConversionError:  # under jit: a traced scale
                e = s[:, 1:] - s[:, :1]
                return jnp.mean(jnp.sqrt(jnp.sum(e * e, axis=-1)))
            e = s[:, 1:] - s[:, :1]
            return float(np.mean(np.sqrt(np.einsum("nkd,nkd->nk", e, e))))
        return self._part("scale", build)


_cache: collections.OrderedDict = collections.OrderedDict()
# Re-entrant: a garbage collection inside prepare can run _forget in the same thread.
_cache_lock = threading.RLock()


def prepare(mesh: DualMesh | PreparedMesh, margin: float = MARGIN) -> PreparedMesh:
    """What smoothing needs of ``mesh`` at ``margin``, built once and reused.

    :func:`dmtjax.relax` and :func:`dmtjax.optimize` call this themselves, so a second
    smoothing call on the same mesh (or on a mesh that shares its arrays, such as a
    result's ``.mesh`` or ``mesh.with_positions(x)``) pays no preparation: the last
    ``CACHE_SIZE`` (4) prepared meshes are kept while their meshes live, keyed by the
    identity of every array of the mesh but its positions (so a mesh with other
    densities, labels or simplices, such as one from ``eqx.tree_at``, is prepared
    afresh), the margin and the dtype of the positions. Call it
    yourself to hold a preparation beyond that, or to pay for it at a time of your choice.
    Meshes with traced floating arrays (under ``jax.grad`` with respect to the input points
    or densities) are prepared afresh every time, and no traced value enters the cache;
    traced index arrays (a mesh passed into ``jax.jit``) are refused with a ValueError.

    Args:
        mesh: a :class:`DualMesh` (or a ``PreparedMesh``, returned as it is if its margin
            is ``margin``).
        margin: every barycentric coordinate stays ``>= margin``; ``0 <= margin < 1/(d+1)``.

    Returns:
        a :class:`PreparedMesh`.
    """
    if isinstance(mesh, PreparedMesh):
        if check_margin(margin, mesh.mesh.dim) == mesh.margin:
            return mesh
        mesh = mesh.mesh
    if not isinstance(mesh, DualMesh):
        raise ValueError(f"expected a DualMesh or PreparedMesh, got {type(mesh).__name__}")
    margin = check_margin(margin, mesh.dim)
    mesh = _native(mesh)
    dtype = np.dtype(getattr(mesh.positions, "dtype", None) or np.asarray(mesh.positions).dtype)
    if dtype.kind != "f":
        dtype = np.dtype(np.float64)
    elif dtype.itemsize < 4:  # float16 (NumPy arrays are float32 by now) and bfloat16
        dtype = np.dtype(np.float32)
    # Every array the preparation reads: all but the positions (each run's own start).
    fixed = tuple(getattr(mesh, f) for f in FIXED)
    traced = [f for f, a in zip(FIXED, fixed) if _is_traced(a)
              and not jnp.issubdtype(a.dtype, jnp.inexact)]
    if traced:
        raise ValueError(f"the mesh's {', '.join(traced)} are traced (a mesh passed into "
                         "jax.jit or jax.vmap): its topology must be concrete, so close over "
                         "the mesh and pass only positions, points or densities "
                         "(mesh.with_positions, mesh.with_points)")
    if _is_traced(fixed):
        return PreparedMesh(mesh, margin, dtype)
    try:
        refs = [weakref.ref(a) for a in fixed]
    except TypeError:  # not arrays (lists, numbers): prepared afresh, not cached
        return PreparedMesh(mesh, margin, dtype)
    key = (tuple(id(a) for a in fixed), margin, dtype.name)
    with _cache_lock:
        hit = _cache.get(key)
        # The arrays must still be the ones the key names (ids are reused after a free).
        if hit is not None and all(ref() is a for ref, a in zip(hit[0], fixed)):
            _cache.move_to_end(key)
            # Shared parts; this mesh's positions.
            return PreparedMesh(mesh, margin, dtype, parts=hit[1], lock=hit[2], shared=True)
        prepared = PreparedMesh(mesh, margin, dtype, shared=True)
        # Weak references: an entry goes when its mesh's arrays do (or when four newer
        # ones came), so the cache never keeps a mesh alive.
        _cache[key] = (refs, prepared._parts, prepared._lock)
        weakref.finalize(mesh.simplices, _forget, key)
        while len(_cache) > CACHE_SIZE:
            _cache.popitem(last=False)
        return prepared


def _native(mesh: DualMesh) -> DualMesh:
    """``mesh`` with its NumPy arrays in native byte order and float16 ones as float32
    (:func:`dmtjax._extraction.segment.as_native`); ``mesh`` itself when they all are."""
    new = {f: as_native(a) for f in mesh.__dataclass_fields__
           if isinstance(a := getattr(mesh, f), np.ndarray)}
    new = {f: a for f, a in new.items() if a is not getattr(mesh, f)}
    if not new:
        return mesh
    return eqx.tree_at(lambda m: [getattr(m, f) for f in new], mesh, list(new.values()))


def _forget(key) -> None:
    with _cache_lock:
        _cache.pop(key, None)
