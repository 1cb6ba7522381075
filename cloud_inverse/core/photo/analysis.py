"""Photographs: loading any image a user may bring, and its analysis (paper §4.1: cloud
mask, sky behind the clouds, c_in, the histogram h_usr) in ``analyze_photo``.

Loading goes through OpenCV (and a built-in scanline OpenEXR reader where the OpenCV
build has no OpenEXR, as the pip wheels here do not). Colour spaces, stated once:
- 8- and 16-bit images (PNG, JPEG, TIFF, WebP, BMP …) are taken as sRGB-encoded
  (what cameras and the web write) and decoded to linear Rec.709 with the sRGB curve;
- float images (OpenEXR, Radiance HDR, float TIFF) are taken as scene-linear Rec.709,
  kept as they are (negative and non-finite values set to 0).
Greyscale becomes R = G = B; alpha is kept as a validity mask (alpha < 0.5 = no data),
never composited; EXIF orientation is applied for JPEG and TIFF.

Internally the analysis works at a bounded working resolution (longest side
``WORK_MAX_SIDE`` by default); outputs are written back at the photo's own size.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# OpenCV reads these when its image codecs first run; set them before cv2 is imported.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(1 << 30))
import cv2  # noqa: E402

from ..colour import display_levels, linear_to_srgb, srgb_to_linear  # noqa: E402
from ..errors import CloudInverseError  # noqa: E402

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


_SRGB8_LUT = None


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear values → 8-bit sRGB (same shape, uint8), through a 65536-entry table (the
    curve evaluated per pixel costs more than the rest of writing a large image)."""
    global _SRGB8_LUT
    if _SRGB8_LUT is None:
        _SRGB8_LUT = (linear_to_srgb(np.arange(65536, dtype=np.float32) / 65535.0) * 255.0 + 0.5).astype(np.uint8)
    idx = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    idx *= 65535.0
    idx += 0.5
    return _SRGB8_LUT[idx.astype(np.uint16)]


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
        return int(self.linear.shape[0]), int(self.linear.shape[1])


def _sniff(head: bytes) -> str:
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


def _cv2_has_openexr() -> bool:
    info = cv2.getBuildInformation()
    i = info.find("OpenEXR:")
    return i >= 0 and not info[i + 8: i + 40].strip().upper().startswith("NO")


# OpenEXR, for OpenCV builds without it (the pip wheels of OpenCV 5 here): scanline
# files, uncompressed or zlib (ZIPS/ZIP, Blender's default codec), HALF/FLOAT/UINT.
_EXR_LINES = {0: 1, 2: 1, 3: 16}           # compression → scanlines per chunk
_EXR_NAMES = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44", 7: "B44A",
              8: "DWAA", 9: "DWAB"}
_EXR_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}


def read_exr(data: bytes, name: str = "photo") -> np.ndarray:
    """OpenEXR bytes → (H, W, 3 or 4) float32 RGB(A), row 0 at the top.

    Refuses, in one line, what it does not read (tiled, multi-part, deep, and the
    PIZ/PXR24/B44/DWA codecs): Blender reads those, so the add-on path still works.
    """
    import struct
    import zlib

    def fail(why):
        raise CloudInverseError(f"photo {name}: {why}; re-save it as scanline EXR with ZIP or no compression, "
                                "or load it in the Blender add-on (Blender reads every EXR)")

    if len(data) < 8 or data[:4] != b"v/1\x01":
        fail("not an OpenEXR file")
    flags = struct.unpack_from("<I", data, 4)[0]
    if flags & 0x1A00:
        fail("tiled, deep or multi-part OpenEXR is not supported by the built-in reader")
    pos, attrs = 8, {}
    try:
        while data[pos] != 0:
            end = data.index(b"\0", pos)
            key = data[pos:end].decode("latin-1")
            tend = data.index(b"\0", end + 1)
            size = struct.unpack_from("<i", data, tend + 1)[0]
            attrs[key] = data[tend + 5: tend + 5 + size]
            pos = tend + 5 + size
        pos += 1
        chans, p = [], 0
        cl = attrs["channels"]
        while cl[p] != 0:
            end = cl.index(b"\0", p)
            ptype, _, xs, ys = struct.unpack_from("<iB3xii", cl, end + 1)
            chans.append((cl[p:end].decode("latin-1"), ptype, xs, ys))
            p = end + 17
        comp = attrs["compression"][0]
        x0, y0, x1, y1 = struct.unpack("<iiii", attrs["dataWindow"])
    except (KeyError, IndexError, ValueError, struct.error):
        fail("the OpenEXR header is damaged")
    if comp not in _EXR_LINES:
        fail(f"OpenEXR compression {_EXR_NAMES.get(comp, comp)} is not supported by the built-in reader")
    if any(c[2] != 1 or c[3] != 1 or c[1] not in _EXR_TYPES for c in chans):
        fail("subsampled or unknown OpenEXR channels")
    w, h = x1 - x0 + 1, y1 - y0 + 1
    if w <= 0 or h <= 0 or w * h > MAX_PIXELS:
        fail(f"OpenEXR data window {w}×{h} is not usable")
    lines = _EXR_LINES[comp]
    n_chunks = -(-h // lines)
    if len(data) < pos + 8 * n_chunks:
        raise CloudInverseError(f"photo {name} is truncated (OpenEXR offset table cut short)")
    offsets = np.frombuffer(data, "<u8", n_chunks, pos)
    row_bytes = sum(w * _EXR_TYPES[c[1]].itemsize for c in chans)
    planes = {c[0]: np.zeros((h, w), np.float32) for c in chans}
    for off in offsets:
        if off + 8 > len(data):
            raise CloudInverseError(f"photo {name} is truncated (OpenEXR chunk beyond the end of the file)")
        yc, size = struct.unpack_from("<ii", data, int(off))
        raw = data[int(off) + 8: int(off) + 8 + size]
        n_lines = min(lines, y1 + 1 - yc)
        if len(raw) < size:
            raise CloudInverseError(f"photo {name} is truncated (OpenEXR chunk cut short)")
        if comp in (2, 3) and size < n_lines * row_bytes:
            try:
                d = np.frombuffer(zlib.decompress(raw), np.uint8)
            except zlib.error:
                fail("an OpenEXR chunk does not decompress")
            # undo the byte predictor, then the even/odd byte split
            d = ((np.cumsum(d.astype(np.int64) - 128) + 128 * 1) % 256).astype(np.uint8) if d.size else d
            half = (d.size + 1) // 2
            raw_arr = np.empty(d.size, np.uint8)
            raw_arr[0::2], raw_arr[1::2] = d[:half], d[half:]
            raw = raw_arr.tobytes()
        if len(raw) < n_lines * row_bytes:
            fail("an OpenEXR chunk has the wrong size")
        p = 0
        for j in range(n_lines):
            y = yc - y0 + j
            for cname, ptype, _, _ in chans:     # channels are stored sorted by name
                dt = _EXR_TYPES[ptype]
                if 0 <= y < h:
                    planes[cname][y] = np.frombuffer(raw, dt, w, p).astype(np.float32)
                p += w * dt.itemsize
    names = {c[0].split(".")[-1].upper(): c[0] for c in chans}
    if all(k in names for k in "RGB"):
        out = [planes[names[k]] for k in "RGB"] + ([planes[names["A"]]] if "A" in names else [])
    elif "Y" in names:
        out = [planes[names["Y"]]] * 3 + ([planes[names["A"]]] if "A" in names else [])
    else:
        fail(f"OpenEXR channels {sorted(planes)} hold no R, G, B or Y")
    return np.dstack(out)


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
    if kind == "exr" and not _cv2_has_openexr():
        img = read_exr(data, name)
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
        if valid_full.all():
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
        raise CloudInverseError(f"photo {name} is entirely black; nothing to analyse")
    info.update({"name": name, "colour_space": space, "width": int(w0), "height": int(h0),
                 "work_width": int(work.shape[1]), "work_height": int(work.shape[0]),
                 "has_alpha": alpha is not None,
                 "transparent_fraction": 0.0 if valid_full is None else float(1 - valid_full.mean())})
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


def cloud_histogram(linear: np.ndarray, mask: np.ndarray, n_levels: int = 64) -> np.ndarray:
    """h_usr: per-channel histogram of the cloud pixels in display space, normalised.

    linear (H, W, 3) linear RGB; mask (H, W) bool cloud pixels; levels follow
    colour.display_levels (linear → sRGB, clamped, floor(v·n_L)), the same quantisation
    the synthetic side uses. Returns (3, n_levels) float64, each row summing to 1
    (zeros when there is no cloud pixel).
    """
    if n_levels < 2:
        raise CloudInverseError(f"n_levels must be at least 2, got {n_levels}")
    px = np.asarray(linear, dtype=np.float32)[np.asarray(mask, dtype=bool)]
    hist = np.zeros((3, n_levels), dtype=np.float64)
    if px.shape[0] == 0:
        return hist
    lev = display_levels(px, n_levels)
    for c in range(3):
        hist[c] = np.bincount(lev[:, c], minlength=n_levels)[:n_levels]
    return hist / px.shape[0]


# ---------------------------------------------------------------------------------------
# Analysis (paper §4.1): sky region → cloud mask → sky behind the clouds → c_in, h_usr

OVERCAST_SKY_FRACTION = 0.05   # below this share of clear sky in the region: overcast
# (shared photos: the overcast one has 1.8 %, the cloudy ones 22–63 %)
MIN_CLOUD_SHARE = 0.002        # fewer cloud pixels than this share of the region (and < 4): clear sky
CLIPPED = 0.999                # linear value treated as clipped (8-bit 255)


@dataclass
class PhotoAnalysis:
    """Everything the estimator needs from a photograph, at the working resolution.

    mask        (H, W) bool   cloud pixels (True = cloud)
    sky_mask    (H, W) bool   clear-sky pixels
    anchor      (H, W) bool   the clear-sky pixels the Laplace fill keeps (sky_mask at full
                              sky chroma, less its edge band and small islands); sky_linear
                              is the photo there
    region      (H, W) bool   the sky region (cloud | sky_mask == region)
    sky_linear  (H, W, 3) float32  L_sky: the photo at clear-sky pixels, the harmonic fill
                              (∇²L = 0) behind clouds and outside the region
    c_in        (3,) float64  colour of the light incident on the clouds, linear, max = 1
    cloud_fraction  float     share of the photo's pixels marked cloud
    histogram   (3, n_levels) float64  h_usr over cloud pixels, display space, rows sum to 1
    n_levels    int
    overcast    bool          no clear sky found: grey c_in and a uniform sky fallback
    photo       Photo         the decoded photograph (full-size display copy, working linear)
    region_info, classify_info, c_in_info, warnings, timings: for the report
    """
    mask: np.ndarray
    sky_mask: np.ndarray
    anchor: np.ndarray
    region: np.ndarray
    sky_linear: np.ndarray
    c_in: np.ndarray
    cloud_fraction: float
    histogram: np.ndarray
    n_levels: int
    overcast: bool
    photo: Photo
    region_info: dict = field(default_factory=dict)
    classify_info: dict = field(default_factory=dict)
    c_in_info: dict = field(default_factory=dict)
    fill_info: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def sky_for_frame(self, height: int, width: int) -> np.ndarray:
        """L_sky(q) for a render frame (height, width, 3) float32, linear: the sky image
        stretched over the whole frame, as the Blender world shows it through Window
        texture coordinates (row 0 at the top)."""
        if height < 1 or width < 1:
            raise CloudInverseError(f"frame size must be positive, got {width}×{height}")
        h, w = self.sky_linear.shape[:2]
        interp = cv2.INTER_AREA if (height < h and width < w) else cv2.INTER_LINEAR
        return cv2.resize(self.sky_linear, (int(width), int(height)), interpolation=interp).astype(np.float32)

    def mask_full(self) -> np.ndarray:
        """Cloud mask at the photo's own size (H0, W0) bool."""
        h0, w0 = self.photo.full_size
        if (h0, w0) == self.mask.shape:
            m = self.mask.copy()
        else:
            m = cv2.resize(self.mask.astype(np.uint8) * 255, (w0, h0), interpolation=cv2.INTER_LINEAR) > 127
        if self.photo.valid_full is not None:
            m &= self.photo.valid_full
        return m

    def sky_full_srgb8(self) -> np.ndarray:
        """The sky behind the clouds at the photo's own size (H0, W0, 3) uint8 sRGB: the
        photograph itself at the fill's anchor pixels (reliable clear sky), the upsampled
        fill everywhere else."""
        h0, w0 = self.photo.full_size
        # encode at working resolution, then upsample the 8-bit image: the fill is smooth,
        # and the sRGB curve on the full-size float image would cost more than the rest
        out = linear_to_srgb8(self.sky_linear)
        if (h0, w0) != out.shape[:2]:
            out = cv2.resize(out, (w0, h0), interpolation=cv2.INTER_LINEAR)
        if not self.overcast:
            sky = self.anchor.copy() if (h0, w0) == self.anchor.shape else cv2.resize(
                self.anchor.astype(np.uint8), (w0, h0), interpolation=cv2.INTER_NEAREST) > 0
            if self.photo.valid_full is not None:
                sky &= self.photo.valid_full
            np.copyto(out, self.photo.full_srgb, where=sky[..., None])
        return out

    def report(self) -> dict:
        """JSON-ready summary (the analysis.json of SPEC §7)."""
        info = self.photo.info
        return {
            "photo": {k: info.get(k) for k in ("path", "name", "format", "dtype", "channels", "colour_space",
                                               "width", "height", "work_width", "work_height", "has_alpha")},
            "c_in": [round(float(v), 6) for v in self.c_in],
            "cloud_fraction": round(float(self.cloud_fraction), 6),
            "cloud_fraction_of_region": round(float(self.mask.sum() / max(1, self.region.sum())), 6),
            "overcast": bool(self.overcast),
            "n_levels": int(self.n_levels),
            "sky_region": self.region_info,
            "classification": self.classify_info,
            "c_in_estimate": self.c_in_info,
            "sky_fill": self.fill_info,
            "warnings": list(self.warnings),
            "timings": {k: round(float(v), 4) for k, v in self.timings.items()},
        }


def _reliable_sky(sky: np.ndarray) -> np.ndarray:
    """The clear-sky pixels the Laplace fill is anchored to (H, W) bool: the (clear) sky less
    a 2-pixel band at its edge (mixed cloud/sky pixels there would pin the fill to cloud
    colours) and less islands smaller than 0.05 % of the frame (thin cloud that passed
    the chroma test). Falls back to the whole sky mask when nothing would remain."""
    er = cv2.erode(sky.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(er, connectivity=4)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= max(4, 0.0005 * sky.size)
    out = keep[lab]
    return out if out.any() else sky


def estimate_c_in(linear: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, dict]:
    """c_in (paper §4.1): cloud pixels to grey, Otsu's threshold, mean colour of the
    brighter class (linear RGB), normalised so the largest channel is 1.

    Grey is the display-encoded Rec.709 luminance (what the photograph shows); pixels
    with a clipped channel are left out of the mean when enough others remain, since
    clipping pulls the colour towards white.
    """
    from .cloud_mask import otsu_threshold
    from ..colour import luminance

    px = np.asarray(linear, np.float32)[mask]
    grey = linear_to_srgb(luminance(px))
    thr = otsu_threshold(grey, bins=256)
    bright = px[grey > thr]
    if bright.shape[0] == 0:
        bright = px
    clipped = (bright >= CLIPPED).any(axis=1)
    used = bright[~clipped] if (~clipped).sum() >= 50 else bright
    mean = used.mean(axis=0).astype(np.float64)
    if mean.max() <= 0:
        return np.ones(3), {"otsu_threshold": thr, "note": "black clouds; grey used"}
    info = {"otsu_threshold_display": round(float(thr), 4), "bright_pixels": int(bright.shape[0]),
            "clipped_excluded": int(clipped.sum()) if used is not bright else 0,
            "bright_mean_linear": [round(float(v), 6) for v in mean]}
    return mean / mean.max(), info


def analyze_photo(photo, region: "RegionSpec | None" = None, n_levels: int = 64,
                  cloud_mask: np.ndarray | None = None, max_side: int = WORK_MAX_SIDE,
                  fill_tol: float = 1e-3, fill_max_side: int = 512) -> PhotoAnalysis:
    """Photograph analysis (paper §4.1, SPEC §3).

    photo       a path, a Photo, or an (H, W[, C]) array (see photo_from_array)
    region      RegionSpec: the user's crop / horizon / region mask; None = automatic
    n_levels    histogram levels n_L
    cloud_mask  a user-corrected cloud mask (any size; > half scale = cloud), e.g. the
                analysis' own mask.png after painting: replaces the classifier (the
                region still bounds where clear sky is looked for)
    fill_tol, fill_max_side  Laplace fill: relative residual, and the largest pyramid
                level solved (finer levels are upsampled; clear-sky pixels stay exact)
    Raises CloudInverseError for unreadable input and for a photo without clouds.
    """
    import time

    from .cloud_mask import classify_with_clear
    from .poisson import laplace_fill
    from .sky_region import RegionSpec, find_sky_region

    t0 = time.perf_counter()
    timings: dict = {}
    if isinstance(photo, Photo):
        ph = photo
    elif isinstance(photo, np.ndarray):
        ph = photo_from_array(photo, max_side=max_side)
    else:
        ph = load_photo(photo, max_side=max_side)
    timings["load_s"] = time.perf_counter() - t0
    lin = ph.linear
    h, w = lin.shape[:2]
    warnings: list[str] = []
    if min(ph.full_size) < 64:
        warnings.append(f"the photo is only {ph.full_size[1]}×{ph.full_size[0]} pixels: the histogram has few samples")

    t = time.perf_counter()
    sr = find_sky_region(lin, ph.full_size, region or RegionSpec(), valid=ph.valid)
    timings["sky_region_s"] = time.perf_counter() - t

    t = time.perf_counter()
    if cloud_mask is not None:
        m = np.asarray(cloud_mask)
        if m.ndim == 3:
            m = m[..., :3].mean(axis=2) if m.shape[2] >= 3 else m[..., 0]
        full = 255.0 if m.dtype == np.uint8 else 65535.0 if m.dtype == np.uint16 else 1.0
        m = cv2.resize(m.astype(np.float32) / full, (w, h), interpolation=cv2.INTER_AREA) > 0.5
        cloud = m & ph.valid
        sky = sr.region & ~cloud
        clear = sky
        region_mask = sr.region | cloud
        cls_info = {"source": "user cloud mask"}
    else:
        cloud, sky, clear, cls_info = classify_with_clear(lin, sr.region)
        region_mask = sr.region
        cls_info["source"] = "chroma classifier"
    timings["classify_s"] = time.perf_counter() - t

    n_region = int(region_mask.sum())
    overcast = cloud_mask is None and sky.sum() < OVERCAST_SKY_FRACTION * n_region
    if overcast:
        cloud = region_mask.copy()
        sky = np.zeros_like(cloud)
        warnings.append(f"overcast: less than {OVERCAST_SKY_FRACTION:.0%} of the sky region is clear sky, so the "
                        "whole region is taken as cloud, c_in is grey (1, 1, 1) and the sky behind the clouds "
                        "is a uniform fallback (the median colour of the sky region)")
    n_cloud = int(cloud.sum())
    if n_cloud < max(4, MIN_CLOUD_SHARE * n_region):
        raise CloudInverseError(
            f"no clouds found in the photo's sky region ({n_cloud} cloud pixels of {n_region}): a clear sky "
            "cannot be analysed; pick a photo with clouds, or paint a cloud mask")

    t = time.perf_counter()
    if overcast or not clear.any():
        if not overcast:
            warnings.append("no clear sky is left outside the painted cloud mask: the sky behind the clouds is a "
                            "uniform fallback (the median colour of the sky region)")
        anchor = np.zeros_like(sky)
        fallback = np.median(lin[region_mask], axis=0).astype(np.float32)
        sky_lin = np.broadcast_to(fallback, lin.shape).copy()
        fill_info = {"method": "uniform fallback (no clear sky)", "colour_linear": [round(float(v), 6) for v in fallback]}
    else:
        anchor = _reliable_sky(clear)
        sky_lin, finfo = laplace_fill(lin, ~anchor, tol=fill_tol, max_side=fill_max_side)
        fill_info = {"method": "Laplace fill, Jacobi-PCG coarse to fine", "boundary_pixels": int(anchor.sum()),
                     **finfo}
    timings["sky_fill_s"] = time.perf_counter() - t

    t = time.perf_counter()
    if overcast:
        c_in, c_info = np.ones(3), {"note": "overcast: grey by construction (paper §4.1)"}
    else:
        c_in, c_info = estimate_c_in(lin, cloud)
    hist = cloud_histogram(lin, cloud, n_levels)
    timings["c_in_histogram_s"] = time.perf_counter() - t

    cloud_fraction = float(cloud.mean())
    if ph.info.get("transparent_fraction", 0.0) > 0:
        warnings.append(f"{ph.info['transparent_fraction']:.0%} of the photo is transparent and was ignored")
    if not overcast and cloud_fraction > 0.95:
        warnings.append("almost the whole photo is marked cloud: check the mask")
    timings["total_s"] = time.perf_counter() - t0
    return PhotoAnalysis(mask=cloud, sky_mask=sky, anchor=anchor, region=region_mask, sky_linear=sky_lin.astype(np.float32),
                         c_in=np.asarray(c_in, np.float64), cloud_fraction=cloud_fraction, histogram=hist,
                         n_levels=int(n_levels), overcast=bool(overcast), photo=ph, region_info=sr.info,
                         classify_info=cls_info, c_in_info=c_info, fill_info=fill_info, warnings=warnings,
                         timings=timings)
