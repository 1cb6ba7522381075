"""The composite tests' photograph: a blue sky with one white cloud in its upper left,
a textured ground strip along the bottom and a grey tower reaching up into the sky on
the right, with its sky region (so the tests do not depend on the automatic border)."""
from __future__ import annotations

import numpy as np


def ground_photo(h: int = 48, w: int = 64, seed: int = 0):
    """(photo (h, w, 3) uint8 sRGB, sky region (h, w) bool). The ground is the bottom
    quarter; the tower spans columns 0.69–0.75 of the width, from 0.30 of the height
    down to the ground; the cloud is a soft disc at (0.25 w, 0.25 h) of radius 0.12 w."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = yy / h
    sky = np.stack([70 + 80 * t, 120 + 70 * t, 225 + 20 * t], -1)                 # deeper blue at the top
    d = np.hypot(xx - 0.25 * w, yy - 0.25 * h) / (0.12 * w)
    a = np.clip(1.5 - 1.5 * d, 0.0, 1.0)[..., None]                               # soft edge
    img = sky * (1 - a) + np.array([240.0, 240.0, 236.0]) * a
    ground = t >= 0.75
    tower = (xx >= 0.69 * w) & (xx < 0.75 * w) & (t >= 0.30)
    tex = rng.uniform(-18, 18, (h, w, 1))
    img = np.where(ground[..., None], np.array([95.0, 80.0, 55.0]) + tex, img)
    img = np.where((tower & ~ground)[..., None], np.array([128.0, 126.0, 122.0]) + 0.3 * tex, img)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), ~(ground | tower)
