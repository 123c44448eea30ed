"""Shapes with known answers, and naive reference implementations."""

import itertools

import numpy as np


def grid(shape):
    """(prod(shape), d) lattice points in C order: row i*n1*n2 + j*n2 + k is (i, j, k)."""
    return np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(
        -1, len(shape)).astype(float)


def ball(n, radius=0.4, d=3):
    """Density 1 - |x - c| / (radius * n) on an n^d lattice: inside (>= 0) is a ball."""
    g = np.indices((n,) * d).astype(float)
    r = np.sqrt(((g - (n - 1) / 2) ** 2).sum(0))
    return 1 - r / (radius * n), radius * n


def torus(n, big=0.3, small=0.12):
    g = np.indices((n,) * 3).astype(float) - (n - 1) / 2
    q = np.sqrt(g[0] ** 2 + g[1] ** 2) - big * n
    return small * n - np.sqrt(q**2 + g[2] ** 2)


def naive_kuhn_active(labels):
    """Count the active Kuhn simplices of a whole lattice with plain loops."""
    d = labels.ndim
    count = 0
    for c in itertools.product(*[range(s - 1) for s in labels.shape]):
        for p in itertools.permutations(range(d)):
            v = np.array(c)
            labs = [labels[tuple(v)]]
            for ax in p:
                v = v.copy()
                v[ax] += 1
                labs.append(labels[tuple(v)])
            count += (min(labs) == 0) and (max(labs) == 1)
    return count


def qp_energy_optimum(mesh, margin):
    """The optimum of the energy criterion under the simplex constraints, by an independent
    interior-point QP solver (Clarabel) in barycentric coordinates: min |D S lam|^2 with
    sum_k lam_ik = 1 and lam >= margin. Returns (energy, positions)."""
    import clarabel
    import scipy.sparse as sp

    s = np.asarray(mesh.simplices)
    e = np.asarray(mesh.edges)
    n, k, d = s.shape
    rows = np.repeat(np.arange(n * d).reshape(n, d), k, axis=1).reshape(n, d, k)
    cols = np.repeat(np.arange(n * k).reshape(n, 1, k), d, axis=1)
    smap = sp.csr_matrix((np.swapaxes(s, 1, 2).ravel(), (rows.ravel(), cols.ravel())),
                         shape=(n * d, n * k))
    m = len(e)
    r = np.arange(m * d)
    c0 = (e[:, 0, None] * d + np.arange(d)).ravel()
    c1 = (e[:, 1, None] * d + np.arange(d)).ravel()
    diff = sp.csr_matrix((np.r_[np.ones(m * d), -np.ones(m * d)], (np.r_[r, r], np.r_[c0, c1])),
                         shape=(m * d, n * d))
    q = diff @ smap
    p = sp.triu(2 * (q.T @ q)).tocsc()
    eq = sp.csr_matrix((np.ones(n * k), (np.repeat(np.arange(n), k), np.arange(n * k))),
                       shape=(n, n * k))
    a = sp.vstack([eq, -sp.identity(n * k)]).tocsc()
    b = np.r_[np.ones(n), -margin * np.ones(n * k)]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(p, np.zeros(n * k), a, b,
                                 [clarabel.ZeroConeT(n), clarabel.NonnegativeConeT(n * k)],
                                 settings).solve()
    assert str(sol.status) == "Solved"
    x = np.einsum("nk,nkd->nd", np.asarray(sol.x).reshape(n, k), s)
    diffs = x[e[:, 0]] - x[e[:, 1]]
    return float((diffs**2).sum()), x


def epi():
    """The first volume of the EPI brain that ships inside nibabel's wheel:
    (volume, voxel size); skips the test when nibabel is missing."""
    import os

    import pytest

    nib = pytest.importorskip("nibabel")
    path = os.path.join(os.path.dirname(nib.__file__), "tests", "data", "example4d.nii.gz")
    img = nib.load(path)
    return np.asarray(img.dataobj)[..., 0].astype(float), np.array(img.header.get_zooms()[:3],
                                                                   float)


def global_lattice_tessellation(labels):
    """The active simplices of a segmented lattice the way dmtjax first built them: Kuhn
    simplices of the cells without an unknown corner, and for the hole cells (those with
    one) the tessellation of all of their valid corners at once (compressed along the
    diagonal, lattice weights), its simplices with a centroid in a hole cell. Returns a
    set of sorted tuples of flat point indices."""
    from dmtjax._extraction.tessellate import _compressed, delaunay, kuhn, lattice_weights

    d = labels.ndim
    cube = list(itertools.product((0, 1), repeat=d))
    ncell = tuple(n - 1 for n in labels.shape)
    holes = np.zeros(ncell, bool)
    for off in cube:
        holes |= labels[tuple(slice(o, o + n) for o, n in zip(off, ncell))] < 0
    _, coords, _ = kuhn(np.argwhere(~holes), labels.shape)
    rows = [np.ravel_multi_index(np.moveaxis(coords, -1, 0), labels.shape)]
    corners = np.zeros(labels.shape, bool)
    for off in cube:
        corners[tuple(slice(o, o + n) for o, n in zip(off, ncell))] |= holes
    pts = np.argwhere(corners & (labels >= 0))
    if len(pts) > d and np.linalg.matrix_rank(pts - pts[0]) == d:
        flat = np.ravel_multi_index(pts.T, labels.shape)
        simp, _ = delaunay(_compressed(pts.astype(float)), lattice_weights(flat), strict=False)
        cell = np.minimum(np.floor(pts[simp].mean(1)).astype(int), np.array(ncell) - 1)
        rows.append(flat[simp[holes[tuple(cell.T)]]])
    s = np.concatenate(rows)
    lab = labels.ravel()[s]
    s = s[(lab.min(1) == 0) & (lab.max(1) == 1)]
    return set(map(tuple, np.sort(s, axis=1)))


def conforming_with_every_facet_point(mesh):
    """The conforming surface as built before facet points were left out, with plain loops
    over the rings: points are the vertices, one hub per 3D ring, then every facet point
    in the order of ``mesh.edges``; consecutive ring vertices ``u, v`` across facet point
    ``f`` give the triangles ``(hub, u, f), (hub, f, v)`` (3D) or the segments ``u -> f``,
    ``f -> v`` (2D), each inside one simplex. Returns ``(points, cells)``."""
    import dmtjax
    from dmtjax._verification.surface import _hubs

    x = np.asarray(mesh.positions, np.float64)
    n, d = mesh.n_vertices, mesh.dim
    edge = {(int(a), int(b)): i for i, (a, b) in enumerate(np.asarray(mesh.edges))}
    hubs = _hubs(mesh, x) if d == 3 else np.zeros((0, d))
    first = n + len(hubs)
    cells = []
    for r, (ring, closed) in enumerate(zip(mesh.rings(), np.asarray(mesh.ring_closed))):
        ring = [int(i) for i in ring]
        pairs = zip(ring, ring[1:] + ring[:1]) if closed else zip(ring[:-1], ring[1:])
        for u, v in pairs:
            f = first + edge[min(u, v), max(u, v)]
            cells += [(u, f), (f, v)] if d == 2 else [(n + r, u, f), (n + r, f, v)]
    pts = np.concatenate([x, hubs, dmtjax.edge_points(mesh, x)])
    return pts, np.array(cells, np.int64).reshape(-1, d)


# The ray-crossing winding numbers in NumPy: the reference for the compiled
# pass (``_crossings``), on small surfaces. The same predicates, operation for operation;
# the candidate pairs from a grid of its own (any grid gives the same result: a triangle
# counts only for queries in its closed projected box).


def _candidates(cmin, cmax, q):
    """(query, cell) pairs whose bounding boxes share a grid cell.

    ``cmin, cmax``: ``(c, k)`` box corners of the cells (segments or triangles) in the k
    coordinates transverse to the ray; ``q``: ``(N, k)`` queries. Returns index arrays.
    """
    k = cmin.shape[1]
    h = 2 * max(float(np.mean(cmax - cmin)) if len(cmin) else 1.0, 1e-12)
    origin = np.minimum(cmin.min(axis=0), q.min(axis=0))
    c0 = np.floor((cmin - origin) / h).astype(np.int64)
    c1 = np.floor((cmax - origin) / h).astype(np.int64)
    qc = np.floor((q - origin) / h).astype(np.int64)
    dims = np.maximum(c1.max(axis=0), qc.max(axis=0)) + 1
    span = c1 - c0 + 1
    counts = np.prod(span, axis=1)
    cid = np.repeat(np.arange(len(cmin)), counts)
    r = np.arange(len(cid)) - np.repeat(np.cumsum(counts) - counts, counts)
    if k == 1:
        cell = c0[cid, 0] + r
        qcell = qc[:, 0]
    else:
        sy = span[cid, 1]
        cell = (c0[cid, 0] + r // sy) * dims[1] + c0[cid, 1] + r % sy
        qcell = qc[:, 0] * dims[1] + qc[:, 1]
    order = np.argsort(cell, kind="stable")
    cell, cid = cell[order], cid[order]
    lo = np.searchsorted(cell, qcell, side="left")
    n = np.searchsorted(cell, qcell, side="right") - lo
    qi = np.repeat(np.arange(len(q)), n)
    ci = cid[np.repeat(lo, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)]
    return qi, ci


def winding_2d(pts, seg, q):
    """Winding numbers of the curves about the points: the signed crossings of the rays
    q + t (1, 0), t > 0, +1 where a segment crosses upwards. Half-open in y (a segment
    counts when min y <= qy < max y); right of q is the sign of one orientation."""
    y = pts[seg][:, :, 1]
    qi, si = _candidates(y.min(axis=1)[:, None], y.max(axis=1)[:, None], q[:, 1:])
    a, b, qq = pts[seg[si, 0]], pts[seg[si, 1]], q[qi]
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    span = (lo <= qq[:, 1]) & (qq[:, 1] < hi)
    up = np.sign(b[:, 1] - a[:, 1])
    o = (b[:, 0] - a[:, 0]) * (qq[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (qq[:, 0] - a[:, 0])
    hit = span & (np.sign(o) == up)  # q left of an upward segment, right of a downward one
    return np.bincount(qi[hit], weights=up[hit], minlength=len(q)).astype(np.int64)


def _sign_orient(pm, pM, q):
    """Sign of orient(pm, pM, q) with exact zeros broken as for q moved by (-eta, 1)*eps."""
    dx, dy = pM[:, 0] - pm[:, 0], pM[:, 1] - pm[:, 1]
    o = dx * (q[:, 1] - pm[:, 1]) - dy * (q[:, 0] - pm[:, 0])
    tie = np.where(dx != 0, np.sign(dx), np.sign(dy))
    return np.where(o != 0, np.sign(o), tie)


def winding_3d(pts, tri, q):
    """Winding numbers of the surface about the points: the signed crossings of the rays
    q + t (1, 0, 0), t > 0, +1 where the ray leaves through a triangle's front. Inside a
    projected triangle (in its closed box, and its three edge orientations, each from its
    endpoints in index order, agree), ahead of q along the ray."""
    yz = pts[:, 1:]
    bmin, bmax = yz[tri].min(axis=1), yz[tri].max(axis=1)
    qi, ti = _candidates(bmin, bmax, q[:, 1:])
    t, qq = tri[ti], q[qi]
    inbox = np.all((bmin[ti] <= qq[:, 1:]) & (qq[:, 1:] <= bmax[ti]), axis=1)
    signs = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        u, v = t[:, i], t[:, j]
        sgn = _sign_orient(yz[np.minimum(u, v)], yz[np.maximum(u, v)], qq[:, 1:])
        signs.append(np.where(u < v, sgn, -sgn))
    s0, s1, s2 = signs
    inside = inbox & (s0 == s1) & (s1 == s2) & (s0 != 0)
    p0, p1, p2 = pts[t[:, 0]], pts[t[:, 1]], pts[t[:, 2]]
    n, d = np.cross(p1 - p0, p2 - p0), p0 - qq
    ahead = np.sign(n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]) == s0
    hit = inside & ahead
    return np.bincount(qi[hit], weights=s0[hit], minlength=len(q)).astype(np.int64)


def winding_reference(p, cells, q):
    """The NumPy reference of ``dmtjax._verification.topology._crossings`` (same arguments)."""
    return (winding_2d if p.shape[1] == 2 else winding_3d)(p, cells, q)


# --------------------------------------------------------------------------------------
# The criteria as plain formulas over the edge list and the rings, differentiated by JAX
# (the library's own versions before their gradients were written out): the reference
# for dmtjax.criteria's values, gradients and Hessian-vector products.


def _ref_edges(mesh):
    import jax.numpy as jnp

    e = jnp.asarray(mesh.edges).reshape(-1, 2)
    return e[:, 0], e[:, 1]


def _ref_norm(v):
    import jax.numpy as jnp

    sq = jnp.sum(v * v, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1)), 0)


def _ref_unit(v):
    import jax.numpy as jnp

    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    return v * jnp.where(sq > 0, 1 / jnp.sqrt(jnp.where(sq > 0, sq, 1)), 0)


def _ref_real(mesh):
    import jax.numpy as jnp

    return jnp.asarray(mesh.simplex_ids) >= 0


def _ref_corners_2d(x, mesh):
    import jax
    import jax.numpy as jnp

    n = x.shape[0]
    i, j = _ref_edges(mesh)
    ij, ji = jnp.concatenate([i, j]), jnp.concatenate([j, i])
    count = jax.ops.segment_sum(jnp.ones_like(ij), ij, n)
    total = jax.ops.segment_sum(ji, ij, n)
    largest = jax.ops.segment_max(ji, ij, n)
    two = count == 2
    own = jnp.arange(n)
    e0 = x[jnp.where(two, largest, own)] - x
    e1 = x[jnp.where(two, total - largest, own)] - x
    cross = e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]
    dot = jnp.sum(e0 * e1, axis=-1)
    ok = two & (cross * cross + dot * dot > 0)
    return jnp.where(ok, cross, 0), jnp.where(ok, dot, 0), two, ok


def _ref_fan(x, mesh):
    import jax
    import jax.numpy as jnp

    offsets = jnp.asarray(mesh.ring_offsets)
    verts = jnp.asarray(mesh.ring_vertices)
    closed = jnp.asarray(mesh.ring_closed, dtype=bool)
    k = jnp.arange(verts.shape[0])
    p = offsets.shape[0] - 1
    ring = jnp.repeat(jnp.arange(p), jnp.diff(offsets), total_repeat_length=verts.shape[0])
    last = k + 1 == offsets[ring + 1]
    a, b = verts, verts[jnp.where(last, offsets[ring], k + 1)]
    active = (~last | closed[ring]) & _ref_real(mesh)[a]
    fan = active & (jnp.diff(offsets)[ring] >= 3)  # a ring of two has no fan triangle
    sums = jax.ops.segment_sum(jnp.concatenate([x[a], jnp.ones_like(x[a][:, :1])], 1), ring, p)
    centre = (sums[:, :3] / jnp.maximum(sums[:, 3:], 1))[ring]
    tri = 0.5 * jnp.cross(x[a] - centre, x[b] - centre)
    return jnp.where(fan[:, None], tri, 0), ring, a, b, active


def reference_angle(x, mesh):
    import jax.numpy as jnp

    cross, dot, two, ok = _ref_corners_2d(x, mesh)
    phi = jnp.arctan2(jnp.abs(cross), jnp.where(ok, dot, -1))
    real = _ref_real(mesh)
    return jnp.sum(jnp.where(two & real, jnp.degrees(phi), 0)) / jnp.sum(real)


def reference_vector(x, mesh):
    import jax
    import jax.numpy as jnp

    n = x.shape[0]
    i, j = _ref_edges(mesh)
    u = _ref_unit(x[j] - x[i])
    total = jax.ops.segment_sum(jnp.concatenate([u, -u]), jnp.concatenate([i, j]), n)
    deg = jax.ops.segment_sum(jnp.ones(2 * len(i)), jnp.concatenate([i, j]), n)
    c = _ref_norm(total) / jnp.maximum(deg, 1)
    real = _ref_real(mesh)
    return jnp.sum(jnp.where((deg >= 2) & real, c, 0)) / jnp.sum(real)


def reference_area(x, mesh):
    import jax.numpy as jnp

    if x.shape[1] == 2:
        i, j = _ref_edges(mesh)
        return jnp.sum(jnp.where(_ref_real(mesh)[i], _ref_norm(x[j] - x[i]), 0))
    return jnp.sum(_ref_norm(_ref_fan(x, mesh)[0]))


def reference_laplacian(x, mesh):
    import jax
    import jax.numpy as jnp

    n = x.shape[0]
    i, j = _ref_edges(mesh)
    ij = jnp.concatenate([i, j])
    sums = jax.ops.segment_sum(jnp.concatenate([x[j], x[i]]), ij, n)
    deg = jax.ops.segment_sum(jnp.ones(len(ij)), ij, n)[:, None]
    lap = x - sums / jnp.maximum(deg, 1)
    return jnp.sum(jnp.where((deg > 0) & _ref_real(mesh)[:, None], lap * lap, 0))


def reference_energy(x, mesh):
    """The sum over the mesh's edge list of ``|x_i - x_j|^2``."""
    import jax.numpy as jnp

    i, j = _ref_edges(mesh)
    return jnp.sum((x[i] - x[j]) ** 2)


def reference_bending(x, mesh):
    """3D: the pairs of rings of each dual edge found by brute force in NumPy."""
    import jax
    import jax.numpy as jnp

    if x.shape[1] == 2:
        cross, dot, _, ok = _ref_corners_2d(x, mesh)
        theta = jnp.arctan2(cross, jnp.where(ok, -dot, 1))
        return jnp.sum(jnp.where(ok & _ref_real(mesh), theta * theta, 0))
    tri, ring = _ref_fan(x, mesh)[:2]
    p = len(mesh.ring_offsets) - 1
    normal = _ref_unit(jax.ops.segment_sum(tri, ring, p))
    normal = jnp.where((np.diff(mesh.ring_offsets) >= 3)[:, None], normal, 0)
    rings_of = {}  # the rings of each dual edge, ring by ring
    offsets, verts = np.asarray(mesh.ring_offsets), np.asarray(mesh.ring_vertices)
    for r in range(p):
        cycle = verts[offsets[r]:offsets[r + 1]]
        segments = zip(cycle, np.roll(cycle, -1))
        for s, t in list(segments)[:len(cycle) - (not mesh.ring_closed[r])]:
            rings_of.setdefault((min(s, t), max(s, t)), set()).add(r)
    pairs = np.array([sorted(v) for v in rings_of.values() if len(v) == 2]).reshape(-1, 2)
    diff = normal[pairs[:, 0]] - normal[pairs[:, 1]]
    return jnp.sum(diff * diff)


REFERENCE_CRITERIA = {"angle": reference_angle, "vector": reference_vector,
                      "area": reference_area, "laplacian": reference_laplacian,
                      "bending": reference_bending, "energy": reference_energy}


def child_result(code, *args, env):
    """Run ``python -c code tests_dir *args`` in the repository root with ``env`` and
    return the JSON it printed on its last line starting with ``RESULT``."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    tests = Path(__file__).parent
    r = subprocess.run([sys.executable, "-c", code, str(tests), *map(str, args)],
                       capture_output=True, text=True, env=env, timeout=300,
                       cwd=str(tests.parent))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    assert r.returncode == 0 and lines, r.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT"):])
