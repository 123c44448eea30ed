"""Solver objects for :func:`dmtjax.optimize` (``solver=dmtjax.solvers.FISTA(...)``)."""

from ._optimize import SOLVERS as _SOLVERS
from ._solver import BFGS as BFGS
from ._solver import FISTA as FISTA
from ._solver import PGD as PGD
from ._solver import SOR as SOR
from ._solver import AbstractSolver as AbstractSolver
from ._solver import Problem as Problem
from ._solver import ProjectedGradientDescent as ProjectedGradientDescent
from ._solver import Relax as Relax

#: The solver names :func:`dmtjax.optimize` accepts.
NAMES = tuple(_SOLVERS)
