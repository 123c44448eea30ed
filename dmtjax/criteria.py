"""Smoothness criteria and smoothing energies: ``dmtjax.criteria.angle(x, mesh)`` etc.; their
names (:func:`names`, :func:`get`, :func:`register`, the one place a criterion is added) and
weighted sums written as text (:func:`parse`: ``"energy + 0.1*data"``).

See :mod:`dmtjax._criteria.terms` and ``docs/criteria.md`` for the formulas.
"""

from ._criteria.terms import Energy as Energy
from ._criteria.terms import Term as Term
from ._criteria.terms import angle as angle
from ._criteria.terms import area as area
from ._criteria.terms import bending as bending
from ._criteria.terms import data as data
from ._criteria.terms import energy as energy
from ._criteria.terms import get as get
from ._criteria.terms import iso_points as iso_points
from ._criteria.terms import laplacian as laplacian
from ._criteria.terms import names as names
from ._criteria.terms import parse as parse
from ._criteria.terms import parse_terms as parse_terms
from ._criteria.terms import register as register
from ._criteria.terms import term as term
from ._criteria.terms import vector as vector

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
    "parse",
    "parse_terms",
    "register",
    "term",
    "vector",
]
