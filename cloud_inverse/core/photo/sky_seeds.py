"""Confident clear-sky pixels and the smooth sky model fitted to them (``sky_model.py``
steps 1–2), at the decision size (h, w).

- ``sky_seeds``: blue pixels of the sky region (linear blue share, display chroma).
- ``consistent_seeds``: seeds that agree with a smooth trend of the seeds' own log
  luminance and chromaticity. The shadowed side of a cloud lit by a bluish sky keeps
  the sky's tint (blue share ≥ 0.40), but its brightness is not the sky's there (on a
  darkened sky it is twice as bright, under a bright sky darker); a seed far off the
  trend of the seeds around it is no seed.
- ``extend_seeds``: grown through the smooth, coloured sky (a sunset's warm lower sky).
- ``shadowed_seeds``: the skylit bodies of a cumulus bank among the seeds (textured, and
  darker than the clear sky above them, or a part of a smooth component far darker than
  its trend), taken out and returned apart.
- ``fit_sky``: the Laplace fill of the seeds' colours, smoothed.

Units: linear Rec.709 RGB (h, w, 3) float32; masks (h, w) bool.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..colour import linear_to_srgb, luminance
from .ground import ROUGH_TEXTURE, roughness

SEED_BLUE = 0.40       # linear blue share B/(R+G+B) of a confident sky seed (grey = 1/3)
SEED_CHROMA = 0.08     # and display (sRGB) chroma max − min at least this
SMOOTH_GRAD = 0.04     # seeds grow through pixels whose log-RGB gradient is below this (per px) …
EXTEND_CHROMA = 0.10   # … and whose chromaticity is at least this far from grey
TREND_SIGMA_X = 0.20   # the seeds' trend: Gaussian σ across, as a share of the longest side …
TREND_SIGMA_Y = 0.04   # … and up: a clear sky varies slowly across, fast with elevation (the haze
                       # above the horizon); a cloud's shadow is a compact blob in its rows
TREND_LUM = 0.30       # a seed within this |log Y| of the trend (a factor 1.35; clear-sky seeds
                       # of the shared photos stay within ±0.15 of it) …
TREND_CHROMA = 0.10    # … and within this chromaticity distance (a skylit shadow is paler)
TREND_EDGE_PX = 5      # seeds this close above the region's lower edge are kept (the haze band over
                       # the horizon brightens faster than any trend follows)
TREND_UNDER_PX = 15    # … unless a seed rejected at most this far above them in their column (a skylit
                       # shadow reaching the horizon), with no kept seed between
TREND_FRINGE_PX = 3    # seeds this close to a rejected one are dropped too (its faint fringe)
TREND_PASSES = 3       # trend refitted without the rejected seeds this often
ROW_BAND = 2           # rows either side in _brighter_than_row
MIN_SEEDS = 20         # fewer seeds than this: none are dropped (nothing left to fit)
TEXTURE_RATIO = 2.0    # a seed component this many times rougher than the smoothest large one is textured
                       # (the shared CC0 cumulus bank's skylit lobes: 2.2–5.9; the clear sky of the
                       # other shared photos 1.0–1.7, thin wisps in it up to 2.8) …
TEXTURE_MIN_PX = 100   # components judged (px at the decision size); smaller ones are kept …
TEXTURE_REF_SHARE = 0.3  # … and the reference is the smoothest of those at least this share of the largest
SHADOW_LUM = 0.05      # … and darker in log Y than the seeds above it by this is a cloud's skylit body
                       # (the CC0 bank's lobes: 0.14–0.47 below its clear sky) …
SHADOW_SMALL_PX = 10   # … and so is a smaller component this close to one, when as dark
DARK_TREND_LUM = 0.2   # a part of a smooth seed component this much darker in log Y than the
                       # component's own smooth trend (a factor 1.22) is a skylit cloud body …
DARK_MIN_PX = 20       # … when at least this large (px at the decision size), at most half of
                       # its component, and off the frame's sides and top (vignetting)
DARK_TREND_PASSES = 3  # the trend (log Y ~ 1, y, x, y²) refitted without its outliers this often


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """rgb / (R + G + B), same shape."""
    s = rgb.sum(axis=-1, keepdims=True)
    return rgb / np.maximum(s, 1e-6)


def sky_seeds(lin: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Confident clear-sky pixels (h, w) bool of a (small) linear image: blue share and
    display chroma above the absolute floors and in the upper part of the frame's
    blue-share distribution, eroded by one pixel (not on images too small for it)."""
    s = lin.sum(axis=-1)
    blue = lin[..., 2] / np.maximum(s, 1e-6)
    srgb = linear_to_srgb(lin)
    chroma = srgb.max(axis=-1) - srgb.min(axis=-1)
    cand = region & (blue >= SEED_BLUE) & (chroma >= SEED_CHROMA) & (lin[..., 2] >= lin[..., 1])
    if cand.sum() >= MIN_SEEDS:
        # relative: within the sky, seeds are its bluer 70 % (thin cloud and haze are paler)
        thr = np.percentile(blue[cand], 30) - 0.03
        cand &= blue >= thr
    er = cv2.erode(cand.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=1) > 0
    return er if er.sum() >= MIN_SEEDS else cand


def _trend(values: np.ndarray, weight: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Normalised Gaussian average (σ sx across, sy up, px) of values (h, w, k) over
    weight (h, w) > 0: (h, w, k)."""
    w = weight.astype(np.float32)
    num = cv2.GaussianBlur(values * w[..., None], (0, 0), sigmaX=sx, sigmaY=sy)
    den = cv2.GaussianBlur(w, (0, 0), sigmaX=sx, sigmaY=sy)
    if num.ndim == 2:
        num = num[..., None]
    return num / np.maximum(den, 1e-6)[..., None]


def consistent_seeds(lin: np.ndarray, seeds: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """Seeds (h, w) bool not brighter than ``TREND_LUM`` in log Y and within ``TREND_CHROMA`` in
    chromaticity of the smooth trend of the seeds (``_trend``, σ ``TREND_SIGMA_X`` across
    and ``TREND_SIGMA_Y`` up, shares of the longest side), refitted without the rejected ones ``TREND_PASSES`` times (the
    first trend is pulled towards a contaminating shadow; the refits are not). Darker
    seeds are kept (vignetted corners; a cloud shadow on a bright sky is grey, no seed);
    so are those within ``TREND_EDGE_PX`` above the lower edge of ``region`` (h, w) bool
    (the haze band), unless the nearest seed above them in their column was rejected, at
    most ``TREND_UNDER_PX`` up (a skylit shadow that reaches the horizon)."""
    if seeds.sum() < MIN_SEEDS:
        return seeds
    side = max(lin.shape[:2])
    sx, sy = TREND_SIGMA_X * side, TREND_SIGMA_Y * side
    feat = np.concatenate([np.log(np.maximum(luminance(lin), 1e-5))[..., None], chromaticity(lin)], axis=-1)
    feat = feat.astype(np.float32)
    near_edge = np.zeros_like(seeds)
    if region is not None:
        low = np.zeros_like(seeds)
        low[:-1] = ~region[1:]
        k = 2 * TREND_EDGE_PX + 1
        near_edge = cv2.dilate(low.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    keep = seeds.copy()
    for _ in range(TREND_PASSES):
        t = _trend(feat, keep, sx, sy)
        dl = feat[..., 0] - t[..., 0]
        dc = np.linalg.norm(feat[..., 1:] - t[..., 1:], axis=-1)
        new = seeds & (((dl <= TREND_LUM) & (dc <= TREND_CHROMA)) | near_edge)
        if new.sum() < MIN_SEEDS or np.array_equal(new, keep):
            break
        keep = new
    if (seeds & ~keep & ~near_edge).any() and (keep & near_edge).any():
        # a skylit shadow reaching down to the horizon: its lowest rows are near the edge,
        # but the nearest decided seed above them in their column, just above the band, is
        # a rejected one (not further up: the bright sky around a sun high in the frame)
        keep = keep & ~(near_edge & _below_rejected(seeds & ~near_edge, keep & ~near_edge,
                                                         TREND_UNDER_PX))
    if (seeds & ~keep).any():
        # the rejected blob's fringe fades into the sky's brightness: drop it too
        k = 2 * TREND_FRINGE_PX + 1
        fringe = cv2.dilate((seeds & ~keep & ~near_edge).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        if (keep & ~fringe).sum() >= MIN_SEEDS:
            keep = keep & ~fringe
    return keep


def _below_rejected(decided: np.ndarray, kept: np.ndarray, max_gap: int) -> np.ndarray:
    """(h, w) bool: pixels whose nearest ``decided`` seed above them in their column
    (itself included) is not ``kept`` and at most ``max_gap`` rows up (both (h, w) bool)."""
    rows = np.arange(decided.shape[0])[:, None]
    last_rej = _last_row(decided & ~kept)
    last_kept = _last_row(kept)
    return (last_rej > last_kept) & (last_rej >= rows - max_gap)


def _last_row(mask: np.ndarray) -> np.ndarray:
    """(h, w) int: the row of the nearest ``mask`` (h, w) bool pixel at or above each pixel
    in its column, −1 where there is none."""
    rows = np.arange(mask.shape[0])[:, None]
    return np.maximum.accumulate(np.where(mask, rows, -1), axis=0)


def extend_seeds(lin: np.ndarray, region: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Seeds grown through the smooth sky (a sunset's warm lower sky is not blue but
    is as smooth as the blue above it): region pixels whose log-RGB gradient (σ 1 px)
    is below ``SMOOTH_GRAD`` and whose chromaticity is at least ``EXTEND_CHROMA`` from
    grey, connected to the seeds through such pixels, less a 2-pixel band at their edge,
    and less the grown pixels brighter than their row's sky (``_brighter_than_row``)."""
    lg = np.log(np.maximum(cv2.GaussianBlur(lin, (0, 0), 1.0), 1e-4))
    gx = cv2.Sobel(lg, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(lg, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    grad = np.sqrt((gx * gx + gy * gy).sum(axis=-1))
    grey_dist = np.linalg.norm(chromaticity(lin) - 1.0 / 3.0, axis=-1)
    passable = region & (grad < SMOOTH_GRAD) & (grey_dist >= EXTEND_CHROMA)
    passable = cv2.erode(passable.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2) > 0
    n, lab = cv2.connectedComponents((passable | seeds).astype(np.uint8), connectivity=4)
    keep = np.unique(lab[seeds])
    grown = np.isin(lab, keep[keep > 0]) & ~seeds
    return (grown & ~_brighter_than_row(lin, grown | seeds)) | seeds


def _brighter_than_row(lin, sky):
    """(h, w) bool: pixels of ``sky`` brighter than the median of ``sky`` in their row
    (±ROW_BAND px) by more than TREND_LUM in log Y. A clear sky varies slowly along a
    row; a soft cloud as smooth and as coloured as a sunset sky is brighter than the
    sky beside it (render-back seed 1, case04: 1.45× its row's median), and the seeds
    must not grow into it."""
    y = np.log(np.maximum(luminance(lin), 1e-5))
    out = np.zeros(sky.shape, bool)
    for r in range(y.shape[0]):
        lo, hi = max(0, r - ROW_BAND), r + ROW_BAND + 1
        band = sky[lo:hi]
        if band.sum() < 8 or not sky[r].any():
            continue
        out[r] = sky[r] & (y[r] > np.median(y[lo:hi][band]) + TREND_LUM)
    return out


def shadowed_seeds(lin: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kept, shadowed) (h, w) bool: the seeds less the skylit bodies of clouds among
    them, and those bodies.

    A cumulus bank's shadowed lobes are lit by the blue sky and keep its tint, and where
    the bank fills their rows they make the seeds' trend too (``consistent_seeds`` sees
    nothing). Two things give them away: they are textured (shaded lobes; clear sky is
    as smooth as the photo's noise) and darker than the clear sky above them, where a
    clear sky brightens towards the horizon. A component (8-connected, at least
    ``TEXTURE_MIN_PX``) is such a body when its median ``ground.roughness`` is
    ``TEXTURE_RATIO`` or more times that of the smoothest large component (but under the
    ground's ``ground.ROUGH_TEXTURE``: a snow field's skylit parts) and its median
    log Y is ``SHADOW_LUM`` or more below that of the nearest pixel of a smooth large
    component above each of its pixels in its column (on at least half of them); so is
    a small component within ``SHADOW_SMALL_PX`` of such a body. Thin wisps on a
    deep-blue sky are as textured, but that sky darkens upwards, so they stay. Nothing
    is dropped when fewer than ``MIN_SEEDS`` would remain."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(seeds.astype(np.uint8), connectivity=8)
    big = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= TEXTURE_MIN_PX]
    none = np.zeros_like(seeds)
    if len(big) < 2:
        return seeds, none
    r = roughness(lin)
    med = {i: float(np.median(r[lab == i])) for i in big}
    largest = max(stats[i, cv2.CC_STAT_AREA] for i in big)
    ref = min(med[i] for i in big if stats[i, cv2.CC_STAT_AREA] >= TEXTURE_REF_SHARE * largest)
    # rougher than ROUGH_TEXTURE is the ground's texture (snow between rocks), not a cloud's
    textured = [i for i in big if TEXTURE_RATIO * max(ref, 1e-4) <= med[i] < ROUGH_TEXTURE]
    if not textured:
        return seeds, none
    ly = np.log(np.maximum(luminance(lin), 1e-5))
    clear = np.isin(lab, [i for i in big if i not in textured])      # the smooth, large components
    above = _last_above(clear, ly)
    shadowed = _darker_than_above(lab, textured, ly, above)
    if shadowed:
        # the small components among the bodies (too small to judge their texture), when
        # as dark: left as seeds they would pin the sky model to the shadows around them
        k = 2 * SHADOW_SMALL_PX + 1
        near = cv2.dilate(np.isin(lab, shadowed).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        small = [i for i in np.unique(lab[near & seeds]) if i > 0 and i not in big]
        shadowed += _darker_than_above(lab, small, ly, above)
    out = np.isin(lab, shadowed)
    kept = seeds & ~out
    # a body attached to a smooth component (the haze band under a bank) is one part of it
    # much darker than the rest: its own trend shows it
    out |= _dark_parts(ly, kept & clear)
    kept = seeds & ~out
    if kept.sum() < MIN_SEEDS:
        return seeds, none
    return kept, out


def _dark_parts(ly: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """(h, w) bool: the parts of the large components of ``seeds`` (h, w) bool whose log Y
    (``ly`` (h, w)) lies ``DARK_TREND_LUM`` or more below their component's smooth trend
    (least squares on 1, y, x, y², refitted without the outliers), grown through the
    pixels half as far below it; each part with at least ``DARK_MIN_PX`` of the first,
    at most half of its component, off the frame's sides and top. A
    clear sky's luminance follows its elevation and azimuth smoothly; a cloud's
    skylit base rising from the haze band beneath a bank keeps the sky's tint but sits
    a fifth darker than the band (the cc0 cumulus photo's fill smudge)."""
    h, w = seeds.shape
    out = np.zeros_like(seeds)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(seeds.astype(np.uint8), connectivity=8)
    yy, xx = np.mgrid[0:h, 0:w] / float(max(h, w))
    for i in range(1, n):
        area = int(stats[i, cv2.CC_STAT_AREA])
        if area < TEXTURE_MIN_PX:
            continue
        comp = lab == i
        y, x, v = yy[comp], xx[comp], ly[comp]
        A = np.stack([np.ones_like(y), y, x, y * y], axis=1)
        fit = np.ones(v.size, bool)
        for _ in range(DARK_TREND_PASSES):
            coef = np.linalg.lstsq(A[fit], v[fit], rcond=None)[0]
            res = v - A @ coef
            fit = np.abs(res) < max(0.5 * DARK_TREND_LUM, 2.5 * float(np.median(np.abs(res))))
        dark, weak = np.zeros_like(seeds), np.zeros_like(seeds)
        dark[comp], weak[comp] = res <= -DARK_TREND_LUM, res <= -0.5 * DARK_TREND_LUM
        # hysteresis: a part is where it is half as dark, around a core that is that dark
        m, bl, bs, _ = cv2.connectedComponentsWithStats(weak.astype(np.uint8), connectivity=8)
        for j in range(1, m):
            x0, y0, bw, _, a = (int(t) for t in bs[j])
            part = bl == j
            if (int((part & dark).sum()) >= DARK_MIN_PX and a <= 0.5 * area
                    and x0 > 0 and y0 > 0 and x0 + bw < w):
                out |= part
    return out


def _darker_than_above(lab: np.ndarray, ids: list, ly: np.ndarray, above: np.ndarray) -> list:
    """The labels among ``ids`` whose component in ``lab`` (h, w) int has its median log Y
    (``ly`` (h, w)) ``SHADOW_LUM`` or more below ``above`` (h, w), log Y of the clear sky
    above each pixel (``_last_above``; NaN: none), on at least half of its pixels."""
    out = []
    for i in ids:
        comp = lab == i
        d = ly[comp] - above[comp]
        d = d[np.isfinite(d)]
        if d.size and d.size >= 0.5 * comp.sum() and float(np.median(d)) <= -SHADOW_LUM:
            out.append(int(i))
    return out


def _last_above(mask: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(h, w) float: ``values`` at the nearest ``mask`` pixel strictly above each pixel
    in its column (both (h, w)); NaN where there is none."""
    last = np.vstack([np.full((1, mask.shape[1]), -1), _last_row(mask)[:-1]])   # strictly above
    cols = np.broadcast_to(np.arange(mask.shape[1])[None, :], mask.shape)
    out = values[np.maximum(last, 0), cols].astype(np.float64)
    out[last < 0] = np.nan
    return out


def fit_sky(lin: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The sky model S (h, w, 3) linear: the Laplace fill of the seeds (their own values
    lightly smoothed), then smoothed again (σ 3 px, less on small images)."""
    from .poisson import laplace_fill
    sm = cv2.GaussianBlur(lin, (0, 0), 1.0)
    sky, _ = laplace_fill(sm, ~seeds, tol=1e-3)
    sigma = min(3.0, max(0.5, max(lin.shape[:2]) / 100.0))
    return cv2.GaussianBlur(sky, (0, 0), sigma).astype(np.float32)
