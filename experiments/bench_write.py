"""Benchmark: the mesh writers (dmtjax.io.write_mesh) beside the meshio calls they replaced,
on the same surface in the same process.

Run: python experiments/bench_write.py [--quick] [--surface cache.npz] [--out DIR]

The surface is the conforming surface of the MNI152 T1 template (nilearn's wheel) with the
unknown band ``t_out=0.74``, ``t_in=0.82`` (voxel coordinates), as ``bench_extract.py``
has it; ``--surface`` keeps it in a file (made on first use) so that reruns skip the
extraction. For each format it times, one after the other on the same arrays:

- ``old``: what ``write_mesh`` did before: the per-point data built and the whole mesh
  written through meshio (float64 points, meshio's binary PLY, STL, VTK 5.1 and VTU
  (zlib), its text OBJ);
- ``new``: the plain mesh as ``write_mesh`` writes it by default (float32 points);
- ``new+attributes``: ``attributes=True`` (float64 points and the per-point data), where
  the format holds them;

each a write to a file under ``--out`` (the surface itself is built before and not
timed), then the file's size and ``meshio.read`` of it, checked against the surface.
Times are wall seconds of one run each (the writes are seconds long; the page cache
takes them, nothing is synced). ``--quick``: the first eighth of the triangles (all the
points).

It prints each write with its ratio to ``old`` on the same format, and writes them with the
date, commit, machine and load to ``experiments/results/bench_write.json`` and the docs'
generated table ``docs/benchmarks/bench_write.md``.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from _common import provenance, write_results

FORMATS = (".ply", ".stl", ".vtk", ".vtu", ".obj")


def brain_surface(cache):
    if cache and Path(cache).exists():
        with np.load(cache) as f:
            return {k: f[k] for k in f.files}
    from nilearn.datasets import load_mni152_template

    import dmtjax

    vol = np.asarray(load_mni152_template().get_fdata(dtype=np.float32))
    mesh = dmtjax.extract_volume(vol, t_in=0.82, t_out=0.74)
    pts, tri = mesh.surface()
    s = {"pts": pts, "tri": tri, "n": np.int64(mesh.n_vertices),
         "sid": np.asarray(mesh.simplex_ids),
         "centroid": np.asarray(mesh.simplices, np.float64).mean(axis=1)}
    if cache:
        np.savez(cache, **s)
    return s


def old_write(path, s):
    """write_mesh before: the data for .ply .vtk .vtu, then meshio.write."""
    import meshio

    from dmtjax import io

    pts, cells = s["pts"], s["tri"]
    suffix = Path(path).suffix
    data = io._point_data(pts, int(s["n"]), s["centroid"], s["sid"])
    if suffix == ".ply":
        cells = cells.astype(np.int32)
        disp = data.pop("displacement")
        data = {"vertex": data["vertex"].astype(np.int32),
                "simplex_id": data["simplex_id"].astype(np.int32),
                **{f"displacement_{c}": disp[:, i] for i, c in enumerate("xyz")}}
    elif suffix not in (".vtk", ".vtu"):
        data = {}
    m = meshio.Mesh(pts, [("triangle", cells)], point_data=data)
    meshio.write(path, m, **({"binary": True} if suffix == ".stl" else {}))


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--surface", help="cache of the surface (.npz)")
    ap.add_argument("--out", default="/tmp", help="folder for the files")
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    import warnings

    import meshio

    from dmtjax import io

    warnings.simplefilter("ignore")  # meshio's int64 -> int32 notes
    s = brain_surface(a.surface)
    if a.quick:
        s["tri"] = s["tri"][:len(s["tri"]) // 8]
    pts, tri = s["pts"], s["tri"]
    print(f"surface: {len(pts)} points, {len(tri)} triangles", flush=True)
    for suffix in (".obj", ".stl"):  # the compiled writers, compiled (or loaded) untimed
        io._write_cells(Path(a.out) / f"warm{suffix}", suffix, pts[:3], np.array([[0, 1, 2]]))
        os.remove(Path(a.out) / f"warm{suffix}")
    rows = []
    for suffix in a.formats.split(","):
        runs = [("old", lambda p: old_write(p, s))]
        runs.append(("new", lambda p: io._write_cells(p, suffix, pts, tri)))
        if suffix in (".ply", ".vtk", ".vtu"):
            runs.append(("new+attributes", lambda p: io._write_cells(
                p, suffix, pts, tri, io._point_data(pts, int(s["n"]), s["centroid"],
                                                    s["sid"]))))
        for name, write in runs:
            path = Path(a.out) / f"bench_write_{name.replace('+', '_')}{suffix}"
            if suffix == ".obj" and name == "old" and os.environ.get("SKIP_OLD_OBJ"):
                continue
            t_write, _ = timed(lambda: write(path))
            size = path.stat().st_size
            t_read, m = timed(lambda: meshio.read(path))
            got = m.points.astype(np.float32 if name == "new" else np.float64)
            same = (len(m.cells[0].data) == len(tri)
                    and (suffix == ".stl" or (np.array_equal(m.cells[0].data, tri)
                         and np.allclose(got, pts, rtol=0, atol=1e-4))))
            os.remove(path)
            row = {"format": suffix, "writer": name, "write_s": t_write, "MB": size / 1e6,
                   "meshio_read_s": t_read, "same_mesh": bool(same)}
            old = next((r for r in rows if r["format"] == suffix and r["writer"] == "old"),
                       None)
            if old is not None:
                row["old_over_this"] = old["write_s"] / t_write
            rows.append(row)
            print(json.dumps({k: round(v, 2) if isinstance(v, float) else v
                              for k, v in row.items()}), flush=True)
    results = {"provenance": provenance(), "quick": a.quick, "points": len(pts),
               "triangles": len(tri), "rows": rows}
    write_results("bench_write", results, table(results))
    return rows


def table(results) -> str:
    """The docs' table of the latest run: each writer's seconds, size and meshio's read."""
    lines = [f"The conforming surface of the MNI152 template's white-matter band, "
             f"{results['points']} points and {results['triangles']} triangles"
             + (" (`--quick`: the first eighth of the triangles)" if results["quick"] else "")
             + "; one write each, into the page cache. `old`: the meshio calls `write_mesh` "
             "made before; `new`: the default (float32 points); `new+attributes`: "
             "`attributes=True`.\n",
             "| format | writer | write | old / this | size | meshio.read | same mesh |",
             "|---" * 7 + "|"]
    for r in results["rows"]:
        ratio = f"{r['old_over_this']:.1f}x" if "old_over_this" in r else ""
        lines.append(f"| {r['format']} | {r['writer']} | {r['write_s']:.2f} s | {ratio} "
                     f"| {r['MB']:.1f} MB | {r['meshio_read_s']:.2f} s "
                     f"| {'yes' if r['same_mesh'] else 'no'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main() and 0)
