"""dmtjax: the Dual Marching Tetrahedra surface and its constrained, differentiable smoothing.

The public names below are imported on first use (PEP 562), so that ``import dmtjax`` and
the command line's ``--help`` do not import JAX; ``dmtjax.extract_volume`` etc. behave as
plain re-exports.
"""

from typing import TYPE_CHECKING

#: Public name -> the module that defines it (a submodule itself where the name is one).
_EXPORTS = {
    "DualMesh": "._mesh",
    "extract": "._extract",
    "extract_volume": "._extract",
    "segment": "._segment",
    "edge_points": "._surface",
    "surface": "._surface",
    "boundary_edges": "._topology",
    "components": "._topology",
    "corner_points": "._topology",
    "euler_characteristic": "._topology",
    "inside_surface": "._topology",
    "is_closed": "._topology",
    "is_manifold": "._topology",
    "measure": "._topology",
    "point_inclusion": "._topology",
    "signed_volume": "._topology",
    "vertices_in_simplices": "._topology",
    "barycentric": "._project",
    "project": "._project",
    "Result": "._loop",
    "PreparedMesh": "._problem",
    "prepare": "._problem",
    "shard": "._shard",
    "relax": "._relax",
    "optimize": "._optimize",
    "criteria": ".criteria",
    "io": ".io",
    "plot": ".plot",
    "solvers": ".solvers",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    import importlib

    if name not in _EXPORTS:
        raise AttributeError(f"module 'dmtjax' has no attribute {name!r}")
    module = importlib.import_module(_EXPORTS[name], __name__)
    value = module if module.__name__ == f"{__name__}.{name}" else getattr(module, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:
    from . import criteria as criteria
    from . import io as io
    from . import plot as plot
    from . import solvers as solvers
    from ._extract import extract as extract
    from ._extract import extract_volume as extract_volume
    from ._loop import Result as Result
    from ._mesh import DualMesh as DualMesh
    from ._optimize import optimize as optimize
    from ._problem import PreparedMesh as PreparedMesh
    from ._problem import prepare as prepare
    from ._project import barycentric as barycentric
    from ._project import project as project
    from ._relax import relax as relax
    from ._segment import segment as segment
    from ._shard import shard as shard
    from ._surface import edge_points as edge_points
    from ._surface import surface as surface
    from ._topology import boundary_edges as boundary_edges
    from ._topology import components as components
    from ._topology import corner_points as corner_points
    from ._topology import euler_characteristic as euler_characteristic
    from ._topology import inside_surface as inside_surface
    from ._topology import is_closed as is_closed
    from ._topology import is_manifold as is_manifold
    from ._topology import measure as measure
    from ._topology import point_inclusion as point_inclusion
    from ._topology import signed_volume as signed_volume
    from ._topology import vertices_in_simplices as vertices_in_simplices
