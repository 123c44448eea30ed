"""The regular triangulation of lattice points in 3D, compiled (numba): the hole fill's.

Qhull's lifted hull costs ~50 us per point even on lattice points, which bound an unknown
band's extraction at hundreds of times marching cubes' cost. This is an incremental
(Bowyer-Watson) regular triangulation with exact predicates, in lattice coordinates:

- Points are integer lattice points ``p``, tessellated in the metric of the lattice
  compressed along its diagonal by 0.8 (``_tessellate._compressed``, where Kuhn's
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
"""

from __future__ import annotations

import numba
import numpy as np

# Coordinates (relative to the points' lowest corner) below this keep the integer part of
# the power test within int64; hole_fill uses Qhull beyond.
MAX_EXTENT = 1024


def insertion_order(p: np.ndarray) -> np.ndarray:
    """A biased randomised insertion order (BRIO, Amenta, Choi & Rote 2003) of lattice
    points ``(n, 3)`` in [0, MAX_EXTENT): rounds of geometrically growing size, the last
    half of the points, each along a Morton curve. Raster order would sweep a front of
    long tetrahedra (cavities of ~200 against ~19); a fixed seed keeps it reproducible."""
    code = np.zeros(len(p), np.int64)
    for b in range(MAX_EXTENT.bit_length() - 1):
        for a in range(3):
            code |= ((p[:, a] >> b) & 1) << (3 * b + 2 - a)
    heads = np.random.default_rng(0).geometric(0.5, len(p))  # round: earlier when larger
    return np.lexsort((code, -heads))


@numba.njit(cache=True, nogil=True, inline="always")
def _det3(ax, ay, az, bx, by, bz, cx, cy, cz):
    return ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)


@numba.njit(cache=True, nogil=True)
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


@numba.njit(cache=True, nogil=True)
def _exact_sign(terms):
    """The sign of the exact sum of some doubles (Shewchuk's grow-expansion: the
    components stay non-overlapping, increasing; the sum's sign is the largest's)."""
    e = np.zeros(2 * len(terms))
    k = 0
    for q in terms:
        h = 0
        for j in range(k):
            q, err = _two_sum(q, e[j])
            if err != 0.0:
                e[h] = err
                h += 1
        e[h] = q
        k = h + 1
    for j in range(k - 1, -1, -1):
        if e[j] != 0.0:
            return 1 if e[j] > 0 else -1
    return 0


@numba.njit(cache=True, nogil=True, inline="always")
def _relative(P, v, e):
    """Point v relative to point e, and the integer part of its lift (75 |q|^2)."""
    x, y, z = P[v, 0] - P[e, 0], P[v, 1] - P[e, 1], P[v, 2] - P[e, 2]
    s = x + y + z
    return x, y, z, 75 * (x * x + y * y + z * z) - 9 * s * s


@numba.njit(cache=True, nogil=True)
def _power(P, W, V, t, e):
    """Sign of the power test of point e against finite tetrahedron t (negative: e is in
    conflict, its lift below the plane through t's lifted corners)."""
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
    terms = np.empty(12)
    terms[0] = float(d_int)
    terms[1] = float(d_int - np.int64(terms[0]))
    for i in range(5):
        p = k[i] * w[i]
        kh, kl = _split(k[i])
        wh, wl = _split(w[i])
        terms[2 + 2 * i] = p
        terms[3 + 2 * i] = kl * wl - (((p - kh * wh) - kl * wh) - kh * wl)
    return _exact_sign(terms)


@numba.njit(cache=True, nogil=True)
def _orient_with(P, V, t, j, p):
    """Orientation of tetrahedron t with its corner j replaced by point p."""
    v = V[t]
    return _orient(P, p if j == 0 else v[0], p if j == 1 else v[1], p if j == 2 else v[2],
                   p if j == 3 else v[3])


@numba.njit(cache=True, nogil=True)
def _infinite_at(V, t, inf):
    for i in range(4):
        if V[t, i] == inf:
            return i
    return -1


@numba.njit(cache=True, nogil=True)
def _conflict(P, W, V, N, t, p, inf):
    k = _infinite_at(V, t, inf)
    if k < 0:
        return _power(P, W, V, t, p) < 0
    o = _orient_with(P, V, t, k, p)
    if o != 0:
        return o > 0
    return _power(P, W, V, N[t, k], p) < 0


@numba.njit(cache=True, nogil=True)
def _grow(a, n):
    b = np.empty(n, a.dtype)
    b[:len(a)] = a
    return b


@numba.njit(cache=True, nogil=True)
def _grow2(a, n):
    b = np.full((n, a.shape[1]), -1, a.dtype)
    b[:len(a)] = a
    return b


@numba.njit(cache=True, nogil=True)
def regular_tetrahedra(P, W):
    """The finite tetrahedra ``(m, 4)`` (point indices, positively ordered) of the regular
    triangulation of lattice points ``P`` ``(n, 3)`` (int64, distinct, spanning 3D,
    coordinates in [0, MAX_EXTENT)) with weights ``W`` (below 1e-3), inserted in order."""
    n = len(P)
    inf = n
    # The first tetrahedron: points 0, 1, the first off their line, the first off their plane.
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
    cap = 7 * n + 64  # about 6.5 tetrahedra per point, grown when needed
    V = np.full((cap, 4), -1, np.int32)
    N = np.full((cap, 4), -1, np.int32)
    first = np.array([0, 1, i2, i3], np.int32)
    if _orient(P, 0, 1, i2, i3) < 0:
        first[2], first[3] = i3, i2
    V[0] = first
    for j in range(4):  # corner j replaced by the infinite vertex, two others swapped
        V[1 + j] = first
        V[1 + j, j] = inf
        a, b = (j + 1) % 4, (j + 2) % 4
        V[1 + j, a], V[1 + j, b] = V[1 + j, b], V[1 + j, a]
    for s in range(5):  # neighbours: the one other tetrahedron without corner V[s, i]
        for i in range(4):
            for o in range(5):
                if o != s and not (V[o] == V[s, i]).any():
                    N[s, i] = o
    n_tets = 5
    free = np.empty(cap, np.int64)
    n_free = 0
    mark = np.zeros(cap, np.int32)
    conf = np.zeros(cap, np.bool_)
    cav = np.empty(64, np.int64)
    bf = np.empty((64, 2), np.int64)
    hsize = 256
    hkey = np.full((hsize, 2), -1, np.int64)
    hval = np.empty((hsize, 2), np.int64)
    used = np.empty(hsize, np.int64)
    hint = 0
    rng = np.uint64(88172645463325252)
    for p in range(2, n):
        if p == i2 or p == i3:
            continue
        # Locate: walk towards p through faces it lies strictly beyond.
        t = hint
        k = _infinite_at(V, t, inf)
        if k >= 0:
            t = N[t, k]
        while True:
            rng ^= rng << np.uint64(13)
            rng ^= rng >> np.uint64(7)
            rng ^= rng << np.uint64(17)
            r = int(rng & np.uint64(3))
            nxt = -1
            for jj in range(4):
                j = (r + jj) & 3
                if _orient_with(P, V, t, j, p) < 0:
                    nxt = N[t, j]
                    break
            if nxt < 0 or _infinite_at(V, nxt, inf) >= 0:
                t = t if nxt < 0 else nxt
                break
            t = nxt
        # The conflict region (breadth first) and its boundary facets.
        mark[t] = p + 1
        conf[t] = True
        cav[0] = t
        nc, nb = 1, 0
        i = 0
        while i < nc:
            t = cav[i]
            i += 1
            for j in range(4):
                o = N[t, j]
                if mark[o] != p + 1:
                    mark[o] = p + 1
                    conf[o] = _conflict(P, W, V, N, o, p, inf)
                    if conf[o]:
                        if nc == len(cav):
                            cav = _grow(cav, 2 * nc)
                        cav[nc] = o
                        nc += 1
                        continue
                if not conf[o]:
                    if nb == len(bf):
                        bf = _grow2(bf, 2 * nb)
                    bf[nb, 0], bf[nb, 1] = t, j
                    nb += 1
        # Star the boundary from p; new faces through p meet across their edge opposite p.
        if 4 * nb > hsize:
            while hsize < 4 * nb:
                hsize *= 2
            hkey = np.full((hsize, 2), -1, np.int64)
            hval = np.empty((hsize, 2), np.int64)
            used = np.empty(hsize, np.int64)
        n_used = 0
        for f in range(nb):
            t, j = bf[f, 0], bf[f, 1]
            if n_free:
                n_free -= 1
                nt = free[n_free]
            else:
                if n_tets == len(V):
                    V, N = _grow2(V, 2 * n_tets), _grow2(N, 2 * n_tets)
                    mark, conf = _grow(mark, 2 * n_tets), _grow(conf, 2 * n_tets)
                    free = _grow(free, 2 * n_tets)
                nt = n_tets
                n_tets += 1
            V[nt] = V[t]
            V[nt, j] = p
            o = N[t, j]
            N[nt, j] = o
            for jj in range(4):
                if N[o, jj] == t:
                    N[o, jj] = nt
            mark[nt] = 0
            for i in range(4):
                if i == j:
                    continue
                a, b = -1, -1
                for q in range(4):
                    if q != i and q != j:
                        if a < 0:
                            a = V[nt, q]
                        else:
                            b = V[nt, q]
                a, b = min(a, b), max(a, b)
                h = ((a * 73856093) ^ (b * 19349663)) & (hsize - 1)
                while hkey[h, 0] >= 0 and not (hkey[h, 0] == a and hkey[h, 1] == b):
                    h = (h + 1) & (hsize - 1)
                if hkey[h, 0] < 0:
                    hkey[h, 0], hkey[h, 1] = a, b
                    hval[h, 0], hval[h, 1] = nt, i
                    used[n_used] = h
                    n_used += 1
                else:
                    N[nt, i] = hval[h, 0]
                    N[hval[h, 0], hval[h, 1]] = nt
                    hkey[h, 1] = -2  # matched: each edge is in exactly two new faces
            hint = nt
        for u in range(n_used):
            hkey[used[u], 0] = -1
        for c in range(nc):
            V[cav[c], 0] = -1
            free[n_free] = cav[c]
            n_free += 1
    m = 0
    keep = np.zeros(n_tets, np.bool_)
    for t in range(n_tets):
        keep[t] = V[t, 0] >= 0 and _infinite_at(V, t, inf) < 0
        m += keep[t]
    out = np.empty((m, 4), np.int64)
    m = 0
    for t in range(n_tets):
        if keep[t]:
            out[m] = V[t]
            m += 1
    return out
