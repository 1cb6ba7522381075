"""Blender image datablocks ↔ the photo analysis arrays (bpy module)."""
import numpy as np
import pytest

from conftest import shared_file

pytestmark = pytest.mark.blender


@pytest.fixture
def bpy_scene():
    from bpy_helpers import fresh_scene
    return fresh_scene()


def test_mask_and_sky_round_trip(bpy_scene):
    from cloud_inverse.blender import images

    rng = np.random.default_rng(0)
    mask = rng.random((30, 50)) > 0.6
    mask[0, :] = True                        # row 0 (the top) must stay at the top
    img = images.mask_to_image(mask)
    assert tuple(img.size) == (50, 30) and img.colorspace_settings.name == "Non-Color" and img.packed_file
    assert np.array_equal(images.image_to_mask(img), mask)

    sky = rng.random((30, 50, 3)).astype(np.float32) * 2
    simg = images.sky_to_image(sky)
    assert simg.is_float
    rgb, alpha, note = images.image_to_linear(simg)
    assert alpha is None and note.startswith("linear")
    assert np.allclose(rgb, sky, atol=1e-6)


def test_byte_png_matches_the_core_loader(bpy_scene):
    import bpy

    from cloud_inverse.blender import images
    from cloud_inverse.core.photo import load_photo

    path = shared_file("photos/polyhaven_rhodes_memorial_negz_cumulus.png")
    img = bpy.data.images.load(str(path))
    photo = images.image_to_photo(img)
    core = load_photo(path)
    assert photo.full_size == core.full_size
    assert np.abs(photo.linear - core.linear).max() < 2e-3        # both decode sRGB 8-bit
    assert photo.info["colour_space"].startswith("sRGB")


def test_exr_is_read_through_blender(bpy_scene, tmp_path):
    import bpy

    from cloud_inverse.blender import images

    rng = np.random.default_rng(1)
    data = (rng.random((24, 40, 3)) * 4).astype(np.float32)
    src = images.sky_to_image(data, "exr source")
    path = tmp_path / "photo.exr"
    src.filepath_raw = str(path)
    src.file_format = "OPEN_EXR"
    src.save()
    img = bpy.data.images.load(str(path))
    rgb, alpha, note = images.image_to_linear(img)
    assert note.startswith("linear")
    assert np.allclose(rgb, data, rtol=2e-3, atol=1e-4)          # half float at worst
    # the core's loader reads Blender's EXR too (its own reader when OpenCV has no OpenEXR)
    from cloud_inverse.core.errors import CloudInverseError
    from cloud_inverse.core.photo import load_photo
    try:
        core = load_photo(path)
    except CloudInverseError as e:   # a codec the built-in reader lacks: said in one line
        assert "Blender" in str(e) and "\n" not in str(e)
    else:
        assert np.allclose(core.linear, rgb, rtol=1e-6, atol=1e-7)
    # Blender's default EXR codec (ZIP), half and full float, read by the core exactly
    settings = bpy_scene.render.image_settings
    settings.file_format = "OPEN_EXR"
    settings.exr_codec = "ZIP"
    for depth, tol in (("16", 2e-3), ("32", 0.0)):
        settings.color_depth = depth
        zpath = tmp_path / f"zip{depth}.exr"
        src.save_render(str(zpath), scene=bpy_scene)
        core = load_photo(zpath)
        assert np.allclose(core.linear, data, rtol=tol, atol=1e-7 if tol == 0 else 1e-4)


def test_analysis_results_become_editable_images(bpy_scene):
    from cloud_inverse.blender import images
    from cloud_inverse.core.photo import analyze_photo
    from sky_photos import sky_photo

    src = sky_photo(120, 160).astype(np.float32) / 255.0
    from cloud_inverse.core.colour import srgb_to_linear

    simg = images.sky_to_image(srgb_to_linear(src), "synthetic photo")
    a = analyze_photo(images.image_to_photo(simg))
    mask_img, sky_img = images.analysis_to_images(a)
    assert tuple(mask_img.size) == (160, 120) and tuple(sky_img.size) == (160, 120)
    painted = images.image_to_mask(mask_img)
    assert np.array_equal(painted, a.mask_full())
    # the user erases some clouds and feeds the mask back
    painted[:, :80] = False
    images.mask_to_image(painted, mask_img.name)
    b = analyze_photo(images.image_to_photo(simg), cloud_mask=images.image_to_mask(mask_img))
    assert not b.mask[:, :80].any() and b.mask[:, 80:].any()
