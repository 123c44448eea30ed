"""The regular triangulation of lattice points in 3D, compiled (numba): the hole fill's.

Qhull's lifted hull is slow per point even on lattice points, which bound an unknown
band's extraction at hundreds of times marching cubes' cost. This is an incremental
(Bowyer-Watson) regular triangulation with exact predicates, in lattice coordinates:

- Points are integer lattice points ``p``, tessellated in the metric of the lattice
  compressed along its diagonal by 0.8 (``tessellate._compressed``, where Kuhn's
  tessellation is Delaunay). There ``|q|^2 = |p|^2 - 0.36 (sum p)^2 / 3``, so
  ``75 |q|^2 = 75 |p|^2 - 9 (sum p)^2`` is an integer, and the lift of a point with
  weight ``w`` is ``75 (|q|^2 - w)``: an integer less ``75 w``. The compression has a
  positive determinant, so orientations are those of the lattice points.
- The power test of a point ``e`` against a positively ordered tetrahedron is the sign of
  ``D = sum_i C_i (I_i - 75 (w_i - w_e))`` over its corners, ``I_i`` the integer part of
  the lift relative to ``e`` and ``C_i`` integer cofactors (``e`` conflicts with it when
  ``D < 0``). The integer part ``sum_i C_i I_i`` is exact in int64 for coordinates below
  1024 (each term below 1170 * 1023^5 < 1.4e18); the weights' part is computed in float64
  with an error bound, and where that cannot decide the sign, exactly (expansion
  arithmetic: Dekker's products and Shewchuk's sums). Orientations are exact integers.
  The conflict search evaluates the same ``D`` from a form cached per tetrahedron at its
  creation (``_form``: the cofactors relative to its first corner, their integer and
  weights' parts), a few operations per test with the same exact integer part and an
  error bound on the rest (``_power_cached``), the full test where that cannot decide.
- No point is ever hidden: a lattice point inside a tetrahedron of other lattice points
  lies below its lifted plane by at least 75 * 0.64 (the smallest eigenvalue of the
  metric, times the squared distance to the nearest corner, 1 at least), while the
  weights move lifts by less than 0.075. So a located tetrahedron is always in conflict.
- The hull: an infinite vertex, CGAL's way. An infinite tetrahedron (a hull facet and the
  infinite vertex) conflicts with a point strictly beyond its facet, or on its plane and
  in conflict with the finite tetrahedron across it (the orthosphere's power there is the
  facet's orthocircle's). A power test that is exactly 0 (weights that cancel exactly)
  counts as no conflict.

Points are located by a visibility walk from the last new tetrahedron, which ends in a
regular triangulation (the in-front relation is acyclic); the result does not depend on
the walk nor on the insertion order, since the regular triangulation is unique when no
power test is 0.

Cost, on the MNI152 white-matter band's blocks (~300k points, one thread): per point a
walk of 7 steps, 43 conflict tests (20 tetrahedra in conflict) and 26 new tetrahedra
(the star of a lattice point), never an exact fallback; the float filter before the
exact power test and the new faces linked without a hash table make it cheaper than
the full power test at every conflict. The time goes mostly to the conflict search (it
waits on the rows of the tetrahedra it tests, prefetched as it finds the conflicts) and
the star (26 rows and forms written), less to the walk.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

# Coordinates (relative to the points' lowest corner) below this keep the integer part of
# the power test within int64; hole_fill uses Qhull beyond.
MAX_EXTENT = 1024


def insertion_order(p: np.ndarray) -> np.ndarray:
    """A biased randomised insertion order (BRIO, Amenta, Choi & Rote 2003) of lattice
    points ``(n, 3)`` in [0, MAX_EXTENT): rounds of geometrically growing size, the last
    half of the points, each along a Morton curve. Raster order would sweep a front of
    long tetrahedra (cavities of ~200 against ~19); a fixed seed keeps it reproducible."""
    heads = np.random.default_rng(0).geometric(0.5, len(p))  # round: earlier when larger
    return np.argsort(_brio_keys(p, heads, MAX_EXTENT.bit_length() - 1), kind="stable")


@numba.njit(cache=True, nogil=True)
def _brio_keys(p, heads, bits):
    """Each point's round (from the largest ``heads``, below 2^32) and Morton code (3
    ``bits`` bits), in one int64."""
    keys = np.empty(len(p), np.int64)
    for i in range(len(p)):
        code = 0
        for b in range(bits):
            for a in range(3):
                code |= ((np.int64(p[i, a]) >> b) & 1) << (3 * b + 2 - a)
        keys[i] = ((np.int64(1 << 32) - heads[i]) << (3 * bits)) | code
    return keys


@intrinsic
def _prefetch(typingctx, a, i):
    """Prefetch row ``i`` of array ``a`` (the conflict search waits on memory)."""
    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        zero = context.get_constant(types.intp, 0)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary,
                                       [context.cast(builder, args[1], signature.args[1],
                                                     types.intp)] + [zero] * (aryty.ndim - 1))
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]), "llvm.prefetch")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()
    return types.void(a, i), codegen


@numba.njit(cache=True, nogil=True, inline="always")
def _det3(ax, ay, az, bx, by, bz, cx, cy, cz):
    return ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)


@numba.njit(cache=True, nogil=True, _nrt=False)
def _orient(P, a, b, c, d):
    """det(b - a, c - a, d - a) of lattice points: exact."""
    return _det3(P[b, 0] - P[a, 0], P[b, 1] - P[a, 1], P[b, 2] - P[a, 2],
                 P[c, 0] - P[a, 0], P[c, 1] - P[a, 1], P[c, 2] - P[a, 2],
                 P[d, 0] - P[a, 0], P[d, 1] - P[a, 1], P[d, 2] - P[a, 2])


@numba.njit(cache=True, nogil=True, inline="always")
def _two_sum(a, b):
    s = a + b
    bv = s - a
    return s, (a - (s - bv)) + (b - bv)


@numba.njit(cache=True, nogil=True, inline="always")
def _split(a):
    c = 134217729.0 * a  # 2^27 + 1
    hi = c - (c - a)
    return hi, a - hi


# The predicates and the insertion loop run without numba's reference counting (_nrt):
# they allocate nothing, and each array passed to a helper otherwise costs two atomic
# operations (half of the triangulation's time).
@numba.njit(cache=True, nogil=True, _nrt=False)
def _exact_sign(s, m):
    """The sign of the exact sum of doubles ``s[:m]``, ``s[m:2m]`` scratch (Shewchuk's
    grow-expansion, in place: the components stay non-overlapping and increasing, and the
    sum's sign is the largest's)."""
    k = 0
    for i in range(m):
        q = s[i]
        h = 0
        for j in range(k):
            q, err = _two_sum(q, s[m + j])
            if err != 0.0:
                s[m + h] = err
                h += 1
        s[m + h] = q
        k = h + 1
    for j in range(k - 1, -1, -1):
        if s[m + j] != 0.0:
            return 1 if s[m + j] > 0 else -1
    return 0


@numba.njit(cache=True, nogil=True, inline="always")
def _relative(P, v, e):
    """Point v relative to point e, and the integer part of its lift (75 |q|^2)."""
    x, y, z = P[v, 0] - P[e, 0], P[v, 1] - P[e, 1], P[v, 2] - P[e, 2]
    s = x + y + z
    return x, y, z, 75 * (x * x + y * y + z * z) - 9 * s * s


@numba.njit(cache=True, nogil=True, _nrt=False)
def _power(P, W, V, t, e, s):
    """Sign of the power test of point e against finite tetrahedron t (negative: e is in
    conflict, its lift below the plane through t's lifted corners); ``s`` (24,) scratch."""
    ax, ay, az, al = _relative(P, V[t, 0], e)
    bx, by, bz, bl = _relative(P, V[t, 1], e)
    cx, cy, cz, cl = _relative(P, V[t, 2], e)
    dx, dy, dz, dl = _relative(P, V[t, 3], e)
    # Cofactors of the lift column in the rows (x_i, lift_i): (-1)^(i + 3) minor_i.
    c0 = -_det3(bx, by, bz, cx, cy, cz, dx, dy, dz)
    c1 = _det3(ax, ay, az, cx, cy, cz, dx, dy, dz)
    c2 = -_det3(ax, ay, az, bx, by, bz, dx, dy, dz)
    c3 = _det3(ax, ay, az, bx, by, bz, cx, cy, cz)
    d_int = c0 * al + c1 * bl + c2 * cl + c3 * dl
    # D = d_int - 75 sum_i c_i w_i + 75 (sum_i c_i) w_e; the products k w, k integers.
    k = (-75.0 * c0, -75.0 * c1, -75.0 * c2, -75.0 * c3, 75.0 * (c0 + c1 + c2 + c3))
    w = (W[V[t, 0]], W[V[t, 1]], W[V[t, 2]], W[V[t, 3]], W[e])
    df = float(d_int)
    bound = abs(df)
    for i in range(5):
        df += k[i] * w[i]
        bound += abs(k[i] * w[i])
    if abs(df) > 1e-14 * bound:  # float64's error is below 1e-15 of the bound
        return 1 if df > 0 else -1
    s[0] = float(d_int)
    s[1] = float(d_int - np.int64(s[0]))
    for i in range(5):
        p = k[i] * w[i]
        kh, kl = _split(k[i])
        wh, wl = _split(w[i])
        s[2 + 2 * i] = p
        s[3 + 2 * i] = kl * wl - (((p - kh * wh) - kl * wh) - kh * wl)
    return _exact_sign(s, 12)


# The power test's form, cached per tetrahedron (``H``'s row, 8 float64: one cache line).
# With corner o = V[t, 0] at the origin, the other corners a_i (i = 1..3) and the lifts
# l_i = L(a_i) - 75 (w_i - w_o), L(x) = 75 |x|^2 - 9 (sum x)^2, the test of _power is the
# determinant of the rows (a_i, l_i) and (e', l_e), e' = e - o: expanded along that row,
#     D(e) = alpha L(e') + n.e'  +  m.e' - 75 alpha (w_e - w_o),
# alpha = det(a_1, a_2, a_3) > 0 and c = n + m = -(l.(Y x Z), l.(Z x X), l.(X x Y)) with X,
# Y, Z the columns (x, y, z) of the a_i: n integer (the L_i's part), m the weights' part.
# The row: alpha, n (integers below 2^53: |n_k| <= 3 * 2.4e8 * 2.1e6 < 1.6e15, exact in
# float64), m, and the insertion's mark (_insert's; alpha 0 marks an infinite tetrahedron).
# m's rounding error is below 6u 75 sum_i |w_i - w_o| |(cross)_ik| (u = 2^-53), less than
# 6u 75e-3 * 3 * 2 * 1023^2 < 3.2e-10 for any tetrahedron (cross products of edges below
# 1024): the test's bound takes that rather than a bound per tetrahedron.
@numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
def _cache_form(P, W, V, H, t, inf):
    """Fill ``H[t]`` from the corners ``V[t]``."""
    if V[t, 0] == inf or V[t, 1] == inf or V[t, 2] == inf or V[t, 3] == inf:
        H[t, 0] = 0.0
        return
    o = V[t, 0]
    x1, y1, z1, l1 = _relative(P, V[t, 1], o)
    x2, y2, z2, l2 = _relative(P, V[t, 2], o)
    x3, y3, z3, l3 = _relative(P, V[t, 3], o)
    _form(H, t, float(x1), float(y1), float(z1), float(l1), W[V[t, 1]] - W[o],
          float(x2), float(y2), float(z2), float(l2), W[V[t, 2]] - W[o],
          float(x3), float(y3), float(z3), float(l3), W[V[t, 3]] - W[o])


@numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
def _form(H, t, x1, y1, z1, l1, d1, x2, y2, z2, l2, d2, x3, y3, z3, l3, d3):
    """``H[t]`` from the corners relative to the first, their lifts' integer parts (all
    integers, as float64) and their weights less the first's. The integer parts are exact
    in float64: every product and sum is an integer below 2^53 (cross products below
    2.1e6, alpha below 6.4e9, n below 1.6e15)."""
    u1, u2, u3 = y2 * z3 - z2 * y3, y3 * z1 - z3 * y1, y1 * z2 - z1 * y2  # Y x Z
    v1, v2, v3 = z2 * x3 - x2 * z3, z3 * x1 - x3 * z1, z1 * x2 - x1 * z2  # Z x X
    w1, w2, w3 = x2 * y3 - y2 * x3, x3 * y1 - y3 * x1, x1 * y2 - y1 * x2  # X x Y
    H[t, 0] = x1 * u1 + x2 * u2 + x3 * u3
    H[t, 1] = -(l1 * u1 + l2 * u2 + l3 * u3)
    H[t, 2] = -(l1 * v1 + l2 * v2 + l3 * v3)
    H[t, 3] = -(l1 * w1 + l2 * w2 + l3 * w3)
    H[t, 4] = 75.0 * (d1 * u1 + d2 * u2 + d3 * u3)
    H[t, 5] = 75.0 * (d1 * v1 + d2 * v2 + d3 * v3)
    H[t, 6] = 75.0 * (d1 * w1 + d2 * w2 + d3 * w3)


@numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
def _power_cached(P, W, V, H, t, e, ex, ey, ez, we, s):
    """``_power(P, W, V, t, e, s)`` from ``H[t]`` (finite t), e at ``(ex, ey, ez)`` with
    weight ``we``. Error: D_int is exact (int64: |alpha L| < 5.6e9 * 2.4e8 and
    |n_k e'_k| < 1.6e15 * 1023, 6e18 in all); float64 rounds it by u |D_int|, m's error
    adds 3.2e-10 |e'|_1, and the float part's evaluation (4 products, 4 sums, w_e - w_o
    rounded) 6u of its terms' magnitudes, so ``|df - D| < 8u bound + 3.2e-10 |e'|_1``
    (plus terms in u^2): below 1e-14 bound + 1e-9 |e'|_1, or exactly when that does not
    decide (about never: |D| is mostly an integer, else about 75 alpha |w_e - w_o|)."""
    o = V[t, 0]
    x, y, z = ex - P[o, 0], ey - P[o, 1], ez - P[o, 2]
    sm = x + y + z
    alpha = np.int64(H[t, 0])
    d_int = (alpha * (75 * (x * x + y * y + z * z) - 9 * sm * sm) + np.int64(H[t, 1]) * x
             + np.int64(H[t, 2]) * y + np.int64(H[t, 3]) * z)
    mx, my, mz = H[t, 4] * x, H[t, 5] * y, H[t, 6] * z
    we75 = 75.0 * H[t, 0] * (we - W[o])
    df = float(d_int) + ((mx + my + mz) - we75)
    bound = abs(float(d_int)) + abs(mx) + abs(my) + abs(mz) + abs(we75)
    if abs(df) > 1e-14 * bound + 1e-9 * (abs(x) + abs(y) + abs(z)):
        return 1 if df > 0 else -1
    return _power(P, W, V, t, e, s)


@numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
def _orient_with(P, V, t, j, p):
    """Orientation of tetrahedron t with its corner j replaced by point p."""
    return _orient(P, p if j == 0 else V[t, 0], p if j == 1 else V[t, 1],
                   p if j == 2 else V[t, 2], p if j == 3 else V[t, 3])


@numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
def _infinite_at(V, t, inf):
    for i in range(4):
        if V[t, i] == inf:
            return i
    return -1


@numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
def _conflict(P, W, V, N, H, t, p, px, py, pz, pw, inf, s):
    if H[t, 0] != 0.0:
        return _power_cached(P, W, V, H, t, p, px, py, pz, pw, s) < 0
    k = _infinite_at(V, t, inf)
    o = _orient_with(P, V, t, k, p)
    if o != 0:
        return o > 0
    return _power_cached(P, W, V, H, N[t, k], p, px, py, pz, pw, s) < 0


# The orthoball's certificate (the block fill's, ``tessellate._block_fill``). In lattice
# coordinates the metric is M = I - 0.12 J (J all ones: 75 |q|^2 = 75 |p|^2 - 9 (sum p)^2),
# with M^-1 = I + 0.1875 J, whose diagonal 1.1875 gives an ellipsoid's extent per axis.
@numba.njit(cache=True, nogil=True, _nrt=False)
def conflict_ball(P, W, V, t):
    """A box that holds every lattice point that could conflict with tetrahedron ``V[t]``
    (corner indices into points ``P`` ``(n, 3)``, weights ``W`` in [0, 1e-3)): its centre
    ``(x, y, z)`` and half-width ``h``; such points lie strictly within ``h`` of the
    centre along each axis.

    With corner ``o`` at the origin and the other corners' edges ``e_i`` (integer rows of
    ``A``), the orthocentre ``c`` solves ``2 A M c = b``, ``b_i = e_i.M e_i - (w_i - w_o)``,
    and a point ``q`` conflicts when ``|q - c|_M^2 - w_q < |c|_M^2 - w_o``: only inside the
    ball ``|q - c|_M^2 < R^2 = |c|_M^2 + 1e-3``, whose extent along an axis is
    ``R sqrt(1.1875)``. ``y = M c = A^-1 b / 2`` from integer cross products and
    determinant; float64 rounds ``y`` and the extent by a few 1e-16 of the sum of the
    terms' magnitudes ``Y`` (``b`` is rounded, the rest exact or nearly), and ``h`` adds
    a margin of 1e-9 (1 + Y + R)."""
    o = V[t, 0]
    ax, ay, az = _edge(P, V[t, 1], o)
    bx, by, bz = _edge(P, V[t, 2], o)
    cx, cy, cz = _edge(P, V[t, 3], o)
    ba, bb, bc = (_half_b(ax, ay, az, W[V[t, 1]] - W[o]), _half_b(bx, by, bz, W[V[t, 2]] - W[o]),
                  _half_b(cx, cy, cz, W[V[t, 3]] - W[o]))
    # A^-1's columns: the cross products of rows (b, c), (c, a), (a, b), over det A.
    ux, uy, uz = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx
    vx, vy, vz = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax
    wx, wy, wz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    det = 2.0 * (ax * ux + ay * uy + az * uz)
    yx = (ux * ba + vx * bb + wx * bc) / det
    yy = (uy * ba + vy * bb + wy * bc) / det
    yz = (uz * ba + vz * bb + wz * bc) / det
    mag = max(abs(ux * ba) + abs(vx * bb) + abs(wx * bc), abs(uy * ba) + abs(vy * bb)
              + abs(wy * bc), abs(uz * ba) + abs(vz * bb) + abs(wz * bc)) / abs(det)
    shift = 0.1875 * (yx + yy + yz)  # c = M^-1 y = y + 0.1875 (sum y)
    ext = np.sqrt(((yx + shift) * yx + (yy + shift) * yy + (yz + shift) * yz + 1e-3) * 1.1875)
    return (P[o, 0] + yx + shift, P[o, 1] + yy + shift, P[o, 2] + yz + shift,
            ext + 1e-9 * (1.0 + mag + ext))


@numba.njit(cache=True, nogil=True, inline="always")
def _edge(P, v, o):
    return (np.int64(P[v, 0]) - P[o, 0], np.int64(P[v, 1]) - P[o, 1],
            np.int64(P[v, 2]) - P[o, 2])


@numba.njit(cache=True, nogil=True, inline="always")
def _half_b(x, y, z, dw):
    """``b_i = e_i.M e_i - (w_i - w_o)`` of edge ``e_i = (x, y, z)``."""
    s = x + y + z
    return (25 * (x * x + y * y + z * z) - 3 * s * s) / 25.0 - dw


# The slots of a boundary tetrahedron's corners in a new one's slots 1-3 (slot 0 the new
# point, in the slot j given): corner j to slot j and the other two swapped (j > 0).
_SLOTS = np.array([[0, 1, 2, 3], [0, 0, 3, 2], [0, 3, 0, 1], [0, 2, 1, 0]])


def _aligned(m: int, a: np.ndarray, dtype=np.float64) -> np.ndarray:
    """``(m, 8)`` rows of ``dtype`` aligned on 64 bytes (in one cache line each), the first
    ``a``'s."""
    size = np.dtype(dtype).itemsize
    buf = np.zeros(8 * m + 64 // size, dtype)
    buf = buf[(-buf.ctypes.data % 64) // size:][:8 * m].reshape(m, 8)
    buf[:len(a)] = a
    return buf


def _grown(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` with room for ``n`` rows, the new ones -1."""
    b = np.full((n,) + a.shape[1:], -1, a.dtype)
    b[:len(a)] = a
    return b


def regular_tetrahedra(P: np.ndarray, W: np.ndarray) -> np.ndarray:
    """The finite tetrahedra ``(m, 4)`` (point indices, positively ordered) of the regular
    triangulation of lattice points ``P`` ``(n, 3)`` (distinct, spanning 3D and less than
    MAX_EXTENT along each axis, any integer dtype) with weights ``W`` (below 1e-3),
    inserted in order."""
    return Triangulation(P, W).tetrahedra()


class Triangulation:
    """The regular triangulation of lattice points (as ``regular_tetrahedra``'s), which
    takes more points (``insert``): the result is the triangulation of all of them."""

    def __init__(self, P: np.ndarray, W: np.ndarray):
        n = len(P)
        # Contiguous: the kernels are compiled per dtype and memory layout, and a view
        # (a slice, a transpose) would compile them once more.
        self.P, self.W = np.ascontiguousarray(P), np.ascontiguousarray(W)
        P, W = self.P, self.W
        self._first = _first_tetrahedron(P)
        # The tetrahedra (corners, then neighbours: one cache line, as the walk and the
        # conflict search wait on memory), their forms and marks (another line: _form,
        # _insert), free slots, and buffers for one insertion (its cavity, its boundary,
        # and its star's vertices: seen, numbered, relative to the new point, and edges);
        # about 6.5 tetrahedra per point.
        self._T = _aligned(7 * n + 64, np.zeros((0, 8)), np.int32)
        self._H = _aligned(len(self._T), np.zeros((0, 8)))
        self._free = np.zeros(len(self._T), np.int32)
        self._cav, self._bf = np.zeros(64, np.int64), np.zeros((64, 5), np.int64)
        self._edges, self._rel = np.zeros((64, 64), np.int64), np.zeros((64, 4))
        self._drel = np.zeros(64)
        self._seen, self._local = np.zeros(n + 1, np.int64), np.zeros(n + 1, np.int64)
        self._scratch = np.zeros(24)  # the exact power test's
        # Tetrahedra, free slots, hint, stamp, next point.
        self._counts = np.array([_start(P, W, self._T, self._H, self._first, n), 0, 0, 0, 2])
        self._run()

    def insert(self, P: np.ndarray, W: np.ndarray) -> None:
        """Insert more points ``(k, 3)`` (distinct from those in, all together spanning
        less than MAX_EXTENT along each axis), in order, with their weights ``(k,)``."""
        n = len(self.P)
        self.P, self.W = np.concatenate([self.P, P]), np.concatenate([self.W, W])
        _renumbered(self._T, self._counts[0], n, len(self.P))  # the infinite vertex
        self._seen = _grown(self._seen, len(self.P) + 1)
        self._local = np.zeros(len(self.P) + 1, np.int64)
        self._counts[4] = n
        self._run()

    def tetrahedra(self) -> np.ndarray:
        """The finite tetrahedra ``(m, 4)``, positively ordered."""
        return _finite(self._T, self._counts[0], len(self.P))

    def _run(self) -> None:
        # Compiled loops that never reallocate (in numba a reallocated array costs an
        # atomic reference count at every use, half the time): the inner one stops where
        # an array is full and resumes once it has grown.
        while full := _insert(self.P, self.W, self._T, self._H, self._free, self._cav,
                              self._bf, self._edges, self._seen, self._local, self._rel,
                              self._drel, self._counts,
                              self._first, self._scratch):
            if full == 1:
                size = 2 * len(self._T)
                self._T, self._H, self._free = (_aligned(size, self._T, np.int32),
                                                _aligned(size, self._H), _grown(self._free, size))
            elif full == 2:
                self._cav, self._bf = (_grown(self._cav, 2 * len(self._cav)),
                                       _grown(self._bf, 2 * len(self._bf)))
            else:
                size = 2 * len(self._edges)
                self._edges = np.zeros((size, size), np.int64)
                self._rel, self._drel = np.zeros((size, 4)), np.zeros(size)


@numba.njit(cache=True, nogil=True)
def _renumbered(T, n_tets, old, new):
    """Vertex ``old`` of the tetrahedra ``T[:n_tets]`` renamed ``new``."""
    for t in range(n_tets):
        for i in range(4):
            if T[t, i] == old:
                T[t, i] = new


@numba.njit(cache=True, nogil=True)
def _first_tetrahedron(P):
    """Points 0, 1, the first off their line and the first off their plane, positively
    ordered."""
    i2 = 2
    while True:
        cx = (P[1, 1] - P[0, 1]) * (P[i2, 2] - P[0, 2]) - (P[1, 2] - P[0, 2]) * (P[i2, 1] - P[0, 1])
        cy = (P[1, 2] - P[0, 2]) * (P[i2, 0] - P[0, 0]) - (P[1, 0] - P[0, 0]) * (P[i2, 2] - P[0, 2])
        cz = (P[1, 0] - P[0, 0]) * (P[i2, 1] - P[0, 1]) - (P[1, 1] - P[0, 1]) * (P[i2, 0] - P[0, 0])
        if cx != 0 or cy != 0 or cz != 0:
            break
        i2 += 1
    i3 = i2 + 1
    while _orient(P, 0, 1, i2, i3) == 0:
        i3 += 1
    if _orient(P, 0, 1, i2, i3) < 0:
        return np.array([0, 1, i3, i2], np.int32)
    return np.array([0, 1, i2, i3], np.int32)


@numba.njit(cache=True, nogil=True)
def _start(P, W, T, H, first, inf):
    """The first tetrahedron and the 4 infinite ones on its facets in ``T``; returns 5."""
    # (Element by element here and below: an array assigned to a slice compiles the
    # shape check's error message, seconds of numba compilation.)
    for s in range(5):
        for i in range(4):
            T[s, i] = first[i]
    for j in range(4):  # corner j replaced by the infinite vertex, two others swapped
        T[1 + j, j] = inf
        a, b = (j + 1) % 4, (j + 2) % 4
        T[1 + j, a], T[1 + j, b] = T[1 + j, b], T[1 + j, a]
    for s in range(5):  # neighbours: the one other tetrahedron without corner T[s, i]
        for i in range(4):
            for o in range(5):
                if o != s and not (T[o, :4] == T[s, i]).any():
                    T[s, 4 + i] = o
        _cache_form(P, W, T[:, :4], H, s, inf)
    return 5


@numba.njit(cache=True, nogil=True)
def _finite(T, n_tets, inf):
    """The live tetrahedra without the infinite vertex."""
    m = 0
    for t in range(n_tets):
        m += T[t, 0] >= 0 and _infinite_at(T, t, inf) < 0
    out = np.empty((m, 4), np.int64)
    m = 0
    for t in range(n_tets):
        if T[t, 0] >= 0 and _infinite_at(T, t, inf) < 0:
            for i in range(4):
                out[m, i] = T[t, i]
            m += 1
    return out


@numba.njit(cache=True, nogil=True, _nrt=False)
def _insert(P, W, T, H, free, cav, bf, edges, seen, local, rel, drel, counts,
            first, scratch):
    """Insert points ``counts[4]`` on (but the first tetrahedron's); returns 0 when all
    are, else which array is full (1 the tetrahedra, 2 the cavity, 3 the edge table) with
    ``counts`` where to resume."""
    n, inf = len(P), len(P)
    V, N = T[:, :4], T[:, 4:]
    n_tets, n_free, hint, stamp, p = counts[0], counts[1], counts[2], counts[3], counts[4]
    side = edges.shape[0]
    while p < n:
        if p == first[2] or p == first[3]:
            p += 1
            continue
        stamp += 1
        px, py, pz, pw = np.int64(P[p, 0]), np.int64(P[p, 1]), np.int64(P[p, 2]), W[p]
        # Locate: walk towards p through faces it lies strictly beyond (the walk ends
        # whichever face it tries first).
        t = hint
        k = _infinite_at(V, t, inf)
        if k >= 0:
            t = N[t, k]
        steps = 0
        while True:
            nxt = -1
            for jj in range(4):
                j = (steps + jj) & 3
                if _orient_with(P, V, t, j, p) < 0:
                    nxt = N[t, j]
                    break
            if nxt < 0 or _infinite_at(V, nxt, inf) >= 0:
                t = t if nxt < 0 else nxt
                break
            t = nxt
            steps += 1
        # The conflict region (breadth first) and its boundary facets; a tetrahedron's
        # mark (in its form's row: one cache line) is 2 stamp + 1 in conflict, 2 stamp not
        # (tested this insertion), and the rows of a conflict's neighbours are prefetched.
        H[t, 7] = 2 * stamp + 1
        cav[0] = t
        for jj in range(4):
            _prefetch(H, N[t, jj])
            _prefetch(V, N[t, jj])
        nc, nb = 1, 0
        i = 0
        full = 0
        while i < nc and full == 0:
            t = cav[i]
            i += 1
            for j in range(4):
                o = N[t, j]
                mark = np.int64(H[o, 7])
                if mark >> 1 != stamp:
                    mark = 2 * stamp + _conflict(P, W, V, N, H, o, p, px, py, pz, pw, inf, scratch)
                    H[o, 7] = mark
                    if mark & 1:
                        if nc == len(cav):
                            full = 2
                            break
                        cav[nc] = o
                        nc += 1
                        for jj in range(4):  # what its turn will read
                            _prefetch(H, N[o, jj])
                            _prefetch(V, N[o, jj])
                        continue
                if not mark & 1:
                    if nb == len(bf):
                        full = 2
                        break
                    bf[nb, 0], bf[nb, 1] = t, j
                    nb += 1
        if full == 0 and nb // 2 + 2 > side:  # the boundary's vertices (a sphere's)
            full = 3
        if full == 0 and n_tets + nb - n_free > len(T):
            full = 1
        if full:
            break
        # Star the boundary from p: on boundary facet (t, j), t's corners with p in slot 0
        # (slots 0 and j swapped, and the other two: an even permutation). A new
        # tetrahedron's face opposite its corner i > 0 meets the new one across the
        # boundary edge it holds, which the other holds reversed: the ordered edges
        # (V[2], V[3]), (V[3], V[1]), (V[1], V[2]) (slots (0, a, b, i) even). ``edges``
        # holds the face of each ordered edge, of the boundary's vertices numbered as they
        # come (``local``), with their coordinates relative to p, lifts and weights less
        # p's in ``rel`` (for the new forms).
        nv = 0
        for f in range(nb):
            t, j = bf[f, 0], bf[f, 1]
            if n_free:
                n_free -= 1
                nt = free[n_free]
            else:
                nt = n_tets
                n_tets += 1
            V[nt, 0] = p
            finite = True
            for i in range(1, 4):
                v = V[t, _SLOTS[j, i]]
                V[nt, i] = v
                finite &= v != inf
                if seen[v] != stamp:
                    seen[v] = stamp
                    local[v] = nv
                    if v != inf:
                        x, y, z, lift = _relative(P, v, p)
                        rel[nv, 0], rel[nv, 1], rel[nv, 2], rel[nv, 3] = (
                            float(x), float(y), float(z), float(lift))
                        drel[nv] = W[v] - pw
                    nv += 1
                bf[f, 1 + i] = local[v]
            a, b, c = bf[f, 2], bf[f, 3], bf[f, 4]
            if finite:
                _form(H, nt, rel[a, 0], rel[a, 1], rel[a, 2], rel[a, 3], drel[a],
                      rel[b, 0], rel[b, 1], rel[b, 2], rel[b, 3], drel[b],
                      rel[c, 0], rel[c, 1], rel[c, 2], rel[c, 3], drel[c])
            else:
                H[nt, 0] = 0.0
            o = N[t, j]
            N[nt, 0] = o
            for jj in range(4):
                x = N[o, jj]
                N[o, jj] = nt if x == t else x
            H[nt, 7] = 0.0
            edges[b, c], edges[c, a], edges[a, b] = nt, nt, nt
            bf[f, 0] = nt
        for f in range(nb):
            nt, a, b, c = bf[f, 0], bf[f, 2], bf[f, 3], bf[f, 4]
            N[nt, 1], N[nt, 2], N[nt, 3] = edges[c, b], edges[a, c], edges[b, a]
        hint = nt
        for c in range(nc):
            V[cav[c], 0] = -1
            free[n_free] = cav[c]
            n_free += 1
        p += 1
    counts[0], counts[1], counts[2], counts[3], counts[4] = n_tets, n_free, hint, stamp, p
    return full if p < n else 0
