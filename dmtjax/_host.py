"""The relaxation and its records on the CPU, compiled with numba: the fast path of the CPU
backend for 3D meshes whose simplices are all orthoschemes (every
:func:`dmtjax.extract_volume` mesh without an unknown band).

Why a second implementation of the step. XLA:CPU compiles the JAX step (``_sweep.move``
with ``Orthoscheme.project``) into one loop per output coordinate, each recomputing the
centroid and the projection from strided ``(n, 3)`` columns; multi-output fusion, staging
through materialised intermediates and a structure-of-arrays layout did not change that
(measured). At 1.5M vertices (MNI152 white matter, float32) this pass took a third of the
CPU time of the XLA step, and the records (``vector``, ``energy``) a fifth.

Where it applies, :func:`dmtjax._loop.iterate_host` runs the spine's loop around it (the
same records, stopping test and history as the compiled loop), with the state in NumPy in
place: nothing is compiled by XLA, nothing is copied between steps. (Run inside the compiled
loop as callbacks, it cost a second of compilation on every first call and 3-13 ms of
copies per callback.) The arithmetic is the JAX step's, in the same order, so that Jacobi
and Gauss-Seidel positions are bit for bit those of the XLA path (tested); the records sum
in float64 (the XLA path sums in the positions' dtype, so they agree to its rounding). The
XLA path stays for everything else: other devices, 2D, other simplices, differentiation,
other solvers and objectives.
"""

from __future__ import annotations

import threading
import types

import jax
import numba
import numpy as np

from ._prepared import Orthoscheme
from ._threads import in_parallel as _in_parallel
from ._threads import pieces

# Orthoscheme rows packed per vertex (one 18-number row: v0, the steps, the reciprocal sums
# in this order of (j, k)), so that a vertex's data is one cache line or two.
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


@numba.njit(inline="always")
def _project(t0, t1, t2, o, i, one, zero):
    """``Orthoscheme.project`` of one point (``o[i]`` its packed row; ``one``, ``zero`` in
    its dtype), the same operations in the same order. (Rows are indexed, not sliced: a
    row view costs two atomic reference counts on the shared array, which threads then
    contend for.)"""
    r0, r1, r2 = t0 - o[i, 0], t1 - o[i, 1], t2 - o[i, 2]
    p0 = r0 * o[i, 3] + r1 * o[i, 4] + r2 * o[i, 5]
    p1 = r0 * o[i, 6] + r1 * o[i, 7] + r2 * o[i, 8]
    p2 = r0 * o[i, 9] + r1 * o[i, 10] + r2 * o[i, 11]
    m00, m11, m22 = p0 * o[i, 12], p1 * o[i, 15], p2 * o[i, 17]
    if m00 <= one and m22 >= zero and m00 >= m11 and m11 >= m22:
        return t0, t1, t2
    m01, m02, m12 = (p0 + p1) * o[i, 13], (p0 + p1 + p2) * o[i, 14], (p1 + p2) * o[i, 16]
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
    return (o[i, 0] + (z0 * o[i, 3] + z1 * o[i, 6] + z2 * o[i, 9]),
            o[i, 1] + (z0 * o[i, 4] + z1 * o[i, 7] + z2 * o[i, 10]),
            o[i, 2] + (z0 * o[i, 5] + z1 * o[i, 8] + z2 * o[i, 11]))


@numba.njit(inline="always")
def _move(src, i, nb, inv_cnt, ortho, omega, over, one, zero):
    """Row ``i``'s new position: its neighbours' centroid in ``src`` (``nb`` >= n: none),
    moved ``omega`` of the way from its ``src`` position if ``over``, into its simplex."""
    n = src.shape[0]
    x0, x1, x2 = src[i, 0], src[i, 1], src[i, 2]
    s0 = s1 = s2 = zero
    has = False
    for k in range(nb.shape[1]):
        j = nb[i, k]
        if j < n:
            s0 += src[j, 0]
            s1 += src[j, 1]
            s2 += src[j, 2]
            has = True
    if not has:
        return _project(x0, x1, x2, ortho, i, one, zero)
    w = inv_cnt[i]
    t0, t1, t2 = s0 * w, s1 * w, s2 * w
    if over:
        t0, t1, t2 = x0 + omega * (t0 - x0), x1 + omega * (t1 - x1), x2 + omega * (t2 - x2)
    return _project(t0, t1, t2, ortho, i, one, zero)


@numba.njit(cache=True, nogil=True)
def _sweep(src, dst, nb, inv_cnt, ortho, omega, over, one, zero, lo, hi):
    """Rows ``lo:hi`` of ``dst`` moved (:func:`_move`). ``src is dst`` is a Gauss-Seidel
    class (no two rows of it neighbours). ``omega``, ``one``, ``zero``: scalars of the
    positions' dtype."""
    for i in range(lo, hi):
        dst[i, 0], dst[i, 1], dst[i, 2] = _move(src, i, nb, inv_cnt, ortho, omega, over,
                                                one, zero)
    return 0.0, 0.0, 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _sweep_estimate(x, old, cls, c, nb, deg, inv_cnt, ortho, omega, one, zero, lo, hi):
    """:func:`_sweep` of the rows ``lo:hi`` of class ``c`` (``cls``: each row's), in
    place and over-relaxed, with the Rayleigh quotient's sums of this step ``d``
    (``SOR._quotient``) in float64: ``deg d.d`` over the rows, and ``2 d_i.d_j`` for each
    neighbour ``j`` in an earlier class (every edge counts once, from its later end: the
    sum of ``d.(neighbour sum of d)`` once all classes are swept). ``old`` keeps each
    row's position before the step."""
    n = x.shape[0]
    dd = dnd = 0.0
    for i in range(lo, hi):
        a0, a1, a2 = x[i, 0], x[i, 1], x[i, 2]
        old[i, 0], old[i, 1], old[i, 2] = a0, a1, a2
        b0, b1, b2 = _move(x, i, nb, inv_cnt, ortho, omega, True, one, zero)
        x[i, 0], x[i, 1], x[i, 2] = b0, b1, b2
        d0, d1, d2 = b0 - a0, b1 - a1, b2 - a2
        dd += deg[i] * (np.float64(d0) * d0 + np.float64(d1) * d1 + np.float64(d2) * d2)
        s0 = s1 = s2 = zero
        for k in range(nb.shape[1]):
            j = nb[i, k]
            if j < n and cls[j] < c:
                s0 += x[j, 0] - old[j, 0]
                s1 += x[j, 1] - old[j, 1]
                s2 += x[j, 2] - old[j, 2]
        dnd += 2 * (d0 * s0 + d1 * s1 + d2 * s2)
    return dd, dnd, 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _records(x, nb, ortho, weight, objective, one, zero, lo, hi):
    """Over rows ``lo:hi``, float64 sums of the energy and the vector criterion (times the
    vertex count) and, with ``objective`` (the energy times ``weight``), the stationarity
    residual's max and the Frank-Wolfe gap (see ``_optimize.Diagnostics``). Each row's
    terms are computed in the positions' dtype, as the XLA path computes them (in float32,
    0.7x the time of float64 arithmetic), and summed in float64."""
    n = x.shape[0]
    energy = vec = gap = 0.0
    res = zero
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
                if objective:  # (a test the compiler takes out of the loops)
                    g0, g1, g2 = g0 - 2 * v0, g1 - 2 * v1, g2 - 2 * v2
                if sq > 0:
                    inv = one / np.sqrt(sq)
                    t0, t1, t2 = t0 + v0 * inv, t1 + v1 * inv, t2 + v2 * inv
        energy += 0.5 * np.float64(e)
        if deg >= 2:
            vec += np.sqrt(np.float64(t0 * t0 + t1 * t1 + t2 * t2)) / deg
        if objective:
            g0, g1, g2 = g0 * weight, g1 * weight, g2 * weight
            p0, p1, p2 = _project(x0 - g0, x1 - g1, x2 - g2, ortho, i, one, zero)
            res = max(res, abs(x0 - p0), abs(x1 - p1), abs(x2 - p2))
            # g . (x - v) at the corner v minimising g . v: the path's partial sums.
            dot = g0 * ortho[i, 0] + g1 * ortho[i, 1] + g2 * ortho[i, 2]
            low = dot
            for k in range(3):
                dot += (g0 * ortho[i, 3 + 3 * k] + g1 * ortho[i, 4 + 3 * k]
                        + g2 * ortho[i, 5 + 3 * k])
                low = min(low, dot)
            gap += np.float64(g0 * x0 + g1 * x1 + g2 * x2 - low)
    return energy, vec, np.float64(res), gap


def _sums(parts):
    """The partial results of :func:`_records` or :func:`_sweep_estimate` combined."""
    e, v, r, g = zip(*parts)
    return sum(e), sum(v), max(r), sum(g)


class Tables:
    """What the host pass needs of one prepared mesh: neighbours (``n`` for none), the
    reciprocal counts, the packed orthoschemes, in mesh order and (for Gauss-Seidel, built
    on first use) in class order."""

    def __init__(self, nb, inv_cnt, ortho: Orthoscheme, colour):
        self.nb, self.inv_cnt, self.ortho = nb.astype(np.int32), inv_cnt, _pack(ortho)
        self._colour = colour  # () -> the colouring (_sweep.colouring's)
        self._class_order = None
        self._lock = threading.Lock()

    def class_order(self) -> types.SimpleNamespace:
        """The tables in class order: ``order`` (class order -> mesh index), ``inverse``,
        ``nb``, ``inv_cnt``, ``ortho``, ``cls`` (each row's class, int32), ``ranges`` (per
        class its row ranges ``(m, 2)``) and ``deg`` (the neighbour counts, float64).

        The order is by tiles of ``pieces`` rows of the mesh, and by class within a tile:
        a class is a range per tile. Class after class over the whole mesh, a sweep read
        the other classes' positions from far away: 1.5x the time of a Jacobi step on the
        EPI (1e5 vertices), against 1.1x this way. (Any order within a class gives the
        same Gauss-Seidel step: no two of its rows are neighbours.)"""
        with self._lock:
            if self._class_order is None:
                colour = np.asarray(self._colour(), np.int64)
                n, k = len(colour), int(colour.max()) + 1
                tiles = pieces(0, n)
                key = np.repeat(np.arange(len(tiles)), tiles[:, 1] - tiles[:, 0]) * k + colour
                order = np.argsort(key, kind="stable")
                ends = np.cumsum(np.bincount(key, minlength=len(tiles) * k))
                ranges = np.stack([np.r_[0, ends[:-1]], ends], axis=1).reshape(-1, k, 2)
                inverse = np.empty(n + 1, np.int64)
                inverse[order], inverse[n] = np.arange(n), n
                table = inverse[self.nb[order]]
                self._class_order = types.SimpleNamespace(
                    order=order, inverse=inverse[:n], nb=table.astype(np.int32),
                    inv_cnt=self.inv_cnt[order], ortho=np.ascontiguousarray(self.ortho[order]),
                    cls=colour[order].astype(np.int32),
                    ranges=[r[r[:, 1] > r[:, 0]] for r in ranges.transpose(1, 0, 2)],
                    deg=(table < n).sum(axis=1).astype(np.float64))
            return self._class_order


def eligible(mesh, projection) -> bool:
    """Whether the host pass applies: CPU arrays, 3D, every simplex an orthoscheme."""
    return (mesh.dim == 3 and isinstance(projection, Orthoscheme)
            and jax.default_backend() == "cpu" and mesh.n_vertices > 0)


@numba.njit(cache=True, nogil=True)
def _project_rows(x, ortho, one, zero, lo, hi):
    for i in range(lo, hi):
        x[i, 0], x[i, 1], x[i, 2] = _project(x[i, 0], x[i, 1], x[i, 2], ortho, i, one, zero)
    return 0.0, 0.0, 0.0, 0.0


def project(tables: Tables, x: np.ndarray) -> np.ndarray:
    """``(n, 3)`` positions (mesh order) projected into the shrunk simplices: a copy."""
    x = np.array(x, order="C")
    _in_parallel(_project_rows, pieces(0, len(x)), x, tables.ortho, x.dtype.type(1),
                 x.dtype.type(0))
    return x


class Pass:
    """A solver's run on the host, one state in place: positions ``x`` in the pass' row
    order, the tables in that order (``nb``, ``inv_cnt``, ``ortho``), ``step_size``.
    Subclasses take ``steps(m)``."""

    def __init__(self, tables: Tables, x0: np.ndarray, class_order: bool, step_size):
        if class_order:
            c = tables.class_order()
            self.nb, self.inv_cnt, self.ortho, self.classes = c.nb, c.inv_cnt, c.ortho, c
            self.x = np.ascontiguousarray(x0[c.order])
        else:
            self.nb, self.inv_cnt, self.ortho, self.classes = \
                tables.nb, tables.inv_cnt, tables.ortho, None
            self.x = np.array(x0, order="C")
        self.one, self.zero = self.x.dtype.type(1), self.x.dtype.type(0)
        self.rows = pieces(0, len(self.x))
        self.step_size = self.x.dtype.type(step_size)

    def positions(self) -> np.ndarray:
        """The positions in mesh order."""
        return self.x if self.classes is None else self.x[self.classes.inverse]

    def records(self, weight=None) -> tuple:
        """``(energy, vector, residual max, gap)`` at the positions, summed in float64
        (in the pass' row order); the last two of ``weight * energy`` (None: 0)."""
        e, v, r, g = _sums(_in_parallel(
            _records, self.rows, self.x, self.nb, self.ortho,
            self.x.dtype.type(1.0 if weight is None else weight), weight is not None,
            self.one, self.zero))
        return e, v / max(len(self.x), 1), r, g

    def _sweep(self, omega, over: bool):
        """One step: Jacobi (all rows from the last positions) without classes, else one
        class after the other in place."""
        if self.classes is None:
            # Two buffers in turn: a new array per step would be new pages to fault in.
            out = getattr(self, "_spare", None)
            out = np.empty_like(self.x) if out is None else out
            _in_parallel(_sweep, self.rows, self.x, out, self.nb, self.inv_cnt,
                         self.ortho, omega, over, self.one, self.zero)
            self.x, self._spare = out, self.x
            return
        for ranges in self.classes.ranges:
            _in_parallel(_sweep, ranges, self.x, self.x, self.nb, self.inv_cnt, self.ortho,
                         omega, over, self.one, self.zero)


class Relaxation(Pass):
    """:class:`dmtjax.solvers.Relax` (exact projection) on the host."""

    def __init__(self, tables: Tables, x0, schedule: str, relaxation: float):
        super().__init__(tables, x0, schedule != "jacobi", relaxation)
        self.over = relaxation != 1.0

    def steps(self, m: int) -> None:
        for _ in range(m):
            self._sweep(self.step_size, self.over)


def _due(count, estimate):  # as SOR.step
    return estimate and count % 2 == 1 and (count < 24 or count % 8 == 1)


class SuccessiveOverRelaxation(Pass):
    """:class:`dmtjax.solvers.SOR` on the host: its ``step``, omega's estimate included.
    The Rayleigh quotient of a step is summed while the step is taken
    (:func:`_sweep_estimate`, in float64) rather than in a pass of its own after it."""

    def __init__(self, tables: Tables, x0, solver):
        omega = 1.0 if solver.relaxation is None else solver.relaxation
        super().__init__(tables, x0, True, omega)
        self.estimate = solver.relaxation is None
        self.scale = self.x.dtype.type(solver.quotient_scale)
        self.most = self.x.dtype.type(solver.max_relaxation)
        self.quotient, self.count = self.x.dtype.type(np.inf), 0
        self.old = np.empty_like(self.x) if self.estimate else None

    def steps(self, m: int) -> None:
        dtype, one = self.x.dtype.type, self.one
        for _ in range(m):
            if self.estimate:
                q = min(max(self.scale * self.quotient, self.zero), one)
                omega = dtype(2) / (one + np.sqrt(q * (dtype(2) - q)))
                self.step_size = min(max(omega, one), self.most)
            if not _due(self.count + 1, self.estimate):
                self._sweep(self.step_size, True)
            else:  # the next step's estimate is this step's quotient
                c, sums = self.classes, []
                for k, ranges in enumerate(c.ranges):
                    sums += _in_parallel(_sweep_estimate, ranges, self.x, self.old, c.cls, k,
                                         self.nb, c.deg, self.inv_cnt, self.ortho,
                                         self.step_size, one, self.zero)
                dd, dnd, _, _ = _sums(sums)
                if dd > 0:
                    self.quotient = min(self.quotient, dtype((dd - dnd) / dd))
            self.count += 1
