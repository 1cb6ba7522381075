"""Cloud layers placed in the frame, composited "over" the sky behind the ground, the
sensor-like degradation, and ``make_image``: one labelled image with its truth."""
from __future__ import annotations

import cv2
import numpy as np

from ...colour import linear_to_srgb
from .objects import make_object
from .specs import FRAME, TRUTH_ALPHA, BenchImage, ImageSpec, Placement


def place_layer(rgb: np.ndarray, alpha: np.ndarray, placement: Placement, frame=FRAME):
    """A layer (premultiplied (h, w, 3), alpha (h, w)) cropped to its alpha box, scaled
    to placement.width·W, placed with its centre at cx·W and its bottom at bottom·H,
    exposed (rgb × gain). Returns (rgb (H, W, 3), alpha (H, W), gain)."""
    H, W = frame
    ys, xs = np.nonzero(alpha > 0.01)
    if ys.size == 0:
        return np.zeros((H, W, 3), np.float32), np.zeros((H, W), np.float32), 0.0
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    rgb, alpha = rgb[y0:y1, x0:x1], alpha[y0:y1, x0:x1]
    if placement.flip:
        rgb, alpha = rgb[:, ::-1], alpha[:, ::-1]
    s = placement.width * W / (x1 - x0)
    tx = placement.cx * W - 0.5 * (x1 - x0) * s
    ty = placement.bottom * H - (y1 - y0) * s
    m = np.array([[s, 0, tx], [0, s, ty]], np.float64)
    out_rgb = cv2.warpAffine(np.ascontiguousarray(rgb, np.float32), m, (W, H), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out_a = cv2.warpAffine(np.ascontiguousarray(alpha, np.float32), m, (W, H), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    dense = alpha >= 0.5
    bright = float(np.percentile(rgb[dense].max(axis=1), 99)) if dense.sum() >= 10 else float(rgb.max())
    gain = placement.exposure / max(bright, 1e-6)
    return np.maximum(out_rgb * gain, 0).astype(np.float32), np.clip(out_a, 0, 1).astype(np.float32), gain


def composite(background: np.ndarray, layers, ground: np.ndarray | None = None,
              ground_rgb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Layers "over" the background, the ground in front of them.

    background (H, W, 3) linear; layers: [(rgb premultiplied (H, W, 3), alpha (H, W))],
    back to front; ground (H, W) bool: there the result is ``ground_rgb`` (default the
    background) and the alpha 0. Returns (linear (H, W, 3) float32, alpha (H, W) float32,
    the total coverage 1 − Π(1 − α_i))."""
    out = np.array(background, np.float32, copy=True)
    trans = np.ones(out.shape[:2], np.float32)
    for rgb, a in layers:
        out = rgb + (1.0 - a)[..., None] * out
        trans *= (1.0 - a)
    alpha = 1.0 - trans
    if ground is not None:
        g = np.asarray(ground, bool)
        src = background if ground_rgb is None else ground_rgb
        out[g] = src[g]
        alpha[g] = 0.0
    return out.astype(np.float32), alpha.astype(np.float32)


def degrade(linear: np.ndarray, seed: int, blur: tuple = (0.3, 0.9), noise: tuple = (1.0, 3.0),
            quality: tuple = (70, 95)) -> tuple[np.ndarray, dict]:
    """Sensor-like degradation: clip to [0, 1] (the sensor saturates), Gaussian blur of
    σ ∈ blur px in linear light, sRGB encoding, Gaussian noise of σ ∈ noise 8-bit codes
    (more in the shadows: × (1.3 − 0.6·v)), 8-bit rounding, JPEG at quality ∈ quality
    (cv2.imencode), decoded again. All drawn from ``seed``.
    Returns (srgb8 (H, W, 3) uint8 RGB, info with the values drawn)."""
    rng = np.random.default_rng(seed)
    sb = float(rng.uniform(*blur))
    sn = float(rng.uniform(*noise))
    q = int(rng.integers(quality[0], quality[1] + 1))
    x = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    if sb > 0:
        x = cv2.GaussianBlur(x, (0, 0), sb)
    v = linear_to_srgb(x)
    v = v * 255.0 + rng.normal(0.0, sn, v.shape).astype(np.float32) * (1.3 - 0.6 * v)
    s8 = np.clip(np.rint(v), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(s8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out, {"blur_px": round(sb, 3), "noise_codes": round(sn, 3), "jpeg_quality": q}


def make_image(spec: ImageSpec, layers: dict, backgrounds: dict, data_dir) -> BenchImage:
    """Build one labelled image. layers: name → {'rgb', 'alpha', 'meta'} (cloud_layers);
    backgrounds: name → Background (see ``build_background``; filled lazily by the caller)."""
    bg = backgrounds[spec.background]
    H, W = FRAME
    placed, light, gains = [], None, []
    for p in spec.layers:
        lay = layers[p.layer]
        rgb, a, gain = place_layer(lay["rgb"], lay["alpha"], p)
        if spec.grey_layers:
            y = rgb @ np.array([0.2126, 0.7152, 0.0722], np.float32)
            rgb = np.repeat(y[..., None], 3, axis=2) * 0.6
        placed.append((rgb, a))
        gains.append(round(gain, 4))
        if light is None:
            light = np.asarray(lay["meta"]["light_colour"], np.float64)
    ground = bg.ground.copy()
    ground_rgb = bg.rgb.copy()
    objects = np.zeros((H, W), bool)
    for k, o in enumerate(spec.objects):
        m, rgb = make_object(o, bg.border, data_dir)
        m &= ~objects
        objects |= m
        ground_rgb[m] = rgb[m]
    ground |= objects
    lin, alpha = composite(bg.rgb, placed, ground, ground_rgb)
    s8, dinfo = degrade(lin, spec.seed)
    truth = alpha >= TRUTH_ALPHA
    overcast = spec.kind == "overcast"
    clear = spec.kind == "clear"
    if light is not None:
        light = light / light.max()
    meta = {"background": bg.info, "layers": [p.layer for p in spec.layers], "gains": gains,
            "objects": [o.kind for o in spec.objects], "degradation": dinfo,
            "truth_fraction": float(truth.mean()), "object_fraction": float(objects.mean())}
    return BenchImage(name=spec.name, kind=spec.kind, srgb8=s8, alpha=alpha, truth=truth, ground=ground,
                      objects=objects, light=None if (light is None or spec.grey_layers) else light,
                      overcast=overcast, clear=clear, meta=meta)
