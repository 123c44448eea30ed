"""dmtjax.shard on 4 simulated CPU devices, against the same runs on one device.

JAX fixes its device count when it starts, so the sharded runs happen in one child
process (``XLA_FLAGS=--xla_force_host_platform_device_count=4``, float64). The child
prints what it measured as JSON; the tests here check it. The one-device runs in the child
(``jax.devices()[:1]`` implicitly: plain meshes are not sharded) are the references.
"""

import os

import pytest
from helpers import child_result

CHILD = r"""
import glob, json, os, re, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
sys.path.insert(0, sys.argv[1])
from helpers import ball
import dmtjax

rho, _ = ball(12)
mesh = dmtjax.extract_volume(rho, t_in=0.0)
sm = dmtjax.shard(mesh)
lay = sm.layout
out = {"devices": len(jax.devices()), "n": mesh.n_vertices, "pad": lay.pad,
       "owner_counts": np.bincount(lay.owner(), minlength=4).tolist(),
       "positions_equal": bool(np.array_equal(np.asarray(sm.positions), mesh.positions))}

def diff(a, b):
    return float(np.max(np.abs(np.asarray(a.mesh.positions) - np.asarray(b.mesh.positions))))

runs = {
    "jacobi": lambda m: dmtjax.relax(m, 15, record=("vector",)),
    "gauss-seidel": lambda m: dmtjax.relax(m, 15, schedule="gauss-seidel", record=()),
    "sor": lambda m: dmtjax.optimize(m, "energy", solver="sor", max_steps=25, tol=0.0,
                                     record=()),
    "fista": lambda m: dmtjax.optimize(m, "energy", solver="fista", max_steps=25, tol=0.0,
                                       record=()),
}
out["halo_before"] = getattr(lay, "_halo", None) is not None
for name, f in runs.items():
    one, many = f(mesh), f(sm)
    out[name] = {"diff": diff(one, many), "moved": float(np.max(np.abs(
                     np.asarray(one.mesh.positions) - mesh.positions))),
                 "steps": [one.steps, many.steps],
                 "devices": len(many.mesh.positions.sharding.device_set),
                 "sharded_type": type(many.mesh).__name__}
    # Jacobi runs by the explicit halo exchange (HaloJacobi), built on first use.
    out[name]["halo"] = getattr(lay, "_halo", None) is not None
    if "vector" in one.history:  # a mean over the vertices: the padding must not count
        out[name]["vector"] = [np.asarray(one.history["vector"]).tolist(),
                               np.asarray(many.history["vector"]).tolist()]
    if "objective" in one.history:
        out[name]["objective"] = [float(one.history["objective"][-1]),
                                  float(many.history["objective"][-1])]
    if name == "fista":  # the all-gathers in the step of its compiled loop (the newest)
        dumped = glob.glob(os.environ["DUMP"] + "/*jit__run*after_optimizations.txt")
        text = open(max(dumped)).read()
        out[name]["step_all_gathers"] = len(re.findall(
            r"all-gather(?:-start)?\(.*op_name=\"jit\(_run\)/while/body/while/body/", text))

# What the sharded runs put on the devices: the prepared internal mesh.
placed = dmtjax.prepare(lay.internal).device_mesh()
out["internal_shards"] = [s.data.shape[0] for s in placed.neighbors.addressable_shards]
out["internal_devices"] = len(placed.simplices.sharding.device_set)

# The internal mesh on its own (plain, one device): padding rows stay where they are.
inner = dmtjax.relax(lay.internal.with_positions(lay.internal.positions.copy()), 15,
                     record=())
x = np.asarray(inner.mesh.positions)
ref = np.asarray(runs["jacobi"](mesh).mesh.positions)
out["padding_moved"] = float(np.max(np.abs(x[mesh.n_vertices:] - np.asarray(
    lay.internal.positions)[mesh.n_vertices:]))) if lay.pad else 0.0
out["internal_vs_user"] = float(np.max(np.abs(x[:mesh.n_vertices] - ref[lay.order])))

# Gradients through relax with respect to the start positions.
w = np.random.default_rng(0).normal(size=mesh.positions.shape)
def loss(m):
    return lambda x0: jnp.sum(w * dmtjax.relax(m.with_positions(x0), 5, record=()).mesh.positions)
# (Under jax.jit: one compilation each of the loop and its gradient, not two.)
g1 = jax.jit(jax.grad(loss(mesh)))(jnp.asarray(mesh.positions))
g4 = jax.jit(jax.grad(loss(sm)))(jnp.asarray(mesh.positions))
out["grad"] = {"diff": float(jnp.max(jnp.abs(g1 - g4))), "norm": float(jnp.max(jnp.abs(g1)))}
print("RESULT" + json.dumps(out))
"""


@pytest.fixture(scope="module")
def child(tmp_path_factory):
    dump = tmp_path_factory.mktemp("hlo")  # XLA's optimised programs, read by the child
    return child_result(CHILD, env={**os.environ, "JAX_PLATFORMS": "cpu", "DUMP": str(dump),
                                    "XLA_FLAGS": "--xla_force_host_platform_device_count=4 "
                                    f"--xla_dump_to={dump} --xla_dump_hlo_as_text"})


def test_layout(child):
    """4 devices, no device with more than 30% of the vertices, the internal arrays split
    by rows, the user's order unchanged."""
    assert child["devices"] == 4
    assert sum(child["owner_counts"]) == child["n"]
    assert max(child["owner_counts"]) <= 0.3 * child["n"]
    assert child["internal_shards"] == [(child["n"] + child["pad"]) // 4] * 4
    assert child["internal_devices"] == 4
    assert (child["n"] + child["pad"]) % 4 == 0
    assert child["positions_equal"]


@pytest.mark.parametrize("name", ["jacobi", "gauss-seidel"])
def test_relax_equal_to_one_device(child, name):
    """float64 to 1e-10, on positions that moved (the comparison is not vacuous)."""
    r = child[name]
    assert r["moved"] > 0.05
    assert r["diff"] <= 1e-10
    assert r["devices"] == 4 and r["sharded_type"] == "ShardedMesh"
    if name == "jacobi":  # by the explicit halo exchange, built for this run
        assert r["halo"] and not child["halo_before"]
    if "vector" in r:  # the recorded criterion, a mean over the real vertices
        assert r["vector"][1] == pytest.approx(r["vector"][0], rel=1e-12, abs=0)


@pytest.mark.parametrize("name", ["sor", "fista"])
def test_optimize_equal_to_one_device(child, name):
    """The same number of steps, positions to 1e-8 (reductions may sum in another order)."""
    r = child[name]
    assert r["steps"][0] == r["steps"][1] == 25
    assert r["moved"] > 0.05
    assert r["diff"] <= 1e-8
    a, b = r["objective"]
    assert abs(a - b) <= 1e-10 * abs(a)
    assert r["devices"] == 4


def test_fista_step_gathers_the_positions_only(child):
    """A sharded FISTA step all-gathers once: the positions, for the neighbour gather.
    (The one-device loop materialises its projection by a scatter, which XLA's SPMD
    partitioner turned into two more all-gathers, of its indices and values.)"""
    assert child["fista"]["step_all_gathers"] == 1


def test_padding_stays_and_internal_order(child):
    """The padded internal mesh, relaxed on its own: padding rows do not move, and real
    rows are the one-device result renumbered by the layout's order."""
    assert child["pad"] > 0  # the mesh was chosen so that padding is exercised
    assert child["padding_moved"] == 0.0
    assert child["internal_vs_user"] <= 1e-10


def test_gradient_through_sharded_relax(child):
    g = child["grad"]
    assert g["norm"] > 0.1
    assert g["diff"] <= 1e-10


def test_a_layout_is_of_its_arrays_only():
    """A sharded mesh whose densities (or any array but the positions) were replaced runs
    as the mesh it now is, not as the layout's (one device, in this process)."""
    import equinox as eqx
    import numpy as np
    from helpers import ball

    import dmtjax

    dens, _ = ball(8)
    mesh = dmtjax.extract_volume(dens, t_in=0.0)
    sharded = dmtjax.shard(mesh)
    layout = sharded.layout
    assert layout.lays_out(sharded) and layout.lays_out(sharded.with_positions(
        np.asarray(mesh.positions)))
    other = eqx.tree_at(lambda m: m.densities, sharded, np.asarray(mesh.densities) + 0.25)
    assert not layout.lays_out(other)
    crit = dmtjax.criteria.term("data", t_iso=0.0)
    want = dmtjax.optimize(eqx.tree_at(lambda m: m.densities, mesh, other.densities), crit,
                           max_steps=5, record=(), tol=0.0)
    got = dmtjax.optimize(other, crit, max_steps=5, record=(), tol=0.0)
    np.testing.assert_allclose(np.asarray(got.mesh.positions),
                               np.asarray(want.mesh.positions), rtol=0, atol=1e-12)
