"""What the experiments' run scripts share (imported by path: they run as scripts)."""

import importlib.metadata
import os
import platform

import jax


def environment(*packages: str) -> dict:
    """The machine, JAX's backend and the versions of jax, numpy, dmtjax and ``packages``:
    the ``environment`` entry of each experiment's ``summary.json``."""
    versions = {p: importlib.metadata.version(p) for p in ("jax", "numpy", "dmtjax", *packages)}
    return {"python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count(), "backend": jax.default_backend(), **versions}
