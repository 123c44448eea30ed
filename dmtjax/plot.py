"""Figures with matplotlib: meshes before and after, curves, convergence."""

from __future__ import annotations

import numpy as np

from ._mesh import DualMesh


def mesh_3d(mesh: DualMesh, ax=None, *, kind: str = "fan", color="#8fb3d9", title=None):
    """A shaded render of a 3D mesh's surface (Poly3DCollection), equal axes."""
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if ax is None:
        ax = plt.figure(figsize=(5, 5)).add_subplot(projection="3d")
    pts, tri = mesh.surface(kind=kind)
    if len(tri):
        p = pts[tri]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        light = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])
        shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
        base = np.array(plt.matplotlib.colors.to_rgb(color))
        ax.add_collection3d(Poly3DCollection(p, facecolors=shade[:, None] * base,
                                             edgecolors="none"))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set(xlim=(c[0] - r, c[0] + r), ylim=(c[1] - r, c[1] + r), zlim=(c[2] - r, c[2] + r))
    ax.set(xlabel="x", ylabel="y", zlabel="z")
    ax.set_box_aspect((1, 1, 1))
    if title:
        ax.set_title(title)
    return ax


def curves_2d(mesh: DualMesh, ax=None, *, points=None, labels=None, title=None, **style):
    """2D curves, optionally over the labelled points (inside filled, outside hollow)."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.figure(figsize=(5, 5)).add_subplot()
    if points is not None and labels is not None:
        p, lab = np.asarray(points), np.asarray(labels)
        ax.scatter(*p[lab == 1].T, s=6, c="k", label="inside")
        ax.scatter(*p[lab == 0].T, s=6, facecolors="none", edgecolors="0.5", label="outside")
    x = np.asarray(mesh.positions)
    for line in mesh.polylines():
        ax.plot(*x[line].T, **{"color": "C3", "lw": 1.2, **style})
    ax.set(xlabel="x", ylabel="y", aspect="equal")
    if title:
        ax.set_title(title)
    return ax
