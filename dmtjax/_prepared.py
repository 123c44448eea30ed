"""The exact projection into fixed simplices, prepared once for many calls.

Smoothing projects the same n points' simplices every step, so everything that depends
only on the simplices is computed once: the shrunk simplex (the margin) and the inverse
edge matrix that gives barycentric coordinates. Arrays are
kept as structure of arrays (one ``(n,)`` array per scalar) and coordinates relative to
corner 0 of each simplex: XLA then fuses the step into a few vectorised loops, and float32
keeps its accuracy for small simplices far from the origin.

The algorithm (exact Euclidean closest point of a simplex): a point with all barycentric
coordinates >= 0 stays. Otherwise, if its orthogonal projection onto the plane of a facet
it lies outside of falls inside that facet, that is the closest point (every point of the
simplex is at least that far). Otherwise the closest point lies on an edge or a corner:
the nearest of the clamped projections onto the edges. In 2D the facets are the edges.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class Prepared(eqx.Module):
    """Per-simplex data for :func:`project_prepared`; build it with :func:`prepare`.

    Only ``d + d*d + d*d`` numbers per simplex (corner 0, the other corners relative to it,
    the inverse edge matrix): at a million vertices the step is bound by memory traffic,
    so facet and edge data are recomputed from these rather than stored.
    """

    c0: tuple  # d arrays (n,): corner 0 of the shrunk simplex
    corners: tuple  # d*d arrays (n,): corners 1..d relative to corner 0, row-major
    inv: tuple  # d*d arrays (n,): row-major inverse of the edge matrix
    dim: int = eqx.field(static=True)


def prepare(simplices: Float[Array, "n d+1 d"], margin: float = 0.0, dtype=None) -> Prepared:
    """Precompute the data to project into ``simplices`` with ``margin``.

    Differentiable with respect to ``simplices`` (so gradients flow to the input points).
    ``dtype`` defaults to that of ``simplices``.
    """
    s = jnp.asarray(simplices, dtype)
    n, k, d = s.shape
    g = s.mean(axis=1, keepdims=True)
    s = g + (1.0 - k * margin) * (s - g)  # lam >= margin  <=>  shrunk lam >= 0
    c0 = s[:, 0]
    e = s[:, 1:] - c0[:, None]  # (n, d, d) rows are edge vectors
    inv = jnp.linalg.inv(jnp.swapaxes(e, 1, 2))  # lam[1:] = inv @ (x - c0)
    return Prepared(tuple(c0[:, i] for i in range(d)),
                    tuple(e[:, r, c] for r in range(d) for c in range(d)),
                    tuple(inv[:, r, c] for r in range(d) for c in range(d)), d)


def project_prepared(x: Float[Array, "n d"], p: Prepared) -> Float[Array, "n d"]:
    """The exact projection of ``x`` (row i into simplex i), as :func:`dmtjax.project`."""
    d, k = p.dim, p.dim + 1
    # Materialise x: fused into its producer (a gradient, a gather), XLA would recompute
    # the producer at every one of its many uses here (4x slower measured).
    x = jax.lax.optimization_barrier(x)
    r = [x[:, i] - p.c0[i] for i in range(d)]
    inv = [[p.inv[row * d + c] for c in range(d)] for row in range(d)]
    # Barycentric gradients: rows of inv for lam_1..d, minus their sum for lam_0.
    grad = [[-sum(inv[row][c] for row in range(d)) for c in range(d)]] + inv
    lam_rest = [sum(inv[row][c] * r[c] for c in range(d)) for row in range(d)]
    lam = [1 - sum(lam_rest)] + lam_rest
    inside = lam[0] >= 0
    for lj in lam[1:]:
        inside &= lj >= 0
    # Facets: orthogonal projection onto facet j's plane, r - lam_j grad_j / |grad_j|^2,
    # feasible when it lands in the facet (if two are, they coincide).
    oks, cands = [], []
    for j in range(k):
        s = lam[j] / sum(g * g for g in grad[j])
        ok = lam[j] < 0
        for i in range(k):
            if i != j:
                ok &= lam[i] - s * sum(grad[i][c] * grad[j][c] for c in range(d)) >= 0
        oks.append(ok)
        cands.append([r[c] - s * grad[j][c] for c in range(d)])
    # Edges (and with them corners): the nearest clamped projection.
    pts = [[jnp.zeros_like(r[0])] * d] + [[p.corners[a * d + c] for c in range(d)]
                                          for a in range(d)]
    best = by = None
    for a, b in itertools.combinations(range(k), 2):
        v = [pts[b][c] - pts[a][c] for c in range(d)]
        q = [r[c] - pts[a][c] for c in range(d)]
        t = sum(q[c] * v[c] for c in range(d)) / sum(vc * vc for vc in v)
        t = jnp.where(t < 0, 0, jnp.where(t > 1, 1, t))  # not clip: NaN-aware min/max is slow
        dist = sum((q[c] - t * v[c]) ** 2 for c in range(d))
        y = [pts[a][c] + t * v[c] for c in range(d)]
        if best is None:
            best, by = dist, y
        else:
            take = dist < best
            best = jnp.where(take, dist, best)
            by = [jnp.where(take, y[c], by[c]) for c in range(d)]
    out = by
    for ok, cand in zip(oks[::-1], cands[::-1]):
        out = [jnp.where(ok, cand[c], out[c]) for c in range(d)]
    # Points inside come back bit for bit.
    return jnp.stack([jnp.where(inside, x[:, i], out[i] + p.c0[i]) for i in range(d)], axis=1)
