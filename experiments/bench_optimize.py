"""Benchmark: the cost of a step of each criterion, and the seconds and steps to a
relative optimality gap of 1e-6 on the energy criterion.

Run: python experiments/bench_optimize.py [--quick] [--part criteria|solvers|all]

Criteria (issue 26, item 2): on the MNI152 T1 template that nilearn ships (white matter at
the single threshold 0.78, float32 as loaded), on a 128^3 ball and on a ball of a million
scattered points (Delaunay, general simplices; float32; --quick: a crop of the template, a
64^3 ball, 100k points), the seconds per step of FISTA and PGD on each
library criterion (``vector``, ``area``, ``bending``, ``laplacian``, ``energy``; ``angle``
and the 2D forms on a 2D slice of the template and on a disc of 200k scattered points,
Delaunay triangles), read off the compiled loop's own clock
(``history["time"]`` between its first and last record, one record of the objective and
its gradient included, compilation excluded), the least of --repeats runs, each on its
default backend (FISTA and PGD on every criterion here: the CPU pass, and then JAX's loop
beside it too); beside them the criterion's value and its value with gradient as compiled
functions, and a step of ``relax`` (the default backend, the CPU pass; JAX's loop's too)
measured in the same run: every figure is printed, and written, as a ratio to that relax
step. This machine's step times vary between runs, and
its other load varies: only the ratios compare.

Solvers: for ball meshes (64^3 and 128^3 lattices; --quick: 32^3 and 64^3) every solver runs long;
the reference optimum E* is the best energy any of them reached, and each solver's steps
to (E - E*) / E* <= 1e-6 are read off its history (recorded at every step). The seconds
to the gap are the least of --repeats runs stopped there, each recording only its first
and last step (history["time"] at the end: the compiled loop's time, compilation
excluded): this shared machine's step times vary by +-20% between runs. Printed beside the
relaxation baselines measured in the same run, as ratios; last, the fastest solver against the
thesis' (Jacobi) relaxation, the bar of issue 4.
"""

import argparse
import time

import jax
import numpy as np
from _common import provenance, write_results

import dmtjax
from dmtjax import criteria, solvers

GAP = 1e-6


def ball(n):
    g = np.indices((n, n, n), dtype=np.float64)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


#: The criteria timed per step, by dimension.
CRITERIA = {3: ("vector", "area", "bending", "laplacian", "energy"),
            2: ("angle", "vector", "area", "bending", "laplacian", "energy")}


def meshes(quick: bool):
    """(name, float32 mesh): the MNI152 template's white matter (3D, and its middle axial
    slice in 2D), a disc of scattered points (2D: Delaunay triangles), a ball and a ball
    of scattered points."""
    from nilearn.datasets import load_mni152_template

    vol = load_mni152_template().get_fdata(dtype=np.float32)  # shipped: no download
    if quick:
        vol = vol[40:120, 50:150, 40:120]
    n = 64 if quick else 128
    yield "MNI152 T1 white matter, 2D slice", dmtjax.extract_volume(
        vol[:, :, vol.shape[2] // 2], t_in=0.78)
    flat = np.random.default_rng(0).random((20_000 if quick else 200_000, 2))
    yield f"disc of {len(flat)} scattered points (2D)", dmtjax.extract(
        flat.astype(np.float32),
        (1 - np.linalg.norm(flat - 0.5, axis=1) / 0.4).astype(np.float32), t_in=0.0)
    yield "MNI152 T1 white matter", dmtjax.extract_volume(vol, t_in=0.78)
    yield f"ball {n}^3", dmtjax.extract_volume(ball(n).astype(np.float32), t_in=0.0)
    # General (Delaunay) simplices, whose projection is several times an orthoscheme's.
    pts = np.random.default_rng(0).random((100_000 if quick else 1_000_000, 3))
    yield f"ball of {len(pts)} scattered points", dmtjax.extract(
        pts.astype(np.float32), (1 - np.linalg.norm(pts - 0.5, axis=1) / 0.4).astype(np.float32),
        t_in=0.0)


def per_step(run, steps: int, repeats: int) -> float:
    """The least seconds per step over ``repeats`` runs (after one that compiles), from
    the loop's clock between its first and last record."""
    best = np.inf
    for _ in range(repeats + 1):
        h = run().history
        best = min(best, float(h["time"][-1] - h["time"][0]) / steps)
    return best


def seconds(fn, *args, repeats: int) -> float:
    """The least seconds of a compiled call over ``repeats`` (after one that compiles)."""
    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def criteria_costs(quick: bool, steps: int, repeats: int) -> dict:
    """Per mesh: a relax step and, per criterion, its FISTA and PGD steps, value and value
    with gradient, in seconds and as ratios to the relax step."""
    from dmtjax._smoothing.problem import prepare

    out = {}
    for name, mesh in meshes(quick):
        def relax_step(k):
            return per_step(lambda: dmtjax.relax(mesh, k, record=(), record_every=k), k,
                            repeats)

        # Runs of at least about a second of relax steps (up to 100x ``steps``), so that
        # the loop's fixed costs (a record, the clock's callback) do not dominate on
        # small meshes.
        steps_here = int(np.clip(1.0 / relax_step(steps), steps, 100 * steps))
        relax = relax_step(steps_here)
        relax_xla = per_step(lambda: dmtjax.relax(mesh, steps_here, record=(),
                                                  record_every=steps_here, backend="xla"),
                             steps_here, repeats)
        device = prepare(mesh).device_mesh()
        x = device.positions
        row = out[name] = {"vertices": mesh.n_vertices, "dim": mesh.dim, "relax_s": relax,
                           "relax_xla_s": relax_xla, "steps": steps_here, "criteria": {}}
        print(f"\n{name}: {mesh.n_vertices} vertices, relax {relax * 1e3:.3f} ms a step "
              f"(JAX's loop: {relax_xla * 1e3:.3f} ms; {steps_here} steps a run)", flush=True)
        print(f"{'criterion':>10} {'fista':>7} {'pgd':>7} {'fista-xla':>9} {'pgd-xla':>7} "
              f"{'value':>7} {'v+grad':>7}   (per step, x a relax step; -xla: where the "
              "solver ran on the CPU pass, JAX's loop)")
        for c in CRITERIA[mesh.dim]:
            fn = criteria.get(c)
            if c in ("angle",):  # larger is smoother: optimize minimises its negative
                fn = -fn
            def run(solver, backend="auto", fn=fn, steps=steps_here):
                return dmtjax.optimize(mesh, fn, solver=solver, max_steps=steps, tol=0.0,
                                       record=(), record_every=max(steps, 1),
                                       backend=backend)

            r = {s: per_step(lambda s=s: run(s), steps_here, repeats) for s in ("fista", "pgd")}
            for s in ("fista", "pgd"):  # where the default is the CPU pass: JAX's loop too
                r[s + "_xla"] = per_step(lambda s=s: run(s, "xla"), steps_here, repeats) \
                    if run(s, steps=0).backend == "cpu" else np.nan
            r["value"] = seconds(jax.jit(lambda x, m, f=fn: f(x, m)), x, device,
                                 repeats=repeats)
            r["value_and_grad"] = seconds(jax.jit(jax.value_and_grad(
                lambda x, m, f=fn: f(x, m))), x, device, repeats=repeats)
            row["criteria"][c] = {**{k + "_s": v for k, v in r.items()},
                                  **{k + "_ratio": v / relax for k, v in r.items()}}
            print(f"{c:>10} " + " ".join(f"{r[k] / relax:>{w}.1f}" for k, w in (
                ("fista", 7), ("pgd", 7), ("fista_xla", 9), ("pgd_xla", 7), ("value", 7),
                ("value_and_grad", 7))), flush=True)
    return out


def criteria_table(results) -> str:
    """The docs' table: per criterion and mesh, FISTA and PGD steps as multiples of a relax
    step."""
    cases = results["criteria"]
    rows = ["Per step, as a multiple of one `relax` step on the same mesh in the same run "
            "(FISTA / PGD, each on its default backend; where that is the CPU pass "
            "(every criterion here), then in square brackets "
            "JAX's loop's FISTA / PGD; in round brackets the "
            "criterion's value with its gradient as one compiled call, which also allocates its "
            "temporaries each time, where the loop allocates them once).\n",
            "| criterion | " + " | ".join(f"{k} ({v['vertices']} vertices)"
                                          for k, v in cases.items()) + " |",
            "|---|" + "---|" * len(cases)]
    names = dict.fromkeys(c for v in cases.values() for c in v["criteria"])
    for c in names:
        cells = []
        for v in cases.values():
            r = v["criteria"].get(c)
            xla = [r.get(s + "_xla_ratio", np.nan) for s in ("fista", "pgd")] if r else []
            cells.append("-" if r is None else f"{r['fista_ratio']:.1f}x / {r['pgd_ratio']:.1f}x"
                         + ("" if np.isnan(xla).all() else " [" + " / ".join(
                             "-" if np.isnan(a) else f"{a:.1f}x" for a in xla) + "]")
                         + f" ({r['value_and_grad_ratio']:.1f}x)")
        rows.append(f"| `{c}` | " + " | ".join(cells) + " |")
    rows.append("| relax step (steps a run) | " + " | ".join(
        f"{v['relax_s'] * 1e3:.3g} ms ({v['steps']})" for v in cases.values()) + " |")
    rows.append("| relax step, JAX's loop | " + " | ".join(
        f"{v['relax_xla_s'] * 1e3:.3g} ms ({v['relax_xla_s'] / v['relax_s']:.1f}x)"
        if "relax_xla_s" in v else "-" for v in cases.values()) + " |")
    return "\n".join(rows) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--part", choices=("criteria", "solvers", "all"), default="all")
    ap.add_argument("--criterion-steps", type=int, default=20,
                    help="steps per timed run of a criterion")
    ap.add_argument("--steps", type=int, default=3000, help="steps per solver")
    ap.add_argument("--sizes", type=int, nargs="*", help="lattice sizes (default 64 128)")
    ap.add_argument("--solvers", nargs="*", help="a subset of the solvers below, by name")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs to the gap, least kept")
    args = ap.parse_args()
    if args.part in ("criteria", "all"):
        results = {"provenance": provenance(), "quick": args.quick,
                   "criteria": criteria_costs(args.quick, args.criterion_steps,
                                              max(args.repeats, 1))}
        write_results("bench_optimize" + "_quick" * args.quick, results,
                      criteria_table(results))
    if args.part in ("solvers", "all"):
        solver_gaps(args)


def solver_gaps(args):
    """The solvers to a gap of 1e-6 on the energy criterion (printed)."""
    runs = {
        "sor": solvers.SOR(),
        "fista": solvers.FISTA(),
        "pgd": solvers.PGD(),
        "bfgs": solvers.BFGS(),
        "relax (gauss-seidel)": solvers.Relax(schedule="gauss-seidel"),
        "relax (jacobi)": solvers.Relax(schedule="jacobi"),
    }
    if args.solvers:
        runs = {k: v for k, v in runs.items() if k.split()[0] in args.solvers or k in
                args.solvers}
    for n in args.sizes or ([32, 64] if args.quick else [64, 128]):
        mesh = dmtjax.extract_volume(ball(n), t_in=0.0)
        hist = {}
        for name, solver in runs.items():
            res = dmtjax.optimize(mesh, "energy", solver=solver, max_steps=args.steps, tol=0.0,
                                  record=(), record_every=1)
            hist[name] = {k: np.asarray(v) for k, v in res.history.items()}  # float64
        e_star = min(h["energy"].min() for h in hist.values())
        print(f"\nball {n}^3: {mesh.n_vertices} vertices, E* = {e_star:.10g} "
              f"(best of all runs, {args.steps} steps each)")
        print(f"{'solver':>22} {'steps':>6} {'seconds':>8} {'s/step':>8} {'final gap':>10} "
              f"{'x faster than relax-GS':>22} {'x faster than Jacobi':>20}")
        reach = {}
        for name, h in hist.items():
            gap = (h["energy"] - e_star) / e_star
            hit = np.flatnonzero(gap <= GAP)
            if not len(hit):
                reach[name] = None
                continue
            k, seconds = int(hit[0]), np.inf
            for _ in range(max(args.repeats, 1)):
                again = dmtjax.optimize(mesh, "energy", solver=runs[name], max_steps=k,
                                        tol=0.0, record=(), record_every=max(k, 1))
                seconds = min(seconds, float(again.history["time"][-1]))
            reach[name] = (k, seconds)
        base_gs, base_j = reach.get("relax (gauss-seidel)"), reach.get("relax (jacobi)")
        for name, h in hist.items():
            r = reach[name]
            per = r[1] / max(r[0], 1) if r else h["time"][-1] / max(len(h["time"]) - 1, 1)
            final = (h["energy"][-1] - e_star) / e_star
            if r is None:
                print(f"{name:>22} {'-':>6} {'-':>8} {per:>8.4f} {final:>10.2e}  (gap 1e-6 "
                      "not reached)")
                continue
            fmt = lambda b: f"{b[1] / r[1]:.1f}" if b and r[1] > 0 else "-"  # noqa: E731
            print(f"{name:>22} {r[0]:>6} {r[1]:>8.2f} {per:>8.4f} {final:>10.2e} "
                  f"{fmt(base_gs):>22} {fmt(base_j):>20}")
        fastest = min((r[1], name) for name, r in reach.items() if r)[1]
        if base_j and fastest != "relax (jacobi)":
            ratio = base_j[1] / reach[fastest][1]
            print(f"fastest: {fastest}, {ratio:.1f}x sooner than the Jacobi relaxation "
                  f"(bar 5x: {'met' if ratio >= 5 else 'not met'})")


if __name__ == "__main__":
    main()
