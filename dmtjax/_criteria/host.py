"""``area``, ``bending`` and ``vector`` of a 3D mesh, value and gradient, on the CPU compiled
with numba: the criteria of the CPU backend's accelerated pass
(:class:`dmtjax._smoothing.cpu.Accelerated`).

Why a second implementation. In JAX's loop on the CPU a step of FISTA on these criteria
took 7-20 relaxation steps: every gather, sorted segment sum and scatter is a pass of its
own over memory (about 1 ms each over 750k ring slots), and the gradients have ten to
twenty of them. Here a ring (a vertex's neighbours, for ``vector``) is read once per
pass, in cache, and the slots' parts of the gradient are gathered per vertex
(``HostRings.slots``): two passes for ``area`` and ``vector``, three for ``bending``.
The formulas are those of :mod:`dmtjax._criteria.terms` (``_fan``, ``_fan_gradient``,
``_ring_normals``, ``_bending_3d``, ``_vector_jvp``), in the same operations per slot,
computed in the positions' dtype; sums are taken in float64, over fixed ranges of rings
or rows (:func:`dmtjax._util.threads.pieces`), so the value is the same on every thread
count. They agree with JAX's to rounding (tested against ``jax.grad`` of the plain
formulas and central differences).

Conventions: positions ``x`` have ``n + 1`` rows (the host pass' layout, the last row
unused); a ring's slots are ``ring_vertices[ring_offsets[p]:ring_offsets[p + 1]]``, the
segment from a slot to the next (cyclically), the closing one absent in an open ring.
"""

from __future__ import annotations

import threading

import numba
import numpy as np

from .. import criteria
from .._util.threads import in_turn, pieces


class HostRings:
    """The ring tables of a mesh in NumPy: ``offsets`` ``(p + 1,)``, ``verts`` ``(k,)``,
    ``closed`` ``(p,)``; built on first use: ``count`` (the slots of each ring, in the
    positions' dtype: the fan centre's divisor), ``slots`` ``(n, s)`` (each vertex's ring
    slots, ``-1`` for none; a vertex lies in the rings of its tetrahedron's active edges,
    at most four), ``partner`` ``(k,)`` (the other ring of the dual edge from a slot to the
    next, or -1: as ``terms._partners``)."""

    def __init__(self, offsets, verts, closed, n: int):
        self.offsets = np.ascontiguousarray(offsets, np.int64)
        self.verts = np.ascontiguousarray(verts, np.int32)
        self.closed = np.ascontiguousarray(closed, np.bool_)
        self.n = n
        self.rings = pieces(0, len(self.closed))
        self.rows = pieces(0, n)
        self.longest = int(np.diff(self.offsets).max(initial=1))
        self._lock = threading.Lock()
        self._parts = {}

    def _part(self, key, build):
        with self._lock:
            if key not in self._parts:
                self._parts[key] = build()
            return self._parts[key]

    def count(self, dtype) -> np.ndarray:
        return self._part(("count", np.dtype(dtype)),
                          lambda: np.diff(self.offsets).astype(dtype))

    def slots(self) -> np.ndarray:
        def build():
            order = np.argsort(self.verts, kind="stable")
            per = np.bincount(self.verts, minlength=self.n)
            first = np.cumsum(per) - per
            rank = np.arange(len(order)) - np.repeat(first, per)
            out = np.full((self.n, max(int(per.max(initial=0)), 1)), -1, np.int32)
            out[self.verts[order], rank] = order
            return out
        return self._part("slots", build)

    def partner(self) -> np.ndarray:
        def build():
            k, p = len(self.verts), len(self.closed)
            ring = np.repeat(np.arange(p, dtype=np.int64), np.diff(self.offsets))
            s = np.arange(k)
            last = s + 1 == self.offsets[ring + 1]
            b = self.verts[np.where(last, self.offsets[ring], s + 1)].astype(np.int64)
            a = self.verts.astype(np.int64)
            active = ~last | self.closed[ring]
            key = np.where(active, np.minimum(a, b) * self.n + np.maximum(a, b), -1)
            order = np.argsort(key, kind="stable")
            ks, rs = key[order], ring[order]
            # Each dual edge lies in at most two rings: equal keys come in pairs.
            pair = (ks[1:] == ks[:-1]) & (ks[1:] >= 0) & (rs[1:] != rs[:-1])
            out = np.full(k, -1, np.int32)
            i = np.flatnonzero(pair)
            out[order[i]], out[order[i + 1]] = rs[i + 1], rs[i]
            return out
        return self._part("partner", build)


# error_model="numpy": a division by zero gives inf or NaN, as in JAX, where numba's
# default tests every division and raises (a branch per division, in the inner loops).
_kernel = numba.njit(cache=True, nogil=True, error_model="numpy")
_inline = numba.njit(forceinline=True, _nrt=False, error_model="numpy")


@_inline
def _arms(x, verts, o, m, count, p, arm, zero):
    """Ring ``p``'s (slots ``o:o + m``) arms ``x_a - c`` into ``arm[:m]``, ``c`` its vertex
    mean (``terms._fan``: the mean of the slots, then the differences)."""
    c0 = c1 = c2 = zero
    for j in range(m):
        v = verts[o + j]
        arm[j, 0], arm[j, 1], arm[j, 2] = x[v, 0], x[v, 1], x[v, 2]
        c0, c1, c2 = c0 + arm[j, 0], c1 + arm[j, 1], c2 + arm[j, 2]
    c0, c1, c2 = c0 / count[p], c1 / count[p], c2 / count[p]
    for j in range(m):
        arm[j, 0], arm[j, 1], arm[j, 2] = arm[j, 0] - c0, arm[j, 1] - c1, arm[j, 2] - c2


@_inline
def _cross(a0, a1, a2, b0, b1, b2, half):
    """``(a x b) / 2``."""
    return half * (a1 * b2 - a2 * b1), half * (a2 * b0 - a0 * b2), half * (a0 * b1 - a1 * b0)


@_inline
def _triangle(arm, j, m, half):
    """The fan triangle of slot ``j``'s segment, ``(a x b) / 2`` with ``a``, ``b`` the arms
    of the slot and the next (cyclically): the next slot and the triangle."""
    jn = j + 1 if j + 1 < m else 0
    t0, t1, t2 = _cross(arm[j, 0], arm[j, 1], arm[j, 2], arm[jn, 0], arm[jn, 1], arm[jn, 2],
                        half)
    return jn, t0, t1, t2


@_inline
def _segment(arm, part, j, jn, g0, g1, g2, half):
    """The gradient of ``g . tri`` for slot ``j``'s fan triangle (``terms._fan_gradient``):
    ``(b x g) / 2`` added to slot ``j``'s part, ``(g x a) / 2`` to slot ``jn``'s; their
    sum (the centre's share) returned."""
    u0, u1, u2 = _cross(arm[jn, 0], arm[jn, 1], arm[jn, 2], g0, g1, g2, half)
    w0, w1, w2 = _cross(g0, g1, g2, arm[j, 0], arm[j, 1], arm[j, 2], half)
    part[j, 0], part[j, 1], part[j, 2] = part[j, 0] + u0, part[j, 1] + u1, part[j, 2] + u2
    part[jn, 0], part[jn, 1], part[jn, 2] = part[jn, 0] + w0, part[jn, 1] + w1, \
        part[jn, 2] + w2
    return u0 + w0, u1 + w1, u2 + w2


@_inline
def _write(tot, part, o, m, s0, s1, s2, cnt):
    """The ring's slot parts into ``tot``, less the centre's share: the sum of the parts
    over the ring's count (the centre is the vertex mean)."""
    s0, s1, s2 = s0 / cnt, s1 / cnt, s2 / cnt
    for j in range(m):
        tot[o + j, 0], tot[o + j, 1], tot[o + j, 2] = part[j, 0] - s0, part[j, 1] - s1, \
            part[j, 2] - s2


@_kernel
def _area(x, offsets, verts, closed, count, longest, tot, grad, half, lo, hi):
    """Rings ``lo:hi`` (of at most ``longest`` slots): the float64 sum of their fan areas
    (``terms._area_3d``) and, with ``grad``, each slot's part of the gradient in ``tot``
    ``(k, 3)``."""
    zero = half - half
    one = half + half
    arm, part = np.empty((longest, 3), x.dtype), np.zeros((longest, 3), x.dtype)
    value = 0.0
    for p in range(lo, hi):
        o, m = offsets[p], offsets[p + 1] - offsets[p]
        _arms(x, verts, o, m, count, p, arm, zero)
        s0 = s1 = s2 = zero
        for j in range(m):
            part[j, 0] = part[j, 1] = part[j, 2] = zero
        # No fan in a ring of two (terms._Rings.fan): its triangle is zero but by rounding.
        segments = (m if closed[p] else m - 1) if m >= 3 else 0
        for j in range(segments):
            jn, t0, t1, t2 = _triangle(arm, j, m, half)
            sq = t0 * t0 + t1 * t1 + t2 * t2
            if sq > zero:
                r = np.sqrt(sq)
                value += np.float64(r)
                if grad:
                    inv = one / r
                    d0, d1, d2 = _segment(arm, part, j, jn, t0 * inv, t1 * inv, t2 * inv,
                                          half)
                    s0, s1, s2 = s0 + d0, s1 + d1, s2 + d2
        if grad:
            _write(tot, part, o, m, s0, s1, s2, count[p])
    return value


@_kernel
def _normals(x, offsets, verts, closed, count, longest, normal, inv, half, lo, hi):
    """Rings ``lo:hi``: the unit normal of each (its fan's vector area normalised,
    ``terms._ring_normals``; zero for fewer than three slots or a zero area) into
    ``normal`` ``(p, 3)``, and ``1 / |area|`` (0 there) into ``inv``."""
    zero = half - half
    arm = np.empty((longest, 3), x.dtype)
    for p in range(lo, hi):
        o, m = offsets[p], offsets[p + 1] - offsets[p]
        s0 = s1 = s2 = zero
        if m >= 3:
            _arms(x, verts, o, m, count, p, arm, zero)
            for j in range(m if closed[p] else m - 1):
                _, t0, t1, t2 = _triangle(arm, j, m, half)
                s0, s1, s2 = s0 + t0, s1 + t1, s2 + t2
        sq = s0 * s0 + s1 * s1 + s2 * s2
        r = (half + half) / np.sqrt(sq) if m >= 3 and sq > zero else zero
        normal[p, 0], normal[p, 1], normal[p, 2] = s0 * r, s1 * r, s2 * r
        inv[p] = r
    return 0.0


@_kernel
def _bending(x, offsets, verts, closed, count, longest, partner, normal, inv, tot, grad,
             half, lo, hi):
    """Rings ``lo:hi``: half the float64 sum over their slots of ``|n_p - n_q|^2``, q the
    partner ring (``terms._bending_3d``) and, with ``grad``, each slot's part of the
    gradient in ``tot``: through ``n = A / |A|`` into the fan of each ring."""
    zero = half - half
    arm, part = np.empty((longest, 3), x.dtype), np.zeros((longest, 3), x.dtype)
    value = 0.0
    for p in range(lo, hi):
        o, m = offsets[p], offsets[p + 1] - offsets[p]
        j0 = j1 = j2 = zero
        for j in range(m):
            q = partner[o + j]
            if q >= 0:
                d0, d1, d2 = normal[p, 0] - normal[q, 0], normal[p, 1] - normal[q, 1], \
                    normal[p, 2] - normal[q, 2]
                value += 0.5 * np.float64(d0 * d0 + d1 * d1 + d2 * d2)
                j0, j1, j2 = j0 + d0, j1 + d1, j2 + d2
        if not grad:
            continue
        for j in range(m):
            part[j, 0] = part[j, 1] = part[j, 2] = zero
        s0 = s1 = s2 = zero
        if inv[p] != zero:  # else no normal, and no gradient through it
            g0, g1, g2 = j0 + j0, j1 + j1, j2 + j2  # d/dn_p: 2 (n_p - n_q) summed
            n0, n1, n2 = normal[p, 0], normal[p, 1], normal[p, 2]
            along = g0 * n0 + g1 * n1 + g2 * n2
            g0, g1, g2 = (g0 - along * n0) * inv[p], (g1 - along * n1) * inv[p], \
                (g2 - along * n2) * inv[p]
            _arms(x, verts, o, m, count, p, arm, zero)
            for j in range(m if closed[p] else m - 1):
                jn = j + 1 if j + 1 < m else 0
                d0, d1, d2 = _segment(arm, part, j, jn, g0, g1, g2, half)
                s0, s1, s2 = s0 + d0, s1 + d1, s2 + d2
        _write(tot, part, o, m, s0, s1, s2, count[p])
    return value


@_kernel
def _vector_means(x, nb, n_real, w, grad, half, lo, hi):
    """Rows ``lo:hi``: the sum of the vector criterion's terms ``|t_v| / |E_v|`` over
    ``n_real`` (``terms._vector``; ``t_v`` the sum of the unit vectors along ``v``'s edges,
    ``nb`` the neighbours, ``n`` for none) and, with ``grad``, ``w_v = t_v / (|t_v| |E_v|
    n_real)``, the value's gradient with respect to ``t_v``, into ``w``."""
    n, zero, one = x.shape[0] - 1, half - half, half + half
    value = 0.0
    for i in range(lo, hi):
        t0 = t1 = t2 = zero
        deg = 0
        for k in range(nb.shape[1]):
            j = nb[i, k]
            if j < n:
                deg += 1
                v0, v1, v2 = x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2]
                sq = v0 * v0 + v1 * v1 + v2 * v2
                if sq > zero:  # a zero-length edge counts in |E_v|, with no vector
                    inv = one / np.sqrt(sq)
                    t0, t1, t2 = t0 + v0 * inv, t1 + v1 * inv, t2 + v2 * inv
        sq = t0 * t0 + t1 * t1 + t2 * t2
        s = 0.0
        if deg >= 2 and sq > zero:
            length = np.float64(np.sqrt(sq))
            value += length / deg
            s = 1 / (length * deg * n_real)
        if grad:
            w[i, 0], w[i, 1], w[i, 2] = t0 * s, t1 * s, t2 * s
    return value / n_real


@_kernel
def _vector_grad(x, nb, w, weight, add, grad, half, lo, hi):
    """Rows ``lo:hi`` of the vector criterion's gradient from ``w`` (:func:`_vector_means`):
    through each unit vector ``u = e / |e|`` of an edge ``e = x_j - x_v``,
    ``sum_j (I - u u^T) (w_j - w_v) / |e|`` (``terms._vector_jvp``), times ``weight``,
    written into ``grad`` (added to it with ``add``)."""
    n, zero, one = x.shape[0] - 1, half - half, half + half
    for i in range(lo, hi):
        g0 = g1 = g2 = zero
        for k in range(nb.shape[1]):
            j = nb[i, k]
            if j < n:
                v0, v1, v2 = x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2]
                sq = v0 * v0 + v1 * v1 + v2 * v2
                if sq > zero:
                    inv = one / np.sqrt(sq)
                    u0, u1, u2 = v0 * inv, v1 * inv, v2 * inv
                    d0, d1, d2 = w[j, 0] - w[i, 0], w[j, 1] - w[i, 1], w[j, 2] - w[i, 2]
                    along = u0 * d0 + u1 * d1 + u2 * d2
                    g0 += (d0 - along * u0) * inv
                    g1 += (d1 - along * u1) * inv
                    g2 += (d2 - along * u2) * inv
        g0, g1, g2 = weight * g0, weight * g1, weight * g2
        if add:
            g0, g1, g2 = grad[i, 0] + g0, grad[i, 1] + g1, grad[i, 2] + g2
        grad[i, 0], grad[i, 1], grad[i, 2] = g0, g1, g2
    return 0.0


@_kernel
def _gather(tot, slots, weight, add, grad, lo, hi):
    """Rows ``lo:hi`` of the gradient: ``weight`` times the sum of each vertex's slots'
    parts in ``tot``, written into ``grad`` (added to it with ``add``)."""
    for i in range(lo, hi):
        g0 = g1 = g2 = weight - weight
        for k in range(slots.shape[1]):
            s = slots[i, k]
            if s >= 0:
                g0, g1, g2 = g0 + tot[s, 0], g1 + tot[s, 1], g2 + tot[s, 2]
        g0, g1, g2 = weight * g0, weight * g1, weight * g2
        if add:
            g0, g1, g2 = grad[i, 0] + g0, grad[i, 1] + g1, grad[i, 2] + g2
        grad[i, 0], grad[i, 1], grad[i, 2] = g0, g1, g2
    return 0.0


#: The criteria with a kernel here.
KERNELS = {criteria.area: "area", criteria.bending: "bending", criteria.vector: "vector"}


def terms(fn) -> tuple | None:
    """``((kind, weight), ...)`` where ``fn`` is a weighted sum of ``area``, ``bending`` and
    ``vector`` (a ``criteria.Term`` or ``criteria.Energy``, weights concrete numbers),
    else None."""
    if not isinstance(fn, criteria.Term | criteria.Energy):
        return None
    out = []
    for t in fn._terms():
        if t.kwargs or t.fn not in KERNELS:
            return None
        out.append((KERNELS[t.fn], float(t.weight)))
    return tuple(out) or None


class HostCriterion:
    """A weighted sum of these criteria (``terms``, :func:`terms`) on the CPU for
    positions of ``dtype``, over a mesh's ``rings`` (:class:`HostRings`; for ``area`` and
    ``bending``) and its neighbours ``nb`` (``(n, d + 1)``, ``n`` for none; for
    ``vector``): :meth:`phases` (to run with other phases in one call of the threads,
    :func:`dmtjax._util.threads.in_turn`), :meth:`value_and_grad`."""

    def __init__(self, terms: tuple, rings: HostRings, nb, dtype):
        self.rings, self.nb = rings, nb
        self.dtype = np.dtype(dtype).type
        self.terms = [(kind, self.dtype(w)) for kind, w in terms]
        self.half = self.dtype(0.5)
        kinds = {kind for kind, _ in terms}
        self.count = rings.count(dtype) if kinds & {"area", "bending"} else None
        if self.count is not None:
            self.slots = rings.slots()
            self.tot = np.zeros((len(rings.verts), 3), dtype)
        if "bending" in kinds:
            self.partner = rings.partner()
            self.normal = np.zeros((len(rings.closed), 3), dtype)
            self.inv = np.zeros(len(rings.closed), dtype)
        if "vector" in kinds:
            self.w = np.zeros((rings.n + 1, 3), dtype)

    def phases(self, x, grad=None) -> tuple[list, list]:
        """The phases that compute the value at ``x`` (``(n + 1, 3)``) and, into ``grad``
        where given, its gradient; and the indices among them of the phases whose results
        give the value (:meth:`value`)."""
        r = self.rings
        ring = (x, r.offsets, r.verts, r.closed, self.count, r.longest)
        out, at = [], []
        for t, (kind, weight) in enumerate(self.terms):
            if kind == "vector":
                out.append((_vector_means, r.rows, (x, self.nb, float(r.n), self.w,
                                                    grad is not None, self.half)))
                at.append(len(out) - 1)
                if grad is not None:
                    out.append((_vector_grad, r.rows, (x, self.nb, self.w, weight, t > 0,
                                                       grad, self.half)))
                continue
            if kind == "area":
                out.append((_area, r.rings, ring + (self.tot, grad is not None, self.half)))
            else:
                out += [(_normals, r.rings, ring + (self.normal, self.inv, self.half)),
                        (_bending, r.rings, ring + (self.partner, self.normal, self.inv,
                                                    self.tot, grad is not None, self.half))]
            at.append(len(out) - 1)
            if grad is not None:
                out.append((_gather, r.rows, (self.tot, self.slots, weight, t > 0, grad)))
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
