"""Whether a candidate's atmospheric extinction κ_a (eq. 3) can be seen at all.

Cycles renders κ_a as a textured camera-ray World Volume, and a textured volume is
heterogeneous: every clear-sky camera ray is then tracked through it, which made a
render 3–8× slower on the test cloud and 20–100× on a photograph's distant one
(docs/design-notes.md). A κ_a the display cannot show is not worth that: Apply leaves
it out when the largest change it makes to the candidate's own model image, in display
values, is under :data:`HAZE_VISIBLE`, one 8-bit level. The search compares images
with n_L ≤ 256 levels, so such a κ_a cannot have moved the histogram by more than one
bin edge either: below that it is noise fitted by the κ_a search, not haze.
"""
from __future__ import annotations

import numpy as np

from ..colour import linear_to_srgb
from ..params import Params
from ..terms import Precomputed
from .compose import apply_atmosphere, cloud_radiance, sky_at_pixels

#: one 8-bit display level: a κ_a that changes no model pixel by this much is not written
HAZE_VISIBLE = 1.0 / 255.0


def haze_effect(pre: Precomputed, params: Params, sky_image: np.ndarray) -> float:
    """The largest change κ_a makes to the model image, in display values [0, 1].

    max over cloud pixels and R, G, B of |sRGB(L_cg) − sRGB(L_c)| (Standard view
    transform, clamped, not quantised), L_cg = eq. 3 with ``params.kappa_a`` and L_c
    the same candidate without it. sky_image: (H, W, 3) linear at the model's size.
    0.0 for κ_a = 0 or a model without cloud pixels.
    """
    kappa = np.maximum(np.asarray(params.kappa_a, np.float64), 0.0)
    if not np.any(kappa > 0) or pre.n_pixels == 0:
        return 0.0
    sky = sky_at_pixels(pre, sky_image)
    L_c = cloud_radiance(pre, params.vector()[None], params.c_in, sky)[0]
    L_cg = apply_atmosphere(L_c, pre.t_c, kappa, sky)
    return float(np.max(np.abs(linear_to_srgb(L_cg) - linear_to_srgb(L_c))))


def is_visible(effect: float | None) -> bool:
    """Whether a κ_a of this :func:`haze_effect` is written (None: not known, written)."""
    return effect is None or effect >= HAZE_VISIBLE
