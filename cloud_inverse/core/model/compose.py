"""Compose images from precomputed terms and parameters (paper eqs. 3–9).

Everything here is image arithmetic on the arrays of :class:`terms.Precomputed`,
vectorised over N parameter sets (the GA's individuals). Radiance is linear RGB in
the same units Cycles uses: a sun of Strength L_in and Color c_in on a Principled
Volume with Density σ_t, Color β, Anisotropy g and Emission L_amb·ρ·c_in.
"""
from __future__ import annotations

import numpy as np

from ..params import Params
from ..phase import INV_4PI, hg_phase  # noqa: F401 (INV_4PI: read as model.INV_4PI)
from ..terms import Precomputed, geometric_tail


def _grid_weights(grid: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation on an increasing 1-D grid: (lower index, weight of upper),
    x clamped to the grid (σ and g take ``cubic_stencil``, the tail's β ``tail_weights``).
    Regular grids take a closed-form index; irregular ones a binary search."""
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


def tail_weights(pre: Precomputed, g: np.ndarray, sigma: np.ndarray, beta: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The tail's albedo look-up: (lower node b0 (N,), weight w (N,) of node b0 + 1) with
    tail(β) ≈ (1 − w)·tail[b0] + w·tail[b0 + 1], for N individuals (g, σ_t, β (N,)).

    w = (h(β) − h(β_b0)) / (h(β_b0+1) − h(β_b0)), h(β) = Σ_{n_m<k≤k_max} (rβ)^k, r the
    tail's decay at the individual's (g, σ) (``Precomputed.tail_decay``, bilinear
    between nodes): exact when the orders fall off geometrically, where a linear
    weight (the chord of a convex function) is too bright by up to 4 % of the tail.
    Same cost as the linear weight in the search: still two tail nodes per individual."""
    beta = np.asarray(beta, np.float64)
    b0, wl = _grid_weights_irregular(pre.tail_beta, beta)
    if pre.tail_beta.size < 2:
        return b0, wl
    grid = np.asarray(pre.tail_beta, np.float64)
    gi, gw = _grid_weights_irregular(pre.g, g)
    si, sw = _grid_weights_irregular(pre.sigma, sigma)
    R = pre.tail_decay()
    g1, s1 = np.minimum(gi + 1, pre.g.size - 1), np.minimum(si + 1, pre.sigma.size - 1)
    r = ((1 - gw) * ((1 - sw) * R[gi, si] + sw * R[gi, s1])
         + gw * ((1 - sw) * R[g1, si] + sw * R[g1, s1]))
    first, last = pre.n_max + 1, pre.k_max
    x = np.clip(beta, grid[0], grid[-1])
    h = geometric_tail(r * x, first, last)
    h0, h1 = geometric_tail(r * grid[b0], first, last), geometric_tail(r * grid[b0 + 1], first, last)
    span = h1 - h0
    ok = span > 1e-12 * np.maximum(h1, 1e-300)
    w = np.where(ok, (h - h0) / np.where(ok, span, 1.0), wl)
    return b0, np.clip(w, 0.0, 1.0)


def cubic_stencil(grid: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Lagrange look-up on an increasing, possibly irregular 1-D grid (the σ and
    the g nodes).

    Returns (idx (N, 4) intp, w (N, 4) float64) with f(x) ≈ Σ_a w[:, a]·f(grid[idx[:, a]]):
    the 4 nodes around x (shifted inward in the end intervals), x clamped to the grid.
    Grids of fewer than 4 nodes use all of them (Lagrange of lower degree: 2 nodes is
    linear), padded with weight 0. Weights sum to 1 and are exact on a node.

    Why cubic and not linear: every term is ∫ σ^k e^{−σT} over the ray or path
    (k = 0 ambient, 1 single, k order k), convex or bending at the low σ where the
    nodes are sparse in absolute terms; between nodes a linear look-up is off by
    several percent in the composed image's mean, the cubic one by a fraction of a
    percent (less than 0.2 % on the default 16 nodes), and a log-space one (exact for a
    single exponential) overshoots by 1–5 %. g: multiple scattering bends in g towards
    the forward-scattering end, and a linear look-up was 1–2 % low half-way between
    the default g nodes above g ≈ 0.6 (Cycles brighter than the panel's candidate by
    as much on a side-lit cloud); the cubic one doubles the search's table rows. The
    figures and how they were measured: docs/design-notes.md, "The σ look-up" and
    "The g look-up".
    """
    grid = np.asarray(grid, dtype=np.float64)
    x = np.clip(np.atleast_1d(np.asarray(x, dtype=np.float64)), grid[0], grid[-1])
    n, m = grid.size, min(grid.size, 4)
    idx = np.zeros((x.size, 4), np.intp)
    w = np.zeros((x.size, 4))
    if n == 1:
        w[:, 0] = 1.0
        return idx, w
    i0 = np.clip(np.searchsorted(grid, x, side="right") - 1, 0, n - 2)
    lo = np.clip(i0 - 1, 0, n - m)
    idx[:, :m] = lo[:, None] + np.arange(m)
    idx[:, m:] = idx[:, m - 1:m]
    nodes = grid[idx[:, :m]]
    w[:, :m] = 1.0
    for a in range(m):
        for b in range(m):
            if a != b:
                w[:, a] *= (x - nodes[:, b]) / (nodes[:, a] - nodes[:, b])
    return idx, w


#: the σ nodes' look-up (cubic_stencil; the name most of the code reads)
sigma_stencil = cubic_stencil


def stencil_rows(t: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Σ_a w[:, a]·t[idx[:, a]] per individual: t (S, P), idx/w (N, 4) → (N, P) float64."""
    return np.einsum("na,nap->np", w, t[idx].astype(np.float64))


def gs_lookup(t, gi, gw, idx, w):
    """(g, σ) look-up per individual: ``cubic_stencil`` in g and in σ.

    t: (G, S, P) table; gi, gw (N, 4) the g stencil; idx, w (N, 4) the σ stencil.
    Returns (N, P) float64.
    """
    out = np.zeros((idx.shape[0], t.shape[-1]))
    for a in range(gi.shape[1]):
        out += gw[:, a:a + 1] * np.einsum("nb,nbp->np", w, t[gi[:, a:a + 1], idx].astype(np.float64))
    return out


def cloud_terms(pre: Precomputed, p5: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour-free parts of L_c for N parameter sets.

    p5: (N, 5) in params.SEARCHED order (L_in, g, sigma_t, beta, L_amb).
    Returns (sun (N, P), amb (N, P), trans (N, P)): L_c = c_in·(sun + amb) + trans·L_sky,
    where sun = L_in (β p single + Σ_k β^k f^(k)), amb = L_amb ∫ρτ, trans = τ_b.
    """
    p5 = np.atleast_2d(np.asarray(p5, dtype=np.float64))
    L_in, g, sig, beta, L_amb = (p5[:, i:i + 1] for i in range(5))
    si, sw = sigma_stencil(pre.sigma, sig[:, 0])
    single = stencil_rows(pre.single, si, sw)
    ambient = stencil_rows(pre.ambient, si, sw)
    phase = hg_phase(pre.cos_theta[None, :].astype(np.float64), g)
    ms = np.zeros_like(single)
    if pre.orders.size:
        gi, gw = cubic_stencil(pre.g, g[:, 0])
        for j, k in enumerate(pre.orders):
            ms += beta ** int(k) * gs_lookup(pre.multiple[j], gi, gw, si, sw)
        if pre.tail is not None:
            # orders above n_m were summed exactly at a few albedos: interpolate in β
            b0, wb = tail_weights(pre, g[:, 0], sig[:, 0], beta[:, 0])
            b1 = np.minimum(b0 + 1, pre.tail_beta.size - 1)
            for bi, w in ((b0, 1 - wb), (b1, wb)):
                for b in np.unique(bi):
                    sel = bi == b
                    ms[sel] += w[sel, None] * gs_lookup(pre.tail[b], gi[sel], gw[sel], si[sel], sw[sel])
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
