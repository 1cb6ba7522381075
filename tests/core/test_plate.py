"""The clean plate and ground matte (core/photo/plate.py, paper Fig. 14) and the one
rule for a photo whose aspect differs from the camera's: no Blender needed."""
from __future__ import annotations

import numpy as np
import pytest

from cloud_inverse.core.colour import linear_to_srgb8
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.photo import RegionSpec, analyze_photo
from cloud_inverse.core.photo import plate
from composite_photo import ground_photo


@pytest.fixture(scope="module")
def analysed():
    photo, region = ground_photo(96, 128)
    return photo, region, analyze_photo(photo, region=RegionSpec(mask=region))


def test_plate_is_the_photo_outside_the_cloud_and_the_fill_inside(analysed):
    photo, region, an = analysed
    p = plate.clean_plate(an)
    rep = plate.replaced(an)
    assert p.shape == photo.shape and p.dtype == np.float32
    p8 = linear_to_srgb8(p).astype(int)
    assert np.abs(p8 - photo)[~rep].max() == 0          # the photograph's own pixels, ground included
    assert not (rep & ~region).any()                      # the ground is never replaced
    # the photo's cloud is white; the plate there is the filled blue sky, like its surroundings
    yy, xx = np.mgrid[0:96, 0:128]
    disc = np.hypot(yy - 24, xx - 32) < 0.05 * 128           # the opaque core (alpha ≥ 0.6)
    assert rep[disc].all()
    assert p8[disc, 2].mean() - p8[disc, 0].mean() > 60 and photo[disc, 0].mean() > 200
    sky_near = region & ~rep & ((np.abs(yy - 24) < 3))
    fill, sky, cloud = p8[disc].mean(0), photo[sky_near].mean(0), photo[disc].mean(0)
    # nearer the sky than the cloud (the soft halo the mask leaves out pales the fill a little)
    assert np.abs(fill - sky).max() < 0.5 * np.abs(fill - cloud).max()


def test_ground_matte_is_the_complement_of_the_sky_region(analysed):
    photo, region, an = analysed
    m = plate.ground_matte(an)
    assert m.shape == region.shape and m.dtype == np.float32
    assert np.array_equal(m == 1.0, ~region) and np.array_equal(m == 0.0, region)


def test_sizes(analysed):
    photo, region, an = analysed
    work = an.mask.shape
    assert plate.plate_size(an, None) == (96, 128)
    assert plate.plate_size(an, (128, 96)) == (96, 128)      # the photo's own size
    assert plate.plate_size(an, (64, 48)) == (48, 64)        # smaller: stored at the render's size
    assert plate.plate_size(an, (256, 192)) == (96, 128)     # larger: the photo's, the compositor enlarges it
    assert plate.plate_size(an, (work[1], work[0])) == work
    small = plate.clean_plate(an, (48, 64))
    assert small.shape == (48, 64, 3)
    # area average of the full plate: the ground's mean colour is kept
    g_full = plate.clean_plate(an)[~region].mean(0)
    g_small = small[plate.ground_matte(an, (48, 64)) >= 0.999].mean(0)
    assert np.abs(g_full - g_small).max() < 0.01
    m = plate.ground_matte(an, (192, 256))
    assert ((m > 0) & (m < 1)).any()                         # a soft edge where enlarged
    with pytest.raises(CloudInverseError, match="positive"):
        plate.clean_plate(an, (0, 10))


def test_working_size_plate_is_the_analysis_own_pixels():
    photo, region = ground_photo(192, 256)
    an = analyze_photo(photo, region=RegionSpec(mask=region), max_side=128)
    work = an.mask.shape
    assert work == (96, 128)
    p = plate.clean_plate(an, work)
    rep = plate.replaced(an, work)
    assert np.array_equal(p[~rep], an.photo.linear[~rep]) and np.array_equal(p[rep], an.sky_linear[rep])


def test_large_photo_plate_is_capped(monkeypatch, analysed):
    photo, region, an = analysed
    monkeypatch.setattr(plate, "MAX_PLATE_SIDE", 64)
    assert plate.plate_size(an) == (48, 64) and plate.clean_plate(an).shape == (48, 64, 3)


def test_aspect_rule():
    assert plate.aspect_note((480, 640), (320, 240)) is None
    assert plate.aspect_note((480, 640), (322, 240)) is None            # 0.6 %: within 1 %
    note = plate.aspect_note((2048, 2048), (320, 240))
    assert "2048:2048" in note and "stretched" in note and "320×320" in note and note.count("\n") == 0
    assert plate.aspect_note((480, 640), (320, 480), pixel_aspect=2.0) is None   # anamorphic pixels


def test_no_sky_region_is_a_one_line_error(analysed):
    photo, region, _ = analysed
    with pytest.raises(CloudInverseError, match="sky region is empty") as e:
        analyze_photo(photo, region=RegionSpec(horizon=0))
    assert "\n" not in str(e.value)
    an = analyze_photo(photo, region=RegionSpec(mask=region))
    an.region = np.zeros_like(an.region)                   # a hand-made analysis with none
    with pytest.raises(CloudInverseError, match="no sky region"):
        plate.clean_plate(an)


def test_an_overcast_photo_is_its_own_plate():
    # a textured grey deck over a dark ground: no clear sky to fill from, so the plate
    # keeps the deck (a flat median would erase it) and our cloud goes in front of it
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(170, 6, (120, 160, 3)), 0, 255).astype(np.uint8)
    img[90:] = np.clip(rng.normal(70, 30, (30, 160, 3)), 0, 255).astype(np.uint8)
    an = analyze_photo(img)
    assert an.overcast
    assert not plate.replaced(an).any()
    assert np.abs(linear_to_srgb8(plate.clean_plate(an)).astype(int) - img).max() == 0
