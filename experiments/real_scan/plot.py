"""Figures and the table for real_scan, from the files run.py wrote.

Run from the repository root, after run.py:  python experiments/real_scan/plot.py
Reads experiments/real_scan/results/, writes docs/figures/real_scan/: histograms.png,
<scan>_3d.png (dmtjax.plot.before_after_3d), <scan>_slices.png (dmtjax.plot.slice and
dmtjax.plot.section) and table.md.
"""

from __future__ import annotations

import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

import dmtjax  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"
FIGURES = HERE.parents[1] / "docs" / "figures" / "real_scan"
STAGES = ("extracted", "relax", "fista")
STAGE_NAMES = {"extracted": "extracted", "relax": "relax (100 it.)",
               "fista": "optimize energy (FISTA)"}
COLOURS = {"extracted": "0.6", "relax": "C2", "fista": "C3"}


def save(fig, name, dpi=100):
    """PNG with a 256-colour palette, see dmtjax.plot.save_png."""
    path = dmtjax.plot.save_png(fig, FIGURES / name, dpi)
    print(f"{path.relative_to(HERE.parents[1])}: {path.stat().st_size / 1024:.0f} KB")


def load(name):
    data = np.load(RESULTS / f"{name}.npz")
    fields = {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("mesh/")}
    mesh = dmtjax.DualMesh(**fields)
    meshes = {s: mesh.with_positions(data[f"positions/{s}"]) for s in STAGES}
    return data["volume"], tuple(data["spacing"]), meshes


def histograms(summary):
    hists = np.load(RESULTS / "histograms.npz")
    scans = summary["scans"]
    fig, axes = plt.subplots(1, len(scans), figsize=(5.5 * len(scans), 3.6), squeeze=False)
    for ax, (name, rec) in zip(axes[0], scans.items()):
        counts, edges = hists[f"{name}/counts"], hists[f"{name}/edges"]
        ax.stairs(counts, edges, fill=True, color="0.7")
        ax.axvspan(rec["t_out"], rec["t_in"], color="C1", alpha=0.25, label="unknown band")
        ax.axvline(rec["t_out"], color="C0", lw=1, label=f"t_out = {rec['t_out']:g}")
        ax.axvline(rec["t_in"], color="C3", lw=1, label=f"t_in = {rec['t_in']:g}")
        c = rec["choice"]
        if "grey_peak" in c:
            for key, lab in (("grey_peak", "grey-matter peak"),
                             ("white_peak", "white-matter peak")):
                ax.axvline(c[key], color="k", ls=":", lw=1)
                ax.text(c[key], counts.max() * 0.95, lab, rotation=90, ha="right", va="top",
                        fontsize=7)
            ax.set_title(f"{name}: brain voxels (> 0.01)", fontsize=9)
        else:
            ax.set_yscale("log")
            ax.set_title(f"{name}: all voxels (log count)", fontsize=9)
        ax.set(xlabel="density", ylabel="voxels")
        ax.legend(fontsize=7, frameon=False, loc="upper left")
    fig.tight_layout()
    save(fig, "histograms.png")


def renders(name, meshes, unit="mm"):
    fig = dmtjax.plot.before_after_3d(meshes["extracted"], meshes["fista"], unit=unit,
                                      titles=(f"{name}: extracted",
                                              f"{name}: optimize energy (FISTA)"))
    for ax in fig.axes:
        ax.view_init(elev=20, azim=-60)
    save(fig, f"{name}_3d.png", dpi=90)


def slices(name, vol, spacing, meshes, zoom_mm=24.0):
    """Top: the three central slices with the FISTA surface (dmtjax.plot.slice). Bottom: a
    zoom into the first slice with the three surfaces' cross-sections and the labelled
    voxel centres."""
    rec = json.loads((RESULTS / "summary.json").read_text())["scans"][name]
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    centre = [s // 2 for s in vol.shape]
    for axis in range(3):
        dmtjax.plot.slice(vol, meshes["fista"], axis, centre[axis], axes[0, axis],
                          spacing=spacing, unit="mm")
    axis = 2
    index = centre[axis]
    value = index * spacing[axis]
    sl = np.take(vol, index, axis=axis)
    # zoom windows: around the points of the surface section nearest to three fractions of
    # the slice's extent (chosen from the data, so they land on the surface)
    segs = dmtjax.plot.section(meshes["extracted"], axis, value)
    mid = segs.mean(axis=1)
    targets = np.array([[0.3, 0.5], [0.5, 0.3], [0.7, 0.6]]) * np.array(
        [sl.shape[0] * spacing[0], sl.shape[1] * spacing[1]])
    labels = dmtjax.segment(sl, rec["t_in"], rec["t_out"])
    g = np.indices(sl.shape).reshape(2, -1).T * np.array(spacing[:2])
    for ax, target in zip(axes[1], targets):
        c = mid[np.argmin(np.linalg.norm(mid - target, axis=1))]
        ext = [-spacing[0] / 2, (sl.shape[0] - 0.5) * spacing[0], -spacing[1] / 2,
               (sl.shape[1] - 0.5) * spacing[1]]
        ax.imshow(sl.T, origin="lower", extent=ext, cmap="gray", interpolation="nearest")
        for lab, colour, text in ((1, "#ffd34d", "inside"), (0, "#4da6ff", "outside"),
                                  (-1, "#b0b0b0", "unknown")):
            sel = labels.ravel() == lab
            ax.scatter(*g[sel].T, s=9, c=colour, lw=0, label=f"{text} voxel")
        for stage in STAGES:
            ax.add_collection(LineCollection(dmtjax.plot.section(meshes[stage], axis, value),
                                             colors=COLOURS[stage], linewidths=1.3,
                                             linestyles="--" if stage == "relax" else "-",
                                             label=STAGE_NAMES[stage]))
        ax.set(xlim=(c[0] - zoom_mm / 2, c[0] + zoom_mm / 2),
               ylim=(c[1] - zoom_mm / 2, c[1] + zoom_mm / 2), aspect="equal",
               xlabel="x (mm)", ylabel="y (mm)",
               title=f"zoom, z = {value:g} mm (conforming surfaces)")
        ax.title.set_fontsize(9)
    axes[1, 0].legend(fontsize=7, loc="upper left", framealpha=0.85)
    fig.suptitle(f"{name}: t_out {rec['t_out']:g}, t_in {rec['t_in']:g}; top: optimize "
                 "energy (FISTA) surface on the central slices", fontsize=10)
    fig.tight_layout()
    save(fig, f"{name}_slices.png", dpi=80)


def table(summary):
    env = summary["environment"]
    s = summary["settings"]
    lines = ["<!-- generated by experiments/real_scan/plot.py from results/summary.json; "
             "do not edit -->", "",
             f"Generated from one run of `experiments/real_scan/run.py`"
             f"{' --quick' if summary['quick'] else ''} ({summary['total_s']:.0f} s in all, "
             f"{env['cpus']} CPUs, JAX {env['jax']}, backend {env['backend']}, nilearn "
             f"{env['nilearn']}). relax: {s['relax_iterations']} Jacobi iterations; FISTA: "
             f"criterion {s['criterion']}, max_steps {s['fista_max_steps']}. Stage times "
             "are wall times and include JIT compilation.", ""]
    scans = summary["scans"]
    names = list(scans)
    rows = [("lattice", lambda r: "×".join(map(str, r["shape"])) + " at "
             + "×".join(f"{v:g}" for v in r["spacing"]) + " mm"),
            ("t_out / t_in", lambda r: f"{r['t_out']:g} / {r['t_in']:g}"),
            ("voxels inside / outside / unknown", lambda r: " / ".join(
                str(r["voxels"][k]) for k in ("inside", "outside", "unknown"))),
            ("vertices / dual edges / polygons", lambda r: f"{r['vertices']} / "
             f"{r['dual_edges']} / {r['polygons']}"),
            ("closed / manifold", lambda r: f"{r['closed']} / {r['manifold']}"),
            ("Euler characteristic", lambda r: str(r["euler"])),
            ("components (largest sizes)", lambda r: f"{r['components']} ("
             + ", ".join(map(str, r["component_sizes"][:5])) + ", …)"),
            ("FISTA steps / stop / residual", lambda r: f"{r['stages']['fista']['steps']} / "
             f"{r['stages']['fista']['stop']} / {r['stages']['fista']['residual']:.1e}"),
            ]
    for st in STAGES:
        rows.append((f"wrong points, {STAGE_NAMES[st]}",
                     lambda r, st=st: f"{r['stages'][st]['inside_wrong']} + "
                     f"{r['stages'][st]['outside_wrong']}"))
    for st in STAGES:
        rows.append((f"volume (mm³), {STAGE_NAMES[st]}",
                     lambda r, st=st: f"{r['stages'][st]['volume_mm3']:.6g}"))
    lines += ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines += [f"| {k} | " + " | ".join(f(scans[n]) for n in names) + " |" for k, f in rows]
    lines += ["", "Time per stage (s):", "",
              "| stage | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    stages = list(dict.fromkeys(k for n in names for k in scans[n]["stages_s"]))
    for k in stages:
        lines.append(f"| {k} | " + " | ".join(f"{scans[n]['stages_s'].get(k, float('nan')):.2f}"
                                               for n in names) + " |")
    lines.append("| total | " + " | ".join(f"{scans[n]['total_s']:.1f}" for n in names) + " |")
    lines += ["", "Criteria before and after (data: t_iso = (t_in + t_out) / 2):", "",
              "| scan | stage | " + " | ".join(s["measured"]) + " |",
              "|---|---|" + "---|" * len(s["measured"])]
    for n in names:
        for st in STAGES:
            c = scans[n]["stages"][st]["criteria"]
            lines.append(f"| {n} | {STAGE_NAMES[st]} | "
                         + " | ".join(f"{c[k]:.5g}" for k in s["measured"]) + " |")
    FIGURES.mkdir(parents=True, exist_ok=True)
    (FIGURES / "table.md").write_text("\n".join(lines) + "\n")
    print(f"{(FIGURES / 'table.md').relative_to(HERE.parents[1])}")


def main():
    summary = json.loads((RESULTS / "summary.json").read_text())
    table(summary)
    histograms(summary)
    for name in summary["scans"]:
        vol, spacing, meshes = load(name)
        slices(name, vol, spacing, meshes)
        renders(name, meshes)


if __name__ == "__main__":
    main()
