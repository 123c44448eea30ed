"""Thesis chapter 6 reproduced: balls on 32^3 and 8^3 lattices, smoothed 100 times.

Run from the repository root:  python experiments/thesis_spheres/run.py [--quick] [--out DIR]
Writes raw results only (no figures) into experiments/thesis_spheres/results/ (--quick:
the 8^3 ball only, continued to 200 iterations, into results/quick/, in 1-2 minutes):

- summary.json     scalars of every run (see README.md for the keys)
- histories.npz    per-iteration arrays: "<run>/vector", "<run>/energy" (length 101),
                   "<run>/vector_long", and for the probed runs "<run>/max_step" (100),
                   "<run>/two_step" and "<run>/reversal" (99)
- meshes.npz       polygons and positions before/after smoothing, for the pictures
- single_point.npz the single-inside-point case (meshes, volume per iteration)
- cube.npz         the box-shaped inside region (meshes, per-vertex vector criterion)

The 16 main runs are {structured (extract_volume), delaunay (extract on the same lattice
points)} x {jacobi, gauss-seidel} x {exact, thesis} x {32, 8}. plot.py makes the figures.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

import dmtjax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from _common import environment  # noqa: E402  (experiments/_common.py)

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"

ITER = 100          # the thesis' 100 smoothing runs
MARGIN = 1e-3       # dmtjax's default barycentric margin, passed explicitly
IN_TOL = 1e-9       # vertices_in_simplices(mesh, IN_TOL)
AT_TOL = 1e-9       # a barycentric coordinate <= MARGIN + AT_TOL is "at the margin"
# continued runs (chained 100-iteration relax calls, no new compile) to look for the
# asymptote; at 32^3 only with the exact projection (the thesis bounding runs ~7x slower)
LONG = {8: 1000, 32: 300}
SCHEDULES = ("jacobi", "gauss-seidel")
PROJECTIONS = ("exact", "thesis")
TESSELLATIONS = ("structured", "delaunay")


# ------------------------------------------------------------------------------------------
# data


def ball(n: int, radius: float = 0.4) -> np.ndarray:
    """Density 1 - |x - c| / (radius n) on an n^3 lattice, c = (n-1)/2: inside (>= 0) a ball."""
    g = np.indices((n, n, n)).astype(float)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (radius * n)


def lattice(shape) -> np.ndarray:
    """(N, 3) lattice points in C order (row = flat index into a volume of ``shape``)."""
    return np.indices(shape).reshape(len(shape), -1).T.astype(float)


def extract(tess: str, vol: np.ndarray, t_in: float) -> dmtjax.DualMesh:
    if tess == "structured":
        return dmtjax.extract_volume(vol, t_in=t_in)
    return dmtjax.extract(lattice(vol.shape), vol.ravel(), t_in=t_in)


# ------------------------------------------------------------------------------------------
# measurements (NumPy, float64)


def barycentric64(mesh) -> np.ndarray:
    """(n, 4) barycentric coordinates of each vertex in its own simplex, in float64."""
    x = np.asarray(mesh.positions, np.float64)
    s = np.asarray(mesh.simplices, np.float64)
    a = np.swapaxes(s[:, 1:] - s[:, :1], 1, 2)             # columns c_j - c_0
    y = np.linalg.solve(a, (x - s[:, 0])[..., None])[..., 0]
    return np.concatenate([1 - y.sum(1, keepdims=True), y], axis=1)


def margin_counts(mesh) -> list[int]:
    """How many vertices have 0, 1, 2, 3 barycentric coordinates at the margin: free, on a
    facet, on an edge, at a corner of the allowed (shrunk) simplex."""
    at = (barycentric64(mesh) <= MARGIN + AT_TOL).sum(1)
    return np.bincount(at, minlength=4)[:4].tolist()


def vector_per_vertex(x: np.ndarray, mesh) -> np.ndarray:
    """The thesis' vector criterion c(v) per vertex (0 where |E_v| < 2); its sum / |V| is
    ``dmtjax.criteria.vector``."""
    x = np.asarray(x, np.float64)
    e = np.asarray(mesh.edges, np.int64)
    n = len(x)
    u = x[e[:, 1]] - x[e[:, 0]]
    length = np.linalg.norm(u, axis=1, keepdims=True)
    u = np.where(length > 0, u / np.where(length > 0, length, 1), 0)
    s = np.zeros((n, 3))
    np.add.at(s, e[:, 0], u)
    np.add.at(s, e[:, 1], -u)
    deg = np.bincount(e.ravel(), minlength=n)
    c = np.linalg.norm(s / np.maximum(deg, 1)[:, None], axis=1)
    return np.where(deg >= 2, c, 0.0)


def polygons(mesh) -> dict[str, np.ndarray]:
    """The DMT polygons (one ring of dual vertices per active edge), for the pictures."""
    return {"ring_offsets": np.asarray(mesh.ring_offsets, np.int32),
            "ring_vertices": np.asarray(mesh.ring_vertices, np.int32)}


def relax_timed(mesh, iterations, **kw):
    t = time.perf_counter()
    r = dmtjax.relax(mesh, iterations, margin=MARGIN, **kw)
    x = np.asarray(r.mesh.positions)
    hist = {k: np.asarray(v, np.float64) for k, v in r.history.items()}
    return r, x, hist, time.perf_counter() - t


def probe(mesh, schedule, projection, iterations=ITER):
    """Chain relax(., 1) to see every iterate x_0..x_k, reduced on the fly to per-step stats.

    max_step[k] = max_i |x_{k+1,i} - x_{k,i}|; reversal[k] = the share of vertices moving in
    both steps k and k+1 whose second step points against the first (cos < 0);
    two_step[k] = max_i |x_{k+2,i} - x_{k,i}| (about 2 max_step when the motion is
    monotone, about 0 for a period-2 oscillation). Relaxation is memoryless, so chaining
    gives the same iterates as one call (checked against the 100-iteration run).
    Returns (final mesh, stats, seconds).
    """
    t = time.perf_counter()
    stats = {"max_step": [], "reversal": [], "two_step": []}
    m, prev, last = mesh, np.asarray(mesh.positions, np.float64), None
    last_prev = None
    for _ in range(iterations):
        m = dmtjax.relax(m, 1, schedule=schedule, projection=projection, margin=MARGIN,
                         record=()).mesh
        x = np.asarray(m.positions, np.float64)
        step = x - prev
        stats["max_step"].append(float(np.linalg.norm(step, axis=1).max()))
        if last is not None:
            na, nb = np.linalg.norm(last, axis=1), np.linalg.norm(step, axis=1)
            moving = (na > 1e-12) & (nb > 1e-12)
            rev = np.sum((np.einsum("ij,ij->i", last, step) < 0) & moving)
            stats["reversal"].append(rev / max(int(moving.sum()), 1))
            stats["two_step"].append(float(np.linalg.norm(last + step, axis=1).max()))
        prev, last_prev, last = x, last, step
    # per vertex over the last two steps: |step| and |x_k - x_{k-2}|; a vertex whose
    # two-step displacement is < 0.1 of its step (and step > 1e-6) counts as oscillating
    stats["last_step"] = np.linalg.norm(last, axis=1)
    stats["last_two_step"] = np.linalg.norm(last + last_prev, axis=1)
    out = {k: np.asarray(v) for k, v in stats.items()}
    return m, out, time.perf_counter() - t


# ------------------------------------------------------------------------------------------
# the experiments


def run_balls(summary, hist_out, mesh_out, sizes=(8, 32)):
    for n in sizes:
        vol = ball(n)
        pts = lattice(vol.shape)
        labels = dmtjax.segment(vol.ravel(), 0.0)
        for tess in TESSELLATIONS:
            t = time.perf_counter()
            mesh = extract(tess, vol, 0.0)
            t_extract = time.perf_counter() - t
            x0 = np.asarray(mesh.positions, np.float64)
            base = {
                "resolution": n, "tessellation": tess, "n_vertices": mesh.n_vertices,
                "n_edges": int(len(mesh.edges)), "closed": dmtjax.is_closed(mesh),
                "euler": dmtjax.euler_characteristic(mesh), "extract_s": t_extract,
                "inclusion_before": list(dmtjax.point_inclusion(mesh, pts, labels)),
                "volume_before": dmtjax.signed_volume(mesh),
            }
            print(f"ball {n}^3 {tess}: {mesh.n_vertices} vertices, extract {t_extract:.2f} s")
            for schedule in SCHEDULES:
                for projection in PROJECTIONS:
                    name = f"ball{n}_{tess}_{schedule}_{projection}"
                    r, x, h, wall_first = relax_timed(mesh, ITER, schedule=schedule,
                                                      projection=projection)
                    _, _, _, wall_warm = relax_timed(mesh, ITER, schedule=schedule,
                                                     projection=projection)
                    after = r.mesh
                    c = vector_per_vertex(x, mesh)
                    assert abs(c.sum() / len(c) - h["vector"][-1]) < 1e-9
                    # gauss-seidel + thesis is probed only where jacobi + thesis cycles
                    # (32^3 delaunay): each probe compiles a 1-step relax
                    do_probe = (schedule == "jacobi" or projection == "exact"
                                or (n == 32 and tess == "delaunay"))
                    if do_probe:
                        m_probe, st, t_probe = probe(mesh, schedule, projection)
                        chain_diff = float(np.abs(np.asarray(m_probe.positions) - x).max())
                    # continue to LONG[n] iterations with the same compiled 100-step run
                    long_v = [h["vector"]]
                    m_long = after
                    t = time.perf_counter()
                    n_long = LONG[n] if (n == 8 or projection == "exact") else ITER
                    for _ in range(n_long // ITER - 1):
                        rl = dmtjax.relax(m_long, ITER, schedule=schedule,
                                          projection=projection, margin=MARGIN)
                        m_long = rl.mesh
                        long_v.append(np.asarray(rl.history["vector"], np.float64)[1:])
                    t_long = time.perf_counter() - t
                    long_v = np.concatenate(long_v)
                    inc = dmtjax.point_inclusion(after, pts, labels)
                    v, en = h["vector"], h["energy"]
                    k_min = int(np.argmin(v))
                    rec = {
                        **base, "name": name, "schedule": schedule, "projection": projection,
                        "iterations": ITER, "margin": MARGIN,
                        "vector_0": v[0], "vector_1": v[1], "vector_min": float(v[k_min]),
                        "vector_argmin": k_min, "vector_100": v[-1],
                        "vector_rise_after_min": float(v[-1] - v[k_min]),
                        "vector_slope_last10": float((v[-1] - v[-11]) / 10),
                        "vector_long_iterations": int(len(long_v) - 1),
                        "vector_long_end": float(long_v[-1]),
                        "vector_long_max_after_min": float(long_v[k_min:].max()),
                        "vector_long_argmax_after_min": int(k_min + np.argmax(long_v[k_min:])),
                        "energy_0": en[0], "energy_100": en[-1],
                        "energy_monotone": bool(np.all(np.diff(en) <= 1e-12 * en[0])),
                        "energy_max_increase": float(np.diff(en).max()),
                        "inside_wrong": inc[0], "outside_wrong": inc[1],
                        "frac_in_simplex": float(dmtjax.vertices_in_simplices(after, IN_TOL)
                                                 .mean()),
                        "min_barycentric": float(barycentric64(after).min()),
                        "margin_counts": margin_counts(after),
                        "c_max": float(c.max()), "c_frac_above_0.3": float((c > 0.3).mean()),
                        "volume_after": dmtjax.signed_volume(after),
                        "wall_first_s": wall_first, "wall_warm_s": wall_warm,
                        "long_s": t_long,
                    }
                    if do_probe:
                        rec.update({
                            "max_step_last10": float(st["max_step"][-10:].max()),
                            "max_step_iter1": float(st["max_step"][0]),
                            # min over the last 9 pairs of |x_{k+2}-x_k| / (|step k| +
                            # |step k+1|): 1 monotone, 0 a pure period-2 oscillation
                            "two_step_over_step_last10": float(
                                (st["two_step"][-9:] / (st["max_step"][-10:-1]
                                                        + st["max_step"][-9:])).min()),
                            "reversal_last10_max": float(st["reversal"][-9:].max()),
                            "reversal_max": float(st["reversal"].max()),
                            "reversal_argmax": int(np.argmax(st["reversal"])),
                            "oscillating_vertices_last": int(np.sum(
                                (st["last_two_step"] < 0.1 * st["last_step"])
                                & (st["last_step"] > 1e-6))),
                            "oscillation_amplitude_last": float(np.max(
                                st["last_step"], where=(st["last_two_step"]
                                                        < 0.1 * st["last_step"]),
                                initial=0.0)),
                            "chain_vs_single_call_max_diff": chain_diff,
                            "probe_s": t_probe})
                    summary["balls"].append(rec)
                    hist_out[f"{name}/vector"] = v
                    hist_out[f"{name}/energy"] = en
                    hist_out[f"{name}/vector_long"] = long_v
                    if do_probe:
                        for k in ("max_step", "reversal", "two_step"):
                            hist_out[f"{name}/{k}"] = st[k]
                    if schedule == "jacobi" and projection == "exact":
                        key = f"ball{n}_{tess}"
                        for k, a in polygons(mesh).items():
                            mesh_out[f"{key}_{k}"] = a
                        for tag, xx, cc in (("before", x0, vector_per_vertex(x0, mesh)),
                                            ("after", x, c)):
                            mesh_out[f"{key}_{tag}_x"] = xx.astype(np.float32)
                            mesh_out[f"{key}_{tag}_c"] = cc.astype(np.float32)
                    print(f"  {schedule:12s} {projection:6s} vector {v[0]:.4f} -> min "
                          f"{v[k_min]:.4f} @{k_min} -> {v[-1]:.4f}; wrong {inc}; "
                          f"in {rec['frac_in_simplex']:.3f}; {wall_first:.1f}/{wall_warm:.2f} s;"
                          + (f" step(last10) {rec['max_step_last10']:.2e} "
                             f"2step/step {rec['two_step_over_step_last10']:.3f} "
                             f"osc {rec['oscillating_vertices_last']}" if do_probe else ""))


def run_single_point(summary):
    """One inside voxel among outside ones (thesis 6: the object shrinks)."""
    vol = np.zeros((5, 5, 5))
    vol[2, 2, 2] = 1.0
    t_in = 0.5
    pts = lattice(vol.shape)
    labels = dmtjax.segment(vol.ravel(), t_in)
    out, recs = {}, []
    for tess in TESSELLATIONS:
        mesh = extract(tess, vol, t_in)
        x0 = np.asarray(mesh.positions, np.float64)
        out.update({f"{tess}_{k}": a for k, a in polygons(mesh).items()})
        out[f"{tess}_before_x"] = x0
        for schedule in SCHEDULES:
            for projection in PROJECTIONS:
                if tess == "delaunay" and schedule == "gauss-seidel":
                    continue  # compile time; the structured case runs all four
                r, x, h, wall = relax_timed(mesh, ITER, schedule=schedule,
                                            projection=projection)
                after = r.mesh
                lam = barycentric64(after)
                inside_corner = np.asarray(mesh.labels) == 1
                rec = {
                    "tessellation": tess, "schedule": schedule, "projection": projection,
                    "n_vertices": mesh.n_vertices,
                    "inside_corners_per_simplex": np.bincount(
                        inside_corner.sum(1), minlength=4).tolist(),
                    "margin_counts": margin_counts(after),
                    "lambda_inside_min": float(lam[inside_corner].min()),
                    "lambda_inside_max": float(lam[inside_corner].max()),
                    "lambda_inside_limit": 1 - 3 * MARGIN,
                    "max_dist_to_inside_point": float(np.linalg.norm(x - 2.0, axis=1).max()),
                    "volume_before": dmtjax.signed_volume(mesh),
                    "volume_after": dmtjax.signed_volume(after),
                    "volume_after_fan": dmtjax.signed_volume(after, kind="fan"),
                    "vector_0": h["vector"][0], "vector_100": h["vector"][-1],
                    "inside_wrong": dmtjax.point_inclusion(after, pts, labels)[0],
                    "outside_wrong": dmtjax.point_inclusion(after, pts, labels)[1],
                    "frac_in_simplex": float(dmtjax.vertices_in_simplices(after, IN_TOL)
                                             .mean()),
                    "wall_first_s": wall,
                }
                if schedule == "jacobi" and projection == "exact":
                    # volume and vertex state at every iteration (chained single steps)
                    m, vols, corner_at = mesh, [rec["volume_before"]], [0]
                    for _ in range(ITER):
                        m = dmtjax.relax(m, 1, schedule=schedule, projection=projection,
                                         margin=MARGIN, record=()).mesh
                        vols.append(dmtjax.signed_volume(m))
                        corner_at.append(margin_counts(m)[3])
                    assert np.allclose(np.asarray(m.positions), x, atol=1e-12)
                    out[f"{tess}_volume"] = np.asarray(vols)
                    out[f"{tess}_corner_count"] = np.asarray(corner_at)
                    out[f"{tess}_vector"] = h["vector"]
                    out[f"{tess}_after_x"] = x
                    rec["volume_per_iteration_1_2_5_10"] = [vols[k] for k in (1, 2, 5, 10)]
                    rec["all_at_corner_from_iteration"] = int(
                        np.argmax(np.asarray(corner_at) == mesh.n_vertices))
                recs.append(rec)
                print(f"single point {tess:10s} {schedule:12s} {projection:6s}: "
                      f"{mesh.n_vertices} vertices, margin counts {rec['margin_counts']}, "
                      f"volume {rec['volume_before']:.4g} -> {rec['volume_after']:.3g}")
    summary["single_point"] = recs
    return out


def run_cube(summary):
    """A box of inside voxels: do sharp corners and edges stay where the data has them?"""
    n, a, b = 12, 3, 8                      # inside voxels [3, 8]^3 of a 12^3 volume
    vol = np.zeros((n, n, n))
    vol[a:b + 1, a:b + 1, a:b + 1] = 1.0
    t_in = 0.5
    pts = lattice(vol.shape)
    labels = dmtjax.segment(vol.ravel(), t_in)
    out, recs = {}, []
    names = ("face", "edge", "corner")
    for tess in TESSELLATIONS:
        mesh = extract(tess, vol, t_in)
        # class of a vertex by its simplex's lattice cell: how many axes are in the
        # outer layer of cells (a-1 or b): 1 = face, 2 = edge, 3 = corner of the box
        cell = np.floor(np.asarray(mesh.simplices, np.float64).mean(1)).astype(int)
        cls = ((cell == a - 1) | (cell == b)).sum(1)
        x0 = np.asarray(mesh.positions, np.float64)
        c0 = vector_per_vertex(x0, mesh)
        out.update({f"{tess}_{k}": a for k, a in polygons(mesh).items()})
        out[f"{tess}_before_x"] = x0.astype(np.float32)
        out[f"{tess}_class"] = cls.astype(np.int8)
        out[f"{tess}_before_c"] = c0.astype(np.float32)
        for schedule in ("jacobi",):
            r, x, h, wall = relax_timed(mesh, ITER, schedule=schedule, projection="exact")
            c = vector_per_vertex(x, mesh)
            rec = {"tessellation": tess, "schedule": schedule, "projection": "exact",
                   "n_vertices": mesh.n_vertices, "box": [a, b], "volume_shape": [n] * 3,
                   "vector_0": h["vector"][0], "vector_100": h["vector"][-1],
                   "inside_wrong": dmtjax.point_inclusion(r.mesh, pts, labels)[0],
                   "outside_wrong": dmtjax.point_inclusion(r.mesh, pts, labels)[1],
                   "volume_before": dmtjax.signed_volume(mesh),
                   "volume_after": dmtjax.signed_volume(r.mesh),
                   "wall_first_s": wall}
            # distance from the box centre in the max norm: the inside voxel centres of the
            # box's outer layer are at (b - a) / 2, the outside ones at (b - a) / 2 + 1
            ctr = (a + b) / 2
            ext0, ext = np.abs(x0 - ctr).max(1), np.abs(x - ctr).max(1)
            rec["inside_layer_half_extent"] = (b - a) / 2
            for k, nm in enumerate(names, start=1):
                sel = cls == k
                rec[f"{nm}_half_extent_mean_before"] = float(ext0[sel].mean())
                rec[f"{nm}_half_extent_mean_after"] = float(ext[sel].mean())
                rec[f"{nm}_count"] = int(sel.sum())
                rec[f"{nm}_c_mean_before"] = float(c0[sel].mean())
                rec[f"{nm}_c_mean_after"] = float(c[sel].mean())
                rec[f"{nm}_c_median_after"] = float(np.median(c[sel]))
                rec[f"{nm}_c_max_after"] = float(c[sel].max())
            # per box corner (octant of the cell), the mean after smoothing
            corner = cls == 3
            octant = ((cell[corner] == b).astype(int) * [4, 2, 1]).sum(1)
            rec["corner_c_mean_after_by_octant"] = [
                float(c[corner][octant == o].mean()) for o in range(8)]
            recs.append(rec)
            if schedule == "jacobi":
                out[f"{tess}_after_x"] = x.astype(np.float32)
                out[f"{tess}_after_c"] = c.astype(np.float32)
            print(f"cube {tess:10s} {schedule:12s}: vector {rec['vector_0']:.4f} -> "
                  f"{rec['vector_100']:.4f}; mean c(v) after: face "
                  f"{rec['face_c_mean_after']:.3f} edge {rec['edge_c_mean_after']:.3f} "
                  f"corner {rec['corner_c_mean_after']:.3f}")
    summary["cube"] = recs
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the 8^3 ball only, continued to "
                    "200 iterations (1-2 minutes); into results/quick/ unless --out")
    ap.add_argument("--out", type=pathlib.Path, help="results folder (default: "
                    f"{RESULTS.relative_to(HERE.parents[1])})")
    args = ap.parse_args()
    out = args.out or (RESULTS / "quick" if args.quick else RESULTS)
    if args.quick:
        LONG[8] = 200
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "environment": environment(),
        "settings": {"iterations": ITER, "margin": MARGIN, "in_simplex_tol": IN_TOL,
                     "at_margin_tol": AT_TOL, "long_iterations": LONG, "radius": 0.4,
                     "quick": args.quick},
        "balls": [],
    }
    hist, meshes = {}, {}
    run_balls(summary, hist, meshes, sizes=(8,) if args.quick else (8, 32))
    single = run_single_point(summary)
    cube = run_cube(summary)
    summary["total_s"] = time.perf_counter() - t_start

    def plain(o):
        if isinstance(o, dict):
            return {str(k): plain(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        if isinstance(o, np.generic):
            return o.item()
        return o

    (out / "summary.json").write_text(json.dumps(plain(summary), indent=1))
    np.savez_compressed(out / "histories.npz", **hist)
    np.savez_compressed(out / "meshes.npz", **meshes)
    np.savez_compressed(out / "single_point.npz", **single)
    np.savez_compressed(out / "cube.npz", **cube)
    print(f"wrote {out} in {summary['total_s']:.0f} s")


if __name__ == "__main__":
    main()
