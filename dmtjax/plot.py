"""Figures with matplotlib: convergence curves, 2D curves on their tessellation, shaded 3D
meshes before and after smoothing, and volume slices with the surface's cross-section.

Every function draws into ``ax`` (or a new figure when ``ax`` is None) and returns the Axes
(or the Figure, for those that make several Axes), so the caller chooses the backend, the
size and the file: ``plot.convergence(h).figure.savefig("c.png", dpi=200)``. Coordinates are
labelled ``x``, ``y``, ``z`` for array axes 0, 1, 2 (as :func:`dmtjax.extract_volume` maps
them), with ``unit`` appended when given.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ._mesh import DualMesh
from .io import curves

_AXES = "xyz"


def _new_axes(ax, projection=None, size=(5, 5)):
    import matplotlib.pyplot as plt

    return plt.figure(figsize=size).add_subplot(projection=projection) if ax is None else ax


def _label(axis: int, unit: str | None) -> str:
    return _AXES[axis] + (f" ({unit})" if unit else "")


# ------------------------------------------------------------------------------------------
# convergence


#: Line styles of the runs in a convergence plot, in turn: colour, dash and marker all
#: change, so that runs stay apart in grey print and where curves overlap.
_STYLES = [dict(color=c, ls=ls, marker=m, markevery=0.1, ms=4) for c, ls, m in zip(
    ["#1b6ca8", "#d1495b", "#2e8b57", "#edae49", "#6a4c93", "#00798c", "#8c564b", "#444444"],
    ["-", "--", "-.", ":", "-", "--", "-.", ":"], ["o", "s", "^", "D", "v", "P", "X", "*"])]
_Y = ("value", "suboptimality", "residual", "gap")


def _history(run) -> Mapping:
    """A run's history: a :class:`dmtjax.Result`'s ``.history``, or the mapping itself."""
    return run.history if hasattr(run, "history") else run


def _is_group(value) -> bool:
    """Whether ``value`` is a group of runs (name -> run) rather than one run's history."""
    if hasattr(value, "history") or not isinstance(value, Mapping) or not value:
        return False
    return all(hasattr(v, "history") or isinstance(v, Mapping) for v in value.values())


def convergence(histories: Mapping, x: str = "step", ax=None, log: bool = True, *,
                key: str | None = None, against: str | None = None, y: str = "value",
                best: float | str | None = None):
    """Several runs' convergence in one labelled plot (one line per run), or a grid.

    Args:
        histories: run name -> :class:`dmtjax.Result` or its ``history`` (criterion name
            -> per-record values). For a grid, panel title (e.g. a criterion) -> such a
            mapping: one panel per entry, in a row, with one legend for all of them.
        x: ``"step"`` (the history's ``step`` key, the recorded steps; the index into
            the history where there is none) or ``"time"`` (the history's ``time`` key,
            in seconds; every run needs it). ``against`` is the same, by another name.
        ax: the Axes to draw into (default: a new figure; for a grid, one Axes per panel).
        log: a logarithmic value axis (needs positive values; with
            ``y="suboptimality"`` the points at 0, the best run's last, are left out).
        key: the criterion to plot (for each panel of a grid: its title, where the runs
            have it); may be left out when the runs share only one (besides ``time``,
            ``step`` and the solvers' diagnostics).
        y: ``"value"`` (the criterion), ``"suboptimality"`` (the criterion minus a
            reference ``f*``, see ``best``), ``"residual"`` or ``"gap"`` (the
            stationarity residual and the Frank-Wolfe gap that every run records).
        best: ``f*`` for ``y="suboptimality"``: None, the best (least) value any run
            recorded; ``"bound"``, the best Frank-Wolfe lower bound ``objective - gap``
            of the runs whose objective is the plotted criterion (a true lower bound
            where the criterion is convex, as ``energy``); or a number.

    Returns:
        The Axes, with ``len(histories)`` lines and a legend outside the data (right of
        it); for a grid, the array ``(1, panels)`` of Axes.
    """
    against = x if against is None else against
    if against not in ("step", "time") or x not in ("step", "time"):
        raise ValueError(f"x must be 'step' or 'time', got {against!r}")
    if x != "step" and x != against:
        raise ValueError(f"x={x!r} and against={against!r} disagree: give one of them")
    if y not in _Y:
        raise ValueError(f"y must be one of {', '.join(map(repr, _Y))}, got {y!r}")
    if not histories:
        raise ValueError("histories is empty: nothing to plot")
    if _is_group(next(iter(histories.values()))):
        return _grid(histories, against, ax, log, key, y, best)
    series, ylabel = _series(histories, against, log, key, y, best)
    new = ax is None
    ax = _new_axes(ax, size=(7, 4))
    _draw(ax, series, against, ylabel, log)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    if new:
        ax.figure.tight_layout()
    return ax


def _grid(groups, against, axes, log, key, y, best):
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups) + 1.5, 4),
                                 squeeze=False)
    axes = np.asarray(axes, dtype=object).reshape(1, -1)
    if axes.size != len(groups):
        raise ValueError(f"{len(groups)} panels need {len(groups)} Axes, got {axes.size}")
    styles, handles = {}, {}
    for ax, (title, runs) in zip(axes.flat, groups.items()):
        if not _is_group(runs):
            raise ValueError(f"panel {title!r} is not a mapping of run name -> history")
        k = key if key is not None else title if all(
            title in _history(r) for r in runs.values()) else None
        series, ylabel = _series(runs, against, log, k, y, best)
        for name, *_ in series:  # one style per run name across the panels
            styles.setdefault(name, _STYLES[len(styles) % len(_STYLES)])
        for line in _draw(ax, series, against, ylabel, log, styles):
            handles.setdefault(line.get_label(), line)
        ax.set_title(title)
    fig = axes.flat[0].figure
    fig.tight_layout(rect=(0, 0, 1 - 1.5 / fig.get_size_inches()[0], 1))
    fig.legend(handles.values(), handles.keys(), loc="center left", frameon=False,
               bbox_to_anchor=(1 - 1.45 / fig.get_size_inches()[0], 0.5))
    return axes


def _series(histories, against, log, key, y, best):
    """``[(name, x values, y values), ...]`` and the value axis' label."""
    histories = {name: _history(run) for name, run in histories.items()}
    diagnostics = {"time", "step", "objective", "residual", "gap", "step_size"}
    if y in ("residual", "gap"):
        key = y
    shared = set.intersection(*(set(h) for h in histories.values())) - diagnostics
    if key is None:
        if len(shared) != 1:
            raise ValueError(f"the runs share the criteria {sorted(shared)}: pass key= to "
                             "choose one" if shared else "the runs share no criterion")
        (key,) = shared
    series = []
    for name, h in histories.items():
        if key not in h:
            raise ValueError(f"run {name!r} has no {key!r} (has: {', '.join(h)})")
        v = np.asarray(h[key], np.float64).reshape(-1)
        if against == "time":
            if "time" not in h:
                raise ValueError(f"run {name!r} has no 'time' in its history: use x='step'")
            t = np.asarray(h["time"], np.float64).reshape(-1)
            if t.shape != v.shape:
                raise ValueError(f"run {name!r}: 'time' has {len(t)} values, {key!r} {len(v)}")
        else:
            t = np.asarray(h["step"]).reshape(-1) if "step" in h else np.arange(len(v))
        series.append((name, t, v))
    label = key + (" (degrees)" if key == "angle" else "")
    if y == "suboptimality":
        ref = _reference(histories, key, best)
        series = [(name, t, v - ref) for name, t, v in series]
        label = f"{key} - {key}*"
        if log:  # the best run reaches 0: its last points are left out, not an error
            series = [(name, t, np.where(v > 0, v, np.nan)) for name, t, v in series]
    elif log:
        for name, _, v in series:
            if not np.all(v[np.isfinite(v)] > 0):
                raise ValueError(f"run {name!r}: {key!r} has values <= 0; a log axis needs "
                                 "positive values (pass log=False)")
    return series, label


def _reference(histories, key, best) -> float:
    """``f*`` of ``y="suboptimality"`` (see :func:`convergence`)."""
    if best is None:
        return float(min(np.nanmin(np.asarray(h[key], np.float64)) for h in histories.values()))
    if best == "bound":
        bounds = [np.nanmax(np.asarray(h["objective"], np.float64) - np.asarray(h["gap"]))
                  for h in histories.values() if {"objective", "gap"} <= set(h)
                  and np.array_equal(np.asarray(h["objective"]), np.asarray(h[key]))]
        if not bounds:
            raise ValueError(f"best='bound' needs a run whose objective is {key!r}, with its "
                             "Frank-Wolfe gap recorded")
        return float(max(bounds))
    if isinstance(best, (int, float)) and np.isfinite(best):
        return float(best)
    raise ValueError(f"best must be None, 'bound' or a finite number, got {best!r}")


def _draw(ax, series, against, ylabel, log, styles=None) -> list:
    lines = []
    for i, (name, t, v) in enumerate(series):
        style = styles[name] if styles else _STYLES[i % len(_STYLES)]
        lines += ax.plot(t, v, lw=1.5, label=name, **style)
    if log:
        ax.set_yscale("log")
    ax.set(xlabel="step" if against == "step" else "time (s)", ylabel=ylabel)
    ax.grid(True, which="both", alpha=0.3)
    return lines


# ------------------------------------------------------------------------------------------
# 2D


def points_2d(points, labels, ax=None, *, size: float = 8):
    """Labelled points: inside filled black, outside hollow grey, unknown grey crosses."""
    p, lab = np.asarray(points, np.float64), np.asarray(labels)
    if p.ndim != 2 or p.shape[1] != 2 or lab.shape != (len(p),):
        raise ValueError(f"points must be (N, 2) with N labels, got {p.shape} and {lab.shape}")
    ax = _new_axes(ax)
    ax.scatter(*p[lab == 1].T, s=size, c="k", label="inside", zorder=3)
    ax.scatter(*p[lab == 0].T, s=size, facecolors="none", edgecolors="0.45", label="outside",
               zorder=3)
    if np.any(lab < 0):
        ax.scatter(*p[lab < 0].T, s=size, marker="x", c="0.6", label="unknown", zorder=3)
    ax.set(xlabel="x", ylabel="y", aspect="equal")
    return ax


def tessellation_2d(mesh: DualMesh, ax=None, **style):
    """The active triangles of a 2D mesh (``triplot``), those the curve passes through."""
    if mesh.dim != 2:
        raise ValueError(f"tessellation_2d is for 2D meshes, got a {mesh.dim}D mesh")
    ax = _new_axes(ax)
    s = np.asarray(mesh.simplices, np.float64).reshape(-1, 2)
    if len(s):
        corners, tri = np.unique(s, axis=0, return_inverse=True)
        ax.triplot(corners[:, 0], corners[:, 1], tri.reshape(-1, 3),
                   **{"color": "0.75", "lw": 0.6, **style})
    ax.set(xlabel="x", ylabel="y", aspect="equal")
    return ax


def curves_2d(mesh: DualMesh, ax=None, *, points=None, labels=None, kind: str = "fan",
              title=None, **style):
    """The curves of a 2D mesh (:func:`dmtjax.io.curves`), optionally over the labelled
    points (:func:`points_2d`). One line per curve; ``style`` goes to ``ax.plot``."""
    ax = _new_axes(ax)
    if points is not None and labels is not None:
        points_2d(points, labels, ax)
    style = {"color": "C3", "lw": 1.2, **style}
    for i, line in enumerate(curves(mesh, kind)):
        ax.plot(*line.T, **(style if i == 0 else {**style, "label": None}))
    ax.set(xlabel="x", ylabel="y", aspect="equal")
    if title:
        ax.set_title(title)
    return ax


def before_after_2d(before: DualMesh, after: DualMesh, ax=None, *, points=None, labels=None,
                    kind: str = "conforming", title=None):
    """A 2D mesh before and after smoothing, on its tessellation and labelled points.

    The tessellation (grey), the points (when given), the curve before (dashed) and after
    (red), with a legend. ``before`` and ``after`` must share their topology.
    """
    if before.dim != 2 or after.dim != 2:
        raise ValueError("before_after_2d is for 2D meshes")
    if np.shape(before.positions) != np.shape(after.positions):
        raise ValueError(f"before and after differ: {np.shape(before.positions)} vs "
                         f"{np.shape(after.positions)} positions")
    ax = tessellation_2d(before, ax)
    if points is not None and labels is not None:
        points_2d(points, labels, ax)
    curves_2d(before, ax, kind=kind, color="0.35", ls="--", lw=1.0, label="before")
    curves_2d(after, ax, kind=kind, color="C3", lw=1.6, label="after")
    ax.legend(frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    if title:
        ax.set_title(title)
    return ax


# ------------------------------------------------------------------------------------------
# 3D


def mesh_3d(mesh: DualMesh, ax=None, *, kind: str = "fan", color="#8fb3d9", title=None,
            unit: str | None = None):
    """A shaded render of a 3D mesh's surface (one Poly3DCollection), equal axes.

    Faces are lit by their normals (the surface is oriented outwards) from the camera's
    direction at the time of drawing (``ax.elev``, ``ax.azim``), slightly raised. ``kind``
    as in :func:`dmtjax.surface`.
    """
    import matplotlib.colors
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if mesh.dim != 3:
        raise ValueError(f"mesh_3d is for 3D meshes, got a {mesh.dim}D mesh")
    ax = _new_axes(ax, projection="3d")
    pts, tri = mesh.surface(kind=kind)
    if len(tri):
        p = pts[tri]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        # lit from the camera (and a little from above), so no face the viewer sees is black
        el, az = np.radians(ax.elev), np.radians(ax.azim)
        eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        light = (eye + [0, 0, 0.5]) / np.linalg.norm(eye + [0, 0, 0.5])
        shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
        base = np.array(matplotlib.colors.to_rgb(color))
        ax.add_collection3d(Poly3DCollection(p, facecolors=shade[:, None] * base,
                                             edgecolors="none"))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set(xlim=(c[0] - r, c[0] + r), ylim=(c[1] - r, c[1] + r), zlim=(c[2] - r, c[2] + r))
    ax.set(xlabel=_label(0, unit), ylabel=_label(1, unit), zlabel=_label(2, unit))
    ax.set_box_aspect((1, 1, 1))
    if title:
        ax.set_title(title)
    return ax


def before_after_3d(before: DualMesh, after: DualMesh, *, kind: str = "fan",
                    titles=("before", "after"), unit: str | None = None):
    """Two shaded renders side by side (:func:`mesh_3d`); returns the Figure."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(10, 5))
    for i, (m, t) in enumerate(zip((before, after), titles)):
        mesh_3d(m, fig.add_subplot(1, 2, i + 1, projection="3d"), kind=kind, title=t,
                unit=unit)
    fig.tight_layout()
    return fig


def _per_axis(name, v, d):
    a = np.asarray(v, np.float64)
    a = np.full(d, float(a)) if a.ndim == 0 else a
    if a.shape != (d,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite number or {d} numbers, got {v!r}")
    return a


def section(mesh: DualMesh, axis: int, value: float, kind: str = "conforming") -> np.ndarray:
    """The intersection of a 3D surface with the plane ``coordinate[axis] == value``.

    Returns ``(s, 2, 2)`` line segments in the two other coordinates (in increasing axis
    order), one per triangle of :func:`dmtjax.surface` that crosses the plane. A point on
    the plane counts as above it, so a triangle that only touches the plane gives none.
    Each crossing point is interpolated along its edge in a fixed direction, so the two
    triangles of an edge give the same point and the section of a closed surface is made
    of closed polygons.
    """
    if mesh.dim != 3:
        raise ValueError(f"section is for 3D meshes, got a {mesh.dim}D mesh")
    pts, tri = mesh.surface(kind=kind)
    above = pts[:, axis] >= value
    side = above[tri]
    cut = tri[side.any(axis=1) & ~side.all(axis=1)]
    e0, e1 = cut, np.roll(cut, -1, axis=1)  # the three edges of each triangle,
    a, b = np.minimum(e0, e1), np.maximum(e0, e1)  # in index order: neighbours agree exactly
    crosses = above[a] != above[b]
    pa, pb = pts[a], pts[b]
    da, db = pa[..., axis], pb[..., axis]
    w = np.where(crosses, (value - da) / np.where(crosses, db - da, 1.0), 0.0)
    p = pa + w[..., None] * (pb - pa)
    first_two = np.argsort(~crosses, axis=1, kind="stable")[:, :2]  # exactly two cross
    seg = np.take_along_axis(p, first_two[..., None], axis=1)
    return np.delete(seg, axis, axis=2)


def slice(volume, mesh: DualMesh, axis: int, index: int, ax=None, *, spacing=1.0, origin=0.0,
          kind: str = "conforming", unit: str | None = None, cmap="gray"):
    """One slice of a 3D volume with the surface's cross-section on it.

    Shows ``volume`` at ``index`` along ``axis`` (``imshow``, voxel centres at the lattice
    points ``origin + index * spacing`` as in :func:`dmtjax.extract_volume`, the first
    remaining axis horizontal) and the intersection of the surface's triangles with that
    plane (:func:`section`) as red line segments.

    Returns:
        The Axes: one image, one LineCollection of the segments, and a colour bar.
    """
    from matplotlib.collections import LineCollection

    vol = np.asarray(volume, np.float64)
    if vol.ndim != 3:
        raise ValueError(f"volume must be a 3D array, got shape {vol.shape}")
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    if not 0 <= index < vol.shape[axis]:
        raise ValueError(f"index must be in [0, {vol.shape[axis]}) on axis {axis}, got {index}")
    spacing, origin = _per_axis("spacing", spacing, 3), _per_axis("origin", origin, 3)
    u, v = (k for k in range(3) if k != axis)
    img = np.take(vol, index, axis=axis)  # (n_u, n_v)
    ext = []
    for k in (u, v):
        ext += [origin[k] - spacing[k] / 2, origin[k] + (vol.shape[k] - 0.5) * spacing[k]]
    ax = _new_axes(ax)
    im = ax.imshow(img.T, origin="lower", extent=ext, cmap=cmap, interpolation="nearest")
    ax.figure.colorbar(im, ax=ax, label="density", shrink=0.8)
    value = origin[axis] + index * spacing[axis]
    segs = section(mesh, axis, value, kind)
    ax.add_collection(LineCollection(segs, colors="C3", linewidths=1.2, label="surface"))
    ax.set(xlabel=_label(u, unit), ylabel=_label(v, unit), aspect="equal",
           title=f"{_AXES[axis]} = {value:g}" + (f" {unit}" if unit else ""))
    return ax


def preview(mesh: DualMesh, volume=None, affine=None, *, title: str | None = None):
    """A picture to check a result without a mesh viewer; returns the Figure.

    3D: a shaded render (:func:`mesh_3d`) and, with ``volume``, three orthogonal slices
    through the middle of the surface (:func:`slice`), drawn in voxel indices ``i, j, k``
    with the surface mapped back there by the inverse of ``affine``. 2D: the curves on the
    image, both in the mesh's coordinates (the image's pixels drawn through ``affine``).

    Args:
        mesh: the mesh, in the coordinates ``affine`` maps voxel indices to.
        volume: the densities it was extracted from (``None``: the render or curves only).
        affine: ``(d+1, d+1)`` voxel-to-world matrix (``None``: the identity).
        title: the figure's title.
    """
    import matplotlib.pyplot as plt

    from ._extraction.affine import check_affine, mapped

    d = mesh.dim
    a = np.eye(d + 1) if affine is None else check_affine(affine, d)
    if volume is not None and np.ndim(volume) != d:
        raise ValueError(f"volume must be {d}D like the mesh, got shape {np.shape(volume)}")
    if d == 2:
        fig, ax = plt.subplots(figsize=(6, 5))
        if volume is not None:
            img = np.asarray(volume, np.float64)
            corners = np.indices(np.add(img.shape, 1)).astype(float) - 0.5
            xy = np.einsum("ab,bij->aij", a[:2, :2], corners) + a[:2, 2, None, None]
            im = ax.pcolormesh(xy[0], xy[1], img, cmap="gray", shading="flat")
            fig.colorbar(im, ax=ax, label="density", shrink=0.8)
        curves_2d(mesh, ax, kind="conforming", color="C3", lw=1.4)
    else:
        n = 1 if volume is None else 4
        fig = plt.figure(figsize=(4.2 * n, 4.2))
        mesh_3d(mesh, fig.add_subplot(1, n, 1, projection="3d"), title="surface")
        if volume is not None:
            vol = np.asarray(volume, np.float64)
            vmesh = mapped(mesh, np.linalg.inv(a))
            pts = vmesh.surface()[0]
            middle = np.rint((pts.min(axis=0) + pts.max(axis=0)) / 2).astype(int)
            for axis in range(3):
                index = int(np.clip(middle[axis], 0, vol.shape[axis] - 1))
                ax = slice(vol, vmesh, axis, index, fig.add_subplot(1, n, 2 + axis))
                u, v = (k for k in range(3) if k != axis)
                ax.set(xlabel=f"{'ijk'[u]} (voxels)", ylabel=f"{'ijk'[v]} (voxels)",
                       title=f"slice {'ijk'[axis]} = {index}")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_png(fig, path, dpi: int = 100):
    """Save ``fig`` as a PNG with a 256-colour palette (small files for shaded renders),
    close it, and return the path."""
    import io
    from pathlib import Path

    import matplotlib.pyplot as plt
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    buf.seek(0)
    Image.open(buf).convert("RGB").quantize(256).save(path, optimize=True)
    return path
