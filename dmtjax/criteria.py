"""Smoothness criteria and smoothing energies: ``dmtjax.criteria.angle(x, mesh)`` etc.

See :mod:`dmtjax._criteria` and ``docs/criteria.md`` for the formulas.
"""

from ._criteria import Energy as Energy
from ._criteria import Term as Term
from ._criteria import angle as angle
from ._criteria import area as area
from ._criteria import bending as bending
from ._criteria import data as data
from ._criteria import energy as energy
from ._criteria import get as get
from ._criteria import iso_points as iso_points
from ._criteria import laplacian as laplacian
from ._criteria import names as names
from ._criteria import term as term
from ._criteria import vector as vector

__all__ = [
    "Energy",
    "Term",
    "angle",
    "area",
    "bending",
    "data",
    "energy",
    "get",
    "iso_points",
    "laplacian",
    "names",
    "term",
    "vector",
]
