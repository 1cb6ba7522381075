"""Backgrounds: crops of the shared photographs with their sky replaced by a clear
sky (the Laplace fill of the photo's confidently clear sky), grey overcast variants,
sunset gradients, or the shared overcast photograph as it is (see ``BackgroundSpec``)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ...colour import srgb_to_linear
from .. import cloud_mask
from .specs import FRAME, Background, BackgroundSpec


def chroma_classify(linear: np.ndarray, region: np.ndarray):
    """The chroma classifier (paper §4.1, the baseline) → (cloud, sky, clear, info), the
    masks (H, W) bool."""
    return cloud_mask.classify(linear, region)


def _crop_resize(img: np.ndarray, crop, size=FRAME) -> np.ndarray:
    x0, y0, x1, y1 = (int(v) for v in crop)
    c = img[y0:y1, x0:x1]
    interp = cv2.INTER_AREA if c.shape[0] > size[0] else cv2.INTER_LINEAR
    return cv2.resize(c, (size[1], size[0]), interpolation=interp)


def load_linear(path: str | Path) -> np.ndarray:
    """A shared photograph as (H, W, 3) float32 linear RGB (8-bit sRGB decoded)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        from ...errors import CloudInverseError
        raise CloudInverseError(f"benchmark photo not readable: {path}")
    return srgb_to_linear(cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)


def poly_basis(h: int, w: int, degree: int, ys=None, xs=None) -> np.ndarray:
    """2-D polynomial basis in normalised coordinates (x, y ∈ [−1, 1]): (N, n_terms)
    for the pixels (ys, xs), or for the whole (h, w) grid when they are None."""
    if ys is None:
        ys, xs = np.mgrid[0:h, 0:w]
        ys, xs = ys.ravel(), xs.ravel()
    y = (2.0 * (np.asarray(ys, np.float64) + 0.5) / h - 1.0)
    x = (2.0 * (np.asarray(xs, np.float64) + 0.5) / w - 1.0)
    cols = [x ** i * y ** j for i in range(degree + 1) for j in range(degree + 1 - i)]
    return np.stack(cols, axis=1)


def clear_sky_fill(linear: np.ndarray, region: np.ndarray, erode_px: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The clear sky of a photo with its clouds removed: a smooth fit to the photo's
    confidently clear sky (the chroma classifier's clear pixels, eroded by ``erode_px``,
    deep blue: B ≥ 1.6·R in linear light, no small islands): a 2-D polynomial per channel
    in log RGB (degree 3, 2 where the anchor covers < 10 % of the frame), refitted twice
    without the pixels above the fit (thin cloud, haze from a nearby cloud's edge).
    Returns (sky (H, W, 3) float32 linear over the whole frame, anchor (H, W) bool)."""
    from ..poisson import laplace_fill
    h, w = linear.shape[:2]
    _, _, clear, _ = chroma_classify(linear, region)
    k = np.ones((3, 3), np.uint8)
    anchor = cv2.erode(clear.astype(np.uint8), k, iterations=erode_px) > 0
    anchor &= linear[..., 2] >= 1.6 * linear[..., 0]
    n, lab, stats, _ = cv2.connectedComponentsWithStats(anchor.astype(np.uint8), connectivity=4)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= 0.001 * anchor.size
    anchor = keep[lab]
    if anchor.sum() < 50:
        anchor = region.copy()
    ys, xs = np.nonzero(anchor)
    rng = np.random.default_rng(0)
    sub = rng.choice(ys.size, min(ys.size, 20000), replace=False)
    deg = 3 if anchor.mean() >= 0.1 else 2
    A = poly_basis(h, w, deg, ys[sub], xs[sub])
    v = np.log(np.maximum(linear[ys[sub], xs[sub]], 1e-4)).astype(np.float64)
    lw = np.array([0.2126, 0.7152, 0.0722])
    use = np.ones(sub.size, bool)
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(A[use], v[use], rcond=None)
        lum_res = (v - A @ coef) @ lw
        mad = float(np.median(np.abs(lum_res[use]))) + 1e-3
        use = lum_res < 2.0 * mad          # brighter than the fit: haze or thin cloud
    # the fit only cleans the anchor (polynomials extrapolate badly into corners); the
    # sky itself is the Laplace fill of the cleaned anchor (maximum principle: no value
    # beyond the anchor's), blurred so the anchor's own texture does not show
    res_all = (np.log(np.maximum(linear[ys, xs], 1e-4)) - poly_basis(h, w, deg, ys, xs) @ coef) @ lw
    mad = float(np.median(np.abs(res_all))) + 1e-3
    clean = np.zeros_like(anchor)
    clean[ys, xs] = res_all < 2.0 * mad
    clean = cv2.erode(clean.astype(np.uint8), k, iterations=1) > 0
    if clean.sum() >= 50:
        anchor = clean
    sm = cv2.GaussianBlur(linear, (0, 0), 2.0)
    sky, _ = laplace_fill(sm, ~anchor, tol=1e-4)
    sky = cv2.GaussianBlur(sky, (0, 0), 4.0)
    return np.clip(sky, 0.0, 1.0).astype(np.float32), anchor


def _value_noise2d(shape, cell: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth noise in [0, 1] (H, W): a random lattice of ``cell`` px, bicubic upsampled."""
    h, w = shape
    lat = rng.random((int(h / cell) + 3, int(w / cell) + 3)).astype(np.float32)
    big = cv2.resize(lat, (int((lat.shape[1]) * cell), int((lat.shape[0]) * cell)), interpolation=cv2.INTER_CUBIC)
    return np.clip(big[:h, :w], 0, 1)


def sunset_sky(height: int, width: int, horizon_row: float | None = None) -> np.ndarray:
    """A sunset gradient (height, width, 3) float32 linear: violet-blue at the top row,
    rose at 60 % of the way down, orange at ``horizon_row`` (default: the bottom row)
    and below."""
    rows = np.arange(height, dtype=np.float32)[:, None] + 0.5
    t = np.clip(rows / max(float(horizon_row or height), 1.0), 0, 1)[..., None]   # 0 top → 1 horizon
    top = np.array([0.10, 0.09, 0.30], np.float32)
    mid = np.array([0.55, 0.28, 0.30], np.float32)
    low = np.array([0.95, 0.55, 0.22], np.float32)
    col = np.where(t < 0.6, top + (mid - top) * (t / 0.6), mid + (low - mid) * ((t - 0.6) / 0.4))
    return np.ascontiguousarray(np.broadcast_to(col, (height, width, 3)), dtype=np.float32)


def build_background(spec: BackgroundSpec, data_dir: str | Path) -> Background:
    """The background of a spec (see BackgroundSpec)."""
    from ..sky_region import detect_border, find_sky_region, RegionSpec
    h, w = FRAME
    lin = _crop_resize(load_linear(Path(data_dir) / "photos" / spec.photo), spec.crop)
    rows = np.arange(h)[:, None] + 0.5
    if spec.kind == "sky_only":
        border = np.full(w, float(h))
    else:
        border = detect_border(lin)
    ground = rows >= border[None, :]
    info = {"photo": spec.photo, "crop": list(spec.crop), "kind": spec.kind}
    if spec.kind == "overcast_photo":
        return Background(rgb=lin, ground=ground, border=border, info=info)
    region = ~ground if ground.any() else np.ones((h, w), bool)
    if spec.kind == "sky_only":
        region = find_sky_region(lin, lin.shape[:2], RegionSpec(auto=False)).region
    sky, anchor = clear_sky_fill(lin, region)
    info["anchor_fraction"] = float(anchor.mean())
    rng = np.random.default_rng(spec.seed)
    if spec.kind == "overcast_grey":
        y = sky @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        level = rng.uniform(0.25, 0.45)
        tint = rng.uniform(1.0, 1.06) if spec.seed % 2 == 0 else rng.uniform(1.12, 1.2)   # a bluish grey
        grey = (level * y / max(float(np.median(y[region])), 1e-4))[..., None] * np.array(
            [1.0, 1.0 + 0.4 * (tint - 1.0), tint], np.float32)
        patches = _value_noise2d((h, w), rng.uniform(60, 120), rng)
        grey *= (1.0 - rng.uniform(0.25, 0.45) * np.clip((patches - 0.5) * 2.5, 0, 1))[..., None]
        sky = grey.astype(np.float32)
    elif spec.kind == "sunset":
        sky = sunset_sky(h, w, float(np.median(border))) * rng.uniform(0.7, 1.0)
        lin = lin * np.array([1.0, 0.8, 0.6], np.float32) * 0.6        # the ground in warm low light
    out = np.where(ground[..., None], lin, sky).astype(np.float32)
    return Background(rgb=out, ground=ground, border=border, info=info)
