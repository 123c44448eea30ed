import os

import jax
import pytest
from hypothesis import settings

# Accuracy is tested in float64; dmtjax itself never turns this on globally.
jax.config.update("jax_enable_x64", True)

# The fuzz suite's size (tests/test_property.py): "dmtjax" by default, the same examples
# every run and within a minute; "long" for long runs of new random examples, by
# --hypothesis-profile=long or DMTJAX_HYPOTHESIS=long.
settings.register_profile("dmtjax", max_examples=100, deadline=None, derandomize=True)
settings.register_profile("long", max_examples=2000, deadline=None)
settings.load_profile(os.environ.get("DMTJAX_HYPOTHESIS", "dmtjax"))


# The files that take longest (compiling most), slowest first: with each file on one
# worker (below), the workers take files in this order as they become free, so that the
# long files start early and the two workers finish at about the same time; the other
# files follow in collection order. The second and third, which extract nothing, keep the
# second worker in JAX while the first compiles numba's extraction and CPU-pass kernels
# into its cache (from a cold cache, as in CI, both workers would otherwise compile the
# same kernels at the same time).
SLOWEST_FIRST = ("test_optimize.py", "test_project.py", "test_prepared.py",
                 "test_property.py", "test_relax.py", "test_host.py",
                 "test_differentiation.py", "test_fill.py", "test_criteria.py",
                 "test_shard.py", "test_labels.py", "test_extract.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # (stable)


@pytest.hookimpl(optionalhook=True)  # (no such hook without pytest-xdist)
def pytest_xdist_make_scheduler(config, log):
    """With ``-n`` (the README runs 2 workers) and no ``--dist`` given, each file's tests
    run on one worker: a module's fixtures (the child processes of test_shard.py and
    test_user_process.py, the QP references) are built once, and its tests reuse one
    another's compiled loops, instead of both workers compiling the same ones. Files are
    handed out in the collection's order (SLOWEST_FIRST), not by their number of tests."""
    if config.getvalue("dist") == "load" and not any(
            a.startswith(("--dist", "-d")) for a in config.invocation_params.args):
        from xdist.scheduler import LoadFileScheduling

        config.option.loadscopereorder = False
        return LoadFileScheduling(config, log)
    return None
