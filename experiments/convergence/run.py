"""Every solver of dmtjax.optimize on the same meshes, and vector minimised from relax's result.

Run from the repository root:  python experiments/convergence/run.py [--quick]
Writes raw results only (no figures) into experiments/convergence/results/:

- summary.json   environment, settings, and per (mesh, criterion, solver) in ``runs`` the
                 steps taken, the stop reason, the final objective / residual / gap, the
                 run time (history["time"][-1], compilation excluded) and the wall time of
                 the call; in ``from_relax`` per mesh the vector criterion of the extracted
                 surface, of relax(mesh, 100) and of FISTA minimising vector from relax's
                 result
- histories.npz  "<mesh>/<criterion>/<solver>/<key>" for key in step, objective, residual,
                 gap, step_size, time (one value per recorded step)

Convergence meshes: a ball on a 32^3 lattice (density 1 - |x - c| / (0.4 n), t_in = 0,
float64) and nibabel's EPI example (first volume, float32 as loaded, t_in=300, t_out=200,
spacing from the header). Criteria: energy (convex: the Frank-Wolfe gap bounds the
suboptimality) and vector (non-convex). Solvers: dmtjax.solvers.NAMES with their default
settings (bfgs is lbfgs by another name; sor relaxes the energy: energy only). The
vector-from-relax runs add the 24^3 ball (how-to-choose's) and a 64^3 block of the MNI152
template centred on its white matter (band 0.74-0.82, float32 as loaded, and the same block
in float64 as `dmtjax compare` reads it).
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
from _common import MNI_BAND, environment, mni_block  # noqa: E402  (experiments/_common.py)

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"

CRITERIA = ("energy", "vector")
#: dmtjax.solvers.NAMES but "bfgs", another name of "lbfgs".
SOLVERS = tuple(n for n in dmtjax.solvers.NAMES if n != "bfgs")
#: Solvers that relax the energy whatever the criterion: run on the energy only.
ENERGY_ONLY = ("sor",)
MAX_STEPS = {"ball32": 500, "epi": 200}
MAX_STEPS_QUICK = 30
#: The curves' resolution: about this many records per run.
RECORDS = 100
#: relax's iterations and FISTA's steps of the vector-from-relax runs.
RELAX_STEPS, VECTOR_STEPS = 100, 300


def ball(n):
    g = np.indices((n, n, n)).astype(float)
    return 1 - np.linalg.norm(g - (n - 1) / 2, axis=0) / (0.4 * n)


def case(vol, t_in, t_out=None, spacing=(1.0, 1.0, 1.0)):
    """(mesh, lattice points, labels)."""
    mesh = dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out, spacing=spacing)
    points = np.indices(vol.shape).reshape(3, -1).T * np.asarray(spacing)
    return mesh, points, dmtjax.segment(vol.ravel(), t_in, t_out)


def epi():
    """nibabel's EPI example, first volume, float32 as loaded: (volume, spacing)."""
    path = pathlib.Path(nibabel.__file__).parent / "tests" / "data" / "example4d.nii.gz"
    img = nibabel.load(path)
    vol = np.asarray(img.dataobj[..., 0]).astype(np.float32)
    return vol, tuple(float(z) for z in img.header.get_zooms()[:3])


def mni(dtype):
    """The 64^3 block of the MNI152 template centred on its white matter, with its band
    (as experiments/bench_realscan.py's compare part)."""
    block, affine, _ = mni_block(64)
    t_out, t_in = MNI_BAND
    return dmtjax.extract_volume(block.astype(dtype), t_in=t_in, t_out=t_out, affine=affine)


def meshes(quick):
    if quick:
        return {"ball12": case(ball(12), 0.0)}
    vol, spacing = epi()
    return {"ball32": case(ball(32), 0.0), "epi": case(vol, 300.0, 200.0, spacing)}


def from_relax_meshes(quick):
    if quick:
        return {"ball12": lambda: case(ball(12), 0.0)[0]}
    return {"ball24": lambda: case(ball(24), 0.0)[0], "ball32": lambda: case(ball(32), 0.0)[0],
            "epi": lambda: meshes(False)["epi"][0],
            "mni64": lambda: mni(np.float32), "mni64 (float64)": lambda: mni(np.float64)}


def convergence(quick):
    """Every solver on every criterion: summary rows and histories."""
    runs, hist = [], {}
    for name, (mesh, points, labels) in meshes(quick).items():
        print(f"{name}: {mesh.n_vertices} vertices, {mesh.positions.dtype}", flush=True)
        max_steps = MAX_STEPS_QUICK if quick else MAX_STEPS[name]
        for crit in CRITERIA:
            for solver in SOLVERS:
                if crit != "energy" and solver in ENERGY_ONLY:
                    continue
                t = time.perf_counter()
                r = dmtjax.optimize(mesh, crit, solver=solver, max_steps=max_steps, record=(),
                                    record_every=max(1, max_steps // RECORDS))
                wall = time.perf_counter() - t
                h = {k: np.asarray(v, np.float64) for k, v in r.history.items()}
                for k in ("step", "objective", "residual", "gap", "step_size", "time"):
                    hist[f"{name}/{crit}/{solver}/{k}"] = h[k]
                runs.append({"mesh": name, "vertices": mesh.n_vertices,
                             "dtype": str(mesh.positions.dtype), "criterion": crit,
                             "solver": solver, "max_steps": max_steps, "steps": r.steps,
                             "stop": r.stop, "objective_0": float(h["objective"][0]),
                             "objective": float(h["objective"][-1]),
                             "residual": float(h["residual"][-1]), "gap": float(h["gap"][-1]),
                             "run_s": float(h["time"][-1]), "wall_s": wall,
                             "inclusion": list(dmtjax.point_inclusion(r.mesh, points,
                                                                      labels))})
                print(f"  {crit:7s} {solver:6s} {r.steps:5d} {r.stop:10s} obj "
                      f"{h['objective'][-1]:.8g} res {h['residual'][-1]:.2e} gap "
                      f"{h['gap'][-1]:.2e}  run {h['time'][-1]:.1f}s wall {wall:.1f}s",
                      flush=True)
    return runs, hist


def from_relax(quick):
    """relax(mesh, 100), then FISTA on vector from its result: how far below relax's
    vector criterion the minimisation gets, per mesh."""
    out = []
    steps = MAX_STEPS_QUICK if quick else VECTOR_STEPS
    for name, make in from_relax_meshes(quick).items():
        mesh = make()
        rel = dmtjax.relax(mesh, RELAX_STEPS)
        t = time.perf_counter()
        r = dmtjax.optimize(rel.mesh, "vector", solver="fista", max_steps=steps,
                            record=())
        wall = time.perf_counter() - t
        h = {k: np.asarray(v, np.float64) for k, v in r.history.items()}
        row = {"mesh": name, "vertices": mesh.n_vertices,
               "dtype": str(mesh.positions.dtype),
               "vector_0": float(np.asarray(rel.history["vector"])[0]),
               "vector_relax": float(np.asarray(rel.history["vector"])[-1]),
               "vector_fista": float(h["objective"][-1]), "steps": r.steps, "stop": r.stop,
               "residual": float(h["residual"][-1]),
               "step_size_first": float(h["step_size"][0]),
               "step_size_last": float(h["step_size"][-1]), "wall_s": wall}
        row["below_relax"] = 1 - row["vector_fista"] / row["vector_relax"]
        out.append(row)
        print(f"{name} ({mesh.n_vertices} v., {row['dtype']}): vector {row['vector_0']:.4f}"
              f" -> relax {row['vector_relax']:.4f} -> FISTA {row['vector_fista']:.4f} "
              f"({row['below_relax']:.1%} below relax; {r.steps} steps, {r.stop}, step size "
              f"{row['step_size_first']:.3g} -> {row['step_size_last']:.3g}, {wall:.1f} s)",
              flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (< 1 minute)")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    runs, hist = convergence(args.quick)
    relaxed = from_relax(args.quick)
    total = time.perf_counter() - t_start
    summary = {"environment": environment("optimistix"), "quick": args.quick,
               "total_s": total, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "settings": {"criteria": CRITERIA, "solvers": list(SOLVERS),
                            "energy_only": ENERGY_ONLY,
                            "max_steps": MAX_STEPS_QUICK if args.quick else MAX_STEPS,
                            "records": RECORDS, "tol": "default", "margin": 1e-3,
                            "relax_steps": RELAX_STEPS,
                            "vector_steps": MAX_STEPS_QUICK if args.quick else VECTOR_STEPS},
               "runs": runs, "from_relax": relaxed}
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    np.savez_compressed(RESULTS / "histories.npz", **hist)
    print(f"total {total:.0f} s; wrote {RESULTS.relative_to(HERE.parents[1])}/")


if __name__ == "__main__":
    main()
