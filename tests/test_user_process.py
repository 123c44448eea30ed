"""dmtjax in a fresh process, as a user runs it: JAX's defaults (x64 off, so float32
throughout), no conftest, another hash seed and one numba thread.

The child runs the pipeline once per backend (extract_volume -> relax -> optimize ->
point_inclusion) on a float32 ball and extracts a float64 point cloud, and saves what it
got; the tests here check that against float64 references computed in this process (the
CPU pass's relaxation, an interior-point QP solver's optimum, the extraction here).
"""

import os

import numpy as np
import pytest
from helpers import ball, child_result, qp_energy_optimum

import dmtjax

CHILD = r"""
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
import jax
from helpers import ball, grid
import dmtjax

out = {"x64_after_import": bool(jax.config.jax_enable_x64)}
arrays = {}
pts = np.random.default_rng(4).random((2000, 3))
cloud = dmtjax.extract(pts, 0.3 - np.linalg.norm(pts - 0.5, axis=1), t_in=0.0)
for f in ("positions", "edges", "ring_vertices", "corners"):
    arrays["cloud_" + f] = np.asarray(getattr(cloud, f))

dens = ball(10)[0].astype(np.float32)
mesh = dmtjax.extract_volume(dens, t_in=0.0)
labels = dmtjax.segment(dens.ravel(), 0.0)
g = grid(dens.shape).astype(np.float32)
out["mesh_dtype"] = str(mesh.positions.dtype)
runs = {}
for backend in ("cpu", "xla"):
    runs["relax-" + backend] = dmtjax.relax(mesh, 30, backend=backend)
    runs["sor-" + backend] = dmtjax.optimize(mesh, "energy", solver="sor", backend=backend)
runs["default"] = dmtjax.optimize(mesh)  # SOR on the energy: the CPU pass
runs["fista"] = dmtjax.optimize(mesh, solver="fista")  # its CPU pass
for name, r in runs.items():
    arrays[name] = np.asarray(r.mesh.positions)
    out[name] = {"backend": r.backend, "steps": int(r.steps), "stop": r.stop,
                 "dtype": str(r.mesh.positions.dtype), "solver": r.solver,
                 "energy": float(r.history["energy"][-1]),
                 "inclusion": list(dmtjax.point_inclusion(r.mesh, g, labels))}
out["x64_after_runs"] = bool(jax.config.jax_enable_x64)
np.savez(sys.argv[2], **arrays)
print("RESULT" + json.dumps(out))
"""


@pytest.fixture(scope="module")
def child(tmp_path_factory):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    env.update(PYTHONHASHSEED="12345", NUMBA_NUM_THREADS="1", JAX_PLATFORMS="cpu")
    saved = tmp_path_factory.mktemp("user") / "runs.npz"
    return child_result(CHILD, saved, env=env), dict(np.load(saved))


@pytest.fixture(scope="module")
def ball10():
    dens, _ = ball(10)
    return dens, dmtjax.extract_volume(dens, t_in=0.0)


def test_x64_stays_off(child):
    """Importing dmtjax and running it on float32 never turns JAX's x64 mode on."""
    out, _ = child
    assert not out["x64_after_import"] and not out["x64_after_runs"]


def test_extraction_is_deterministic_across_processes(child):
    """The same points give the same arrays, bit for bit, in another process with another
    hash seed and thread count (no cache or state shared with this one)."""
    _, arrays = child
    pts = np.random.default_rng(4).random((2000, 3))
    here = dmtjax.extract(pts, 0.3 - np.linalg.norm(pts - 0.5, axis=1), t_in=0.0)
    for f in ("positions", "edges", "ring_vertices", "corners"):
        np.testing.assert_array_equal(np.asarray(getattr(here, f)), arrays["cloud_" + f])


def test_float32_relax_on_both_backends(child, ball10):
    """float32 in, float32 out; the two backends ran as asked and agree bit for bit
    (orthoschemes: the same arithmetic); both within float32 rounding of the float64
    relaxation (the CPU pass, here) and on the right side of every lattice point."""
    out, arrays = child
    dens, mesh = ball10
    assert out["mesh_dtype"] == "float32"
    want = np.asarray(dmtjax.relax(mesh, 30, record=(), backend="cpu").mesh.positions)
    assert np.abs(want - mesh.positions).max() > 0.05  # the positions moved
    for backend in ("cpu", "xla"):
        r = out["relax-" + backend]
        assert (r["backend"], r["dtype"], r["steps"]) == (backend, "float32", 30)
        np.testing.assert_allclose(arrays["relax-" + backend], want, rtol=0, atol=1e-5)
        assert r["inclusion"] == [0, 0]
    np.testing.assert_array_equal(arrays["relax-cpu"], arrays["relax-xla"])


def test_float32_optimize_reaches_the_qp_optimum(child, ball10):
    """SOR on both backends, the default optimize (SOR on the CPU) and FISTA (its CPU
    pass), each stopping by its default tolerance, reach in float32 the energy optimum of an
    independent float64 QP solver, to float32's rounding, inside their simplices and with
    every lattice point on its side."""
    out, arrays = child
    dens, mesh = ball10
    e_star = qp_energy_optimum(mesh, 1e-3)[0]
    assert out["default"]["solver"] == "SOR" and out["fista"]["solver"] == "FISTA"
    for name, backend in (("sor-cpu", "cpu"), ("sor-xla", "xla"), ("default", "cpu"),
                          ("fista", "cpu")):
        assert out[name]["stop"] == "converged", name
        r = out[name]
        assert (r["backend"], r["dtype"]) == (backend, "float32")
        assert abs(r["energy"] - e_star) <= 1e-6 * e_star, name
        assert r["inclusion"] == [0, 0]
        assert dmtjax.vertices_in_simplices(mesh.with_positions(arrays[name])).all()
