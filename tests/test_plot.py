import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import ball, conforming_with_every_facet_point  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

import dmtjax  # noqa: E402
from dmtjax import plot  # noqa: E402


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


def moved(mesh, t=0.5):
    """The mesh with every vertex moved towards corner 0 of its simplex (still inside)."""
    s = np.asarray(mesh.simplices)
    return mesh.with_positions((1 - t) * np.asarray(mesh.positions) + t * s[:, 0])


@pytest.fixture(scope="module")
def disc():
    dens, _ = ball(10, d=2)
    g = np.indices(dens.shape).reshape(2, -1).T.astype(float)
    return dmtjax.extract_volume(dens, t_in=0.0), g, dmtjax.segment(dens.ravel(), 0.0)


@pytest.fixture(scope="module")
def ball3():
    dens, radius = ball(8)
    return dens, radius, dmtjax.extract_volume(dens, t_in=0.0)


def assert_draws_the_curves(drawn, mesh):
    """The drawn polylines are, as a set of points and segments, the mesh's curves with
    every facet point (``helpers``' plain loops): each drawn point is a reference point,
    each reference segment lies on a drawn one (a facet point left out of the drawing
    lies on the segment it would split), each drawn segment on a reference one."""
    pts, cells = conforming_with_every_facet_point(mesh)
    ref = pts[cells]
    segs = np.concatenate([np.stack([ln[:-1], ln[1:]], axis=1) for ln in drawn])

    def off(q, s):  # the distance of each point q to the nearest segment of s
        a, b = s[None, :, 0], s[None, :, 1]
        t = np.clip(((q[:, None] - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0, 1)
        return np.linalg.norm(q[:, None] - (a + t[..., None] * (b - a)), axis=-1).min(1)

    points = np.concatenate(drawn)
    assert np.abs(points[:, None] - pts[None]).max(-1).min(1).max() < 1e-12
    assert off(np.concatenate([ref[:, 0], ref.mean(1), ref[:, 1]]), segs).max() < 1e-9
    assert off(segs.mean(1), ref).max() < 1e-9


def section_by_loops(pts, tri, axis, value):
    """Brute force: each triangle's crossing with the plane, edge by edge (a point on the
    plane counts as above), as its two points in the other coordinates."""
    out = []
    for t in tri:
        p = pts[t]
        cross = []
        for i in range(3):
            a, b = p[i], p[(i + 1) % 3]
            if (a[axis] >= value) != (b[axis] >= value):
                cross.append(a + (value - a[axis]) / (b[axis] - a[axis]) * (b - a))
        if cross:
            assert len(cross) == 2
            out.append(np.delete(np.array(cross), axis, axis=1))
    return np.array(out)


def same_segments(a, b):
    """Two (s, 2, 2) segment sets, equal up to order and direction."""
    def canon(s):
        s = np.array([sorted(map(tuple, seg)) for seg in np.asarray(s).round(9)])
        return s[np.lexsort(s.reshape(len(s), -1).T[::-1])]
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(canon(a), canon(b), atol=1e-9)


def saved(fig, tmp_path, name="f.png"):
    fig.savefig(tmp_path / name, dpi=50)
    return (tmp_path / name).stat().st_size > 0


HISTORIES = {
    "jacobi": {"energy": np.array([4.0, 2.0, 1.5, 1.2]), "vector": np.ones(4)},
    "fista": {"energy": np.array([4.0, 1.0, 0.9]), "vector": np.ones(3),
              "time": np.array([0.0, 0.5, 0.75])},
}


def test_convergence_one_line_per_run(tmp_path):
    ax = plot.convergence(HISTORIES, key="energy")
    lines = ax.get_lines()
    assert len(lines) == 2
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["jacobi", "fista"]
    np.testing.assert_array_equal(lines[0].get_xdata(), np.arange(4))
    np.testing.assert_array_equal(lines[1].get_ydata(), HISTORIES["fista"]["energy"])
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "step"
    assert saved(ax.figure, tmp_path)


def test_convergence_against_time():
    ax = plot.convergence({"fista": HISTORIES["fista"]}, x="time", log=False, key="energy")
    (line,) = ax.get_lines()
    np.testing.assert_array_equal(line.get_xdata(), HISTORIES["fista"]["time"])
    assert ax.get_xlabel() == "time (s)" and ax.get_yscale() == "linear"


@pytest.mark.parametrize("kwargs, problem", [
    ({"key": "energy", "x": "time"}, "run 'jacobi' has no 'time'"),
    ({}, "pass key="),
    ({"key": "area"}, "has no 'area'"),
    ({"key": "energy", "x": "wall"}, "x must be"),
])
def test_convergence_bad_requests(kwargs, problem):
    with pytest.raises(ValueError, match=problem):
        plot.convergence(HISTORIES, **kwargs)


def test_convergence_log_needs_positive_values():
    with pytest.raises(ValueError, match="log axis needs positive"):
        plot.convergence({"a": {"e": np.array([1.0, 0.0])}})
    with pytest.raises(ValueError, match="empty"):
        plot.convergence({})


RUNS = {  # as optimize records them: the objective also under the criterion's name
    "relax": {"step": np.array([0, 10, 20]), "energy": np.array([5.0, 3.0, 2.5]),
              "objective": np.array([5.0, 3.0, 2.5]), "gap": np.array([4.0, 1.5, 1.0]),
              "residual": np.array([1.0, 0.1, 0.05]), "time": np.array([0.0, 0.1, 0.2])},
    "sor": {"step": np.array([0, 10]), "energy": np.array([5.0, 2.0]),
            "objective": np.array([5.0, 2.0]), "gap": np.array([4.0, 0.25]),
            "residual": np.array([1.0, 1e-3]), "time": np.array([0.0, 0.3])},
}


def test_convergence_suboptimality_against_the_best_value():
    ax = plot.convergence(RUNS, y="suboptimality", key="energy")
    relax, sor = ax.get_lines()
    np.testing.assert_array_equal(relax.get_ydata(), [3.0, 1.0, 0.5])  # f* = 2 (sor's last)
    np.testing.assert_array_equal(sor.get_ydata(), [3.0, np.nan])  # 0: left out of the log
    assert ax.get_ylabel() == "energy - energy*"
    # The Frank-Wolfe bound: max over runs and records of objective - gap = 2 - 0.25.
    ax = plot.convergence(RUNS, y="suboptimality", key="energy", best="bound", log=False)
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), [3.25, 0.25])
    ax = plot.convergence(RUNS, y="suboptimality", key="energy", best=1.0, against="time")
    np.testing.assert_array_equal(ax.get_lines()[0].get_ydata(), [4.0, 2.0, 1.5])
    np.testing.assert_array_equal(ax.get_lines()[1].get_xdata(), [0.0, 0.3])
    with pytest.raises(ValueError, match="needs a run whose objective"):
        plot.convergence({"a": {"energy": np.ones(2)}}, y="suboptimality", best="bound")


def test_convergence_residual_gap_and_results():
    res = dmtjax.Result(None, RUNS["sor"], 10, "converged")
    ax = plot.convergence({"relax": RUNS["relax"], "sor": res}, y="residual")
    np.testing.assert_array_equal(ax.get_lines()[1].get_ydata(), RUNS["sor"]["residual"])
    assert ax.get_ylabel() == "residual"
    ax = plot.convergence(RUNS, y="gap", log=False)
    np.testing.assert_array_equal(ax.get_lines()[0].get_ydata(), RUNS["relax"]["gap"])
    with pytest.raises(ValueError, match="y must be"):
        plot.convergence(RUNS, y="energy")


def test_convergence_legend_outside_and_distinct_styles():
    many = {f"run {i}": {"e": np.array([2.0, 1.0])} for i in range(5)}
    ax = plot.convergence(many)
    styles = {(ln.get_color(), ln.get_linestyle(), ln.get_marker()) for ln in ax.get_lines()}
    assert len(styles) == 5
    ax.figure.canvas.draw()
    legend = ax.get_legend().get_window_extent()
    assert legend.x0 >= ax.get_window_extent().x1  # right of the data, not over it


def test_convergence_grid_of_criteria_and_solvers():
    grid = {"energy": RUNS, "vector": {
        "relax": {"step": np.array([0, 10]), "vector": np.array([0.5, 0.3])},
        "fista": {"step": np.array([0, 10]), "vector": np.array([0.5, 0.2])}}}
    axes = plot.convergence(grid, y="suboptimality", log=False)
    assert axes.shape == (1, 2) and [a.get_title() for a in axes.flat] == ["energy", "vector"]
    np.testing.assert_allclose(axes[0, 1].get_lines()[0].get_ydata(), [0.3, 0.1])
    # relax keeps its style across the panels; one legend for the figure, three runs
    assert axes[0, 0].get_lines()[0].get_color() == axes[0, 1].get_lines()[0].get_color()
    (legend,) = axes[0, 0].figure.legends
    assert [t.get_text() for t in legend.get_texts()] == ["relax", "sor", "fista"]


def test_2d_points_tessellation_and_curves(disc, tmp_path):
    mesh, points, labels = disc
    after = moved(mesh)
    ax = plot.before_after_2d(mesh, after, points=points, labels=labels)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["inside", "outside", "before", "after"]
    triplot = ax.get_lines()[:2]  # triplot: the edges, then the (invisible) markers
    corners = {tuple(p) for p in np.asarray(mesh.simplices).reshape(-1, 2)}
    xy = np.column_stack([triplot[0].get_xdata(), triplot[0].get_ydata()])
    assert {tuple(p) for p in xy[~np.isnan(xy[:, 0])]} == corners
    curve_lines = ax.get_lines()[2:]
    assert len(curve_lines) == 2 * mesh.n_rings
    n = mesh.n_rings  # before's curves, then after's
    assert_draws_the_curves([ln.get_xydata() for ln in curve_lines[:n]], mesh)
    assert_draws_the_curves([ln.get_xydata() for ln in curve_lines[n:]], after)
    assert len(ax.collections) == 2  # inside and outside points
    assert saved(ax.figure, tmp_path)


def test_2d_rejects_3d_meshes(ball3):
    with pytest.raises(ValueError, match="2D"):
        plot.tessellation_2d(ball3[2])
    with pytest.raises(ValueError, match="2D"):
        plot.before_after_2d(ball3[2], ball3[2])


def test_3d_before_and_after(ball3, tmp_path):
    _, _, mesh = ball3
    fig = plot.before_after_3d(mesh, moved(mesh), unit="mm")
    assert saved(fig, tmp_path)  # 3D collections project their paths when drawn
    assert len(fig.axes) == 2
    n_tri = len(dmtjax.surface(mesh, kind="fan")[1])
    for ax, title in zip(fig.axes, ("before", "after")):
        (coll,) = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
        assert len(coll.get_paths()) == n_tri
        assert ax.get_title() == title and ax.get_xlabel() == "x (mm)"


@pytest.mark.parametrize("z", [3.3, 3.0])  # between lattice planes, and on one
def test_section_is_closed_and_on_the_sphere(ball3, z):
    dens, radius, mesh = ball3
    c = (dens.shape[0] - 1) / 2
    segs = plot.section(mesh, 2, z)
    assert len(segs) > 0
    # Closed polygons: every crossing point ends an even number of segments (exactly two
    # off the lattice planes; on one, the section touches itself at points on the plane).
    _, counts = np.unique(segs.reshape(-1, 2), axis=0, return_counts=True)
    assert np.all(counts == 2) if z == 3.3 else np.all(counts % 2 == 0)
    # The surface lies within one lattice cell of the sphere: so does its section.
    r_plane = np.sqrt(radius**2 - (z - c) ** 2)
    r = np.linalg.norm(segs.reshape(-1, 2) - c, axis=1)
    assert np.all(np.abs(r - r_plane) < np.sqrt(3))


def test_slice_draws_the_image_and_the_section(ball3, tmp_path):
    dens = ball3[0]
    spacing, origin = (0.5, 1.0, 2.0), (1.0, 2.0, 3.0)
    mesh = dmtjax.extract_volume(dens, t_in=0.0, spacing=spacing, origin=origin)
    ax = plot.slice(dens, mesh, axis=0, index=4, spacing=spacing, origin=origin, unit="mm")
    (im,) = ax.images
    np.testing.assert_array_equal(im.get_array(), dens[4].T)
    assert im.get_extent() == [1.5, 9.5, 2.0, 18.0]  # voxel centres at 2 + j, 3 + 2 k
    (lines,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    same_segments(lines.get_segments(), section_by_loops(*mesh.surface(), 0, 3.0))  # 1 + 4/2
    assert ax.get_xlabel() == "y (mm)" and ax.get_ylabel() == "z (mm)"
    assert ax.get_title() == "x = 3 mm"
    assert saved(ax.figure, tmp_path)


@pytest.mark.parametrize("kwargs, problem", [
    ({"axis": 3, "index": 0}, "axis must be"),
    ({"axis": 0, "index": 8}, "index must be in"),
    ({"axis": 0, "index": 0, "spacing": (1, 2)}, "spacing must be"),
])
def test_slice_bad_requests(ball3, kwargs, problem):
    dens, _, mesh = ball3
    with pytest.raises(ValueError, match=problem):
        plot.slice(dens, mesh, **kwargs)
    with pytest.raises(ValueError, match="3D array"):
        plot.slice(dens[0], mesh, 0, 0)


def test_preview_slices_a_world_mesh_in_voxels(tmp_path):
    dens, _ = ball(6)
    affine = np.diag([-2.0, 1.0, 0.5, 1.0])  # a flip and unequal voxel sizes
    affine[:3, 3] = [10, 0, -3]
    world = dmtjax.extract_volume(dens, t_in=0.0, affine=affine)
    voxel = dmtjax.extract_volume(dens, t_in=0.0)
    fig = plot.preview(world, dens, affine, title="t")
    render, slices = fig.axes[0], fig.axes[1::2]  # each slice has a colour bar after it
    assert len(slices) == 3 and len(render.collections) == 1
    for axis, ax in enumerate(slices):  # the voxel-space mesh's section, by plain loops
        (segs,) = [c for c in ax.collections if isinstance(c, LineCollection)]
        assert ax.get_title() == f"slice {'ijk'[axis]} = 2"  # the middle: index 2 of 0..5
        same_segments(segs.get_segments(), section_by_loops(*voxel.surface(), axis, 2.0))
    fig.savefig(tmp_path / "p.png")


def test_preview_2d_draws_the_image_through_the_affine(disc):
    dens, _ = ball(10, d=2)
    affine = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 9.0], [0.0, 0.0, 1.0]])  # a PNG's
    mesh = dmtjax.extract_volume(dens, t_in=0.0, affine=affine)
    ax = plot.preview(mesh, dens, affine).axes[0]
    (mesh_img,) = ax.collections
    x, y = mesh_img.get_coordinates()[..., 0], mesh_img.get_coordinates()[..., 1]
    assert (x.min(), x.max(), y.min(), y.max()) == (-0.5, 9.5, -0.5, 9.5)
    (line,) = ax.lines
    assert_draws_the_curves([line.get_xydata()], mesh)
