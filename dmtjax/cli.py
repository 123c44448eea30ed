"""The ``dmtjax`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _demo(args) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import dmtjax
    from dmtjax import plot

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    n = args.size
    g = np.indices((n, n, n)).astype(float)
    dens = 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)  # a ball, radius 0.4 n
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    labels = dmtjax.segment(dens.ravel(), 0.0)
    pts = g.reshape(3, -1).T
    summary = {
        "data": f"ball of radius {0.4 * n:g} on a {n}^3 lattice",
        "vertices": mesh.n_vertices,
        "edges": int(len(mesh.edges)),
        "polygons": mesh.n_rings,
        "closed": dmtjax.is_closed(mesh),
        "manifold": dmtjax.is_manifold(mesh),
        "euler_characteristic": dmtjax.euler_characteristic(mesh),
        "volume": dmtjax.signed_volume(mesh),
        "ball_volume": 4 / 3 * np.pi * (0.4 * n) ** 3,
        "inclusion_violations": list(dmtjax.point_inclusion(mesh, pts, labels)),
    }
    mesh.write(out / "demo.obj")
    plot.mesh_3d(mesh, title=f"DMT surface of a ball, {n}^3")
    plt.savefig(out / "demo.png", dpi=120, bbox_inches="tight")
    (out / "demo.json").write_text(json.dumps(summary, indent=2) + "\n")
    summary["files"] = [str(out / f) for f in ("demo.obj", "demo.png", "demo.json")]
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="dmtjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="extract a built-in ball; write mesh, picture, summary")
    demo.add_argument("-o", "--output", default=".", help="output folder (default: .)")
    demo.add_argument("--size", type=int, default=32, help="lattice size (default: 32)")
    demo.add_argument("--json", action="store_true", help="print a machine-readable summary")
    args = parser.parse_args(argv)
    try:
        summary = _demo(args)
    except (ValueError, OSError) as e:
        print(f"dmtjax: error: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k:>22}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
