"""Real MRI end to end: segmentation with an unknown band, extraction, smoothing, checks.

Run from the repository root:  python experiments/real_scan/run.py [--quick]
Writes raw results only (no figures) into experiments/real_scan/results/:

- summary.json   environment, settings and per scan: thresholds and how they were chosen,
                 voxel counts per label, mesh size, time per stage, closedness,
                 manifoldness, Euler characteristic, components, point-inclusion errors and
                 every criterion before and after each smoothing
- histograms.npz "<scan>/counts", "<scan>/edges": the density histogram behind the
                 thresholds
- <scan>.npz     the volume, the DualMesh fields ("mesh/<field>") and the positions after
                 each smoothing ("positions/<stage>"), for the pictures

Scans: the MNI152 2 mm T1 template that ships inside nilearn (a brain-masked average, values
in [0, 1]) with an unknown band between grey and white matter, and nibabel's EPI example
(first volume, t_in=300, t_out=200). Smoothing: dmtjax.relax (100 Jacobi iterations, the
thesis) and dmtjax.optimize(energy, FISTA, max_steps=300).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64 measurements

import nibabel  # noqa: E402
import numpy as np  # noqa: E402

import dmtjax  # noqa: E402
from dmtjax import criteria  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from _common import environment  # noqa: E402  (experiments/_common.py)

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"

RELAX_ITER = 100
MAX_STEPS = 300
MEASURED = ("vector", "energy", "area", "laplacian", "bending", "data")
# MNI152: the unknown band lies between the grey- and white-matter peaks of the histogram of
# the brain voxels, from GM + BAND[0] (WM - GM) to GM + BAND[1] (WM - GM).
BAND = (0.3, 0.7)


def mni(quick):
    from nilearn.datasets import load_mni152_template

    t = time.perf_counter()
    img = load_mni152_template(resolution=2)
    vol = np.asarray(img.get_fdata(), np.float64)
    load_s = time.perf_counter() - t
    brain = vol[vol > 0.01]  # the masked background is 0 or below 1e-20; the brain > 0.1
    counts, edges = np.histogram(brain, bins=100, range=(0, 1))
    centres = (edges[:-1] + edges[1:]) / 2
    smooth = np.convolve(counts, np.ones(5) / 5, mode="same")
    gm_sel, wm_sel = (centres > 0.5) & (centres < 0.75), (centres >= 0.75) & (centres < 0.95)
    gm = float(centres[gm_sel][np.argmax(smooth[gm_sel])])
    wm = float(centres[wm_sel][np.argmax(smooth[wm_sel])])
    t_out = round(gm + BAND[0] * (wm - gm), 3)
    t_in = round(gm + BAND[1] * (wm - gm), 3)
    if quick:
        vol = vol[30:60, 40:70, 30:60]
    return {"name": "mni152", "volume": vol, "spacing": tuple(float(z) for z in
                                                               img.header.get_zooms()[:3]),
            "t_in": t_in, "t_out": t_out, "load_s": load_s, "counts": counts, "edges": edges,
            "choice": {"grey_peak": gm, "white_peak": wm, "band": BAND,
                       "how": "peaks of the 5-bin moving average of a 100-bin histogram of "
                              "the brain voxels (> 0.01) in (0.5, 0.75) and [0.75, 0.95); "
                              "t_out = GM + 0.3 (WM - GM), t_in = GM + 0.7 (WM - GM)"}}


def epi(quick):
    t = time.perf_counter()
    path = pathlib.Path(nibabel.__file__).parent / "tests" / "data" / "example4d.nii.gz"
    img = nibabel.load(path)
    vol = np.asarray(img.dataobj[..., 0], np.float64)
    if quick:
        vol = vol[40:80, 30:60, 6:18]
    load_s = time.perf_counter() - t
    counts, edges = np.histogram(vol, bins=100, range=(0, float(vol.max())))
    return {"name": "epi", "volume": vol,
            "spacing": tuple(float(z) for z in img.header.get_zooms()[:3]),
            "t_in": 300.0, "t_out": 200.0, "load_s": load_s, "counts": counts, "edges": edges,
            "choice": {"how": "given (the thresholds of the project's real-scan test)"}}


def measure(mesh, t_iso):
    x = jax.numpy.asarray(np.asarray(mesh.positions, np.float64))
    return {name: float(criteria.get(name, **({"t_iso": t_iso} if name == "data" else {}))(
        x, mesh)) for name in MEASURED}


def timed(fn, *a, **kw):
    t = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t


def run_scan(scan, max_steps):
    vol, spacing, t_in, t_out = scan["volume"], scan["spacing"], scan["t_in"], scan["t_out"]
    t_iso = (t_in + t_out) / 2
    rec = {"shape": list(vol.shape), "spacing": list(spacing), "t_in": t_in, "t_out": t_out,
           "t_iso_data": t_iso, "choice": scan["choice"], "stages_s": {"load": scan["load_s"]}}
    st = rec["stages_s"]
    labels, st["segment"] = timed(dmtjax.segment, vol.ravel(), t_in, t_out)
    rec["voxels"] = {"inside": int((labels == 1).sum()), "outside": int((labels == 0).sum()),
                     "unknown": int((labels == -1).sum())}
    mesh, st["extract"] = timed(dmtjax.extract_volume, vol, t_in=t_in, t_out=t_out,
                                spacing=spacing)
    t = time.perf_counter()
    rec.update({"vertices": mesh.n_vertices, "dual_edges": len(mesh.edges),
                "polygons": mesh.n_rings, "closed": dmtjax.is_closed(mesh),
                "manifold": dmtjax.is_manifold(mesh),
                "euler": dmtjax.euler_characteristic(mesh),
                "components": int(dmtjax.components(mesh)[0])})
    sizes = np.bincount(dmtjax.components(mesh)[1])
    rec["component_sizes"] = sorted(sizes.tolist(), reverse=True)[:10]
    st["verify_topology"] = time.perf_counter() - t
    points = np.indices(vol.shape).reshape(3, -1).T * np.asarray(spacing)
    positions, stages = {}, {}
    for stage in ("extracted", "relax", "fista"):
        if stage == "extracted":
            m = mesh
        elif stage == "relax":
            r, st["relax"] = timed(dmtjax.relax, mesh, RELAX_ITER, record=())
            m = r.mesh
            stages[stage] = {"iterations": RELAX_ITER}
        else:
            r, st["fista"] = timed(dmtjax.optimize, mesh, "energy", solver="fista",
                                   max_steps=max_steps, record=())
            m = r.mesh
            stages[stage] = {"steps": r.steps, "stop": r.stop,
                             "residual": float(r.history["residual"][-1]),
                             "run_s": float(r.history["time"][-1])}
        s = stages.setdefault(stage, {})
        s["criteria"], st[f"criteria_{stage}"] = timed(measure, m, t_iso)
        t = time.perf_counter()
        s["inside_wrong"], s["outside_wrong"] = dmtjax.point_inclusion(m, points, labels)
        st[f"inclusion_{stage}"] = time.perf_counter() - t
        s["in_simplex"] = bool(dmtjax.vertices_in_simplices(m, 1e-9).all())
        s["volume_mm3"] = dmtjax.signed_volume(m)
        s["triangles_conforming"] = int(len(m.surface()[1]))
        positions[stage] = np.asarray(m.positions, np.float64)
        print(f"  {stage:9s} wrong {s['inside_wrong']}+{s['outside_wrong']}  "
              + "  ".join(f"{k} {v:.4g}" for k, v in s["criteria"].items()), flush=True)
    t = time.perf_counter()
    out = RESULTS / f"{scan['name']}.ply"
    mesh.with_positions(positions["fista"]).write(out)
    st["write_ply"] = time.perf_counter() - t
    rec["ply_bytes"] = out.stat().st_size
    out.unlink()  # only timed; the surface is rebuilt from <scan>.npz for the pictures
    rec["stages"] = stages
    arrays = {"volume": vol.astype(np.float32), "spacing": np.asarray(spacing)}
    arrays.update({f"mesh/{f}": np.asarray(v) for f, v in vars(mesh).items()})
    arrays.update({f"positions/{k}": v for k, v in positions.items()})
    np.savez_compressed(RESULTS / f"{scan['name']}.npz", **arrays)
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="cropped scans (< 1 minute)")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    max_steps = 20 if args.quick else MAX_STEPS
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    scans, hists = {}, {}
    for loader in (mni, epi):
        scan = loader(args.quick)
        print(f"{scan['name']}: {scan['volume'].shape}, t_out {scan['t_out']}, "
              f"t_in {scan['t_in']}", flush=True)
        hists[f"{scan['name']}/counts"] = scan["counts"]
        hists[f"{scan['name']}/edges"] = scan["edges"]
        t = time.perf_counter()
        scans[scan["name"]] = run_scan(scan, max_steps)
        scans[scan["name"]]["total_s"] = time.perf_counter() - t + scan["load_s"]
        r = scans[scan["name"]]
        print(f"  {r['vertices']} vertices, closed {r['closed']}, euler {r['euler']}, "
              f"{r['components']} components; stages "
              + ", ".join(f"{k} {v:.1f}s" for k, v in r["stages_s"].items()), flush=True)
    total = time.perf_counter() - t_start
    env = environment("nibabel", "nilearn")
    summary = {"environment": env, "quick": args.quick, "total_s": total,
               "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "settings": {"relax_iterations": RELAX_ITER, "fista_max_steps": max_steps,
                            "criterion": "energy", "margin": 1e-3, "measured": MEASURED},
               "scans": scans}
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    np.savez_compressed(RESULTS / "histograms.npz", **hists)
    print(f"total {total:.0f} s; wrote {RESULTS.relative_to(HERE.parents[1])}/")


if __name__ == "__main__":
    main()
