"""The runtime model: images composed from the precomputed terms and the parameters
(paper eqs. 3–9, ``compose``), and the objective O of eq. 2 that compares their
histograms with a photograph's, batched over the search's individuals with the κ_a
linear search (``objective``; its OpenCL histogram kernels in ``objective_cl`` and
``objective_kernels.cl``).

Callers import the two modules: ``from ..core.model import compose as model, objective``.
"""
