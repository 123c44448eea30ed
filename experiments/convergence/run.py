"""Every solver of dmtjax.optimize on the same meshes: objective, residual and gap per step.

Run from the repository root:  python experiments/convergence/run.py [--quick]
Writes raw results only (no figures) into experiments/convergence/results/:

- summary.json   environment, settings, and per (mesh, criterion, solver) the steps taken,
                 the stop reason, the final objective / residual / gap, the run time
                 (history["time"][-1], compilation excluded) and the wall time of the call
- histories.npz  "<mesh>/<criterion>/<solver>/<key>" for key in objective, residual, gap,
                 step_size, time (one value per step 0..k)

Meshes: a ball on a 32^3 lattice (density 1 - |x - c| / (0.4 n), t_in = 0) and nibabel's EPI
example (first volume, t_in=300, t_out=200, spacing from the header). Criteria: energy
(convex: the Frank-Wolfe gap bounds the suboptimality) and vector (non-convex). Solvers:
dmtjax.solvers.NAMES (pgd, fista, bfgs, relax), each with its default settings, tol 1e-10.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import nibabel
import numpy as np

import dmtjax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from _common import environment  # noqa: E402  (experiments/_common.py)

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"

CRITERIA = ("energy", "vector")
MAX_STEPS = {"ball32": 600, "epi": 250}
MAX_STEPS_QUICK = 30


def ball(n):
    g = np.indices((n, n, n)).astype(float)
    return 1 - np.linalg.norm(g - (n - 1) / 2, axis=0) / (0.4 * n)


def case(vol, t_in, t_out=None, spacing=(1.0, 1.0, 1.0)):
    """(mesh, lattice points, labels)."""
    mesh = dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out, spacing=spacing)
    points = np.indices(vol.shape).reshape(3, -1).T * np.asarray(spacing)
    return mesh, points, dmtjax.segment(vol.ravel(), t_in, t_out)


def meshes(quick):
    if quick:
        return {"ball12": case(ball(12), 0.0)}
    path = pathlib.Path(nibabel.__file__).parent / "tests" / "data" / "example4d.nii.gz"
    img = nibabel.load(path)
    vol = np.asarray(img.dataobj[..., 0], np.float64)
    spacing = tuple(float(z) for z in img.header.get_zooms()[:3])
    return {"ball32": case(ball(32), 0.0), "epi": case(vol, 300.0, 200.0, spacing)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (< 1 minute)")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    runs, hist = [], {}
    for name, (mesh, points, labels) in meshes(args.quick).items():
        print(f"{name}: {mesh.n_vertices} vertices, {len(mesh.edges)} edges", flush=True)
        for crit in CRITERIA:
            for solver in dmtjax.solvers.NAMES:
                max_steps = MAX_STEPS_QUICK if args.quick else MAX_STEPS[name]
                t = time.perf_counter()
                r = dmtjax.optimize(mesh, crit, solver=solver, max_steps=max_steps, record=())
                wall = time.perf_counter() - t
                h = {k: np.asarray(v, np.float64) for k, v in r.history.items()}
                for k in ("objective", "residual", "gap", "step_size", "time"):
                    hist[f"{name}/{crit}/{solver}/{k}"] = h[k]
                runs.append({"mesh": name, "vertices": mesh.n_vertices, "criterion": crit,
                             "solver": solver, "max_steps": max_steps, "steps": r.steps,
                             "stop": r.stop, "objective_0": float(h["objective"][0]),
                             "objective": float(h["objective"][-1]),
                             "residual": float(h["residual"][-1]), "gap": float(h["gap"][-1]),
                             "run_s": float(h["time"][-1]),
                             # seconds of step 1 and of step 2 (a recompilation shows here)
                             "step1_s": float(h["time"][1]) if len(h["time"]) > 1 else 0.0,
                             "step2_s": float(h["time"][2] - h["time"][1])
                             if len(h["time"]) > 2 else 0.0,
                             "wall_s": wall,
                             "inclusion": list(dmtjax.point_inclusion(r.mesh, points,
                                                                      labels))})
                print(f"  {crit:7s} {solver:6s} {r.steps:5d} {r.stop:10s} obj "
                      f"{h['objective'][-1]:.8g} res {h['residual'][-1]:.2e} gap "
                      f"{h['gap'][-1]:.2e}  run {h['time'][-1]:.1f}s wall {wall:.1f}s",
                      flush=True)
    total = time.perf_counter() - t_start
    env = environment("optimistix")
    summary = {"environment": env, "quick": args.quick, "total_s": total,
               "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "settings": {"criteria": CRITERIA, "solvers": list(dmtjax.solvers.NAMES),
                            "max_steps": MAX_STEPS_QUICK if args.quick else MAX_STEPS,
                            "tol": "default (1e-10 in float64)", "margin": 1e-3},
               "runs": runs}
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    np.savez_compressed(RESULTS / "histories.npz", **hist)
    print(f"total {total:.0f} s; wrote {RESULTS.relative_to(HERE.parents[1])}/")


if __name__ == "__main__":
    main()
