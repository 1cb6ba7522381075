"""Ground objects standing in the sky region: told apart from cloud.

A tower, a snow ridge or pale roofs reach up into the sky region, and the sky-model
classifier (``sky_model.py``) sees them as "not sky" like a cloud. What tells them
apart, at the decision size (h, w):

- they are not a mix of cloud and sky: the unmixing residual (``sky_model.unmix_residual``,
  normalised by |I| plus a noise floor so a dark, noisy cloud base stays explained)
  is high on beige stone, rock, vegetation;
- they carry the sky-region detector's ground evidence (``ground_evidence``: texture,
  vegetation, warm colour) less its darkness term (a cloud's shadowed side is as dark
  as ground);
- they stand on the ground: connected to the region's lower edge, and whatever lies
  below an object pixel in its column is object too;
- their bright parts (snow patches between rocks, a lit wall) are explained by cloud +
  sky, but they are enclosed by the object: a candidate island whose surroundings are
  mostly object (or ground below the region) is object. A cloud behind the ground only
  touches it along its base; its top borders the sky;
- a tower's lit tip is explained by cloud + sky and borders the sky, but it caps a tall,
  narrow object within its columns: a cloud behind the tower is wider than it.

All NumPy / OpenCV; masks (h, w) bool.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..colour import luminance

GROUND_RESIDUAL = 0.012        # unexplained by cloud + sky (relative) above this …
GROUND_EVIDENCE = 0.0          # … with ground evidence above this: object-like
GROUND_RESIDUAL_WEAK = 0.006   # near the ground, this residual is enough, and so it is anywhere …
GROUND_EVIDENCE_STRONG = 0.25  # … with ground evidence above this
WEAK_STEPS = 1                 # a found object grows through weakly unexplained pixels this far (px)
NEAR_GROUND_PX = 2             # "near the ground": within this many pixels above the region's lower edge
SPECKLE_OBJECT = 0.07         # a candidate touching an object is object when its median speckle is this
BASE_STEPS = 12               # a cut-off cloud base is grown at most this many pixels below the border …
BASE_STEP_LUM = 0.12          # … through pixels at most this much brighter in log Y than the one above …
BASE_STEP_DARKER = 0.45       # … or this much darker (a cloud's base darkens downwards; ground below is a brighter step or a hue) …
BASE_STEP_CHROMA = 0.02       # … and this close in chromaticity (L1, noise-floored) …
BASE_DRIFT_CHROMA = 0.04      # … and this close to the chromaticity at the border (no slow slide into the ground's hue) …
BASE_SPECKLE = 0.05           # … and this smooth at the pixel scale (a cloud, not rock or bushes)
BASE_MIN_DEPTH = 4            # grown only below a cloud this many pixels deep above the border
BASE_LOG_FLOOR = 0.005        # linear: added to Y before its log (steps and texture)
BASE_CHROMA_FLOOR = 0.004     # linear: added to each channel before the chromaticity (JPEG noise on a dark base)
ENCLOSED_RING_PX = 3           # an island's surroundings: a ring this wide around it
ENCLOSED_BY_OBJECT = 0.5       # island enclosed when this share of its ring is a found object …
ENCLOSED_BY_GROUND = 0.75      # … and this share is object or below the region (ground)
ENCLOSED_MAX_SHARE = 0.5       # never an island larger than this share of the object found so far
ROUGH_TEXTURE = 0.035          # "sky" this rough (``roughness``) is no sky: a snow field's shadowed parts keep the sky's colour …
ROUGH_WINDOW_PX = 7            # … judged over a window this wide …
ROUGH_SHARE = 0.3              # … where at least this share is that rough
CAP_TALL = 1.5                 # an object this many times taller than wide (a tower, a spire) …
CAP_GAP_PX = 3                 # … touched (across a gap of at most this) by candidates …
CAP_SPAN_PX = 2                # … capped by candidates lying within its columns (± this) …
CAP_COVER = 1 / 1.5            # … that cover at least this share of its width …
CAP_MAX_SHARE = 0.5            # … and are at most this share of its area: its lit tip, not a cloud behind it


def _warm_term(lin: np.ndarray) -> np.ndarray:
    """``sky_region.ground_score``'s warm-colour term (h, w): 0.7 · clip((r − b) /
    (r + g + b + 0.05) / 0.06, −1, 1) on display (sRGB) values."""
    from ..colour import linear_to_srgb
    srgb = linear_to_srgb(lin)
    r, g, b = srgb[..., 0], srgb[..., 1], srgb[..., 2]
    return 0.7 * np.clip((r - b) / (r + g + b + 0.05) / 0.06, -1.0, 1.0)


def ground_evidence(lin: np.ndarray, texture_linear: np.ndarray | None = None,
                    warm_light: bool = False) -> np.ndarray:
    """The sky-region detector's ground evidence (``sky_region.ground_score``) less its
    darkness term: darkness is no evidence against cloud (a cloud's shadowed side is
    as dark as ground), so inside the sky region it must not count. Under a warm light
    (``warm_light``: the clouds' colour is a sunset's) warmth is no evidence either:
    the clouds take the light's colour. (h, w) float32."""
    from .sky_region import ground_score
    g = ground_score(lin, texture_linear)
    if warm_light:
        g = g - np.maximum(_warm_term(lin), 0.0)
    y = luminance(lin)
    h = lin.shape[0]
    y_ref = max(float(np.percentile(y[: max(2, h // 5)], 90)), 1e-4)
    t_dark = np.clip(np.log(0.35 * y_ref / (y + 1e-4)) / np.log(3.0), -1.5, 1.0)
    return (g - t_dark).astype(np.float32)


def speckle_texture(lin: np.ndarray, texture_linear: np.ndarray | None = None) -> np.ndarray:
    """Local contrast of log luminance that sensor and render noise do not make (h, w):
    on ``texture_linear`` (a larger copy of the photo, else ``lin``) log(Y + 0.01),
    median-filtered (3 px: noise out), |· − blur σ 2 px| averaged over σ 2 px, brought
    to lin's size. Snow between rocks ≈ 0.10; clouds ≤ 0.02, a 64-spp render's noisy
    shadowed side ≈ 0.06."""
    src = lin if texture_linear is None else texture_linear
    ly = np.log(luminance(src) + 0.01).astype(np.float32)
    ly = cv2.medianBlur(ly, 3)
    t = cv2.GaussianBlur(np.abs(ly - cv2.GaussianBlur(ly, (0, 0), 2.0)), (0, 0), 2.0)
    if t.shape != lin.shape[:2]:
        t = cv2.resize(t, (lin.shape[1], lin.shape[0]), interpolation=cv2.INTER_AREA)
    return t


def roughness(lin: np.ndarray, texture_linear: np.ndarray | None = None) -> np.ndarray:
    """Fine texture that edges do not make (h, w): |log(Y + 0.01) − its 5-px median|
    averaged over 5×5 px, on ``texture_linear`` (a larger copy of the photo, else
    ``lin``), brought to lin's size. A median keeps a smooth edge (a cloud's outline) and
    removes speckle, so unlike ``speckle_texture`` the sky beside a cloud stays ≈ 0 while
    a snow field between rocks is ≈ 0.1–0.4."""
    src = lin if texture_linear is None else texture_linear
    ly = np.log(luminance(src) + 0.01).astype(np.float32)
    t = cv2.blur(np.abs(ly - cv2.medianBlur(ly, 5)), (5, 5))
    if t.shape != lin.shape[:2]:
        t = cv2.resize(t, (lin.shape[1], lin.shape[0]), interpolation=cv2.INTER_AREA)
    return t


def _textured_neighbours(cand: np.ndarray, obj: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Components of ``cand`` (h, w) bool that touch the object ``obj`` and whose median
    ``speckle_texture`` is at least SPECKLE_OBJECT (snow fields between rocks)."""
    n, lab = cv2.connectedComponents(cand.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(cand)
    near = cv2.dilate(obj.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    touching = np.unique(lab[near & cand])
    out = np.zeros_like(cand)
    for i in touching[touching > 0]:
        comp = lab == i
        if float(np.median(texture[comp])) >= SPECKLE_OBJECT:
            out |= comp
    return out


def _enclosed_islands(cand: np.ndarray, obj: np.ndarray, outside: np.ndarray,
                      by_object: float = ENCLOSED_BY_OBJECT) -> np.ndarray:
    """Components of ``cand`` (h, w) bool enclosed by the object ``obj``: at least
    ``by_object`` of a ring ENCLOSED_RING_PX wide around them is object, and
    ENCLOSED_BY_GROUND is object or ``outside`` (below the region). (h, w) bool."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cand.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(cand)
    limit = max(1, int(ENCLOSED_MAX_SHARE * obj.sum()))
    k = np.ones((2 * ENCLOSED_RING_PX + 1, 2 * ENCLOSED_RING_PX + 1), np.uint8)
    out = np.zeros_like(cand)
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] > limit:
            continue
        x, y, w, h = (stats[i, j] for j in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                             cv2.CC_STAT_HEIGHT))
        r = ENCLOSED_RING_PX
        y0, y1, x0, x1 = max(0, y - r), min(cand.shape[0], y + h + r), max(0, x - r), min(cand.shape[1], x + w + r)
        comp = lab[y0:y1, x0:x1] == i
        ring = (cv2.dilate(comp.astype(np.uint8), k) > 0) & ~comp
        nr = max(1, int(ring.sum()))
        o = obj[y0:y1, x0:x1]
        if (ring & o).sum() >= by_object * nr and \
                (ring & (o | outside[y0:y1, x0:x1])).sum() >= ENCLOSED_BY_GROUND * nr:
            out[y0:y1, x0:x1] |= comp
    return out


def exclude_ground(cloud: np.ndarray, region: np.ndarray, lin: np.ndarray, residual: np.ndarray,
                   texture_linear: np.ndarray | None = None,
                   warm_light: bool = False, rough_sky: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Candidate cloud that is ground (a tower, snow, roofs standing in the sky region).

    cloud     (h, w) bool: the candidate cloud (unlike the sky)
    region    (h, w) bool: the sky region
    lin       (h, w, 3) linear RGB at the decision size
    residual  (h, w) float: the unmixing residual (``sky_model.unmix_residual``)
    texture_linear: a larger copy of the photo for the texture cue (or None)
    warm_light: the clouds' colour is warm (sunset): warmth is no ground evidence
    rough_sky: drop the candidate islands lying in speckled "sky" (``_rough_islands``);
              off for a tiny photo enlarged to the decision size, whose pixels are blocks

    Object-like candidate pixels are those a mix of cloud and sky does not explain
    (residual ≥ ``GROUND_RESIDUAL``) with some ground evidence (> ``GROUND_EVIDENCE``),
    or a little unexplained (≥ ``GROUND_RESIDUAL_WEAK``) with clear ground evidence
    (> ``GROUND_EVIDENCE_STRONG``; texture alone is not enough: a noisy render is
    textured but fully explained by cloud + sky). Those connected (4-neighbours,
    through object-like pixels) to the region's lower edge are ground, and so is every
    candidate pixel below an object-like one in its column (objects stand on the
    ground), the weakly unexplained rim around them, and the candidate islands the
    object encloses (``_enclosed_islands``) or rough "sky" does (``_rough_islands``). Returns (cloud without it, the ground
    part), (h, w) bool."""
    g = ground_evidence(lin, texture_linear, warm_light)
    res = cv2.GaussianBlur(np.asarray(residual, np.float32), (0, 0), 1.0)
    strong = cloud & (((res >= GROUND_RESIDUAL) & (g > GROUND_EVIDENCE)) |
                      ((res >= GROUND_RESIDUAL_WEAK) & (g > GROUND_EVIDENCE_STRONG)))
    weak = cloud & (res >= GROUND_RESIDUAL_WEAK)
    below = np.zeros_like(region)
    below[:-1] = ~region[1:]
    below[-1] = True
    k = 2 * NEAR_GROUND_PX + 1
    near_ground = cv2.dilate(below.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    touch = strong & near_ground
    texture = speckle_texture(lin, texture_linear)
    if not touch.any():
        ground = np.zeros_like(cloud)
        if rough_sky:
            ground = _rough_islands(cloud, region, roughness(lin, texture_linear), ground)
        return cloud & ~ground, ground
    n, lab = cv2.connectedComponents(strong.astype(np.uint8), connectivity=4)
    keep = np.unique(lab[touch])
    ground = np.isin(lab, keep[keep > 0])
    ground |= (np.maximum.accumulate(ground.astype(np.uint8), axis=0) > 0) & cloud
    # the weakly unexplained rim of the object (its soft, pale edge), a few pixels deep
    k3 = np.ones((3, 3), np.uint8)
    for _ in range(WEAK_STEPS):            # a bounded (geodesic) growth, not a flood
        nxt = ground | (cv2.dilate(ground.astype(np.uint8), k3).astype(bool) & weak)
        if nxt.sum() == ground.sum():
            break
        ground = nxt
    if ground.any():
        ground |= _textured_neighbours(cloud & ~ground, ground, texture)
        ground |= _enclosed_islands(cloud & ~ground, ground, ~region)
        ground |= _capping_islands(cloud & ~ground, ground)
    if rough_sky:
        ground |= _rough_islands(cloud & ~ground, region, roughness(lin, texture_linear), ground)
    return cloud & ~ground, ground


def _capping_islands(cand: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """The lit tip of a tower (h, w) bool: the components of ``cand`` (h, w) bool that
    touch a tall, narrow component of ``obj`` (h, w) bool (height ≥ CAP_TALL × width;
    across a gap of ≤ CAP_GAP_PX, the tip's dark edge) and lie within its columns
    (± CAP_SPAN_PX), when together they cover ≥ CAP_COVER of its width with at most
    CAP_MAX_SHARE of its area. A tower's white tip is as smooth and as bright as cloud,
    so colour and texture cannot tell; its shape can: a cloud behind a tower is wider
    than the tower, and a cloud behind a wide object (roofs, a ridge) caps no narrow one."""
    n_o, lab_o, st_o, _ = cv2.connectedComponentsWithStats(obj.astype(np.uint8), connectivity=8)
    n_c, lab_c, st_c, _ = cv2.connectedComponentsWithStats(cand.astype(np.uint8), connectivity=8)
    out = np.zeros_like(cand)
    if n_o <= 1 or n_c <= 1:
        return out
    k = np.ones((2 * CAP_GAP_PX + 1,) * 2, np.uint8)
    for i in range(1, n_o):
        x, w, h = st_o[i, cv2.CC_STAT_LEFT], st_o[i, cv2.CC_STAT_WIDTH], st_o[i, cv2.CC_STAT_HEIGHT]
        if h < CAP_TALL * w:
            continue
        near = cv2.dilate((lab_o == i).astype(np.uint8), k).astype(bool)
        touching = np.unique(lab_c[near & cand])
        caps = [j for j in touching[touching > 0]
                if st_c[j, cv2.CC_STAT_LEFT] >= x - CAP_SPAN_PX
                and st_c[j, cv2.CC_STAT_LEFT] + st_c[j, cv2.CC_STAT_WIDTH] <= x + w + CAP_SPAN_PX]
        if not caps:
            continue
        x0 = min(st_c[j, cv2.CC_STAT_LEFT] for j in caps)
        x1 = max(st_c[j, cv2.CC_STAT_LEFT] + st_c[j, cv2.CC_STAT_WIDTH] for j in caps)
        area = sum(int(st_c[j, cv2.CC_STAT_AREA]) for j in caps)
        if x1 - x0 >= CAP_COVER * w and area <= CAP_MAX_SHARE * st_o[i, cv2.CC_STAT_AREA]:
            out |= np.isin(lab_c, caps)
    return out


def _rough_islands(cand: np.ndarray, region: np.ndarray, texture: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Candidate islands (h, w) bool lying in rough "sky": the region's pixels called
    sky whose ``roughness`` (``texture``) is ≥ ROUGH_TEXTURE over ROUGH_SHARE of a
    ROUGH_WINDOW_PX window are no clear sky (the bluish, shadowed parts of a snow field
    keep the sky's colour, its lit patches look like cloud). An island whose ring is
    ENCLOSED_BY_GROUND rough, ground or below the region is ground; a cloud borders
    smooth sky somewhere. An island reaching the frame's top row is never one: a snow
    field lies on the ground, and the frame's edge cuts a cloud's ring there (a cumulus
    in a grainy sky at the top of a photo was taken for snow)."""
    sky = region & ~cand & ~ground
    if not sky.any() or not cand.any():
        return np.zeros_like(cand)
    _, lab = cv2.connectedComponents(cand.astype(np.uint8), connectivity=8)
    top = np.unique(lab[0][cand[0]])
    if top.size:
        cand = cand & ~np.isin(lab, top)
    rough = (sky & (texture >= ROUGH_TEXTURE)).astype(np.float32)
    k = (ROUGH_WINDOW_PX, ROUGH_WINDOW_PX)
    share = cv2.blur(rough, k) / np.maximum(cv2.blur(sky.astype(np.float32), k), 1e-6)
    rough_area = sky & (share >= ROUGH_SHARE)
    if not rough_area.any():
        return np.zeros_like(cand)
    return _enclosed_islands(cand, rough_area | ground, ~region, by_object=0.0)


def extend_below_border(lin: np.ndarray, region: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """The base of a cloud that the automatic sky border cut off (h, w) bool, outside
    ``region``: grown downwards, column by column, from cloud pixels on the region's
    lower edge through pixels that continue the pixel above them, at most
    ``BASE_STEPS`` pixels, and only below cloud at least ``BASE_MIN_DEPTH`` px deep.
    Continuing means, on the photo as it is or smoothed over 3×3 px (JPEG blocks and
    sensor noise out): log Y at most ``BASE_STEP_LUM`` brighter or
    ``BASE_STEP_DARKER`` darker (a dense cloud's base darkens towards its bottom edge),
    chromaticity within ``BASE_STEP_CHROMA`` of the pixel above and within
    ``BASE_DRIFT_CHROMA`` of the column's border pixel (each channel floored by
    ``BASE_CHROMA_FLOOR``, so a near-black base's noise is not a hue), and smooth at
    the pixel scale (|log Y − its 3-px median| < ``BASE_SPECKLE``, so the horizon's
    own step does not spread into the base above it). The true horizon (sea,
    vegetation, a roof's edge, a sunset's glow band) is a step in colour or a step up
    in brightness and stops it. Only for an automatic region: a user's horizon is the
    user's say."""
    # log Y offset by a noise floor: on a near-black base, 8-bit codes 0–2 are no texture
    raw_ly = np.log(luminance(lin) + BASE_LOG_FLOOR).astype(np.float32)
    texture = np.abs(raw_ly - cv2.medianBlur(raw_ly, 3))
    # each test on the photo as it is and smoothed over 3×3 px; either may pass: smoothed,
    # JPEG blocks and noise are out; as it is, the last row above the horizon is unmixed
    planes = []
    for img in (np.asarray(lin, np.float32), cv2.blur(np.asarray(lin, np.float32), (3, 3))):
        f = img + BASE_CHROMA_FLOOR
        planes.append((np.log(luminance(img) + BASE_LOG_FLOOR), f / f.sum(axis=-1, keepdims=True)))
    # only from cloud standing at least BASE_MIN_DEPTH px above the border in its column:
    # a cut-off base belongs to a cloud, not to a thin false line along a hazy ridge
    deep = cloud & region
    for k in range(1, BASE_MIN_DEPTH):
        deep[k:] &= cloud[:-k]
        deep[:k] = False
    front = deep
    refs = [chi.copy() for _, chi in planes]                    # the column's chromaticity at the border
    out = np.zeros_like(region)
    for _ in range(BASE_STEPS):
        cand = np.zeros_like(region)
        cand[1:] = front[:-1]                                   # the pixel below a front pixel
        cand &= ~region & ~out
        if not cand.any():
            break
        ys, xs = np.nonzero(cand)
        ok = np.zeros(len(ys), bool)
        for (ly, chi), ref in zip(planes, refs):
            step = ly[ys, xs] - ly[ys - 1, xs]
            ok |= (step < BASE_STEP_LUM) & (step > -BASE_STEP_DARKER) & \
                (np.abs(chi[ys, xs] - chi[ys - 1, xs]).sum(axis=-1) < BASE_STEP_CHROMA) & \
                (np.abs(chi[ys, xs] - ref[ys - 1, xs]).sum(axis=-1) < BASE_DRIFT_CHROMA)
            ref[ys, xs] = ref[ys - 1, xs]
        ok &= texture[ys, xs] < BASE_SPECKLE
        front = np.zeros_like(region)
        front[ys[ok], xs[ok]] = True
        out |= front
    return out
