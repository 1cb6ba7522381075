"""Compose images from precomputed terms and parameters (paper eqs. 3–9).

Everything here is image arithmetic on the arrays of :class:`terms.Precomputed`,
vectorised over N parameter sets (the GA's individuals). Radiance is linear RGB in
the same units Cycles uses: a sun of Strength L_in and Color c_in on a Principled
Volume with Density σ_t, Color β, Anisotropy g and Emission L_amb·ρ·c_in.
"""
from __future__ import annotations

import numpy as np

from .params import Params
from .terms import Precomputed

INV_4PI = 1.0 / (4.0 * np.pi)


def hg_phase(cos_theta: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Henyey–Greenstein phase function (1/sr), normalised over the sphere.

    cos_theta and g broadcast together; cos_theta = 1 is forward scattering.
    """
    g = np.asarray(g, dtype=np.float64)
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) * INV_4PI / np.power(np.maximum(denom, 1e-12), 1.5)


def _grid_weights(grid: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation on an increasing 1-D grid: (lower index, weight of upper),
    x clamped to the grid. Regular grids take a closed-form index; irregular ones (the
    σ grid is denser at low σ, precompute.sigma_grid) a binary search."""
    grid = np.asarray(grid, dtype=np.float64)
    n = grid.size
    if n == 1:
        return np.zeros(np.shape(x), dtype=np.intp), np.zeros(np.shape(x))
    step = (grid[-1] - grid[0]) / (n - 1)
    if not np.allclose(np.diff(grid), step, rtol=1e-9, atol=0.0):
        return _grid_weights_irregular(grid, x)
    f = np.clip((np.asarray(x, dtype=np.float64) - grid[0]) / step, 0.0, n - 1)
    i0 = np.minimum(f.astype(np.intp), n - 2)
    return i0, f - i0


def _grid_weights_irregular(grid, x):
    """Like _grid_weights for an increasing, possibly irregular grid."""
    grid = np.asarray(grid, dtype=np.float64)
    x = np.clip(np.asarray(x, dtype=np.float64), grid[0], grid[-1])
    if grid.size == 1:
        return np.zeros(x.shape, np.intp), np.zeros(x.shape)
    i0 = np.clip(np.searchsorted(grid, x, side="right") - 1, 0, grid.size - 2)
    return i0, (x - grid[i0]) / (grid[i0 + 1] - grid[i0])


def _bilinear(t, g0, wg, s0, ws):
    """Bilinear (g, σ) look-up per individual.

    t: (G, S, P) table; g0, s0: (N,) lower indices; wg, ws: (N, 1) upper weights.
    Returns (N, P) float64. Edge nodes repeat when a grid has one node.
    """
    g1 = np.minimum(g0 + 1, t.shape[0] - 1)
    s1 = np.minimum(s0 + 1, t.shape[1] - 1)
    a, b = t[g0, s0].astype(np.float64), t[g0, s1].astype(np.float64)
    c, d = t[g1, s0].astype(np.float64), t[g1, s1].astype(np.float64)
    return (1 - wg) * ((1 - ws) * a + ws * b) + wg * ((1 - ws) * c + ws * d)


def cloud_terms(pre: Precomputed, p5: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour-free parts of L_c for N parameter sets.

    p5: (N, 5) in params.SEARCHED order (L_in, g, sigma_t, beta, L_amb).
    Returns (sun (N, P), amb (N, P), trans (N, P)): L_c = c_in·(sun + amb) + trans·L_sky,
    where sun = L_in (β p single + Σ_k β^k f^(k)), amb = L_amb ∫ρτ, trans = τ_b.
    """
    p5 = np.atleast_2d(np.asarray(p5, dtype=np.float64))
    L_in, g, sig, beta, L_amb = (p5[:, i:i + 1] for i in range(5))
    s0, ws = _grid_weights(pre.sigma, sig[:, 0])
    s1 = np.minimum(s0 + 1, pre.sigma.size - 1)
    ws = ws[:, None]
    single = (1 - ws) * pre.single[s0] + ws * pre.single[s1]
    ambient = (1 - ws) * pre.ambient[s0] + ws * pre.ambient[s1]
    phase = hg_phase(pre.cos_theta[None, :].astype(np.float64), g)
    ms = np.zeros_like(single)
    if pre.orders.size:
        g0, wg = _grid_weights(pre.g, g[:, 0])
        wg = wg[:, None]
        for j, k in enumerate(pre.orders):
            ms += beta ** int(k) * _bilinear(pre.multiple[j], g0, wg, s0, ws)
        if pre.tail is not None:
            # orders above n_m were summed exactly at a few albedos: interpolate in β
            b0, wb = _grid_weights_irregular(pre.tail_beta, beta[:, 0])
            b1 = np.minimum(b0 + 1, pre.tail_beta.size - 1)
            for bi, w in ((b0, 1 - wb), (b1, wb)):
                for b in np.unique(bi):
                    sel = bi == b
                    ms[sel] += w[sel, None] * _bilinear(pre.tail[b], g0[sel], wg[sel], s0[sel], ws[sel])
    sun = L_in * (beta * phase * single + ms)
    amb = L_amb * ambient
    trans = np.exp(-sig * pre.depth[None, :].astype(np.float64))
    return sun, amb, trans


def cloud_radiance(pre: Precomputed, p5: np.ndarray, c_in, sky: np.ndarray) -> np.ndarray:
    """L_c (eq. 4) for N parameter sets: (N, P, 3) linear RGB.

    c_in: (3,) linear RGB; sky: (P, 3) L_sky at the cloud pixels.
    """
    sun, amb, trans = cloud_terms(pre, p5)
    c = np.asarray(c_in, dtype=np.float64).reshape(1, 1, 3)
    return (sun + amb)[..., None] * c + trans[..., None] * np.asarray(sky, np.float64)[None]


def apply_atmosphere(L_c: np.ndarray, t_c: np.ndarray, kappa: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """Eq. 3: L_cg = L_c e^{-κ t_c} + (1 - e^{-κ t_c}) L_sky.

    L_c (..., P, 3); t_c (P,) BU; kappa broadcastable to (..., 1, 3) per BU; sky (P, 3).
    """
    a = np.exp(-np.asarray(kappa, np.float64)[..., None, :] * np.asarray(t_c, np.float64)[:, None])
    return L_c * a + (1.0 - a) * sky


def sky_at_pixels(pre: Precomputed, sky_image: np.ndarray) -> np.ndarray:
    """(H, W, 3) sky image at the model's resolution → (P, 3) at cloud pixels."""
    sky_image = np.asarray(sky_image, dtype=np.float32)
    if sky_image.shape[:2] != (pre.height, pre.width):
        raise ValueError(f"sky image is {sky_image.shape[:2]}, model is {(pre.height, pre.width)}")
    return sky_image.reshape(-1, 3)[pre.pixels]


def compose_image(pre: Precomputed, params: Params, sky_image: np.ndarray) -> np.ndarray:
    """Full linear image (H, W, 3) for one parameter set; non-cloud pixels show the sky."""
    sky = sky_at_pixels(pre, sky_image)
    L_c = cloud_radiance(pre, params.vector()[None], params.c_in, sky)[0]
    L_cg = apply_atmosphere(L_c, pre.t_c, np.asarray(params.kappa_a), sky)
    img = np.array(sky_image, dtype=np.float32, copy=True).reshape(-1, 3)
    img[pre.pixels] = L_cg
    return img.reshape(pre.height, pre.width, 3)
