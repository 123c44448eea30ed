"""Smoothing solvers: each keeps every vertex in its simplex at every step."""

from ._base import AbstractSolver as AbstractSolver
from ._base import Problem as Problem
from ._fista import FISTA as FISTA
from ._pgd import PGD as PGD
from ._pgd import ProjectedGradientDescent as ProjectedGradientDescent
from ._relax import SOR as SOR
from ._relax import Relax as Relax
from ._reparam import BFGS as BFGS
