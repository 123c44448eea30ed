"""The thesis' smoothing (5.2): move each vertex to its neighbours' centroid, project it
back into its simplex, k times (after Gibson's constrained Surface Nets)."""

from __future__ import annotations

from collections.abc import Callable

from .._mesh import DualMesh
from .loop import Result, auto_record_every, objective_as
from .optimize import Job, check_count, recorded_terms, run
from .problem import MARGIN, PreparedMesh
from .solvers import Relax


def relax(
    mesh: DualMesh | PreparedMesh,
    iterations: int = 100,
    *,
    schedule: str = "jacobi",
    projection: str = "exact",
    relaxation: float = 1.0,
    margin: float = MARGIN,
    record=("vector", "energy"),
    record_every: int | None = None,
    callback: Callable[[int, dict], None] | None = None,
    backend: str = "auto",
) -> Result:
    """Constrained relaxation: each vertex to its neighbours' centroid, then into its simplex.

    Per iteration, ``x <- P(x + relaxation * (centroid - x))``, where the centroid is the mean
    of the vertex's neighbours across active facets (2 in 2D, 3 or 4 in 3D, fewer at an open
    boundary; a vertex without neighbours stays) and ``P`` projects into the vertex's own
    simplex with every barycentric coordinate ``>= margin``.

    This is :func:`dmtjax.optimize` with the solver ``Relax(schedule, relaxation,
    projection)`` and no stopping test: exactly ``iterations`` steps, in one compiled loop.
    With the Jacobi schedule the loop runs on the mesh padded to a size class
    (:mod:`dmtjax._smoothing.buckets`): meshes of nearby sizes share one compilation, and the
    positions are those of the unpadded run, bit for bit.

    Args:
        mesh: the dual mesh (its positions are the start), or a
            :func:`dmtjax.prepare`-d one. Preparation (projection tables, colouring) and
            compilation are paid on the first call for a mesh and reused after.
        iterations: the number of iterations k.
        schedule: ``"jacobi"``: all vertices at once from the previous positions (the
            thesis); ``"gauss-seidel"``: in place, one colour class of the dual graph at a
            time (red-black where it is bipartite, as on every lattice mesh; see
            ``neighbours.colouring``). With ``projection="exact"`` and relaxation 1
            that is exact block-coordinate descent on the energy criterion, which
            therefore never increases.
        projection: ``"exact"`` (closest point) or ``"thesis"`` (the thesis' bounding,
            see :func:`dmtjax.project`).
        relaxation: the factor omega: in (0, 1] for Jacobi, (0, 2) for Gauss-Seidel
            (VTK's relaxation factor; 1 is the thesis).
        margin: the barycentric margin, ``0 <= margin < 1/(d+1)`` (default ``MARGIN`` =
            1e-3).
        record: names of criteria (see :mod:`dmtjax.criteria`) recorded in the history
            besides the energy (the objective, always recorded).
        record_every: record every this many iterations (and at 0 and at the end); the
            default (None) records every 20 iterations, or about 10 times in a longer
            run, which keeps the history to a small part of the run's time. ``1`` records
            every iteration.
        callback: ``callback(step, values)``, called on the host at every record with the
            recorded values (for progress bars).
        backend: where the steps run: ``"auto"`` (default), the compiled CPU pass
            (``"cpu"``, :mod:`dmtjax._smoothing.cpu`) wherever it can run and JAX's default device
            is the CPU, else JAX's compiled loop (``"xla"``: any device, differentiation,
            sharding, every solver and criterion); ``"cpu"`` or ``"xla"`` force one
            (``"cpu"`` raises a ValueError where it cannot run: a traced run, the thesis
            projection, a sharded mesh).
            ``Result.backend`` says which ran; the two agree bit for bit where their
            arithmetic is the same (orthoschemes; to rounding on general simplices).

    Returns:
        :class:`Result`: ``.mesh`` smoothed, ``.history`` with ``step``, ``time``, each
        recorded criterion and, as :func:`dmtjax.optimize`'s (the same code), the energy
        it descends as ``objective`` (and ``energy``), ``residual``, ``gap`` and
        ``step_size`` (omega). Computed in the dtype of ``mesh.positions`` (float16 as
        float32, any byte order as native; float64 input runs with JAX's x64 enabled for
        the duration of the call). Differentiable: gradients
        flow through the unrolled iterations (``mesh.with_points`` for the input points,
        also on a padded volume, whose padding corners stay fixed). Reverse mode
        (``jax.grad``) runs them in checkpointed segments of ``ceil(sqrt(k))``
        iterations (:func:`dmtjax._smoothing.loop.checkpointed`): it keeps the state at
        each segment's start and one segment's intermediates at a time, O(sqrt(k))
        (about ``2 sqrt(k)`` iterations' worth) instead of O(k), and pays one more
        forward pass (and where the segment does not divide ``k``, fewer than a segment
        of iterations computed and discarded: one copy of the iteration to compile).
        Composes with ``jax.jit`` and ``jax.vmap`` of a function of the positions, points
        or densities (the mesh's topology closed over, concrete): a traced run takes the
        XLA loop, and its history's ``time`` is NaN.
    """
    iterations = check_count("iterations", iterations)
    solver = Relax(schedule=schedule, relaxation=relaxation, projection=projection)
    # The energy is the objective's record, not a second evaluation.
    terms = tuple((name, t) for name, t in recorded_terms(record) if name != "energy")
    every = auto_record_every(iterations) if record_every is None else record_every
    job = Job(None, solver, iterations, None, margin, terms, every,
              objective_as("energy", callback), backend)
    return run(mesh, job).objective_as("energy")
