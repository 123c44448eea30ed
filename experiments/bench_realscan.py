"""Benchmark: real scans end to end through the public API, beside VTK in the same run.

Run: python experiments/bench_realscan.py [--quick]    (needs the bench and experiments
extras: vtk, nilearn, nibabel)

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
  ``bench_relax.py`` measures it: on the CPU the compiled pass of ``dmtjax/_host.py``):
  the second figure, not the user's.

Both libraries are imported before any timing (``import vtk`` took 0.3-0.9 s here, dmtjax's
modules as much; an earlier version counted VTK's import in its first run). The first
calls do include numba loading dmtjax's compiled kernels from its cache.

It prints the seconds and the ratios: end to end against VTK, the second ``relax`` against
the compiled loop (its rate as a fraction of the loop's), and ``optimize(sor)`` against
``relax``.
"""

import argparse
import os
import time

import jax
import numpy as np
from bench_relax import kernel

import dmtjax
from dmtjax._x64 import x64_for


def scans(quick: bool):
    """(name, float32 volume, spacing, threshold)."""
    import nibabel as nib
    from nibabel.testing import data_path
    from nilearn.datasets import load_mni152_template

    mni = load_mni152_template()  # shipped with nilearn: no download
    vol = mni.get_fdata(dtype=np.float32)
    if quick:
        vol = vol[40:120, 50:150, 40:120]
    # White matter is the brightest tissue of this T1 template (intensities in [0, 1]); the
    # valley between the grey- and white-matter peaks is near 0.78 (as bench_extract.py).
    yield "MNI152 T1, white matter", vol, mni.header.get_zooms()[:3], 0.78
    epi = nib.load(os.path.join(data_path, "example4d.nii.gz"))
    yield ("EPI example, volume 0", epi.dataobj[..., 0].astype(np.float32),
           epi.header.get_zooms()[:3], 250.0)  # the brain, 400-1100, over a background near 0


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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a crop of the template")
    args = ap.parse_args()
    # Imports outside the timings, for both (once per process: about a second each here).
    import vtk  # noqa: F401
    dmtjax.relax, dmtjax.optimize, dmtjax.extract_volume  # noqa: B018 (lazy submodules)
    for name, vol, spacing, t_in in scans(args.quick):
        t_vtk, n_vtk = vtk_surface_nets(vol, spacing, t_in)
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
        print(f"{name}: {vol.shape} voxels, {mesh.n_vertices} DMT vertices "
              f"({mesh.n_vertices / n_vtk:.1f}x VTK's {n_vtk}), {res.mesh.positions.dtype}",
              flush=True)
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


if __name__ == "__main__":
    main()
