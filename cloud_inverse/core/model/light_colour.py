"""The light's colour c_in per candidate: the photograph's cloud colour less the sky
that the candidate itself shows through, measured three ways (EstimateSettings.light
"sky_corrected", "mean" and "histogram"); with "both" or "best" each candidate keeps the
one of two rules that fits the photo's histogram better (``BestOfLights``, chosen by the
objective).

The photo analysis measures c_in as the colour of the brightest few per cent of the
cloud pixels (photo.analysis.estimate_c_in), assuming they are the sunlit tops, opaque.
A thin or backlit cloud is translucent even there: its pixels are
c_in·(sun + amb) + τ·L_sky, so the measured colour carries the sky behind (render-back
case01: (0.75, 0.81, 1) against the sun's (1, 0.97, 0.93), the whole cloud at τ ≈ 0.27;
the search then fits the wrong colour, O 0.30 against 0.18). How much sky shows through
depends on the candidate, so each candidate gets its own colour, by one of three rules:

    bright pixels (``BrightPixelLight``):  c_in ∝ max(M − τ̄·S̄, FLOOR·max),
    cloud mean (``CloudMeanLight``):       c_in ∝ max(Ī − mean_V(τ·L_sky), FLOOR·max),

and the histogram's means (``DisplayMeanLight``): per channel, the scale of the
candidate's light whose mean display value over V is the photo histogram's mean;
c_in ∝ those scales.

M (3,) the photo's bright pixels' mean (linear), S̄ (3,) the sky fill's mean at those
pixels, τ̄ the mean transmittance over the candidate's own brightest pixels (chosen as
the photo's: the brightest C_IN_SHARE of its visible pixels, lit by the photo's c_in,
C_IN_EDGE_PX inside its silhouette); Ī (3,) the photo's mean over all its cloud pixels
and mean_V the mean over the candidate's visible pixels V, whose histogram the
objective compares with the photo's. The cloud mean gives the candidate's mean colour,
less the sky it shows, the photo's hue (its sun-lit share is grey before c_in). It is
right where the brightest pixels are where a bright sky shows through (a thin cloud on
a sunset's bright horizon: render-back case14 at the truth's parameters gives
(1, 0.61, 0.29) against the truth's (1, 0.62, 0.25), the bright pixels (1, 0.55, 0.44)),
and a little off where the fill behind the cloud is (0.01 in blue on some clear-day
cases, O 0.01–0.03 worse there), hence "both". The histogram's means compare what the
objective compares (the photo's histogram over its mask, the candidate's over V, in
display values), so no pixel set or transfer curve differs between the two sides; it
finds a thin sunset cloud's colour from any start (render-back case14: model O 0.55 →
0.20) but is 0.01–0.04 worse than the bright pixels on opaque day clouds, hence "best",
the bright pixels or the histogram's means (design notes, "c_in from the histogram's
means"). The rules work on a fixed subsample of the cloud pixels. Under the first two a
dense candidate has τ ≈ 0 and keeps the photo's own colour (its bright pixels' or its
whole cloud's). The light's colour only, no haze: κ_a's share of the sky is left in c_in.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..colour import brightest, luminance
from ..photo.analysis import C_IN_EDGE_PX, C_IN_SHARE
from ..terms import Precomputed
from .looks import subsample, subsample_indices
from .objective import LUT_BITS, TermTable, display_lut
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
#: with the plausibility preference a candidate's sun is no bluer than white: its
#: green at most this share above its red, its blue above its green. Direct sunlight
#: loses blue first on its way through the air (Rayleigh and aerosol extinction fall
#: with wavelength), so R ≥ G ≥ B; a thin cloud's bright pixels are the sky behind it
#: and gave blue suns (render-back case12: (0.42, 0.55, 1) against (1, 0.99, 0.97), model
#: O 0.53 → 0.24 with the limit). The slack keeps the near-white suns whose exact
#: colour the histogram fits to a per cent (at 0 case02 got worse in one seed of three)
SUN_SLACK = 0.03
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


def sunlight(c, slack: float = SUN_SLACK) -> np.ndarray:
    """(..., 3) linear colours → (..., 3) colours a sun can have: G ≤ (1 + slack)·R and
    B ≤ (1 + slack)·G, the nearest in least squares after dividing channel i by
    (1 + slack)^i (the pool-adjacent-violators rule of isotonic regression, written out
    for three values); colours that obey already are returned as they are. Not
    normalised."""
    c = np.asarray(c, np.float64)
    w = (1.0 + slack) ** np.arange(3.0)
    y = (c / w)[..., ::-1]                                     # B, G, R: non-decreasing wanted
    cs = np.concatenate([np.zeros(y.shape[:-1] + (1,)), np.cumsum(y, axis=-1)], axis=-1)
    out = np.empty_like(y)
    for i in range(3):                                         # max over j ≤ i of min over k ≥ i
        out[..., i] = np.max([np.min([(cs[..., k + 1] - cs[..., j]) / (k + 1 - j)
                                      for k in range(i, 3)], axis=0) for j in range(i + 1)], axis=0)
    ok = np.all(np.diff(y, axis=-1) >= 0, axis=-1)             # obeys already: c itself, bit for bit
    return np.where(ok[..., None], c, out[..., ::-1] * w)


def sun_colour(c) -> np.ndarray:
    """(..., 3) colours (max channel > 0) → ``sunlight`` of them, max channel 1."""
    c = sunlight(c)
    return c / c.max(axis=-1, keepdims=True)


class Sunlit:
    """A light rule whose colours are kept to what a sun can have:
    ``Sunlit(rule)(p5 (N, 5)) -> (N, 3)`` = sun_colour(rule(p5)); ``rule`` is the rule
    wrapped; BestOfLights takes it as any rule."""

    def __init__(self, rule):
        self.rule = rule

    def __call__(self, p5: np.ndarray) -> np.ndarray:
        return sun_colour(self.rule(p5))


class _MemoLight:
    """``light(p5 (N, 5)) -> (N, 3)`` float64 c_in of each parameter row, max channel 1,
    remembered by row; subclasses give ``colours``."""

    def __init__(self, c_photo):
        self.c_photo = np.asarray(c_photo, np.float32).reshape(3)
        self._memo: dict = {}

    def __call__(self, p5: np.ndarray) -> np.ndarray:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        keys = [row.tobytes() for row in p5]
        # this batch's rows are read before a full memo is cleared: a batch mixing
        # remembered and new rows used to lose the remembered ones (KeyError)
        found = {k: self._memo[k] for k in keys if k in self._memo}
        new = [i for i, k in enumerate(keys) if k not in found]
        if new:
            if len(self._memo) + len(new) > MEMO:
                self._memo.clear()
            for i, c in zip(new, self.colours(p5[new])):
                self._memo[keys[i]] = found[keys[i]] = c
        return np.stack([found[k] for k in keys])

    def _normalised(self, raw: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """raw (N, 3) colours → max channel 1, no channel under FLOOR of the largest; rows
        not ``ok`` (N,) bool, or with no positive channel, get the photo's c_in."""
        top = raw.max(axis=1, keepdims=True)
        ok = ok & (top[:, 0] > 0)
        raw = np.where(ok[:, None], np.maximum(raw, FLOOR * top), self.c_photo[None])
        return raw / raw.max(axis=1, keepdims=True)


class BrightPixelLight(_MemoLight):
    """c_in per row from the bright pixels: the photo's bright pixels' mean M less τ̄·S̄.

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
        super().__init__(c_photo)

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

    def colours(self, p5: np.ndarray) -> np.ndarray:
        """(N, 3) c_in of rows p5 (N, 5), computed (``__call__`` remembers them)."""
        t = self.tau_bright(p5)
        return self._normalised(self.bright[None] - t[:, None] * self.bright_sky[None],
                                np.ones(t.size, bool))


class CloudMeanLight(_MemoLight):
    """c_in per row from the whole cloud: the photo's cloud mean Ī less the mean sky the
    row shows through its visible pixels.

    pre: the precomputed terms; sky_px (P, 3): L_sky at pre.pixels; cloud_mean (3,): the
    photo's mean linear colour over its cloud mask Ī; c_photo (3,): the photo's c_in,
    for rows with no visible pixel."""

    def __init__(self, pre: Precomputed, sky_px: np.ndarray, cloud_mean, c_photo,
                 max_pixels: int = MAX_PIXELS):
        idx = subsample_indices(pre, max_pixels)                # the depth is all it needs of the terms
        self.depth = pre.depth[idx].astype(np.float32)
        self.sky = np.asarray(sky_px, np.float64)[idx]
        self.mean = np.asarray(cloud_mean, np.float64).reshape(3)
        super().__init__(c_photo)

    def colours(self, p5: np.ndarray) -> np.ndarray:
        """(N, 3) c_in of rows p5 (N, 5), computed (``__call__`` remembers them)."""
        od = np.atleast_2d(np.asarray(p5, np.float64))[:, 2:3].astype(np.float32) * self.depth[None]
        vis = od >= VISIBLE_DEPTH                                        # (N, P')
        n = vis.sum(axis=1)
        tau = np.where(vis, np.exp(-od), 0.0).astype(np.float64)
        shown = tau @ self.sky / np.maximum(n, 1)[:, None]               # (N, 3)
        return self._normalised(self.mean[None] - shown, n > 0)


class DisplayMeanLight(_MemoLight):
    """c_in per row from the histogram's means: per channel, the scale s_c of the row's
    sun-and-ambient light for which the mean display value over its visible pixels V
    equals the photo histogram's mean in that channel; c_in = s / max(s).

    The objective compares the photo's histogram over its mask with the row's over V;
    this matches their first moments channel by channel, in the display space they are
    compared in (the cloud-mean rule matches linear means of different pixel sets).

    pre: the precomputed terms; sky_px (P, 3): L_sky at pre.pixels; target (3, n_L): the
    photo's cloud histogram h_usr; c_photo (3,): the photo's c_in, for rows with no
    visible pixel. A channel whose mean no scale up to SCALE_MAX reaches takes SCALE_MAX."""

    #: the scales searched, in units of the row's own L_in (bisection: ITERATIONS halvings of
    #: [0, SCALE_MAX] leave each scale within 6e-5 of the row's L_in)
    SCALE_MAX = 8.0
    ITERATIONS = 16

    def __init__(self, pre: Precomputed, sky_px: np.ndarray, target, c_photo,
                 max_pixels: int = MAX_PIXELS):
        sub, idx = subsample(pre, max_pixels)
        self.terms = TermTable(sub)
        self.sky = np.asarray(sky_px, np.float32)[idx]
        h = np.asarray(target, np.float64)
        h = h / np.maximum(h.sum(axis=1, keepdims=True), 1e-300)
        self.mu = (h * (np.arange(h.shape[1]) + 0.5) / h.shape[1]).sum(axis=1)      # (3,) display means
        self.lut = display_lut()
        super().__init__(c_photo)

    def colours(self, p5: np.ndarray) -> np.ndarray:
        """(N, 3) c_in of rows p5 (N, 5), computed (``__call__`` remembers them)."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        c = self.terms.coefficients(p5)
        lit = self.terms.lit_batch(c)                                   # (N, P')
        tau = self.terms.transmittance(c)
        vis = p5[:, 2].astype(np.float32)[:, None] * self.terms.depth[None] >= VISIBLE_DEPTH
        n = vis.sum(axis=1)
        m = np.float32(1 << LUT_BITS)
        # the mean display value grows with the scale (lit ≥ 0): bisection per channel
        scale = np.zeros((p5.shape[0], 3))
        for ch in range(3):
            base = tau * self.sky[None, :, ch]
            lo = np.zeros(p5.shape[0], np.float32)
            hi = np.full(p5.shape[0], self.SCALE_MAX, np.float32)
            for _ in range(self.ITERATIONS):
                mid = 0.5 * (lo + hi)
                v = np.clip(mid[:, None] * lit + base, 0.0, 1.0) * m
                mean = np.where(vis, np.take(self.lut, v.astype(np.int32)), 0.0).sum(axis=1) / np.maximum(n, 1)
                low = mean < self.mu[ch]
                lo, hi = np.where(low, mid, lo), np.where(low, hi, mid)
            scale[:, ch] = 0.5 * (lo + hi)
        return self._normalised(scale, n > 0)


class BestOfLights:
    """Several light rules; each row is lit by the one the objective found best.

    ``options(p5 (N, 5)) -> (N, R, 3)`` every rule's colour (the objective scores all);
    ``choose(p5, r (N,))`` remembers the winners; ``__call__(p5) -> (N, 3)`` the winner
    of each row (rows never scored: the first rule's colour)."""

    def __init__(self, lights):
        self.lights = list(lights)
        self._chosen: dict = {}

    def options(self, p5: np.ndarray) -> np.ndarray:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        return np.stack([light(p5) for light in self.lights], axis=1)

    def choose(self, p5: np.ndarray, r: np.ndarray) -> None:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        if len(self._chosen) + p5.shape[0] > MEMO:
            self._chosen.clear()
        for row, i in zip(p5, np.asarray(r).ravel()):
            self._chosen[row.tobytes()] = int(i)

    def rule_of(self, p5: np.ndarray) -> np.ndarray:
        """(N,) int: the index of the rule each row is lit by."""
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        return np.array([self._chosen.get(row.tobytes(), 0) for row in p5], int)

    def __call__(self, p5: np.ndarray) -> np.ndarray:
        p5 = np.atleast_2d(np.asarray(p5, np.float64))
        opts = self.options(p5)
        return opts[np.arange(p5.shape[0]), self.rule_of(p5)]
