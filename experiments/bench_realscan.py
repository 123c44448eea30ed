"""Benchmark: real scans end to end through the public API, beside VTK in the same run.

Run: python experiments/bench_realscan.py [--quick] [--part scans|compare|all]    (needs
the bench and experiments extras: vtk, nilearn, nibabel)

On the MNI152 T1 template that nilearn ships (white matter, a single threshold) and on one
volume of nibabel's EPI example, loaded as a researcher would (float32, as
``img.get_fdata(dtype=np.float32)``; spacing from the header), it times with the defaults:

- ``extract_volume`` + ``relax(mesh, 100)``: the first call on a mesh, preparation (and
  compilation, where there is any) included;
- a second ``relax(mesh, 100)`` on the same mesh (prepared and compiled already; the
  least of three calls, as for every repeated call here);
- ``optimize(mesh, "energy", solver="sor", max_steps=100)``, its history recorded, twice
  (the first call prepares its own tables and compiles);
- VTK's ``vtkSurfaceNets3D`` with 100 smoothing iterations on the same labels (the volume
  thresholded at the same value, conversion to VTK included; the least of three runs);
- the compiled loop alone (100 Jacobi steps on the prepared tables, nothing recorded, as
  ``bench_relax.py`` measures it: on the CPU the compiled pass of ``dmtjax/_smoothing/cpu.py``):
  the second figure, not the user's.

Both libraries are imported before any timing (``import vtk`` took 0.3-0.9 s here, dmtjax's
modules as much; an earlier version counted VTK's import in its first run). The first
calls do include numba loading dmtjax's compiled kernels from its cache.

With the unknown band (the thesis' tri-level segmentation; MNI152 0.74-0.82, EPI
200-300), the whole workflow through the public API and the command line with their
defaults, each phase with the process' peak resident size (``_common.Phase``): the
extraction beside marching cubes at the band's middle, ``relax(mesh, 100)`` (its vertex-
update rate against the single threshold's on the same scan), the CLI's inclusion check
(``point_inclusion`` of every corner of an active simplex), the conforming surface, the
file in each format, and ``dmtjax smooth scan.nii.gz -o wm.ply --t-in .. --t-out ..`` as a
subprocess (wall time and its peak resident size; the least of three fresh processes),
beside VTK's SurfaceNets3D + 100
iterations at the single threshold in the same run.

The compare part (issue 26, item 6; ``--part compare``): ``dmtjax compare`` as a user runs
it, on a 64^3 block of the MNI152 template centred on its white matter with the band
(``_common.mni_block``; ``--quick``: 32^3), ``--solvers relax,fista,pgd,sor --criteria
energy,vector``, its other options at their defaults: wall and CPU time, peak resident size
and each run's seconds, written to ``experiments/results/bench_realscan_compare.json`` and
``docs/benchmarks/bench_realscan_compare.md``.

It prints the seconds and the ratios, and writes them with the date, commit, machine and
load to ``experiments/results/bench_realscan.json`` and the docs' generated table
``docs/benchmarks/bench_realscan.md`` (``--quick``: ``*_quick``).
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np
from _common import MNI_BAND, Phase, mni_block, provenance, write_results
from bench_relax import kernel

import dmtjax
from dmtjax._util.x64 import x64_for


def scans(quick: bool):
    """(name, float32 volume, affine, threshold, unknown band (t_out, t_in))."""
    import nibabel as nib
    from nibabel.testing import data_path
    from nilearn.datasets import load_mni152_template

    mni = load_mni152_template()  # shipped with nilearn: no download
    vol = mni.get_fdata(dtype=np.float32)
    if quick:
        vol = vol[40:120, 50:150, 40:120]
    # White matter is the brightest tissue of this T1 template (intensities in [0, 1]); the
    # valley between the grey- and white-matter peaks is near 0.78 (as bench_extract.py),
    # the band 0.74-0.82 its unknown voxels.
    yield "MNI152 T1, white matter", vol, mni.affine, 0.78, MNI_BAND
    epi = nib.load(os.path.join(data_path, "example4d.nii.gz"))
    # the brain, 400-1100, over a background near 0
    yield ("EPI example, volume 0", epi.dataobj[..., 0].astype(np.float32), epi.affine,
           250.0, (200.0, 300.0))


def vtk_surface_nets(vol, spacing, t_in, iterations=100):
    """Seconds for VTK's SurfaceNets3D with ``iterations`` smoothing steps (the least of
    three runs; VTK compiles nothing, so each run is a first run), and its vertex count."""
    return min(_vtk_run(vol, spacing, t_in, iterations) for _ in range(3))


def _vtk_run(vol, spacing, t_in, iterations):
    import vtk  # imported before any timing (main)
    from vtk.util.numpy_support import numpy_to_vtk

    t = time.perf_counter()
    img = vtk.vtkImageData()
    img.SetDimensions(*vol.shape)
    img.SetSpacing(*spacing)
    labels = (vol >= t_in).astype(np.uint8).ravel(order="F")  # VTK: x varies fastest
    img.GetPointData().SetScalars(numpy_to_vtk(labels, deep=True))
    nets = vtk.vtkSurfaceNets3D()
    nets.SetInputData(img)
    nets.SetValue(0, 1)
    nets.SetNumberOfIterations(iterations)
    nets.Update()
    return time.perf_counter() - t, nets.GetOutput().GetNumberOfPoints()


def timed(fn, repeat=1):
    """Seconds of ``fn()`` (the least of ``repeat`` calls: this machine is shared) and its
    result."""
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(getattr(out, "mesh", out))
        best = min(best, time.perf_counter() - t)
    return best, out


def single_case(vol, spacing, t_in, t_vtk, n_vtk) -> dict:
    """The single threshold: extract + relax, a second relax, SOR, the compiled loop."""
    t_ext, mesh = timed(lambda: dmtjax.extract_volume(vol, t_in=t_in, spacing=spacing))
    t_rel1, res = timed(lambda: dmtjax.relax(mesh, 100))
    t_rel2, _ = timed(lambda: dmtjax.relax(mesh, 100), repeat=3)

    def sor_run():
        return dmtjax.optimize(mesh, "energy", solver="sor", max_steps=100)

    t_sor1, sor = timed(sor_run)  # first call: its own tables and compilation
    t_sor, sor = timed(sor_run, repeat=3)
    with x64_for(mesh.positions):  # the loop in the dtype relax computed in
        run = kernel(mesh, 100)
        x = jax.numpy.asarray(mesh.positions)
        jax.block_until_ready(run(x))
        t_kernel, _ = timed(lambda: run(x), repeat=3)
    print(f"  single threshold: {mesh.n_vertices} DMT vertices "
          f"({mesh.n_vertices / n_vtk:.1f}x VTK's {n_vtk}), {res.mesh.positions.dtype}")
    print(f"  VTK SurfaceNets3D + 100 iterations      {t_vtk:8.2f} s")
    print(f"  extract_volume + relax(mesh, 100)       {t_ext + t_rel1:8.2f} s "
          f"({t_ext:.2f} + {t_rel1:.2f})   {(t_ext + t_rel1) / t_vtk:5.1f}x VTK")
    print(f"  extract_volume + second relax           {t_ext + t_rel2:8.2f} s "
          f"({t_ext:.2f} + {t_rel2:.2f})   {(t_ext + t_rel2) / t_vtk:5.1f}x VTK")
    print(f"  second relax(mesh, 100) / compiled loop {t_rel2:8.2f} s / {t_kernel:.2f} s:"
          f" {t_kernel / t_rel2:.0%} of the loop's rate")
    print(f"  optimize(sor, 100 steps) / relax, first {t_sor1:8.2f} s / {t_rel1:.2f} s: "
          f"{t_sor1 / t_rel1:.2f}x")
    print(f"  optimize(sor, 100 steps) / relax, again {t_sor:8.2f} s / {t_rel2:.2f} s: "
          f"{t_sor / t_rel2:.2f}x ({sor.steps} steps, {len(sor.history['step'])} records)",
          flush=True)
    return {"vertices": mesh.n_vertices, "extract_s": t_ext, "relax_first_s": t_rel1,
            "relax_s": t_rel2, "sor_first_s": t_sor1, "sor_s": t_sor, "kernel_s": t_kernel,
            "rate": 100 * mesh.n_vertices / t_rel2}


FORMATS = (".ply", ".vtu", ".stl", ".obj", ".vtk")


def run_cli(argv, folder) -> dict:
    """``dmtjax <argv>`` as a user runs it: the console script's main in a process of its
    own. Its wall time, its CPU time (user + system, from the children's rusage: on a
    loaded machine the figure that does not depend on the other load), its peak resident
    size (VmHWM, written by the process itself: that of its own memory map since exec; the
    rusage of a forked child would count the parent's pages it shared at the fork) and its
    stdout."""
    import resource

    peak_file = os.path.join(folder, "peak")
    script = ("import atexit, sys; from dmtjax.cli import main; atexit.register(lambda: "
              "open(sys.argv[1], 'w').write(next(x for x in open('/proc/self/status') "
              "if x.startswith('VmHWM:')).split()[1])); sys.exit(main(sys.argv[2:]))")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", script, peak_file, *argv],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"dmtjax {argv[0]} failed: {proc.stderr}")
    with open(peak_file) as f:
        peak = int(f.read()) * 1024
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "peak": peak, "stdout": proc.stdout}


def band_case(vol, affine, band, single, t_vtk, folder) -> dict:
    """The unknown band through the whole workflow, each phase with the process' peak
    resident size: extract (beside marching cubes at the band's middle), relax(100) first
    and second (its vertex-update rate against the single threshold's), the CLI's check
    (every corner of an active simplex), the conforming surface, each file format, and
    ``dmtjax smooth`` as a user runs it (a subprocess, its defaults, check on)."""
    import nibabel as nib
    from skimage.measure import marching_cubes

    from dmtjax import corner_points  # the points the CLI checks

    t_out, t_in = band
    r = {}

    def phase(key, fn, repeat=1):
        best = np.inf
        for _ in range(repeat):
            with Phase() as p:
                out = fn()
                jax.block_until_ready(getattr(out, "mesh", out))
            best = min(best, p.seconds)
        r[key + "_s"], r[key + "_peak"] = best, p.peak
        return out

    t_mc = min(timed(lambda: marching_cubes(vol, (t_in + t_out) / 2))[0] for _ in range(3))
    mesh = phase("extract", lambda: dmtjax.extract_volume(vol, t_in=t_in, t_out=t_out,
                                                          affine=affine), repeat=3)
    phase("relax_first", lambda: dmtjax.relax(mesh, 100))
    smooth = phase("relax", lambda: dmtjax.relax(mesh, 100), repeat=3).mesh
    points, labels = corner_points(smooth)
    wrong = phase("check", lambda: dmtjax.point_inclusion(smooth, points, labels))
    pts, _ = phase("surface", lambda: smooth.surface())
    sizes = {}
    for ext in FORMATS:
        path = os.path.join(folder, "band" + ext)
        phase("write" + ext, lambda: smooth.write(path))  # noqa: B023 (called at once)
        sizes[ext] = os.path.getsize(path)
        os.remove(path)
    scan = os.path.join(folder, "scan.nii.gz")
    nib.save(nib.Nifti1Image(vol, affine), scan)
    # The least of three fresh processes, as VTK's figure (each pays the imports and
    # numba's loading of the kernels: every run is a first run).
    cli = min((run_cli(["smooth", scan, "-o", os.path.join(folder, "wm.ply"), "--t-in",
                        str(t_in), "--t-out", str(t_out)], folder) for _ in range(3)),
              key=lambda c: c["wall_s"])
    r["cli_smooth_s"], r["cli_smooth_peak"] = cli["wall_s"], cli["peak"]
    r.update(vertices=mesh.n_vertices, unknown=int((dmtjax.segment(vol, t_in, t_out) < 0)
                                                     .sum()),
             mc_s=t_mc, rate=100 * mesh.n_vertices / r["relax_s"], check_points=len(points),
             check_wrong=list(wrong), surface_points=len(pts), sizes=sizes)
    print(f"  band {t_out}-{t_in}: {r['unknown']} unknown voxels, {mesh.n_vertices} DMT "
          f"vertices; peak resident size in brackets")
    mib = 2.0 ** 20

    def line(what, key, ratio=""):
        print(f"  {what:<42} {r[key + '_s']:8.2f} s  [{r[key + '_peak'] / mib:6.0f} MiB]"
              f"  {ratio}")

    line("extract_volume", "extract", f"{r['extract_s'] / t_mc:.1f}x marching cubes")
    line("relax(mesh, 100), first", "relax_first")
    line("relax(mesh, 100), again", "relax", f"{r['rate'] / single['rate']:.0%} of the single "
         f"threshold's rate ({r['rate']:.3g} / {single['rate']:.3g} updates/s)")
    line(f"point_inclusion, {len(points)} corners", "check", f"wrong {tuple(wrong)}")
    line("mesh.surface()", "surface", f"{len(pts) / mesh.n_vertices:.2f}x the dual vertices")
    for ext in FORMATS:
        line(f"mesh.write('band{ext}')", "write" + ext, f"{sizes[ext] / mib:.0f} MiB")
    line("dmtjax smooth (CLI, defaults)", "cli_smooth",
         f"{r['cli_smooth_s'] / t_vtk:.1f}x VTK")
    return r


#: The compare part (issue 26, item 6): a cube of the MNI152 template (1 mm voxels) centred
#: on its white matter, with the unknown band, and these solvers and criteria; the rest of
#: ``dmtjax compare``'s options at their defaults.
COMPARE_BLOCK = 64
COMPARE_SOLVERS = "relax,fista,pgd,sor"
COMPARE_CRITERIA = "energy,vector"


def compare_case(folder, quick: bool) -> dict:
    """``dmtjax compare`` on a block of the MNI152 template, as a user runs it (a
    subprocess, its defaults but for the solvers and criteria): wall and CPU time, peak
    resident size, each run's seconds (the command's own ``wall_s``)."""
    import json

    import nibabel as nib

    t_out, t_in = MNI_BAND
    n = 32 if quick else COMPARE_BLOCK
    block, affine, lo = mni_block(n)
    scan = os.path.join(folder, "block.nii.gz")
    nib.save(nib.Nifti1Image(block, affine), scan)
    mesh = dmtjax.extract_volume(block, t_in=t_in, t_out=t_out, affine=affine)
    load = os.getloadavg()[0]
    cli = run_cli(["compare", scan, "-o", os.path.join(folder, "compare"), "--t-in",
                   str(t_in), "--t-out", str(t_out), "--solvers", COMPARE_SOLVERS,
                   "--criteria", COMPARE_CRITERIA, "--json"], folder)
    summary = json.loads(cli["stdout"])
    runs = [{k: r.get(k) for k in ("run", "steps", "stop", "backend", "wall_s", "energy",
                                   "vector")} for r in summary["runs"]]
    r = {"block": [n] * 3, "first_voxel": lo.tolist(), "band": [t_out, t_in],
         "vertices": mesh.n_vertices, "unknown": int((dmtjax.segment(block, t_in, t_out) < 0)
                                                     .sum()),
         "solvers": COMPARE_SOLVERS, "criteria": COMPARE_CRITERIA, "load_start": load,
         "load_end": os.getloadavg()[0], "runs": runs,
         **{k: cli[k] for k in ("wall_s", "cpu_s", "peak")}}
    print(f"dmtjax compare on an MNI152 block {n}^3 at voxel {tuple(lo.tolist())}, band "
          f"{t_out}-{t_in}: {mesh.n_vertices} dual vertices; --solvers {COMPARE_SOLVERS} "
          f"--criteria {COMPARE_CRITERIA}")
    print(f"  wall {r['wall_s']:.1f} s, CPU {r['cpu_s']:.1f} s, peak "
          f"{r['peak'] / 2**20:.0f} MiB (load average {load:.2f} -> {r['load_end']:.2f})")
    for run in runs[1:]:
        print(f"  {run['run']:<16} {run['steps']:4d} steps {run['wall_s']:7.2f} s")
    return r


def compare_table(results) -> str:
    """The docs' table of the compare part."""
    c = results["compare"]
    runs = c["runs"][1:]
    lines = [f"`dmtjax compare` on a {'x'.join(map(str, c['block']))} block of the MNI152 T1 "
             f"template (1 mm voxels, from voxel {tuple(c['first_voxel'])}: centred on its "
             f"white matter), the unknown band {c['band'][0]}-{c['band'][1]} "
             f"({c['vertices']} dual vertices, {c['unknown']} unknown voxels), "
             f"`--solvers {c['solvers']} --criteria {c['criteria']}`, its other options at "
             "their defaults (100 steps per run, the check on), as a subprocess. *CPU*: user "
             "+ system seconds of the process (the figure that does not depend on the "
             f"machine's other load: the load average was {c['load_start']:.2f} at the start "
             f"of the command, {c['load_end']:.2f} at its end).", "",
             "| wall (s) | CPU (s) | peak resident size (MiB) | the runs' seconds (the "
             "command's `wall_s`) | the rest: read, extract, checks, figures, imports (s) |",
             "|---|---|---|---|---|",
             f"| {c['wall_s']:.1f} | {c['cpu_s']:.1f} | {c['peak'] / 2**20:.0f} | "
             f"{sum(r['wall_s'] for r in runs):.1f} | "
             f"{c['wall_s'] - sum(r['wall_s'] for r in runs):.1f} |", "",
             "| run | steps | stop | backend | seconds | energy | vector |",
             "|---|---|---|---|---|---|---|"]
    for r in c["runs"]:
        lines.append(f"| {r['run']} | {r['steps']} | {r['stop'] or '-'} | "
                     f"{r['backend'] or '-'} | "
                     f"{'-' if r['wall_s'] is None else format(r['wall_s'], '.2f')} | "
                     f"{r['energy']:.6g} | {r['vector']:.6g} |")
    return "\n".join(lines) + "\n"


def table(results) -> str:
    """The docs' table of the latest run."""
    rows = ["| | " + " | ".join(results["scans"]) + " |",
            "|---|" + "---|" * len(results["scans"])]

    def row(what, fmt):
        rows.append(f"| {what} | " + " | ".join(fmt(s) for s in results["scans"].values())
                    + " |")

    mib = 2.0 ** 20
    row("VTK SurfaceNets3D + 100 iterations", lambda s: f"{s['vtk_s']:.2f} s")
    row("single threshold: extract + relax(100), first / second, vs VTK",
        lambda s: f"{(s['single']['extract_s'] + s['single']['relax_first_s']) / s['vtk_s']:.1f}x"
        f" / {(s['single']['extract_s'] + s['single']['relax_s']) / s['vtk_s']:.1f}x")
    row("single threshold: second relax / compiled loop rate",
        lambda s: f"{s['single']['kernel_s'] / s['single']['relax_s']:.0%}")
    row("single threshold: optimize(sor, 100) / relax",
        lambda s: f"{s['single']['sor_s'] / s['single']['relax_s']:.2f}x")
    row("band: dual vertices (unknown voxels)",
        lambda s: f"{s['band']['vertices']} ({s['band']['unknown']})")
    row("band: extract_volume / marching cubes",
        lambda s: f"{s['band']['extract_s'] / s['band']['mc_s']:.1f}x "
        f"({s['band']['extract_s']:.2f} s)")
    row("band: relax(100) rate / single threshold's",
        lambda s: f"{s['band']['rate'] / s['single']['rate']:.0%} "
        f"({s['band']['relax_s']:.2f} s)")
    row("band: point_inclusion of the corners (wrong)",
        lambda s: f"{s['band']['check_s']:.2f} s ({s['band']['check_points']}, "
        f"{tuple(s['band']['check_wrong'])})")
    row("band: conforming surface points / dual vertices",
        lambda s: f"{s['band']['surface_points'] / s['band']['vertices']:.2f}x "
        f"({s['band']['surface_s']:.2f} s)")
    for ext in FORMATS:
        row(f"band: write {ext}", lambda s, e=ext: f"{s['band']['write' + e + '_s']:.2f} s, "
            f"{s['band']['sizes'][e] / mib:.0f} MiB")
    row("band: `dmtjax smooth` (CLI, defaults), vs VTK",
        lambda s: f"{s['band']['cli_smooth_s']:.1f} s, "
        f"{s['band']['cli_smooth_s'] / s['vtk_s']:.0f}x")
    row("band: peak resident size, library / CLI",
        lambda s: f"{max(v for k, v in s['band'].items() if k.endswith('_peak')) / mib:.0f}"
        f" / {s['band']['cli_smooth_peak'] / mib:.0f} MiB")
    return "\n".join(rows) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a crop of the template")
    ap.add_argument("--no-band", action="store_true", help="the single threshold only")
    ap.add_argument("--part", choices=("scans", "compare", "all"), default="all",
                    help="the scans (VTK beside, the band's workflow), `dmtjax compare` on "
                    "a block of the template (bench_realscan_compare), or both")
    args = ap.parse_args()
    if args.part in ("compare", "all"):
        with tempfile.TemporaryDirectory() as folder:
            results = {"provenance": provenance(), "quick": args.quick,
                       "compare": compare_case(folder, args.quick)}
        write_results("bench_realscan_compare" + "_quick" * args.quick, results,
                      compare_table(results), script="bench_realscan.py --part compare")
    if args.part == "compare":
        return
    # Imports outside the timings, for both (once per process: about a second each here).
    import vtk  # noqa: F401
    dmtjax.relax, dmtjax.optimize, dmtjax.extract_volume  # noqa: B018 (lazy submodules)
    results = {"provenance": provenance(), "quick": args.quick, "scans": {}}
    with tempfile.TemporaryDirectory() as folder:
        for name, vol, affine, t_in, band in scans(args.quick):
            spacing = tuple(float(s) for s in np.linalg.norm(affine[:3, :3], axis=0))
            t_vtk, n_vtk = vtk_surface_nets(vol, spacing, t_in)
            print(f"{name}: {vol.shape} voxels", flush=True)
            s = results["scans"][name] = {"vtk_s": t_vtk, "vtk_vertices": n_vtk}
            s["single"] = single_case(vol, spacing, t_in, t_vtk, n_vtk)
            if not args.no_band:
                s["band"] = band_case(vol, affine, band, s["single"], t_vtk, folder)
    if not args.no_band:
        write_results("bench_realscan" + "_quick" * args.quick, results, table(results))


if __name__ == "__main__":
    main()
