"""dmtjax: the Dual Marching Tetrahedra surface and its constrained, differentiable smoothing."""

from ._mesh import DualMesh as DualMesh
from ._extract import extract as extract, extract_volume as extract_volume
from ._segment import segment as segment
from ._surface import edge_points as edge_points, surface as surface
from ._topology import (
    boundary_edges as boundary_edges,
    components as components,
    euler_characteristic as euler_characteristic,
    inside_surface as inside_surface,
    is_closed as is_closed,
    is_manifold as is_manifold,
    point_inclusion as point_inclusion,
    signed_volume as signed_volume,
    vertices_in_simplices as vertices_in_simplices,
)
from ._project import barycentric as barycentric, project as project
from ._loop import Result as Result
from ._problem import PreparedMesh as PreparedMesh, prepare as prepare
from ._relax import relax as relax
from . import criteria as criteria
from ._optimize import optimize as optimize
from . import io as io, plot as plot, solvers as solvers
