"""Cloud / sky classification by chroma (Dobashi et al. 2010, as used in paper §4.1).

Clear sky is blue (up to violet at dusk) with a clear chroma; clouds are low-chroma
(white to grey) or, at sunset, warm. A pixel of the sky region is sky when its hue lies
in the blue–violet range, its chroma (max − min of the sRGB values) exceeds a threshold
and its saturation is not negligible; everything else in the region is cloud. Chroma,
not HSV saturation, is the primary test (as in Dobashi 2010): saturation blows up for
dark pixels, and a dark bluish storm-cloud core would pass for sky. The chroma threshold
adapts to the photograph and to elevation (hazy sky near the horizon is paler, ≈ 0.09–
0.13 on the shared photographs, against ≥ 0.25 higher up): see ``chroma_threshold``.
"""
from __future__ import annotations

import cv2
import numpy as np


CHROMA_MIN, CHROMA_MAX = 0.05, 0.15   # bounds of the local chroma threshold (sRGB units)
MIX_FRACTION = 0.55                    # sky if chroma ≥ this fraction of the local sky chroma
CLEAR_FRACTION = 0.8                   # confidently clear sky (the Laplace fill's anchor)
ENV_FLOOR = 0.4                        # local sky chroma ≥ this fraction of the photo's typical
SAT_FLOOR = 0.10                       # and at least this HSV saturation
HUE_SKY = (175.0, 300.0)               # degrees: cyan-blue through violet


def hue_chroma(linear: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """HSV hue (degrees, 0..360), chroma (max − min, 0..1) and saturation (0..1) of the
    display (sRGB) values. linear (H, W, 3) → three (H, W) float32 arrays.

    Computed on the 8-bit display codes (what the photograph holds; hue to 1.4°)."""
    from .analysis import linear_to_srgb8

    s8 = linear_to_srgb8(linear)
    hsv = cv2.cvtColor(np.ascontiguousarray(s8.reshape(-1, 1, 3) if s8.ndim != 3 else s8), cv2.COLOR_RGB2HSV_FULL)
    hsv = hsv.reshape(s8.shape)
    hue = hsv[..., 0].astype(np.float32) * (360.0 / 256.0)
    sat = hsv[..., 1].astype(np.float32) / 255.0
    chroma = sat * (hsv[..., 2].astype(np.float32) / 255.0)
    return hue, chroma, sat


def otsu_threshold(values: np.ndarray, bins: int = 256, lo: float = 0.0, hi: float = 1.0) -> float:
    """Otsu's threshold (maximum between-class variance) of values in [lo, hi]."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size < 2:
        return float(v[0]) if v.size else 0.5 * (lo + hi)
    hist, edges = np.histogram(np.clip(v, lo, hi), bins=bins, range=(lo, hi))
    p = hist.astype(np.float64) / v.size
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(p)
    m = np.cumsum(p * centres)
    mt = m[-1]
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    k = int(np.argmax(between))
    return float(edges[k + 1])


def classify(linear: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Split the sky region into cloud and clear-sky pixels.

    linear (H, W, 3) linear RGB; region (H, W) bool.
    Returns (cloud (H, W) bool, sky (H, W) bool, info with the threshold used);
    cloud | sky == region, cloud & sky is empty.
    """
    cloud, sky, _, info = classify_with_clear(linear, region)
    return cloud, sky, info


def classify_with_clear(linear: np.ndarray, region: np.ndarray):
    """classify, plus the confidently clear part of the sky (see ``clear_sky``):
    (cloud, sky, clear, info), the masks (H, W) bool."""
    hue, chroma, sat = hue_chroma(linear)
    cand = region & (hue >= HUE_SKY[0]) & (hue <= HUE_SKY[1]) & (sat >= SAT_FLOOR)
    thr = chroma_threshold(np.where(cand, chroma, 0.0), cand)
    sky = cand & (chroma >= thr)
    cloud = region & ~sky
    info = {"chroma_threshold_range": [round(float(thr[region].min()), 4), round(float(thr[region].max()), 4)]}
    clear = sky & (chroma >= chroma_threshold(np.where(sky, chroma, 0.0), sky, fraction=CLEAR_FRACTION))
    return cloud, sky, clear, info


def clear_sky(linear: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """The confidently clear part of the sky mask (H, W) bool: chroma at least
    CLEAR_FRACTION of the local sky chroma. Thin cloud and haloes that pass the sky test
    keep part of the cloud's white; anchoring the Laplace fill to them would pull the
    sky behind the clouds towards white."""
    hue, chroma, sat = hue_chroma(linear)
    thr = chroma_threshold(np.where(sky, chroma, 0.0), sky, fraction=CLEAR_FRACTION)
    return sky & (chroma >= thr)


def chroma_threshold(sky_chroma: np.ndarray, cand: np.ndarray, fraction: float | None = None) -> np.ndarray:
    """Per-pixel chroma threshold (H, W): a fraction of the chroma of the clear sky at
    that elevation.

    A cloud pixel is a mix of grey cloud and the sky in front of it, so it keeps only
    part of the sky's chroma. Clear-sky chroma changes mostly with elevation (pale haze
    near the horizon, deep blue above), so it is estimated per band of rows: the 90th
    percentile of the chroma of blue-hued region pixels in the band, interpolated across
    bands with too few of them, and floored by a fraction of the photo's typical sky
    chroma so that wide cloud decks with no clear sky in their band stay cloud.
    sky_chroma (H, W) chroma where ``cand`` (H, W) bool, anything elsewhere; fraction of
    the local sky chroma (default MIX_FRACTION).
    """
    fraction = MIX_FRACTION if fraction is None else fraction
    h, w = sky_chroma.shape
    typical = float(np.percentile(sky_chroma[cand], 90)) if cand.sum() >= 50 else 0.2
    n_bands = int(min(32, max(4, h // 8)))
    edges = np.linspace(0, h, n_bands + 1).astype(int)
    centres, env = [], []
    for y0, y1 in zip(edges[:-1], edges[1:]):
        c = cand[y0:y1]
        if c.sum() >= max(20, 0.01 * c.size):
            centres.append(0.5 * (y0 + y1))
            env.append(float(np.percentile(sky_chroma[y0:y1][c], 90)))
    rows = np.arange(h) + 0.5
    prof = np.interp(rows, centres, env) if centres else np.full(h, typical)
    prof = np.maximum(prof, ENV_FLOOR * typical)
    thr = np.clip(fraction * prof, CHROMA_MIN, CHROMA_MAX * fraction / MIX_FRACTION).astype(np.float32)
    return np.broadcast_to(thr[:, None], (h, w))
