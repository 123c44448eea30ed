"""The exact projection into fixed simplices, prepared once for many calls.

Smoothing projects the same n points' simplices every step, so everything that depends
only on the simplices is computed once: the shrunk simplex (the margin) and what the
projection needs of it. Arrays are kept as structure of arrays (one ``(n,)`` array per
scalar) and coordinates relative to a corner of each simplex: XLA then fuses the step
into a few vectorised loops, and float32 keeps its accuracy for small simplices far from
the origin.

Two exact algorithms, chosen per simplex by :func:`prepare`:

* :class:`Orthoscheme`, for simplices whose corners form a path ``v_0 -> ... -> v_d`` of
  mutually orthogonal steps ``u_k = v_k - v_{k-1}``: every Kuhn (Freudenthal) simplex of a
  lattice, so every simplex of :func:`dmtjax.extract_volume` without unknown voxels, and
  the right triangles of a 2D image. Writing ``x = v_0 + sum_k y_k u_k``, the simplex is
  ``1 >= y_1 >= ... >= y_d >= 0`` and ``|x - x'|^2 = sum_k |u_k|^2 (y_k - y'_k)^2``: the
  closest point is the weighted isotonic (non-increasing) regression of ``y`` with weights
  ``|u_k|^2``, clipped to ``[0, 1]`` (clipping an isotonic regression solves it with equal
  bounds on every coordinate). For ``d <= 3`` the regression has the closed min-max form
  ``y_i = min_{j<=i} max_{k>=i} mean_w(y_j..y_k)``: about 60 operations, against about 450
  for the general algorithm.
* :class:`Prepared`, for any simplex: a point with all barycentric coordinates >= 0
  stays. Otherwise, if its orthogonal projection onto the plane of a facet it lies outside
  of falls inside that facet, that is the closest point (every point of the simplex is at
  least that far). Otherwise the closest point lies on an edge or a corner: the nearest of
  the clamped projections onto the edges. In 2D the facets are the edges.

Both return points inside their simplex bit for bit unchanged.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numba
import numpy as np
from jaxtyping import Array, Float

from .._util.threads import in_parallel, pieces, read_only


def _where_min(a, b):
    return jnp.where(a < b, a, b)  # not jnp.minimum: NaN-aware min/max is slow on CPU


def _where_max(a, b):
    return jnp.where(a > b, a, b)


def _rows(cols) -> Array:
    """Columns ``(n,)`` as the rows of one ``(n, d)`` array. A projection's result written
    as one expression on rows, its per-point decisions as columns (``t[:, None] * rows``),
    is compiled once for every coordinate; a stack of ``d`` column expressions compiled
    (and computed) the decisions ``d`` times."""
    return jnp.stack(cols, axis=1)


def _least(values: list) -> Array:
    out = values[0]
    for v in values[1:]:
        out = _where_min(v, out)
    return out


class Prepared(eqx.Module):
    """Any simplices, for :func:`project_prepared`; build it with :func:`prepare`.

    Only ``d + d*d + d*d`` numbers per simplex (corner 0, the other corners relative to it,
    the inverse edge matrix): facet and edge data are recomputed from these rather than
    stored, which is faster on large meshes (less memory traffic).
    """

    c0: tuple  # d arrays (n,): corner 0 of the shrunk simplex
    rel: tuple  # d*d arrays (n,): corners 1..d relative to corner 0, row-major
    inv: tuple  # d*d arrays (n,): row-major inverse of the edge matrix
    dim: int = eqx.field(static=True)

    def corners(self) -> Float[Array, "n d+1 d"]:
        """The shrunk simplices (the feasible set of each point)."""
        d = self.dim
        c0 = jnp.stack(self.c0, axis=-1)
        rest = jnp.stack(self.rel, axis=-1).reshape(-1, d, d) + c0[:, None]
        return jnp.concatenate([c0[:, None], rest], axis=1)

    def take(self, idx) -> Prepared:
        """The same for the points ``idx`` only."""
        return jax.tree.map(lambda a: a[idx], self)

    def min_dot(self, g: Float[Array, "n d"]) -> Float[Array, " n"]:
        """Per point, the least ``g[i] . v`` over the corners v of its shrunk simplex."""
        d = self.dim
        base = sum(g[:, c] * self.c0[c] for c in range(d))
        rel = [sum(g[:, c] * self.rel[a * d + c] for c in range(d)) for a in range(d)]
        return base + _least([jnp.zeros_like(base)] + rel)

    def project(self, x: Float[Array, "n d"]) -> Float[Array, "n d"]:
        d, k = self.dim, self.dim + 1
        # Materialise x: fused into its producer (a gradient, a gather), XLA would recompute
        # the producer at every one of its many uses here (several times slower).
        x = jax.lax.optimization_barrier(x)
        r = [x[:, i] - self.c0[i] for i in range(d)]
        inv = [[self.inv[row * d + c] for c in range(d)] for row in range(d)]
        # Barycentric gradients: rows of inv for lam_1..d, minus their sum for lam_0.
        grad = [[-sum(inv[row][c] for row in range(d)) for c in range(d)]] + inv
        lam_rest = [sum(inv[row][c] * r[c] for c in range(d)) for row in range(d)]
        lam = [1 - sum(lam_rest)] + lam_rest
        inside = lam[0] >= 0
        for lj in lam[1:]:
            inside &= lj >= 0
        # The candidates as (n, d) rows from the per-point decisions (columns): see _rows.
        # Facets: orthogonal projection onto facet j's plane, r - lam_j grad_j / |grad_j|^2,
        # feasible when it lands in the facet (if two are, they coincide).
        oks, cands = [], []
        for j in range(k):
            s = lam[j] / sum(g * g for g in grad[j])
            ok = lam[j] < 0
            for i in range(k):
                if i != j:
                    ok &= lam[i] - s * sum(grad[i][c] * grad[j][c] for c in range(d)) >= 0
            oks.append(ok[:, None])
            cands.append(_rows(r) - s[:, None] * _rows(grad[j]))
        # Edges (and with them corners): the nearest clamped projection.
        pts = [[jnp.zeros_like(r[0])] * d] + [[self.rel[a * d + c] for c in range(d)]
                                              for a in range(d)]
        best = by = None
        for a, b in itertools.combinations(range(k), 2):
            v = [pts[b][c] - pts[a][c] for c in range(d)]
            q = [r[c] - pts[a][c] for c in range(d)]
            t = sum(q[c] * v[c] for c in range(d)) / sum(vc * vc for vc in v)
            t = _where_max(_where_min(t, 1), 0)
            dist = sum((q[c] - t * v[c]) ** 2 for c in range(d))
            y = _rows(pts[a]) + t[:, None] * _rows(v)
            if best is None:
                best, by = dist, y
            else:
                closer = dist < best
                best = jnp.where(closer, dist, best)
                by = jnp.where(closer[:, None], y, by)
        out = by
        for ok, cand in zip(oks[::-1], cands[::-1]):
            out = jnp.where(ok, cand, out)
        # Points inside come back bit for bit.
        return jnp.where(inside[:, None], x, out + _rows(self.c0))


class Orthoscheme(eqx.Module):
    """Simplices that are orthoschemes (see the module docstring), for :func:`project_prepared`.

    ``d + d*d + d(d+1)/2`` numbers per simplex: the path's first corner, its steps, and
    the reciprocal sums of their squared lengths (so the step multiplies, never divides).
    """

    v0: tuple  # d arrays (n,): the first corner of the path (of the shrunk simplex)
    steps: tuple  # d*d arrays (n,): step k, coordinate c at k * d + c
    inv_sums: dict  # (j, k) -> (n,): 1 / sum of |step i|^2 for j <= i <= k
    dim: int = eqx.field(static=True)

    def corners(self) -> Float[Array, "n d+1 d"]:
        """The shrunk simplices, corners in path order."""
        d = self.dim
        v0 = jnp.stack(self.v0, axis=-1)
        u = jnp.stack(self.steps, axis=-1).reshape(-1, d, d)
        return jnp.concatenate([v0[:, None], v0[:, None] + jnp.cumsum(u, axis=1)], axis=1)

    def take(self, idx) -> Orthoscheme:
        return jax.tree.map(lambda a: a[idx], self)

    def min_dot(self, g: Float[Array, "n d"]) -> Float[Array, " n"]:
        """Per point, the least ``g[i] . v`` over the corners v of its shrunk simplex."""
        d = self.dim
        dots = [sum(g[:, c] * self.v0[c] for c in range(d))]
        for k in range(d):  # the path's corners: v0 plus the first k + 1 steps
            dots.append(dots[-1] + sum(g[:, c] * self.steps[k * d + c] for c in range(d)))
        return _least(dots)

    def project(self, x: Float[Array, "n d"]) -> Float[Array, "n d"]:
        d, u, inv = self.dim, self.steps, self.inv_sums
        r = [x[:, c] - self.v0[c] for c in range(d)]
        p = [sum(r[c] * u[k * d + c] for c in range(d)) for k in range(d)]  # = w_k y_k
        # mean[j, k]: the weighted mean of y_j..y_k; mean[k, k] = y_k.
        mean = {(j, k): sum(p[j:k + 1]) * inv[j, k] for j in range(d) for k in range(j, d)}
        y = [mean[k, k] for k in range(d)]
        inside = (y[0] <= 1) & (y[-1] >= 0)
        for k in range(d - 1):
            inside &= y[k] >= y[k + 1]
        z = []
        for i in range(d):  # min over j <= i of max over k >= i
            lo = None
            for j in range(i + 1):
                hi = mean[j, i]
                for k in range(i + 1, d):
                    hi = _where_max(hi, mean[j, k])
                lo = hi if lo is None else _where_min(lo, hi)
            z.append(_where_max(_where_min(lo, 1), 0))
        # As (n, d) rows from the decisions z (see _rows).
        step = [_rows(u[k * d:(k + 1) * d]) for k in range(d)]
        return jnp.where(inside[:, None], x,
                         _rows(self.v0) + sum(z[k][:, None] * step[k] for k in range(d)))


class Split(eqx.Module):
    """Orthoschemes and other simplices side by side: each part projects its own points."""

    parts: tuple  # (Orthoscheme, Prepared)
    index: tuple  # per part, int32 (n_part,): the rows of its points, increasing

    def corners(self):
        out = None
        for idx, p in zip(self.index, self.parts):
            c = p.corners()
            if out is None:
                out = jnp.zeros((sum(len(i) for i in self.index),) + c.shape[1:], c.dtype)
            out = out.at[idx].set(c)
        return out

    def take(self, idx):
        """The same for the points ``idx`` only (eager: ``idx`` and ``index`` concrete)."""
        part = np.zeros(sum(len(i) for i in self.index), np.int64)
        local = np.zeros_like(part)
        for i, rows in enumerate(self.index):
            part[np.asarray(rows)] = i
            local[np.asarray(rows)] = np.arange(len(rows))
        idx = np.asarray(idx)
        return _split([p.take(local[idx][part[idx] == i]) for i, p in enumerate(self.parts)],
                      part[idx])

    def project(self, x):
        out = x
        for idx, p in zip(self.index, self.parts):
            out = out.at[idx].set(p.project(x[idx]))
        return out

    def min_dot(self, g):
        out = jnp.zeros(g.shape[0], g.dtype)
        for idx, p in zip(self.index, self.parts):
            out = out.at[idx].set(p.min_dot(g[idx]))
        return out


def _split(parts, part):
    """The :class:`Split` of ``parts`` (the points with ``part == i`` in parts[i], in
    order), or the one part that holds all points."""
    rows = [np.flatnonzero(part == i) for i in range(len(parts))]
    for p, r in zip(parts, rows):
        if len(r) == len(part):
            return p
    return Split(tuple(parts), tuple(r.astype(np.int32) for r in rows))


_CHUNK = 1 << 14


def orthoscheme_paths(simplices: np.ndarray) -> np.ndarray:
    """Per simplex a corner order ``(d+1,)`` along which it is an orthoscheme (the steps
    between consecutive corners mutually orthogonal, to rounding of the input), or -1s.

    Every path's steps are edges of the simplex, so the edges' lengths and the dot products
    of pairs of edges are computed once, coordinate by coordinate on contiguous ``(n,)``
    rows, and each of the 12 paths (3D) is three comparisons of those; in chunks that stay
    in the cache (faster than whole arrays on large meshes)."""
    s = np.asarray(simplices)
    if len(s) > _CHUNK:
        return np.concatenate([orthoscheme_paths(s[i:i + _CHUNK])
                               for i in range(0, len(s), _CHUNK)])
    n, k, d = s.shape
    eps = np.finfo(s.dtype).eps if s.dtype.kind == "f" else np.finfo(float).eps
    t = np.ascontiguousarray(s.transpose(1, 2, 0), dtype=np.float64)  # (k, d, n)
    scale = np.abs(t).max(axis=(0, 1)) * (16 * eps)
    edge = {p: t[p[1]] - t[p[0]] for p in itertools.combinations(range(k), 2)}
    norm = {p: np.sqrt(np.einsum("dn,dn->n", e, e)) for p, e in edge.items()}
    tol, dots = {}, {}
    choice = np.full(n, -1)
    paths = [p for p in itertools.permutations(range(k)) if p[0] < p[-1]]  # not reversed
    for i, path in enumerate(paths):
        steps = [tuple(sorted(path[j:j + 2])) for j in range(d)]
        ok = choice < 0
        for a, b in itertools.combinations(steps, 2):
            if (a, b) not in dots:
                dots[a, b] = np.abs(np.einsum("dn,dn->n", edge[a], edge[b]))
                # Rounding of coordinates of size `scale` moves a dot product by about
                # this.
                tol[a, b] = scale * (norm[a] + norm[b])
            ok &= dots[a, b] <= tol[a, b]
        choice[ok] = i
    found = np.asarray(paths)[choice]
    found[choice < 0] = -1
    return found


def shrink(s: Float[Array, "n d+1 d"], margin) -> Float[Array, "n d+1 d"]:
    """The simplices shrunk about their centroids by ``1 - (d+1) margin``: a point's
    barycentric coordinates are all ``>= margin`` exactly when those in the shrunk simplex
    are ``>= 0``. NumPy in, NumPy out; JAX arrays (or tracers) in, JAX out."""
    k = s.shape[1]
    g = (sum(s[:, i] for i in range(k)) / k)[:, None]  # slices: faster than a mean
    return g + (1.0 - k * margin) * (s - g)


def prepare(simplices: Float[Array, "n d+1 d"], margin: float = 0.0, dtype=None):
    """Precompute the data to project into ``simplices`` with ``margin``.

    Orthoschemes get :class:`Orthoscheme`, other simplices :class:`Prepared`, a mix a
    :class:`Split`. Traced ``simplices`` (under differentiation with respect to them) all
    get :class:`Prepared`: its formula stays exact when corners move, the orthoscheme's
    does not. ``dtype`` defaults to that of ``simplices``.

    Concrete simplices are prepared on the host, in ``dtype``, and the result holds NumPy
    arrays (a jitted call moves them to the device; :func:`dmtjax.prepare` does so once):
    done eagerly in JAX, each of its dozens of small operations compiled on its own, it
    took several seconds for a large mesh. The orthoschemes in one compiled pass
    (:func:`_orthoscheme_rows`), which gives what :func:`orthoscheme_paths`, :func:`shrink`
    and :func:`_orthoscheme` give in NumPy (tested), in a fraction of their time.
    Traced ones are prepared in JAX.
    """
    if isinstance(simplices, jax.core.Tracer):
        return _general(shrink(jnp.asarray(simplices, dtype), margin), jnp)
    s = np.asarray(simplices)
    dtype = np.dtype(dtype or (s.dtype if s.dtype.kind == "f" else np.float64))
    n, k, d = s.shape
    if n == 0:
        return _cast(_general(shrink(s.astype(dtype), margin), np), dtype)
    eps = np.finfo(s.dtype if s.dtype.kind == "f" else np.float64).eps
    s = read_only(s)
    sd = read_only(s, dtype)
    packed = np.empty((n, d + d * d + d * (d + 1) // 2), dtype)
    choice = np.empty(n, np.int64)
    in_parallel(_orthoscheme_rows, pieces(0, n), s, sd, dtype.type(1.0 - k * margin), eps,
                _paths(k), packed, choice)
    part = (choice < 0).astype(np.int64)
    rows = [np.flatnonzero(part == i) for i in (0, 1)]
    ortho = _packed_orthoscheme(packed if len(rows[0]) == n else packed[rows[0]], d)
    return _cast(_split([ortho, _general(shrink(sd[rows[1]], margin), np)], part), dtype)


def _paths(k: int) -> np.ndarray:
    """The corner orders that :func:`orthoscheme_paths` tries, in its order."""
    return np.array([p for p in itertools.permutations(range(k)) if p[0] < p[-1]])


@numba.njit(cache=True, nogil=True)
def _orthoscheme_rows(s, sd, factor, eps, paths, out, choice, lo, hi):
    """Per simplex ``lo:hi``: in ``choice``, the index in ``paths`` of its first orthogonal
    path as :func:`orthoscheme_paths` finds it (float64, from ``s``), or -1; for each found,
    its packed :class:`Orthoscheme` row in ``out`` from ``sd`` (``s`` in the target dtype),
    shrunk by ``factor`` about its centroid as :func:`shrink` does, in that dtype."""
    n, k, d = s.shape
    e = np.zeros((k, k, d))
    nrm = np.zeros((k, k))
    c = np.empty((k, d), sd.dtype)
    g = np.empty(d, sd.dtype)
    w = np.empty(d, sd.dtype)
    for i in range(lo, hi):
        choice[i] = -1
        scale = 0.0
        for a in range(k):
            for j in range(d):
                scale = max(scale, abs(np.float64(s[i, a, j])))
        scale *= 16 * eps
        for a in range(k):
            for b in range(a + 1, k):
                q = 0.0
                for j in range(d):
                    e[a, b, j] = np.float64(s[i, b, j]) - np.float64(s[i, a, j])
                    q += e[a, b, j] * e[a, b, j]
                nrm[a, b] = np.sqrt(q)
        for p in range(paths.shape[0]):
            ok = True
            for x in range(d):
                a0, a1 = min(paths[p, x], paths[p, x + 1]), max(paths[p, x], paths[p, x + 1])
                for y in range(x + 1, d):
                    b0 = min(paths[p, y], paths[p, y + 1])
                    b1 = max(paths[p, y], paths[p, y + 1])
                    dot = 0.0
                    for j in range(d):
                        dot += e[a0, a1, j] * e[b0, b1, j]
                    ok &= abs(dot) <= scale * (nrm[a0, a1] + nrm[b0, b1])
            if ok:
                choice[i] = p
                break
        if choice[i] < 0:
            continue
        for j in range(d):
            g[j] = sd[i, 0, j]
            for a in range(1, k):
                g[j] += sd[i, a, j]
            g[j] /= k
            for a in range(k):
                c[a, j] = g[j] + factor * (sd[i, a, j] - g[j])
        path = paths[choice[i]]
        for j in range(d):
            out[i, j] = c[path[0], j]
        for x in range(d):
            w[x] = 0
            for j in range(d):
                u = c[path[x + 1], j] - c[path[x], j]
                out[i, d + x * d + j] = u
                w[x] += u * u
        col = d + d * d
        for a in range(d):
            for b in range(a, d):
                t = w[a]
                for x in range(a + 1, b + 1):
                    t += w[x]
                out[i, col] = 1 / t
                col += 1


def _packed_orthoscheme(packed: np.ndarray, d: int) -> Orthoscheme:
    """The :class:`Orthoscheme` whose fields are the columns of ``packed`` (views: the
    CPU pass of :mod:`dmtjax._smoothing.cpu` reads the rows whole)."""
    cols = [packed[:, j] for j in range(packed.shape[1])]
    keys = [(a, b) for a in range(d) for b in range(a, d)]
    return Orthoscheme(tuple(cols[:d]), tuple(cols[d:d + d * d]),
                       dict(zip(keys, cols[d + d * d:])), d)


def _cast(p, dtype):
    """``p`` with its floating arrays in ``dtype``."""
    return jax.tree.map(lambda a: a.astype(dtype, copy=False) if a.dtype.kind == "f" else a, p)


def _general(s, xp) -> Prepared:
    d = s.shape[-1]
    c0 = s[:, 0]
    e = s[:, 1:] - c0[:, None]  # (n, d, d) rows are edge vectors
    inv = xp.linalg.inv(xp.swapaxes(e, 1, 2)) if len(s) else xp.zeros_like(e)
    return Prepared(tuple(c0[:, i] for i in range(d)),  # lam[1:] = inv @ (x - c0)
                    tuple(e[:, r, c] for r in range(d) for c in range(d)),
                    tuple(inv[:, r, c] for r in range(d) for c in range(d)), d)


def _orthoscheme(s) -> Orthoscheme:
    """``s`` (n, d+1, d): corners in path order."""
    d = s.shape[-1]
    u = s[:, 1:] - s[:, :-1]
    w = (u * u).sum(axis=-1)
    inv = {(j, k): 1 / w[:, j:k + 1].sum(axis=1) for j in range(d) for k in range(j, d)}
    return Orthoscheme(tuple(s[:, 0, c] for c in range(d)),
                       tuple(u[:, k, c] for k in range(d) for c in range(d)), inv, d)


def project_prepared(x: Float[Array, "n d"], p) -> Float[Array, "n d"]:
    """The exact projection of ``x`` (row i into simplex i), as :func:`dmtjax.project`;
    ``p`` from :func:`prepare`."""
    return p.project(x)
