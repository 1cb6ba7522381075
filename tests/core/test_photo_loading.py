"""Loading any photograph a user may bring, and refusing what cannot be used, clearly."""
import os
import struct

import numpy as np
import pytest

from cloud_inverse.core import photo as ph   # before cv2: it sets OpenCV's environment
from cloud_inverse.core.colour import srgb_to_linear
from cloud_inverse.core.errors import CloudInverseError
from sky_photos import sky_photo

import cv2  # noqa: E402


def _write(path, rgb, params=()):
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGBA2BGRA if rgb.shape[-1] == 4 else cv2.COLOR_RGB2BGR) \
        if rgb.ndim == 3 else rgb
    assert cv2.imwrite(str(path), bgr, list(params))
    return path


def test_8bit_jpeg_is_linearised_with_the_srgb_curve(tmp_path):
    img = sky_photo()
    p = _write(tmp_path / "a.png", img)
    photo = ph.load_photo(p)
    assert photo.full_size == (240, 320) and photo.work_size == (240, 320)
    assert np.allclose(photo.linear, srgb_to_linear(img / 255.0), atol=1e-6)
    assert photo.info["colour_space"].startswith("sRGB (8-bit")
    assert np.array_equal(photo.full_srgb, img)


def test_16bit_png(tmp_path):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 65536, (40, 50, 3), dtype=np.uint16)
    photo = ph.load_photo(_write(tmp_path / "a16.png", img))
    assert photo.info["dtype"] == "uint16"
    assert np.allclose(photo.linear, srgb_to_linear(img / 65535.0), atol=1e-5)
    assert photo.full_srgb.dtype == np.uint8 and np.array_equal(photo.full_srgb, (img >> 8).astype(np.uint8))


def _minimal_exr(img: np.ndarray, compression: int = 0, half: bool = False) -> bytes:
    """A valid scanline OpenEXR file (channels B, G, R) built by hand, uncompressed (0)
    or ZIP (3, 16 lines per chunk), FLOAT or HALF, so the test needs no EXR writer."""
    import zlib

    h, w, _ = img.shape
    ptype, dt = (1, "<f2") if half else (2, "<f4")

    def attr(name, typ, data):
        return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(data)) + data

    chl = b"".join(c.encode() + b"\0" + struct.pack("<iB3xii", ptype, 0, 1, 1) for c in "BGR") + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = b"v/1\x01" + struct.pack("<i", 2)
    header += attr("channels", "chlist", chl) + attr("compression", "compression", bytes([compression]))
    header += attr("dataWindow", "box2i", box) + attr("displayWindow", "box2i", box)
    header += attr("lineOrder", "lineOrder", b"\0") + attr("pixelAspectRatio", "float", struct.pack("<f", 1))
    header += attr("screenWindowCenter", "v2f", struct.pack("<ff", 0, 0))
    header += attr("screenWindowWidth", "float", struct.pack("<f", 1)) + b"\0"
    lines = 16 if compression == 3 else 1
    chunks = []
    for y0 in range(0, h, lines):
        raw = b"".join(img[y, :, c].astype(dt).tobytes() for y in range(y0, min(h, y0 + lines)) for c in (2, 1, 0))
        if compression == 3:
            b_ = np.frombuffer(raw, np.uint8)
            t = np.concatenate([b_[0::2], b_[1::2]]).astype(np.int64)
            d = t.copy()
            d[1:] = (t[1:] - t[:-1] + 128) % 256
            packed = zlib.compress(d.astype(np.uint8).tobytes())
            raw = packed if len(packed) < len(raw) else raw    # the format's rule
        chunks.append(struct.pack("<ii", y0, len(raw)) + raw)
    start = len(header) + 8 * len(chunks)
    table, off = b"", start
    for c in chunks:
        table += struct.pack("<Q", off)
        off += len(c)
    return header + table + b"".join(chunks)


@pytest.mark.parametrize("compression,half", [(0, False), (3, True), (3, False)])
def test_float_exr_is_read_as_linear(tmp_path, compression, half):
    y, x = np.mgrid[0:37, 0:48] / 48.0
    img = np.stack([3 * x, 0.5 + y, 0.2 + x * y], -1).astype(np.float32)   # HDR values above 1 allowed
    path = tmp_path / "a.exr"
    data = _minimal_exr(img, compression, half)
    if compression:
        assert len(data) < 37 * 48 * 3 * (2 if half else 4)    # really compressed
    path.write_bytes(data)
    photo = ph.load_photo(path)
    assert photo.info["format"] == "exr" and photo.info["colour_space"].startswith("linear")
    want = img.astype(np.float16).astype(np.float32) if half else img
    assert np.allclose(photo.linear, want, rtol=1e-6, atol=1e-7)


def test_unsupported_or_cut_exr_is_refused_in_one_line(tmp_path):
    img = np.ones((20, 24, 3), np.float32)
    data = bytearray(_minimal_exr(img, 0))
    i = data.index(b"compression\0compression\0") + len(b"compression\0compression\0") + 4
    data[i] = 4                                                 # claim PIZ
    (tmp_path / "piz.exr").write_bytes(bytes(data))
    with pytest.raises(CloudInverseError, match="PIZ is not supported.*Blender"):
        ph.load_photo(tmp_path / "piz.exr")
    full = _minimal_exr(img, 3)
    (tmp_path / "cut.exr").write_bytes(full[: len(full) - 40])
    with pytest.raises(CloudInverseError, match="truncated|wrong size|decompress"):
        ph.load_photo(tmp_path / "cut.exr")


def test_radiance_hdr(tmp_path):
    img = (np.random.default_rng(3).random((30, 40, 3)) * 2 + 0.05).astype(np.float32)
    path = tmp_path / "a.hdr"
    assert cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    photo = ph.load_photo(path)
    assert photo.info["format"] == "hdr" and photo.info["colour_space"].startswith("linear")
    # RGBE shares one exponent per pixel: ~1% of the pixel's largest channel
    assert np.all(np.abs(photo.linear - img) <= 0.01 * img.max(axis=2, keepdims=True) + 1e-3)


def test_greyscale_jpeg_becomes_rgb(tmp_path):
    grey = cv2.cvtColor(sky_photo(), cv2.COLOR_RGB2GRAY)
    photo = ph.load_photo(_write(tmp_path / "g.jpg", grey, (cv2.IMWRITE_JPEG_QUALITY, 95)))
    assert photo.linear.shape == (240, 320, 3)
    assert np.array_equal(photo.linear[..., 0], photo.linear[..., 1])
    assert np.array_equal(photo.linear[..., 1], photo.linear[..., 2])


def test_rgba_png_alpha_is_a_validity_mask(tmp_path):
    img = sky_photo()
    rgba = np.dstack([img, np.full(img.shape[:2], 255, np.uint8)])
    rgba[:, :80, 3] = 0                       # left quarter transparent
    photo = ph.load_photo(_write(tmp_path / "a.png", rgba))
    assert photo.info["has_alpha"] and photo.valid_full is not None
    assert not photo.valid[:, :80].any() and photo.valid[:, 80:].all()
    assert abs(photo.info["transparent_fraction"] - 0.25) < 1e-9
    # colours are not premultiplied / composited
    assert np.allclose(photo.linear[:, :80], srgb_to_linear(img[:, :80] / 255.0), atol=1e-6)


def test_fully_transparent_is_refused(tmp_path):
    rgba = np.zeros((32, 32, 4), np.uint8)
    with pytest.raises(CloudInverseError, match="transparent"):
        ph.load_photo(_write(tmp_path / "t.png", rgba))


def _exif_jpeg(jpeg: bytes, orientation: int) -> bytes:
    """Insert an APP1 Exif segment holding only the Orientation tag (0x0112)."""
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
    tiff += struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return jpeg[:2] + app1 + jpeg[2:]


def test_exif_orientation_is_applied(tmp_path):
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, :] = (40, 80, 200)
    img[:10, :20] = 255                       # white corner at the top left
    ok, enc = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    path = tmp_path / "rot.jpg"
    path.write_bytes(_exif_jpeg(enc.tobytes(), 6))    # 6 = rotate 90° clockwise to display
    photo = ph.load_photo(path)
    assert photo.full_size == (60, 40)
    # after a clockwise quarter turn the top-left corner is at the top right
    assert photo.full_srgb[:8, -8:].min() > 200 and photo.full_srgb[-8:, :8, 0].max() < 100


def test_unreadable_empty_missing_and_folder(tmp_path):
    bad = tmp_path / "noise.jpg"
    bad.write_bytes(os.urandom(5000))
    with pytest.raises(CloudInverseError, match="not a readable image"):
        ph.load_photo(bad)
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(CloudInverseError, match="empty"):
        ph.load_photo(empty)
    with pytest.raises(CloudInverseError, match="not found"):
        ph.load_photo(tmp_path / "missing.jpg")
    with pytest.raises(CloudInverseError, match="folder"):
        ph.load_photo(tmp_path)


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_truncated_file_is_refused(tmp_path, ext):
    ok, enc = cv2.imencode(ext, cv2.cvtColor(sky_photo(), cv2.COLOR_RGB2BGR))
    data = enc.tobytes()
    path = tmp_path / f"cut{ext}"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CloudInverseError, match="truncated|not a readable"):
        ph.load_photo(path)


def test_tiny_photo_is_refused_below_the_minimum(tmp_path):
    with pytest.raises(CloudInverseError, match="at least 16 pixels"):
        ph.load_photo(_write(tmp_path / "tiny.png", sky_photo(8, 8)))


def test_black_photo_is_refused():
    with pytest.raises(CloudInverseError, match="black"):
        ph.photo_from_array(np.zeros((32, 32, 3), np.uint8))


def test_bad_array_shape_is_refused():
    with pytest.raises(CloudInverseError, match="unsupported shape"):
        ph.photo_from_array(np.zeros((32, 32, 5), np.uint8))


def test_large_photo_is_averaged_in_linear_light(tmp_path):
    # 8000×6000: block means in linear light (no full-size float copy), working side 1024
    big = np.empty((6000, 8000, 3), np.uint8)
    big[:, :] = (60, 110, 210)
    big[:, ::2] = (200, 200, 200)             # fine stripes: their mean must be taken in linear
    photo = ph.photo_from_array(big)
    assert photo.full_size == (6000, 8000) and photo.work_size == (768, 1024)
    want = 0.5 * (srgb_to_linear(np.array([60, 110, 210]) / 255) + srgb_to_linear(np.array([200, 200, 200]) / 255))
    assert np.allclose(photo.linear.mean(axis=(0, 1)), want, atol=3e-3)   # edge blocks are partial
    # averaging the sRGB codes instead would be far off
    wrong = srgb_to_linear(np.array([130, 155, 205]) / 255)
    assert np.abs(photo.linear.mean(axis=(0, 1)) - wrong).max() > 0.02


def test_histogram_levels_follow_display_levels():
    lin = srgb_to_linear(np.array([[[0.0, 0.5, 1.0], [0.26, 0.74, 0.999]]], np.float32))
    mask = np.array([[True, True]])
    h = ph.cloud_histogram(lin, mask, n_levels=4)
    assert h.shape == (3, 4) and np.allclose(h.sum(axis=1), 1.0)
    # R: display 0 → level 0, 0.26 → 1; G: 0.5 → 2, 0.74 → 2; B: 1.0 → 3 (clipped), 0.999 → 3
    assert np.allclose(h[0], [0.5, 0.5, 0, 0]) and np.allclose(h[1], [0, 0, 1, 0]) and np.allclose(h[2], [0, 0, 0, 1])
    assert np.array_equal(ph.cloud_histogram(lin, ~mask, 8), np.zeros((3, 8)))


def test_16bit_tiff_and_lossless_webp(tmp_path):
    rng = np.random.default_rng(5)
    img16 = rng.integers(0, 65536, (30, 40, 3), dtype=np.uint16)
    p = _write(tmp_path / "a.tif", img16)
    photo = ph.load_photo(p)
    assert photo.info["format"] == "tiff" and photo.info["dtype"] == "uint16"
    assert np.allclose(photo.linear, srgb_to_linear(img16 / 65535.0), atol=1e-5)
    img8 = sky_photo(40, 50)
    w = _write(tmp_path / "a.webp", img8, (cv2.IMWRITE_WEBP_QUALITY, 101))   # > 100: lossless
    photo = ph.load_photo(w)
    assert photo.info["format"] == "webp" and np.array_equal(photo.full_srgb, img8)
