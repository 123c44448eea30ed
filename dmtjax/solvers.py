"""Solver objects for :func:`dmtjax.optimize` (``solver=dmtjax.solvers.FISTA(...)``)."""

from ._smoothing.optimize import SOLVERS as _SOLVERS
from ._smoothing.solvers import BFGS as BFGS
from ._smoothing.solvers import FISTA as FISTA
from ._smoothing.solvers import PGD as PGD
from ._smoothing.solvers import SOR as SOR
from ._smoothing.solvers import AbstractSolver as AbstractSolver
from ._smoothing.solvers import Problem as Problem
from ._smoothing.solvers import ProjectedGradientDescent as ProjectedGradientDescent
from ._smoothing.solvers import Relax as Relax

#: ``BFGS`` by what it is: limited-memory BFGS.
LBFGS = BFGS

#: The solver names :func:`dmtjax.optimize` accepts.
NAMES = tuple(_SOLVERS)
