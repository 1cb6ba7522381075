"""The precompute (paper §4.3): per-pixel terms of eqs. 5–9 on a (g, σ_t) grid, its
NumPy and OpenCL kernels (``backends``) and the content-keyed disk cache (``cache``)."""
