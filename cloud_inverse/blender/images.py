"""Blender images ↔ the core's arrays, for photograph analysis in the add-on.

Blender's ``Image.pixels`` is RGBA float, row 0 at the BOTTOM. For float buffers (EXR,
HDR, 16-bit files Blender loads as float) the values are scene linear; for byte buffers
they are the stored codes / 255, encoded in the image's colour space. The core wants
(H, W, 3) linear RGB with row 0 at the TOP, so rows are flipped and byte images decoded
by their colour space here.

The cloud mask and the sky behind the clouds go the other way, as images the user can
inspect and paint in the image editor: the mask as a Non-Color byte image (white =
cloud, the same convention as the command line's mask.png), fed back with
``image_to_mask``; the sky as a float image, which Apply's World shows too.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core.colour import srgb_to_linear
from ..core.errors import CloudInverseError

PREFIX = "CloudInverse "
_LINEAR_SPACES = ("linear", "non-color", "raw", "xyz", "acescg", "aces2065")


def _pixels(img) -> np.ndarray:
    """(H, W, 4) float32 RGBA of a bpy Image, row 0 at the top, loading it if needed."""
    if img is None:
        raise CloudInverseError("no image given")
    try:
        w, h = img.size
        if (w == 0 or h == 0 or not img.has_data) and img.source in ("FILE", "SEQUENCE", "MOVIE"):
            img.reload()
            _ = img.pixels[0] if len(img.pixels) else None
            w, h = img.size
    except Exception as e:
        raise CloudInverseError(f"image '{img.name}' could not be loaded: {e}") from None
    if w == 0 or h == 0:
        raise CloudInverseError(f"image '{img.name}' has no pixels (missing or unreadable file "
                                f"{img.filepath or '(none)'})")
    buf = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(buf)
    return buf.reshape(h, w, 4)[::-1]


def colour_space(img) -> str:
    try:
        return img.colorspace_settings.name
    except Exception:  # pragma: no cover - no colour management
        return "sRGB"


def image_to_linear(img) -> tuple[np.ndarray, np.ndarray | None, str]:
    """A bpy Image → (linear RGB (H, W, 3) float32 row 0 at the top, alpha (H, W) or None
    when opaque, a note stating the colour space assumed)."""
    px = _pixels(img)
    rgb = np.ascontiguousarray(px[..., :3])
    space = colour_space(img)
    if img.is_float:
        note = f"linear (Blender float buffer, colour space {space})"
    elif any(k in space.lower() for k in _LINEAR_SPACES):
        note = f"linear ({space})"
    else:
        # sRGB, and display spaces Blender offers for images (AgX/Filmic sRGB …) taken as sRGB
        rgb = srgb_to_linear(rgb)
        note = "sRGB (8-bit)" if space == "sRGB" else f"{space}, decoded as sRGB"
    alpha = px[..., 3]
    return rgb, (None if np.all(alpha >= 0.999) else np.ascontiguousarray(alpha)), note


def image_to_photo(img, max_side: int | None = None):
    """A bpy Image → core.photo.Photo (any format Blender reads, EXR included)."""
    from ..core.photo import WORK_MAX_SIDE, photo_from_array

    rgb, alpha, note = image_to_linear(img)
    arr = rgb if alpha is None else np.dstack([rgb, alpha])
    photo = photo_from_array(arr, max_side=max_side or WORK_MAX_SIDE, name=img.name,
                             info={"format": "blender image", "source_path": img.filepath})
    photo.info["colour_space"] = note
    return photo


def image_to_mask(img, threshold: float = 0.5) -> np.ndarray:
    """A painted mask image → (H, W) bool, True where the mean of R, G, B ≥ threshold
    (row 0 at the top). The values are read as stored: paint white = cloud."""
    px = _pixels(img)
    return px[..., :3].mean(axis=2) >= threshold


def _new_image(name: str, w: int, h: int, float_buffer: bool, is_data: bool):
    img = bpy.data.images.get(name)
    if img is not None and (tuple(img.size) != (w, h) or bool(img.is_float) != float_buffer):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=False, float_buffer=float_buffer, is_data=is_data)
    return img


def _set_space(img, names) -> None:
    # set before writing pixels: changing the colour space regenerates the buffer
    for n in names:
        try:
            img.colorspace_settings.name = n
            return
        except TypeError:
            continue


def _packed_image(name: str, rgb: np.ndarray, float_buffer: bool, is_data: bool, spaces, file_format=None):
    """The image ``name`` (replaced when its size or depth differ) holding (H, W, 3) ``rgb``
    (row 0 at the top), packed into the .blend."""
    h, w = rgb.shape[:2]
    img = _new_image(name, w, h, float_buffer=float_buffer, is_data=is_data)
    _set_space(img, spaces)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb[::-1]
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    if file_format is not None:
        img.file_format = file_format
    img.pack()
    return img


def mask_to_image(mask: np.ndarray, name: str = PREFIX + "Cloud Mask"):
    """(H, W) bool cloud mask (row 0 at the top) → a Non-Color byte image, white = cloud,
    packed into the .blend so the user's painting is saved with it."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise CloudInverseError(f"mask must be (H, W), got {m.shape}")
    return _packed_image(name, np.repeat(m[:, :, None], 3, axis=2), float_buffer=False, is_data=True,
                         spaces=("Non-Color",))


def sky_to_image(sky_linear: np.ndarray, name: str = PREFIX + "Sky Behind Clouds"):
    """(H, W, 3) linear RGB (row 0 at the top) → a float image in linear Rec.709, packed as
    OpenEXR (float, not 8-bit PNG). Used for the analysis' sky and for Apply's World."""
    s = np.asarray(sky_linear, dtype=np.float32)
    if s.ndim != 3 or s.shape[2] < 3:
        raise CloudInverseError(f"sky image must be (H, W, 3), got {s.shape}")
    return _packed_image(name, s[:, :, :3], float_buffer=True, is_data=False,
                         spaces=("Linear Rec.709", "Linear"), file_format="OPEN_EXR")


def matte_to_image(matte: np.ndarray, name: str):
    """(H, W) float matte in [0, 1] (row 0 at the top) → a Non-Color byte image (R = G = B
    = the matte; 0 and 1 stay exact), packed. The composite's ground matte."""
    m = np.asarray(matte, dtype=np.float32)
    if m.ndim != 2:
        raise CloudInverseError(f"matte must be (H, W), got {m.shape}")
    return _packed_image(name, np.repeat(np.clip(m, 0.0, 1.0)[:, :, None], 3, axis=2), float_buffer=False,
                         is_data=True, spaces=("Non-Color",))


def analysis_to_images(analysis, prefix: str = PREFIX) -> tuple:
    """A core PhotoAnalysis → (mask image, sky image) at the photo's own size."""
    mask = mask_to_image(analysis.mask_full(), prefix + "Cloud Mask")
    sky = sky_to_image(srgb_to_linear(analysis.sky_full_srgb8() / 255.0), prefix + "Sky Behind Clouds")
    return mask, sky
