"""The relaxation and its records on the CPU in one compiled pass (numba): the fast path of
the CPU backend for 3D meshes whose simplices are all orthoschemes (every
:func:`dmtjax.extract_volume` mesh without an unknown band).

Why a second implementation of the step. XLA:CPU compiles the JAX step (``_sweep.move``
with ``Orthoscheme.project``) into one loop per output coordinate, each recomputing the
centroid and the projection from strided ``(n, 3)`` columns; multi-output fusion, staging
through materialised intermediates and a structure-of-arrays layout did not change that
(measured). At 1.5M vertices (MNI152 white matter, float32) this pass took a third of the
CPU time of the XLA step, and the records (``vector``, ``energy``) a fifth.

It still runs inside the one compiled loop of :mod:`dmtjax._loop`: the steps between two
records are one ``jax.pure_callback`` (a callback per step measured 13 ms of copies at 1.5M
vertices), and so is each record. The arithmetic is the JAX step's, in the same order, so
that Jacobi and Gauss-Seidel positions are bit for bit those of the XLA path (tested); the
records sum in float64 (the XLA path sums in the positions' dtype, so they agree to its
rounding). The XLA path stays for everything else: other devices, 2D, other simplices,
differentiation, and other criteria.

The tables are kept in a registry under an integer key that the compiled loop receives as
an ordinary (traced) input, so that a new mesh of the same size reuses the compiled loop.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import os
import threading
import weakref

import jax
import jax.numpy as jnp
import numba
import numpy as np

from ._prepared import Orthoscheme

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
def _project(t0, t1, t2, o, one, zero):
    """``Orthoscheme.project`` of one point (``o`` its packed row; ``one``, ``zero`` in
    its dtype), the same operations in the same order."""
    r0, r1, r2 = t0 - o[0], t1 - o[1], t2 - o[2]
    p0 = r0 * o[3] + r1 * o[4] + r2 * o[5]
    p1 = r0 * o[6] + r1 * o[7] + r2 * o[8]
    p2 = r0 * o[9] + r1 * o[10] + r2 * o[11]
    m00, m11, m22 = p0 * o[12], p1 * o[15], p2 * o[17]
    if m00 <= one and m22 >= zero and m00 >= m11 and m11 >= m22:
        return t0, t1, t2
    m01, m02, m12 = (p0 + p1) * o[13], (p0 + p1 + p2) * o[14], (p1 + p2) * o[16]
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
    return (o[0] + (z0 * o[3] + z1 * o[6] + z2 * o[9]),
            o[1] + (z0 * o[4] + z1 * o[7] + z2 * o[10]),
            o[2] + (z0 * o[5] + z1 * o[8] + z2 * o[11]))


@numba.njit(cache=True, nogil=True)
def _sweep(src, dst, nb, inv_cnt, ortho, omega, over, one, zero, lo, hi):
    """Rows ``lo:hi`` of ``dst``: each row's neighbours' centroid in ``src`` (``nb`` >= n:
    none), moved ``omega`` of the way from the row's ``src`` position if ``over``, into
    its simplex. ``src is dst`` is a Gauss-Seidel class (no two rows of it neighbours).
    ``omega``, ``one``, ``zero``: scalars of the positions' dtype."""
    n = src.shape[0]
    for i in range(lo, hi):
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
        if has:
            w = inv_cnt[i]
            t0, t1, t2 = s0 * w, s1 * w, s2 * w
            if over:
                t0, t1, t2 = x0 + omega * (t0 - x0), x1 + omega * (t1 - x1), \
                    x2 + omega * (t2 - x2)
        else:
            t0, t1, t2 = x0, x1, x2
        dst[i, 0], dst[i, 1], dst[i, 2] = _project(t0, t1, t2, ortho[i], one, zero)


@numba.njit(cache=True, nogil=True)
def _quotient_sums(x, prev, nb, deg, lo, hi):
    """Over rows ``lo:hi``, for the step ``d = x - prev``: ``(sum deg d.d, sum d.(neighbour
    sum of d), 0, 0)`` in float64 (``SOR._quotient``)."""
    n = x.shape[0]
    dd = dnd = 0.0
    for i in range(lo, hi):
        s0 = s1 = s2 = 0.0
        for k in range(nb.shape[1]):
            j = nb[i, k]
            if j < n:
                s0 += x[j, 0] - prev[j, 0]
                s1 += x[j, 1] - prev[j, 1]
                s2 += x[j, 2] - prev[j, 2]
        d0, d1, d2 = x[i, 0] - prev[i, 0], x[i, 1] - prev[i, 1], x[i, 2] - prev[i, 2]
        dd += deg[i] * (np.float64(d0) * d0 + np.float64(d1) * d1 + np.float64(d2) * d2)
        dnd += d0 * s0 + d1 * s1 + d2 * s2
    return dd, dnd, 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _records(x, nb, ortho, weight, objective, one, zero, lo, hi):
    """Over rows ``lo:hi``, float64 sums of the energy and the vector criterion (times the
    vertex count) and, with ``objective`` (the energy times ``weight``), the stationarity
    residual's max and the Frank-Wolfe gap (see ``_optimize.Diagnostics``)."""
    n = x.shape[0]
    energy = vec = res = gap = 0.0
    y = np.empty(3, x.dtype)  # x - g in the positions' dtype, as the XLA path projects it
    for i in range(lo, hi):
        x0, x1, x2 = np.float64(x[i, 0]), np.float64(x[i, 1]), np.float64(x[i, 2])
        t0 = t1 = t2 = g0 = g1 = g2 = 0.0
        deg = 0
        for k in range(nb.shape[1]):
            j = nb[i, k]
            if j < n:
                deg += 1
                v0, v1, v2 = x[j, 0] - x0, x[j, 1] - x1, x[j, 2] - x2
                sq = v0 * v0 + v1 * v1 + v2 * v2
                energy += 0.5 * sq
                g0, g1, g2 = g0 - 2 * v0, g1 - 2 * v1, g2 - 2 * v2
                if sq > 0:
                    inv = 1 / np.sqrt(sq)
                    t0, t1, t2 = t0 + v0 * inv, t1 + v1 * inv, t2 + v2 * inv
        if deg >= 2:
            vec += np.sqrt(t0 * t0 + t1 * t1 + t2 * t2) / deg
        if objective:
            o = ortho[i]
            g0, g1, g2 = g0 * weight, g1 * weight, g2 * weight
            y[0], y[1], y[2] = x0 - g0, x1 - g1, x2 - g2
            p0, p1, p2 = _project(y[0], y[1], y[2], o, one, zero)
            res = max(res, abs(x0 - p0), abs(x1 - p1), abs(x2 - p2))
            # g . (x - v) at the corner v minimising g . v: the path's partial sums.
            dot = g0 * o[0] + g1 * o[1] + g2 * o[2]
            low = dot
            for k in range(3):
                dot += g0 * o[3 + 3 * k] + g1 * o[4 + 3 * k] + g2 * o[5 + 3 * k]
                low = min(low, dot)
            gap += g0 * x0 + g1 * x1 + g2 * x2 - low
    return energy, vec, res, gap


# Rows per task: a fixed split (not one per thread), so that the sums above come out the
# same on every machine. Fewer rows than _PARALLEL run in the calling thread: waking the
# pool's threads cost more than it saved at 1e5 rows on a loaded 2-core machine.
_ROWS = 1 << 16
_PARALLEL = 1 << 18
_pool = None


def _in_parallel(fn, lo, hi, *args):
    """``fn(*args, a, b)`` over ``[lo, hi)`` in pieces of ``_ROWS`` rows, on a thread pool
    for large ranges (the kernels release the GIL); their results in order."""
    global _pool
    bounds = list(range(lo, hi, _ROWS)) + [hi]
    pieces = list(zip(bounds[:-1], bounds[1:])) or [(lo, hi)]
    if hi - lo < _PARALLEL or (os.cpu_count() or 1) == 1:
        return [fn(*args, a, b) for a, b in pieces]
    if _pool is None:
        _pool = concurrent.futures.ThreadPoolExecutor(os.cpu_count())
    return list(_pool.map(lambda ab: fn(*args, *ab), pieces))


def _sums(parts):
    """The partial results of :func:`_records` or :func:`_quotient_sums` combined."""
    e, v, r, g = zip(*parts)
    return sum(e), sum(v), max(r), sum(g)


class Tables:
    """What the host pass needs of one prepared mesh: neighbours (``n`` for none), the
    reciprocal counts, the packed orthoschemes; in mesh order and, for Gauss-Seidel, in
    class order (``order``, class ``c`` the rows ``bounds[c]:bounds[c + 1]``); the count
    of real vertices (those of a mesh padded to a size class, ``dmtjax._bucket``, have
    ``simplex_ids < 0``: isolated, they add nothing to the sums)."""

    def __init__(self, nb, inv_cnt, ortho: Orthoscheme, classes, n_real: int):
        self.nb, self.inv_cnt, self.ortho = nb.astype(np.int32), inv_cnt, _pack(ortho)
        self.n_real = n_real  # the vertex count the vector criterion divides by
        self._classes = classes  # () -> (order, table, bounds), from _sweep.class_order
        self._class_order = None
        self._lock = threading.Lock()

    def class_order(self):
        """``(nb, inv_cnt, ortho, bounds, deg)`` in class order."""
        with self._lock:
            if self._class_order is None:
                order, table, bounds = self._classes()
                deg = (table < len(order)).sum(axis=1).astype(np.float64)
                self._class_order = (table.astype(np.int32), self.inv_cnt[order],
                                     np.ascontiguousarray(self.ortho[order]), bounds, deg)
            return self._class_order


# Weak: an entry goes with its tables (held by the mesh's preparation).
_registry: weakref.WeakValueDictionary[int, Tables] = weakref.WeakValueDictionary()
_keys = itertools.count(1)


def register(tables: Tables) -> jax.Array:
    """The key of ``tables`` to pass to the compiled loop, valid while they live."""
    key = next(_keys)
    _registry[key] = tables
    return jnp.asarray(key, jnp.int32)


def eligible(mesh, projection) -> bool:
    """Whether the host pass applies: CPU arrays, 3D, every simplex an orthoscheme."""
    return (mesh.dim == 3 and isinstance(projection, Orthoscheme)
            and jax.default_backend() == "cpu" and mesh.n_vertices > 0)


def _call(fn, out, *args):
    """``jax.pure_callback(fn, out, *args)`` with float64 arrays passed both ways as pairs
    of uint32: JAX puts a callback's arguments on the CPU again in XLA's thread, where a
    float64 becomes float32 unless x64 is on globally (``jax.enable_x64`` is per thread)."""
    args = [jnp.asarray(a) for a in args]
    wide = [a.dtype == jnp.float64 for a in args]
    outs = out if isinstance(out, tuple) else (out,)
    owide = [o.dtype == jnp.float64 for o in outs]

    def host(*a):
        a = [np.asarray(v).view(np.float64)[..., 0] if w else np.asarray(v)
             for v, w in zip(a, wide)]
        r = fn(*a)
        return tuple(np.ascontiguousarray(v).view(np.uint32).reshape(np.shape(v) + (2,))
                     if w else v for v, w in zip(r if isinstance(r, tuple) else (r,), owide))

    res = jax.pure_callback(
        host, tuple(jax.ShapeDtypeStruct(o.shape + (2,), jnp.uint32) if w else o
                    for o, w in zip(outs, owide)),
        *[jax.lax.bitcast_convert_type(a, jnp.uint32) if w else a for a, w in zip(args, wide)],
        vmap_method="sequential")
    res = [jax.lax.bitcast_convert_type(v, jnp.float64) if w else v for v, w in zip(res, owide)]
    return tuple(res) if isinstance(out, tuple) else res[0]


# The callbacks are module-level functions, all their settings operands: the compiled loop
# then holds the same callback whatever the trace.
def _relax_host(key, x, m, omega, gauss_seidel, over):
    t = _registry[int(key)]
    a = np.array(x)  # writable, C order
    one, zero, omega, over = a.dtype.type(1), a.dtype.type(0), a.dtype.type(omega), bool(over)
    if not gauss_seidel:
        b = np.empty_like(a)
        for _ in range(int(m)):
            _in_parallel(_sweep, 0, len(a), a, b, t.nb, t.inv_cnt, t.ortho, omega, over, one,
                         zero)
            a, b = b, a
        return a
    nb, inv_cnt, ortho, bounds, _ = t.class_order()
    for _ in range(int(m)):
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            _in_parallel(_sweep, lo, hi, a, a, nb, inv_cnt, ortho, omega, over, one, zero)
    return a


def relax_steps(key, x, m, omega, schedule: str, over: bool):
    """``m`` (traced) relaxation steps of ``x`` (Jacobi: mesh order; Gauss-Seidel: class
    order) with factor ``omega``, on the host."""
    return _call(_relax_host, jax.ShapeDtypeStruct(x.shape, x.dtype), key, x, m,
                 jnp.asarray(omega, x.dtype), schedule != "jacobi", over)


def _due(count, estimate):  # as SOR.step
    return estimate and count % 2 == 1 and (count < 24 or count % 8 == 1)


def _sor_host(key, xc, prev, quotient, omega, count, m, estimate, scale, most):
    nb, inv_cnt, ortho, bounds, deg = _registry[int(key)].class_order()
    xc, prev = np.array(xc), np.array(prev)
    dtype = xc.dtype.type
    one, zero, scale, most = dtype(1), dtype(0), dtype(scale), dtype(most)
    quotient, omega, count, estimate = dtype(quotient), dtype(omega), int(count), bool(estimate)
    last = count + int(m)
    for _ in range(int(m)):
        if estimate:
            if _due(count, estimate):
                dd, dnd, _, _ = _sums(_in_parallel(_quotient_sums, 0, len(xc), xc, prev, nb,
                                                   deg))
                if dd > 0:
                    quotient = min(quotient, dtype((dd - dnd) / dd))
            q = min(max(scale * quotient, zero), one)
            omega = min(max(dtype(2) / (one + np.sqrt(q * (dtype(2) - q))), one), most)
        if count + 1 == last or _due(count + 1, estimate):  # the next estimate needs it
            prev[...] = xc
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            _in_parallel(_sweep, lo, hi, xc, xc, nb, inv_cnt, ortho, omega, True, one, zero)
        count += 1
    return xc, prev, np.asarray(quotient, xc.dtype), np.asarray(omega, xc.dtype), \
        np.asarray(count, np.int32)


def sor_steps(key, state, m, solver):
    """``m`` steps of :class:`dmtjax.solvers.SOR` (its ``step``, estimate included) on the
    host; ``state`` its ``_SORState``."""
    xc = state.xc
    out = (jax.ShapeDtypeStruct(xc.shape, xc.dtype),) * 2 + (
        jax.ShapeDtypeStruct((), xc.dtype),) * 2 + (jax.ShapeDtypeStruct((), jnp.int32),)
    return _call(_sor_host, out, key, xc, state.xc_prev, state.quotient, state.step_size,
                 state.count, m, solver.relaxation is None, solver.quotient_scale,
                 solver.max_relaxation)


def _records_host(key, x, weight, objective):
    t = _registry[int(key)]
    x = np.asarray(x)
    e, v, r, g = _sums(_in_parallel(_records, 0, len(x), x, t.nb, t.ortho, float(weight),
                                    bool(objective), x.dtype.type(1), x.dtype.type(0)))
    return tuple(np.asarray(a, x.dtype) for a in (e, v / max(t.n_real, 1), r, g))


def records(key, x, weight=None):
    """``(energy, vector, residual max, gap)`` at ``x`` (mesh order) as float64-summed
    values in ``x``'s dtype; the last two of ``weight * energy`` (None: not computed, 0)."""
    w = jnp.asarray(1.0 if weight is None else weight, x.dtype)
    return _call(_records_host, (jax.ShapeDtypeStruct((), x.dtype),) * 4, key, x, w,
                 weight is not None)
