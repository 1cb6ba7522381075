"""A scanline OpenEXR reader, for OpenCV builds without OpenEXR (the pip wheels).

Reads single-part scanline files, uncompressed or zlib-compressed (ZIPS: one scanline
per chunk, ZIP: 16; Blender's default codec), with HALF, FLOAT or UINT channels; refuses
the rest in one line (see ``read_exr``).
"""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

from ..errors import CloudInverseError


def cv2_has_openexr() -> bool:
    """Whether this OpenCV build decodes OpenEXR itself (from its build information)."""
    info = cv2.getBuildInformation()
    i = info.find("OpenEXR:")
    return i >= 0 and not info[i + 8: i + 40].strip().upper().startswith("NO")


_EXR_LINES = {0: 1, 2: 1, 3: 16}           # compression code → scanlines per chunk (the readable codecs)
_EXR_NAMES = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44", 7: "B44A",
              8: "DWAA", 9: "DWAB"}
_EXR_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}


def read_exr(data: bytes, name: str = "photo", max_pixels: int | None = None) -> np.ndarray:
    """OpenEXR bytes → (H, W, 3 or 4) float32 RGB(A), row 0 at the top.

    Greyscale (a Y channel) becomes R = G = B. Refuses, with a one-line
    CloudInverseError, what it does not read (tiled, multi-part, deep, subsampled
    channels, the RLE/PIZ/PXR24/B44/DWA codecs: Blender reads those, so the add-on path
    still works), damaged or truncated files, and data windows of more than
    ``max_pixels`` pixels (None: no limit).
    """
    def fail(why):
        raise CloudInverseError(f"photo {name}: {why}; re-save it as scanline EXR with ZIP or no compression, "
                                "or load it in the Blender add-on (Blender reads every EXR)")

    if len(data) < 8 or data[:4] != b"v/1\x01":
        fail("not an OpenEXR file")
    flags = struct.unpack_from("<I", data, 4)[0]
    if flags & 0x1A00:                 # version-field bits 9 tiled, 11 deep, 12 multi-part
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
    if w <= 0 or h <= 0 or (max_pixels is not None and w * h > max_pixels):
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
            d = ((np.cumsum(d.astype(np.int64) - 128) + 128) % 256).astype(np.uint8) if d.size else d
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

