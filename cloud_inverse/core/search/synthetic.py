"""Analytic precomputed terms for a lumpy blob of cloud: a stand-in volume for the
optimiser tests and the experiments when no real precompute is at hand.

For a pixel whose ray holds optical depth D per unit σ_t (∫ρ dt) and whose sun-side
depth is f·(view depth) along the ray (a homogeneous-slab toy), the terms of eq. 5
have closed forms: single = (1 − e^{−σ(1+f)D})/(1+f), ambient = (1 − e^{−σD})/σ.
Multiple orders are smooth positive functions of (g, σ) that fall with the order
(not physics, but the shape the optimiser sees). Not a substitute for the precompute
(core/precompute).
"""
from __future__ import annotations

import numpy as np

from ..params import Ranges
from ..terms import Precomputed


def synthetic_precomputed(height: int = 48, width: int = 64, n_sigma: int = 11, n_g: int = 11,
                          orders=(2, 3, 4), tail_beta=(0.5, 0.9, 0.99), k_max: int = 12,
                          depth_max: float = 40.0, seed: int = 0) -> Precomputed:
    """(height, width) image, σ grid [0, 1], g grid [0, 0.9]; ~45% of pixels cloud."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    x = (xx + 0.5) / width * 2 - 1
    y = (yy + 0.5) / height * 2 - 1
    ang = np.arctan2(y, x)
    lump = 0.75 + 0.12 * np.sin(3 * ang + 0.7) + 0.08 * np.cos(5 * ang)
    r = np.hypot(x * 1.1, y * 1.3) / lump
    inside = r < 1
    pixels = np.flatnonzero(inside).astype(np.int32)
    rr = r.ravel()[pixels]
    noise = 1 + 0.25 * np.sin(7 * x + 3 * y).ravel()[pixels] * np.cos(5 * y - 2 * x).ravel()[pixels]
    D = (depth_max * np.sqrt(1 - rr ** 2) * noise + 1e-3).astype(np.float32)
    f = (0.1 + 4.0 * (0.5 + 0.5 * x.ravel()[pixels]) ** 2).astype(np.float32)   # sun from the left
    cos_t = (0.2 + 0.6 * (0.5 - 0.5 * y.ravel()[pixels])).astype(np.float32)
    t_c = (8.0 + 3.0 * (1 - rr) + 0.5 * rng.random(pixels.size)).astype(np.float32)
    sigma = np.linspace(0.0, 1.0, n_sigma)
    g = np.linspace(0.0, 0.9, n_g)
    sD = sigma[:, None] * D[None]
    single = ((1 - np.exp(-sD * (1 + f))) / (1 + f)).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        ambient = np.where(sigma[:, None] > 0, (1 - np.exp(-sD)) / np.where(sigma[:, None] > 0, sigma[:, None], 1), D)
    ambient = ambient.astype(np.float32)

    def order(k):
        gfac = (1 + 0.8 * g[:, None, None] * cos_t[None, None]) / (4 * np.pi)
        shape = (1 - np.exp(-0.3 * sD)) ** 0.5 * np.exp(-sD * f / (2 * k))
        return (gfac * shape[None] * (0.8 ** (k - 2)) / (1 + f)).astype(np.float32)

    multiple = np.stack([order(k) for k in orders]) if len(orders) else np.zeros((0, n_g, n_sigma, pixels.size), np.float32)
    kw = {}
    if tail_beta is not None and len(orders):
        tb = np.asarray(tail_beta, np.float64)
        ks = range(max(orders) + 1, k_max + 1)
        kw = dict(tail=np.stack([sum(b ** k * order(k) for k in ks) for b in tb]).astype(np.float32), tail_beta=tb)
    return Precomputed(height, width, pixels, t_c, cos_t, D, sigma, g, single, ambient, multiple,
                       np.asarray(orders, dtype=int), meta={"backend": "synthetic", "k_max": k_max}, **kw)


def synthetic_ranges() -> Ranges:
    """The paper's ranges with κ_a ∈ [0, 0.1] at 0.01 steps: t_c ≈ 10 BU here."""
    return Ranges(L_in=(0.0, 10.0), g=(0.0, 0.9), sigma_t=(0.0, 1.0), beta=(0.0, 1.0),
                  L_amb=(0.0, 1.0), kappa_a=(0.0, 0.1), kappa_step=0.01)
