"""The compiled winding number (``dmtjax._verification.topology._crossings``) against the NumPy
reference (``helpers.winding_reference``): the same integers on random closed surfaces,
on exact ties, and at extreme scales; and the right answer where it is known."""

import itertools

import numpy as np
import pytest
from helpers import grid, winding_reference

import dmtjax
from dmtjax._verification.topology import _crossings, _winding


def _random_mesh(d, seed, n=6):
    """The dual surface of a random small volume (its labels' bubbles and tunnels), each
    vertex at a random position inside its simplex."""
    rng = np.random.default_rng(seed)
    mesh = dmtjax.extract_volume(rng.random((n,) * d) - 0.5, t_in=0.0)
    lam = rng.dirichlet(np.ones(d + 1), mesh.n_vertices)
    return mesh.with_positions(np.einsum("nk,nkd->nd", lam, mesh.simplices))


def _queries(mesh, n, seed):
    """Random points across (and beyond) the box, the lattice points, and the surface's
    own points (exact coincidences with its vertices)."""
    d = mesh.dim
    rng = np.random.default_rng(seed)
    size = np.asarray(mesh.simplices).reshape(-1, d).max(0) + 1
    return np.concatenate([rng.random((600, d)) * (size + 2) - 1.5, grid((n,) * d),
                           mesh.surface()[0][::7]])


@pytest.mark.parametrize("d", [2, 3])
def test_compiled_matches_reference_on_random_surfaces(d):
    for seed in range(4):
        mesh = _random_mesh(d, seed)
        q = _queries(mesh, 6, seed)
        for kind in ("conforming", "fan"):
            w, _ = _winding(mesh, q, kind)
            ref, _ = _winding(mesh, q, kind, count=winding_reference)
            np.testing.assert_array_equal(w, ref, err_msg=f"{d}D seed {seed} {kind}")
        labels = np.asarray(dmtjax.segment(np.random.default_rng(seed).random((6,) * d) - 0.5,
                                           0.0)).ravel()
        g = grid((6,) * d)
        assert dmtjax.point_inclusion(mesh, g, labels) == (0, 0)
        # The grid is the queries' own: any subset gives the same numbers.
        p, cells = mesh.surface()
        k = len(q) // 3
        np.testing.assert_array_equal(np.r_[_crossings(p, cells, q[:k]),
                                            _crossings(p, cells, q[k:])],
                                      _crossings(p, cells, q))


def _voxel_surface(inside):
    """The boundary of the union of the unit voxels (pixels) ``[c, c + 1]^d`` where
    ``inside[c]``, on their lattice, not rotated, so that axis rays run through its
    vertices, edges and faces: points ``(m, d)`` and outward triangles (two per face,
    counter-clockwise seen from outside) or segments (the inside on their left)."""
    d = inside.ndim
    shape = tuple(np.array(inside.shape) + 1)
    padded = np.pad(inside, 1)
    cells = []
    for c in np.argwhere(inside):
        for axis, side in itertools.product(range(d), (0, 1)):
            nb = c + 1  # in padded
            nb[axis] += 2 * side - 1
            if padded[tuple(nb)]:
                continue
            # the face x_axis = c_axis + side; its corners counter-clockwise about +e_axis
            b = [(axis + k) % d for k in range(1, d)]
            loop = [(0,), (1,)] if d == 2 else [(0, 0), (1, 0), (1, 1), (0, 1)]
            corners = []
            for bits in loop:
                v = c.copy()
                v[axis] += side
                v[b] += bits
                corners.append(np.ravel_multi_index(tuple(v), shape))
            # 3D: outward is -e_axis on the lower face. 2D: the pixel counter-clockwise
            # (up its right side, right along its bottom).
            if side == 0 if d == 3 else (side == 0) == (axis == 0):
                corners = corners[::-1]
            if d == 2:
                cells.append(corners)
            else:
                cells += [corners[:3], [corners[0], corners[2], corners[3]]]
    return grid(shape), np.array(cells, np.int64)


def _voxel_truth(inside, q):
    """1 where every voxel whose closed cube holds q is inside, 0 where none is, -1 on the
    surface (some of each)."""
    padded = np.pad(inside, 1)
    out = np.full(len(q), -1)
    for i, x in enumerate(q):  # voxels c with c <= x <= c + 1, +1 for the padding
        v = padded[tuple(slice(int(np.ceil(a)), int(np.floor(a)) + 2) for a in x)]
        out[i] = 1 if v.all() else (0 if not v.any() else -1)
    return out


@pytest.mark.parametrize("d", [2, 3])
def test_exact_ties_on_a_voxel_surface(d):
    # Rays along lattice lines and planes: through the surface's vertices, along its edges,
    # in the planes of its faces. The simulation of simplicity must count every crossing
    # once: the right winding number off the surface, the reference's everywhere.
    rng = np.random.default_rng(d)
    n = 5
    for _ in range(3):
        inside = rng.random((n,) * d) < 0.5
        pts, cells = _voxel_surface(inside)
        half = np.arange(-1, 2 * n + 2) / 2
        q = np.stack(np.meshgrid(*[half] * d, indexing="ij"), -1).reshape(-1, d)
        moved = q[rng.random(len(q)) < 0.3].copy()
        moved[:, 0] = rng.random(len(moved)) * (n + 2) - 1  # any x, on the lattice's rays
        q = np.concatenate([q, moved])
        w = _crossings(pts, cells, q)
        np.testing.assert_array_equal(w, winding_reference(pts, cells, q))
        truth = _voxel_truth(inside, q)
        assert (truth >= 0).sum() > len(q) // 2
        np.testing.assert_array_equal(w[truth >= 0], truth[truth >= 0])


@pytest.mark.parametrize("d", [2, 3])
def test_compiled_matches_reference_at_extreme_scales(d):
    import equinox as eqx

    mesh = _random_mesh(d, seed=9)
    labels = np.asarray(dmtjax.segment(np.random.default_rng(9).random((6,) * d) - 0.5,
                                       0.0)).ravel()
    g, q = grid((6,) * d), _queries(mesh, 6, seed=9)
    base, _ = _winding(mesh, q, "conforming")
    for s in (1e120, 1e-120):
        m = eqx.tree_at(lambda m: (m.simplices, m.positions), mesh,
                        (np.asarray(mesh.simplices) * s, np.asarray(mesh.positions) * s))
        w, _ = _winding(m, q * s, "conforming")
        np.testing.assert_array_equal(w, _winding(m, q * s, "conforming",
                                                  count=winding_reference)[0])
        # (The surface's own points, last, are on it: their side is rounding's.)
        off = slice(0, 600 + len(g))
        np.testing.assert_array_equal(w[off], base[off], err_msg=str(s))
        assert dmtjax.point_inclusion(m, g * s, labels) == (0, 0), s
