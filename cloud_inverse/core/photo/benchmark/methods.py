"""Running a mask method on a benchmark photo: ``analyse``, which is the product's own
``analyze_photo`` (automatic sky region, the method's mask, the overcast and clear
rules, c_in), so the benchmark measures exactly what ``analyze`` runs."""
from __future__ import annotations

import time

import numpy as np

from ..analysis import MASK_METHODS, analyze_photo

METHODS = MASK_METHODS


def analyse(linear: np.ndarray, method: str = "sky_model") -> dict:
    """``analyze_photo`` on one benchmark photo with one classifier, a clear sky flagged
    instead of raised. linear (H, W, 3) float32 linear RGB.
    Returns {'mask' (H, W) bool, 'overcast', 'clear', 'c_in' (3,), 'region', 'info',
    'seconds'}; raises ValueError for an unknown method."""
    if method not in METHODS:
        raise ValueError(f"unknown mask method '{method}' (choose from {', '.join(METHODS)})")
    t0 = time.perf_counter()
    a = analyze_photo(np.asarray(linear, np.float32), method=method, allow_clear=True)
    return {"mask": a.mask, "overcast": bool(a.overcast), "clear": bool(a.clear),
            "c_in": np.asarray(a.c_in, np.float64), "region": a.region, "info": a.classify_info,
            "seconds": time.perf_counter() - t0}
