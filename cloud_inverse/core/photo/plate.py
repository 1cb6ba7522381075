"""The photograph without its clouds, for compositing a synthetic cloud into it (paper
Fig. 14): the clean plate, the ground matte, and the one rule for a photo whose aspect
differs from the camera's.

* clean plate (H, W, 3) float32, linear Rec.709: the photograph where it is not cloud,
  the Laplace-filled sky behind the clouds (``PhotoAnalysis.sky_linear``) where it is
  (and on the mixed pixels at the clouds' edges: :func:`replaced`); the ground
  (everything outside the sky region) is the photograph, untouched. An overcast
  photograph is its own plate: its cloud deck stays behind the synthetic cloud.
* ground matte (H, W) float32 in [0, 1]: 1 outside the sky region (ground, buildings,
  trees reaching into the sky), 0 inside it. It holds the synthetic cloud out: the
  photo's ground stays in front of the cloud.

The composite (blender/composite.py) is then, per pixel, with the cloud rendered alone
(film_transparent: premultiplied RGB, alpha = 1 − transmittance)::

    out = cloud_rgb·(1 − ground) + plate·(1 − alpha·(1 − ground))

Sizes: the photo's own (``None``), its working size (the analysis' own pixels, exact),
or any other (resized from the full-size plate: area average down, bilinear up);
``plate_size`` picks one for a render size.
A float photo (EXR, HDR) enters through its 8-bit display copy at full size, so values
above 1 are clipped there; at the working size the plate keeps them.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..colour import srgb_to_linear
from ..errors import CloudInverseError

#: the replaced pixels grow by this many working-resolution pixels (0: exactly the
#: non-anchor pixels of the sky region, which already leave out a 2-pixel band around
#: the cloud mask and the islands of thin cloud that passed as sky)
GROW_PX = 0
#: the longest side a full-size plate keeps (px): a 200-megapixel photo's float plate
#: would not fit in memory, and no render needs more
MAX_PLATE_SIDE = 8192
#: photo and camera aspects (width/height) further apart than this (relative) are reported
ASPECT_TOLERANCE = 0.01


def _check(analysis) -> None:
    if not np.asarray(analysis.region).any():
        raise CloudInverseError("the photo has no sky region: nothing to composite a cloud into "
                                "(widen the crop, move the horizon or paint the sky mask)")


def _full_size(analysis) -> tuple[int, int]:
    """(height, width) of the full-size plate: the photo's own, capped to MAX_PLATE_SIDE."""
    h0, w0 = analysis.photo.full_size
    s = min(1.0, MAX_PLATE_SIDE / max(h0, w0))
    return (h0, w0) if s >= 1.0 else (max(1, int(round(h0 * s))), max(1, int(round(w0 * s))))


def _up(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A working-size bool mask at ``size`` (h, w): bilinear, then > 0.5 (no blocks)."""
    if mask.shape == tuple(size):
        return mask.copy()
    return cv2.resize(mask.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_LINEAR) > 0.5


def _resize(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if a.shape[:2] == tuple(size):
        return a
    down = size[0] <= a.shape[0] and size[1] <= a.shape[1]
    return cv2.resize(a, (size[1], size[0]), interpolation=cv2.INTER_AREA if down else cv2.INTER_LINEAR)


def _work_size(analysis) -> tuple[int, int]:
    return tuple(int(v) for v in analysis.mask.shape)


def replaced(analysis, size: tuple[int, int] | None = None, grow: int = GROW_PX) -> np.ndarray:
    """The pixels the clean plate takes from the filled sky, (h, w) bool at ``size``
    (default: the full-size plate's): the sky region less the fill's anchor (the
    reliable clear sky, where the fill is the photo itself), i.e. the cloud mask, the
    band of mixed cloud/sky pixels around it and the small islands of thin cloud,
    grown by ``grow`` working pixels; never outside the sky region (the ground is never
    replaced). The same split as ``PhotoAnalysis.sky_full_srgb8``. None on an overcast
    photo: its cloud deck is the sky behind ours, and the only fill there is (no clear
    sky to anchor one) is a flat median that would erase the deck's texture."""
    _check(analysis)
    size = _full_size(analysis) if size is None else tuple(int(v) for v in size)
    if getattr(analysis, "overcast", False):
        return np.zeros(size, bool)
    region = np.asarray(analysis.region, bool)
    rep = region & ~np.asarray(analysis.anchor, bool)
    if grow > 0:
        k = np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)
        rep = cv2.dilate(rep.astype(np.uint8), k).astype(bool) & region
    out = _up(rep, size) & _up(region, size)
    valid = analysis.photo.valid_full if size == analysis.photo.full_size else None
    if valid is not None:
        out &= valid
    return out


def ground_matte(analysis, size: tuple[int, int] | None = None) -> np.ndarray:
    """(h, w) float32 in [0, 1] at ``size`` (default: the full-size plate's): 1 outside
    the sky region, 0 inside; a bilinear (soft) edge where the working-resolution region
    is enlarged. CloudInverseError when there is no sky region."""
    _check(analysis)
    size = _full_size(analysis) if size is None else tuple(int(v) for v in size)
    region = np.asarray(analysis.region, np.float32)
    if region.shape != size:
        region = cv2.resize(region, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    return np.clip(1.0 - region, 0.0, 1.0).astype(np.float32)


def clean_plate(analysis, size: tuple[int, int] | None = None, grow: int = GROW_PX) -> np.ndarray:
    """The photograph with its clouds removed, (h, w, 3) float32 linear Rec.709.

    size: None, the photo's own size (capped to MAX_PLATE_SIDE on the longest side);
    the analysis' working size: its own pixels (``photo.linear``, ``sky_linear``),
    exact; anything else: the full-size plate resized (area down, bilinear up).
    The photo where ``replaced`` is False (clear sky, ground, the valid-less pixels),
    the filled sky where it is True. CloudInverseError when there is no sky region.
    """
    _check(analysis)
    want = _full_size(analysis) if size is None else tuple(int(v) for v in size)
    if min(want) < 1:
        raise CloudInverseError(f"plate size must be positive, got {want[1]}×{want[0]}")
    work = _work_size(analysis)
    if want == work:
        photo = np.asarray(analysis.photo.linear, np.float32)
        sky = np.asarray(analysis.sky_linear, np.float32)
        return np.where(replaced(analysis, work, grow)[..., None], sky, photo).astype(np.float32)
    full = _full_size(analysis)
    photo = srgb_to_linear(analysis.photo.full_srgb / np.float32(255.0))
    photo = _resize(photo, full)
    sky = cv2.resize(np.asarray(analysis.sky_linear, np.float32), (full[1], full[0]),
                     interpolation=cv2.INTER_LINEAR) if analysis.sky_linear.shape[:2] != full else analysis.sky_linear
    plate = np.where(replaced(analysis, full, grow)[..., None], sky, photo).astype(np.float32)
    return _resize(plate, want).astype(np.float32)


def plate_size(analysis, frame: tuple[int, int] | None = None) -> tuple[int, int]:
    """The size (h, w) to store a plate at for renders of ``frame`` (width, height) px:
    the analysis' working size when the frame is exactly that (its own pixels); the
    frame itself when it fits inside the full-size plate (area-averaged from the photo
    once, so a render at that size needs no resampling in Blender); else (a larger
    frame, or none given) the full-size plate, which the compositor enlarges."""
    work = _work_size(analysis)
    if frame is None:
        return _full_size(analysis)
    fh, fw = int(frame[1]), int(frame[0])
    if (fh, fw) == work:
        return work
    full = _full_size(analysis)
    return (fh, fw) if 1 <= fh <= full[0] and 1 <= fw <= full[1] else full


def aspect_note(photo_size: tuple[int, int], frame: tuple[int, int], pixel_aspect: float = 1.0,
                tolerance: float = ASPECT_TOLERANCE) -> str | None:
    """The one rule for a photograph whose aspect differs from the camera's.

    photo_size (height, width) px; frame (width, height) px of the render; pixel_aspect
    the render's pixel_aspect_x / pixel_aspect_y. The World's sky and the composite both
    stretch the photo over the whole frame (Window coordinates; Render Size, Stretch):
    nothing is refused, but when the aspects differ by more than ``tolerance``
    (relative) this returns the warning to show, with the render height that matches;
    else None.
    """
    h0, w0 = (int(v) for v in photo_size)
    fw, fh = (int(v) for v in frame)
    if min(h0, w0, fw, fh) < 1:
        return None
    a_photo, a_cam = w0 / h0, fw * float(pixel_aspect) / fh
    diff = abs(a_photo / a_cam - 1.0)
    if diff <= tolerance:
        return None
    match_h = max(1, int(round(fw * float(pixel_aspect) / a_photo)))
    return (f"the photo's aspect {w0}:{h0} ({a_photo:.3f}) differs from the camera's {fw}×{fh} ({a_cam:.3f}) "
            f"by {diff:.0%}: its sky (and the composite) are stretched over the frame; render {fw}×{match_h} "
            "to match it")
