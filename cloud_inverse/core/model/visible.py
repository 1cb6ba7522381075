"""Which model pixels a histogram counts: those where the candidate cloud is visible.

A photograph's cloud mask calls a pixel cloud where the cloud hides enough of the sky
(the mask benchmark's truth: coverage α = 1 − τ ≥ 0.5; the masks reach IoU ≈ 0.95 on
it); the faint rim where the sky shows through is sky to the mask, so it is not in the
photo's histogram. The model's histogram must count the same pixels: every pixel whose
ray meets any density (the precompute's cloud pixels) includes that rim, and then a
denser cloud (a harder rim) matched the photo better than the true one (render-back
experiment, docs/design-notes.md §2).
"""
from __future__ import annotations

import numpy as np

#: a model pixel counts where the cloud's transmittance to the sky τ = e^{−σ_t·depth}
#: is at most this (coverage ≥ 0.5)
VISIBLE_TRANSMITTANCE = 0.5
#: the same as an optical depth, float32: σ_t·depth ≥ ln 2. Tested on the product of two
#: float32 values, which NumPy and OpenCL round alike (an exp could differ by an ulp)
VISIBLE_DEPTH = np.float32(np.log(1.0 / VISIBLE_TRANSMITTANCE))


def visible(sigma_t, depth) -> np.ndarray:
    """σ_t (N,) or scalar and depth (P,) → (N, P) or (P,) bool, the pixels a histogram
    counts (float32 arithmetic, as the OpenCL kernels)."""
    sig = np.asarray(sigma_t, np.float32)
    d = np.asarray(depth, np.float32)
    od = sig[..., None] * d if sig.ndim else sig * d
    return od >= VISIBLE_DEPTH


def visible_pixels(pre, sigma_t: float) -> np.ndarray:
    """(P,) bool over ``pre.pixels``: the cloud pixels visible at extinction ``sigma_t``."""
    return visible(float(sigma_t), pre.depth)
