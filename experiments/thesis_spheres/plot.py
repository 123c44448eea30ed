"""Figures for the thesis-sphere experiment, from the files run.py wrote (no computation).

Run from the repository root, after run.py:  python experiments/thesis_spheres/plot.py
Reads experiments/thesis_spheres/results/, writes PNGs to docs/figures/thesis_spheres/.
"""

from __future__ import annotations

import json
import pathlib

import matplotlib

import dmtjax

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"
FIGURES = HERE.parents[1] / "docs" / "figures" / "thesis_spheres"

COLOURS = {("structured", "jacobi"): "C0", ("structured", "gauss-seidel"): "C2",
           ("delaunay", "jacobi"): "C1", ("delaunay", "gauss-seidel"): "C3"}
STYLES = {"exact": "-", "thesis": ":"}
ELEV, AZIM = 22.0, -58.0
BASE = np.array([0.56, 0.70, 0.85])


def label(r):
    return f"{r['tessellation']} / {r['schedule']} / {r['projection']}"


def save(fig, name, dpi=100):
    """PNG with a 256-colour palette, see dmtjax.plot.save_png."""
    path = dmtjax.plot.save_png(fig, FIGURES / name, dpi)
    print(f"{path.relative_to(HERE.parents[1])}: {path.stat().st_size / 1024:.0f} KB")


# ------------------------------------------------------------------------------------------
# 3D rendering of the DMT polygons


def polys(x, offsets, verts):
    return [x[verts[a:b]] for a, b in zip(offsets[:-1], offsets[1:])]


def render(ax, x, offsets, verts, *, c=None, vmax=0.5, lim=None, title=None, edges=True,
           cmap="magma_r", zoom=1.35):
    """Shaded polygons (Newell normals, light from the viewer's upper left); with ``c``
    (one value per vertex) the faces are coloured by the mean of their vertices' values."""
    x = np.asarray(x, np.float64)
    p = polys(x, offsets, verts)
    normal = np.array([np.sum(np.cross(q, np.roll(q, -1, axis=0)), axis=0) for q in p])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    e, a = np.radians(ELEV), np.radians(AZIM)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    light = eye + np.array([0.0, 0.0, 0.35])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(normal @ light, 0, 1) ** 1.5
    if c is None:
        rgb = shade[:, None] * BASE
    else:
        face = np.array([c[verts[s:t]].mean() for s, t in zip(offsets[:-1], offsets[1:])])
        rgb = plt.get_cmap(cmap)(np.clip(face / vmax, 0, 1))[:, :3]
        rgb = rgb * (0.45 + 0.55 * shade[:, None])
    coll = Poly3DCollection(p, facecolors=rgb,
                            edgecolors=(0, 0, 0, 0.35) if edges else "none",
                            linewidths=0.25 if edges else 0)
    ax.add_collection3d(coll, autolim=False)  # limits set below (ragged polygons)
    if lim is None:
        lo, hi = x.min(axis=0), x.max(axis=0)
        lim = ((lo + hi) / 2, (hi - lo).max() / 2 * 1.02)
    ctr, r = lim
    ax.set(xlim=(ctr[0] - r, ctr[0] + r), ylim=(ctr[1] - r, ctr[1] + r),
           zlim=(ctr[2] - r, ctr[2] + r))
    ax.set_box_aspect((1, 1, 1), zoom=zoom)
    ax.view_init(ELEV, AZIM)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    return lim


def colourbar(fig, cax, vmax, cmap="magma_r", text="vector criterion c(v)"):
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    cb = fig.colorbar(sm, cax=cax)
    cb.set_label(text, fontsize=8)
    cb.ax.tick_params(labelsize=7)


# ------------------------------------------------------------------------------------------
# figures


def fig_vector(summary, hist, n):
    """Vector criterion vs iteration, all 8 runs of one resolution (thesis figs. 11, 14)."""
    runs = [r for r in summary["balls"] if r["resolution"] == n]
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.2))
    for r in runs:
        kw = dict(color=COLOURS[r["tessellation"], r["schedule"]],
                  ls=STYLES[r["projection"]], lw=1.6 if r["projection"] == "exact" else 2.2,
                  label=label(r))
        v = hist[f"{r['name']}/vector"]
        a0.plot(np.arange(len(v)), v, **kw)
        vl = hist[f"{r['name']}/vector_long"]
        a1.plot(np.arange(1, len(vl)), vl[1:], **kw)
        a1.plot(r["vector_argmin"], r["vector_min"], "o", ms=3.5, color=kw["color"])
    a0.set(xlabel="iteration", ylabel="vector criterion (smaller is smoother)",
           title=f"{n}$^3$ ball: vector criterion over {runs[0]['iterations']} iterations",
           xlim=(0, runs[0]["iterations"]))
    lo = min(r["vector_min"] for r in runs)
    hi = max(max(r["vector_long_end"], r["vector_long_max_after_min"]) for r in runs)
    pad = 0.15 * (hi - lo)
    a1.set(xscale="log", xlabel="iteration (log)", ylim=(lo - pad, hi + 3 * pad),
           title="zoom, continued to "
                 + "/".join(sorted({str(r["vector_long_iterations"]) for r in runs}, key=int))
                 + " iterations (dots: minimum)")
    a0.legend(fontsize=7, ncol=1, loc="upper right")
    for a in (a0, a1):
        a.grid(alpha=0.3)
        a.tick_params(labelsize=8)
    fig.tight_layout()
    save(fig, f"vector_ball{n}.png")


def fig_energy(summary, hist):
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, n in zip(axes, (32, 8)):
        for r in summary["balls"]:
            if r["resolution"] != n:
                continue
            e = hist[f"{r['name']}/energy"]
            ax.plot(e / e[0], color=COLOURS[r["tessellation"], r["schedule"]],
                    ls=STYLES[r["projection"]], lw=1.6, label=label(r))
        ax.set(xlabel="iteration", ylabel="energy / energy at iteration 0",
               title=f"{n}$^3$ ball: energy criterion (sum of squared edge lengths)")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    save(fig, "energy.png")


def fig_mesh(meshes, n, tess="structured", vmax=0.5):
    """Before / after (structured, jacobi, exact) and the after state coloured by c(v)."""
    key = f"ball{n}_{tess}"
    off, ver = meshes[f"{key}_ring_offsets"], meshes[f"{key}_ring_vertices"]
    fig = plt.figure(figsize=(12.5, 4.3))
    axes = [fig.add_axes((0.31 * i, 0.0, 0.31, 0.9), projection="3d") for i in range(3)]
    lim = render(axes[0], meshes[f"{key}_before_x"], off, ver,
                 title=f"{n}$^3$ ball ({tess}), smoothed 0 times")
    render(axes[1], meshes[f"{key}_after_x"], off, ver, lim=lim,
           title="smoothed 100 times (jacobi, exact)")
    render(axes[2], meshes[f"{key}_after_x"], off, ver, lim=lim, c=meshes[f"{key}_after_c"],
           vmax=vmax, title="smoothed 100 times, coloured by c(v)")
    colourbar(fig, fig.add_axes((0.94, 0.2, 0.012, 0.6)), vmax)
    save(fig, f"mesh_{key}.png")


def fig_single_point(single, summary):
    recs = {(r["tessellation"], r["schedule"], r["projection"]): r
            for r in summary["single_point"]}
    fig = plt.figure(figsize=(14, 4.2))
    ax = [fig.add_axes((0.0, 0.02, 0.22, 0.8), projection="3d"),
          fig.add_axes((0.22, 0.02, 0.22, 0.8), projection="3d"),
          fig.add_axes((0.44, 0.02, 0.22, 0.8), projection="3d"),
          fig.add_axes((0.74, 0.14, 0.24, 0.7))]
    off, ver = single["structured_ring_offsets"], single["structured_ring_vertices"]
    lim = render(ax[0], single["structured_before_x"], off, ver,
                 title="one inside voxel (structured),\nsmoothed 0 times")
    render(ax[1], single["structured_after_x"], off, ver, lim=lim,
           title="smoothed 100 times, same axes")
    render(ax[2], single["structured_after_x"], off, ver,
           title="smoothed 100 times, zoomed x%.0f\n(all vertices next to the inside point)"
                 % (lim[1] / (np.ptp(single["structured_after_x"], axis=0).max() / 2)))
    for tess, col in (("structured", "C0"), ("delaunay", "C1")):
        vol = single[f"{tess}_volume"]
        r = recs[tess, "jacobi", "exact"]
        ax[3].semilogy(np.arange(len(vol)), vol, color=col,
                       label=f"{tess} ({r['n_vertices']} vertices)")
        k = r["all_at_corner_from_iteration"]
        ax[3].axvline(k, color=col, ls=":", lw=1)
    ax[3].set(xlabel="iteration", ylabel="enclosed volume",
              title="volume (jacobi, exact); dotted: all vertices\nat the margin corner")
    ax[3].legend(fontsize=8)
    ax[3].grid(alpha=0.3)
    ax[3].tick_params(labelsize=8)
    save(fig, "single_point.png")


def fig_cube(cube, summary, vmax=0.5):
    fig = plt.figure(figsize=(14, 4.4))
    off, ver = cube["structured_ring_offsets"], cube["structured_ring_vertices"]
    a0 = fig.add_axes((0.0, 0.02, 0.3, 0.84), projection="3d")
    a1 = fig.add_axes((0.28, 0.02, 0.3, 0.84), projection="3d")
    a2 = fig.add_axes((0.68, 0.14, 0.3, 0.72))
    lim = render(a0, cube["structured_before_x"], off, ver, c=cube["structured_before_c"],
                 vmax=vmax, zoom=1.05,
                 title="box of inside voxels (structured), smoothed 0 times")
    render(a1, cube["structured_after_x"], off, ver, c=cube["structured_after_c"], vmax=vmax,
           lim=lim, zoom=1.05, title="smoothed 100 times (jacobi, exact)")
    colourbar(fig, fig.add_axes((0.585, 0.2, 0.01, 0.6)), vmax)
    names = ("face", "edge", "corner")
    recs = [r for r in summary["cube"] if r["schedule"] == "jacobi"]
    w = 0.2
    for i, r in enumerate(recs):
        for j, when in enumerate(("before", "after")):
            vals = [r[f"{nm}_c_mean_{when}"] for nm in names]
            a2.bar(np.arange(3) + (2 * i + j - 1.5) * w, vals, w,
                   color=COLOURS[r["tessellation"], "jacobi"], alpha=0.45 if j == 0 else 1,
                   label=f"{r['tessellation']}, {when}")
    a2.set_xticks(np.arange(3),
                  [f"{nm}\n({recs[0][nm + '_count']} / {recs[-1][nm + '_count']})"
                   for nm in names], fontsize=8)
    a2.set(ylabel="mean c(v)", title="vector criterion by position on the box\n"
                                     "(vertex counts structured / delaunay)")
    a2.legend(fontsize=7)
    a2.grid(alpha=0.3, axis="y")
    save(fig, "cube.png")


def fig_oscillation(summary, hist):
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.4), sharex=True)
    for col, n in enumerate((32, 8)):
        for r in summary["balls"]:
            if r["resolution"] != n or f"{r['name']}/max_step" not in hist:
                continue
            kw = dict(color=COLOURS[r["tessellation"], r["schedule"]],
                      ls=STYLES[r["projection"]], lw=1.5, label=label(r))
            s = hist[f"{r['name']}/max_step"]
            axes[0, col].semilogy(np.arange(1, len(s) + 1), s, **kw)
            two = hist[f"{r['name']}/two_step"]
            ratio = two / (s[:-1] + s[1:])
            axes[1, col].plot(np.arange(2, len(s) + 1), ratio, **kw)
        axes[0, col].set(ylabel=r"max$_i\,|x_{k,i} - x_{k-1,i}|$",
                         title=f"{n}$^3$ ball: largest vertex step per iteration")
        axes[1, col].set(xlabel="iteration k", ylim=(-0.05, 1.05),
                         ylabel=r"$\max|x_{k}-x_{k-2}|\,/\,(\max$step$_{k-1}+\max$step$_k)$",
                         title="1 = steps in one direction, 0 = period-2 oscillation")
        for a in axes[:, col]:
            a.grid(alpha=0.3)
            a.tick_params(labelsize=8)
    axes[0, 0].legend(fontsize=6.5)
    fig.tight_layout()
    save(fig, "oscillation.png")


def main():
    summary = json.loads((RESULTS / "summary.json").read_text())
    hist = dict(np.load(RESULTS / "histories.npz"))
    meshes = dict(np.load(RESULTS / "meshes.npz"))
    single = dict(np.load(RESULTS / "single_point.npz"))
    cube = dict(np.load(RESULTS / "cube.npz"))
    for n in (32, 8):
        fig_vector(summary, hist, n)
    fig_energy(summary, hist)
    for n in (32, 8):
        fig_mesh(meshes, n)
        fig_mesh(meshes, n, tess="delaunay")
    fig_single_point(single, summary)
    fig_cube(cube, summary)
    fig_oscillation(summary, hist)


if __name__ == "__main__":
    main()
