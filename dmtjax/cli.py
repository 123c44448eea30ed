"""The ``dmtjax`` command line.

    dmtjax extract IN -o OUT --t-in T [--t-out T] [--t-max T] [--preview PNG]
    dmtjax extract IN -o OUT --labels [L1,L2,...]
    dmtjax smooth  IN -o OUT --t-in T [--solver relax] [--criterion energy] [--steps 100]
    dmtjax compare IN -o DIR --t-in T [--solvers relax,relax-gs] [--criteria vector,energy]
    dmtjax demo [-o DIR]

``IN`` is a volume (.npy .npz .nii .nii.gz .png, or a folder of DICOM .dcm slices) or a
points file (.csv .ply, or an (N, d+1) .npy); see :mod:`dmtjax.io`. Meshes are written in
the file's world coordinates (``--voxel-space``: in array indices). A threshold is a number,
a percentile of the data (``60%``) or ``otsu``. ``--labels`` (extract, smooth, compare)
reads ``IN`` as an integer label map instead (an atlas, a segmentation: no thresholds) and
extracts the walls between all its labels at once (:func:`dmtjax.extract_labels`); the
mesh file holds each wall once with its pair of labels (:func:`dmtjax.io.write_mesh`'s
``labels``): all walls, or with ``--labels 3,7`` the walls of the selected labels. Every
command prints a summary (``--json``:
one machine-readable line) with the data's range; progress goes to stderr (bars on a
terminal, otherwise one line per phase; ``--quiet``: none). Errors are one line on stderr,
``dmtjax: error: ...``, with exit code 1 (2 for a bad command line), and leave no output
behind. The command line parses and checks its arguments and output paths before it
imports JAX.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

#: Records per run in compare's convergence figure: every ``ceil(steps / CURVE_POINTS)``-th
#: step. Each record evaluates the recorded criteria, the residual and the gap, about as
#: much work as a step: recording every step of a short run would double its cost.
CURVE_POINTS = 25

#: Solvers the command line runs with :func:`dmtjax.relax` (one run records every
#: criterion): name -> schedule. Every other solver name is :func:`dmtjax.optimize`'s, from
#: the library's registry (:func:`dmtjax.solvers.names`, which
#: :func:`dmtjax.solvers.register` adds to and which needs no JAX), as the criteria are
#: (:func:`dmtjax.criteria.names`, :func:`dmtjax.criteria.register`).
RELAX_SOLVERS = {"relax": "jacobi", "relax-gs": "gauss-seidel"}
#: Optimizers that relax the energy whatever the criterion: they minimise only energy.
ENERGY_ONLY = ("relax", "sor")
#: Percentiles shown with the data's range in summaries and threshold errors.
PERCENTILES = (1, 10, 50, 90, 99)


class CommandError(Exception):
    """A problem with the user's request, reported as one line."""


# ------------------------------------------------------------------------------------------
# progress


class _Line:
    """Progress as one line on stderr when the phase ends (stderr is not a terminal)."""

    def __init__(self, desc, total=None, unit=None, **_):
        self.desc, self.total, self.unit, self.n = desc, total, unit, 0

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def update(self, n=1):
        self.n += n

    def __exit__(self, kind, *_):
        if kind is None:
            done = f" {self.n} {self.unit}s" if self.unit else ""
            print(f"dmtjax: {self.desc}:{done} {time.perf_counter() - self.t0:.2f} s",
                  file=sys.stderr, flush=True)


def _progress(mode, **kwargs):
    """Progress on stderr: ``mode`` "bars" (a tqdm bar), "lines" (``_Line``) or None."""
    if mode == "lines":
        return _Line(**kwargs)
    from tqdm import tqdm

    return tqdm(disable=mode is None, file=sys.stderr, leave=False, dynamic_ncols=True,
                **kwargs)


@contextlib.contextmanager
def _stage(args, desc: str):
    """A one-line timer for a single long call (extraction, checks, writing)."""
    with _progress(args.progress, total=1, desc=desc, bar_format="{desc} [{elapsed}]") as bar:
        yield
        bar.update(1)


# ------------------------------------------------------------------------------------------
# output paths: checked before the work, removed when the command fails


def _check_output(path, folder: bool = False) -> Path:
    """``path`` if the command can write there (a file, or a folder it may create)."""
    path = Path(path)
    parent = path.absolute().parent
    if folder and path.exists() and not path.is_dir():
        raise CommandError(f"{path}: exists and is not a folder")
    if not folder and path.is_dir():
        raise CommandError(f"{path}: is a folder, not a file")
    if not parent.is_dir():
        raise CommandError(f"{path}: cannot write there: the folder {parent} does not exist")
    if not os.access(path if path.exists() else parent, os.W_OK):
        raise CommandError(f"{path}: cannot write there: permission denied")
    return path


def _written(args, path) -> Path:
    """``path``, noted as written by this command (removed if the command fails)."""
    path = Path(path)
    args.created.append(path)
    return path


def _make_folder(args, path) -> Path:
    path = Path(path)
    if not path.exists():
        path.mkdir()
        args.created.append(path)
    return path


def _remove(created) -> None:
    for p in reversed(created):
        with contextlib.suppress(OSError):
            p.rmdir() if p.is_dir() else p.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------
# input and extraction


def _input_kind(path: Path, kind: str) -> str:
    if kind != "auto":
        return kind
    if path.suffix.lower() in (".csv", ".ply"):
        return "points"
    if path.suffix.lower() == ".npy" and path.is_file():
        try:
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
        except (OSError, ValueError):
            return "volume"  # load_volume reports the problem
        if len(shape) == 2 and shape[1] in (3, 4) and shape[0] > shape[1]:
            return "points"
    return "volume"


def _threshold(text: str):
    """argparse type of ``--t-in`` etc.: a number, a percentile (``"60%"``) or ``"otsu"``."""
    t = text.strip().lower()
    if t == "otsu":
        return t
    try:
        v = float(t[:-1] if t.endswith("%") else t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number, a percentile such as "
                                         "'60%' or 'otsu'") from None
    if not math.isfinite(v) or (t.endswith("%") and not 0 <= v <= 100):
        raise argparse.ArgumentTypeError(f"{text!r}: a threshold must be finite, a "
                                         "percentile between 0% and 100%")
    return t if t.endswith("%") else v


def _data_stats(values) -> dict:
    v = np.asarray(values, np.float64).ravel()
    q = np.percentile(v, PERCENTILES)
    return {"min": float(v.min()), "max": float(v.max()),
            "percentiles": {f"{p}%": float(x) for p, x in zip(PERCENTILES, q)}}


def _data_text(stats: dict) -> str:
    pct = ", ".join(f"{p} {v:.6g}" for p, v in stats["percentiles"].items())
    return f"the data range from {stats['min']:.6g} to {stats['max']:.6g} (percentiles {pct})"


def _label_spec(text: str):
    """argparse type of ``--labels``: ``"all"`` or comma-separated integer labels."""
    if text.strip().lower() == "all":
        return "all"
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integer "
                                         "labels such as 3,7 (or all)") from None
    return tuple(dict.fromkeys(values))


def _label_map(path, values) -> np.ndarray:
    """A volume's values as an integer label map (int32 where they fit, else int64)."""
    whole = np.round(values)
    if not np.array_equal(whole, values):
        bad = values[whole != values]
        raise CommandError(f"{path}: --labels reads an integer label map, but "
                           f"{len(bad)} voxels are not integers (e.g. {bad[0]:.6g})")
    if whole.min() < -2**63 or whole.max() >= 2**63:
        raise CommandError(f"{path}: labels beyond 64-bit integers")
    fits = whole.min() >= -2**31 and whole.max() < 2**31
    return whole.astype(np.int32 if fits else np.int64)


def _read(args, path: Path, kind: str):
    """The points and their values (``source`` None), or a volume's values and its
    affine (``source``): ``(pts, values, info, source)``."""
    from dmtjax import io

    if kind == "points" and (args.voxel_space or args.volume is not None):
        raise CommandError(f"{path}: --voxel-space and --volume are for volumes; this file "
                           "is read as points")
    with _stage(args, f"read {path.name}"):
        if kind == "points":
            pts, values = io.load_points(path)
            return pts, values, {"input": str(path), "input_kind": "points",
                                 "points": len(pts)}, None
        values, affine = io.load_volume(path, volume=args.volume, return_affine=True,
                                        dtype=None if args.dtype == "auto" else args.dtype)
        if args.voxel_space:
            affine = np.eye(values.ndim + 1)
        info = {"input": str(path), "input_kind": "volume", "shape": list(values.shape),
                "dtype": values.dtype.name,
                **({} if args.volume is None else {"volume": args.volume}),
                "coordinates": "voxel" if args.voxel_space else "world",
                "affine": affine.tolist()}
        return None, values, info, (values, affine)


def _extract_labels(args, path: Path, kind: str, mesh_path):
    """``_extract`` for ``--labels``: the walls of the label map ``args.input``."""
    import dmtjax
    from dmtjax import io

    if kind == "points":
        raise CommandError(f"{path}: --labels reads a label map (a volume); this file is "
                           "read as points")
    _, values, info, (values, affine) = _read(args, path, kind)
    if mesh_path is not None:
        io.check_mesh_path(mesh_path, values.ndim)
    lab = _label_map(path, values)
    present, counts = np.unique(lab, return_counts=True)
    if args.labels != "all":
        missing = [v for v in args.labels if v not in set(present.tolist())]
        if missing:
            raise CommandError(f"{path}: label {missing[0]} is not in the map (its labels: "
                               f"{io._listed(present)})")
    if present.tolist() == [0]:
        raise CommandError(f"{path}: no walls: every voxel has the label 0, the padding's")
    with _stage(args, "extract"):
        mesh = dmtjax.extract_labels(lab, affine=affine)
    info = {**info, "labels": len(present), "label_voxels": dict(zip(present.tolist(),
                                                                      counts.tolist())),
            **({} if args.labels == "all" else {"selected_labels": list(args.labels)})}
    return mesh, info, (lab, affine)


def _extract(args, mesh_path=None):
    """Read ``args.input`` and extract; returns the mesh, a summary of the input, and the
    volume and its affine (None for points). Thresholds given as a percentile or ``otsu``
    are computed here and written back into ``args`` as numbers. ``mesh_path``: checked,
    once the dimension is known, to hold such a mesh (before the extraction). With
    ``--labels``, the walls of a label map (``_extract_labels``)."""
    import dmtjax
    from dmtjax import io
    from dmtjax._extraction.segment import check_thresholds, threshold

    path = Path(args.input)
    kind = _input_kind(path, args.input_kind)
    if args.labels is not None:
        return _extract_labels(args, path, kind, mesh_path)
    pts, values, info, source = _read(args, path, kind)
    affine = None if source is None else source[1]
    if mesh_path is not None:
        io.check_mesh_path(mesh_path, pts.shape[1] if kind == "points" else values.ndim)
    stats = _data_stats(values)
    names = ("t_in", "t_out", "t_max")
    given = {n: getattr(args, n) for n in names}
    thresholds = {n: None if v is None else threshold(values, v)
                  for n, v in given.items()}
    try:
        check_thresholds(**thresholds)
    except ValueError as e:
        raise CommandError(f"{e}; {_data_text(stats)}") from None
    for n in names:
        setattr(args, n, thresholds[n])
    with _stage(args, "extract"):
        if kind == "points":
            mesh = dmtjax.extract(pts, values, **thresholds)
        else:
            mesh = dmtjax.extract_volume(values, affine=affine, **thresholds)
    if mesh.n_vertices == 0:
        raise CommandError(f"{path}: no surface at t_in={args.t_in:.6g}: every point is on "
                           f"the same side; {_data_text(stats)}")
    if kind == "volume" and not np.any(dmtjax.segment(values, **thresholds) == 0):
        warnings.warn(f"{path}: no voxel is outside (t_in={args.t_in:.6g}, "
                      f"{_data_text(stats)}): the surface is the box of padding around the "
                      "volume, not an object in it")
    info = {**info, "data": stats, **{n: v for n, v in thresholds.items() if v is not None},
            **{f"{n}_from": v for n, v in given.items() if isinstance(v, str)}}
    return mesh, info, source


def _measure(mesh, points=None, labels=None) -> dict:
    import dmtjax

    return dmtjax.measure(mesh, points, labels)


def _label_measure(mesh) -> dict:
    """The summary of a label map's mesh: counts, junctions, vertices in their simplices,
    and :func:`dmtjax.label_inclusion` of the corners of the active simplices
    (:func:`dmtjax.corner_points`: the voxels next to a wall, and padding) with their
    labels: how many are on the wrong side of their label's surface. It checks that each
    label's surface is closed first (and raises if one is not), so a summary says
    ``label_surfaces_closed``."""
    import dmtjax

    points, labels = dmtjax.corner_points(mesh)
    per_label, total = dmtjax.label_inclusion(mesh, points, labels)
    lab = np.sort(np.asarray(mesh.labels), axis=1)
    kinds = (lab[:, 1:] != lab[:, :-1]).sum(axis=1) + 1  # labels per simplex
    return {"vertices": mesh.n_vertices, "edges": int(len(mesh.edges)),
            ("polygons" if mesh.dim == 3 else "curves"): mesh.n_rings,
            "junction_vertices": int((kinds >= 3).sum()),
            "labels_checked": len(per_label), "label_surfaces_closed": True,
            "vertices_outside_simplex": int((~dmtjax.vertices_in_simplices(mesh, 1e-9)).sum()),
            "label_inclusion_checked_points": len(points), "label_inclusion_wrong": total,
            **({"label_inclusion_wrong_by_label": {k: v for k, v in per_label.items() if v}}
               if total else {})}


# ------------------------------------------------------------------------------------------
# criteria and solvers


def _parse_criterion(spec: str) -> list[tuple[float, str]]:
    """``"energy"``, ``"energy + 0.1*data"`` -> [(1.0, "energy"), (0.1, "data")]
    (:func:`dmtjax.criteria.parse_terms`)."""
    from dmtjax import criteria

    try:
        return criteria.parse_terms(spec)
    except ValueError as e:
        raise CommandError(str(e)) from None


def _maximised(terms) -> bool:
    """Whether a criterion has a positive ``angle`` term (larger is smoother, not smaller)."""
    return any(n == "angle" and w > 0 for w, n in terms)


def _check_label_terms(args, terms) -> None:
    if args.labels is not None and any(n == "data" for _, n in terms):
        raise CommandError("the data criterion needs t_iso (--t-in): a label map (--labels) "
                           "has none; choose other criteria")


def _check_recordable(terms) -> None:
    if any(n == "data" for _, n in terms):
        raise CommandError("relax records criteria by name and cannot record 'data' "
                           "(it needs t_iso): choose other criteria for relax")


def _criterion(spec: str, t_iso: float | None):
    """The criterion ``spec`` as a :class:`dmtjax.criteria.Term` or ``Energy``
    (:func:`dmtjax.criteria.parse`; ``data`` gets ``t_iso``)."""
    from dmtjax import criteria

    try:
        return criteria.parse(spec, **({} if t_iso is None else {"t_iso": t_iso}))
    except ValueError as e:
        raise CommandError(str(e)) from None


def _value(crit, mesh) -> float:
    import jax

    with jax.enable_x64(True):  # positions are float64
        return float(crit(np.asarray(mesh.positions, np.float64), mesh))


def _solver_names() -> list[str]:
    """The relax solvers, then the names :func:`dmtjax.optimize` knows (registered ones
    included)."""
    from dmtjax._smoothing import registry

    return list(dict.fromkeys([*RELAX_SOLVERS, *registry.names()]))


def _check_solver(name: str) -> None:
    if name not in _solver_names():
        raise CommandError(f"unknown solver {name!r}; known: {', '.join(_solver_names())}")


def _run(args, mesh, solver: str, specs: list[str], steps: int, projection: str = "exact",
         curve: int | None = None):
    """Run one solver; returns (mesh, history, info). ``curve``: about this many records
    (for a convergence figure); None: the library's default spacing.

    relax records every term of every criterion in ``specs`` (and each weighted sum,
    combined exactly from its terms); an optimiser minimises ``specs[0]``, the only one.
    """
    import dmtjax

    parsed = {s: _parse_criterion(s) for s in specs}
    names = sorted({n for terms in parsed.values() for _, n in terms})
    if "angle" in names and mesh.dim != 2:
        raise CommandError("the angle criterion is 2D only")
    t0 = time.perf_counter()
    backend = getattr(args, "backend", "auto")  # (demo has no --backend)
    every = None if curve is None else max(1, -(-steps // curve))  # None: the library's
    if solver in RELAX_SOLVERS:
        _check_recordable([t for terms in parsed.values() for t in terms])
        with _progress(args.progress, total=steps, desc=solver, unit="step") as bar:
            r = dmtjax.relax(mesh, steps, schedule=RELAX_SOLVERS[solver], projection=projection,
                             record=names, record_every=every, callback=_advance(bar),
                             backend=backend)
        hist = {n: np.asarray(v) for n, v in r.history.items()}
        for s, terms in parsed.items():
            if s not in hist:
                hist[s] = sum(w * hist[n] for w, n in terms)
    elif hasattr(dmtjax, "optimize"):
        if projection != "exact":
            raise CommandError("--projection applies to the relax solvers only")
        (spec,) = specs
        _check_objective(solver, spec, parsed[spec])
        bare = parsed[spec] == [(1.0, spec)] and spec != "data"
        crit = spec if bare else _criterion(spec, args.t_in)
        with _progress(args.progress, total=steps, desc=f"{solver} (at most {steps} steps)",
                       unit="step") as bar:
            r = dmtjax.optimize(mesh, crit, solver=solver, max_steps=steps,
                                record=[n for n in names if n != "data"], record_every=every,
                                callback=_advance(bar), backend=backend)
        hist = {str(n): np.asarray(v) for n, v in r.history.items()}
        hist.setdefault(spec, hist.get("objective"))
    else:
        raise CommandError(f"unknown solver {solver!r}; known: {', '.join(RELAX_SOLVERS)}")
    info = {"steps": r.steps, "stop": r.stop, "backend": r.backend,
            "wall_s": round(time.perf_counter() - t0, 3)}
    return r.mesh, hist, info


def _advance(bar):
    """The smoothing callback that moves ``bar`` to each recorded step."""
    return lambda step, values: bar.update(step - bar.n)


def _check_objective(solver: str, spec: str, terms) -> None:
    """What an optimiser (not relax) can minimise: sor only the energy, nothing with angle."""
    if solver in ENERGY_ONLY and terms != [(1.0, "energy")]:
        raise CommandError(f"solver {solver!r} relaxes the energy: it minimises 'energy' "
                           f"only, not {spec!r}")
    if _maximised(terms):
        raise CommandError(f"{spec!r}: angle is larger-is-smoother, minimising it roughens "
                           "the surface; minimise '-1*angle' to maximise it")


def _cmd_extract(args) -> dict:
    from dmtjax import io
    from dmtjax._verification.surface import reusing

    io.check_mesh_path(args.output)
    _check_output(args.output)
    _check_preview(args)
    mesh, info, source = _extract(args, args.output)
    with reusing():  # the check's surface is the one written
        summary = {**info, **_checks(args, mesh)}
        with _stage(args, f"write {Path(args.output).name}"):
            io.write_mesh(mesh, args.output, kind=args.kind, labels=_written_labels(args))
    _written(args, args.output)  # (after: a failed write leaves an earlier file as it was)
    _preview(args, mesh, source, "extracted")
    return {**summary, "output": str(args.output)}


def _written_labels(args):
    """``write_mesh``'s ``labels`` for ``--labels``: all walls, or the selected labels'."""
    return None if args.labels is None else True if args.labels == "all" else list(args.labels)


def _checks(args, mesh) -> dict:
    """``_measure(mesh)``, or nothing with ``--no-check``."""
    if args.no_check:
        return {"checked": False}
    with _stage(args, "check"):
        return _measure(mesh) if args.labels is None else _label_measure(mesh)


def _preview(args, mesh, source, what: str) -> None:
    """With ``--preview``: a render and three slices (3D), or the curves on the image."""
    if not args.preview:
        return
    import matplotlib.pyplot as plt

    from dmtjax import plot

    with _stage(args, f"write {Path(args.preview).name}"):
        volume, affine = source if source is not None else (None, None)
        shape = "surface" if mesh.dim == 3 else "curves"
        how = "label walls" if args.labels is not None else f"t_in = {args.t_in:.6g}"
        fig = plot.preview(mesh, volume, affine, title=f"{Path(args.input).name}: {what} "
                           f"{shape}, {how}")
        fig.savefig(_written(args, args.preview), dpi=100)
        plt.close(fig)


def _check_preview(args) -> None:
    if args.preview:
        if Path(args.preview).suffix.lower() != ".png":
            raise CommandError(f"{args.preview}: --preview writes a .png picture")
        _check_output(args.preview)


def _cmd_smooth(args) -> dict:
    from dmtjax import io
    from dmtjax._verification.surface import reusing

    _check_steps(args.steps)
    _check_solver(args.solver)
    terms = _parse_criterion(args.criterion)
    _check_label_terms(args, terms)
    if args.solver in RELAX_SOLVERS:
        _check_recordable(terms)
    else:
        _check_objective(args.solver, args.criterion, terms)
    io.check_mesh_path(args.output)
    _check_output(args.output)
    if args.history:
        io.check_history_path(args.history)
        _check_output(args.history)
    _check_preview(args)
    mesh, info, source = _extract(args, args.output)
    relaxed = args.solver in RELAX_SOLVERS  # relax starts where the mesh is, records the ends
    crit = None if relaxed else _criterion(args.criterion, args.t_in)
    smoothed, hist, run = _run(args, mesh, args.solver, [args.criterion], args.steps,
                               args.projection)
    if relaxed:
        ends = (float(hist[args.criterion][0]), float(hist[args.criterion][-1]))
    else:  # (an optimiser's first record is at its start projected into the simplices)
        ends = (_value(crit, mesh), _value(crit, smoothed))
    summary = {**info, "solver": args.solver, "criterion": args.criterion, **run,
               "criterion_start": ends[0], "criterion_end": ends[1]}
    with reusing():  # the check's surface is the one written
        summary["after"] = _checks(args, smoothed)
        with _stage(args, f"write {Path(args.output).name}"):
            io.write_mesh(smoothed, args.output, kind=args.kind,
                          labels=_written_labels(args))
    _written(args, args.output)  # (after: a failed write leaves an earlier file as it was)
    summary["output"] = str(args.output)
    if args.history:
        io.write_history(hist, args.history)
        _written(args, args.history)
        summary["history"] = str(args.history)
    _preview(args, smoothed, source, f"{args.solver}-smoothed")
    return summary


def _check_steps(steps):
    if steps < 0:
        raise CommandError(f"--steps must be >= 0, got {steps}")


def _table(rows: list[dict], path_csv: Path, path_md: Path) -> None:
    cols = list(rows[0])

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.6g}"
        return "-" if v is None else str(v)

    lines = [",".join(cols)] + [",".join(fmt(r[c]) for c in cols) for r in rows]
    path_csv.write_text("\n".join(lines) + "\n", encoding="utf-8")
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    path_md.write_text("\n".join(md) + "\n", encoding="utf-8")


def _cmd_compare(args) -> dict:
    import matplotlib.pyplot as plt

    from dmtjax import io, plot

    _check_steps(args.steps)
    specs = [s.strip() for s in args.criteria.split(",") if s.strip()]
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    if not specs or not solvers:
        raise CommandError("--criteria and --solvers need at least one name each")
    for s in solvers:
        _check_solver(s)
    _check_label_terms(args, [t for s in specs for t in _parse_criterion(s)])
    if any(s in RELAX_SOLVERS for s in solvers):
        _check_recordable([t for s in specs for t in _parse_criterion(s)])
    # relax (the energy's relaxation) does not depend on the criterion: one run records
    # them all; sor and optimize's relax minimise the energy too. Another optimiser minimises each
    # criterion in a run of its own, except angle (larger is smoother).
    jobs, skipped = [], []
    for s in solvers:
        if s in RELAX_SOLVERS or s in ENERGY_ONLY:
            jobs.append((s, s, specs if s in RELAX_SOLVERS else ["energy"]))
            continue
        for c in specs:
            (skipped if _maximised(_parse_criterion(c)) else jobs).append((f"{s} ({c})", s, [c]))
    if not jobs:
        raise CommandError("nothing to run: an optimiser does not minimise angle (larger is "
                           "smoother); add another criterion or a relax solver")
    out = _check_output(args.output, folder=True)
    mesh, info, _ = _extract(args)
    crits = {s: _criterion(s, args.t_in) for s in specs}
    rows = [{"run": "start", "solver": "-", "minimises": "-", "steps": 0, "stop": None,
             "wall_s": None, **{c: _value(crits[c], mesh) for c in specs},
             **_check_row(args, mesh)}]
    histories = {}
    for name, solver, run_specs in jobs:
        smoothed, hist, run = _run(args, mesh, solver, run_specs, args.steps, args.projection,
                                   curve=CURVE_POINTS)
        histories[name] = hist
        rows.append({"run": name, "solver": solver,
                     "minimises": "energy" if solver in RELAX_SOLVERS else run_specs[0], **run,
                     **{c: _value(crits[c], smoothed) for c in specs},
                     **_check_row(args, smoothed)})
    _make_folder(args, out)
    files = _compare_figures(args, histories, specs, out, plot, plt)
    io.write_history({f"{r}/{k}": v for r, h in histories.items() for k, v in h.items()},
                     _written(args, out / "histories.npz"))
    _table(rows, _written(args, out / "comparison.csv"), _written(args, out / "comparison.md"))
    files += [str(out / f) for f in ("comparison.csv", "comparison.md", "histories.npz")]
    summary = {**info, "runs": rows, "files": files}
    if skipped:
        summary["skipped"] = [f"{name}: angle is larger-is-smoother; minimise '-1*angle' to "
                              "maximise it" for name, _, _ in skipped]
    return summary


def _check_row(args, mesh) -> dict:
    if args.no_check:
        return {}
    if args.labels is not None:
        m = _label_measure(mesh)
        return {k: m[k] for k in ("vertices_outside_simplex", "label_inclusion_wrong")}
    m = _measure(mesh)
    v = m["inclusion_violations"]
    return {"vertices_outside_simplex": m["vertices_outside_simplex"],
            "inclusion_violations": None if v is None else sum(v)}


def _compare_figures(args, histories, specs, out, plot, plt) -> list[str]:
    """Each criterion's suboptimality (against the best value any run reached) against the
    steps and the seconds: one panel per criterion, one line per run that records it."""
    files = []
    for x in ("step", "time"):
        grid = {c: runs for c in specs if (runs := {r: h for r, h in histories.items()
                                                    if c in h and (x == "step" or "time" in h)})}
        if not grid:
            continue
        axes = plot.convergence(grid, against=x, y="suboptimality")
        name = "convergence.png" if x == "step" else "convergence_time.png"
        axes.flat[0].figure.savefig(_written(args, out / name), dpi=150, bbox_inches="tight")
        plt.close(axes.flat[0].figure)
        files.append(str(out / name))
    return files


def _ball(n: int) -> np.ndarray:
    g = np.indices((n, n, n)).astype(float)
    return 1 - np.sqrt(((g - (n - 1) / 2) ** 2).sum(0)) / (0.4 * n)  # a ball, radius 0.4 n


def _cmd_demo(args) -> dict:
    import matplotlib.pyplot as plt

    import dmtjax
    from dmtjax import io, plot

    n = args.size
    if n < 3:
        raise CommandError(f"--size must be at least 3, got {n}")
    out = _check_output(args.output, folder=True)
    dens = _ball(n)
    with _stage(args, "extract"):
        mesh = dmtjax.extract_volume(dens, t_in=0.0)
    points = np.indices(dens.shape).reshape(3, -1).T.astype(float)
    labels = dmtjax.segment(dens.ravel(), 0.0)
    smoothed, hist, run = _run(args, mesh, "relax", ["vector", "energy"], 100, curve=100)
    with _stage(args, "check"):
        summary = {
            "data": f"ball of radius {0.4 * n:g} on a {n}^3 lattice",
            **_measure(mesh, points, labels),
            "ball_volume": 4 / 3 * np.pi * (0.4 * n) ** 3,
            "smoothed": {"solver": "relax (Jacobi, exact projection)", **run,
                         **{f"{k}_{i}": float(hist[k][j]) for k in ("vector", "energy")
                            for i, j in (("start", 0), ("end", -1))},
                         **_measure(smoothed, points, labels)},
        }
    files = {"demo.obj": mesh, "demo_smoothed.obj": smoothed}
    _make_folder(args, out)
    with _stage(args, "write and render"):
        for name, m in files.items():
            io.write_mesh(m, _written(args, out / name))
        fig = plot.before_after_3d(mesh, smoothed, titles=(
            f"DMT surface of a ball, {n}³", "after 100 relaxation steps"))
        fig.savefig(_written(args, out / "demo.png"), dpi=120, bbox_inches="tight")
        plt.close(fig)
    io.write_history(hist, _written(args, out / "demo_history.json"))
    names = [*files, "demo.png", "demo_history.json", "demo.json"]
    summary["files"] = [str(out / f) for f in names]
    _written(args, out / "demo.json").write_text(json.dumps(_plain(summary), indent=2) + "\n")
    return summary


# ------------------------------------------------------------------------------------------
# parser and main


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        raise _UsageError(f"{message} (see {self.prog} --help)")


class _UsageError(Exception):
    pass


def _check_labels_or_thresholds(args) -> None:
    """Thresholds for densities, none for a label map (``--labels``)."""
    given = [f"--{n.replace('_', '-')}" for n in ("t_in", "t_out", "t_max")
             if getattr(args, n) is not None]
    if args.labels is None and args.t_in is None:
        raise _UsageError("the following arguments are required: --t-in (or --labels for a "
                          "label map)")
    if args.labels is not None and given:
        raise _UsageError(f"--labels reads a label map, which takes no thresholds: drop "
                          f"{', '.join(given)}")


def _add_input(p):
    p.add_argument("input", metavar="IN", help="volume (.npy .npz .nii .nii.gz .png, a DICOM "
                   "folder) or points (.csv .ply, an (N, d+1) .npy)")
    t = ("a number, a percentile of the data such as 60%% (its value at 60%% of the "
         "sorted data), or otsu (Otsu's threshold)")
    p.add_argument("--t-in", type=_threshold, metavar="T",
                   help=f"inside where density >= T; T is {t} (required, but for --labels)")
    p.add_argument("--t-out", type=_threshold, metavar="T", help="outside where density <= T "
                   "(default: below t-in); in between is unknown; T as for --t-in")
    p.add_argument("--t-max", type=_threshold, metavar="T", help="outside again above T; T as "
                   "for --t-in")
    p.add_argument("--labels", type=_label_spec, nargs="?", const="all", metavar="L1,L2",
                   help="read IN as an integer label map (no thresholds) and extract the "
                   "walls between all its labels at once; the mesh holds each wall once with "
                   "its label pair (cell data 'labels'; .ply: labels_in, labels_out): all "
                   "walls, or given labels the walls of those labels, each label's closed "
                   "surface the walls with it on one side")
    p.add_argument("--input-kind", choices=("auto", "volume", "points"), default="auto",
                   help="how to read IN (default: by extension; an .npy of shape (N, 3) or "
                   "(N, 4) is points)")
    p.add_argument("--volume", type=int, metavar="K", help="the K-th volume (from 0) of a 4D "
                   "series")
    p.add_argument("--dtype", choices=("auto", "float32", "float64"), default="auto",
                   help="the precision a volume is read and smoothed in (default auto: the "
                   "file's own, float32 for values stored as float32 or as integers of up to "
                   "16 bits, else float64; see dmtjax.io.load_volume)")
    p.add_argument("--voxel-space", action="store_true", help="write the mesh in array "
                   "indices (voxel units) instead of the file's world coordinates (the "
                   "NIfTI affine, DICOM patient space, a PNG's picture axes)")
    p.add_argument("--no-check", action="store_true", help="skip the verification (topology, "
                   "vertices in simplices, point inclusion) of the result")


def _add_common(p):
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr "
                   "(default: bars on a terminal, else one line per phase)")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dmtjax", description="Dual Marching Tetrahedra surfaces of "
                     "densities and their constrained smoothing.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    kinds = {"choices": ("conforming", "fan"), "default": "conforming",
             "help": "surface to write (default: conforming, which keeps point inclusion)"}

    p = sub.add_parser("extract", help="extract the DMT surface and write it")
    _add_input(p)
    p.add_argument("-o", "--output", required=True, help="mesh file (.obj .ply .stl .vtk "
                   ".vtu; 2D also .csv .svg)")
    p.add_argument("--kind", **kinds)
    p.add_argument("--preview", metavar="PNG", help="also write a picture: a render and three "
                   "slices through the volume with the surface (2D: the curves on the image)")
    _add_common(p)

    solvers = ("relax, relax-gs (dmtjax.relax: Jacobi, Gauss-Seidel) or a solver of "
               f"dmtjax.optimize; known: {', '.join(_solver_names())}")
    crit_help = ("a criterion name or weighted sum (dmtjax.criteria.parse), e.g. 'energy', "
                 "'energy+0.1*data' (data uses t_iso = t-in) or '-1*angle'")
    p = sub.add_parser("smooth", help="extract, smooth, and write the smoothed surface")
    _add_input(p)
    p.add_argument("-o", "--output", required=True, help="mesh file, as for extract")
    p.add_argument("--solver", default="relax", help=f"{solvers} (default: relax)")
    p.add_argument("--criterion", default="energy", help=crit_help + "; relax records it, "
                   "an optimiser minimises it (sor: energy only; angle, larger when "
                   "smoother, as -1*angle) (default: energy)")
    p.add_argument("--steps", type=int, default=100, help="steps (relax) or at most steps "
                   "(optimisers) (default: 100)")
    p.add_argument("--projection", choices=("exact", "thesis"), default="exact",
                   help="relax: closest point, or the thesis' bounding (default: exact)")
    p.add_argument("--backend", choices=("auto", "cpu", "xla"), default="auto",
                   help="where the steps run: the compiled CPU pass where it can, else "
                   "JAX's loop (auto, default), or forced (see dmtjax.relax)")
    p.add_argument("--history", help="also write the per-step history (.json .npz)")
    p.add_argument("--kind", **kinds)
    p.add_argument("--preview", metavar="PNG", help="also write a picture of the smoothed "
                   "surface, as for extract")
    _add_common(p)

    p = sub.add_parser("compare", help="run several solvers; write a convergence figure and "
                       "a table")
    _add_input(p)
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--solvers", default="relax,relax-gs", help=f"comma-separated: {solvers} "
                   "(default: relax,relax-gs)")
    p.add_argument("--criteria", default="vector,energy", help="comma-separated criteria, "
                   "each " + crit_help + " (default: vector,energy)")
    p.add_argument("--steps", type=int, default=100, help="steps per run (default: 100); the "
                   f"figure and the history record about {CURVE_POINTS} of them")
    p.add_argument("--projection", choices=("exact", "thesis"), default="exact",
                   help="relax: closest point, or the thesis' bounding (default: exact)")
    p.add_argument("--backend", choices=("auto", "cpu", "xla"), default="auto",
                   help="where the steps run: the compiled CPU pass where it can, else "
                   "JAX's loop (auto, default), or forced (see dmtjax.relax)")
    _add_common(p)

    p = sub.add_parser("demo", help="extract a built-in ball, relax it 100 times; write "
                       "meshes, picture, summary")
    p.add_argument("-o", "--output", default=".", help="output folder (default: .)")
    p.add_argument("--size", type=int, default=32, help="lattice size (default: 32)")
    _add_common(p)
    return parser


def _plain(v):
    """JSON-ready: NumPy scalars and arrays to Python, NaN/inf to None."""
    if isinstance(v, dict):
        return {str(k): _plain(u) for k, u in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(u) for u in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _print_summary(summary: dict, prefix: str = "") -> None:
    for k, v in summary.items():
        if isinstance(v, dict):
            _print_summary(v, f"{prefix}{k}.")
        elif k == "runs":
            for r in v:
                print(f"{prefix + 'run':>28}: " + ", ".join(f"{a}={b}" for a, b in r.items()))
        else:
            print(f"{prefix + k:>28}: {v}")


COMMANDS = {"extract": _cmd_extract, "smooth": _cmd_smooth, "compare": _cmd_compare,
            "demo": _cmd_demo}


#: Options whose value may start with "-" (``--t-in -1e3``, ``--criterion -1*angle``), which
#: argparse would take for an option: they are joined as ``--t-in=-1e3`` first.
_SIGNED = ("--t-in", "--t-out", "--t-max", "--criterion", "--criteria")


def _joined(argv: list[str]) -> list[str]:
    out, i = [], 0
    while i < len(argv):
        if argv[i] in _SIGNED and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    argv = _joined([str(a) for a in (sys.argv[1:] if argv is None else argv)])
    try:
        args = _parser().parse_args(argv)
    except _UsageError as e:
        print(f"dmtjax: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)
    if args.command != "demo":
        try:
            _check_labels_or_thresholds(args)
        except _UsageError as e:
            print(f"dmtjax: error: {e} (see dmtjax {args.command} --help)", file=sys.stderr)
            return 2
    # Pictures without a display. Not imported here (a fifth of a second on every command,
    # most draw nothing): the backend for when a command imports it.
    if "matplotlib" in sys.modules:
        sys.modules["matplotlib"].use("Agg")
    else:
        os.environ["MPLBACKEND"] = "Agg"
    args.progress = None if args.quiet else "bars" if sys.stderr.isatty() else "lines"
    args.created = []  # what the command wrote, removed if it fails
    for name in ("voxel_space", "no_check", "preview", "labels"):
        args.__dict__.setdefault(name, None)
    error = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)  # ours, e.g. a padding-box surface
        try:
            summary = COMMANDS[args.command](args)
        except (CommandError, ValueError, OSError, ImportError) as e:
            error = e
        except BaseException:
            _remove(args.created)
            raise
    for w in caught:
        print(f"dmtjax: warning: {w.message}", file=sys.stderr)
    if error is not None:
        _remove(args.created)
        print(f"dmtjax: error: {error}", file=sys.stderr)
        return 1
    if caught:  # also in the summary, for those who read --json
        summary["warnings"] = [str(w.message) for w in caught]
    if args.json:
        print(json.dumps(_plain(summary)))
    else:
        _print_summary(_plain(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
