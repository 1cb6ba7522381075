"""The photo tests' stand-in photograph: ``procedural.synthetic_sky`` as an 8-bit file would hold it."""
from __future__ import annotations

import numpy as np

from cloud_inverse.core.colour import linear_to_srgb
from cloud_inverse.core.io import procedural


def sky_photo(h=240, w=320, seed=0, clouds=True, ground=True):
    """An 8-bit sRGB RGB photograph (h, w, 3) uint8 of ``procedural.synthetic_sky``: blue
    sky getting paler downwards, white cumulus blobs, textured brown ground in the
    bottom quarter."""
    lin = procedural.synthetic_sky(h, w, clouds=clouds, ground=ground, seed=seed)
    return np.round(linear_to_srgb(lin) * 255.0).astype(np.uint8)
