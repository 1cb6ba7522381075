"""Cloud mask by deviation from a smooth model of the clear sky.

The chroma classifier (paper §4.1, ``cloud_mask.py``) asks "is this pixel blue?"; a
dark, neutral, shadowed cloud on a blue sky can pass, and a pale tower never fails.
Here the question is "how much of the clear sky that would be here does this pixel
hide?" — the benchmark truth's own question (alpha ≥ 0.5):

1. Confident sky seeds (``sky_seeds``): blue pixels of the sky region (linear blue
   share B/(R+G+B) ≥ ``SEED_BLUE``, display chroma ≥ ``SEED_CHROMA``, the bluer 70 %),
   eroded (module ``sky_seeds``); those brighter than the seeds' smooth trend dropped
   (``consistent_seeds``: the shadowed side of a cloud lit by a bluish sky keeps the
   sky's tint); grown (``extend_seeds``) through the smooth, coloured sky around them (a
   sunset's warm lower sky is not blue, but as smooth as the blue above it). Fewer
   than ``OVERCAST_SEEDS`` of the region → overcast (no clear-sky chroma anywhere).
2. The sky model S(q) (``fit_sky``): the Laplace fill of the seeds' colours (linear
   RGB, per channel, ``poisson.laplace_fill``), smoothed; seeds the fill itself calls
   unlike the sky are dropped and S refitted.
3. The clouds' colour C (``cloud_colour``): grey, unless the brightest candidate
   pixels are clearly coloured (sunset light).
4. Per pixel, linear unmixing (``unmix_alpha``): I ≈ u·C + v·S (least squares, any
   cloud brightness u), α = 1 − v; score = α / 0.5. Where S is close to C's direction
   (a grey sky, a sunset cloud on a sunset sky) the luminance deviation
   |log(Y / Y_S)| / ``LUM_DEV`` counts too. A thick area ≥ 1.35× the sky's luminance
   touching the candidates is skylit cloud (``skylit_cloud``), but not a translucent rim
   along the clear sky that the unmixing measures at α < 0.5 (``translucent_rim``: a soft
   cloud's edge, several pixels wide). Cloud where score ≥ 1 (median-smoothed;
   islands under ``MIN_ISLAND`` of the region removed).
5. Ground exclusion (``ground.exclude_ground``): candidate pixels the cloud + sky mix
   does not explain (``unmix_residual``, relative to |I| + ``RESIDUAL_FLOOR``: beige
   stone, rock, vegetation) with ground evidence, connected to the ground below the
   region, are ground, with what lies below them in their column; then the speckled
   candidates touching the object (snow between rocks) and the islands it encloses.
   With ``grow_region`` (automatic regions), a cloud base the border cut off is given
   back (``ground.extend_below_border``).
6. Steps 3–5 run twice: C again from the clouds found.
7. Edges: decisions at ``WORK_SIDE`` pixels (a photo under ``MIN_WORK_SIDE`` enlarged to it); the soft map is brought to the caller's
   resolution through a guided filter (opencv-contrib ``ximgproc.guidedFilter``) on the
   photo itself and thresholded at 0.5; the soft map is returned in ``info`` for
   callers that can use a weight.

``refine_region`` gives an automatic sky region back the dark, neutral, shadowed side
of a cloud low in the frame that the automatic border cut off (a straight vertical edge
through the cloud comes from the region, not from the classifier).

All of it is NumPy / OpenCV, no bpy. Units: linear Rec.709 RGB in, masks (H, W) bool.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from ..colour import linear_to_srgb, luminance
from .ground import exclude_ground, extend_below_border
from .sky_seeds import chromaticity as _chromaticity
from .sky_seeds import consistent_seeds, extend_seeds, fit_sky, shadowed_seeds, sky_seeds

WORK_SIDE = 320        # decisions at this longest side (pixels)
MIN_WORK_SIDE = 64     # smaller photos are enlarged to this for the decisions (pixels)
OVERCAST_SEEDS = 0.03  # fewer seeds than this share of the region: overcast
ALPHA_PLAUSIBLE = 1.2  # an unmixed α above this is no measure where the unmixing is unreliable
UNMIX_SIN2 = 0.08      # sky this far from the cloud colour (sin² of the angle) makes the unmixing fully reliable
WARM_CLOUD = 0.7       # cloud colour with every channel ≥ this (of the largest) is taken as grey
CHROMA_DEV = 0.5       # first look: chromaticity moved ≥ this fraction of the way to grey
LUM_DEV = 0.35         # cloud: |log(Y / Y_sky)| ≥ this (a factor 1.42), where colour cannot tell
LUM_BRIGHT = 0.7       # cloud anywhere: log(Y / Y_sky) ≥ this (twice as bright as the sky) …
BRIGHT_OPEN_PX = 2     # … over an area this thick (radius, px at WORK_SIDE), not along a rim
SKYLIT_LUM = 0.30      # skylit shadow: log(Y / Y_sky) ≥ this (a factor 1.35) with the sky's tint …
SKYLIT_OPEN_PX = 3     # … over an area this thick (radius, px at WORK_SIDE; translucent edges are thinner)
SKYLIT_SCORE = 1.2     # the score given to it (cloud, a little above the boundary)
BODY_NEAR_PX = 6       # a shadowed body (``sky_seeds.shadowed_seeds``) this close to the candidates is cloud
SHADOW_NEAR_PX = 3     # a skylit body among the seeds (``shadowed_seeds``) is cloud with the pixels not
                       # brighter than the sky this close to it (the seeds were eroded; their fringe)
NEUTRAL_MIN = 0.04     # sky chromaticity this close to grey: colour cannot tell, luminance must
RESIDUAL_FLOOR = 0.01   # linear: the unmixing residual is relative to |I| + this (sensor noise on a dark cloud base)
RIM_ALPHA = 0.2        # translucent rim: an unmixed α from this to 0.5 …
RIM_REL = 0.5          # … where the unmixing is at least this reliable …
RIM_PX = 10            # … within this distance of the clear-sky seeds (px at WORK_SIDE)
FIRST_LOOK = 1.0       # the first look's cloud (chroma_distance_score ≥ this): its colour is the unmixing's
                       # start (1.5 saw nothing of a faint warm cloud on a sunset sky)
MIN_ISLAND = 0.0005    # islands (either class) smaller than this share of the region are removed


def _resize(img, size_wh, interp=cv2.INTER_AREA):
    return cv2.resize(img, size_wh, interpolation=interp)


def _back(mask: np.ndarray, shape_hw) -> np.ndarray:
    """A decision-size mask (h, w) bool at the caller's (H, W): nearest when enlarging,
    majority (area mean ≥ 0.5) when shrinking an enlarged tiny photo's mask."""
    H, W = shape_hw
    if mask.shape == (H, W):
        return mask.copy()
    if mask.shape[0] > H:
        return _resize(mask.astype(np.float32), (W, H), cv2.INTER_AREA) >= 0.5
    return _resize(mask.astype(np.uint8), (W, H), cv2.INTER_NEAREST) > 0


def _unmix(lin: np.ndarray, sky: np.ndarray, cloud_colour) -> tuple:
    """Least squares I ≈ u·g + v·S per pixel, g the unit cloud colour (3,), S the sky
    (h, w, 3): (g, u (h, w), v (h, w), det (h, w) of the 2 × 2 normal equations, |S|² (h, w))."""
    g = np.asarray(cloud_colour, np.float32)
    g = g / max(float(np.linalg.norm(g)), 1e-9)
    gs = sky @ g
    ss = (sky * sky).sum(axis=-1)
    gi = lin @ g
    si = (sky * lin).sum(axis=-1)
    det = ss - gs * gs                        # |g|² = 1
    v = (si - gs * gi) / np.maximum(det, 1e-9)
    return g, gi - v * gs, v, det, ss


def unmix_alpha(lin: np.ndarray, sky: np.ndarray, cloud_colour=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Linear unmixing of each pixel into cloud and the sky behind it:
    I ≈ u·C + v·S in linear RGB (C the cloud's colour, any brightness u), least squares
    per pixel (2 × 2 normal equations); α = 1 − v is the share of the sky the cloud
    hides (whatever the cloud's brightness: a dark shadowed cloud and a sunlit one
    both have α ≈ 1). Returns (α (h, w), reliability (h, w) in [0, 1]: how far S is
    from C's direction, sin²(angle between S and C) / ``UNMIX_SIN2``)."""
    g, u, v, det, ss = _unmix(lin, sky, cloud_colour)
    sin2 = det / np.maximum(ss, 1e-9)
    return (1.0 - v).astype(np.float32), np.clip(sin2 / UNMIX_SIN2, 0.0, 1.0).astype(np.float32)


def unmix_residual(lin: np.ndarray, sky: np.ndarray, cloud_colour=(1.0, 1.0, 1.0)) -> np.ndarray:
    """|I − u·C − v·S| / |I| (h, w) of the unmixing: what a mix of cloud and sky does
    not explain (a cloud, noisy or dark, is explained to ~0.005; a beige tower, green
    trees, rock and snow fields with rocks are not: ≥ 0.01–0.05)."""
    g, u, v, _, _ = _unmix(lin, sky, cloud_colour)
    r = lin - u[..., None] * g - v[..., None] * sky
    return (np.linalg.norm(r, axis=-1) / (np.linalg.norm(lin, axis=-1) + RESIDUAL_FLOOR)).astype(np.float32)


def chroma_distance_score(lin: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """A first, colour-blind look (h, w): the pixel's chromaticity distance from the
    sky's as a fraction (/ CHROMA_DEV) of the sky's distance from grey, or the
    luminance deviation / LUM_DEV, whichever is larger; ≥ 1 = unlike the sky."""
    chi, chi_s = _chromaticity(lin), _chromaticity(sky)
    to_grey = np.linalg.norm(chi_s - 1.0 / 3.0, axis=-1)
    c = np.linalg.norm(chi - chi_s, axis=-1) / np.maximum(to_grey, NEUTRAL_MIN) / CHROMA_DEV
    l_dev = np.abs(np.log(np.maximum(luminance(lin), 1e-5) / np.maximum(luminance(sky), 1e-5)))
    return np.maximum(c, l_dev / LUM_DEV).astype(np.float32)


def cloud_colour(lin: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """The clouds' colour (3,) linear, max 1: mean of the brightest third of the
    candidate pixels (what c_in's estimate looks at); grey when there are few, or
    when it is near grey (every channel ≥ ``WARM_CLOUD``)."""
    if cand.sum() < 30:
        return np.ones(3, np.float32)
    px = lin[cand]
    y = luminance(px)
    top = px[y >= np.percentile(y, 67)]
    c = top.mean(axis=0)
    c = c / max(float(c.max()), 1e-6)
    # daylight clouds are grey enough for the unmixing; only a clearly coloured light
    # (sunset: blue under 0.7 of red) is worth its estimate, which a pale wall or fence
    # in the first look could otherwise tint
    if float(c.min()) >= WARM_CLOUD:
        return np.ones(3, np.float32)
    return c.astype(np.float32)


def deviation_score(lin: np.ndarray, sky: np.ndarray, colour=(1.0, 1.0, 1.0),
                    clear: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """score (h, w) float32: ≥ 1 = cloud (see module doc, step 3) and its parts.

    Where the sky's colour differs from the cloud's (reliability 1) the unmixed α
    decides (score = α / 0.5, so ≥ 1 where the cloud hides at least half of the sky:
    the truth's own threshold); where they are alike (grey sky, sunset cloud on a
    sunset sky), the luminance deviation |log(Y / Y_S)| / LUM_DEV counts too, and α only
    where it is plausible (≤ ``ALPHA_PLAUSIBLE``). With ``clear`` (h, w) bool, the
    confident clear sky, a translucent rim along it (``translucent_rim``) is left to α:
    the brightness rule does not make it cloud."""
    alpha, rel = unmix_alpha(lin, sky, colour)
    rim = None if clear is None else translucent_rim(alpha, rel, clear)
    c_score = np.clip(alpha, -1.0, 4.0) / 0.5
    y, ys = luminance(lin), luminance(sky)
    l_dev = np.abs(np.log(np.maximum(y, 1e-5) / np.maximum(ys, 1e-5)))
    l_score = l_dev / LUM_DEV
    # where the unmixing is ill-conditioned (sky and cloud nearly one colour) an α far
    # above 1 is no cloud, only noise divided by a small determinant (a sunset glow)
    c_low = np.where(alpha <= ALPHA_PLAUSIBLE, c_score, 0.0)
    score = rel * c_score + (1.0 - rel) * np.maximum(c_low, l_score)
    # much brighter than the sky is cloud whatever its tint: a real cloud's shadowed
    # side is lit by the blue sky and keeps some of its colour (the unmixing alone would
    # call it thin)
    l_bright = np.log(np.maximum(y, 1e-5) / np.maximum(ys, 1e-5)) / LUM_BRIGHT
    if rim is not None:
        l_bright = np.where(rim, np.minimum(l_bright, score), l_bright)
    # … but only over areas: a bright cloud's translucent rim (α 0.3–0.5, the truth's
    # sky side) is as much brighter than a dark blue sky, and it is a thin ring
    only = ((l_bright >= 1.0) & (score < 1.0)).astype(np.uint8)
    if only.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * BRIGHT_OPEN_PX + 1,) * 2)
        thick = cv2.morphologyEx(only, cv2.MORPH_OPEN, k) > 0
        l_bright = np.where(thick | (only == 0), l_bright, np.minimum(l_bright, score))
    score = np.maximum(score, l_bright)
    return score.astype(np.float32), {"alpha": alpha, "reliability": rel, "luminance": l_score,
                                 "rim": np.zeros(alpha.shape, bool) if rim is None else rim}


def translucent_rim(alpha: np.ndarray, rel: np.ndarray, clear: np.ndarray) -> np.ndarray:
    """(h, w) bool: pixels the unmixing reliably measures as a mix of cloud and sky with
    the sky winning, RIM_ALPHA ≤ α < 0.5, reliability ≥ RIM_REL. The brightness rules
    (``l_bright``, ``skylit_cloud``) leave them to the unmixing: on a soft cloud's edge
    they are the translucent rim, several pixels wide, where the unmixed α follows the
    true coverage (0.41 against 0.39, median, on the render-back halos), while a skylit
    shadow keeps the sky's tint at more than its brightness, which unmixes to α < 0."""
    mixed = (rel >= RIM_REL) & (alpha >= RIM_ALPHA) & (alpha < 0.5)
    if not mixed.any() or not clear.any():
        return np.zeros_like(mixed)
    dist = cv2.distanceTransform((~clear).astype(np.uint8), cv2.DIST_L2, 3)
    return mixed & (dist <= RIM_PX)      # a rim lies along the clear sky; a skylit body need not


def skylit_cloud(lin: np.ndarray, sky: np.ndarray, free: np.ndarray, cloud: np.ndarray,
                 shadowed: np.ndarray | None = None) -> np.ndarray:
    """The shadowed side of a cloud lit by the blue sky (h, w) bool: it keeps the sky's
    tint, so the unmixing calls it sky, but it is brighter than the sky model there by
    ``SKYLIT_LUM`` or more; or it is one of the ``shadowed`` (h, w) bool seed components
    (``sky_seeds.shadowed_seeds``: textured, darker than the clear sky above), with the
    pixels not brighter than the sky model within ``SHADOW_NEAR_PX`` of it. A
    translucent edge of a sunlit cloud is as bright, but thin (a few pixels at the
    decision size); the skylit side is a thick area touching the cloud. So: those
    ``free`` pixels, opened by a disc of ``SKYLIT_OPEN_PX`` radius, grown back into them
    by as much, in components touching ``cloud``; the shadowed bodies' pixels are not
    opened (their own test made them cloud) and count when within ``BODY_NEAR_PX``."""
    lr = np.log(np.maximum(luminance(lin), 1e-5) / np.maximum(luminance(sky), 1e-5))
    bright = free & (lr >= SKYLIT_LUM)
    body = np.zeros_like(free)
    if shadowed is not None and shadowed.any():
        k = 2 * SHADOW_NEAR_PX + 1
        body = free & (lr <= 0.0) & (cv2.dilate(shadowed.astype(np.uint8), np.ones((k, k), np.uint8)) > 0)
        bright |= body
    if not bright.any() or not cloud.any():
        return np.zeros_like(free)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * SKYLIT_OPEN_PX + 1,) * 2)
    thick = cv2.morphologyEx(bright.astype(np.uint8), cv2.MORPH_OPEN, k) > 0
    # the shadowed bodies are cloud by their own test, however thin (a base rising
    # from the haze band); the opening is for the translucent rims of the bright test
    thick = ((cv2.dilate(thick.astype(np.uint8), k) > 0) & bright) | body
    n, lab = cv2.connectedComponents(thick.astype(np.uint8), connectivity=8)
    touch = np.unique(lab[cv2.dilate(cloud.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0])
    if body.any():   # a body may sit a few pixels off the candidates, behind its own fringe
        k = 2 * BODY_NEAR_PX + 1
        near = cv2.dilate(cloud.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        touch = np.union1d(touch, np.unique(lab[near & body]))
    return np.isin(lab, touch[touch > 0])


def _remove_islands(mask: np.ndarray, within: np.ndarray, min_px: int) -> np.ndarray:
    """Remove components of ``mask`` and fill holes of it smaller than min_px (inside ``within``)."""
    out = mask.copy()
    for val in (True, False):
        m = (out == val) & within
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=4)
        small = np.zeros(n, bool)
        small[1:] = stats[1:, cv2.CC_STAT_AREA] < min_px
        flip = small[lab] & m
        out[flip] = not val
    return out & within


def classify_sky_model(linear: np.ndarray, region: np.ndarray, work_side: int = WORK_SIDE,
                       guided: bool = True, grow_region: bool = False) -> tuple[np.ndarray, dict]:
    """The cloud mask of the sky region by deviation from a smooth clear-sky model.

    linear  (H, W, 3) float32 linear Rec.709 (the analysis' working image)
    region  (H, W) bool: the sky region (automatic, crop, horizon or painted)
    Returns (cloud (H, W) bool ⊆ region, info): info holds
      method      "sky_model"
      confidence  mean over the region of min(1, |score − 1|) — 1 = every pixel far from
                  the decision boundary, 0 = all on it
      overcast    True when fewer than OVERCAST_SEEDS of the region look like clear sky
                  (the caller then takes the whole region as cloud, grey c_in)
      clear       True when (not overcast) the mask is under 0.2 % of the region
      seeds_fraction, cloud_fraction_of_region, ground_removed_fraction, warnings,
      cloud_colour, work_size, seconds; and the arrays (drop them before writing JSON)
      ``soft`` (H, W) float32 in [0, 1] (the guided-filtered cloud weight), ``sky``
      (h, w, 3) the sky model at the decision size, ``clear_sky`` (H, W) bool the
      confident clear-sky seeds outside the mask (the Laplace fill's anchor), ``region``
      (H, W) bool the region used (grown by the cut-off cloud bases with ``grow_region``).
    The region is used as given: run ``refine_region`` on an automatic one first, and
    pass ``grow_region=True`` only for an automatic one (``ground.extend_below_border``).
    """
    t0 = time.perf_counter()
    lin_full = np.asarray(linear, np.float32)
    H, W = lin_full.shape[:2]
    region = np.asarray(region, bool)
    # decisions at work_side; a tiny photo is enlarged (nearest) to MIN_WORK_SIDE so that
    # the filters sized for the work size do not wipe out clouds a few pixels wide
    scale = min(1.0, work_side / max(H, W))
    if max(H, W) < MIN_WORK_SIDE:
        scale = MIN_WORK_SIDE / max(H, W)
    size = (max(8, round(W * scale)), max(8, round(H * scale)))
    if scale < 1.0:
        lin = _resize(lin_full, size)
        reg = _resize(region.astype(np.float32), size) > 0.5
    elif scale > 1.0:
        lin = _resize(lin_full, size, cv2.INTER_NEAREST)
        reg = _resize(region.astype(np.uint8), size, cv2.INTER_NEAREST) > 0
    else:
        lin, reg = lin_full.copy(), region.copy()
    n_reg = int(reg.sum())
    info: dict = {"method": "sky_model", "work_size": [int(size[0]), int(size[1])], "warnings": []}
    if n_reg == 0:
        info.update(overcast=False, clear=True, confidence=0.0, clear_sky=np.zeros((H, W), bool),
                    seconds=time.perf_counter() - t0)
        return np.zeros((H, W), bool), info

    seeds = sky_seeds(lin, reg)
    seeds_fraction = float(seeds.sum()) / n_reg
    info["seeds_fraction"] = round(seeds_fraction, 4)
    if seeds_fraction < OVERCAST_SEEDS:
        info.update(overcast=True, clear=False, confidence=round(1.0 - seeds_fraction / OVERCAST_SEEDS, 3),
                    cloud_fraction_of_region=1.0, clear_sky=np.zeros((H, W), bool),
                    seconds=time.perf_counter() - t0)
        info["warnings"].append(f"overcast: only {seeds_fraction:.1%} of the sky region looks like clear sky")
        return region.copy(), info

    seeds, shadowed = shadowed_seeds(lin, extend_seeds(lin, reg, consistent_seeds(lin, seeds, reg)))
    info["shadowed_seeds_fraction"] = round(float(shadowed.sum()) / n_reg, 4)
    sky = fit_sky(lin, seeds)
    # seeds that the fit itself calls unlike the sky (the dark, translucent parts of a
    # cloud keep the sky's chromaticity at a tenth of its brightness) are dropped, twice
    for _ in range(2):
        sc0 = chroma_distance_score(lin, sky)
        bad = seeds & (sc0 >= 1.0)
        if bad.sum() < 0.002 * seeds.sum():
            break
        grown_bad = cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        if (seeds & ~grown_bad).sum() < 20:
            break
        seeds = seeds & ~grown_bad
        sky = fit_sky(lin, seeds)
    first = chroma_distance_score(lin, sky)
    low = np.zeros_like(reg)
    low[:-1] = ~reg[1:]
    band = cv2.dilate(low.astype(np.uint8), np.ones((17, 17), np.uint8)).astype(bool)
    tex_src = lin_full if max(H, W) <= 768 else _resize(lin_full, (round(W * 768 / max(H, W)),
                                                                   round(H * 768 / max(H, W))))
    colour = cloud_colour(lin, reg & (first >= FIRST_LOOK) & ~seeds & ~band)

    def decide(colour):
        sc, parts = deviation_score(lin, sky, colour, clear=seeds)
        sc = cv2.medianBlur(np.ascontiguousarray(np.minimum(sc, 4.0), np.float32), 3)
        cand = reg & (sc >= 1.0) & ~seeds
        sl = skylit_cloud(lin, sky, reg & ~seeds & ~cand & ~parts["rim"], cand, shadowed)
        sc = np.where(sl, np.maximum(sc, SKYLIT_SCORE), sc)
        cand |= sl
        cand = _remove_islands(cand, reg, max(2, int(MIN_ISLAND * n_reg)))
        warm = float(np.min(colour)) < WARM_CLOUD
        cl, gr = exclude_ground(cand, reg, lin, unmix_residual(lin, sky, colour), tex_src, warm,
                                rough_sky=scale <= 1.0)
        return sc, cl, gr

    # two passes: the clouds' colour from the first look, then again from the clouds
    # found (the first look can include ground objects reaching into the sky)
    score, cloud_s, ground = decide(colour)
    colour2 = cloud_colour(lin, cloud_s & (score >= 1.5) & ~band)
    if float(np.abs(colour2 - colour).max()) > 0.03:
        colour = colour2
        score, cloud_s, ground = decide(colour)
    info["cloud_colour"] = [round(float(v), 4) for v in colour]
    info["ground_removed_fraction"] = round(float(ground.sum()) / n_reg, 4)
    if grow_region:
        base = extend_below_border(lin, reg, cloud_s)
        cloud_s = cloud_s | base
        score = np.where(base, np.maximum(score, 1.5), score)
        reg = reg | base
        if base.any():
            up = _back(base, (H, W))
            region = region | up
        info["region_grown_fraction"] = round(float(base.sum()) / n_reg, 4)

    # back to the caller's resolution: guided filter on the photo (display values)
    soft_s = np.where(cloud_s, np.clip(0.5 + 0.5 * (score - 1.0), 0.5, 1.0),
                      np.clip(0.5 * score, 0.0, 0.499)).astype(np.float32)
    soft_s[~reg] = 0.0
    soft_s[ground] = 0.0
    use_guided = guided and hasattr(cv2, "ximgproc")
    if scale > 1.0:
        # enlarged tiny photo: the guided filter at the work size, then back (area mean)
        soft = soft_s
        if use_guided:
            soft = cv2.ximgproc.guidedFilter(linear_to_srgb(lin).astype(np.float32), soft, 2, 1e-3)
        soft = _resize(soft.astype(np.float32), (W, H), cv2.INTER_AREA)
    else:
        soft = _resize(soft_s, (W, H), cv2.INTER_LINEAR) if (H, W) != soft_s.shape else soft_s
        if use_guided:
            r = max(2, int(round(2.0 / scale)))
            soft = cv2.ximgproc.guidedFilter(linear_to_srgb(lin_full).astype(np.float32),
                                             soft.astype(np.float32), r, 1e-3)
    soft = np.clip(soft, 0.0, 1.0).astype(np.float32)
    cloud = (soft >= 0.5) & region
    n_cloud = int(cloud.sum())
    n_region_full = int(region.sum())
    clear = n_cloud < max(4, 0.002 * n_region_full)
    conf = float(np.mean(np.minimum(1.0, np.abs(score[reg] - 1.0))))
    clear_sky = _back(seeds, (H, W))
    clear_sky &= region & ~cloud
    info.update(overcast=False, clear=bool(clear), confidence=round(conf, 3),
                cloud_fraction_of_region=round(n_cloud / max(1, n_region_full), 4),
                soft=soft, sky=sky, clear_sky=clear_sky, region=region, seconds=time.perf_counter() - t0)
    if clear:
        info["warnings"].append("clear sky: no cloud found in the sky region")
    return cloud, info


NEUTRAL_DARK_DISCOUNT = 0.5   # ground evidence taken off neutral pixels when re-finding the border
REFINE_NEUTRAL = 0.05         # chromaticity distance from grey below which a pixel is neutral


def refine_region(linear: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, dict]:
    """The automatic sky region, with the shadowed parts of clouds given back.

    The automatic border (sky_region.detect_border) counts darkness as ground evidence,
    so the dark, neutral grey shadowed side of a cloud low in the frame is cut off
    with a straight vertical edge. Here the border is found again by
    the same dynamic programme (``sky_region.border_dp``) on the same ground evidence
    less ``NEUTRAL_DARK_DISCOUNT`` where a pixel is neutral grey (chromaticity within
    ``REFINE_NEUTRAL`` of grey: not green, not warm, not sea-blue) and darker than the
    sky, whose darkness then does not count either; the region grows by what lies
    above the new border and is connected to the old region. Use it only on an
    automatic region (a user's crop, horizon or painted mask is the user's say).

    linear (H, W, 3) linear RGB; region (H, W) bool (automatic). Returns (region (H, W)
    bool ⊇ region, info with the added fraction).
    """
    from . import sky_region as SR
    h, w = linear.shape[:2]
    side = getattr(SR, "_DETECT_SIDE", 192)
    tside = getattr(SR, "_TEXTURE_SIDE", 768)
    scale = min(1.0, side / max(h, w))
    small = _resize(linear, (max(8, round(w * scale)), max(8, round(h * scale))))
    tscale = min(1.0, tside / max(h, w))
    tex_img = linear if tscale >= 1.0 else _resize(linear, (round(w * tscale), round(h * tscale)))
    g = SR.ground_score(small, tex_img)
    neutral = np.linalg.norm(_chromaticity(small) - 1.0 / 3.0, axis=-1) < REFINE_NEUTRAL
    y = luminance(small)
    y_ref = max(float(np.percentile(y[: max(2, small.shape[0] // 5)], 90)), 1e-4)
    t_dark = np.clip(np.log(0.35 * y_ref / (y + 1e-4)) / np.log(3.0), -1.5, 1.0)
    # dark neutral pixels (a cloud's shadowed side): their darkness does not count, and
    # a little less evidence besides; pale neutral ones (walls, fences, snow) keep theirs
    dark_neutral = neutral & (t_dark > 0.0)
    b_small = SR.border_dp(g - dark_neutral * (t_dark + NEUTRAL_DARK_DISCOUNT))
    xs = (np.arange(w) + 0.5) * small.shape[1] / w - 0.5
    border = np.interp(xs, np.arange(small.shape[1]), b_small.astype(np.float64)) * h / small.shape[0]
    above = (np.arange(h)[:, None] + 0.5) < border[None, :]
    grown = above | region
    n, lab = cv2.connectedComponents(grown.astype(np.uint8), connectivity=4)
    keep = np.unique(lab[region])
    grown = np.isin(lab, keep[keep > 0])
    return grown, {"added_fraction": round(float((grown & ~region).mean()), 4)}
