"""Benchmark: extract_volume beside skimage's marching_cubes on the same volumes, extract
beside scipy's Delaunay.

Run: python experiments/bench_extract.py [--quick] [--big]

Volumes: balls (64^3 to 256^3; ``--big`` adds 512^3, with and without an unknown band), the
MNI152 T1 template inside nilearn's wheel (white matter) and the first volume of nibabel's
EPI example, both loaded in float32 as ``get_fdata(dtype=np.float32)`` gives them (the
mesh is float32 too; marching_cubes gets the same arrays). Each case runs in its own
process, which times extract_volume and marching_cubes on the same volume (least of a few
runs, the two interleaved) and measures extract_volume's peak memory: the process' peak
resident size during one extraction (Linux' VmHWM, reset just before it) less its size
before it (NumPy's and numba's buffers alike), per input voxel and per dual vertex.
Ratios are extract / marching cubes within that process, so both see the same load.

Thresholds. The template is scaled to [0, 1]; its grey- and white-matter peaks lie near
0.65 and 0.86 and the valley between them near 0.78, so white matter is ``t_in=0.78``
alone, or the band ``t_out=0.74``, ``t_in=0.82`` (324k unknown voxels). The EPI brain is
400-1100 over a background near 0: ``t_in=250`` alone, or ``t_out=200``, ``t_in=300``.
marching_cubes runs at the single threshold, or the band's middle.

It prints the seconds and the ratios, and writes them with the date, commit, machine and
load to ``experiments/results/bench_extract.json`` and the docs' generated table
``docs/benchmarks/bench_extract.md`` (the cases run are listed in it).
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
from _common import provenance, status, write_results


def ball(n):
    g = np.indices((n, n, n), dtype=np.float32)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


def volume(name):
    if name.startswith("ball"):
        return ball(int(name[4:]))
    if name == "mni152":
        from nilearn.datasets import load_mni152_template

        return np.asarray(load_mni152_template().get_fdata(dtype=np.float32))
    import nibabel
    from nibabel.testing import data_path

    img = nibabel.load(os.path.join(data_path, "example4d.nii.gz"))
    return img.get_fdata(dtype=np.float32)[..., 0]


# name: (volume, t_in, t_out, repeats)
CASES = {
    "ball64": ("ball64", 0.0, None, 5),
    "ball128": ("ball128", 0.0, None, 5),
    "ball256": ("ball256", 0.0, None, 3),
    "ball512": ("ball512", 0.0, None, 1),
    "ball512 band": ("ball512", 0.001, -0.001, 1),
    "MNI152 WM": ("mni152", 0.78, None, 5),
    "MNI152 WM band": ("mni152", 0.82, 0.74, 3),
    "EPI": ("epi", 250.0, None, 5),
    "EPI band": ("epi", 300.0, 200.0, 5),
}


def run_case(name):
    """One case, in this process: a JSON line with the times, counts and memory."""
    from skimage.measure import marching_cubes

    import dmtjax

    vol_name, t_in, t_out, repeat = CASES[name]
    vol = volume(vol_name)
    dmtjax.extract_volume(ball(8), t_in=0.0)  # loads numba's compiled kernels
    dmtjax.extract_volume(ball(8), t_in=0.1, t_out=-0.1)  # and the unknown band's
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets the peak (VmHWM) to the present size
    before = status("VmRSS")
    t = time.perf_counter()
    mesh = dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out)
    times = [time.perf_counter() - t]
    peak = status("VmHWM") - before
    n_vertices = mesh.n_vertices
    del mesh
    level = t_in if t_out is None else (t_in + t_out) / 2
    mc = []
    for i in range(repeat):  # interleaved, so that both see the same load
        t = time.perf_counter()
        marching_cubes(vol, level)
        mc.append(time.perf_counter() - t)
        if i < repeat - 1:
            t = time.perf_counter()
            dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out)
            times.append(time.perf_counter() - t)
    labels = dmtjax.segment(vol, t_in, t_out)
    print(json.dumps({"case": name, "shape": vol.shape, "dtype": str(vol.dtype),
                      "unknown": int((labels < 0).sum()), "vertices": n_vertices,
                      "extract_s": min(times), "mc_s": min(mc), "peak_bytes": peak,
                      "voxels": int(vol.size)}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small balls and the EPI only")
    ap.add_argument("--big", action="store_true", help="add the 512^3 ball, with and "
                    "without a band (~10 GiB peak, minutes)")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        return run_case(args.case)
    names = ["ball64", "ball128", "EPI", "EPI band"] if args.quick else \
        ["ball64", "ball128", "ball256", "MNI152 WM", "MNI152 WM band", "EPI", "EPI band"]
    if args.big:
        names += ["ball512", "ball512 band"]
    results = {"provenance": provenance(), "quick": args.quick, "big": args.big,
               "volumes": [], "points": []}
    print(f"{'case':>15} {'shape':>15} {'unknown':>8} {'dual verts':>10} {'extract s':>9} "
          f"{'mc s':>6} {'ratio':>6} {'peak MiB':>8} {'B/voxel':>7} {'B/vertex':>8}")
    for name in names:
        out = subprocess.run([sys.executable, __file__, "--case", name], check=True,
                             capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        results["volumes"].append(r)
        shape = "x".join(map(str, r["shape"]))
        print(f"{name:>15} {shape:>15} {r['unknown']:>8} {r['vertices']:>10} "
              f"{r['extract_s']:>9.2f} {r['mc_s']:>6.2f} {r['extract_s'] / r['mc_s']:>6.2f} "
              f"{r['peak_bytes'] / 2**20:>8.0f} {r['peak_bytes'] / r['voxels']:>7.1f} "
              f"{r['peak_bytes'] / max(r['vertices'], 1):>8.0f}", flush=True)

    from scipy.spatial import Delaunay

    import dmtjax

    counts = [10**4, 10**5] if args.quick else [10**4, 10**5, 10**6]
    print(f"\n{'points':>8} {'dual verts':>10} {'extract s':>10} {'Delaunay s':>10} {'ratio':>6}")
    dmtjax.extract(np.random.default_rng(1).random((100, 3)), np.zeros(100) - 0.5 +
                   np.arange(100) % 2, t_in=0.0)  # compiles (or loads) its kernels, untimed
    rng = np.random.default_rng(0)
    for n in counts:
        pts = rng.random((n, 3))
        dens = 0.35 - np.linalg.norm(pts - 0.5, axis=1)
        t = time.perf_counter()
        mesh = dmtjax.extract(pts, dens, t_in=0.0)
        t_dmt = time.perf_counter() - t
        t = time.perf_counter()
        Delaunay(pts)
        t_del = time.perf_counter() - t
        print(f"{n:>8} {mesh.n_vertices:>10} {t_dmt:>10.3f} {t_del:>10.3f} {t_dmt / t_del:>6.2f}")
        results["points"].append({"points": n, "vertices": mesh.n_vertices,
                                  "extract_s": t_dmt, "delaunay_s": t_del})
    write_results("bench_extract", results, table(results))


def table(results) -> str:
    """The docs' tables of the latest run: extract_volume against marching cubes (with its
    peak memory), extract against Delaunay."""
    mib = 2.0 ** 20
    rows = ["`extract_volume` beside skimage's `marching_cubes` on the same volume, in the "
            "same process (the least of a few interleaved runs), and the extraction's peak "
            "memory above the process' size before it"
            + (" (`--quick`)" if results["quick"] else "") + ".\n",
            "| case | shape | unknown voxels | dual vertices | extract_volume | "
            "marching_cubes | ratio | peak | per voxel | per dual vertex |",
            "|---" * 10 + "|"]
    for r in results["volumes"]:
        rows.append(f"| {r['case']} | {'×'.join(map(str, r['shape']))} | {r['unknown']} "
                    f"| {r['vertices']} | {r['extract_s']:.2f} s | {r['mc_s']:.2f} s "
                    f"| {r['extract_s'] / r['mc_s']:.2f}x | {r['peak_bytes'] / mib:.0f} MiB "
                    f"| {r['peak_bytes'] / r['voxels']:.1f} B "
                    f"| {r['peak_bytes'] / max(r['vertices'], 1):.0f} B |")
    rows += ["", "`extract` on random points (a ball's density) beside scipy's `Delaunay` of "
             "the same points, one run each (after an untimed first call on a few points).\n",
             "| points | dual vertices | extract | Delaunay | ratio |", "|---" * 5 + "|"]
    for r in results["points"]:
        rows.append(f"| {r['points']} | {r['vertices']} | {r['extract_s']:.3f} s "
                    f"| {r['delaunay_s']:.3f} s | {r['extract_s'] / r['delaunay_s']:.2f}x |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    main()
