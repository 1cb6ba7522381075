"""What a candidate looks like: the model's display values at a cloud-pixel subsample,
for telling candidates apart by their images (search.topk.TopK's ``look``).

The search's top list keeps parameter sets at least ``top_tol`` apart in the normalised
box, but along the histogram's near-degenerate valleys sets that far apart give the same
picture: on the shared photographs the five best of a run differed by 0.0001–0.01 in
mean display value, most pairs by less than one level of 256. With the plausibility
preference on, two candidates count as one unless their images differ by at least one
histogram level (1/n_L) on average over the cloud pixels (pipeline.estimate).
"""
from __future__ import annotations


import numpy as np

from ..colour import linear_to_srgb
from ..terms import Precomputed
from .objective import TermTable

#: looks are compared on every ⌈P / MAX_PIXELS⌉-th cloud pixel: a mean over 1024
#: pixels is exact to ~1/1000 of a level, and the search computes one look per set
#: that enters its list
MAX_PIXELS = 1024


def subsample_indices(pre: Precomputed, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """(P',) indices of every ⌈P / max_pixels⌉-th cloud pixel (all of them when P ≤ max_pixels)."""
    stride = max(1, -(-pre.n_pixels // max(int(max_pixels), 1)))
    return np.arange(0, pre.n_pixels, stride)


def subsample(pre: Precomputed, max_pixels: int = MAX_PIXELS) -> tuple[Precomputed, np.ndarray]:
    """(the terms at every ⌈P / max_pixels⌉-th cloud pixel, those pixels' indices (P',))."""
    idx = subsample_indices(pre, max_pixels)
    if idx.size == pre.n_pixels:
        return pre, idx
    return pre.at_pixels(idx), idx


class Looks:
    """``looks(p5 (N, 5), kappa (N, 3)) -> (N, P'·3)`` display values (sRGB in [0, 1],
    the objective's space, before quantising) of N parameter sets at the cloud-pixel
    subsample; sky_px (P, 3): L_sky at pre.pixels; c_in (3,): the light's colour, or
    with ``light`` (p5 (N, 5) → (N, 3), model.light_colour) each set's own.

    In float32 from the objective's term table (objective.TermTable, converted from
    float16 once) with one batched gather per call: the search computes a look for
    nearly every set that enters its candidate list, and model.cloud_radiance's float64
    look-ups (a float16 conversion per order and call) made the looks a fifth of a
    search iteration. Same values to float32 rounding (~1e-7 of the display range)."""

    def __init__(self, pre: Precomputed, sky_px: np.ndarray, c_in, max_pixels: int = MAX_PIXELS, light=None):
        self.pre, idx = subsample(pre, max_pixels)
        self.terms = TermTable(self.pre)
        self.sky = np.asarray(sky_px, np.float32)[idx]
        self.c_in = np.asarray(c_in, np.float32).reshape(3)
        self.light = light
        self.t_c = self.pre.t_c.astype(np.float32)

    def __call__(self, p5: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        L_c = self.terms.radiance(p5, self.c_in if self.light is None else self.light(p5), self.sky)
        # eq. 3 in float32 (model.apply_atmosphere's formula)
        a = np.exp(-np.atleast_2d(np.asarray(kappa, np.float32))[:, None, :] * self.t_c[None, :, None])
        L_cg = L_c * a + (np.float32(1.0) - a) * self.sky
        return linear_to_srgb(np.clip(L_cg, 0.0, 1.0)).reshape(p5.shape[0], -1)
