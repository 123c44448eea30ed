"""The dual mesh's rings (``_dual``) against a plain Python walk."""

import numpy as np
import pytest
from scipy.spatial import Delaunay

import dmtjax
from dmtjax._extraction.dual import _NON_CONFORMING, _rings_2d, _rings_3d

# A tetrahedron's edges (i, j) with its other corners (k, l), as in _dual.
TET_EDGES = [(0, 1, 2, 3), (0, 2, 3, 1), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 2, 0), (2, 3, 0, 1)]


def reference_rings(labels, nb, pid):
    """The rings as plain loops: (vertices, next corner, edge corners, offsets, closed).

    An entry is (simplex t, inside corner a, outside corner b, corner c across whose facet
    the ring goes on): per tetrahedron edge with both labels, (i, j, k) or (j, i, l); per
    triangle, the edge (j+2, j+1) from inside to outside, c = j. Its successor is the entry
    of the same edge (point ids) in simplex ``nb[t, c]`` (3D), or that triangle's entry
    (2D). Rings start at the entry without predecessor, else at their smallest; they are
    sorted by edge point ids (3D) or smallest entry (2D), then start.
    """
    n, k = labels.shape
    entries = []
    for t in range(n):
        if k == 4:
            for i, j, kk, ll in TET_EDGES:
                if labels[t, i] != labels[t, j]:
                    entries.append((t, i, j, kk) if labels[t, i] == 1 else (t, j, i, ll))
        else:
            for j in range(3):
                if labels[t, (j + 1) % 3] == 0 and labels[t, (j + 2) % 3] == 1:
                    entries.append((t, (j + 2) % 3, (j + 1) % 3, j))
    index = {(t, pid[t, a], pid[t, b]): e for e, (t, a, b, _) in enumerate(entries)}
    nxt = []
    for t, a, b, c in entries:
        u = nb[t, c]
        if u < 0:
            nxt.append(-1)
        elif k == 3:
            nxt.append(int(u))  # one entry per triangle
        elif (u, pid[t, a], pid[t, b]) in index:
            nxt.append(index[u, pid[t, a], pid[t, b]])
        else:
            raise ValueError(_NON_CONFORMING)
    succ = [e for e in nxt if e >= 0]
    if len(set(succ)) < len(succ):
        raise ValueError(_NON_CONFORMING)
    has_pred = set(succ)
    rings, seen = [], set()
    for e in [e for e in range(len(entries)) if e not in has_pred] + list(range(len(entries))):
        if e in seen:
            continue
        ring = [e]
        while nxt[ring[-1]] >= 0 and nxt[ring[-1]] != e:
            ring.append(nxt[ring[-1]])
        seen.update(ring)
        rings.append((ring, e in has_pred))

    def key(ring):
        t, a, b, _ = entries[ring[0]]
        return ((pid[t, a], pid[t, b]) if k == 4 else min(ring), ring[0])

    rings.sort(key=lambda r: key(r[0]))
    keys = [key(r)[0] for r, _ in rings]
    for (r, closed), kk in zip(rings, keys):
        if closed and keys.count(kk) > 1:
            raise ValueError(_NON_CONFORMING)
    flat = [entries[e] for r, _ in rings for e in r]
    return (np.array([e[0] for e in flat]), np.array([e[3] for e in flat]),
            np.array([e[1:3] for e in flat]).reshape(-1, 2),
            np.r_[0, np.cumsum([len(r) for r, _ in rings])], np.array([c for _, c in rings]))


def rings_of(labels, nb, pid):
    return (_rings_3d(labels, nb, pid, None, True) if labels.shape[1] == 4 else
            _rings_2d(labels, nb))


def lattice_ids(m):
    """Distinct point ids of a volume mesh's corners, from their lattice coordinates."""
    x = np.rint(np.asarray(m.simplices)).astype(np.int64) + 1  # padding at -1
    return x @ 1000 ** np.arange(x.shape[-1])[::-1]


def meshes():
    """(mesh, point ids of its corners, whether the mesh's rings were sorted by those)."""
    rng = np.random.default_rng(0)
    for d, n in ((3, 150), (2, 200)):
        p = rng.random((n, d))
        dens = rng.uniform(-1, 1, n)
        m = dmtjax.extract(p, dens, t_in=0.0)  # closed within the hull
        yield m, np.asarray(m.corners), False  # (sorted by the deduplicated points' ids)
        # Unknown points drop given simplices: open rings, several about some edges.
        m = dmtjax.extract(p, dens, t_in=0.3, t_out=-0.3, simplices=Delaunay(p).simplices)
        yield m, np.asarray(m.corners), True
        vol = rng.random((7,) * 3 if d == 3 else (15, 15))  # the holes' fill
        for pad in (True, False):
            m = dmtjax.extract_volume(vol, t_in=0.6, t_out=0.4, pad=pad)
            yield m, lattice_ids(m), True


@pytest.mark.parametrize("i", range(8))
def test_rings_match_a_plain_walk(i):
    m, pid, same_ids = list(meshes())[i]
    labels, nb = np.asarray(m.labels), np.asarray(m.neighbors)
    ref = reference_rings(labels, nb, pid)
    for a, b in zip(rings_of(labels, nb, pid), ref):
        np.testing.assert_array_equal(a, b)
    if same_ids:
        ours = (m.ring_vertices, m.ring_next, m.ring_edge, m.ring_offsets, m.ring_closed)
        for a, b in zip(ours, ref):
            np.testing.assert_array_equal(a, b)


def star():
    """6 tetrahedra about edge 0-1 (point 0 inside, all others outside): its closed ring
    and 12 open ones about the edges 0-a."""
    th = np.arange(6) * np.pi / 3
    p = np.r_[[[0, 0, -1.0], [0, 0, 1.0]], np.c_[np.cos(th), np.sin(th), np.zeros(6)]]
    t = np.array([[0, 1, 2 + i, 2 + (i + 1) % 6] for i in range(6)])
    m = dmtjax.extract(p, np.r_[1.0, -np.ones(7)], t_in=0.0, simplices=t)
    return np.asarray(m.labels), np.asarray(m.neighbors), np.asarray(m.corners)


def twice(a, shift=0):
    return np.concatenate([a, np.where(a >= 0, a + shift, -1) if shift else a])


@pytest.mark.parametrize("case", ["edge missing", "two predecessors", "two closed rings"])
def test_non_conforming_rings_are_refused(case):
    labels, nb, pid = star()
    assert rings_of(labels, nb, pid)[4].sum() == 1
    if case == "edge missing":  # the next simplex lacks the edge's inside point
        pid = pid.copy()
        pid[1][pid[1] == 0] = 99
    elif case == "two predecessors":  # a copy of simplex 0 runs into simplex 0's successor
        labels, nb, pid = (np.r_[a, a[:1]] for a in (labels, nb, pid))
    else:  # two copies of the star with the same points
        labels, nb, pid = twice(labels), twice(nb, 6), twice(pid)
    for f in (rings_of, reference_rings):
        with pytest.raises(ValueError, match=_NON_CONFORMING):
            f(labels, nb, pid)
