"""Post-hoc (unconstrained) smoothing against dmtjax's constrained smoothing: wrong-side points.

Run from the repository root:  python experiments/posthoc_vs_constrained/run.py [--quick]
Writes raw results only (no figures) into experiments/posthoc_vs_constrained/results/:

- summary.json  environment, settings, per case the mesh sizes and the counter's checks,
                and per (case, method) the lists, one value per iteration count, of
                inside_wrong, outside_wrong, volume and (constrained methods) the fan
                surface's counts
- sections.npz  for the figure: a central slice of each case, the labels on it and the
                surfaces' cross-sections after the most iterations

Methods. Unconstrained: trimesh.smoothing.filter_laplacian (lamb 0.5, explicit; without and
with trimesh's volume constraint) and filter_taubin (lamb 0.5, nu 0.52), applied to (a) the
marching-cubes mesh of the same volume (skimage.measure.marching_cubes at the iso-level) and
(b) the DMT mesh as a plain triangle mesh (mesh.surface(kind="fan")). Constrained:
dmtjax.relax (Jacobi, the thesis) and dmtjax.optimize(energy, FISTA) with max_steps = the
iteration count, counted with dmtjax.point_inclusion (conforming surface).

Counting for an arbitrary closed triangle mesh: `winding`, below, a signed ray-crossing
count (the winding number along a ray, exact for a closed mesh) after a fixed random
rotation, accelerated by a 2D grid; checked against dmtjax.inside_surface on the DMT fan
surface and repeated with a second rotation (the disagreements are recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import nibabel  # noqa: E402
import numpy as np  # noqa: E402
import skimage.measure  # noqa: E402
import trimesh  # noqa: E402
import trimesh.smoothing  # noqa: E402

import dmtjax  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from _common import environment  # noqa: E402  (experiments/_common.py)

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"

COUNTS = (0, 1, 2, 5, 10, 20, 50, 100)
COUNTS_QUICK = (0, 1, 5, 20)
LAMB, NU = 0.5, 0.52             # Taubin: 1/lamb - 1/nu = 0.077, in trimesh's (0, 0.1)
EPI_T_IN, EPI_T_OUT = 300.0, 200.0


# ------------------------------------------------------------------------------------------
# data


def ball(n):
    g = np.indices((n, n, n)).astype(float)
    return 1 - np.linalg.norm(g - (n - 1) / 2, axis=0) / (0.4 * n)


def cube(n):
    """Box of half-width round(0.3 n) + 0.25 (as in compare_energies): faces a quarter
    spacing off the planes midway between lattice planes."""
    a = round(0.3 * n) + 0.25
    q = np.abs(np.indices((n, n, n)).astype(float) - (n - 1) / 2) - a
    sdf = np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(axis=0), 0)
    return -sdf / a


def epi():
    path = pathlib.Path(nibabel.__file__).parent / "tests" / "data" / "example4d.nii.gz"
    img = nibabel.load(path)
    return (np.asarray(img.dataobj[..., 0], np.float64),
            tuple(float(z) for z in img.header.get_zooms()[:3]))


def cases(quick):
    """(name, volume, spacing, t_in, t_out, iso-level for marching cubes)."""
    n = 16 if quick else 40
    out = [(f"ball{n}", ball(n), (1.0, 1.0, 1.0), 0.0, None, 0.0),
           (f"cube{n}", cube(n), (1.0, 1.0, 1.0), 0.0, None, 0.0)]
    if not quick:
        vol, spacing = epi()
        out.append(("epi", vol, spacing, EPI_T_IN, EPI_T_OUT, (EPI_T_IN + EPI_T_OUT) / 2))
    return out


# ------------------------------------------------------------------------------------------
# inside/outside for any closed triangle mesh


def rotation(seed):
    return np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))[0]


def winding(vertices, faces, points, seed=11, chunk=4_000_000):
    """Winding number of the closed, outward-oriented mesh about each point, counted as the
    signed crossings of the ray q + t e_x (t > 0) in a randomly rotated frame: +1 where the
    ray leaves through a face (normal along +x), -1 where it enters. Rays through an edge or
    a vertex are possible only on a set of measure zero after the rotation."""
    r = rotation(seed)
    v = np.asarray(vertices, np.float64) @ r.T
    q = np.asarray(points, np.float64) @ r.T
    tri = v[np.asarray(faces)]                          # (t, 3, 3)
    lo, hi = tri[:, :, 1:].min(axis=1), tri[:, :, 1:].max(axis=1)
    h = 2 * float(np.median(hi - lo))
    origin = np.minimum(lo.min(axis=0), q[:, 1:].min(axis=0))
    c0 = np.floor((lo - origin) / h).astype(np.int64)
    c1 = np.floor((hi - origin) / h).astype(np.int64)
    qc = np.floor((q[:, 1:] - origin) / h).astype(np.int64)
    width = int(max(c1[:, 1].max(), qc[:, 1].max())) + 1
    span = c1 - c0 + 1
    count = span[:, 0] * span[:, 1]
    tid = np.repeat(np.arange(len(tri)), count)
    k = np.arange(len(tid)) - np.repeat(np.cumsum(count) - count, count)
    sy = span[tid, 1]
    cell = (c0[tid, 0] + k // sy) * width + c0[tid, 1] + k % sy
    order = np.argsort(cell, kind="stable")
    cell, tid = cell[order], tid[order]
    qcell = qc[:, 0] * width + qc[:, 1]
    start = np.searchsorted(cell, qcell, side="left")
    num = np.searchsorted(cell, qcell, side="right") - start
    qi = np.repeat(np.arange(len(q)), num)
    ti = tid[np.repeat(start, num) + np.arange(num.sum()) - np.repeat(np.cumsum(num) - num, num)]
    total = np.zeros(len(q), np.int64)
    for s in range(0, len(qi), chunk):
        a, t = qi[s:s + chunk], ti[s:s + chunk]
        p = tri[t]
        yz, y = p[:, :, 1:], q[a, 1:]

        def orient(i, j):
            e, w = yz[:, j] - yz[:, i], y - yz[:, i]
            return e[:, 0] * w[:, 1] - e[:, 1] * w[:, 0]

        o0, o1, o2 = orient(0, 1), orient(1, 2), orient(2, 0)
        hit = ((o0 > 0) & (o1 > 0) & (o2 > 0)) | ((o0 < 0) & (o1 < 0) & (o2 < 0))
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        nx = np.where(n[:, 0] != 0, n[:, 0], 1.0)
        xc = p[:, 0, 0] - (n[:, 1] * (q[a, 1] - p[:, 0, 1]) + n[:, 2] * (q[a, 2] - p[:, 0, 2])) / nx
        hit &= (n[:, 0] != 0) & (xc > q[a, 0])
        total += np.bincount(a[hit], weights=np.sign(n[hit, 0]), minlength=len(q)).astype(np.int64)
    return total


def generalized_winding(vertices, faces, points, block=16):
    """Generalised winding number (sum of signed solid angles / 4 pi; Jacobson et al. 2013),
    the independent check of `winding` on a sample of points."""
    v = np.asarray(vertices, np.float64)
    a0, b0, c0 = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    out = np.empty(len(points))
    for s in range(0, len(points), block):
        p = np.asarray(points[s:s + block], np.float64)[:, None]
        a, b, c = a0 - p, b0 - p, c0 - p
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ptk,ptk->pt", a, b) * lc
               + np.einsum("ptk,ptk->pt", b, c) * la + np.einsum("ptk,ptk->pt", c, a) * lb)
        out[s:s + block] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


def check_sample(vertices, faces, points, labels, rng, n=100):
    """Up to n wrong-side points and n labelled points within 2 lattice spacings of a mesh
    vertex: how many of them `winding` and the generalised winding number disagree on."""
    from scipy.spatial import cKDTree

    w = winding(vertices, faces, points)
    inside = w >= 1
    bad = np.flatnonzero(((labels == 1) & ~inside) | ((labels == 0) & inside))
    dist = cKDTree(vertices).query(points, k=1)[0]
    step = float(np.max(np.abs(points[1] - points[0])))
    near = np.flatnonzero((labels >= 0) & (dist < 2 * step))
    pick = np.concatenate([rng.choice(bad, min(n, len(bad)), replace=False),
                           rng.choice(near, min(n, len(near)), replace=False)])
    g = np.rint(generalized_winding(vertices, faces, points[pick])).astype(np.int64)
    return {"sampled": int(len(pick)), "disagree": int(np.sum(g != w[pick]))}


def wrong(vertices, faces, points, labels):
    """(inside_wrong, outside_wrong, points with a winding number other than 0 or 1)."""
    w = winding(vertices, faces, points)
    inside = w >= 1
    return (int(np.sum((labels == 1) & ~inside)), int(np.sum((labels == 0) & inside)),
            int(np.sum((w != 0) & (w != 1))))


def volume(vertices, faces):
    p = np.asarray(vertices, np.float64)[faces]
    return float(np.einsum("ni,ni->n", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6)


# ------------------------------------------------------------------------------------------
# smoothing


def unconstrained(vertices, faces, method, k):
    """trimesh's filter on a fresh copy, k iterations (Taubin: k half-steps, shrink first)."""
    m = trimesh.Trimesh(vertices=np.array(vertices, np.float64), faces=np.array(faces),
                        process=False)
    if k == 0:
        return m.vertices.view(np.ndarray)
    if method == "laplacian":
        trimesh.smoothing.filter_laplacian(m, lamb=LAMB, iterations=k, volume_constraint=False)
    elif method == "laplacian-volume":
        trimesh.smoothing.filter_laplacian(m, lamb=LAMB, iterations=k, volume_constraint=True)
    elif method == "taubin":
        trimesh.smoothing.filter_taubin(m, lamb=LAMB, nu=NU, iterations=k)
    else:
        raise ValueError(method)
    return m.vertices.view(np.ndarray).copy()


def section_segments(vertices, faces, axis, value):
    """The mesh's cross-section with the plane x[axis] = value, as (s, 2, 2) segments."""
    p = np.asarray(vertices, np.float64)[faces]
    above = p[:, :, axis] >= value
    cut = above.any(axis=1) & ~above.all(axis=1)
    p, above = p[cut], above[cut]
    segs = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, b = p[:, i], p[:, j]
        c = above[:, i] != above[:, j]
        w = (value - a[:, axis]) / np.where(c, b[:, axis] - a[:, axis], 1.0)
        segs.append((a + w[:, None] * (b - a), c))
    pts = np.stack([s[0] for s in segs], 1)
    mask = np.stack([s[1] for s in segs], 1)
    first = np.argsort(~mask, axis=1, kind="stable")[:, :2]
    out = np.take_along_axis(pts, first[..., None], axis=1)
    return np.delete(out, axis, axis=2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (< 1 minute)")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    counts = COUNTS_QUICK if args.quick else COUNTS
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    out, sections = {}, {}
    rng = np.random.default_rng(0)
    for name, vol, spacing, t_in, t_out, level in cases(args.quick):
        t_case = time.perf_counter()
        spacing_a = np.asarray(spacing)
        points = np.indices(vol.shape).reshape(3, -1).T * spacing_a
        labels = dmtjax.segment(vol.ravel(), t_in, t_out)
        dmt = dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out, spacing=spacing)
        fan_x, fan_f = dmt.surface(kind="fan")
        # marching cubes on the volume padded with one layer of its minimum (closed surface)
        padded = np.pad(vol, 1, constant_values=min(float(vol.min()), level - 1))
        mc_v, mc_f, _, _ = skimage.measure.marching_cubes(padded, level=level, spacing=spacing)
        mc_v = mc_v - spacing_a
        if volume(mc_v, mc_f) < 0:
            mc_f = mc_f[:, ::-1]
        mc_mesh = trimesh.Trimesh(mc_v, mc_f, process=False)
        # checks of the counter, on the labelled points (unknown points are not counted,
        # and the DMT surface may pass through them)
        known = labels >= 0
        w_fan = winding(fan_x, fan_f, points[known])
        dmt_fan_inside = dmtjax.inside_surface(dmt, points[known], kind="fan")
        w_fan2 = winding(fan_x, fan_f, points[known], seed=12)
        w_mc = winding(mc_v, mc_f, points[known])
        w_mc2 = winding(mc_v, mc_f, points[known], seed=12)
        info = {"shape": list(vol.shape), "spacing": list(spacing), "t_in": t_in, "t_out": t_out,
                "mc_level": level, "labelled_inside": int((labels == 1).sum()),
                "labelled_outside": int((labels == 0).sum()),
                "dmt_vertices": dmt.n_vertices, "dmt_fan_triangles": len(fan_f),
                "mc_vertices": len(mc_v), "mc_triangles": len(mc_f),
                "mc_watertight": bool(mc_mesh.is_watertight),
                "fan_watertight": bool(trimesh.Trimesh(fan_x, fan_f, process=False).is_watertight),
                "check_counter_vs_dmtjax_fan": int(np.sum((w_fan >= 1) != dmt_fan_inside)),
                "check_rotation_fan": int(np.sum(w_fan != w_fan2)),
                "check_rotation_mc": int(np.sum(w_mc != w_mc2)), "methods": {}}
        print(f"{name}: DMT {dmt.n_vertices} vertices, MC {len(mc_v)} vertices; counter vs "
              f"dmtjax {info['check_counter_vs_dmtjax_fan']}, rotations "
              f"{info['check_rotation_fan']}/{info['check_rotation_mc']}", flush=True)
        axis = 2
        index = vol.shape[axis] // 2
        value = index * spacing[axis]
        sections[f"{name}/slice"] = np.take(vol, index, axis=axis)
        sections[f"{name}/labels"] = np.take(labels.reshape(vol.shape), index, axis=axis)
        sections[f"{name}/spacing"] = spacing_a
        last = counts[-1]
        for base, (bv, bf) in (("mc", (mc_v, mc_f)), ("dmt-fan", (fan_x, fan_f))):
            for method in ("laplacian", "laplacian-volume", "taubin"):
                t = time.perf_counter()
                rec = {"inside_wrong": [], "outside_wrong": [], "odd_winding": [],
                       "volume": []}
                for k in counts:
                    x = unconstrained(bv, bf, method, k)
                    iw, ow, odd = wrong(x, bf, points, labels)
                    rec["inside_wrong"].append(iw)
                    rec["outside_wrong"].append(ow)
                    rec["odd_winding"].append(odd)
                    rec["volume"].append(volume(x, bf))
                    if k == last:
                        sections[f"{name}/{base}+{method}"] = section_segments(x, bf, axis,
                                                                               value)
                        if method == "laplacian":
                            rec["check_gwn_last"] = check_sample(x, bf, points, labels, rng)
                rec["wall_s"] = time.perf_counter() - t
                info["methods"][f"{base}+{method}"] = rec
                print(f"  {base}+{method}: wrong {_sum(rec)}", flush=True)
        # constrained: relax (chained single iterations: Jacobi relaxation is memoryless)
        t = time.perf_counter()
        rec = {"inside_wrong": [], "outside_wrong": [], "volume": [], "fan_inside_wrong": [],
               "fan_outside_wrong": []}
        m, done = dmt, 0
        for k in counts:
            while done < k:
                m = dmtjax.relax(m, 1, record=()).mesh
                done += 1
            _record_constrained(rec, m, points, labels)
        rec["wall_s"] = time.perf_counter() - t
        sections[f"{name}/dmt+relax"] = dmtjax.plot.section(m, axis, value)
        info["methods"]["dmt+relax"] = rec
        print(f"  dmt+relax: wrong {_sum(rec)}", flush=True)
        t = time.perf_counter()
        rec = {"inside_wrong": [], "outside_wrong": [], "volume": [], "fan_inside_wrong": [],
               "fan_outside_wrong": [], "stop": []}
        for k in counts:
            r = dmtjax.optimize(dmt, "energy", max_steps=k, record=())
            rec["stop"].append(r.stop)
            _record_constrained(rec, r.mesh, points, labels)
        rec["wall_s"] = time.perf_counter() - t
        sections[f"{name}/dmt+energy"] = dmtjax.plot.section(r.mesh, axis, value)
        info["methods"]["dmt+energy"] = rec
        print(f"  dmt+energy: wrong {_sum(rec)}", flush=True)
        info["wall_s"] = time.perf_counter() - t_case
        out[name] = info
    total = time.perf_counter() - t_start
    env = environment("nibabel", "trimesh", "scikit-image")
    summary = {"environment": env, "quick": args.quick, "total_s": total,
               "loadavg_start": load0, "loadavg_end": os.getloadavg(),
               "settings": {"counts": counts, "lamb": LAMB, "nu": NU, "slice_axis": 2,
                            "counter": "signed ray crossings (winding number), own code"},
               "cases": out}
    (RESULTS / "summary.json").write_text(json.dumps(summary, indent=1))
    np.savez_compressed(RESULTS / "sections.npz", **sections)
    print(f"total {total:.0f} s; wrote {RESULTS.relative_to(HERE.parents[1])}/")


def _record_constrained(rec, mesh, points, labels):
    iw, ow = dmtjax.point_inclusion(mesh, points, labels)
    fiw, fow = dmtjax.point_inclusion(mesh, points, labels, kind="fan")
    rec["inside_wrong"].append(iw)
    rec["outside_wrong"].append(ow)
    rec["fan_inside_wrong"].append(fiw)
    rec["fan_outside_wrong"].append(fow)
    rec["volume"].append(dmtjax.signed_volume(mesh))


def _sum(rec):
    return [a + b for a, b in zip(rec["inside_wrong"], rec["outside_wrong"])]


if __name__ == "__main__":
    main()
