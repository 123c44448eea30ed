"""Benchmark: extract_volume beside skimage's marching_cubes, extract beside scipy's Delaunay.

Run: python experiments/bench_extract.py [--quick]
Prints seconds, the ratio to the peer measured in the same run, and the peak memory that
extract_volume allocates beyond its input (tracemalloc, which sees NumPy's buffers).
"""

import argparse
import time
import tracemalloc

import numpy as np
from scipy.spatial import Delaunay

import dmtjax


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def ball(n):
    g = np.indices((n, n, n), dtype=np.float32)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    args = ap.parse_args()
    from skimage.measure import marching_cubes

    sizes = [64, 128] if args.quick else [64, 128, 256]
    print(f"{'volume':>8} {'dual verts':>10} {'extract s':>10} {'mc s':>8} {'ratio':>6} "
          f"{'peak MiB':>9} {'input MiB':>9}")
    for n in sizes:
        vol = ball(n)
        rep = 3 if n <= 128 else 2
        t_dmt, mesh = best_of(lambda: dmtjax.extract_volume(vol, t_in=0.0), rep)
        t_mc, _ = best_of(lambda: marching_cubes(vol, 0.0, method="lewiner"), rep)
        tracemalloc.start()
        dmtjax.extract_volume(vol, t_in=0.0)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        print(f"{n:>7}^3 {mesh.n_vertices:>10} {t_dmt:>10.3f} {t_mc:>8.3f} "
              f"{t_dmt / t_mc:>6.2f} {peak:>9.1f} {vol.nbytes / 2**20:>9.1f}")

    counts = [10**4, 10**5] if args.quick else [10**4, 10**5, 10**6]
    print(f"\n{'points':>8} {'dual verts':>10} {'extract s':>10} {'Delaunay s':>10} {'ratio':>6}")
    rng = np.random.default_rng(0)
    for n in counts:
        pts = rng.random((n, 3))
        dens = 0.35 - np.linalg.norm(pts - 0.5, axis=1)
        t_dmt, mesh = best_of(lambda: dmtjax.extract(pts, dens, t_in=0.0), 1)
        t_del, _ = best_of(lambda: Delaunay(pts), 1)
        print(f"{n:>8} {mesh.n_vertices:>10} {t_dmt:>10.3f} {t_del:>10.3f} {t_dmt / t_del:>6.2f}")


if __name__ == "__main__":
    main()
