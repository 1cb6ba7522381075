"""The light's colour c_in per candidate: the photograph's brightest cloud pixels less
the sky that the candidate itself shows through its brightest pixels.

The photo analysis measures c_in as the colour of the brightest few per cent of the
cloud pixels (photo.analysis.estimate_c_in), assuming they are the sunlit tops, opaque.
A thin or backlit cloud is translucent even there: its brightest pixels are
c_in·(sun + amb) + τ·L_sky, so the measured colour carries the sky behind (render-back
case01: (0.75, 0.81, 1) against the sun's (1, 0.97, 0.93), the whole cloud at τ ≈ 0.27;
the search then fits the wrong colour, O 0.30 against 0.18). How much sky shows through
depends on the candidate, so each candidate gets its own colour:

    c_in(candidate) ∝ max(M − τ̄·S̄, FLOOR·max),

M (3,) the photo's bright pixels' mean (linear), S̄ (3,) the sky fill's mean at those
pixels, τ̄ the mean transmittance to the sky over the candidate's own brightest pixels,
chosen as the photo's are (the brightest C_IN_SHARE of its visible pixels, lit by the
photo's c_in, C_IN_EDGE_PX inside its silhouette), on a fixed subsample of the cloud
pixels. A dense candidate has τ̄ ≈ 0 and keeps the photo's c_in; the search chooses
between thin and dense with each one's own colour. The light's colour only, no haze:
κ_a's share of the sky in the bright pixels is left in c_in.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..colour import brightest, luminance
from ..photo.analysis import C_IN_EDGE_PX, C_IN_SHARE
from ..terms import Precomputed
from .looks import subsample
from .objective import TermTable
from .visible import VISIBLE_DEPTH

#: the candidate's bright pixels are picked as the photo's are: the brightest share of
#: its visible pixels …
SHARE = C_IN_SHARE
#: … at least this many of the subsample (or all) …
MIN_PIXELS = 8
#: … this far inside its silhouette (model pixels)
EDGE_PX = C_IN_EDGE_PX
#: the candidates' bright pixels are looked for on every ⌈P / MAX_PIXELS⌉-th cloud pixel
#: (c_in within 0.006 of all pixels' on render-back case11, 2 ms per 20 candidates;
#: 4096: 0.002, 9 ms, which made the search 2.4× slower)
MAX_PIXELS = 1024
#: colours remembered by parameter row: the candidate lists (model.looks, Problem.params)
#: ask again for rows the objective has just lit
MEMO = 4096
#: no channel of c_in falls under this share of the largest (a sky subtracted where
#: the cloud's own light is as blue as the sky: keep a colour, not a black channel)
FLOOR = 0.05


def inner_depth(pre: Precomputed, r: int = EDGE_PX) -> np.ndarray:
    """(P,) float32: per cloud pixel, the least depth within ``r`` px of it (a disc; 0 off
    the cloud, the frame's edge does not count). A pixel is visible and ``r`` px inside
    the visible silhouette at σ_t exactly when σ_t·inner_depth ≥ VISIBLE_DEPTH (the
    silhouette at σ_t is {σ_t·depth ≥ VISIBLE_DEPTH}: the erosion of a threshold set is
    the threshold of the min-filtered depth)."""
    img = np.zeros(pre.height * pre.width, np.float32)
    img[pre.pixels] = pre.depth.astype(np.float32)
    img = img.reshape(pre.height, pre.width)
    if r > 0:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        img = cv2.erode(img, disc, borderType=cv2.BORDER_REPLICATE)
    return img.ravel()[pre.pixels]


class SkyCorrectedLight:
    """``light(p5 (N, 5)) -> (N, 3)`` float64 c_in of each parameter row, max channel 1.

    pre: the precomputed terms; sky_px (P, 3): L_sky at pre.pixels; bright (3,): the
    photo's bright cloud pixels' mean linear colour M; bright_sky (3,): the sky fill's
    mean at those pixels S̄; c_photo (3,): the photo's c_in (M normalised), the colour
    that picks the candidate's bright pixels."""

    def __init__(self, pre: Precomputed, sky_px: np.ndarray, bright, bright_sky, c_photo,
                 max_pixels: int = MAX_PIXELS):
        sub, idx = subsample(pre, max_pixels)
        self.terms = TermTable(sub)
        self.sky = np.asarray(sky_px, np.float32)[idx]
        self.inner = inner_depth(pre)[idx]
        self.bright = np.asarray(bright, np.float64).reshape(3)
        self.bright_sky = np.asarray(bright_sky, np.float64).reshape(3)
        self.c_photo = np.asarray(c_photo, np.float32).reshape(3)
        self._memo: dict = {}

    def tau_bright(self, p5: np.ndarray) -> np.ndarray:
        """(N,) mean transmittance τ̄ over each row's bright pixels (0 with none visible)."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        c = self.terms.coefficients(p5)
        lit = self.terms.lit_batch(c)                                   # (N, P')
        tau = self.terms.transmittance(c)                               # (N, P')
        y = luminance(lit[..., None] * self.c_photo + tau[..., None] * self.sky)
        sig = p5[:, 2].astype(np.float32)[:, None]
        inside = sig * self.inner[None] >= VISIBLE_DEPTH
        vis = sig * self.terms.depth[None] >= VISIBLE_DEPTH
        out = np.zeros(p5.shape[0])
        for i in range(p5.shape[0]):
            sel = inside[i] if inside[i].sum() >= MIN_PIXELS else vis[i]
            if not sel.any():
                continue
            out[i] = float(tau[i, sel][brightest(y[i, sel], SHARE, MIN_PIXELS)].mean())
        return out

    def __call__(self, p5: np.ndarray) -> np.ndarray:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        keys = [row.tobytes() for row in p5]
        new = [i for i, k in enumerate(keys) if k not in self._memo]
        if new:
            if len(self._memo) + len(new) > MEMO:
                self._memo.clear()
            for i, c in zip(new, self.colours(p5[new])):
                self._memo[keys[i]] = c
        return np.stack([self._memo[k] for k in keys])

    def colours(self, p5: np.ndarray) -> np.ndarray:
        """(N, 3) c_in of rows p5 (N, 5), computed (``__call__`` remembers them)."""
        t = self.tau_bright(p5)
        raw = self.bright[None] - t[:, None] * self.bright_sky[None]
        top = raw.max(axis=1, keepdims=True)
        ok = top[:, 0] > 0
        raw = np.where(ok[:, None], np.maximum(raw, FLOOR * top), self.c_photo[None])
        return raw / raw.max(axis=1, keepdims=True)
