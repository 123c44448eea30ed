"""Machine-level helpers: compiled kernels on all cores, float64 where asked."""
