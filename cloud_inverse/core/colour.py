"""Colour transforms shared by photo analysis, the model and the Cycles checks.

"Display" means Blender's Standard view transform at exposure 0 and gamma 1:
the sRGB transfer function applied to linear Rec.709 values, clamped to [0, 1].
"""
from __future__ import annotations

import numpy as np


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] → linear (same shape, float32)."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    """Linear values → display values in [0, 1] (Standard view transform), float32."""
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * np.power(v, 1 / 2.4) - 0.055).astype(np.float32)


_SRGB8_LUT = None


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear values → 8-bit display (sRGB) codes, same shape, uint8.

    Through a 65536-entry table of ``linear_to_srgb`` (values clamped to [0, 1] and
    rounded to 1/65535 first): evaluating the curve per pixel costs more than the rest
    of writing a large image."""
    global _SRGB8_LUT
    if _SRGB8_LUT is None:
        _SRGB8_LUT = (linear_to_srgb(np.arange(65536, dtype=np.float32) / 65535.0) * 255.0 + 0.5).astype(np.uint8)
    idx = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    idx *= 65535.0
    idx += 0.5
    return _SRGB8_LUT[idx.astype(np.uint16)]


def display_levels(linear: np.ndarray, n_levels: int) -> np.ndarray:
    """Linear values → integer display levels 0..n_levels-1 (uint16, same shape)."""
    d = linear_to_srgb(linear)
    return np.minimum((d * n_levels).astype(np.int32), n_levels - 1).astype(np.uint16)


def histograms(linear: np.ndarray, n_levels: int) -> np.ndarray:
    """Normalised display histograms of rows of linear values (h_usr and h_cg of eq. 2).

    linear (..., P) linear radiance → (..., n_levels) float64, each row summing to 1
    (zeros for P = 0). Levels are ``display_levels`` exactly (no look-up table): the
    photo analysis' h_usr, and the reference the search's fast path is tested against.
    """
    linear = np.asarray(linear)
    lead, P = linear.shape[:-1], linear.shape[-1]
    lv = display_levels(linear.reshape(-1, P), n_levels).astype(np.intp)
    rows = lv.shape[0]
    lv += (np.arange(rows, dtype=np.intp) * n_levels)[:, None]
    h = np.bincount(lv.ravel(), minlength=rows * n_levels).reshape(rows, n_levels)
    return (h / max(P, 1)).reshape(*lead, n_levels)


def rgb_histograms(pixels: np.ndarray, n_levels: int) -> np.ndarray:
    """(..., P, 3) linear RGB pixels → (..., 3, n_levels) normalised display histograms
    (the layout of h_usr); ``histograms`` takes channels first: (..., P) rows."""
    return histograms(np.moveaxis(np.asarray(pixels), -1, -2), n_levels)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec.709 luminance of (..., 3) linear RGB → (...)."""
    rgb = np.asarray(rgb, dtype=np.float32)
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def brightest(y: np.ndarray, share: float, at_least: int) -> np.ndarray:
    """Indices of the brightest ``share`` of the values y (n,), at least ``at_least`` of
    them (all when there are fewer), in no particular order (np.argpartition): the
    sunlit tops c_in is measured on, in the photograph and in a candidate."""
    y = np.asarray(y)
    n = min(y.size, max(int(at_least), int(np.ceil(share * y.size))))
    return np.argpartition(-y, n - 1)[:n]
