"""Benchmark: relaxation iterations (centroid + exact projection, margin 1e-3).

Run: python experiments/bench_relax.py [--quick]
For balls on growing lattices (about 1e4, 1e5, 1e6 dual vertices) prints vertex updates per
second of dmtjax's Jacobi iterations as ``relax`` runs them, nothing recorded (``kernel``:
on the CPU the compiled pass of ``dmtjax/_smoothing/cpu.py``), in float32 and float64, and of the
XLA step map it replaces there (``f32 XLA``, the path of other devices), beside two plain
vectorised NumPy versions of the same iteration measured in the same run: ``numpy``
projects by enumerating faces (any simplex), ``numpy-ortho`` with the orthoscheme formula
dmtjax itself uses on these meshes (``dmtjax/_smoothing/projection.py``), so that the ratio to it
measures the implementation alone. Beside them VTK's vtkSurfaceNets3D (100 smoothing
iterations on the same ball volume) when vtk is installed.

It prints the rates and the ratios, and writes them with the date, commit, machine and load
to ``experiments/results/bench_relax.json`` and the docs' generated table
``docs/benchmarks/bench_relax.md`` (``--quick``: the two smaller lattices only, said so in
the table).
"""

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import provenance, write_results

import dmtjax
from dmtjax._smoothing import cpu as _host
from dmtjax._smoothing.neighbours import step_fn
from dmtjax._smoothing.projection import orthoscheme_paths


def ball(n):
    g = np.indices((n, n, n), dtype=np.float32)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


def numpy_step(x, nb, inv_cnt, s):
    """The same iteration in plain NumPy: centroid, then the exact closest point."""
    xp = np.concatenate([x, np.zeros((1, 3), x.dtype)])
    c = np.take(xp, nb, axis=0).sum(axis=1) * inv_cnt  # np.take: faster than xp[nb]
    e = s[:, 1:] - s[:, :1]
    lam = np.linalg.solve(np.swapaxes(e, 1, 2), (c - s[:, 0])[..., None])[..., 0]
    lam = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
    out = c.copy()
    todo = lam.min(axis=1) < 0
    best = np.full(len(x), np.inf)
    for m in (3, 2, 1):  # facets, edges, corners: closest feasible candidate
        for f in itertools.combinations(range(4), m):
            idx = np.flatnonzero(todo)
            q, corners = c[idx], s[idx][:, list(f)]
            if m == 1:
                y = corners[:, 0]
            else:
                a = np.swapaxes(corners[:, 1:] - corners[:, :1], 1, 2)
                at = np.swapaxes(a, 1, 2)  # normal equations of the face's affine hull
                t = np.linalg.solve(at @ a, at @ (q - corners[:, 0])[..., None])[..., 0]
                ok = (t >= 0).all(1) & (t.sum(1) <= 1)
                y = corners[:, 0] + (a @ t[..., None])[..., 0]
                y = np.where(ok[:, None], y, np.nan)
            dist = np.sum((y - q) ** 2, axis=1)
            better = dist < best[idx]
            best[idx[better]] = dist[better]
            out[idx[better]] = y[better]
    return out


def numpy_ortho_step(x, nb, inv_cnt, v0, u):
    """The same iteration in plain NumPy, projecting by the orthoscheme formula: ``v0``
    (n, 3) and steps ``u`` (n, 3, 3) of each (shrunk) simplex's orthogonal path. Written
    column by column (no einsum, no (n, k, 3) temporaries beyond the gather)."""
    xp = np.concatenate([x, np.zeros((1, 3), x.dtype)])
    c = np.take(xp, nb, axis=0).sum(axis=1) * inv_cnt  # np.take: faster than xp[nb]
    r = c - v0
    w = [(u[:, k] ** 2).sum(1) for k in range(3)]
    p = [(r * u[:, k]).sum(1) for k in range(3)]  # w_k y_k
    y = [p[k] / w[k] for k in range(3)]
    m12 = (p[0] + p[1]) / (w[0] + w[1])
    m23 = (p[1] + p[2]) / (w[1] + w[2])
    m13 = (p[0] + p[1] + p[2]) / (w[0] + w[1] + w[2])
    z = [np.maximum(np.maximum(y[0], m12), m13),
         np.minimum(np.maximum(m12, m13), np.maximum(y[1], m23)),
         np.minimum(np.minimum(m13, m23), y[2])]
    inside = (y[0] <= 1) & (y[0] >= y[1]) & (y[1] >= y[2]) & (y[2] >= 0)
    out = v0 + sum(np.clip(z[k], 0, 1)[:, None] * u[:, k] for k in range(3))
    return np.where(inside[:, None], c, out)


def kernel(mesh, iterations, host=True):
    """The compiled loop alone: ``iterations`` Jacobi steps as ``relax`` takes them (the
    CPU pass of ``dmtjax._smoothing.cpu`` where it applies; ``host=False``: the XLA step map) on
    prepared tables, nothing recorded; returns ``run(x) -> x``."""
    prep = dmtjax.prepare(mesh)
    tables = prep.host() if host else None
    if tables is not None:
        def run(x):
            p = _host.Relaxation(tables, np.asarray(x), "jacobi", 1.0)
            p.steps(iterations)
            return p.positions()
        return run
    topo = prep.tables("jacobi")
    step = step_fn("jacobi", "exact", 1.0)
    loop = jax.jit(lambda x, t: jax.lax.fori_loop(0, iterations, lambda _, y: step(y, t), x))
    return lambda x: loop(x, topo)


def rate(mesh, dtype, iterations, host=True):
    """Vertex updates per second of the compiled loop (after a first, untimed run)."""
    mesh = mesh.with_positions(np.asarray(mesh.positions, dtype))
    run = kernel(mesh, iterations, host)
    x = jnp.asarray(mesh.positions)
    jax.block_until_ready(run(x))
    best = np.inf
    for _ in range(3):  # the least of three timed runs
        t = time.perf_counter()
        jax.block_until_ready(run(x))
        best = min(best, time.perf_counter() - t)
    return mesh.n_vertices * iterations / best


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    try:
        import vtk  # noqa: F401
        from vtk.util.numpy_support import numpy_to_vtk
        have_vtk = True
    except ImportError:
        have_vtk = False
    sizes = [32, 88] if args.quick else [32, 88, 270]
    results = {"provenance": provenance(), "quick": args.quick, "vtk": have_vtk, "rows": []}
    print(f"{'lattice':>8} {'vertices':>9} {'f32 upd/s':>10} {'f32 XLA':>10} {'f64 upd/s':>10} "
          f"{'numpy upd/s':>11} {'f32/numpy':>9} {'numpy-ortho':>11} {'f32/ortho':>9}"
          + (f" {'vtk upd/s':>10}" if have_vtk else ""))
    for n in sizes:
        vol = ball(n)
        mesh = dmtjax.extract_volume(vol, t_in=0.0)
        nv = mesh.n_vertices
        rates = {}
        for name, dtype, x64 in (("f32", jnp.float32, False), ("f64", jnp.float64, True)):
            with jax.enable_x64(x64):
                rates[name] = rate(mesh, dtype, 10 if n > 200 else 50)
        rates["xla"] = rate(mesh, jnp.float32, 10 if n > 200 else 50, host=False)
        nb, cnt = np.where(mesh.neighbors >= 0, mesh.neighbors, nv), (mesh.neighbors >= 0).sum(1)
        g = np.asarray(mesh.simplices).mean(1, keepdims=True)
        s = g + (1 - 4e-3) * (np.asarray(mesh.simplices) - g)
        inv = (1.0 / np.maximum(cnt, 1))[:, None]
        x = np.asarray(mesh.positions)
        t, general = timed(numpy_step, x, nb, inv, s)
        rates["numpy"] = nv / t
        path = np.take_along_axis(s, orthoscheme_paths(s)[:, :, None], axis=1)
        t, ortho = timed(numpy_ortho_step, x, nb, inv, path[:, 0], np.diff(path, axis=1))
        rates["ortho"] = nv / t
        assert np.abs(general - ortho).max() < 1e-9  # the two NumPy versions agree
        line = (f"{n:>7}^3 {nv:>9} {rates['f32']:>10.3g} {rates['xla']:>10.3g} "
                f"{rates['f64']:>10.3g} "
                f"{rates['numpy']:>11.3g} {rates['f32'] / rates['numpy']:>9.1f} "
                f"{rates['ortho']:>11.3g} {rates['f32'] / rates['ortho']:>9.1f}")
        if have_vtk:
            rates["vtk"] = vtk_rate(vol, numpy_to_vtk)
            line += f" {rates['vtk']:>10.3g}"
        print(line, flush=True)
        results["rows"].append({"lattice": n, "vertices": nv, **rates})
    write_results("bench_relax", results, table(results))


def table(results) -> str:
    """The docs' table of the latest run: vertex updates per second and the ratios."""
    vtk = results["vtk"]
    rows = ["Vertex updates per second of Jacobi relaxation, nothing recorded (the least of "
            "three timed runs), and the ratios of dmtjax's float32 rate to the NumPy "
            "versions measured in the same run" + (" (`--quick`)" if results["quick"] else "")
            + ".\n",
            "| lattice | dual vertices | float32 | float64 | float32, XLA step | NumPy (faces) "
            "| float32 / NumPy | NumPy (orthoscheme) | float32 / NumPy (orthoscheme) |"
            + (" VTK SurfaceNets3D |" if vtk else ""),
            "|---" * (9 + vtk) + "|"]
    for r in results["rows"]:
        rows.append(f"| {r['lattice']}³ | {r['vertices']} | {r['f32']:.3g} | {r['f64']:.3g} "
                    f"| {r['xla']:.3g} | {r['numpy']:.3g} | {r['f32'] / r['numpy']:.1f}x "
                    f"| {r['ortho']:.3g} | {r['f32'] / r['ortho']:.1f}x |"
                    + (f" {r['vtk']:.3g} |" if vtk else ""))
    return "\n".join(rows) + "\n"


def vtk_rate(vol, numpy_to_vtk):
    import vtk

    img = vtk.vtkImageData()
    img.SetDimensions(*vol.shape[::-1])
    img.GetPointData().SetScalars(numpy_to_vtk((vol >= 0).astype(np.uint8).ravel(), deep=True))
    nets = vtk.vtkSurfaceNets3D()
    nets.SetInputData(img)
    nets.SetValue(0, 1)
    nets.SetNumberOfIterations(0)
    nets.Update()
    nv = nets.GetOutput().GetNumberOfPoints()
    t0 = time.perf_counter()
    nets.Update()
    base = time.perf_counter() - t0
    nets.SetNumberOfIterations(100)
    t = time.perf_counter()
    nets.Update()
    return nv * 100 / max(time.perf_counter() - t - base, 1e-9)


if __name__ == "__main__":
    main()
