"""The benchmark's vocabulary: frame size, truth threshold, and the dataclasses that
specify an image (background, cloud layer placements, ground objects) and hold a
built one (``Background``, ``BenchImage``)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...colour import srgb_to_linear

FRAME = (480, 640)         # (height, width) of every benchmark image
TRUTH_ALPHA = 0.5          # a pixel is cloud in the truth when the layers' alpha ≥ this
N_LEVELS = 64              # histogram levels for the mask-histogram O

# -- specifications ----------------------------------------------------------------------

@dataclass(frozen=True)
class BackgroundSpec:
    """photo: file under photos/ of the shared data; crop (x0, y0, x1, y1) photo pixels
    (resized to FRAME); kind: 'clear' (filled clear sky over the photo's ground),
    'sky_only' (the whole frame is filled sky), 'overcast_grey' (the clear sky made grey
    and dark, with darker patches), 'sunset' (a warm-to-violet gradient sky over the
    photo's ground), 'overcast_photo' (the photo as it is; its ground by the border)."""
    name: str
    photo: str
    crop: tuple
    kind: str = "clear"
    seed: int = 0


@dataclass(frozen=True)
class Placement:
    """A cloud layer in the frame: width as a fraction of the frame width, centre x and
    the cloud's bottom y as fractions of the frame, and the exposure: the layer's bright
    end (99th percentile of the max channel over alpha ≥ 0.5) is scaled to this."""
    layer: str
    width: float = 0.6
    cx: float = 0.5
    bottom: float = 0.6
    exposure: float = 0.85
    flip: bool = False


@dataclass(frozen=True)
class ObjectSpec:
    """A ground object standing on the border: kind 'tower' | 'snow' | 'roofs';
    x centre and size (width fraction of the frame; height fraction of the sky above)."""
    kind: str
    x: float = 0.5
    width: float = 0.06
    height: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class ImageSpec:
    """kind: 'cloud' | 'ground_object' | 'overcast' | 'clear'. The light colour (c_in's
    truth) is the first layer's: the layers of one image share their sun colour."""
    name: str
    kind: str
    background: str
    layers: tuple = ()
    objects: tuple = ()
    seed: int = 0
    grey_layers: bool = False     # overcast composites: layers desaturated like the sky


@dataclass
class Background:
    rgb: np.ndarray            # (H, W, 3) float32 linear
    ground: np.ndarray         # (H, W) bool: the photo's ground (in front of clouds)
    border: np.ndarray         # (W,) float: first ground row per column (H: none)
    info: dict = field(default_factory=dict)


@dataclass
class BenchImage:
    """One labelled photograph.

    srgb8        (H, W, 3) uint8 RGB: the degraded photo (decoded JPEG), what is analysed
    alpha        (H, W) float32: the clouds' coverage (0 on the ground)
    truth        (H, W) bool: the true cloud mask (alpha ≥ TRUTH_ALPHA)
    ground       (H, W) bool: photo ground and pasted objects
    objects      (H, W) bool: the pasted ground objects only
    light        (3,) linear max-1 colour of the light on the clouds, or None
    overcast, clear: the truth flags
    """
    name: str
    kind: str
    srgb8: np.ndarray
    alpha: np.ndarray
    truth: np.ndarray
    ground: np.ndarray
    objects: np.ndarray
    light: np.ndarray | None
    overcast: bool
    clear: bool
    meta: dict = field(default_factory=dict)

    @property
    def linear(self) -> np.ndarray:
        return srgb_to_linear(self.srgb8.astype(np.float32) / 255.0)
