"""Smoothing solvers: each keeps every vertex in its simplex at every step."""

from .base import AbstractSolver as AbstractSolver
from .base import Problem as Problem
from .fista import FISTA as FISTA
from .lbfgs import BFGS as BFGS
from .pgd import PGD as PGD
from .pgd import ProjectedGradientDescent as ProjectedGradientDescent
from .relax import SOR as SOR
from .relax import Relax as Relax
