"""Stage 4: vertex positions kept in their simplices; the solvers, the plan and the backends
(``cpu``: the compiled host pass; ``xla``: the JAX loop) that run them."""
