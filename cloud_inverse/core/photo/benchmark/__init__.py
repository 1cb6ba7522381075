"""The labelled photograph benchmark: photographs with known cloud masks.

Modules: ``specs`` (frame, truth threshold, the dataclasses), ``backgrounds``, ``objects``
(pasted ground objects), ``composite`` (layers in the frame, compositing, degradation, one
image with its truth), ``suite`` (the 39-image definition), ``metrics``, ``methods``
(``analyse``). Everything callers use is re-exported here.

Pure NumPy/OpenCV (no bpy). An image is built from
- a BACKGROUND: a crop of a shared photograph whose sky (above a border found once with
  the project's automatic sky region) is replaced by a clear sky — the Laplace fill of
  the photo's own confidently clear sky pixels, so the truth holds no leftover cloud —
  and whose ground (below the border) is the photo itself; or a grey overcast variant
  (desaturated, darkened, with darker low-frequency patches); or a sunset gradient; or
  the shared overcast photograph as it is;
- CLOUD LAYERS (premultiplied linear RGB + alpha, Cycles renders with a transparent
  film: ``blender/cloud_layers.py``) scaled, placed and exposed in the frame, composited
  "over" the sky, BEHIND the ground (the ground occludes the cloud);
- GROUND OBJECTS pasted in front of everything (a pale stone tower with a spire, a
  snowy ridge, pale roofs), textured from the shared photographs, reaching into the sky;
- sensor-like DEGRADATION: slight blur (linear light), noise, JPEG at a seeded quality.

Truth: ``alpha`` = 1 − Π(1 − α_i) of the layers, 0 on the ground; the true cloud mask
is alpha ≥ ``TRUTH_ALPHA``; the ground mask (photo ground + objects) and the objects'
own mask are exact by construction. Every random choice takes a seed.

Metrics (per image): IoU of a mask against the true mask; the histogram O (eq. 2, L1,
the project's own ``cloud_histogram`` and ``objective``) between the photo's pixels
under the mask and under the true mask — what the estimate sees; the c_in error per
channel against the light's colour (both max-normalised); the share of ground-object
pixels marked cloud; the overcast / clear flags.

Methods: ``analyse(photo_linear, method)`` runs ``analyze_photo`` itself (the product's
automatic sky region → classifier → overcast / clear rules → c_in), for
``"chroma"`` (paper §4.1, the baseline) and ``"sky_model"`` (core/photo/sky_model.py).
"""
from __future__ import annotations

from ...colour import linear_to_srgb, srgb_to_linear  # noqa: F401 (tests use them through here)
from .specs import (FRAME, N_LEVELS, TRUTH_ALPHA, Background, BackgroundSpec, BenchImage,  # noqa: F401
                    ImageSpec, ObjectSpec, Placement)
from .backgrounds import build_background, chroma_classify, clear_sky_fill, load_linear, poly_basis  # noqa: F401
from .objects import TEXTURES, make_object  # noqa: F401
from .composite import composite, degrade, make_image, place_layer  # noqa: F401
from .suite import BACKGROUNDS, build_suite, default_suite, layer_names  # noqa: F401
from .metrics import c_in_error, ground_marked, iou, mask_histogram_O, region_errors, score, summarise  # noqa: F401
from .methods import METHODS, analyse  # noqa: F401
