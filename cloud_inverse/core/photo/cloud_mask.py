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

from ..colour import linear_to_srgb8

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
    s8 = linear_to_srgb8(linear)
    hsv = cv2.cvtColor(np.ascontiguousarray(s8.reshape(-1, 1, 3) if s8.ndim != 3 else s8), cv2.COLOR_RGB2HSV_FULL)
    hsv = hsv.reshape(s8.shape)
    hue = hsv[..., 0].astype(np.float32) * (360.0 / 256.0)
    sat = hsv[..., 1].astype(np.float32) / 255.0
    chroma = sat * (hsv[..., 2].astype(np.float32) / 255.0)
    return hue, chroma, sat


def otsu_threshold(values: np.ndarray) -> float:
    """Otsu's threshold (maximum between-class variance) of values in [0, 1] on 256
    bins: OpenCV's THRESH_OTSU on the bin codes floor(256·v) (1 in the top bin). Returns
    the upper edge (t + 1)/256 of the darker class's last bin t; a lone value for one
    value, 0.5 for none."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size < 2:
        return float(v[0]) if v.size else 0.5
    codes = np.minimum(np.clip(v, 0.0, 1.0) * 256.0, 255.0).astype(np.uint8)
    t, _ = cv2.threshold(codes.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    return (float(t) + 1.0) / 256.0


def classify(linear: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Split the sky region into cloud and clear-sky pixels.

    linear (H, W, 3) linear RGB; region (H, W) bool.
    Returns (cloud, sky, clear, info): the masks (H, W) bool with cloud | sky == region
    and cloud & sky empty; clear ⊆ sky the confidently clear sky, chroma at least
    CLEAR_FRACTION of the local sky chroma (thin cloud and haloes that pass the sky test
    keep part of the cloud's white, and anchoring the Laplace fill to them would pull
    the sky behind the clouds towards white); info with the chroma threshold's range.
    """
    hue, chroma, sat = hue_chroma(linear)
    cand = region & (hue >= HUE_SKY[0]) & (hue <= HUE_SKY[1]) & (sat >= SAT_FLOOR)
    thr = chroma_threshold(np.where(cand, chroma, 0.0), cand)
    sky = cand & (chroma >= thr)
    cloud = region & ~sky
    info = {"chroma_threshold_range": [round(float(thr[region].min()), 4), round(float(thr[region].max()), 4)]}
    clear = sky & (chroma >= chroma_threshold(np.where(sky, chroma, 0.0), sky, fraction=CLEAR_FRACTION))
    return cloud, sky, clear, info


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
