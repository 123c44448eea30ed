"""Stage 5: smoothness criteria and energies (the thesis ch. 5, and more)."""
