"""The analytic case of the objective, pipeline and search tests: the synthetic terms of
``search.synthetic``, the project's stand-in sky, and a source image that the model
composes from known parameters ``TRUE``."""
from __future__ import annotations

import numpy as np

from cloud_inverse.core.io.procedural import synthetic_sky
from cloud_inverse.core.model import compose as model
from cloud_inverse.core.params import Params
from cloud_inverse.core.search.synthetic import synthetic_precomputed

#: the source's parameters; κ_a on the 0.01 grid of search.synthetic.synthetic_ranges
TRUE = Params(L_in=3.0, g=0.6, sigma_t=0.35, beta=0.9, L_amb=0.1, kappa_a=(0.05, 0.03, 0.0),
              c_in=(1.0, 0.95, 0.85))


def composed_source(height: int = 24, width: int = 32, params: Params = TRUE):
    """The model's image of ``params`` on the synthetic terms at (height, width).

    Returns (pre, sky (H, W, 3), image (H, W, 3), pixels (P, 3)): the terms, the sky
    behind the cloud, the composed source (linear) and its cloud pixels."""
    pre = synthetic_precomputed(height, width)
    sky = synthetic_sky(pre.height, pre.width)
    img = model.compose_image(pre, params, sky)
    return pre, sky, img, np.asarray(img).reshape(-1, 3)[pre.pixels]
