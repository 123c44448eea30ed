"""The solver registry: solver names -> factories of :class:`AbstractSolver` instances, the one
place a solver name is added (:func:`register`). :func:`dmtjax.optimize`'s ``solver=``, the
command line's ``--solver`` and ``--solvers`` and their help read it.

The library's solvers are imported on first use, so that :func:`names` (the command line's
``--help``) needs no JAX.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Callable


def _library(cls: str) -> Callable:
    """A factory of the library solver ``cls`` of :mod:`dmtjax._smoothing.solvers`, importing
    it when called."""

    def make():
        from . import solvers

        return getattr(solvers, cls)()

    return make


#: The solvers by name: the library's, then those added by :func:`register`. ``"lbfgs"``
#: names ``BFGS`` by what it is (limited-memory BFGS).
_REGISTRY: dict[str, Callable] = {
    "pgd": _library("PGD"),
    "fista": _library("FISTA"),
    "bfgs": _library("BFGS"),
    "lbfgs": _library("BFGS"),
    "relax": _library("Relax"),
    "sor": _library("SOR"),
}

#: A solver name: a letter or ``_``, then letters, digits, ``_``, ``-`` or ``.`` (no comma,
#: which separates the command line's ``--solvers``; no space).
NAME = re.compile(r"[A-Za-z_][\w.-]*")


def names() -> tuple[str, ...]:
    """The solver names: the library's, then the registered ones."""
    return tuple(_REGISTRY)


def register(name: str, factory) -> None:
    """Add a solver under ``name``: the one place a solver is added. From then on ``name``
    works wherever a solver name does: :func:`get`, ``dmtjax.optimize(mesh, solver=name)``,
    ``dmtjax smooth --solver name`` and ``dmtjax compare --solvers name`` through
    :func:`dmtjax.cli.main`.

    ``factory`` is a subclass of :class:`~dmtjax.solvers.AbstractSolver` whose fields all
    have defaults, a zero-argument callable returning an instance of one (e.g. ``lambda:
    dmtjax.solvers.SOR(relaxation=1.5)``), or an instance (solvers are immutable, so one
    instance serves every run). It is called once here, so that a factory that does not
    give a solver is refused now, not at the first run.

    A name is added once: a taken name (the library's or a registered one) is refused, so
    that no import can change what a name means to code that has read it.

    Raises:
        ValueError: if ``name`` does not start with a letter or ``_`` followed by letters,
            digits, ``_``, ``-`` or ``.``; is taken already; or ``factory`` does not give
            an ``AbstractSolver`` with no arguments.
    """
    from .solvers import AbstractSolver

    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise ValueError(f"a solver name must start with a letter or '_' followed by letters, "
                         f"digits, '_', '-' or '.', got {name!r}")
    if name == "auto":
        raise ValueError("the solver name 'auto' is reserved: optimize's own choice of "
                         "solver (dmtjax.optimize)")
    if name in _REGISTRY:
        raise ValueError(f"solver {name!r} exists already; known: {', '.join(_REGISTRY)}")
    if isinstance(factory, AbstractSolver):
        instance = factory
        factory = lambda: instance  # noqa: E731
    elif inspect.isclass(factory) and not issubclass(factory, AbstractSolver):
        raise ValueError(f"solver {name!r}: {factory.__name__} is not a subclass of "
                         "dmtjax.solvers.AbstractSolver")
    elif not callable(factory):
        raise ValueError(f"solver {name!r} must be an AbstractSolver subclass, instance or "
                         f"zero-argument factory, got {factory!r}")
    _checked(name, factory)
    _REGISTRY[name] = factory


def _checked(name: str, factory):
    """``factory()``, or a ValueError where it is not an ``AbstractSolver``."""
    from .solvers import AbstractSolver

    try:
        solver = factory()
    except TypeError as e:  # needs arguments (or an abstract class)
        raise ValueError(f"solver {name!r}: {factory!r} cannot be called without "
                         f"arguments: {e}") from None
    if not isinstance(solver, AbstractSolver):
        raise ValueError(f"solver {name!r}: its factory gave {type(solver).__name__}, not a "
                         "dmtjax.solvers.AbstractSolver")
    return solver


def get(name: str):
    """A solver instance of the name ``name`` (see :func:`names`), made by its factory.

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ValueError(f"unknown solver {name!r}; known: {', '.join(_REGISTRY)}")
    return _checked(name, _REGISTRY[name])


def resolve(solver):
    """``solver`` itself where it is an ``AbstractSolver`` instance, else :func:`get` of
    the name (:func:`dmtjax.optimize`'s ``solver=``)."""
    from .solvers import AbstractSolver

    if isinstance(solver, AbstractSolver):
        return solver
    if isinstance(solver, str) and solver in _REGISTRY:
        return get(solver)
    raise ValueError(f"unknown solver {solver!r}; use one of {', '.join(_REGISTRY)} or an "
                     "AbstractSolver instance")
