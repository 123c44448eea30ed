"""Compare what is optimised: relaxation and each criterion, measured by every criterion.

Run from the repository root:  python experiments/compare_energies/run.py [--quick]
Writes raw results only (no figures) into experiments/compare_energies/results/:

- summary.json   environment, settings, one record per (mesh, row) with every criterion
                 measured afterwards, point-inclusion errors, distance to the analytic
                 surface, volume error, steps, stop reason and wall time
- histories.npz  "<mesh>/<row>/<key>": per-step objective, residual and time (optimize
                 rows) or energy and vector (relax row)
- meshes.npz     for the renders: the DualMesh fields of the smallest resolution's meshes
                 ("<mesh>/mesh/<field>") and every row's final positions
                 ("<mesh>/<row>/positions")

Meshes: a ball, a torus and a cube (sharp edges) at two resolutions, densities = minus the
signed distance function scaled to 1 at the centre (ball, cube) or the tube centre (torus),
inside where >= 0; and nibabel's EPI example (first volume, t_in=300, t_out=200, spacing
from the header). Rows: the extracted mesh (no smoothing), dmtjax.relax (100 Jacobi
iterations, the thesis), and dmtjax.optimize (FISTA) of energy, vector, area, bending and
energy + W_DATA * data. plot.py makes the figures and the table.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # measurements in float64 (dmtjax runs in x64 anyway)

import nibabel  # noqa: E402
import numpy as np  # noqa: E402

import dmtjax  # noqa: E402
from dmtjax import criteria  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from _common import environment  # noqa: E402  (experiments/_common.py)

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"

RELAX_ITER = 100   # the thesis' 100 iterations
W_DATA = 1.0       # energy + W_DATA * data (see README: why 1)
MEASURED = ("vector", "energy", "area", "laplacian", "bending", "data")
ROWS = ("extracted", "relax", "energy", "vector", "area", "bending", "energy+data")
ROWS_QUICK = ("extracted", "relax", "energy", "vector", "energy+data")  # compile-bound
EPI_T_IN, EPI_T_OUT = 300.0, 200.0
SIZES, SIZES_QUICK = (24, 40), (12,)
MAX_STEPS, MAX_STEPS_EPI, MAX_STEPS_QUICK = 300, 100, 20


# ------------------------------------------------------------------------------------------
# shapes: densities and their analytic signed distance functions


def centred_grid(n):
    g = np.indices((n, n, n)).astype(float)
    return np.moveaxis(g - (n - 1) / 2, 0, -1)       # (n, n, n, 3), centre at 0


def sdf_ball(p, n):
    return np.linalg.norm(p, axis=-1) - 0.4 * n


def sdf_torus(p, n):
    big, small = 0.28 * n, 0.12 * n                     # axis along array axis 2 (z)
    q = np.linalg.norm(p[..., :2], axis=-1) - big
    return np.sqrt(q * q + p[..., 2] ** 2) - small


def cube_half(n):
    """Half-width round(0.3 n) + 0.25: the faces lie a quarter spacing off the planes midway
    between lattice planes at every even n (at 0.3 n exactly they would sit on those
    planes for n = 40, where the unsmoothed DMT surface is already exact)."""
    return round(0.3 * n) + 0.25


def sdf_cube(p, n):
    q = np.abs(p) - cube_half(n)                         # exact box SDF
    return (np.linalg.norm(np.maximum(q, 0), axis=-1)
            + np.minimum(np.max(q, axis=-1), 0))


SHAPES = {
    # name: (sdf, density scale, analytic volume)
    "ball": (sdf_ball, lambda n: 0.4 * n, lambda n: 4 / 3 * np.pi * (0.4 * n) ** 3),
    "torus": (sdf_torus, lambda n: 0.12 * n, lambda n: 2 * np.pi**2 * 0.28 * n * (0.12 * n) ** 2),
    "cube": (sdf_cube, cube_half, lambda n: (2 * cube_half(n)) ** 3),
}


def epi(crop=None):
    path = pathlib.Path(nibabel.__file__).parent / "tests" / "data" / "example4d.nii.gz"
    img = nibabel.load(path)
    vol = np.asarray(img.dataobj[..., 0], np.float64)
    if crop is not None:
        vol = vol[crop]
    spacing = tuple(float(z) for z in img.header.get_zooms()[:3])
    return vol, spacing


def case_names(quick):
    """The meshes, the longest first (they are spread over the worker processes)."""
    if quick:
        return ["epi", f"ball{SIZES_QUICK[0]}"]
    return ["epi"] + [f"{shape}{n}" for n in sorted(SIZES, reverse=True) for shape in SHAPES]


def load_case(name, quick):
    """(volume, spacing, t_in, t_out, t_iso, sdf of points or None, true volume or None)."""
    if name == "epi":
        vol, spacing = epi(np.s_[50:74, 36:60, 8:16] if quick else None)
        return vol, spacing, EPI_T_IN, EPI_T_OUT, (EPI_T_IN + EPI_T_OUT) / 2, None, None
    shape, n = name.rstrip("0123456789"), int(name.lstrip("abcdefghijklmnopqrstuvwxyz"))
    sdf, scale, volume = SHAPES[shape]
    dens = -sdf(centred_grid(n), n) / scale(n)
    c = (n - 1) / 2
    return dens, (1.0, 1.0, 1.0), 0.0, None, 0.0, (lambda p: sdf(p - c, n)), volume(n)


# ------------------------------------------------------------------------------------------
# measurements


def measure(mesh, x, t_iso, points, labels, sdf, true_volume):
    m = mesh.with_positions(np.asarray(x, np.float64))
    rec = {}
    for name in MEASURED:
        kw = {"t_iso": t_iso} if name == "data" else {}
        rec[name] = float(criteria.get(name, **kw)(jax.numpy.asarray(m.positions), m))
    t = time.perf_counter()
    rec["inside_wrong"], rec["outside_wrong"] = dmtjax.point_inclusion(m, points, labels)
    rec["inclusion_s"] = time.perf_counter() - t
    rec["in_simplex"] = bool(dmtjax.vertices_in_simplices(m, 1e-9).all())
    rec["volume"] = dmtjax.signed_volume(m)
    if sdf is not None:
        d = np.abs(sdf(m.surface()[0]))                  # conforming surface's points
        rec["dist_mean"], rec["dist_max"] = float(d.mean()), float(d.max())
        rec["volume_true"] = float(true_volume)
        rec["volume_err_pct"] = 100 * (rec["volume"] / true_volume - 1)
    return rec


def smooth(mesh, row, t_iso, max_steps):
    """Run one row; returns (positions, history, steps, stop, wall seconds)."""
    t = time.perf_counter()
    if row == "extracted":
        return np.asarray(mesh.positions), {}, 0, "-", 0.0
    if row == "relax":
        r = dmtjax.relax(mesh, RELAX_ITER)
        x = np.asarray(r.mesh.positions)
        return x, r.history, RELAX_ITER, "iterations", time.perf_counter() - t
    crit = row
    if row == "energy+data":
        crit = criteria.term("energy") + W_DATA * criteria.term("data", t_iso=t_iso)
    r = dmtjax.optimize(mesh, crit, max_steps=max_steps, record=())
    x = np.asarray(r.mesh.positions)
    return x, r.history, r.steps, r.stop, time.perf_counter() - t


def run_case(job):
    """One mesh, every row: (records, histories, arrays for the renders)."""
    name, quick, max_steps_arg, keep = job
    vol, spacing, t_in, t_out, t_iso, sdf, true_volume = load_case(name, quick)
    max_steps = max_steps_arg or (MAX_STEPS_QUICK if quick else
                                  MAX_STEPS_EPI if name == "epi" else MAX_STEPS)
    t = time.perf_counter()
    mesh = dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out, spacing=spacing)
    t_extract = time.perf_counter() - t
    points = np.indices(vol.shape).reshape(3, -1).T * np.asarray(spacing)
    labels = dmtjax.segment(vol.ravel(), t_in, t_out)
    info = {"mesh": name, "shape": list(vol.shape), "spacing": list(spacing), "t_in": t_in,
            "t_out": t_out, "t_iso": t_iso, "vertices": mesh.n_vertices,
            "closed": dmtjax.is_closed(mesh), "euler": dmtjax.euler_characteristic(mesh),
            "components": int(dmtjax.components(mesh)[0]), "extract_s": t_extract,
            "max_steps": max_steps, "lattice_points": int(labels.size),
            "labelled": int((labels >= 0).sum())}
    print(f"{name}: {mesh.n_vertices} vertices, closed {info['closed']}, "
          f"euler {info['euler']}, {info['components']} components", flush=True)
    records, hist, meshes = [], {}, {}
    if keep:  # renders: the smaller resolution's synthetic meshes only
        for f, v in vars(mesh).items():
            meshes[f"{name}/mesh/{f}"] = np.asarray(v)
    for row in ROWS_QUICK if quick else ROWS:
        x, h, steps, stop, wall = smooth(mesh, row, t_iso, max_steps)
        rec = {**info, "row": row, "steps": steps, "stop": stop, "wall_s": wall}
        if "residual" in h:
            rec["residual"] = float(h["residual"][-1])
            rec["run_s"] = float(h["time"][-1])
        rec.update(measure(mesh, x, t_iso, points, labels, sdf, true_volume))
        records.append(rec)
        for k, v in h.items():
            hist[f"{name}/{row}/{k}"] = np.asarray(v, np.float64)
        if keep:
            meshes[f"{name}/{row}/positions"] = np.asarray(x, np.float64)
        extra = (f" dist {rec['dist_mean']:.3f}/{rec['dist_max']:.3f} "
                 f"vol {rec['volume_err_pct']:+.2f}%") if sdf is not None else ""
        print(f"  {name:8s} {row:12s} {steps:5d} {stop:10s} {wall:7.1f}s  vector "
              f"{rec['vector']:.4f} energy {rec['energy']:.1f} wrong {rec['inside_wrong']}+"
              f"{rec['outside_wrong']}{extra}", flush=True)
    return records, hist, meshes


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (< 1 minute)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help=f"optimize's max_steps (default {MAX_STEPS}; {MAX_STEPS_EPI} for the "
                         f"EPI; {MAX_STEPS_QUICK} with --quick)")
    ap.add_argument("--workers", type=int, default=2,
                    help="processes, one mesh at a time each (default 2: the machine's cores)")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    records, hist, meshes = [], {}, {}
    sizes = SIZES_QUICK if args.quick else SIZES
    names = case_names(args.quick)
    jobs = [(name, args.quick, args.max_steps, name.endswith(str(min(sizes)))) for name in names]
    if args.workers > 1:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
            done = list(pool.map(run_case, jobs))
    else:
        done = [run_case(job) for job in jobs]
    canonical = [f"{shape}{n}" for n in sorted(sizes) for shape in SHAPES] + ["epi"]
    done.sort(key=lambda d: canonical.index(d[0][0]["mesh"]))  # ball, torus, cube; EPI last
    for recs, h, m in done:
        records += recs
        hist.update(h)
        meshes.update(m)
    total = time.perf_counter() - t_start
    env = environment("nibabel")
    summary = {"environment": env, "quick": args.quick, "total_s": total,
               "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "workers": args.workers,
               "settings": {"relax_iterations": RELAX_ITER, "w_data": W_DATA, "solver": "fista",
                            "margin": 1e-3,
                            "rows": ROWS_QUICK if args.quick else ROWS, "measured": MEASURED,
                            "epi": {"t_in": EPI_T_IN, "t_out": EPI_T_OUT}},
               "records": records}
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    np.savez_compressed(RESULTS / "histories.npz", **hist)
    np.savez_compressed(RESULTS / "meshes.npz", **meshes)
    print(f"total {total:.0f} s; wrote {RESULTS.relative_to(HERE.parents[1])}/")


if __name__ == "__main__":
    main()
