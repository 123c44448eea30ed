"""Solvers for :func:`dmtjax.optimize`: the solver objects (``solver=dmtjax.solvers.FISTA(...)``)
and the solver names (``solver="fista"``): :func:`names`, :func:`get`, and :func:`register`,
the one place a solver name is added."""

from ._smoothing.registry import get as get
from ._smoothing.registry import names as names
from ._smoothing.registry import register as register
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


def __getattr__(name: str):
    if name == "NAMES":  # the solver names, as names(): registered ones included
        return names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
