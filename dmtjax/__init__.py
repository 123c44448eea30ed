"""dmtjax: the Dual Marching Tetrahedra surface and its constrained, differentiable smoothing.

The package follows the pipeline (``docs/architecture.md``): ``_extraction`` (segmentation,
tessellation, the dual mesh), ``_smoothing`` (projection, solvers, the backends' loops),
``terms``, ``_verification`` (topology, inclusion, conforming surfaces), ``_files``;
the public API is flat, here.

The import block under ``TYPE_CHECKING`` is the one export list: it is what type checkers
read, and :func:`__getattr__` reads it too, importing each name on first use (PEP 562), so
that ``import dmtjax`` and the command line's ``--help`` do not import JAX.
"""

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from . import criteria as criteria
    from . import io as io
    from . import plot as plot
    from . import solvers as solvers
    from ._extraction.extract import extract as extract
    from ._extraction.extract import extract_labels as extract_labels
    from ._extraction.extract import extract_volume as extract_volume
    from ._extraction.segment import segment as segment
    from ._extraction.segment import threshold as threshold
    from ._mesh import DualMesh as DualMesh
    from ._smoothing.loop import Result as Result
    from ._smoothing.optimize import optimize as optimize
    from ._smoothing.problem import PreparedMesh as PreparedMesh
    from ._smoothing.problem import prepare as prepare
    from ._smoothing.project import barycentric as barycentric
    from ._smoothing.project import project as project
    from ._smoothing.relax import relax as relax
    from ._smoothing.shard import shard as shard
    from ._verification.surface import edge_points as edge_points
    from ._verification.surface import surface as surface
    from ._verification.topology import boundary_edges as boundary_edges
    from ._verification.topology import components as components
    from ._verification.topology import corner_points as corner_points
    from ._verification.topology import euler_characteristic as euler_characteristic
    from ._verification.topology import inside_surface as inside_surface
    from ._verification.topology import is_closed as is_closed
    from ._verification.topology import is_manifold as is_manifold
    from ._verification.topology import label_inclusion as label_inclusion
    from ._verification.topology import measure as measure
    from ._verification.topology import point_inclusion as point_inclusion
    from ._verification.topology import signed_volume as signed_volume
    from ._verification.topology import vertices_in_simplices as vertices_in_simplices


def _exports() -> dict[str, tuple[str, str | None]]:
    """Public name -> (module, attribute or None for a submodule), read from the block above."""
    import ast
    from pathlib import Path

    tree = ast.parse(Path(__file__).read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If))
    out = {}
    for node in block.body:
        for alias in node.names:
            if node.module is None:
                out[alias.asname or alias.name] = ("." + alias.name, None)
            else:
                out[alias.asname or alias.name] = ("." * node.level + node.module, alias.name)
    return out


_EXPORTS = _exports()
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    import importlib

    if name not in _EXPORTS:
        raise AttributeError(f"module 'dmtjax' has no attribute {name!r}")
    module, attribute = _EXPORTS[name]
    module = importlib.import_module(module, __name__)
    value = module if attribute is None else getattr(module, attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
