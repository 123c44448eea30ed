"""Benchmark: the start-up of a process that uses dmtjax, beside its peers' imports.

Run: python experiments/bench_startup.py [--python PY ...] [--repeat N]

Every command line run starts a Python process and imports what ``dmtjax smooth`` on a
volume imports (dmtjax, its criteria, I/O, extraction and smoothing modules, and with them
jax, equinox, optimistix, numba); that is part of every end-to-end figure
(``bench_realscan.py``). This times, in fresh processes (the least of ``--repeat``):

- ``python -c pass``: the interpreter alone;
- ``import numpy``, ``import ml_dtypes`` (jax's dtype extension, with its version),
  ``import jax``;
- ``dmtjax (volume run)``: the modules of a volume's ``dmtjax smooth``;
- the peers: ``import vtk`` and scikit-image's ``marching_cubes`` (where installed).

``--python``: further interpreters to time the same imports with (for instance a virtual
environment with another ml_dtypes, which ``pyproject.toml`` bounds), each reported with
its versions. It prints each import with its ratio to ``import vtk`` in the same run and
writes them with the date, commit, machine and load to ``experiments/results/bench_startup.json``
and the docs' generated table ``docs/benchmarks/bench_startup.md``.
"""

import argparse
import json
import subprocess
import sys
import time

from _common import provenance, write_results

IMPORTS = {
    "python -c pass": "pass",
    "import numpy": "import numpy",
    "import ml_dtypes": "import ml_dtypes",
    "import jax": "import jax",
    "dmtjax (volume run)": "import dmtjax, dmtjax.criteria, dmtjax.io, "
                           "dmtjax._extraction.extract, dmtjax._smoothing.relax",
    "import vtk": "import vtk",
    "from skimage.measure import marching_cubes":
        "from skimage.measure import marching_cubes",
}
PEER = "import vtk"


def seconds(python: str, statement: str, repeat: int) -> float | None:
    """The least wall time of a fresh process of ``python`` running ``statement``, from its
    start to its exit, in ``repeat`` runs (the interpreter's own start is the ``pass``
    row); None where it fails (a peer not installed)."""
    best = None
    for _ in range(repeat):
        t = time.perf_counter()
        proc = subprocess.run([python, "-c", statement], capture_output=True)
        t = time.perf_counter() - t
        if proc.returncode:
            return None
        best = t if best is None else min(best, t)
    return best


def versions(python: str) -> dict:
    code = ("import importlib.metadata as m, json; print(json.dumps({p: m.version(p) for p in "
            "('ml_dtypes', 'jax', 'numpy', 'numba')}))")
    return json.loads(subprocess.run([python, "-c", code], capture_output=True, text=True,
                                     check=True).stdout)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", nargs="*", default=[], help="further interpreters to time")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    results = {"provenance": provenance(), "repeat": args.repeat, "runs": []}
    for py in [sys.executable, *args.python]:
        run = {"python": py, "versions": versions(py),
               "seconds": {name: seconds(py, s, args.repeat) for name, s in IMPORTS.items()}}
        results["runs"].append(run)
        peer = run["seconds"][PEER]
        print(f"{py} (ml_dtypes {run['versions']['ml_dtypes']}):")
        for name, t in run["seconds"].items():
            ratio = f"{t / peer:6.2f}x {PEER}" if t is not None and peer else ""
            print(f"  {name:24s} {'-' if t is None else f'{t:6.3f} s'}  {ratio}")
    write_results("bench_startup", results, table(results))


def table(results) -> str:
    runs = results["runs"]
    lines = [f"Seconds of a fresh process, start to exit, the least of {results['repeat']}; "
             "each column one interpreter (its ml_dtypes version), ratios to `import vtk` in "
             "the same run.\n",
             "| import | " + " | ".join(f"ml_dtypes {r['versions']['ml_dtypes']}" for r in runs)
             + " |", "|---|" + "---|" * len(runs)]
    for name in IMPORTS:
        cells = []
        for r in runs:
            t, peer = r["seconds"][name], r["seconds"][PEER]
            cells.append("-" if t is None else
                         f"{t:.3f} s" + (f" ({t / peer:.2f}x)" if peer else ""))
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
