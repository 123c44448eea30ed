"""The relaxation, FISTA, PGD and their records on the CPU, compiled with numba: the fast path
of the CPU backend for meshes prepared on the host: every :func:`dmtjax.extract_volume`
mesh, its orthoschemes and, with an unknown band, the general tetrahedra of its filled
holes (one pass, a row kind per vertex: :class:`Tables`), and :func:`dmtjax.extract`'s
Delaunay simplices; a 2D mesh as its positions with a third coordinate 0 (its triangles
lifted to that plane, :func:`_lifted`). FISTA (:class:`Accelerated`) and PGD
(:class:`Descent`) minimise the criteria with kernels in :mod:`dmtjax._criteria.host`.

Why a second implementation of the step. XLA:CPU compiles the JAX step (``neighbours.move``
with ``Orthoscheme.project``) into one loop per output coordinate, each recomputing the
centroid and the projection from strided ``(n, 3)`` columns; multi-output fusion, staging
through materialised intermediates and a structure-of-arrays layout did not change that
(measured). This pass reads each row once and takes a fraction of the XLA step's CPU
time on large meshes, and so do its records (``vector``, ``energy``).

Where it applies, :func:`dmtjax._smoothing.loop.iterate_host` runs the spine's loop around it (the
same records, stopping test and history as the compiled loop), with the state in NumPy in
place: nothing is compiled by XLA, nothing is copied between steps. (Run inside the compiled
loop as callbacks, it cost a compilation on every first call and copies at every
callback.) The arithmetic is the JAX step's, in the same order and with the
same contractions into fused multiply-adds (XLA:CPU contracts a product into the sum
that reads it; :func:`_muladd`), so that on orthoschemes Jacobi and Gauss-Seidel
positions, damped or not (and SOR's with a fixed omega), are bit for bit those of the XLA
path, on one thread or many (tested); on general simplices they agree to rounding (see
:class:`Tables`), and so does SOR's estimated omega (its quotient is summed in another
order). The records sum in float64 (the XLA path sums in the positions' dtype, so they
agree to its rounding). The XLA path stays for everything else: other devices, the
thesis' projection, differentiation, other solvers and objectives.
"""

from __future__ import annotations

import threading
import types

import jax
import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils
from numba.extending import intrinsic

from .._criteria import host as _kernels
from .._util.threads import in_parallel as _in_parallel
from .._util.threads import in_turn as _in_turn
from .._util.threads import pieces
from .neighbours import class_order_of, first_neighbors
from .projection import Orthoscheme, Prepared, Split
from .schedules import estimate_due, omega_from

# Orthoscheme rows packed per vertex (18 numbers: v0, the steps, the reciprocal sums in
# this order of (j, k)), then split (``_compact``): ``v0`` per vertex, and the other 15
# numbers as a row of a table of the distinct ones, with each vertex's row index.
_SUMS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _pack(o: Orthoscheme) -> np.ndarray:
    cols = list(o.v0) + list(o.steps) + [o.inv_sums[k] for k in _SUMS]
    base = cols[0].base  # prepared as the columns of one packed array (_prepared.prepare)
    if isinstance(base, np.ndarray) and base.shape == (len(cols[0]), len(cols)) \
            and base.flags.c_contiguous and all(
                c.base is base and c.ctypes.data == base.ctypes.data + j * base.itemsize
                and c.strides == base.strides[:1] for j, c in enumerate(cols)):
        return base
    return np.ascontiguousarray(np.stack(cols, axis=1))


def _compact(packed: np.ndarray) -> tuple:
    """The packed rows ``(n, 18)`` as ``(v0 (n, 3), code (n,) int32, table (m, 15))``, the
    table's rows the distinct ones in order of first appearance.

    Why. On a lattice the steps and their sums take a few values only (74 distinct rows
    among MNI152's 1.5M vertices, 236 on the EPI: the float rounding of corner
    differences), and the table stays in cache. At 1.5M vertices the packed rows were
    half the bytes a relaxation step reads from memory, and the step is faster this way;
    the arithmetic and its values are the same."""
    rest = packed[:, 3:]  # a view: its rows are read once, here
    code, first = _distinct_rows(rest.view(np.uint32 if rest.itemsize == 4 else np.uint64))
    return np.ascontiguousarray(packed[:, :3]), code, np.ascontiguousarray(rest[first])


@numba.njit(cache=True, nogil=True)
def _distinct_rows(b):
    """Each row's index among the distinct rows of ``b`` ``(n, w)`` (unsigned integers:
    the bits of the numbers), in order of first appearance, and the first row of each (a
    hash table, grown as the distinct rows come: few of them stay in cache)."""
    n, w = b.shape
    code = np.empty(n, np.int32)
    first = np.empty(n, np.int64)
    hashes = np.empty(n, np.uint64)
    slots = np.full(1024, -1, np.int64)
    m = 0
    for i in range(n):
        h = np.uint64(0)
        for k in range(w):
            h = (h ^ np.uint64(b[i, k])) * np.uint64(0x9E3779B97F4A7C15)
        h ^= h >> np.uint64(29)
        mask = np.uint64(len(slots) - 1)
        s = h & mask
        while True:
            r = slots[s]
            if r < 0:
                break
            if hashes[r] == h:
                f = first[r]
                same = True
                for k in range(w):
                    same &= b[f, k] == b[i, k]
                if same:
                    break
            s = (s + np.uint64(1)) & mask
        if r >= 0:
            code[i] = r
            continue
        code[i], first[m], hashes[m] = m, i, h
        slots[s] = m
        m += 1
        if 2 * m > len(slots):  # rehash into twice the slots
            slots = np.full(2 * len(slots), -1, np.int64)
            mask = np.uint64(len(slots) - 1)
            for r in range(m):
                s = hashes[r] & mask
                while slots[s] >= 0:
                    s = (s + np.uint64(1)) & mask
                slots[s] = r
    return code, first[:m]


@intrinsic
def _muladd(typingctx, a, b, c):
    """``a * b + c`` as XLA:CPU computes it where it contracts a multiply into the add that
    reads it (its LLVM target allows floating-point op fusion): one fused multiply-add
    where the machine has fast ones (LLVM's ``fmuladd``), else a product and a sum."""
    def codegen(context, builder, sig, args):
        ty = args[0].type
        name = "llvm.fmuladd.f32" if ty == ir.FloatType() else "llvm.fmuladd.f64"
        return builder.call(cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ty, [ty] * 3), name), args)
    return a(a, a, a), codegen


@numba.njit(forceinline=True)
def _facet(lj, gj0, gj1, gj2, la, ga0, ga1, ga2, lb, gb0, gb1, gb2, lc, gc0, gc1, gc2,
           zero):
    """Facet ``j`` of :func:`_general` (``l``: barycentric coordinates, ``g``: their
    gradients; ``a, b, c`` the other three), for a point with ``l_j < 0``: whether its
    projection onto the facet's plane lands in the facet, and the multiple ``s`` of
    ``g_j`` that projection moves by."""
    s = lj / (gj0 * gj0 + gj1 * gj1 + gj2 * gj2)
    ok = la - s * (ga0 * gj0 + ga1 * gj1 + ga2 * gj2) >= zero \
        and lb - s * (gb0 * gj0 + gb1 * gj1 + gb2 * gj2) >= zero \
        and lc - s * (gc0 * gj0 + gc1 * gj1 + gc2 * gj2) >= zero
    return ok, s


@numba.njit(forceinline=True)
def _edge(r0, r1, r2, a0, a1, a2, b0, b1, b2, one, zero):
    """The clamped projection of ``r`` onto the edge ``a b`` of :func:`_general`: its
    squared distance and the point."""
    v0, v1, v2 = b0 - a0, b1 - a1, b2 - a2
    q0, q1, q2 = r0 - a0, r1 - a1, r2 - a2
    vv = v0 * v0 + v1 * v1 + v2 * v2  # 0 only in a lifted triangle (_lifted): its corner a
    t = (q0 * v0 + q1 * v1 + q2 * v2) / vv if vv > zero else zero
    t = t if t < one else one
    t = t if t > zero else zero
    e0, e1, e2 = q0 - t * v0, q1 - t * v1, q2 - t * v2
    return e0 * e0 + e1 * e1 + e2 * e2, a0 + t * v0, a1 + t * v1, a2 + t * v2


@numba.njit(nogil=True, _nrt=False)
def _edges(r0, r1, r2, g, k, l0, l1, l2, l3, one, zero):
    """The edge part of :func:`_general` (``r`` relative to corner 0, ``l`` its
    barycentric coordinates): the closest point of the edges, relative to corner 0. (A
    function of its own, called: the facets' part is inlined into the steps.)"""
    # Edges (and with them corners), corner 0 at the origin, in itertools.combinations'
    # order, a later one taken only if strictly nearer; only the edges of facets with
    # l_c < 0 (edge a b: c, d the other corners): the closest point y lies on such an
    # edge, since x - y = -(alpha g_c + beta g_d), alpha, beta >= 0, at a point of edge
    # a b, so alpha l_c(x) + beta l_d(x) = -|alpha g_c + beta g_d|^2 < 0 (at a corner the
    # same with three facets). Dropping the others changes no result but by rounding.
    u0, u1, u2, v0, v1, v2, w0, w1, w2 = (g[k, 0], g[k, 1], g[k, 2], g[k, 3], g[k, 4],
                                          g[k, 5], g[k, 6], g[k, 7], g[k, 8])
    n0, n1, n2, n3 = l0 < zero, l1 < zero, l2 < zero, l3 < zero
    best = y0 = y1 = y2 = zero
    found = False
    for e in range(6):
        if e == 0 and (n2 or n3):
            d, z0, z1, z2 = _edge(r0, r1, r2, zero, zero, zero, u0, u1, u2, one, zero)
        elif e == 1 and (n1 or n3):
            d, z0, z1, z2 = _edge(r0, r1, r2, zero, zero, zero, v0, v1, v2, one, zero)
        elif e == 2 and (n1 or n2):
            d, z0, z1, z2 = _edge(r0, r1, r2, zero, zero, zero, w0, w1, w2, one, zero)
        elif e == 3 and (n0 or n3):
            d, z0, z1, z2 = _edge(r0, r1, r2, u0, u1, u2, v0, v1, v2, one, zero)
        elif e == 4 and (n0 or n2):
            d, z0, z1, z2 = _edge(r0, r1, r2, u0, u1, u2, w0, w1, w2, one, zero)
        elif e == 5 and (n0 or n1):
            d, z0, z1, z2 = _edge(r0, r1, r2, v0, v1, v2, w0, w1, w2, one, zero)
        else:
            continue
        if not found or d < best:
            best, y0, y1, y2, found = d, z0, z1, z2, True
    return y0, y1, y2


def _general(t0, t1, t2, c00, c01, c02, g, k, one, zero):
    """``Prepared.project`` of one point into general simplex ``k`` of the table ``g`` (per
    row its corners 1..3 relative to corner 0 at ``c0``, then the inverse edge matrix,
    row-major), the same operations in the same order, not contracted (see :class:`Tables`
    on what XLA contracts there): a point inside comes back as it is; else the first facet
    whose plane's projection lands in it; else the nearest clamped edge projection, the
    first of equals. Only the candidates that can hold the closest point are tried: the
    same result but by rounding. (Compiled twice, :func:`_projection`.)"""
    r0, r1, r2 = t0 - c00, t1 - c01, t2 - c02
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = (g[k, 9], g[k, 10], g[k, 11], g[k, 12],
                                                   g[k, 13], g[k, 14], g[k, 15], g[k, 16],
                                                   g[k, 17])
    h0, h1, h2 = -(i00 + i10 + i20), -(i01 + i11 + i21), -(i02 + i12 + i22)  # lam_0's
    l1 = i00 * r0 + i01 * r1 + i02 * r2
    l2 = i10 * r0 + i11 * r1 + i12 * r2
    l3 = i20 * r0 + i21 * r1 + i22 * r2
    l0 = one - (l1 + l2 + l3)
    if l0 >= zero and l1 >= zero and l2 >= zero and l3 >= zero:
        return t0, t1, t2
    # The facets with l_j < 0 in turn (their gradient first, then the other three): no
    # other can hold the projection (Prepared.project's test ``l_j < 0``).
    if l0 < zero:
        ok, s = _facet(l0, h0, h1, h2, l1, i00, i01, i02, l2, i10, i11, i12, l3, i20, i21,
                       i22, zero)
        if ok:
            return (r0 - s * h0) + c00, (r1 - s * h1) + c01, (r2 - s * h2) + c02
    if l1 < zero:
        ok, s = _facet(l1, i00, i01, i02, l0, h0, h1, h2, l2, i10, i11, i12, l3, i20, i21,
                       i22, zero)
        if ok:
            return (r0 - s * i00) + c00, (r1 - s * i01) + c01, (r2 - s * i02) + c02
    if l2 < zero:
        ok, s = _facet(l2, i10, i11, i12, l0, h0, h1, h2, l1, i00, i01, i02, l3, i20, i21,
                       i22, zero)
        if ok:
            return (r0 - s * i10) + c00, (r1 - s * i11) + c01, (r2 - s * i12) + c02
    if l3 < zero:
        ok, s = _facet(l3, i20, i21, i22, l0, h0, h1, h2, l1, i00, i01, i02, l2, i10, i11,
                       i12, zero)
        if ok:
            return (r0 - s * i20) + c00, (r1 - s * i21) + c01, (r2 - s * i22) + c02
    y0, y1, y2 = _edges(r0, r1, r2, g, k, l0, l1, l2, l3, one, zero)
    return y0 + c00, y1 + c01, y2 + c02


# The general projection inlined into the steps (called from them, as a function of its
# own, the band's steps took longer), called elsewhere (inlined everywhere, the kernels
# took four times as long to compile).
#
# The functions of a step are inlined by LLVM (``forceinline``: its alwaysinline
# attribute), not by numba, and take no reference counts (``_nrt=False``: they only read
# and write arrays they are given). The same code, the same bits, but inlined by numba
# (``inline="always"``, which copies and retypes their IR at each site) the steps took half
# as long again and their cold compile nearly twice as long; inlined by LLVM with
# reference counts, the steps took 1.5-2 times as long.
_general_inlined = numba.njit(forceinline=True, _nrt=False)(_general)
_general_called = numba.njit(nogil=True, _nrt=False)(_general)


def _projection(general):
    """:func:`_project` with ``general`` (a compilation of :func:`_general`)."""
    @numba.njit(forceinline=True, _nrt=False)
    def project(t0, t1, t2, v, code, o, g, i, one, zero):
        """The exact projection of one point into row ``i``'s simplex (:class:`Tables`' ``(v,
        code, o, g)``; ``one``, ``zero`` in their dtype): for an orthoscheme
        ``Orthoscheme.project``, the same operations in the same order (with XLA's
        contractions, :func:`_muladd`), else :func:`_general`. (Arrays are indexed, not sliced
        nor unpacked from a tuple, in the loops: in a function with reference counts, each
        view or unpacking costs atomic ones, which threads then contend for.)"""
        c = code[i]
        if c < 0:
            return general(t0, t1, t2, v[i, 0], v[i, 1], v[i, 2], g, -1 - c, one, zero)
        r0, r1, r2 = t0 - v[i, 0], t1 - v[i, 1], t2 - v[i, 2]
        p0 = _muladd(r2, o[c, 2], _muladd(r0, o[c, 0], r1 * o[c, 1]))
        p1 = _muladd(r2, o[c, 5], _muladd(r0, o[c, 3], r1 * o[c, 4]))
        p2 = _muladd(r2, o[c, 8], _muladd(r0, o[c, 6], r1 * o[c, 7]))
        m00, m11, m22 = p0 * o[c, 9], p1 * o[c, 12], p2 * o[c, 14]
        if m00 <= one and m22 >= zero and m00 >= m11 and m11 >= m22:
            return t0, t1, t2
        m01, m02, m12 = (p0 + p1) * o[c, 10], (p0 + p1 + p2) * o[c, 11], (p1 + p2) * o[c, 13]
        # z_i = min over j <= i of max over k >= i of mean(j..k), clipped to [0, 1]; a
        # comparison picks as _prepared._where_max / _where_min do.
        h = m00 if m00 > m01 else m01
        z0 = h if h > m02 else m02
        a = m01 if m01 > m02 else m02
        b = m11 if m11 > m12 else m12
        z1 = b if b < a else a
        z2 = m12 if m12 < m02 else m02
        z2 = m22 if m22 < z2 else z2
        z0 = z0 if z0 < one else one
        z0 = z0 if z0 > zero else zero
        z1 = z1 if z1 < one else one
        z1 = z1 if z1 > zero else zero
        z2 = z2 if z2 < one else one
        z2 = z2 if z2 > zero else zero
        return (v[i, 0] + _muladd(z2, o[c, 6], _muladd(z0, o[c, 0], z1 * o[c, 3])),
                v[i, 1] + _muladd(z2, o[c, 7], _muladd(z0, o[c, 1], z1 * o[c, 4])),
                v[i, 2] + _muladd(z2, o[c, 8], _muladd(z0, o[c, 2], z1 * o[c, 5])))
    return project


_project = _projection(_general_called)
_project_inlined = _projection(_general_inlined)


@numba.njit(forceinline=True, _nrt=False)
def _move(src, i, nb, inv_cnt, v, code, o, g, omega, over, one, zero):
    """Row ``i``'s new position: its neighbours' centroid in ``src`` (rows ``n + 1``, the
    last zero; ``nb`` is ``n`` for none), moved ``omega`` of the way from its ``src``
    position if ``over``, into its simplex; ``inv_cnt`` 0 for a row without neighbours
    (it stays).

    The sum adds the zero row for a missing neighbour instead of testing for one: in
    class order the test is taken at random (3 or 4 neighbours), and a Jacobi step there
    took longer; the sum is the same, as the XLA path adds its zero row too. In mesh
    order the branch-free sum is faster too."""
    x0, x1, x2 = src[i, 0], src[i, 1], src[i, 2]
    s0 = s1 = s2 = zero
    for k in range(nb.shape[1]):
        j = nb[i, k]
        s0 += src[j, 0]
        s1 += src[j, 1]
        s2 += src[j, 2]
    # One projection, whichever the target: with two inlined copies of it the step took
    # several times as long.
    # Damped, ``x + omega * (s * w - x)`` with both of XLA's contractions.
    w = inv_cnt[i]
    if w > zero and over:
        t0 = _muladd(omega, _muladd(s0, w, -x0), x0)
        t1 = _muladd(omega, _muladd(s1, w, -x1), x1)
        t2 = _muladd(omega, _muladd(s2, w, -x2), x2)
    elif w > zero:
        t0, t1, t2 = s0 * w, s1 * w, s2 * w
    else:
        t0, t1, t2 = x0, x1, x2
    return _project_inlined(t0, t1, t2, v, code, o, g, i, one, zero)


@numba.njit(cache=True, nogil=True)
def _sweep(src, dst, nb, inv_cnt, ortho, step, over, one, zero, lo, hi):
    """Rows ``lo:hi`` of ``dst`` moved (:func:`_move`) with ``omega = step[0]``. ``src is
    dst`` is a Gauss-Seidel class (no two rows of it neighbours). ``step`` ``(1,)``,
    ``one``, ``zero``: of the positions' dtype (``step`` an array, so that a decision
    between two phases of ``threads.in_turn`` can set it). (With the records fused into
    the step, each row's terms from the positions the step reads, a record still took
    nearly its own pass's time: its square roots and divisions, not its reads, are its
    time.)"""
    v, code, o, g = ortho
    omega = step[0]
    for i in range(lo, hi):
        dst[i, 0], dst[i, 1], dst[i, 2] = _move(src, i, nb, inv_cnt, v, code, o, g, omega,
                                                over, one, zero)
    return 0.0, 0.0, 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _sweep_estimate(x, d, start, nb, inv_cnt, ortho, step, one, zero, lo, hi):
    """:func:`neighbours` of the rows ``lo:hi`` of a class that starts at row ``start``, in
    place and over-relaxed, with the Rayleigh quotient's sums of this step ``d``
    (``SOR._quotient``) in float64: ``deg d.d`` over the rows, and ``2 d_i.d_j`` for each
    neighbour ``j`` in an earlier class (every edge counts once, from its later end: the
    sum of ``d.(neighbour sum of d)`` once all classes are swept). ``d`` keeps each
    row's move (rows ``n + 1`` as ``x``, the last zero).

    The neighbours' moves are summed in a second loop over the rows, after they have
    moved: in the moving loop, the step's own gather in front of them, the estimate step
    took longer than this way. (With the
    degrees read from an array, or ``d`` kept only where a later class reads it, it
    took the same.)"""
    dd = dnd = 0.0
    n = x.shape[0] - 1
    v, code, o, g = ortho
    omega = step[0]
    for i in range(lo, hi):
        a0, a1, a2 = x[i, 0], x[i, 1], x[i, 2]
        b0, b1, b2 = _move(x, i, nb, inv_cnt, v, code, o, g, omega, True, one, zero)
        x[i, 0], x[i, 1], x[i, 2] = b0, b1, b2
        d0, d1, d2 = b0 - a0, b1 - a1, b2 - a2
        d[i, 0], d[i, 1], d[i, 2] = d0, d1, d2
        deg = 0
        for k in range(nb.shape[1]):
            deg += nb[i, k] < n
        dd += deg * (np.float64(d0) * d0 + np.float64(d1) * d1 + np.float64(d2) * d2)
    if start > 0:  # (the first class has no earlier one)
        for i in range(lo, hi):
            s0 = s1 = s2 = zero
            for k in range(nb.shape[1]):
                j = nb[i, k]
                j = j if j < start else n  # the zero row: no branch
                s0 += d[j, 0]
                s1 += d[j, 1]
                s2 += d[j, 2]
            dnd += 2 * (d[i, 0] * s0 + d[i, 1] * s1 + d[i, 2] * s2)
    return dd, dnd, 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _records(x, nb, ortho, weight, step, objective, given, one, zero, lo, hi):
    """Over rows ``lo:hi``, float64 sums of the energy and the vector criterion (times the
    vertex count) and, with ``objective`` (1: the energy times ``weight``; 2: the
    objective whose gradient is ``given``, ``(n + 1, 3)``), the stationarity residual's
    max (of the gradient step ``step``), the Frank-Wolfe gap and the gradient's max (see
    ``optimize.Diagnostics``). Each row's
    terms are computed in the positions' dtype, as the XLA path computes them (in float32,
    faster than float64 arithmetic; ``v + v``, not ``2 * v``, which numba computes in
    float64, slowing a float32 record with the objective), and summed in float64. (``x``
    has ``n + 1`` rows, as in :func:`_move`; without the branches here, a missing
    neighbour read as the row itself, a record took longer.)"""
    n = x.shape[0] - 1
    energy = vec = gap = 0.0
    res = most = zero
    v, code, o, gt = ortho
    for i in range(lo, hi):
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        t0 = t1 = t2 = g0 = g1 = g2 = e = zero
        deg = 0
        for k in range(nb.shape[1]):
            j = nb[i, k]
            if j < n:
                deg += 1
                v0, v1, v2 = x[j, 0] - x0, x[j, 1] - x1, x[j, 2] - x2
                sq = v0 * v0 + v1 * v1 + v2 * v2
                e += sq
                if objective == 1:  # (a test the compiler takes out of the loops)
                    g0, g1, g2 = g0 - (v0 + v0), g1 - (v1 + v1), g2 - (v2 + v2)
                if sq > 0:
                    inv = one / np.sqrt(sq)
                    t0, t1, t2 = t0 + v0 * inv, t1 + v1 * inv, t2 + v2 * inv
        energy += 0.5 * np.float64(e)
        if deg >= 2:
            vec += np.sqrt(np.float64(t0 * t0 + t1 * t1 + t2 * t2)) / deg
        if objective:
            if objective == 1:
                g0, g1, g2 = g0 * weight, g1 * weight, g2 * weight
            else:
                g0, g1, g2 = given[i, 0], given[i, 1], given[i, 2]
            most = max(most, abs(g0), abs(g1), abs(g2))
            p0, p1, p2 = _project(x0 - step * g0, x1 - step * g1, x2 - step * g2, v, code,
                                  o, gt, i, one, zero)
            res = max(res, abs(x0 - p0), abs(x1 - p1), abs(x2 - p2))
            # g . (x - v) at the corner v minimising g . v: the path's partial sums.
            # (a general simplex: corner 0 plus the least of 0 and its other corners')
            c = code[i]
            dot = g0 * v[i, 0] + g1 * v[i, 1] + g2 * v[i, 2]
            low = dot
            rel = zero
            for k in range(3):
                if c >= 0:
                    dot += g0 * o[c, 3 * k] + g1 * o[c, 1 + 3 * k] + g2 * o[c, 2 + 3 * k]
                    low = min(low, dot)
                else:
                    a = -1 - c
                    rel = min(rel, g0 * gt[a, 3 * k] + g1 * gt[a, 1 + 3 * k]
                              + g2 * gt[a, 2 + 3 * k])
            low += rel
            gap += np.float64(g0 * x0 + g1 * x1 + g2 * x2 - low)
    return energy, vec, np.float64(res), gap, np.float64(most)


def _sums(parts):
    """The partial results of :func:`_sweep_estimate` combined."""
    e, v, r, g = zip(*parts)
    return sum(e), sum(v), max(r), sum(g)


def _lifted(p):
    """A part of a 2D projection (``Orthoscheme`` or ``Prepared``, NumPy) as a 3D one, flat
    in ``z = 0``, whose projection of a point with ``z = 0`` is the 2D projection with
    ``z = 0``: the passes here then run a 2D mesh as its positions with a third coordinate
    0, which every step, gradient and record keeps (each product with it is 0, and adds
    nothing). The third step (an orthoscheme's; a general simplex' corner 3 and the last
    row of its inverse) is zero. An orthoscheme's reciprocal sums through the third step
    are half the second's: its mean is 0 (``p_2 = 0``), and the means ``m_02``,
    ``m_12`` have the signs of ``m_01``, ``m_11`` and no larger magnitude, so the min-max
    gives the 2D ``z_0``, ``z_1`` after clipping, bit for bit, and ``z_2 = 0``. A general
    one's facet 3 is never crossed (its ``l_3 = 0``), its facets 0-2 move in the plane,
    and of its edges those to corner 3 (at corner 0) give their first corners
    (:func:`_edge`)."""
    if p.dim == 3:
        return p
    if isinstance(p, Orthoscheme):
        zero = np.zeros_like(p.v0[0])
        (a0, a1, b0, b1), inv = p.steps, p.inv_sums
        return Orthoscheme(
            (*p.v0, zero), (a0, a1, zero, b0, b1, zero, zero, zero, zero),
            {**inv, (0, 2): inv[0, 1] * 0.5, (1, 2): inv[1, 1] * 0.5,
             (2, 2): np.ones_like(zero)}, 3)
    zero = np.zeros_like(p.c0[0])
    (u0, u1, v0, v1), (i00, i01, i10, i11) = p.rel, p.inv
    return Prepared((*p.c0, zero), (u0, u1, zero, v0, v1, zero, zero, zero, zero),
                    (i00, i01, zero, i10, i11, zero, zero, zero, zero), 3)


def _parts(projection) -> tuple:
    """The parts of a projection and the rows of each."""
    return (projection.parts, projection.index) if isinstance(projection, Split) \
        else ((projection,), (slice(None),))


def mean_edge(projection) -> float:
    """``Problem.mean_edge`` of a projection prepared on the host: the mean length of its
    simplices' edges from their corner 0 (an orthoscheme's: its path's first), summed in
    float64."""
    total, count = 0.0, 0
    for p in _parts(projection)[0]:
        d, path = p.dim, isinstance(p, Orthoscheme)
        cols, corner = p.steps if path else p.rel, 0.0
        for k in range(d):  # corner k + 1 relative to corner 0: a path's partial sums
            edge = np.stack(cols[k * d:(k + 1) * d], axis=1).astype(np.float64)
            corner = corner + edge if path else edge
            total += float(np.sqrt(np.einsum("nd,nd->n", corner, corner)).sum())
            count += len(edge)
    return total / count if count else 1.0


def _rows(projection) -> tuple:
    """The simplices of a projection (``projection.prepare``'s) as one row kind
    per vertex: ``(v (n, 3), code (n,) int32, o (m, 15), g (k, 18))``. An orthoscheme row
    has ``v`` its first corner and ``code`` its row of ``o`` (:func:`_compact`); a general
    one ``v`` its corner 0 and ``code = -1 - j`` for row ``j`` of ``g`` (``Prepared``'s
    other corners relative to corner 0, then its inverse edge matrix)."""
    parts, index = _parts(projection)
    parts = [_lifted(p) for p in parts]
    first = [np.asarray((p.v0 if isinstance(p, Orthoscheme) else p.c0)[0]) for p in parts]
    v = np.empty((sum(map(len, first)), 3), first[0].dtype)
    code = np.empty(len(v), np.int32)
    o, g = np.zeros((0, 15), v.dtype), np.zeros((0, 18), v.dtype)
    for p, rows in zip(parts, index):
        if isinstance(p, Orthoscheme):
            v[rows], code[rows], o = _compact(_pack(p))
        else:
            v[rows] = np.stack(p.c0, axis=1)
            g = np.ascontiguousarray(np.stack(p.rel + p.inv, axis=1), v.dtype)
            code[rows] = -1 - np.arange(len(g), dtype=np.int32)
    return v, code, o, g


class Tables:
    """What the host pass needs of one prepared mesh: neighbours (``n`` for none), the
    reciprocal counts (0 for a vertex without neighbours), the simplices (:func:`_rows`),
    in mesh order and (for Gauss-Seidel, built on first use) in class order; the rings
    (:meth:`rings`) and the shrunk simplices' mean edge (``Problem.mean_edge``), for
    :class:`Accelerated`.

    Orthoscheme rows, and the relaxation's damping, are computed as the XLA path's step
    is, contractions into fused multiply-adds included (:func:`_muladd`): positions bit
    for bit those of the XLA path. General rows (:func:`_general`) are not contracted:
    XLA:CPU contracts a product into the sum that reads it where that product has no
    other use inside the loop it emits, and it splits that projection into loops and
    per-coordinate branches by its own fusion decisions, so the contractions there are
    not fixed by the operations. On those rows (and, through the neighbour sums, on the
    rows they reach) the two paths agree to rounding (tested)."""

    def __init__(self, nb, inv_cnt, projection, colour, rings=None, mean_edge=1.0):
        self.nb, self.inv_cnt = first_neighbors(nb).astype(np.int32), inv_cnt
        self.dim = _parts(projection)[0][0].dim  # 2: run with z = 0 (_lifted)
        self.ortho = _rows(projection)  # (v, code, o, g)
        self._colour = colour  # () -> the colouring (_sweep.colouring's)
        self._rings, self.mean_edge = rings, mean_edge
        self._class_order = None
        self._lock = threading.Lock()

    def rings(self):
        """The mesh's rings for the criteria's kernels (``dmtjax._criteria.host.HostRings``,
        built on first use by the ``rings`` given)."""
        with self._lock:
            if not isinstance(self._rings, _kernels.HostRings):
                self._rings = self._rings()
            return self._rings

    def class_order(self) -> types.SimpleNamespace:
        """The tables in class order (class ``c`` the rows ``bounds[c]:bounds[c + 1]``):
        ``order`` (class order -> mesh index), ``inverse``, ``nb``, ``inv_cnt``,
        ``ortho``, ``bounds`` and ``ranges`` (per class its :func:`threads.pieces`).
        (Laid out tile by tile of the mesh instead, a class a range per tile, or with the
        positions in mesh order, the steps took the same time or longer: measured.)"""
        with self._lock:
            if self._class_order is None:
                order, inverse, table, bounds = class_order_of(self.nb, self._colour())
                self._class_order = types.SimpleNamespace(
                    order=order, inverse=inverse, nb=table.astype(np.int32),
                    inv_cnt=self.inv_cnt[order],
                    ortho=(self.ortho[0][order], self.ortho[1][order]) + self.ortho[2:],
                    bounds=bounds, ranges=[pieces(a, b) for a, b in zip(bounds[:-1], bounds[1:])])
            return self._class_order


def eligible(mesh, projection) -> bool:
    """Whether the host pass can run on the mesh: 2D or 3D, the projection prepared on the
    host (orthoschemes, general simplices or both: not traced). (Whether it should, beside
    JAX's loop, is :func:`dmtjax._smoothing.optimize.plan`'s to decide.)"""
    parts = _parts(projection)[0]
    return (mesh.dim in (2, 3) and mesh.n_vertices > 0
            and all(isinstance(p, Orthoscheme | Prepared) for p in parts)
            and all(isinstance(a, np.ndarray) for a in jax.tree.leaves(projection)))


@numba.njit(cache=True, nogil=True)
def _project_rows(x, ortho, one, zero, lo, hi):
    v, code, o, g = ortho
    for i in range(lo, hi):
        x[i, 0], x[i, 1], x[i, 2] = _project(x[i, 0], x[i, 1], x[i, 2], v, code, o, g, i,
                                             one, zero)
    return 0.0, 0.0, 0.0, 0.0


def project(tables: Tables, x: np.ndarray) -> np.ndarray:
    """``(n, d)`` positions (mesh order) projected into the shrunk simplices: a copy."""
    out = Pass.padded(x)
    _in_parallel(_project_rows, pieces(0, len(x)), out, tables.ortho, x.dtype.type(1),
                 x.dtype.type(0))
    return out[:len(x), :x.shape[1]]


class Pass:
    """A solver's run on the host, one state in place: positions ``x`` in the pass' row
    order (:meth:`padded`: ``n + 1`` rows, the last zero), the tables in that order
    (``nb``, ``inv_cnt``, ``ortho``), ``step_size``. Subclasses take ``steps(m)``."""

    def __init__(self, tables: Tables, x0: np.ndarray, class_order: bool, step_size):
        self.n = n = len(x0)
        self.tables, self._recorded = tables, {}
        self.classes = tables.class_order() if class_order else None
        c = self.classes if class_order else tables
        self.nb, self.inv_cnt, self.ortho = c.nb, c.inv_cnt, c.ortho
        self.x = self.padded(x0 if self.classes is None else x0[self.classes.order])
        self.one, self.zero = self.x.dtype.type(1), self.x.dtype.type(0)
        self.rows = pieces(0, n)
        self.step = np.array([step_size], self.x.dtype)  # omega, read by the kernels

    @staticmethod
    def padded(x: np.ndarray) -> np.ndarray:
        """``(n, d)`` rows as an ``(n + 1, 3)`` array, the last row zero: the row that
        the neighbour tables' ``n`` (none) reads (:func:`_move`); a 2D mesh's third
        coordinate 0 (:func:`_lifted`)."""
        out = np.zeros((len(x) + 1, 3), x.dtype)
        out[:-1, :x.shape[1]] = x
        return out

    @property
    def step_size(self):
        """The relaxation factor omega of the last step (of the positions' dtype)."""
        return self.step[0]

    def positions(self) -> np.ndarray:
        """The positions in mesh order ``(n, d)``."""
        x = self.x[:self.n] if self.classes is None else self.x[self.classes.inverse]
        return x[:, :self.tables.dim]

    def records(self, weight=None, step=1.0, given=None) -> tuple:
        """``(energy, vector, residual max, gap, gradient max)`` at the positions, summed
        in float64 (in the pass' row order); the last three of ``weight * energy`` (None:
        0), or of the objective whose gradient at the positions is ``given`` (``(n + 1,
        3)``), the residual of the gradient step ``step``."""
        dtype = self.x.dtype.type
        mode = 0 if weight is None and given is None else 1 if given is None else 2
        e, v, r, g, m = zip(*_in_parallel(
            _records, self.rows, self.x, self.nb, self.ortho,
            dtype(1.0 if weight is None else weight), dtype(step), mode,
            self.x[:1] if given is None else given, self.one, self.zero))
        return sum(e), sum(v) / max(self.n, 1), max(r), sum(g), max(m)

    def value(self, terms) -> float:
        """A weighted sum of ``area`` and ``bending`` (``terms``, as
        ``dmtjax._criteria.host.terms`` gives it) at the positions."""
        x = self.x if self.classes is None else self.padded(self.positions())
        if terms not in self._recorded:  # its buffers, allocated once per run
            self._recorded[terms] = _kernels.HostCriterion(
                terms, self.tables.rings(), self.tables.nb, x.dtype, self.tables.dim)
        return self._recorded[terms].value_and_grad(x)

    def diagnostics(self, weight, step=1.0) -> tuple:
        """``(objective, energy, vector, residual max, gap, gradient max)`` (as
        :meth:`records`) of the objective ``weight`` times the energy."""
        e, v, r, g, m = self.records(weight, step)
        return weight * e, e, v, r, g, m

    def _class_sweeps(self, over: bool) -> list:
        """The phases (``threads.in_turn``) of one Gauss-Seidel step: one class after
        the other, in place."""
        tail = (self.nb, self.inv_cnt, self.ortho, self.step, over, self.one, self.zero)
        return [(_sweep, r, (self.x, self.x) + tail) for r in self.classes.ranges]


class Relaxation(Pass):
    """:class:`dmtjax.solvers.Relax` (exact projection) on the host."""

    def __init__(self, tables: Tables, x0, schedule: str, relaxation: float):
        super().__init__(tables, x0, schedule != "jacobi", relaxation)
        self.over = relaxation != 1.0

    def steps(self, m: int) -> None:
        """``m`` steps in one call of the threads (``threads.in_turn``): Jacobi (all rows
        from the last positions) without classes, else Gauss-Seidel."""
        if m == 0:
            return
        if self.classes is not None:
            _in_turn(self._class_sweeps(self.over) * m)
            return
        # Two buffers in turn: a new array per step would be new pages to fault in.
        out = getattr(self, "_spare", None)
        bufs = (self.x, np.zeros_like(self.x) if out is None else out)
        tail = (self.nb, self.inv_cnt, self.ortho, self.step, self.over, self.one, self.zero)
        _in_turn([(_sweep, self.rows, (bufs[k % 2], bufs[1 - k % 2]) + tail)
                  for k in range(m)])
        self.x, self._spare = bufs[m % 2], bufs[1 - m % 2]


class SuccessiveOverRelaxation(Pass):
    """:class:`dmtjax.solvers.SOR` on the host: its ``step``, omega's estimate included.
    The Rayleigh quotient of a step is summed while the step is taken
    (:func:`_sweep_estimate`, in float64) rather than in a pass of its own after it, and
    omega is set from it between two phases of the same call of the threads: all the
    steps between two records go to them at once."""

    def __init__(self, tables: Tables, x0, solver):
        omega = 1.0 if solver.relaxation is None else solver.relaxation
        super().__init__(tables, x0, True, omega)
        self.estimate = solver.relaxation is None
        self.scale = self.x.dtype.type(solver.quotient_scale)
        self.most = self.x.dtype.type(solver.max_relaxation)
        self.quotient, self.count = self.x.dtype.type(np.inf), 0
        self.moves = np.zeros_like(self.x) if self.estimate else None

    def _omega(self) -> None:
        """omega from the smallest quotient so far (``SOR.step``'s ``omega_from``)."""
        self.step[0] = omega_from(self.quotient, self.scale, self.most, np)

    def _estimated(self, results: list, more: bool) -> None:
        """After an estimate step, its classes the last of ``results``: the quotient (the
        next step's estimate is this step's) and, if ``more`` steps follow in the call,
        their omega (else the last step's stays, as the state's ``step_size``)."""
        parts = [t for part in results[-len(self.classes.ranges):] for t in part]
        dd, dnd, _, _ = _sums(parts)
        if dd > 0:
            self.quotient = min(self.quotient, self.x.dtype.type((dd - dnd) / dd))
        if more:
            self._omega()

    def steps(self, m: int) -> None:
        if self.estimate:
            self._omega()
        c, phases, end = self.classes, [], self.count + m
        for k in range(self.count + 1, end + 1):
            if not (self.estimate and estimate_due(k, np)):
                phases += self._class_sweeps(True)
                continue
            phases += [(_sweep_estimate, r, (self.x, self.moves, start, self.nb,
                                             self.inv_cnt, self.ortho, self.step, self.one,
                                             self.zero))
                       for start, r in zip(c.bounds, c.ranges)]
            phases.append((self._estimated, None, (k < end,)))
        if phases:
            _in_turn(phases)
        self.count += m


@numba.njit(cache=True, nogil=True, error_model="numpy")  # (no test per division)
def _trial(y, g, metric, lip, x, trial, ortho, one, zero, lo, hi):
    """Rows ``lo:hi`` of FISTA's trial ``P(y - g / (D L))`` (``metric`` D, ``lip`` ``[L]``)
    into ``trial``; float64 sums of ``dx D dx``, ``g . dx`` and ``(y - trial) . (trial -
    x)`` (``dx = trial - y``), as ``FISTA.step``'s."""
    v, code, o, gt = ortho
    dd = slope = turn = 0.0
    for i in range(lo, hi):
        d = metric[i] * lip[0]
        y0, y1, y2 = y[i, 0], y[i, 1], y[i, 2]
        p0, p1, p2 = _project(y0 - g[i, 0] / d, y1 - g[i, 1] / d, y2 - g[i, 2] / d, v, code,
                              o, gt, i, one, zero)
        trial[i, 0], trial[i, 1], trial[i, 2] = p0, p1, p2
        d0, d1, d2 = p0 - y0, p1 - y1, p2 - y2
        dd += np.float64(d0 * metric[i] * d0 + d1 * metric[i] * d1 + d2 * metric[i] * d2)
        slope += np.float64(g[i, 0] * d0 + g[i, 1] * d1 + g[i, 2] * d2)
        turn += np.float64(-d0 * (p0 - x[i, 0]) - d1 * (p1 - x[i, 1]) - d2 * (p2 - x[i, 2]))
    return dd, slope, turn


# Over the rows' numbers as one flat array (``(n + 1, 3)`` arrays' ``reshape(-1)``), with
# unsigned indices: numba tests a signed index for wraparound, and with that test (or
# over a row's three coordinates) the loops stayed scalar, several times slower.
@numba.njit(cache=True, nogil=True)
def _advance(x, y, trial, decision, quadratic, gx, gy, gt, lo, hi):
    """Rows ``lo:hi`` (of flat ``(n + 1, 3)`` arrays) after FISTA's test: where the trial
    was taken (``decision[0]``), ``y = trial + beta (trial - x)`` (``beta = decision[1]``)
    and ``x = trial``; for a ``quadratic`` criterion, whose gradient is affine, with the
    trial's gradient ``gt``, also ``gy = gt + beta (gt - gx)`` (the gradient at the new y)
    and ``gx = gt``."""
    if decision[0] == 0:
        return 0.0
    beta = decision[1]
    for k in range(np.uint64(3 * lo), np.uint64(3 * hi)):
        y[k] = trial[k] + beta * (trial[k] - x[k])
        x[k] = trial[k]
    if quadratic:
        for k in range(np.uint64(3 * lo), np.uint64(3 * hi)):
            gy[k] = gt[k] + beta * (gt[k] - gx[k])
            gx[k] = gt[k]
    return 0.0


@numba.njit(cache=True, nogil=True)
def _change(gt, gy, trial, y, lo, hi):
    """Rows ``lo:hi`` (of flat ``(n + 1, 3)`` arrays): the float64 sum of ``(gt - gy) .
    (trial - y)``, a row's terms summed first."""
    out = 0.0
    for i in range(np.uint64(3 * lo), np.uint64(3 * hi), np.uint64(3)):
        out += np.float64((gt[i] - gy[i]) * (trial[i] - y[i])) \
            + np.float64((gt[i + 1] - gy[i + 1]) * (trial[i + 1] - y[i + 1])) \
            + np.float64((gt[i + 2] - gy[i + 2]) * (trial[i + 2] - y[i + 2]))
    return out


class _OnKernels(Pass):
    """A pass minimising a weighted sum of the criteria of :mod:`dmtjax._criteria.host`
    (``terms``, as its ``terms`` gives them): ``f``, its value and gradient."""

    def __init__(self, tables: Tables, x0, terms):
        super().__init__(tables, x0, False, 1.0)
        self.f = _kernels.HostCriterion(terms, tables.rings(), tables.nb, self.x.dtype,
                                        tables.dim)

    def diagnostics(self, weight, step=1.0) -> tuple:
        """As :meth:`Pass.diagnostics`, of the pass' criterion (``weight`` is in it)."""
        g = np.zeros_like(self.x)  # (a pass' own gradients are its state)
        f = self.f.value_and_grad(self.x, g)
        e, v, r, g, m = self.records(None, step, g)
        return f, e, v, r, g, m


class Accelerated(_OnKernels):
    """:class:`dmtjax.solvers.FISTA` on the host, minimising a weighted sum of the criteria
    of :mod:`dmtjax._criteria.host` (``terms``, as its ``terms`` gives them) from ``x0``
    (feasible): ``FISTA.init``'s secant estimate of L and ``FISTA.step``'s trial,
    acceptance test, restart and update of L, each step as the phases of one call of
    the threads (:func:`threads.in_turn`: the value and gradient at y, the projected
    trial with its sums, the value there, the decision, the update), all the steps
    between two records in one call. The sums are taken in float64 (the XLA step's in the
    positions' dtype), so the two agree to rounding; the test and the scalars (t, L) are
    computed in the positions' dtype, as there. After a rejected trial y has not moved:
    the next step keeps its value and gradient rather than computing them again (the same
    numbers; early in a run a third of the trials on ``vector`` and ``bending`` are
    rejected). For a quadratic criterion (``laplacian``, ``energy`` and their weighted
    sums) the steps are ``FISTA.step``'s without function values: the gradient at the
    trial, and at y as the combination of those at x and the trial."""

    def __init__(self, tables: Tables, x0, solver, terms):
        super().__init__(tables, x0, terms)
        dtype = self.x.dtype.type
        self.quadratic = all(kind in _kernels.QUADRATIC for kind, _ in terms)
        deg = np.sum(self.nb < self.n, axis=1)
        self.metric = (2.0 * np.maximum(deg, 1)).astype(dtype) if solver.precondition \
            else np.ones(self.n, dtype)
        self.y, self.trial, self.g = self.x.copy(), self.x.copy(), np.zeros_like(self.x)
        self.moved, self.fy = True, 0.0  # (whether y moved in the last step; f there)
        self.shrink, self.t = dtype(solver.shrink), dtype(1)
        self.eps = 100 * float(np.finfo(dtype).eps)
        self.decision = np.zeros(2, dtype)  # taken (1 or 0), beta
        lip = solver.lipschitz0
        self.lip = np.array([self._secant(dtype(tables.mean_edge)) if lip is None else lip],
                            dtype)
        self.step[0] = 1 / self.lip[0]
        if self.quadratic:  # the gradients at x and y (x0 both), and at the trial
            if lip is not None:  # (else the secant left the gradient at x0 in self.g)
                self.f.value_and_grad(self.x, self.g)
            self.gx, self.gt = self.g.copy(), np.zeros_like(self.g)
        else:
            self.gx = self.gt = self.g  # (unused)

    def _secant(self, h):
        """``FISTA.init``'s curvature along the first preconditioned step, over a move of
        the fastest vertex by ``h``."""
        self.f.value_and_grad(self.x, self.g)
        n, g = self.n, self.g[:self.n]
        v = g / self.metric[:, None]
        most = np.max(np.abs(v), initial=0)
        s = h / (most if most > 0 else 1)
        moved = self.padded(self.x[:n] - s * v)
        other = np.zeros_like(self.x)
        self.f.value_and_grad(moved, other)
        curv = np.vdot(v, g - other[:n]) / (s * np.vdot(v, self.metric[:, None] * v))
        return curv if curv > 0 else (1 / s if most > 0 else 1)

    def _decide(self, results, at_fy, at_sums, at_fx) -> None:
        fy = self.f.value(results, *at_fy) if self.moved else self.fy
        fx = self.f.value(results, *at_fx)
        self.fy = fy
        dd, slope, turn = (sum(c) for c in zip(*results[at_sums]))
        lip = self.lip[0]
        ok = fx <= fy + slope + 0.5 * float(lip) * dd + self.eps * abs(fy)
        self._update(ok, turn > 0, lip)

    def _decide_quadratic(self, results, at_sums, at_change) -> None:
        dd, slope, turn = (sum(c) for c in zip(*results[at_sums]))
        change = sum(results[at_change])
        lip = self.lip[0]
        ok = 0.5 * change <= 0.5 * float(lip) * dd + self.eps * abs(slope)
        self._update(ok, turn > 0, lip)

    def _unless_still(self, fn):
        """``fn`` (a phase's kernel), skipped where the last trial was rejected: y has not
        moved, and ``g`` holds its gradient (``_decide`` keeps its value)."""
        return lambda *args: fn(*args) if self.moved else 0.0

    def _update(self, ok, restart, lip) -> None:
        """The momentum, the decision for :func:`_advance`, and L after the test."""
        t_new = self.t.dtype.type(1) if restart else (1 + np.sqrt(1 + 4 * self.t ** 2)) / 2
        self.decision[:] = ok, 0 if restart else (self.t - 1) / t_new
        self.moved = bool(ok)  # (else y stays, and so do its value and gradient)
        if ok:
            self.t = t_new
        self.lip[0] = lip * self.shrink if ok else 2 * lip
        self.step[0] = 1 / self.lip[0]

    def steps(self, m: int) -> None:
        phases = []
        trial = (_trial, self.rows, (self.y, self.g, self.metric, self.lip, self.x, self.trial,
                                     self.ortho, self.one, self.zero))
        x, y, tr, gx, g, gt = (a.reshape(-1) for a in (self.x, self.y, self.trial, self.gx,
                                                        self.g, self.gt))  # flat views
        advance = (_advance, self.rows, (x, y, tr, self.decision, self.quadratic, gx, g, gt))
        for _ in range(m):
            if self.quadratic:
                at_trial, _ = self.f.phases(self.trial, self.gt)
                k = len(phases)
                phases += [trial, *at_trial,
                           (_change, self.rows, (gt, g, tr, y))]
                phases.append((self._decide_quadratic, None, (k, len(phases) - 1)))
                phases.append(advance)
                continue
            at_y, fy = self.f.phases(self.y, self.g)  # (phases, their value indices)
            at_y = [(self._unless_still(fn), r, a) for fn, r, a in at_y]
            at_trial, ftrial = self.f.phases(self.trial)
            k = len(phases)
            phases += [*at_y, trial, *at_trial]
            phases.append((self._decide, None, ((fy, k), k + len(at_y),
                                                (ftrial, k + len(at_y) + 1))))
            phases.append(advance)
        if phases:
            _in_turn(phases)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _arc(x, g, y_eval, g_eval, decision, ortho, one, zero, lo, hi):
    """Rows ``lo:hi`` of PGD's move (``decision``: taken, 1 or 0, and the next step size
    ``s``): where the trial was taken, ``x = y_eval`` and ``g = g_eval``; then the next
    trial ``y_eval = x + (P(x - s g) - x)`` (optimistix' descent along the projection
    arc, in its order of operations). The float64 sum of ``g . (y_eval - x)``, the
    Armijo test's predicted reduction."""
    v, code, o, gt = ortho
    s = decision[1]
    pred = 0.0
    for i in range(lo, hi):
        if decision[0] != 0:
            for c in range(3):
                x[i, c], g[i, c] = y_eval[i, c], g_eval[i, c]
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        p0, p1, p2 = _project(x0 - s * g[i, 0], x1 - s * g[i, 1], x2 - s * g[i, 2], v, code,
                              o, gt, i, one, zero)
        y_eval[i, 0], y_eval[i, 1], y_eval[i, 2] = x0 + (p0 - x0), x1 + (p1 - x1), \
            x2 + (p2 - x2)
        pred += np.float64(g[i, 0] * (y_eval[i, 0] - x0) + g[i, 1] * (y_eval[i, 1] - x1)
                           + g[i, 2] * (y_eval[i, 2] - x2))
    return pred


class Descent(_OnKernels):
    """:class:`dmtjax.solvers.PGD` on the host, minimising a weighted sum of the criteria
    of :mod:`dmtjax._criteria.host` (``terms``) from ``x0`` (feasible): optimistix'
    gradient descent with ``BacktrackingArmijo`` (``decrease_factor`` 0.5, ``slope`` 0.1)
    along the projection arc, as ``PGD.step`` runs it: per step the value and gradient
    at the trial, the Armijo test (the first step always taken), then the taken point and
    the next trial from it with the step size ``step_init`` (taken) or half the last
    (rejected); each step as phases of one call of the threads, all the steps between
    two records in one call. The sums are taken in float64 (optimistix' in the positions'
    dtype), so the two agree to rounding."""

    def __init__(self, tables: Tables, x0, solver, terms):
        super().__init__(tables, x0, terms)
        dtype = self.x.dtype.type
        self.g, self.g_eval = np.zeros_like(self.x), np.zeros_like(self.x)
        self.y_eval = self.x.copy()
        init = solver.step_init
        if init is None:  # PGD.init's: a first trial moving the fastest vertex by h
            self.f.value_and_grad(self.x, self.g_eval)
            most = float(np.max(np.abs(self.g_eval), initial=0))
            init = dtype(tables.mean_edge) / dtype(most) if most > 0 else 1.0
        self.step_init = dtype(init)
        self.step[0] = self.step_init
        self.first, self.fx, self.pred = True, 0.0, 0.0
        self.decision = np.zeros(2, dtype)  # taken (1 or 0), the next step size

    def _decide(self, results, at) -> None:
        f = self.f.value(results, *at)
        taken = self.first or (f - self.fx <= 0.1 * self.pred and self.pred <= 0)
        self.step[0] = self.step_init if taken else self.step[0] * self.step.dtype.type(0.5)
        self.decision[:] = taken, self.step[0]
        self.first = False
        if taken:
            self.fx = f

    def _predicted(self, results, at) -> None:
        self.pred = sum(results[at])

    def steps(self, m: int) -> None:
        phases = []
        move = (_arc, self.rows, (self.x, self.g, self.y_eval, self.g_eval, self.decision,
                                  self.ortho, self.one, self.zero))
        for _ in range(m):
            at_eval, f = self.f.phases(self.y_eval, self.g_eval)
            k = len(phases)
            phases += [*at_eval, (self._decide, None, ((f, k),)), move]
            phases.append((self._predicted, None, (len(phases) - 1,)))
        if phases:
            _in_turn(phases)
