"""Reinhard et al. 2001 colour transfer in lαβ space, on cloud pixels only: the
paper's Fig. 10 baseline (a superficial image-space fix, not parameters).

Linear RGB → LMS (Reinhard's matrix) → log10 → lαβ (decorrelated); each lαβ
channel of the source cloud pixels is shifted and scaled to the target cloud
pixels' mean and standard deviation, then mapped back. Pixels outside the mask
are left as they are.
"""
from __future__ import annotations

import numpy as np

from ..errors import CloudInverseError

_RGB2LMS = np.array([[0.3811, 0.5783, 0.0402],
                     [0.1967, 0.7244, 0.0782],
                     [0.0241, 0.1288, 0.8444]])
_LMS2LAB = np.diag([1 / np.sqrt(3), 1 / np.sqrt(6), 1 / np.sqrt(2)]) @ np.array(
    [[1, 1, 1], [1, 1, -2], [1, -1, 0]], dtype=np.float64)
_EPS = 1e-6


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) linear RGB → (..., 3) lαβ."""
    lms = np.maximum(np.asarray(rgb, np.float64) @ _RGB2LMS.T, _EPS)
    return np.log10(lms) @ _LMS2LAB.T


def lab_to_rgb(lab: np.ndarray) -> np.ndarray:
    """(..., 3) lαβ → (..., 3) linear RGB."""
    lms = 10.0 ** (np.asarray(lab, np.float64) @ np.linalg.inv(_LMS2LAB).T)
    return lms @ np.linalg.inv(_RGB2LMS).T


def transfer(source: np.ndarray, source_mask: np.ndarray, target: np.ndarray,
             target_mask: np.ndarray) -> np.ndarray:
    """Recolour the masked pixels of ``source`` (H, W, 3 linear) to match the masked
    pixels of ``target`` (h, w, 3 linear) in lαβ mean and std → (H, W, 3) float32."""
    source = np.asarray(source, np.float64)
    sm, tm = np.asarray(source_mask, bool), np.asarray(target_mask, bool)
    if not sm.any() or not tm.any():
        raise CloudInverseError("colour transfer needs cloud pixels in both images")
    s = rgb_to_lab(source[sm])
    t = rgb_to_lab(np.asarray(target, np.float64)[tm])
    ss, ts = s.std(0), t.std(0)
    out = (s - s.mean(0)) * np.where(ss > 1e-12, ts / np.where(ss > 1e-12, ss, 1), 1.0) + t.mean(0)
    img = source.copy()
    img[sm] = np.maximum(lab_to_rgb(out), 0.0)
    return img.astype(np.float32)
