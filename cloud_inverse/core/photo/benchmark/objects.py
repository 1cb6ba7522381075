"""Ground objects pasted in front of the sky (a pale stone tower with a spire, a snowy
ridge, pale roofs), textured from the shared photographs, standing on the border."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .backgrounds import load_linear
from .specs import FRAME, ObjectSpec

#: texture sources in the shared photographs: (file, crop x0 y0 x1 y1 in its pixels)
TEXTURES = {
    "stone": ("polyhaven_rhodes_memorial_negz_cumulus.png", (60, 85, 190, 190)),      # lit columns
    "wall": ("polyhaven_rhodes_memorial_negz_cumulus.png", (0, 195, 190, 290)),       # stone wall
    "snow": ("humus_ryfjallet_posx_cumulus.jpg", (1280, 1165, 1880, 1300)),           # snowy ridges, no sky
    "roof": ("polyhaven_rhodes_memorial_negz_cumulus.png", (120, 330, 500, 500)),     # pale pavement
}


def _texture(name: str, size_hw, data_dir, rng) -> np.ndarray:
    """A (H, W, 3) linear texture from TEXTURES[name]: a random sub-window of the crop,
    scaled by one factor in both directions to the frame's width (stretching it to the
    frame's height too would blur it vertically into a smoothness no photograph has),
    mirror-tiled downwards to the height."""
    f, (x0, y0, x1, y1) = TEXTURES[name]
    lin = load_linear(Path(data_dir) / "photos" / f)
    ww, hh = x1 - x0, y1 - y0
    fx, fy = rng.uniform(0, 0.3), rng.uniform(0, 0.3)
    c = lin[int(y0 + fy * hh): y1, int(x0 + fx * ww): x1]
    H, W = size_hw
    s = W / c.shape[1]
    c = cv2.resize(c, (W, max(1, round(c.shape[0] * s))), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    reps = H // c.shape[0] + 1
    big = np.concatenate([c if k % 2 == 0 else c[::-1] for k in range(reps)], axis=0)
    return np.ascontiguousarray(big[:H])


def make_object(spec: ObjectSpec, border: np.ndarray, data_dir, frame=FRAME) -> tuple[np.ndarray, np.ndarray]:
    """A ground object standing on ``border`` (W,): (mask (H, W) bool, rgb (H, W, 3) linear,
    meaningful under the mask). Shapes are polygons drawn with cv2.fillPoly."""
    H, W = frame
    rng = np.random.default_rng(spec.seed)
    mask = np.zeros((H, W), np.uint8)
    rgb = np.zeros((H, W, 3), np.float32)
    xc = spec.x * W
    x_lo, x_hi = int(max(0, xc - 0.5 * spec.width * W)), int(min(W, xc + 0.5 * spec.width * W))
    base = float(np.min(border[x_lo:x_hi])) + 2 if x_hi > x_lo else H
    top = base - spec.height * base
    if spec.kind == "tower":
        bw = x_hi - x_lo
        spire = top - 0.6 * bw
        body = np.array([[x_lo, H], [x_lo, top], [xc, spire], [x_hi, top], [x_hi, H]], np.int32)
        cv2.fillPoly(mask, [body], 1)
        tex = _texture("stone", (H, W), data_dir, rng)
        # lit left half, shaded right half; a few dark window slits
        shade = np.ones((H, W), np.float32)
        shade[:, int(xc):] = rng.uniform(0.55, 0.75)
        for k in range(int(rng.integers(2, 5))):
            wy = int(top + (k + 0.5) * (base - top) / 5)
            cv2.rectangle(shade, (int(xc - 0.12 * bw), wy), (int(xc + 0.12 * bw), wy + max(3, int(0.3 * bw))),
                          0.25, -1)
        lum = float(np.median(tex[mask > 0] @ np.array([0.2126, 0.7152, 0.0722], np.float32)))
        rgb = tex / max(lum, 1e-3) * rng.uniform(0.4, 0.65) * shade[..., None]   # a pale stone spire
    elif spec.kind == "snow":
        xs = np.linspace(x_lo, x_hi, int(rng.integers(5, 9)))
        ys = base - spec.height * base * rng.uniform(0.3, 1.0, xs.size)
        ys[0] = ys[-1] = base + 4
        poly = np.concatenate([np.stack([xs, ys], 1), [[x_hi, H], [x_lo, H]]]).astype(np.int32)
        cv2.fillPoly(mask, [poly], 1)
        rgb = _texture("snow", (H, W), data_dir, rng) * rng.uniform(1.0, 1.4)
    elif spec.kind == "roofs":
        x = x_lo
        while x < x_hi:
            bw = int(rng.uniform(0.03, 0.07) * W)
            hgt = spec.height * base * rng.uniform(0.4, 1.0)
            y_top = base - hgt
            poly = np.array([[x, H], [x, y_top + 0.3 * hgt], [x + bw // 2, y_top], [x + bw, y_top + 0.3 * hgt],
                             [x + bw, H]], np.int32)
            cv2.fillPoly(mask, [poly], 1)
            x += bw + int(rng.uniform(0.0, 0.02) * W)
        rgb = _texture("roof", (H, W), data_dir, rng) * rng.uniform(1.1, 1.5)
    else:
        raise ValueError(f"unknown ground object '{spec.kind}'")
    m = mask > 0
    return m, np.clip(rgb, 0, 1).astype(np.float32)
