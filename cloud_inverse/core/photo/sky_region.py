"""Where the sky is in a photograph: automatic detection plus the user's overrides.

Real photographs show ground, sea, buildings and the sun; low-chroma ground must not be
taken for cloud, so the cloud classifier only looks inside the sky region found here.

Automatic detection (photographs are taken upright, sky above ground):
1. A per-pixel ground score g at a small detection resolution, from cues that separate
   ground from sky *and* clouds: fine-scale texture of log luminance (measured at
   ``_TEXTURE_SIDE`` pixels: vegetation, rock, pavement and waves are textured, cloud
   interiors and sky are smooth), darkness relative to the top of the image, warm or
   green tint (daylit clouds are neutral or bluish), a strong blue excess (deep sky), and a weak
   vertical prior. g > 0 means "looks like ground".
2. One border row b(x) per column: the sky is everything above it. Column x costs
   Σ_{y<b(x)} g(y, x) (sky pixels that look like ground), neighbouring columns pay
   λ·|b(x) − b(x−1)| for a step; the optimum over all columns is found exactly by dynamic
   programming (an L1 distance transform per column). Buildings and mountains that are
   wide enough make the border step up; thin poles do not.
3. The region is the part above the border that is connected to the top edge, holes
   filled, at the working resolution.

Overrides (all in the photograph's own pixel coordinates, row 0 at the top):
crop (x0, y0, x1, y1) keeps only that rectangle; a horizon (a row, or two points
x0, y0, x1, y1 on the line) replaces the automatic border; a region mask image
(white = sky region) replaces it too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..colour import linear_to_srgb
from ..errors import CloudInverseError

_DETECT_SIDE = 192     # detection resolution, longest side
_TEXTURE_SIDE = 768    # texture is measured at this resolution (or the photo's, if smaller)
_TEXTURE_REF = 0.025   # mean |log Y − blur(log Y)| where sky ends and ground begins
_STEP_COST = 6.0       # λ: cost per row of a step in the border between neighbouring columns


@dataclass
class RegionSpec:
    """The user's say on the sky region; all coordinates in the photo's own pixels.

    crop     (x0, y0, x1, y1) or None: keep only this rectangle (x1, y1 exclusive)
    horizon  a row y, or (x0, y0, x1, y1) two points on a (possibly tilted) horizon,
             or None: sky is above the line; replaces the automatic border
    mask     (H', W') array, any size, white (> 0.5 of full scale) = sky region, or None;
             replaces the automatic border
    auto     use the automatic border when neither horizon nor mask is given
    """
    crop: tuple | None = None
    horizon: float | tuple | None = None
    mask: np.ndarray | None = None
    auto: bool = True


@dataclass
class SkyRegion:
    """region (H, W) bool at working resolution; border (W,) float: first non-sky row per
    column at working resolution (H where the whole column is sky); info for the report."""
    region: np.ndarray
    border: np.ndarray
    info: dict = field(default_factory=dict)


def ground_score(linear: np.ndarray, texture_linear: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel ground evidence g (h, w) float32 from a small linear RGB image (h, w, 3).

    texture_linear: a larger version of the same image (H', W', 3) to measure fine texture
    on (its texture is averaged down to (h, w)); None measures on ``linear`` itself.
    """
    h, w = linear.shape[:2]
    srgb = linear_to_srgb(linear)
    lum_w = np.array([0.2126, 0.7152, 0.0722], np.float32)
    y = linear @ lum_w

    src = linear if texture_linear is None else texture_linear
    ly = np.log(src @ lum_w + 0.01)
    detail = np.abs(ly - cv2.GaussianBlur(ly, (0, 0), 1.0))
    if detail.shape != (h, w):
        detail = cv2.resize(detail, (w, h), interpolation=cv2.INTER_AREA)
    tex = cv2.GaussianBlur(detail, (0, 0), 2.0)
    t_tex = np.clip(np.log(np.maximum(tex, 1e-6) / _TEXTURE_REF) / np.log(3.0), -1.0, 1.5)

    # darkness against the sky brightness near the top of the frame
    y_ref = max(float(np.percentile(y[: max(2, h // 5)], 90)), 1e-4)
    t_dark = np.clip(np.log(0.35 * y_ref / (y + 1e-4)) / np.log(3.0), -1.5, 1.0)

    r, g, b = srgb[..., 0], srgb[..., 1], srgb[..., 2]
    # blue excess (sRGB units): deep sky ≈ 0.25–0.35, hazy sky and distant hills ≈ 0.05–0.1
    t_blue = -1.5 * np.clip((b - np.maximum(r, g) - 0.05) / 0.2, 0.0, 1.0)
    t_warm = 0.7 * np.clip((r - b) / (r + g + b + 0.05) / 0.06, -1.0, 1.0)
    prior = np.linspace(-0.5, 0.5, h, dtype=np.float32)[:, None]
    return (t_tex + t_dark + t_blue + t_warm + prior).astype(np.float32)


def _l1_min_conv(cost: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """d[b] = min_b' cost[b'] + lam·|b − b'| and the minimising b', for a 1-D array."""
    n = cost.size
    k = np.arange(n)
    a = cost - lam * k                      # forward: b' ≤ b
    fa = np.minimum.accumulate(a)
    fidx = np.maximum.accumulate(np.where(a <= fa, k, 0))
    fwd = fa + lam * k
    c = (cost + lam * k)[::-1]              # backward: b' ≥ b
    bc = np.minimum.accumulate(c)
    bidx = (n - 1 - np.maximum.accumulate(np.where(c <= bc, k, 0)))[::-1]
    bwd = bc[::-1] - lam * k
    use_b = bwd < fwd
    return np.where(use_b, bwd, fwd), np.where(use_b, bidx, fidx)


def border_dp(g: np.ndarray, lam: float = _STEP_COST) -> np.ndarray:
    """Border rows b (W,) int in 0..H minimising Σ_x Σ_{y<b(x)} g(y,x) + λ Σ_x |b(x) − b(x−1)|."""
    h, w = g.shape
    csum = np.vstack([np.zeros((1, w), np.float64), np.cumsum(g, axis=0, dtype=np.float64)])
    cost = csum[:, 0].copy()
    back = np.zeros((w, h + 1), np.int64)
    for x in range(1, w):
        d, arg = _l1_min_conv(cost, lam)
        back[x] = arg
        cost = d + csum[:, x]
    b = np.empty(w, np.int64)
    b[-1] = int(np.argmin(cost))
    for x in range(w - 1, 0, -1):
        b[x - 1] = back[x, b[x]]
    return b


def mask_image(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A painted mask image → (h, w) bool at ``size`` = (h, w).

    mask (H', W'), (H', W', 1) or (H', W', C ≥ 3) of any size and dtype (colour is
    averaged over R, G, B); True where it is brighter than half its full scale (255 for
    uint8, 65535 for uint16, 1 otherwise) after an area resize."""
    h, w = size
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[..., :3].mean(axis=2) if m.shape[2] >= 3 else m[..., 0]
    full = 255.0 if m.dtype == np.uint8 else 65535.0 if m.dtype == np.uint16 else 1.0
    return cv2.resize(m.astype(np.float32) / full, (w, h), interpolation=cv2.INTER_AREA) > 0.5


def _line_border(horizon, full_size: tuple[int, int], work_size: tuple[int, int]) -> np.ndarray:
    """A user horizon (row, or two points, photo pixels) → border (W,) float at working res."""
    h0, w0 = full_size
    h, w = work_size
    sy, sx = h / h0, w / w0
    if np.isscalar(horizon) or np.ndim(horizon) == 0 or len(horizon) == 1:
        row = float(np.ravel([horizon])[0])
        if not 0 <= row <= h0:
            raise CloudInverseError(f"horizon row {row:g} is outside the photo (0..{h0})")
        return np.full(w, row * sy)
    if len(horizon) != 4:
        raise CloudInverseError("horizon must be a row or two points x0 y0 x1 y1")
    x0, y0, x1, y1 = (float(v) for v in horizon)
    if x1 == x0:
        raise CloudInverseError("horizon points must differ in x (a vertical horizon is not a horizon)")
    xs = (np.arange(w) + 0.5) / sx
    return (y0 + (y1 - y0) * (xs - x0) / (x1 - x0)) * sy


def _crop_mask(crop, full_size, work_size) -> np.ndarray:
    h0, w0 = full_size
    h, w = work_size
    if len(crop) != 4:
        raise CloudInverseError("crop must be four numbers x0 y0 x1 y1")
    x0, y0, x1, y1 = (float(v) for v in crop)
    x0, x1 = max(0.0, min(x0, x1)), min(float(w0), max(x0, x1))
    y0, y1 = max(0.0, min(y0, y1)), min(float(h0), max(y0, y1))
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise CloudInverseError(f"crop {tuple(crop)} leaves no area inside the {w0}×{h0} photo")
    m = np.zeros((h, w), bool)
    m[int(round(y0 * h / h0)): max(int(round(y1 * h / h0)), int(round(y0 * h / h0)) + 1),
      int(round(x0 * w / w0)): max(int(round(x1 * w / w0)), int(round(x0 * w / w0)) + 1)] = True
    return m


def _fill_holes(m: np.ndarray) -> np.ndarray:
    """Fill the holes of a bool mask (background not connected to the image border)."""
    inv = (~m).astype(np.uint8)
    n, lab = cv2.connectedComponents(inv, connectivity=4)
    border_labels = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    hole = ~np.isin(lab, border_labels) & (inv > 0)
    return m | hole


def _connected_to_top(m: np.ndarray) -> np.ndarray:
    n, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=4)
    top = np.unique(lab[0][m[0]])
    return np.isin(lab, top) & m if top.size else np.zeros_like(m)


def detect_border(linear: np.ndarray) -> np.ndarray:
    """Automatic sky border (W,) float at the resolution of ``linear`` (H, W, 3)."""
    h, w = linear.shape[:2]
    scale = min(1.0, _DETECT_SIDE / max(h, w))
    small = cv2.resize(linear, (max(8, round(w * scale)), max(8, round(h * scale))), interpolation=cv2.INTER_AREA)
    tscale = min(1.0, _TEXTURE_SIDE / max(h, w))
    tex_img = linear if tscale >= 1.0 else cv2.resize(
        linear, (round(w * tscale), round(h * tscale)), interpolation=cv2.INTER_AREA)
    g = ground_score(small, tex_img)
    b_small = border_dp(g)
    # back to working resolution: column centres, rows scaled
    xs = (np.arange(w) + 0.5) * small.shape[1] / w - 0.5
    b = np.interp(xs, np.arange(small.shape[1]), b_small.astype(np.float64))
    return b * h / small.shape[0]


def find_sky_region(linear: np.ndarray, full_size: tuple[int, int], spec: RegionSpec | None = None,
                    valid: np.ndarray | None = None) -> SkyRegion:
    """The sky region at working resolution.

    linear (H, W, 3) working-resolution linear RGB; full_size (H0, W0) of the photo itself
    (the spec's coordinates are in it); valid (H, W) bool, False where there is no data.
    """
    spec = spec or RegionSpec()
    h, w = linear.shape[:2]
    info: dict = {}
    rows = np.arange(h)[:, None] + 0.5
    if spec.mask is not None:
        region = mask_image(spec.mask, (h, w))
        border = np.where(region.any(axis=0), h - np.argmax(region[::-1], axis=0), 0).astype(np.float64)
        info["source"] = "user mask"
    elif spec.horizon is not None:
        border = _line_border(spec.horizon, full_size, (h, w))
        region = rows < border[None, :]
        info["source"] = "user horizon"
        info["horizon"] = spec.horizon if np.isscalar(spec.horizon) else list(spec.horizon)
    elif spec.auto:
        border = detect_border(linear)
        region = rows < border[None, :]
        info["source"] = "automatic"
    else:
        border = np.full(w, float(h))
        region = np.ones((h, w), bool)
        info["source"] = "whole image"
    if spec.crop is not None:
        region = region & _crop_mask(spec.crop, full_size, (h, w))
        info["crop"] = [float(v) for v in spec.crop]
    if valid is not None:
        region = region & valid
    if info["source"] == "automatic":
        region = _fill_holes(_connected_to_top(region)) & (valid if valid is not None else True)
    if not region.any():
        raise CloudInverseError(f"the sky region is empty ({info['source']}"
                                + (", crop" if spec.crop is not None else "") + "); widen the crop or move the horizon")
    info["fraction"] = float(region.mean())
    # mean border as a fraction of the height, for the report
    info["border_mean_row_fraction"] = float(np.clip(border, 0, h).mean() / h)
    return SkyRegion(region=region, border=border, info=info)
