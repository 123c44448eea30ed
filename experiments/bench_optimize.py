"""Benchmark: seconds and steps to a relative optimality gap of 1e-6 on the energy criterion.

Run: python experiments/bench_optimize.py [--quick]
For ball meshes (64^3 and 128^3 lattices; --quick: 32^3 and 64^3) every solver runs long;
the reference optimum E* is the best energy any of them reached, and each solver's steps
to (E - E*) / E* <= 1e-6 are read off its history (recorded at every step). The seconds
to the gap are the least of --repeats runs stopped there, each recording only its first
and last step (history["time"] at the end: the compiled loop's time, compilation
excluded): this shared machine's step times vary by +-20% between runs. Printed beside the
relaxation baselines measured in the same run, as ratios; last, the fastest solver against the
thesis' (Jacobi) relaxation, the bar of issue 4.
"""

import argparse

import numpy as np

import dmtjax
from dmtjax import solvers

GAP = 1e-6


def ball(n):
    g = np.indices((n, n, n), dtype=np.float64)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=3000, help="steps per solver")
    ap.add_argument("--sizes", type=int, nargs="*", help="lattice sizes (default 64 128)")
    ap.add_argument("--solvers", nargs="*", help="a subset of the solvers below, by name")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs to the gap, least kept")
    args = ap.parse_args()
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
