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


def display_levels(linear: np.ndarray, n_levels: int) -> np.ndarray:
    """Linear values → integer display levels 0..n_levels-1 (uint16, same shape)."""
    d = linear_to_srgb(linear)
    return np.minimum((d * n_levels).astype(np.int32), n_levels - 1).astype(np.uint16)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec.709 luminance of (..., 3) linear RGB → (...)."""
    rgb = np.asarray(rgb, dtype=np.float32)
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722
