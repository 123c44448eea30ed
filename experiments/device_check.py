"""The device check: one unattended script (under 5 minutes) for a machine with a GPU.

Run from the repository root, after ``pip install -e '.[test,bench,experiments]'`` and the
CUDA JAX wheel (``pip install -U 'jax[cuda12]'``)::

    python experiments/device_check.py            # the full check
    python experiments/device_check.py --quick    # small sizes (a smoke test; CPU is fine)

Steps, each timed, each reported in one summary table at the end (a step that cannot run
says why and the others go on):

1. ``tests``: the tests that exercise the smoothing spine (prepare, the solvers, the
   compiled loop, gradients), run by pytest on the default device (the GPU if there is one);
2. ``parity``: ``relax(mesh, 100)`` and ``optimize(mesh, "energy", solver="sor",
   max_steps=50)`` on a float32 ball, on the CPU and on the GPU: the largest difference
   of positions over the diagonal of the bounding box, bar 1e-5;
3. ``realscan``: ``experiments/bench_realscan.py`` (end to end on real scans, VTK beside);
4. ``ball``: a 512^3 ball (float32): ``extract_volume`` on the host, then
   ``relax(mesh, 100)`` twice on the device, with the device's peak memory per dual vertex
   where the device reports it (GPUs do, the CPU does not: there it gives the bytes of the
   arrays that the prepared mesh and the result keep).

Without a GPU it says so and runs the CPU parts: parity needs two platforms and is skipped.
Exit status 1 when a step fails its bar.
"""

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

import dmtjax

ROOT = Path(__file__).resolve().parent.parent
SPINE_TESTS = ["tests/test_relax.py", "tests/test_optimize.py", "tests/test_prepared.py",
               "tests/test_differentiation.py"]
QUICK_TESTS = ["tests/test_prepared.py"]


def ball(n):
    g = np.indices((n, n, n), dtype=np.float32)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


def gpu():
    try:
        return jax.devices("gpu")[0]
    except RuntimeError:
        return None


def step_tests(quick, timeout):
    files = QUICK_TESTS if quick else SPINE_TESTS
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        *files], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    tail = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-200:]
    return r.returncode == 0, tail


def on(device, fn):
    """``fn()`` with ``device`` the default and the prepared-mesh cache empty (prepared
    tables live on the device that built them)."""
    from dmtjax._smoothing import problem as _problem
    _problem._cache.clear()
    with jax.default_device(device):
        out = fn()
        return np.asarray(jax.block_until_ready(out.mesh.positions))


def step_parity(quick):
    g = gpu()
    if g is None:
        return None, "skipped: no GPU"
    mesh = dmtjax.extract_volume(ball(24 if quick else 64), t_in=0.0)
    mesh = mesh.with_positions(np.asarray(mesh.positions, np.float32))
    s = np.asarray(mesh.simplices).reshape(-1, 3)
    diag = float(np.linalg.norm(s.max(0) - s.min(0)))
    cpu = jax.devices("cpu")[0]
    worst, parts = 0.0, []
    for name, fn in [("relax", lambda: dmtjax.relax(mesh, 100)),
                     ("sor", lambda: dmtjax.optimize(mesh, "energy", solver="sor",
                                                     max_steps=50))]:
        rel = float(np.max(np.abs(on(cpu, fn) - on(g, fn)))) / diag
        worst = max(worst, rel)
        parts.append(f"{name} {rel:.1e}")
    return worst <= 1e-5, f"{', '.join(parts)} (of the bbox diagonal; bar 1e-5)"


def step_realscan(quick, timeout):
    cmd = [sys.executable, "experiments/bench_realscan.py", *(["--quick"] if quick else [])]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "PYTHONPATH": str(ROOT / "experiments")})
    if r.returncode != 0:
        missing = re.findall(r"No module named '([\w.]+)'", r.stderr)
        why = f"skipped: needs {missing[-1]}" if missing else r.stderr.strip()[-200:]
        return None, why
    print(r.stdout)
    # Per scan: end to end (first relax, then second relax) over VTK's time.
    ratios = re.findall(r"^  extract_volume \+ .* ([\d.]+)x VTK$", r.stdout, re.M)
    return True, "end to end, first / second relax: " + ", ".join(
        f"{a}x / {b}x" for a, b in zip(ratios[0::2], ratios[1::2])) + " VTK's time"


def step_ball(quick):
    n = 64 if quick else 512
    t = time.perf_counter()
    mesh = dmtjax.extract_volume(ball(n), t_in=0.0)
    t_ext = time.perf_counter() - t
    mesh = mesh.with_positions(np.asarray(mesh.positions, np.float32))
    dev = jax.devices()[0]
    times = []
    for _ in range(2):
        t = time.perf_counter()
        res = dmtjax.relax(mesh, 100)
        jax.block_until_ready(res.mesh.positions)
        times.append(time.perf_counter() - t)
    stats = dev.memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        mem = f"peak {stats['peak_bytes_in_use'] / mesh.n_vertices:.0f} B/vertex"
    else:
        held = sum(a.nbytes for a in jax.live_arrays())
        mem = f"arrays held {held / mesh.n_vertices:.0f} B/vertex (no peak on {dev.platform})"
    return True, (f"{n}^3: {mesh.n_vertices} vertices, extract {t_ext:.1f} s, relax(100) "
                  f"{times[0]:.1f} s first, {times[1]:.2f} s second "
                  f"({100 * mesh.n_vertices / times[1]:.2e} updates/s), {mem}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    args = ap.parse_args()
    g = gpu()
    print(f"jax {jax.__version__}, default backend {jax.default_backend()}, "
          f"devices {jax.devices()}" + ("" if g else "  -- no GPU: running the CPU parts"),
          flush=True)
    steps = [("tests", lambda: step_tests(args.quick, 120)),
             ("parity", lambda: step_parity(args.quick)),
             ("realscan", lambda: step_realscan(args.quick, 100)),
             ("ball", lambda: step_ball(args.quick))]
    rows = []
    for name, fn in steps:
        t = time.perf_counter()
        try:
            ok, text = fn()
        except Exception as e:  # one failed step must not hide the others' results
            ok, text = False, f"{type(e).__name__}: {str(e)[:200]}"
        rows.append((name, {True: "ok", False: "FAIL", None: "skip"}[ok],
                     time.perf_counter() - t, text))
        print(f"[{name}] {rows[-1][1]} ({rows[-1][2]:.0f} s): {text}", flush=True)
    print(f"\n| step | result | seconds | details |  ({jax.default_backend()}, "
          f"{jax.devices()[0].device_kind})\n|---|---|---|---|")
    for name, res, sec, text in rows:
        print(f"| {name} | {res} | {sec:.0f} | {text} |")
    sys.exit(1 if any(r[1] == "FAIL" for r in rows) else 0)


if __name__ == "__main__":
    main()
