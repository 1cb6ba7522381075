"""Loading a photograph: any image a user may bring → :class:`Photo` (linear Rec.709 at
a bounded working resolution, an sRGB display copy at the photo's own size, a validity
mask).

Decoding goes through OpenCV, and through the scanline OpenEXR reader of
:mod:`.exr` where the OpenCV build has no OpenEXR (the pip wheels do not). Colour
spaces, stated once:
- 8- and 16-bit images (PNG, JPEG, TIFF, WebP, BMP …) are taken as sRGB-encoded
  (what cameras and the web write) and decoded to linear Rec.709 with the sRGB curve;
- float images (OpenEXR, Radiance HDR, float TIFF) are taken as scene-linear Rec.709,
  kept as they are (negative values set to 0; +inf, light too bright to store, to the
  photo's brightest value; NaN and −inf, no value, left out like transparent pixels);
Greyscale becomes R = G = B; alpha is kept as a validity mask (alpha < 0.5 = no data),
never composited; EXIF orientation is applied for JPEG and TIFF.

The working resolution (longest side ``WORK_MAX_SIDE`` by default) bounds the cost of
the analysis; its outputs are written back at the photo's own size.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# OpenCV reads these once (at import, or at its codecs' first use): set them before cv2 is imported.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(1 << 30))
import cv2  # noqa: E402

from ..colour import linear_to_srgb8, srgb_to_linear  # noqa: E402
from ..errors import CloudInverseError  # noqa: E402
from .exr import cv2_has_openexr, read_exr  # noqa: E402

WORK_MAX_SIDE = 1024   # working resolution: longest side, pixels
MIN_SIDE = 16          # smaller photos are refused: nothing to classify
MAX_PIXELS = 200_000_000  # refused above this (decoded float copies would not fit)
BLOCK_MEAN_PIXELS = 16_000_000  # above this, integer photos are reduced strip by strip

_MAGIC = (
    (b"\xff\xd8\xff", "jpeg"),
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"II*\x00", "tiff"),
    (b"MM\x00*", "tiff"),
    (b"v/1\x01", "exr"),
    (b"#?RADIANCE", "hdr"),
    (b"#?RGBE", "hdr"),
    (b"BM", "bmp"),
)


@dataclass
class Photo:
    """A decoded photograph.

    full_srgb  (H0, W0, 3) uint8   display (sRGB) values at the photo's own size, for outputs
    linear     (H, W, 3) float32  linear Rec.709 at the working resolution, row 0 at the top
    valid      (H, W) bool        False where alpha < 0.5 (no data)
    valid_full (H0, W0) bool or None  the same at the photo's size (None: all valid)
    info       dict               source, format, bit depth, colour space, sizes, orientation
    """
    full_srgb: np.ndarray
    linear: np.ndarray
    valid: np.ndarray
    valid_full: np.ndarray | None
    info: dict = field(default_factory=dict)

    @property
    def full_size(self) -> tuple[int, int]:
        """(height, width) of the photograph itself."""
        return int(self.full_srgb.shape[0]), int(self.full_srgb.shape[1])

    @property
    def work_size(self) -> tuple[int, int]:
        """(height, width) of the working-resolution ``linear``."""
        return int(self.linear.shape[0]), int(self.linear.shape[1])


def _sniff(head: bytes) -> str:
    """The format named by a file's first bytes (its magic number), or "unknown"."""
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    return "unknown"


def _check_complete(data: bytes, kind: str, name: str) -> None:
    """Refuse files whose end marker is missing: OpenCV decodes a truncated JPEG into a
    half-grey image with only a console warning, which would poison the analysis."""
    if kind == "jpeg" and b"\xff\xd9" not in data[-4096:]:
        raise CloudInverseError(f"photo {name} is truncated (JPEG end marker missing); re-export or re-download it")
    if kind == "png" and b"IEND" not in data[-64:]:
        raise CloudInverseError(f"photo {name} is truncated (PNG IEND chunk missing); re-export or re-download it")


def decode_image(data: bytes, name: str = "photo") -> tuple[np.ndarray, dict]:
    """Encoded bytes → (array as OpenCV decodes it, RGB(A) channel order; info dict)."""
    if not data:
        raise CloudInverseError(f"photo {name} is empty (0 bytes)")
    kind = _sniff(data[:16])
    _check_complete(data, kind, name)
    # Any flag but IMREAD_UNCHANGED applies the EXIF orientation; UNCHANGED keeps alpha.
    # JPEG has no alpha, so it is read oriented; TIFF too (orientation is common there).
    oriented = kind in ("jpeg", "tiff")
    flags = (cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR) if oriented else cv2.IMREAD_UNCHANGED
    buf = np.frombuffer(data, dtype=np.uint8)
    if kind == "exr" and not cv2_has_openexr():
        img = read_exr(data, name, max_pixels=MAX_PIXELS)
        return img, {"format": "exr", "dtype": str(img.dtype), "channels": int(img.shape[2]),
                     "exif_orientation_applied": False, "decoder": "built-in scanline EXR reader"}
    try:
        img = cv2.imdecode(buf, flags)
    except cv2.error as e:
        raise CloudInverseError(f"photo {name} could not be decoded ({kind}): {str(e).strip().splitlines()[-1]}") from None
    if img is None or img.size == 0:
        if kind == "exr":
            raise CloudInverseError(
                f"photo {name} is OpenEXR, which this OpenCV build cannot decode (built without OpenEXR); "
                "convert it to a 16-bit PNG/TIFF or Radiance .hdr, or load it in the Blender add-on, "
                "which reads EXR through Blender's own image loader")
        raise CloudInverseError(f"photo {name} is not a readable image (format: {kind})")
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    info = {"format": kind, "dtype": str(img.dtype), "channels": 1 if img.ndim == 2 else int(img.shape[2]),
            "exif_orientation_applied": oriented}
    return img, info


def _to_float(img: np.ndarray) -> tuple[np.ndarray, str]:
    """Decoded array → (values in [0, 1] for integer input / as is for float; colour space)."""
    if img.dtype == np.uint8:
        lut = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)
        return lut[img], "sRGB (8-bit, assumed)"
    if img.dtype == np.uint16:
        lut = srgb_to_linear(np.arange(65536, dtype=np.float32) / 65535.0)
        return lut[img], "sRGB (16-bit, assumed)"
    if img.dtype in (np.float32, np.float64, np.float16):
        f = np.asarray(img, dtype=np.float32)
        f = np.where(np.isfinite(f), np.maximum(f, 0.0), 0.0).astype(np.float32)
        return f, "linear Rec.709 (float)"
    if img.dtype == np.int8 or img.dtype == np.int16 or img.dtype == np.int32:
        info = np.iinfo(img.dtype)
        f = np.clip(img.astype(np.float32) / float(info.max), 0, 1)
        return srgb_to_linear(f), f"sRGB ({img.dtype}, assumed)"
    raise CloudInverseError(f"unsupported pixel type {img.dtype}")


def _block_mean_linear(img: np.ndarray, k: int) -> tuple[np.ndarray, str]:
    """Integer sRGB image (H, W, 3) → linear float32 (ceil(H/k), ceil(W/k), 3), each
    output pixel the mean of a k×k block in linear light, strip by strip (the last
    row/column of blocks is padded by repeating the edge)."""
    h, w, c = img.shape
    bits = 8 if img.dtype == np.uint8 else 16
    lut = srgb_to_linear(np.arange(1 << bits, dtype=np.float32) / float((1 << bits) - 1))
    hk, wk = -(-h // k), -(-w // k)
    out = np.empty((hk, wk, c), np.float32)
    strip = max(1, 256 // k)                  # output rows per strip
    for r0 in range(0, hk, strip):
        r1 = min(hk, r0 + strip)
        rows = lut[img[r0 * k: min(h, r1 * k)]]                       # (rows, W, c) linear
        ph, pw = (r1 - r0) * k - rows.shape[0], wk * k - w
        if ph or pw:
            rows = np.pad(rows, ((0, ph), (0, pw), (0, 0)), mode="edge")
        # INTER_AREA with an integer factor is the exact k×k box mean
        out[r0:r1] = cv2.resize(rows, (wk, r1 - r0), interpolation=cv2.INTER_AREA)
    return out, f"sRGB ({bits}-bit, assumed)"


def _finite(img: np.ndarray, name: str, info: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """Non-finite float pixels (H, W, 3) → (the image with finite values, (H, W) bool of
    the pixels with no value, or None). +inf is light too bright to store (a clipped sun
    or highlight): it becomes the photo's brightest finite value, at least 1. NaN and
    −inf carry no value: 0 here, and left out of the analysis like transparent pixels.
    The counts go to ``info["non_finite"]`` (the analysis warns with them)."""
    if img.dtype.kind != "f":
        return img, None
    finite = np.isfinite(img)
    if finite.all():
        return img, None
    pos = np.isposinf(img)
    no_value = (~finite & ~pos).any(axis=-1)
    if no_value.all():
        raise CloudInverseError(f"photo {name} has no pixel with a value (NaN or −inf everywhere)")
    bright = max(float(img[finite].max()) if finite.any() else 1.0, 1.0)
    out = np.where(pos, bright, np.where(finite, img, 0.0)).astype(img.dtype)
    info["non_finite"] = {"posinf": int(pos.any(axis=-1).sum()), "no_value": int(no_value.sum()),
                          "posinf_as": bright}
    return out, (no_value if no_value.any() else None)


def photo_from_array(img: np.ndarray, max_side: int = WORK_MAX_SIDE, name: str = "array",
                     info: dict | None = None, linear_input: bool | None = None) -> Photo:
    """An array (H, W), (H, W, 3) or (H, W, 4), RGB(A) order, row 0 at the top → Photo.

    uint8/uint16 are taken as sRGB; float as linear unless ``linear_input`` is False
    (then float values in [0, 1] are taken as sRGB-encoded).
    """
    img = np.asarray(img)
    info = dict(info or {})
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 2, 3, 4)):
        raise CloudInverseError(f"photo {name} has an unsupported shape {img.shape}; expected (H, W), (H, W, 3) or (H, W, 4)")
    h0, w0 = img.shape[:2]
    if min(h0, w0) < MIN_SIDE:
        raise CloudInverseError(f"photo {name} is {w0}×{h0} pixels; at least {MIN_SIDE} pixels per side are needed")
    if h0 * w0 > MAX_PIXELS:
        raise CloudInverseError(f"photo {name} is {w0}×{h0} pixels ({h0 * w0 / 1e6:.0f} MP); the limit is {MAX_PIXELS / 1e6:.0f} MP, downscale it first")
    if img.ndim == 2:
        img = img[..., None]
    alpha = None
    if img.shape[2] in (2, 4):
        alpha = img[..., -1]
        img = img[..., :-1]
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    img, no_value = _finite(img, name, info)
    if img.dtype.kind == "f" and linear_input is False:
        f = np.clip(np.nan_to_num(img.astype(np.float32)), 0, 1)
        lin, space = srgb_to_linear(f), "sRGB (float, stated by caller)"
    else:
        k = int(max(h0, w0) // max_side)
        if img.dtype in (np.uint8, np.uint16) and k >= 2 and h0 * w0 > BLOCK_MEAN_PIXELS:
            # a large photo: average k×k blocks in linear light strip by strip, so no
            # full-size float copy is ever made (an 8000×6000 one would take 576 MB)
            lin, space = _block_mean_linear(img, k)
        else:
            lin, space = _to_float(img)

    valid_full = None
    if alpha is not None:
        a = alpha.astype(np.float32)
        if alpha.dtype == np.uint8:
            a /= 255.0
        elif alpha.dtype == np.uint16:
            a /= 65535.0
        valid_full = a >= 0.5
        if not valid_full.any():
            raise CloudInverseError(f"photo {name} is fully transparent (alpha = 0 everywhere)")
    transparent = 0.0 if valid_full is None else float(1 - valid_full.mean())
    if no_value is not None:   # NaN / −inf pixels: no data, like transparent ones
        valid_full = ~no_value if valid_full is None else valid_full & ~no_value
    if valid_full is not None and valid_full.all():
        valid_full = None

    # display copy at full size for the written outputs
    if img.dtype == np.uint8:
        full_srgb = np.ascontiguousarray(img)
    elif img.dtype == np.uint16:
        full_srgb = (img >> 8).astype(np.uint8)
    else:
        full_srgb = linear_to_srgb8(lin)

    scale = min(1.0, max_side / max(h0, w0))
    if scale < 1.0:
        size = (max(1, round(w0 * scale)), max(1, round(h0 * scale)))
        work = cv2.resize(lin, size, interpolation=cv2.INTER_AREA) if lin.shape[:2] != (size[1], size[0]) else lin
        valid = (cv2.resize(valid_full.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
                 if valid_full is not None else np.ones(work.shape[:2], bool))
    else:
        work = np.ascontiguousarray(lin, dtype=np.float32)
        valid = valid_full.copy() if valid_full is not None else np.ones(work.shape[:2], bool)
    if not np.any(work > 0):
        raise CloudInverseError(f"photo {name} is entirely black; nothing to analyze")
    info.update({"name": name, "colour_space": space, "width": int(w0), "height": int(h0),
                 "work_width": int(work.shape[1]), "work_height": int(work.shape[0]),
                 "has_alpha": alpha is not None,
                 "transparent_fraction": transparent})
    return Photo(full_srgb=full_srgb, linear=work.astype(np.float32, copy=False), valid=valid,
                 valid_full=valid_full, info=info)


def load_photo(path: str | os.PathLike, max_side: int = WORK_MAX_SIDE) -> Photo:
    """Read a photograph from disk (any format OpenCV decodes) → Photo."""
    p = Path(path)
    if not p.exists():
        raise CloudInverseError(f"photo not found: {p}")
    if p.is_dir():
        raise CloudInverseError(f"photo path is a folder, not an image: {p}")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise CloudInverseError(f"photo {p} cannot be read: {e.strerror or e}") from None
    img, info = decode_image(data, p.name)
    info["path"] = str(p)
    return photo_from_array(img, max_side=max_side, name=p.name, info=info)
