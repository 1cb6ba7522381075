"""The Henyey–Greenstein phase function: its value and the sampling of its angle.

One definition for the model (``model.compose``: the single-scattering phase at each
pixel) and the precompute's NumPy walk (``precompute.backends.numpy_walk``); the
OpenCL kernels (``precompute/backends/kernels.cl``: ``hg``, ``hg_sample_cos``) use the
same formulas in float32. Angles are cosines with cos θ = 1 forward scattering.
"""
from __future__ import annotations

import numpy as np

#: 1 / (4π), the isotropic phase function (1/sr)
INV_4PI = 1.0 / (4.0 * np.pi)


def hg_phase(cos_theta, g):
    """p(cos θ, g) = (1 − g²) / (4π (1 + g² − 2g cos θ)^{3/2}) in 1/sr, normalised over
    the sphere. cos_theta and g broadcast together (float64); |g| < 1."""
    g = np.asarray(g, dtype=np.float64)
    denom = np.maximum(1.0 + g * g - 2.0 * g * cos_theta, 1e-12)
    return (1.0 - g * g) * INV_4PI / (denom * np.sqrt(denom))


def sample_hg_cos(g: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """cos θ distributed as p(·, g), by inversion of its CDF: g and xi (uniform on
    [0, 1)) broadcast together → float64 in [−1, 1]; |g| < 1e-4 is sampled as isotropic."""
    g = np.asarray(g, np.float64)
    small = np.abs(g) < 1e-4
    gs = np.where(small, 1.0, g)
    s = (1.0 - gs * gs) / (1.0 - gs + 2.0 * gs * xi)
    c = (1.0 + gs * gs - s * s) / (2.0 * gs)
    return np.clip(np.where(small, 1.0 - 2.0 * xi, c), -1.0, 1.0)
