"""Draws the concept page's pictures: python docs/images/make.py (from the repository root).

kuhn_cell.png: a lattice cell split into Kuhn simplices (2D: 2 triangles; 3D: 6
tetrahedra about the main diagonal), as dmtjax.extract_volume splits every cell.
dual_mesh.png: a small 2D image, its Kuhn triangles, the active ones, the dual mesh (one
vertex per active triangle, at its centroid) and its curve, before and after relaxation.
"""

from __future__ import annotations

import itertools
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

import dmtjax  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent


def kuhn_simplices(d: int) -> list[np.ndarray]:
    """The d! Kuhn simplices of the unit cell: from 0, one unit step along each axis in the
    order of a permutation, to (1, ..., 1)."""
    out = []
    for perm in itertools.permutations(range(d)):
        path = [np.zeros(d)]
        for axis in perm:
            path.append(path[-1] + np.eye(d)[axis])
        out.append(np.array(path))
    return out


def kuhn_cell(path):
    fig = plt.figure(figsize=(11, 4.4))
    grid = fig.add_gridspec(2, 5, width_ratios=(1.6, 0.15, 1, 1, 1))
    ax = fig.add_subplot(grid[:, 0])
    for tri, colour in zip(kuhn_simplices(2), ("C0", "C1")):
        ax.fill(*tri.T, color=colour, alpha=0.35, lw=0)
        ax.plot(*np.vstack([tri, tri[:1]]).T, color="k", lw=1)
    ax.plot([0, 1], [0, 1], color="C3", lw=2.5)
    for p in itertools.product((0, 1), repeat=2):
        ax.annotate(str(p), p, textcoords="offset points", xytext=(-14, -14 if p[1] == 0
                    else 6), fontsize=9)
    ax.set(aspect="equal", xlim=(-0.2, 1.2), ylim=(-0.2, 1.2),
           title="2D: 2 triangles, about the\ndiagonal (0,0)–(1,1) (red)")
    ax.axis("off")
    edges = [(a, b) for a, b in itertools.combinations(itertools.product((0, 1), repeat=3), 2)
             if sum(x != y for x, y in zip(a, b)) == 1]
    for k, (tet, perm) in enumerate(zip(kuhn_simplices(3), itertools.permutations("ijk"))):
        ax = fig.add_subplot(grid[k // 3, 2 + k % 3], projection="3d")
        for a, b in edges:  # the cell
            ax.plot(*np.array([a, b]).T, color="0.7", lw=0.7)
        faces = [tet[list(f)] for f in itertools.combinations(range(4), 3)]
        ax.add_collection3d(Poly3DCollection(faces, facecolors=f"C{k}", alpha=0.5,
                                             edgecolors="k", linewidths=0.8))
        ax.plot([0, 1], [0, 1], [0, 1], color="C3", lw=2)
        ax.set_title("steps " + " → ".join(perm), fontsize=9, pad=0)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=20, azim=-58)
        ax.set_axis_off()
    fig.suptitle("3D: 6 tetrahedra, each from (0,0,0) (front left) to (1,1,1) by one unit "
                 "step along\neach axis in one order; all share the main diagonal (red)",
                 fontsize=10, x=0.66)
    fig.subplots_adjust(left=0.02, right=0.99, bottom=0.02, top=0.82, wspace=0.05,
                        hspace=0.15)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def dual_mesh(path):
    n = 7
    g = np.indices((n, n)).astype(float)
    dens = 1 - np.hypot(g[0] - 3.2, (g[1] - 2.9) * 1.15) / 2.3  # inside: an oval blob
    mesh = dmtjax.extract_volume(dens, t_in=0.0, pad=False)
    smoothed = dmtjax.relax(mesh, 100).mesh
    lab = dmtjax.segment(dens, 0.0)
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.4))
    for ax, m, title in ((axes[0], mesh, "extracted: vertices at the centroids"),
                         (axes[1], smoothed, "after 100 relaxation steps")):
        for cell in itertools.product(range(n - 1), repeat=2):
            for tri in kuhn_simplices(2):
                ax.plot(*np.vstack([tri, tri[:1]]).T + np.array(cell)[:, None],
                        color="0.8", lw=0.6)
        for tri in np.asarray(mesh.simplices):
            ax.fill(*tri.T, color="C0", alpha=0.18, lw=0)
        ax.scatter(*np.argwhere(lab == 1).T, s=30, c="k", zorder=3, label="inside sample")
        ax.scatter(*np.argwhere(lab == 0).T, s=30, facecolors="white", edgecolors="0.4",
                   zorder=3, label="outside sample")
        x = np.asarray(m.positions)
        e = np.asarray(m.edges)
        ax.plot(*np.stack([x[e[:, 0]], x[e[:, 1]], np.full((len(e), 2), np.nan)], 1)
                .reshape(-1, 2).T, color="C3", lw=1.6, label="dual edges: the curve")
        ax.scatter(*x.T, s=14, c="C3", zorder=4, label="dual vertex (one per active "
                   "triangle)")
        ax.fill([], [], color="C0", alpha=0.18, label="active triangle (both labels)")
        ax.set(aspect="equal", title=title, xlabel="i", ylabel="j")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=3,
               frameon=False, fontsize=9)
    fig.tight_layout(rect=(0, 0.12, 1, 0.97))
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    kuhn_cell(HERE / "kuhn_cell.png")
    dual_mesh(HERE / "dual_mesh.png")
