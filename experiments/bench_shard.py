"""Benchmark: dmtjax.shard on 4 and 8 simulated CPU devices.

Run: python experiments/bench_shard.py [--quick]
It sets ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` itself (before importing
JAX) and dumps the compiled programs to a temporary folder to read their communication.

For balls with about 1e5 and 1e6 dual vertices (float32), and 4 and 8 devices:

- ``crossing``: the fraction of dual edges whose ends lie on different devices (the
  partition's quality; the bar is <= 5% at 1e6 on 4 devices);
- ``halo``: per device, the distinct vertices of other devices adjacent to its own (max
  over devices, and its ratio to the device's own vertices): what an explicit halo
  exchange would move per step;
- ``moved``: what the compiled Jacobi loop actually moves per step and device, read from
  XLA's optimised program (the result size of every all-gather, collective-permute and
  all-to-all in its inner loop, the steps between two records; the records' own, such
  as the energy's gather, go to the results file and table as per record). Jacobi
  relaxation on a sharded mesh exchanges halos explicitly
  (``dmtjax._smoothing.shard.HaloJacobi``: one ``all_to_all`` of the boundary rows per step); the
  other solvers leave the gathers to XLA's SPMD partitioner, which cannot know that the
  neighbour gather reads mostly local rows and all-gathers the positions: the
  Gauss-Seidel line below each row shows that volume;
- ``B/vertex`` and ``loop B/v``: memory per vertex the device owns (see the footer);
- ``ms/step``: ``relax(mesh, k, record=(), backend="xla")`` (compiled, second call) per
  step, against one device's XLA loop in the same run. The simulated devices share the
  machine's cores: not a speed-up figure, the communication volume is.

It prints the rows, each sharded time with its ratio to one device's, and writes them with
the date, commit, machine and load to ``experiments/results/bench_shard.json`` and the
docs' generated table ``docs/benchmarks/bench_shard.md``.
"""

import argparse
import gc
import glob
import os
import re
import tempfile
import time

DUMP = tempfile.mkdtemp(prefix="bench_shard_hlo_")
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform"
                           f"_device_count=8 --xla_dump_to={DUMP} --xla_dump_hlo_as_text"
                           " --xla_dump_hlo_module_re=.*_run.*")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import provenance, write_results  # noqa: E402

import dmtjax  # noqa: E402
from dmtjax._smoothing import problem as _problem  # noqa: E402

COLLECTIVE = re.compile(r"= (\(.*?\)|\S+) (?:all-gather|collective-permute|all-to-all)"
                        r"(?:-start)?\(.*op_name=\"([^\"]*)\"")
# The compiled loop: records in an outer while, the steps between them in an inner one.
STEP = "jit(_run)/while/body/while/body/"
SHAPE = re.compile(r"(\w+)\[([\d,]*)\]")
BYTES = {"f32": 4, "f64": 8, "s32": 4, "s64": 8, "pred": 1, "u32": 4}


def ball(n):
    g = np.indices((n, n, n), dtype=np.float32)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)


def partition_stats(mesh, layout):
    """Crossing fraction, the largest halo, and the largest halo over own vertices."""
    owner = layout.owner()
    e = np.asarray(mesh.edges)
    cross = owner[e[:, 0]] != owner[e[:, 1]]
    halos, own = [], np.bincount(owner, minlength=layout.n_devices)
    for k in range(layout.n_devices):
        out = cross & ((owner[e[:, 0]] == k) | (owner[e[:, 1]] == k))
        far = np.where(owner[e[out, 0]] == k, e[out, 1], e[out, 0])
        halos.append(len(np.unique(far)))
    k = int(np.argmax(halos))
    return float(cross.mean()), halos[k], halos[k] / own[k]


def programs():
    return set(glob.glob(f"{DUMP}/*_run*after_optimizations.txt"))


def program_stats(before):
    """For the newest compiled ``_run`` program not in ``before``: the bytes that the
    collectives of its step produce per device (those of the inner loop, run at every
    step; the records' own, run at each record, as the second figure), and XLA's buffer
    total per device (temporaries, arguments and outputs of the loop)."""
    path = sorted(programs() - before)[-1]
    step = record = 0
    for result, name in COLLECTIVE.findall(open(path).read()):  # a shape or a tuple
        size = sum(BYTES.get(dtype, 4) * int(np.prod([int(s) for s in shape.split(",") if s]))
                   for dtype, shape in SHAPE.findall(result))
        if name.startswith(STEP):
            step += size
        else:
            record += size
    report = open(path.replace(".txt", "-memory-usage-report.txt")).read()
    return step, record, int(re.search(r"Total bytes: (\d+)", report).group(1))


def resident(device) -> int:
    """Bytes of the live JAX arrays on ``device`` (the prepared problem, meshes, results),
    each buffer once (a sharded array's shards are live arrays too)."""
    buffers = {(s.data.unsafe_buffer_pointer(), s.data.nbytes) for a in jax.live_arrays()
               for s in a.addressable_shards if s.device == device}
    return sum(size for _, size in buffers)


def maxdiff(a, b):
    return float(np.max(np.abs(np.asarray(a.mesh.positions) - np.asarray(b.mesh.positions))))


def per_step(mesh, steps, schedule="jacobi"):
    """Seconds per step of the compiled XLA loop (on one device too, where ``"auto"`` would
    take the CPU pass: the same program's kind on both sides), and the result."""
    kw = dict(schedule=schedule, record=(), backend="xla")
    dmtjax.relax(mesh, steps, **kw)  # compile (and prepare)
    t = time.perf_counter()
    r = dmtjax.relax(mesh, steps, **kw)
    jax.block_until_ready(r.mesh.positions)
    return (time.perf_counter() - t) / steps, r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test)")
    args = ap.parse_args()
    sizes = [24, 40] if args.quick else [86, 268]  # about 1e5 and 1e6 vertices
    steps = 5 if args.quick else 20
    print(f"{len(jax.devices())} simulated devices, {os.cpu_count()} cores, float32, "
          f"{steps} Jacobi steps")
    print(f"{'vertices':>9} {'D':>2} {'max share':>9} {'crossing':>8} {'halo':>6} "
          f"{'halo/own':>8} {'moved/step':>10} {'B/vertex':>8} {'loop B/v':>8} "
          f"{'ms/step':>8} {'/1 dev':>6} {'max diff':>9}")
    results = {"provenance": provenance(), "quick": args.quick, "steps": steps,
               "devices": len(jax.devices()), "rows": []}
    dev0 = jax.devices()[0]
    for n in sizes:
        mesh = dmtjax.extract_volume(ball(n), t_in=0.0)
        mesh = mesh.with_positions(np.asarray(mesh.positions, np.float32))
        _problem._cache.clear()  # the last size's prepared meshes
        gc.collect()
        nv, seen, before = mesh.n_vertices, programs(), resident(dev0)
        t1, r1 = per_step(mesh, steps)
        _, _, loop = program_stats(seen)
        held = (resident(dev0) - before) / nv
        t1g, r1g = per_step(mesh, steps, "gauss-seidel")
        print(f"{nv:>9} {1:>2} {1:>9.3f} {0:>8.4f} {0:>6} {0:>8.4f} {0:>7.1f}KiB "
              f"{held:>8.0f} {loop / nv:>8.0f} {t1 * 1e3:>8.1f} {1:>6.2f}", flush=True)
        results["rows"].append({"vertices": nv, "devices": 1, "share": 1.0, "crossing": 0.0,
                                "halo": 0, "halo_over_own": 0.0, "moved": 0,
                                "bytes_per_vertex": held, "loop_bytes_per_vertex": loop / nv,
                                "step_s": t1, "step_s_gauss_seidel": t1g})
        for d in (4, 8):
            seen, before = programs(), resident(dev0)
            sm = dmtjax.shard(mesh, jax.devices()[:d])
            cross, halo, ratio = partition_stats(mesh, sm.layout)
            share = np.bincount(sm.layout.owner()).max() / nv
            td, rd = per_step(sm, steps)
            moved, moved_r, loop = program_stats(seen)
            held = (resident(dev0) - before) * d / nv  # per vertex it owns (n / D)
            print(f"{nv:>9} {d:>2} {share:>9.3f} {cross:>8.4f} {halo:>6} {ratio:>8.4f} "
                  f"{moved / 2**10:>7.1f}KiB {held:>8.0f} {loop * d / nv:>8.0f} "
                  f"{td * 1e3:>8.1f} {td / t1:>6.2f} {maxdiff(rd, r1):>9.2e}", flush=True)
            seen = programs()
            tg, rg = per_step(sm, steps, "gauss-seidel")
            moved_g, _, _ = program_stats(seen)
            print(f"{'':>9} {d:>2} gauss-seidel (SPMD all-gathers): moved/step "
                  f"{moved_g / 2**20:.2f} MiB, {tg * 1e3:.1f} ms/step (one device "
                  f"{t1g * 1e3:.1f}), max diff {maxdiff(rg, r1g):.2e}", flush=True)
            results["rows"].append({
                "vertices": nv, "devices": d, "share": share, "crossing": cross,
                "halo": halo, "halo_over_own": ratio, "moved": moved, "moved_record": moved_r,
                "bytes_per_vertex": held, "loop_bytes_per_vertex": loop * d / nv,
                "step_s": td, "max_diff": maxdiff(rd, r1), "moved_gauss_seidel": moved_g,
                "step_s_gauss_seidel": tg, "max_diff_gauss_seidel": maxdiff(rg, r1g)})
            del sm, rd
    print("moved: bytes the collectives of the compiled loop's step produce per device and "
          "step; "
          "B/vertex: bytes of the live arrays "
          "on device 0 (the prepared problem, its result) per vertex it owns (n / D); loop "
          f"B/v: XLA's buffers of the compiled loop per device, per owned vertex. HLO in {DUMP}")
    write_results("bench_shard", results, table(results))


def table(results) -> str:
    """The docs' table of the latest run."""
    kib, mib = 2.0 ** 10, 2.0 ** 20
    rows = [f"`dmtjax.shard` on simulated CPU devices, float32, {results['steps']} steps of "
            "`relax(..., record=(), backend=\"xla\")` (compiled, second call)"
            + (" (`--quick`: tiny sizes)" if results["quick"] else "") + ". The simulated "
            "devices share the machine's cores: the time against one device is no speed-up "
            "figure, the communication volume is. Moved: the bytes the collectives of the "
            "compiled loop's step produce per device and step (Jacobi: the explicit halo "
            "exchange; Gauss-Seidel: XLA's all-gathers), and per record those of the "
            "records (the energy's neighbour gather, left to XLA); B/vertex: the live "
            "arrays on device 0 per vertex it owns; loop B/v: XLA's buffers of the compiled "
            "loop per device and owned vertex.\n",
            "| dual vertices | devices | largest share | crossing edges | halo (/ own) "
            "| Jacobi moved / step | moved / record | B/vertex | loop B/v | Jacobi step "
            "| / one device | Gauss-Seidel moved / step | Gauss-Seidel step | / one device "
            "| max diff |",
            "|---" * 15 + "|"]
    for r in results["rows"]:
        one = next(o for o in results["rows"]
                   if o["vertices"] == r["vertices"] and o["devices"] == 1)
        sharded = r["devices"] > 1
        rows.append(
            f"| {r['vertices']} | {r['devices']} | {r['share']:.3f} | {r['crossing']:.2%} "
            f"| {r['halo']} ({r['halo_over_own']:.2%}) | {r['moved'] / kib:.1f} KiB "
            f"| {r.get('moved_record', 0) / mib:.2f} MiB "
            f"| {r['bytes_per_vertex']:.0f} | {r['loop_bytes_per_vertex']:.0f} "
            f"| {r['step_s'] * 1e3:.1f} ms | {r['step_s'] / one['step_s']:.2f}x "
            f"| {r.get('moved_gauss_seidel', 0) / mib:.2f} MiB "
            f"| {r['step_s_gauss_seidel'] * 1e3:.1f} ms "
            f"| {r['step_s_gauss_seidel'] / one['step_s_gauss_seidel']:.2f}x "
            + (f"| {max(r['max_diff'], r['max_diff_gauss_seidel']):.1e} |" if sharded
               else "| |"))
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    main()
