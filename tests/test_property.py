"""Random point sets with random labels: the surface is always closed, manifold, oriented
outwards and keeps every point on its side."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

import dmtjax


@st.composite
def labelled_points(draw, d):
    n = draw(st.integers(d + 6, 120))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    pts = rng.random((n, d))
    p_in = draw(st.floats(0.1, 0.9))
    dens = (rng.random(n) < p_in).astype(float)
    dens[ConvexHull(pts).vertices] = 0.0  # the hull is outside: the surface closes
    return pts, dens


@settings(max_examples=40, deadline=None)
@given(data=st.data(), d=st.sampled_from([2, 3]))
def test_random_labels(data, d):
    pts, dens = data.draw(labelled_points(d))
    mesh = dmtjax.extract(pts, dens, t_in=0.5)
    labels = dmtjax.segment(dens, 0.5)
    assert dmtjax.is_closed(mesh)
    assert dmtjax.is_manifold(mesh)
    assert dmtjax.point_inclusion(mesh, pts, labels) == (0, 0)
    if mesh.n_vertices:
        # Outwards: each component encloses a positive volume (area in 2D).
        assert dmtjax.signed_volume(mesh) > 0
        if d == 3:
            assert dmtjax.euler_characteristic(mesh) % 2 == 0
        else:
            assert all(line[0] == line[-1] for line in mesh.polylines())
