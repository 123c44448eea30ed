"""``area``, ``bending``, ``vector``, ``laplacian`` and ``energy`` of a mesh, and ``angle`` of
a 2D one, value and gradient, on the CPU compiled with numba: the criteria of the CPU
backend's FISTA and PGD passes (:class:`dmtjax._smoothing.cpu.Accelerated`,
:class:`dmtjax._smoothing.cpu.Descent`). In 2D ``area`` and ``bending`` are the curve's
length and turning angles (:data:`PLANAR`), over each vertex's two edges, and a 2D
mesh's positions have a third coordinate 0, which every kernel keeps.

Why a second implementation. In JAX's loop on the CPU a step of FISTA on these criteria
took 5-20 relaxation steps: every gather, sorted segment sum and scatter is a pass of its
own over memory (about 1 ms each over 750k ring slots), and the gradients have ten to
twenty of them. Here the rings come in chunks of one length (:class:`HostRings`), and
each inner loop runs across a chunk's rings, a ring a lane, so that LLVM vectorises it
(one ring at a time, the same arithmetic ran scalar, several times slower); the vertex
criteria run the same way across blocks of rows. A chunk's slots are read once per
pass into buffers that stay in cache, and the slots' parts of the gradient are gathered
per vertex (``HostRings.slots``): one pass for ``energy``, two for ``area``, ``vector``
and ``laplacian``, three for ``bending`` (the normals; the jumps between them; per
vertex the gradient through the areas of its closed rings, ``(x_after - x_before) x g /
2`` a slot, which needs no ring centre). The formulas are those of
:mod:`dmtjax._criteria.terms` (``_fan``, ``_fan_gradient``, ``_ring_normals``,
``_bending_3d``, ``_vector_jvp``, ``_laplacian_jvp``, ``_energy_jvp``), in the same
operations per slot, computed in the positions' dtype; sums are taken in float64, over
fixed ranges of rings or rows
(:func:`dmtjax._util.threads.pieces`), so the value is the same on every thread count.
They agree with JAX's to rounding (tested against ``jax.grad`` of the plain formulas
and central differences).

Conventions: positions ``x`` have ``n + 1`` rows (the host pass' layout, the last row
unused); lane buffers are ``(3, slots, lanes)`` or ``(3, lanes)``, a coordinate a plane.
"""

from __future__ import annotations

import threading

import numba
import numpy as np

from .. import criteria
from .._util import threads
from .._util.threads import in_turn, pieces

#: The rings of a chunk at most: the ring kernels' inner loops run across a chunk's rings
#: (a ring a lane) so that LLVM vectorises them, and a chunk's buffers (a few arrays of
#: ``3 x slots x LANES``) stay in the core's cache. Fewer where ``threads.ROWS`` is smaller.
LANES = 256


class HostRings:
    """The ring tables of a mesh (``offsets`` ``(p + 1,)``, ``verts`` ``(k,)``, ``closed``
    ``(p,)``, ``n`` vertices) in the kernels' layout.

    Layout: the rings in chunks of at most :data:`LANES` rings of one length and
    closedness, in order of length, closedness and ring; chunk ``c`` holds the ring
    positions ``chunk_ring[c]:chunk_ring[c + 1]`` (``order``: the mesh's ring at each) and
    their slots, slot ``j`` of its ``i``-th ring at ``chunk_slot[c] + j * w + i`` (``w`` its
    rings; ``verts``: the vertex at each slot, ``perm``: the mesh's slot). Built on first
    use: ``count`` (each chunk's ring length in the positions' dtype: the fan centre's
    divisor), ``slots`` ``(n, s)`` (each vertex's slots, ``-1`` for none; a vertex lies in
    the rings of its tetrahedron's active edges, at most four), ``turns`` (the same for
    the gradient through closed rings' areas), ``partner`` ``(k,)`` (the
    ring position of the other ring of the dual edge from a slot to the next, or -1: as
    ``terms._partners``)."""

    def __init__(self, offsets, verts, closed, n: int):
        offsets = np.asarray(offsets, np.int64)
        closed = np.asarray(closed, np.bool_)
        length = np.diff(offsets)
        self.order = np.lexsort((closed, length))
        self.lanes = max(1, min(LANES, threads.ROWS))
        m, shut = length[self.order], closed[self.order]
        group = np.r_[True, (m[1:] != m[:-1]) | (shut[1:] != shut[:-1])]
        rank = np.arange(len(m)) - np.flatnonzero(group)[np.cumsum(group) - 1]
        first = np.flatnonzero(group | (rank % self.lanes == 0))
        self.chunk_ring = np.r_[first, len(m)].astype(np.int64)
        self.chunk_m = m[first].astype(np.int64)
        self.chunk_closed = shut[first]
        width = np.diff(self.chunk_ring)
        self.chunk_slot = np.r_[0, np.cumsum(width * self.chunk_m)].astype(np.int64)
        c, lane, j = self._places()
        self.perm = offsets[self.order[self.chunk_ring[c] + lane]] + j
        self.verts = np.ascontiguousarray(np.asarray(verts, np.uint32)[self.perm])
        self.n = n
        self.longest = int(self.chunk_m.max(initial=1))
        # Ranges of rings on chunk bounds, about threads.ROWS rings each (one, maybe empty,
        # at least).
        cut = np.searchsorted(self.chunk_ring, np.arange(0, max(len(m), 1), threads.ROWS))
        cut = np.unique(np.minimum(cut, max(len(first) - 1, 0)))
        self.rings = np.stack([self.chunk_ring[cut], self.chunk_ring[np.r_[cut[1:], -1]]], 1)
        self.rows = pieces(0, n)
        self._lock = threading.RLock()  # (a part may be built from another)
        self._parts = {}

    def _places(self) -> tuple:
        """Per slot ``(k,)``: its chunk, lane (its ring in the chunk) and index in the ring
        (computed when asked: three ``int64`` arrays of every slot)."""
        width = np.diff(self.chunk_ring)
        c = np.repeat(np.arange(len(width)), width * self.chunk_m)
        local = np.arange(len(c)) - self.chunk_slot[c]
        return c, local % width[c], local // width[c]

    def _part(self, key, build):
        with self._lock:
            if key not in self._parts:
                self._parts[key] = build()
            return self._parts[key]

    def count(self, dtype) -> np.ndarray:
        return self._part(("count", np.dtype(dtype)), lambda: self.chunk_m.astype(dtype))

    def _by_vertex(self, which) -> np.ndarray:
        """The slots ``which`` (a mask of the slots) by vertex: ``(n, s)``, each vertex's,
        ``-1`` for none (``s`` the most of a vertex, maybe 0)."""
        at = np.flatnonzero(which)
        order = at[np.argsort(self.verts[at], kind="stable")]
        per = np.bincount(self.verts[at], minlength=self.n)
        first = np.cumsum(per) - per
        rank = np.arange(len(order)) - np.repeat(first, per)
        out = np.full((self.n, int(per.max(initial=0))), -1, np.int32)
        out[self.verts[order], rank] = order
        return out

    def slots(self) -> np.ndarray:
        return self._part("slots", lambda: self._by_vertex(np.ones(len(self.verts), bool)))

    def turns(self) -> tuple:
        """The slots of closed rings by vertex (``(n, s)`` each, ``uint32``): the ring
        position (``p``, a row of zeros, for none) and the vertices at the slots after
        and before (the vertex itself for none); and the other slots (``slots``' table of
        open rings' slots). The gradient of ``g . A`` for a closed ring's fan area
        ``A`` is ``((x_after - x_before) x g) / 2`` at each slot (:func:`_bending`)."""
        def build():
            c, lane, j = self._places()
            closed = self.chunk_closed[c]
            width, m = np.diff(self.chunk_ring)[c], self.chunk_m[c]
            first = self.chunk_slot[c] + lane
            ring = self.chunk_ring[c] + lane
            after = self.verts[first + (j + 1) % m * width]
            before = self.verts[first + (j - 1) % m * width]
            at = self._by_vertex(closed)
            own = np.arange(self.n, dtype=np.uint32)[:, None]
            some = at >= 0
            return (np.where(some, ring[at], len(self.order)).astype(np.uint32),
                    np.where(some, after[at], own).astype(np.uint32),
                    np.where(some, before[at], own).astype(np.uint32),
                    self._by_vertex(~closed))
        return self._part("turns", build)

    def edges(self, nb) -> tuple:
        """The neighbour table ``nb`` (``(n, k)``, ``n`` for none: the host pass' table,
        ``neighbours.first_neighbors``) with each vertex itself for none (its edge zero),
        in ``uint32`` (no index wraparound), and the neighbour counts ``(n,)``."""
        def build():
            real = nb[:self.n] < self.n
            own = np.arange(self.n, dtype=np.uint32)[:, None]
            return (np.ascontiguousarray(np.where(real, nb[:self.n], own), np.uint32),
                    real.sum(1).astype(np.int32))
        return self._part("edges", build)

    def corners(self, nb) -> tuple:
        """2D: each vertex' two neighbours ``j0``, ``j1`` (``uint32``, ``terms._corners``'
        largest and other; the vertex itself for both where it has not two), and for the
        gradient the columns of a ``(2, 2 n + 1)`` table of the corners' parts (column
        ``j``: ``j``'s with respect to ``e0``, ``n + j``: to ``e1``, ``2 n``: zero) that each
        vertex gathers: ``(n, d + 1)`` over its neighbour slots (:func:`_corner_grad`)."""
        def build():
            n = self.n
            nb_, deg = self.edges(nb)
            own = np.arange(n, dtype=np.int64)
            ix = nb_.astype(np.int64)
            real, two = ix != own[:, None], deg == 2
            largest = np.where(real, ix, -1).max(1, initial=-1)
            other = np.where(real, ix, 0).sum(1) - largest
            j0, j1 = np.where(two, largest, own), np.where(two, other, own)
            # (a neighbour without two edges has zero parts: column n + j)
            back = np.where(real, np.where(j0[ix] == own[:, None], ix, n + ix), 2 * n)
            return j0.astype(np.uint32), j1.astype(np.uint32), back.astype(np.uint32)
        return self._part("corners", build)

    def partners(self) -> np.ndarray:
        """:meth:`partner` for the kernels: each slot's own ring for none, in ``uint32``."""
        def build():
            c, lane, _ = self._places()
            own = self.chunk_ring[c] + lane
            q = self.partner()
            return np.where(q >= 0, q, own).astype(np.uint32)
        return self._part("partners", build)

    def partner(self) -> np.ndarray:
        def build():
            c, lane, j = self._places()
            s, width = np.arange(len(c)), np.diff(self.chunk_ring)[c]
            ring = self.chunk_ring[c] + lane
            last = j + 1 == self.chunk_m[c]  # the next slot: the ring's first, or j + 1's
            b = self.verts[np.where(last, self.chunk_slot[c] + lane, s + width)]
            a, b = self.verts.astype(np.int64), b.astype(np.int64)
            active = ~last | self.chunk_closed[c]
            key = np.where(active, np.minimum(a, b) * self.n + np.maximum(a, b), -1)
            order = np.argsort(key, kind="stable")
            ks, rs = key[order], ring[order]
            # Each dual edge lies in at most two rings: equal keys come in pairs.
            pair = (ks[1:] == ks[:-1]) & (ks[1:] >= 0) & (rs[1:] != rs[:-1])
            out = np.full(len(s), -1, np.int32)
            i = np.flatnonzero(pair)
            out[order[i]], out[order[i + 1]] = rs[i + 1], rs[i]
            return out
        return self._part("partner", build)


# error_model="numpy": a division by zero gives inf or NaN, as in JAX, where numba's
# default tests every division and raises (a branch per division, in the inner loops).
_kernel = numba.njit(cache=True, nogil=True, error_model="numpy")
_inline = numba.njit(forceinline=True, _nrt=False, error_model="numpy")
# A loop across a chunk's lanes: a function of its own (not inlined by numba), which LLVM
# vectorises before it is inlined into its caller; inlined by numba, the same loops were not.
_lanes = numba.njit(cache=True, nogil=True, error_model="numpy")


@_inline
def _u(a, i):
    """The index ``a + i`` as ``uint64``: numba tests a signed index for wraparound, and
    the test keeps LLVM from vectorising the loop around it."""
    return np.uint64(a) + np.uint64(i)


@_inline
def _cross(a0, a1, a2, b0, b1, b2, half):
    """``(a x b) / 2``."""
    return half * (a1 * b2 - a2 * b1), half * (a2 * b0 - a0 * b2), half * (a0 * b1 - a1 * b0)


@_lanes
def _mean(buf, m, w, count, out):
    """The sum over ``j < m`` of ``buf[:, j, :w]``, in order, over ``count``, into ``out``."""
    zero = count - count
    for i in range(w):
        out[0, i] = out[1, i] = out[2, i] = zero
    for j in range(m):
        for i in range(w):
            out[0, i] += buf[0, j, i]
            out[1, i] += buf[1, j, i]
            out[2, i] += buf[2, j, i]
    for i in range(w):
        out[0, i], out[1, i], out[2, i] = out[0, i] / count, out[1, i] / count, \
            out[2, i] / count


@_lanes
def _load(x, verts, b, m, w, arm):
    """A chunk's (slots from ``b``, rings of ``m`` slots, ``w`` lanes) positions into
    ``arm[:, :m, :w]`` (``(3, slots, lanes)``)."""
    for j in range(m):
        for i in range(w):
            v = verts[_u(b + j * w, i)]
            arm[0, j, i], arm[1, j, i], arm[2, j, i] = x[v, 0], x[v, 1], x[v, 2]


@_lanes
def _arms(x, verts, b, m, w, count, arm, centre):
    """A chunk's arms ``x_a - c`` into ``arm`` (as :func:`_load`), ``c`` the ring's vertex
    mean (``terms._fan``: the mean of the slots, then the differences)."""
    _load(x, verts, b, m, w, arm)
    _mean(arm, m, w, count, centre)
    for j in range(m):
        for i in range(w):
            arm[0, j, i] -= centre[0, i]
            arm[1, j, i] -= centre[1, i]
            arm[2, j, i] -= centre[2, i]


@_lanes
def _triangles(arm, j, jn, w, half, tri):
    """The fan triangles ``(a x b) / 2`` of the segment from slot ``j`` to ``jn`` (``a``,
    ``b`` their arms) into ``tri`` ``(3, lanes)``."""
    for i in range(w):
        tri[0, i], tri[1, i], tri[2, i] = _cross(arm[0, j, i], arm[1, j, i], arm[2, j, i],
                                                 arm[0, jn, i], arm[1, jn, i], arm[2, jn, i],
                                                 half)


@_lanes
def _lengths(tri, w, one, value, unit):
    """Adds each triangle's area ``|tri|`` (in float64) to ``value`` ``(lanes,)``; the unit
    vectors ``tri / |tri|`` into ``unit`` (zero for a zero triangle)."""
    zero = one - one
    for i in range(w):
        t0, t1, t2 = tri[0, i], tri[1, i], tri[2, i]
        sq = t0 * t0 + t1 * t1 + t2 * t2
        r = np.sqrt(sq)
        value[i] += np.float64(r) if sq > zero else 0.0
        inv = one / r if sq > zero else zero
        unit[0, i], unit[1, i], unit[2, i] = t0 * inv, t1 * inv, t2 * inv


@_lanes
def _segment(arm, part, g, j, jn, w, half):
    """The gradient of ``g . tri`` for the fan triangle of the segment from slot ``j`` to
    ``jn`` (``terms._fan_gradient``; ``g`` ``(3, lanes)``): ``(b x g) / 2`` added to slot
    ``j``'s part, ``(g x a) / 2`` to slot ``jn``'s. (Two loops: in one, LLVM's vectorised
    loop was several times slower.)"""
    for i in range(w):
        u0, u1, u2 = _cross(arm[0, jn, i], arm[1, jn, i], arm[2, jn, i], g[0, i], g[1, i],
                            g[2, i], half)
        part[0, j, i] += u0
        part[1, j, i] += u1
        part[2, j, i] += u2
    for i in range(w):
        v0, v1, v2 = _cross(g[0, i], g[1, i], g[2, i], arm[0, j, i], arm[1, j, i],
                            arm[2, j, i], half)
        part[0, jn, i] += v0
        part[1, jn, i] += v1
        part[2, jn, i] += v2


@_lanes
def _clear(part, m, w, zero):
    for j in range(m):
        for i in range(w):
            part[0, j, i] = part[1, j, i] = part[2, j, i] = zero


@_lanes
def _write(tot, part, share, b, m, w, count):
    """The chunk's slot parts into ``tot`` ``(k, 3)``, less the centre's share: the sum of
    the ring's parts over its count (the centre is the vertex mean)."""
    _mean(part, m, w, count, share)
    for j in range(m):
        for i in range(w):
            s = _u(b + j * w, i)
            tot[s, 0] = part[0, j, i] - share[0, i]
            tot[s, 1] = part[1, j, i] - share[1, i]
            tot[s, 2] = part[2, j, i] - share[2, i]


@_kernel
def _area(x, verts, cm, cclosed, cring, cslot, count, longest, lanes, tot, grad, half, lo,
          hi):
    """The rings ``lo:hi`` (whole chunks of :class:`HostRings`): the float64 sum of their fan
    areas (``terms._area_3d``) and, with ``grad``, each slot's part of the gradient in
    ``tot`` ``(k, 3)``."""
    arm, part = np.empty((3, longest, lanes), x.dtype), np.empty((3, longest, lanes), x.dtype)
    centre, share = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    tri, unit = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    value = np.zeros(lanes)
    for c in range(np.searchsorted(cring, lo), np.searchsorted(cring, hi)):
        m, w, b = cm[c], cring[c + 1] - cring[c], cslot[c]
        _arms(x, verts, b, m, w, count[c], arm, centre)
        _clear(part, m, w, half - half)
        # No fan in a ring of two (terms._Rings.fan): its triangle is zero but by rounding.
        for j in range((m if cclosed[c] else m - 1) if m >= 3 else 0):
            jn = j + 1 if j + 1 < m else 0
            _triangles(arm, j, jn, w, half, tri)
            _lengths(tri, w, half + half, value, unit)
            if grad:
                _segment(arm, part, unit, j, jn, w, half)
        if grad:
            _write(tot, part, share, b, m, w, count[c])
    return _total(value)


@_lanes
def _total(value):
    """The lanes' float64 sums, in lane order."""
    out = 0.0
    for i in range(len(value)):
        out += value[i]
    return out


@_lanes
def _corner(pos, j, w, half, total):
    """Adds ``((x_j - x_0) x (x_{j+1} - x_0)) / 2`` to ``total`` ``(3, lanes)``."""
    for i in range(w):
        a0, a1, a2 = pos[0, j, i] - pos[0, 0, i], pos[1, j, i] - pos[1, 0, i], \
            pos[2, j, i] - pos[2, 0, i]
        b0, b1, b2 = pos[0, j + 1, i] - pos[0, 0, i], pos[1, j + 1, i] - pos[1, 0, i], \
            pos[2, j + 1, i] - pos[2, 0, i]
        t0, t1, t2 = _cross(a0, a1, a2, b0, b1, b2, half)
        total[0, i] += t0
        total[1, i] += t1
        total[2, i] += t2


@_lanes
def _add(tri, w, total):
    for i in range(w):
        total[0, i] += tri[0, i]
        total[1, i] += tri[1, i]
        total[2, i] += tri[2, i]


@_kernel
def _normals(x, verts, cm, cclosed, cring, cslot, count, longest, lanes, normal, inv, half,
             lo, hi):
    """The rings ``lo:hi``: the unit normal of each (its fan's vector area normalised,
    ``terms._ring_normals``, a closed ring's as the polygon's, from its first slot; zero
    for fewer than three slots or a zero area) into
    ``normal`` ``(p, 3)`` (by ring position), and ``1 / |area|`` (0 there) into ``inv``."""
    arm = np.empty((3, longest, lanes), x.dtype)
    centre, tri = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    area = np.empty((3, lanes), x.dtype)
    zero, one = half - half, half + half
    for c in range(np.searchsorted(cring, lo), np.searchsorted(cring, hi)):
        m, w, b, q = cm[c], cring[c + 1] - cring[c], cslot[c], cring[c]
        for i in range(w):
            area[0, i] = area[1, i] = area[2, i] = zero
        if m >= 3 and cclosed[c]:  # the closed polygon's area: the fan from slot 0
            _load(x, verts, b, m, w, arm)
            for j in range(1, m - 1):
                _corner(arm, j, w, half, area)
        elif m >= 3:
            _arms(x, verts, b, m, w, count[c], arm, centre)
            for j in range(m - 1):
                _triangles(arm, j, j + 1, w, half, tri)
                _add(tri, w, area)
        for i in range(w):
            s0, s1, s2 = area[0, i], area[1, i], area[2, i]
            sq = s0 * s0 + s1 * s1 + s2 * s2
            r = one / np.sqrt(sq) if m >= 3 and sq > zero else zero
            p = _u(q, i)
            normal[p, 0], normal[p, 1], normal[p, 2] = s0 * r, s1 * r, s2 * r
            inv[p] = r
    return 0.0


@_kernel
def _bending(x, verts, cm, cclosed, cring, cslot, count, longest, lanes, partner, normal,
             inv, tot, turn, grad, half, lo, hi):
    """The rings ``lo:hi``: half the float64 sum over their slots of ``|n_p - n_q|^2``, q the
    partner ring (``terms._bending_3d``) and, with ``grad``, the gradient through ``n = A /
    |A|`` into the fan of each ring: for a closed ring, half its gradient with respect to
    ``A`` in ``turn`` ``(p + 1, 3)`` (:meth:`HostRings.turns`), for an open one each slot's
    part in ``tot``."""
    arm, part = np.empty((3, longest, lanes), x.dtype), np.empty((3, longest, lanes), x.dtype)
    centre, share = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    g = np.empty((3, lanes), x.dtype)
    zero = half - half
    value = np.zeros(lanes)
    for c in range(np.searchsorted(cring, lo), np.searchsorted(cring, hi)):
        m, w, b, q = cm[c], cring[c + 1] - cring[c], cslot[c], cring[c]
        for i in range(w):
            g[0, i] = g[1, i] = g[2, i] = zero
        for j in range(m):
            _jumps(normal, partner, b + j * w, q, w, value, g)
        if not grad:
            continue
        _direction(normal, inv, q, w, g)
        if cclosed[c]:  # (a normal-less ring's is zero: so is its gradient)
            for i in range(w):
                turn[q + i, 0], turn[q + i, 1], turn[q + i, 2] = half * g[0, i], \
                    half * g[1, i], half * g[2, i]
            continue
        _clear(part, m, w, zero)
        if m >= 3:
            _arms(x, verts, b, m, w, count[c], arm, centre)
            for j in range(m - 1):
                _segment(arm, part, g, j, j + 1, w, half)
        _write(tot, part, share, b, m, w, count[c])
    return _total(value)


@_lanes
def _jumps(normal, partner, s, q, w, value, jump):
    """For the slots ``s:s + w`` (a slot of each lane of a chunk, its rings the positions
    ``q:q + w``): adds ``|n_p - n_r|^2 / 2`` (in float64) to ``value``, ``n_p - n_r`` to
    ``jump``, ``r`` the slot's partner (``HostRings.partners``: the ring itself for none,
    a zero jump: no branch in the loop)."""
    for i in range(w):
        p, r = _u(q, i), partner[_u(s, i)]
        d0, d1, d2 = normal[p, 0] - normal[r, 0], normal[p, 1] - normal[r, 1], \
            normal[p, 2] - normal[r, 2]
        value[i] += 0.5 * np.float64(d0 * d0 + d1 * d1 + d2 * d2)
        jump[0, i] += d0
        jump[1, i] += d1
        jump[2, i] += d2


@_lanes
def _direction(normal, inv, q, w, g):
    """The gradient with respect to each ring's fan area ``A_p`` from the sums of its
    jumps in ``g``: ``d/dn_p = 2 (n_p - n_r)`` summed, less its part along ``n_p``, over
    ``|A_p|`` (zero where the ring has no normal, and so no gradient through it)."""
    for i in range(w):
        p = _u(q, i)
        j0, j1, j2 = g[0, i] + g[0, i], g[1, i] + g[1, i], g[2, i] + g[2, i]
        n0, n1, n2 = normal[p, 0], normal[p, 1], normal[p, 2]
        along = j0 * n0 + j1 * n1 + j2 * n2
        g[0, i], g[1, i], g[2, i] = (j0 - along * n0) * inv[p], (j1 - along * n1) * inv[p], \
            (j2 - along * n2) * inv[p]


@_lanes
def _edges(x, nb, r, w, k, e):
    """For the rows ``r:r + w`` (a lane each), their ``k``-th edge ``x_j - x_v`` into ``e``
    ``(3, lanes)`` (``nb`` as :meth:`HostRings.edges`: zero for none)."""
    for i in range(w):
        v = _u(r, i)
        j = nb[v, k]
        e[0, i] = x[j, 0] - x[v, 0]
        e[1, i] = x[j, 1] - x[v, 1]
        e[2, i] = x[j, 2] - x[v, 2]


@_lanes
def _units(e, w, one, t):
    """Adds each lane's unit edge vector ``e / |e|`` to ``t`` (none for a zero edge)."""
    zero = one - one
    for i in range(w):
        e0, e1, e2 = e[0, i], e[1, i], e[2, i]
        sq = e0 * e0 + e1 * e1 + e2 * e2
        inv = one / np.sqrt(sq) if sq > zero else zero
        t[0, i] += e0 * inv
        t[1, i] += e1 * inv
        t[2, i] += e2 * inv


@_inline
def _around(x, nb, r, w, one, unit, e, t):
    """For the rows ``r:r + w`` (a lane each), the sum over their edges ``x_j - x_v`` of
    the unit vectors (``unit``, :func:`_units`) or of the edges themselves, into ``t``."""
    zero = one - one
    for i in range(w):
        t[0, i] = t[1, i] = t[2, i] = zero
    for k in range(nb.shape[1]):
        _edges(x, nb, r, w, k, e)
        if unit:
            _units(e, w, one, t)
        else:
            _add(e, w, t)


@_lanes
def _means(t, deg, r, w, n_real, value, w_out, grad):
    """Adds ``|t_v| / |E_v|`` (in float64, for ``|E_v| >= 2``; ``deg`` the ``|E_v|``) to
    ``value``; with ``grad``, ``w_v = t_v / (|t_v| |E_v| n_real)`` into ``w_out``."""
    for i in range(w):
        t0, t1, t2 = t[0, i], t[1, i], t[2, i]
        sq = t0 * t0 + t1 * t1 + t2 * t2
        v = _u(r, i)
        d = deg[v]
        some = d >= 2 and sq > sq - sq
        length = np.float64(np.sqrt(sq))
        value[i] += length / d if some else 0.0
        if grad:
            s = 1 / (length * d * n_real) if some else 0.0
            w_out[v, 0], w_out[v, 1], w_out[v, 2] = t0 * s, t1 * s, t2 * s


@_kernel
def _vector_means(x, nb, deg, n_real, w_out, grad, half, lanes, lo, hi):
    """Rows ``lo:hi``: the sum of the vector criterion's terms ``|t_v| / |E_v|`` over
    ``n_real`` (``terms._vector``; ``t_v`` the sum of the unit vectors along ``v``'s edges:
    ``nb``, ``deg`` as :meth:`HostRings.edges`; a zero-length edge counts in ``|E_v|``,
    with no vector) and, with ``grad``, ``w_v = t_v / (|t_v| |E_v| n_real)``, the value's
    gradient with respect to ``t_v``, into ``w_out``."""
    e, t = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    value = np.zeros(lanes)
    for r in range(lo, hi, lanes):
        w = min(lanes, hi - r)
        _around(x, nb, r, w, half + half, True, e, t)
        _means(t, deg, r, w, n_real, value, w_out, grad)
    return _total(value) / n_real


@_lanes
def _projected(e, dw, w, one, g):
    """Adds ``(I - u u^T) dw / |e|`` to ``g``, ``u = e / |e|`` each lane's unit edge (none
    for a zero edge)."""
    zero = one - one
    for i in range(w):
        e0, e1, e2 = e[0, i], e[1, i], e[2, i]
        sq = e0 * e0 + e1 * e1 + e2 * e2
        inv = one / np.sqrt(sq) if sq > zero else zero
        u0, u1, u2 = e0 * inv, e1 * inv, e2 * inv
        d0, d1, d2 = dw[0, i], dw[1, i], dw[2, i]
        along = u0 * d0 + u1 * d1 + u2 * d2
        g[0, i] += (d0 - along * u0) * inv
        g[1, i] += (d1 - along * u1) * inv
        g[2, i] += (d2 - along * u2) * inv


@_kernel
def _vector_grad(x, nb, w_of, weight, add, grad, half, lanes, lo, hi):
    """Rows ``lo:hi`` of the vector criterion's gradient from ``w_of`` (:func:`_vector_means`):
    through each unit vector ``u = e / |e|`` of an edge ``e = x_j - x_v``,
    ``sum_j (I - u u^T) (w_j - w_v) / |e|`` (``terms._vector_jvp``), times ``weight``,
    written into ``grad`` (added to it with ``add``)."""
    zero, one = half - half, half + half
    e, dw, g = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype), \
        np.empty((3, lanes), x.dtype)
    for r in range(lo, hi, lanes):
        w = min(lanes, hi - r)
        for i in range(w):
            g[0, i] = g[1, i] = g[2, i] = zero
        for k in range(nb.shape[1]):
            _edges(x, nb, r, w, k, e)
            _edges(w_of, nb, r, w, k, dw)
            _projected(e, dw, w, one, g)
        _store(g, w, weight, add, grad, r)
    return 0.0


@_lanes
def _umbrella(s, inv, r, w, value, own, w_out, grad):
    """From each lane's edge sum ``s = sum_j (x_j - x_v)``: adds ``|lap_v|^2`` (in float64;
    ``lap_v = -s / |N_v|``, ``inv`` the ``1 / max(|N_v|, 1)``) to ``value``; with ``grad``,
    ``2 lap_v`` into ``own`` and ``2 lap_v / |N_v|`` into ``w_out``."""
    for i in range(w):
        v = _u(r, i)
        l0, l1, l2 = -s[0, i] * inv[v], -s[1, i] * inv[v], -s[2, i] * inv[v]
        value[i] += np.float64(l0 * l0 + l1 * l1 + l2 * l2)
        if grad:
            own[v, 0], own[v, 1], own[v, 2] = l0 + l0, l1 + l1, l2 + l2
            w_out[v, 0], w_out[v, 1], w_out[v, 2] = (l0 + l0) * inv[v], (l1 + l1) * inv[v], \
                (l2 + l2) * inv[v]


@_kernel
def _laplacian(x, nb, inv, own, w_out, grad, half, lanes, lo, hi):
    """Rows ``lo:hi``: the float64 sum of the umbrella energy's terms ``|lap_v|^2``
    (``terms._laplacian``: ``lap_v = x_v - mean_j x_j`` over the neighbours, ``nb`` as
    :meth:`HostRings.edges`, ``inv`` the ``1 / max(|N_v|, 1)``) and, with ``grad``,
    ``2 lap_v`` into ``own`` and ``2 lap_v / |N_v|`` into ``w_out``, for
    :func:`_laplacian_grad`."""
    e, t = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    value = np.zeros(lanes)
    for r in range(lo, hi, lanes):
        w = min(lanes, hi - r)
        _around(x, nb, r, w, half + half, False, e, t)
        _umbrella(t, inv, r, w, value, own, w_out, grad)
    return _total(value)


@_kernel
def _laplacian_grad(own, nb, deg, w_of, weight, add, grad, half, lanes, lo, hi):
    """Rows ``lo:hi`` of the umbrella energy's gradient ``2 lap_v - sum_j 2 lap_j / |N_j|``
    (``terms._laplacian_jvp``: ``own - sum_j (w_j - w_v) - |N_v| w_v``, from
    :func:`_laplacian`; ``deg`` the ``|N_v|`` in the positions' dtype), times ``weight``,
    written into ``grad`` (added with ``add``)."""
    e, t = np.empty((3, lanes), own.dtype), np.empty((3, lanes), own.dtype)
    for r in range(lo, hi, lanes):
        w = min(lanes, hi - r)
        _around(w_of, nb, r, w, half + half, False, e, t)
        for i in range(w):
            v = _u(r, i)
            t[0, i] = own[v, 0] - t[0, i] - deg[v] * w_of[v, 0]
            t[1, i] = own[v, 1] - t[1, i] - deg[v] * w_of[v, 1]
            t[2, i] = own[v, 2] - t[2, i] - deg[v] * w_of[v, 2]
        _store(t, w, weight, add, grad, r)
    return 0.0


@_lanes
def _springs(e, w, value):
    """Adds each lane's ``|e|^2 / 2`` (in float64) to ``value``."""
    for i in range(w):
        value[i] += 0.5 * np.float64(e[0, i] * e[0, i] + e[1, i] * e[1, i] + e[2, i] * e[2, i])


@_lanes
def _reaches(e, w, one, value, t):
    """Adds each lane's ``|e| / 2`` (in float64) to ``value`` and its unit edge vector
    ``e / |e|`` to ``t`` (none for a zero edge)."""
    zero = one - one
    for i in range(w):
        e0, e1, e2 = e[0, i], e[1, i], e[2, i]
        sq = e0 * e0 + e1 * e1 + e2 * e2
        r = np.sqrt(sq)
        value[i] += 0.5 * np.float64(r)
        inv = one / r if sq > zero else zero
        t[0, i] += e0 * inv
        t[1, i] += e1 * inv
        t[2, i] += e2 * inv


@_kernel
def _edge_sums(x, nb, length, weight, add, grad, with_grad, half, lanes, lo, hi):
    """Rows ``lo:hi``: the float64 sum of the terms over their edges ``e = x_j - x_v``
    (each edge seen from both ends; ``nb`` as :meth:`HostRings.edges`) of the Surface Nets
    energy, ``|e|^2 / 2`` (``terms._energy``), or with ``length`` of the 2D curve's length,
    ``|e| / 2`` (``terms._length``); ``with_grad``, the gradient, ``-2 sum_j e``
    (``terms._energy_jvp``) or ``-sum_j e / |e|`` (``terms._length_jvp``), times
    ``weight``, written into ``grad`` (added with ``add``)."""
    zero = half - half
    e, t = np.empty((3, lanes), x.dtype), np.empty((3, lanes), x.dtype)
    value = np.zeros(lanes)
    for r in range(lo, hi, lanes):
        w = min(lanes, hi - r)
        for i in range(w):
            t[0, i] = t[1, i] = t[2, i] = zero
        for k in range(nb.shape[1]):
            _edges(x, nb, r, w, k, e)
            if length:
                _reaches(e, w, half + half, value, t)
            else:
                _add(e, w, t)
                _springs(e, w, value)
        if with_grad:
            _store(t, w, -weight if length else -(weight + weight), add, grad, r)
    return _total(value)


# Cephes' arctangent (``atan.c``: its rational approximation on [0, 0.66] and the
# reduction above it), correct to an ulp or two in float64: libm's atan2, called, kept
# the turning criteria's loops scalar and took most of their time.
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1,
           -7.500855792314704667340e1, -1.228866684490136173410e2,
           -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)


@_inline
def _atan2(y, x):
    """``arctan2(y, x)`` in float64, branch free (so that loops over it vectorise): the
    angle of ``min / max`` of ``|x|, |y|`` in [0, pi/4] (0 where both are 0), then
    reflected into its octant; the sign of ``y`` (``-0`` too) is the result's."""
    ax, ay = abs(np.float64(x)), abs(np.float64(y))
    swap = ay > ax
    hi, lo = (ay, ax) if swap else (ax, ay)
    t = lo / hi if hi > 0.0 else 0.0
    big = t > 0.66
    u = (t - 1.0) / (t + 1.0) if big else t
    z = u * u
    p = (((_ATAN_P[0] * z + _ATAN_P[1]) * z + _ATAN_P[2]) * z + _ATAN_P[3]) * z + _ATAN_P[4]
    q = ((((z + _ATAN_Q[0]) * z + _ATAN_Q[1]) * z + _ATAN_Q[2]) * z + _ATAN_Q[3]) * z \
        + _ATAN_Q[4]
    a = u + u * (z * p / q)
    # pi/4, pi/2 and pi as the double nearest and the rest (Cephes' MOREBITS).
    a = (a + 3.061616997868383e-17) + 0.7853981633974483 if big else a
    a = (6.123233995736766e-17 - a) + 1.5707963267948966 if swap else a
    a = (1.2246467991473532e-16 - a) + 3.141592653589793 if x < 0 else a
    return -a if np.signbit(y) else a


@_lanes
def _corner_edges(x, j0, j1, r, w, e):
    """For the rows ``r:r + w`` (a lane each) of a 2D mesh (:meth:`HostRings.corners`):
    ``e0 = x_j0 - x_v``, ``e1 = x_j1 - x_v`` into ``e[0:2]``, ``e[2:4]``, and in ``e[4]``
    1 where the vertex has two edges (else 0)."""
    for i in range(w):
        v = _u(r, i)
        a, b = j0[v], j1[v]
        e[0, i], e[1, i] = x[a, 0] - x[v, 0], x[a, 1] - x[v, 1]
        e[2, i], e[3, i] = x[b, 0] - x[v, 0], x[b, 1] - x[v, 1]
        e[4, i] = 1 if a != v else 0


@_inline
def _corner_parts(dc, dd, e00, e01, e10, e11, r, i, n, part):
    """The gradients of ``dc cross + dd dot`` with respect to ``e0`` and ``e1``
    (``terms._corner_gradient``) into ``part[:, v]``, ``part[:, n + v]``, ``v = r + i``."""
    v, u = _u(r, i), _u(r + n, i)
    part[0, v], part[1, v] = dc * e11 + dd * e10, dd * e11 - dc * e10
    part[0, u], part[1, u] = dd * e00 - dc * e01, dc * e00 + dd * e01


@_inline
def _cross_dot(e, i):
    """Lane ``i``'s edges (:func:`_corner_edges`) in float64, their cross and dot
    products and ``|e0|^2 |e1|^2`` (0 unless both are nonzero)."""
    e00, e01 = np.float64(e[0, i]), np.float64(e[1, i])
    e10, e11 = np.float64(e[2, i]), np.float64(e[3, i])
    cross, dot = e00 * e11 - e01 * e10, e00 * e10 + e01 * e11
    return e00, e01, e10, e11, cross, dot, cross * cross + dot * dot


# The terms of _turns per lane, in float64 (a loop that mixed float32 edges and the
# float64 arctangent, or held both criteria, stayed scalar), one function a criterion.
@_lanes
def _turning_terms(e, r, w, value, part, grad, n):
    """Adds each lane's ``theta^2`` to ``value``; with ``grad``, its gradients with
    respect to the edges into ``part`` (:func:`_corner_parts`)."""
    for i in range(w):
        e00, e01, e10, e11, cross, dot, sq = _cross_dot(e, i)
        ok = sq > 0.0
        theta = _atan2(cross, -dot if ok else 1.0)
        value[i] += theta * theta
        if grad:
            twice = (theta + theta) / sq if ok else 0.0
            _corner_parts(-dot * twice, cross * twice, e00, e01, e10, e11, r, i, n, part)


@_lanes
def _angle_terms(e, r, w, degrees, n_real, value, part, grad, n):
    """Adds each lane's ``c(v)`` in ``degrees`` to ``value`` (where it has two edges);
    with ``grad``, its gradients (over ``n_real``) with respect to the edges into
    ``part`` (:func:`_corner_parts`)."""
    for i in range(w):
        e00, e01, e10, e11, cross, dot, sq = _cross_dot(e, i)
        ok = sq > 0.0
        value[i] += _atan2(abs(cross), dot if ok else -1.0) * degrees * e[4, i]
        if grad:
            unit = degrees / (n_real * sq) if ok else 0.0
            sign = 1.0 if cross > 0.0 else -1.0 if cross < 0.0 else 0.0
            _corner_parts(sign * dot * unit, -abs(cross) * unit, e00, e01, e10, e11, r, i, n,
                          part)


@_kernel
def _turns(x, j0, j1, turning, degrees, n_real, part, grad, lanes, lo, hi):
    """Rows ``lo:hi`` of a 2D mesh (``j0``, ``j1``: :meth:`HostRings.corners`), with ``e0 =
    x_j0 - x_v``, ``e1 = x_j1 - x_v`` and their ``cross``, ``dot`` (``terms._corner_terms``):
    ``turning``, the float64 sum of ``theta_v^2``, ``theta_v = atan2(cross, -dot)``
    (``terms._turning``), else the angle criterion's sum of ``c(v) = atan2(|cross|, dot)``
    in ``degrees`` (``180 / pi``) over ``n_real`` (``terms._angle``). A vertex with a zero
    edge turns by 0 (for the angle it counts 180), with no gradient. With ``grad``, the
    gradients with respect to ``e0`` and ``e1`` (``terms._turning_jvp``,
    ``terms._angle_jvp``) into ``part`` ``(2, 2 n + 1)``, columns ``v`` and ``n + v``
    (:func:`_corner_grad`)."""
    e = np.empty((5, lanes), x.dtype)
    value = np.zeros(lanes)
    n = len(j0)
    for r in range(lo, hi, lanes):
        w = min(lanes, hi - r)
        _corner_edges(x, j0, j1, r, w, e)
        if turning:
            _turning_terms(e, r, w, value, part, grad, n)
        else:
            _angle_terms(e, r, w, degrees, n_real, value, part, grad, n)
    return _total(value) if turning else _total(value) / n_real


@_kernel
def _corner_grad(part, back, weight, add, grad, lo, hi):
    """Rows ``lo:hi`` of a 2D corner criterion's gradient from its parts (:func:`_turns`):
    the parts of the neighbours whose corner the vertex is (``back``,
    :meth:`HostRings.corners`) less its own two, times ``weight``, written into ``grad``
    (added with ``add``; the third coordinate 0)."""
    n = back.shape[0]
    for i in range(lo, hi):
        g0 = -(part[0, i] + part[0, n + i])
        g1 = -(part[1, i] + part[1, n + i])
        for k in range(back.shape[1]):
            r = back[i, k]
            g0, g1 = g0 + part[0, r], g1 + part[1, r]
        g0, g1 = weight * g0, weight * g1
        if add:
            g0, g1 = grad[i, 0] + g0, grad[i, 1] + g1
        else:
            grad[i, 2] = weight - weight
        grad[i, 0], grad[i, 1] = g0, g1
    return 0.0


@_lanes
def _store(g, w, weight, add, grad, r):
    """``weight * g`` into ``grad[r:r + w]`` (added to it with ``add``)."""
    for i in range(w):
        v = _u(r, i)
        g0, g1, g2 = weight * g[0, i], weight * g[1, i], weight * g[2, i]
        if add:
            g0, g1, g2 = grad[v, 0] + g0, grad[v, 1] + g1, grad[v, 2] + g2
        grad[v, 0], grad[v, 1], grad[v, 2] = g0, g1, g2


@_kernel
def _gather(tot, slots, x, turn, ring, after, before, weight, add, grad, lo, hi):
    """Rows ``lo:hi`` of the gradient: ``weight`` times the sum of each vertex's slots'
    parts in ``tot`` and of ``(x_after - x_before) x turn_ring`` over its slots in
    closed rings (:meth:`HostRings.turns`), written into ``grad`` (added with ``add``)."""
    for i in range(lo, hi):
        g0 = g1 = g2 = weight - weight
        for k in range(slots.shape[1]):
            s = slots[i, k]
            if s >= 0:
                g0, g1, g2 = g0 + tot[s, 0], g1 + tot[s, 1], g2 + tot[s, 2]
        for k in range(ring.shape[1]):
            r, a, b = ring[i, k], after[i, k], before[i, k]
            d0, d1, d2 = x[a, 0] - x[b, 0], x[a, 1] - x[b, 1], x[a, 2] - x[b, 2]
            u0, u1, u2 = turn[r, 0], turn[r, 1], turn[r, 2]
            g0, g1, g2 = g0 + (d1 * u2 - d2 * u1), g1 + (d2 * u0 - d0 * u2), \
                g2 + (d0 * u1 - d1 * u0)
        g0, g1, g2 = weight * g0, weight * g1, weight * g2
        if add:
            g0, g1, g2 = grad[i, 0] + g0, grad[i, 1] + g1, grad[i, 2] + g2
        grad[i, 0], grad[i, 1], grad[i, 2] = g0, g1, g2
    return 0.0


#: The criteria with a kernel here.
KERNELS = {criteria.area: "area", criteria.bending: "bending", criteria.vector: "vector",
           criteria.laplacian: "laplacian", criteria.energy: "energy",
           criteria.angle: "angle"}
#: A 2D mesh's kernels for the criteria whose 2D forms differ: the curve's length and its
#: turning angles (``terms.area``, ``terms.bending``).
PLANAR = {"area": "length", "bending": "turning"}
#: Those whose value is a quadratic function of the positions (``Term.quadratic``).
QUADRATIC = {"laplacian", "energy"}


def terms(fn) -> tuple | None:
    """``((kind, weight), ...)`` where ``fn`` is a weighted sum of ``area``, ``bending``,
    ``vector``, ``laplacian``, ``energy`` and ``angle`` (a ``criteria.Term`` or
    ``criteria.Energy``, weights concrete numbers), else None."""
    if not isinstance(fn, criteria.Term | criteria.Energy):
        return None
    out = []
    for t in fn._terms():
        if t.kwargs or t.fn not in KERNELS:
            return None
        out.append((KERNELS[t.fn], float(t.weight)))
    return tuple(out) or None


def energy_only(terms) -> bool:
    """Whether ``terms`` (:func:`terms`) is the energy times a weight, or None (no
    objective): what the relaxations' passes descend."""
    return terms is None or all(kind == "energy" for kind, _ in terms)


class HostCriterion:
    """A weighted sum of these criteria (``terms``, :func:`terms`) on the CPU for
    positions of ``dtype`` of a ``dim``-D mesh, over its ``rings`` (:class:`HostRings`; for
    ``area`` and ``bending`` in 3D) and its neighbours ``nb`` (``(n, d + 1)``, ``n`` for
    none; for the others): :meth:`phases` (to run with other phases in one call of the
    threads, :func:`dmtjax._util.threads.in_turn`), :meth:`value_and_grad`. A 2D mesh's
    positions have a third coordinate 0 (``cpu._lifted``), which every kernel keeps."""

    def __init__(self, terms: tuple, rings: HostRings, nb, dtype, dim: int = 3):
        self.rings = rings
        self.dtype = np.dtype(dtype).type
        kinds = {kind for kind, _ in terms}
        if dim == 2:
            terms = [(PLANAR.get(kind, kind), w) for kind, w in terms]
        elif "angle" in kinds:  # (terms.angle's error)
            raise ValueError(f"angle() is a 2D criterion; got {dim}D positions")
        self.terms = [(kind, self.dtype(w)) for kind, w in terms]
        self.half = self.dtype(0.5)
        kinds = {kind for kind, _ in terms}
        self.count = rings.count(dtype) if kinds & {"area", "bending"} else None
        if "area" in kinds:
            self.slots = rings.slots()
            none = np.zeros((rings.n, 0), np.uint32)  # (no closed rings' tables)
            self.none = (np.zeros((1, 3), dtype), none, none, none)
        if "bending" in kinds:
            self.partner = rings.partners()
            p = len(rings.order)
            self.normal = np.zeros((p, 3), dtype)
            self.inv = np.zeros(p, dtype)
            self.turn = np.zeros((p + 1, 3), dtype)  # (row p: none)
            *self.turns, self.open = rings.turns()
        if self.count is not None:  # the slots' parts: area's, and open rings' bending's
            some = "area" in kinds or self.open.shape[1] > 0
            self.tot = np.zeros((len(rings.verts) if some else 0, 3), dtype)
        if kinds & {"vector", "laplacian", "energy", "length"}:
            self.nb, self.deg = rings.edges(nb)
            self.w = np.zeros((rings.n + 1, 3), dtype)
        if kinds & {"angle", "turning"}:
            self.j0, self.j1, self.back = rings.corners(nb)
            self.part = np.zeros((2, 2 * rings.n + 1), dtype)  # (column 2 n: none)
            self.degrees, self.n_real = 180 / np.pi, float(rings.n)
        if "laplacian" in kinds:
            self.own = np.zeros((rings.n + 1, 3), dtype)
            self.inv_deg = (1 / np.maximum(self.deg, 1)).astype(dtype)
            self.deg_f = self.deg.astype(dtype)

    def phases(self, x, grad=None) -> tuple[list, list]:
        """The phases that compute the value at ``x`` (``(n + 1, 3)``) and, into ``grad``
        where given, its gradient; and the indices among them of the phases whose results
        give the value (:meth:`value`)."""
        r = self.rings
        ring = (x, r.verts, r.chunk_m, r.chunk_closed, r.chunk_ring, r.chunk_slot, self.count,
                r.longest, r.lanes)
        out, at = [], []
        for t, (kind, weight) in enumerate(self.terms):
            if kind in ("energy", "length"):
                out.append((_edge_sums, r.rows,
                            (x, self.nb, kind == "length", weight, t > 0,
                             self.w if grad is None else grad, grad is not None, self.half,
                             r.lanes)))
                at.append(len(out) - 1)
                continue
            if kind in ("angle", "turning"):
                out.append((_turns, r.rows, (x, self.j0, self.j1, kind == "turning",
                                             self.degrees, self.n_real, self.part,
                                             grad is not None, r.lanes)))
                at.append(len(out) - 1)
                if grad is not None:
                    out.append((_corner_grad, r.rows, (self.part, self.back, weight, t > 0,
                                                       grad)))
                continue
            if kind == "laplacian":
                out.append((_laplacian, r.rows, (x, self.nb, self.inv_deg, self.own, self.w,
                                                 grad is not None, self.half, r.lanes)))
                at.append(len(out) - 1)
                if grad is not None:
                    out.append((_laplacian_grad, r.rows, (self.own, self.nb, self.deg_f, self.w,
                                                          weight, t > 0, grad, self.half,
                                                          r.lanes)))
                continue
            if kind == "vector":
                out.append((_vector_means, r.rows, (x, self.nb, self.deg, float(r.n), self.w,
                                                    grad is not None, self.half, r.lanes)))
                at.append(len(out) - 1)
                if grad is not None:
                    out.append((_vector_grad, r.rows, (x, self.nb, self.w, weight, t > 0,
                                                       grad, self.half, r.lanes)))
                continue
            if kind == "area":
                out.append((_area, r.rings, ring + (self.tot, grad is not None, self.half)))
                parts = (self.tot, self.slots, x, *self.none)
            else:
                out += [(_normals, r.rings, ring + (self.normal, self.inv, self.half)),
                        (_bending, r.rings, ring + (self.partner, self.normal, self.inv,
                                                    self.tot, self.turn, grad is not None,
                                                    self.half))]
                parts = (self.tot, self.open, x, self.turn, *self.turns)
            at.append(len(out) - 1)
            if grad is not None:
                out.append((_gather, r.rows, (*parts, weight, t > 0, grad)))
        return out, at

    def value(self, results, at, base: int = 0) -> float:
        """The value from the results of :meth:`phases` (its indices ``at``), the first
        of them at ``base`` in ``results``."""
        return sum(float(w) * float(sum(results[base + a]))
                   for (_, w), a in zip(self.terms, at))

    def value_and_grad(self, x, grad=None) -> float:
        """The value at ``x`` and, where ``grad`` is given, its gradient written there."""
        phases, at = self.phases(x, grad)
        return self.value(in_turn(phases), at)
