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
