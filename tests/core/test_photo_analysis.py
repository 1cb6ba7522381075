"""Photograph analysis end to end: on every shared photograph, and on the hard inputs."""
import numpy as np
import pytest

from cloud_inverse.core.colour import srgb_to_linear
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.photo import RegionSpec, analyze_photo, estimate_c_in
from cloud_inverse.core.photo.sky_region import border_dp

from conftest import shared_file
from sky_photos import sky_photo

# Per photograph, from looking at each one: the row (fraction of the height) below which
# everything is ground, sea or buildings, and a plausible range for the cloud fraction.
# commons_cumulus shows sky down to the bottom edge (no ground at all).
PHOTOS = {
    "commons_cumulonimbus_malpensa_ximonic.jpg": (0.90, (0.20, 0.50)),
    "commons_cumulus_clouds_in_the_sky_cc0.jpg": (None, (0.35, 0.80)),
    "commons_sunnystormcloud_versageek_sunset.jpg": (0.90, (0.20, 0.65)),
    "humus_heroessquare_posx_overcast.jpg": (0.52, (0.30, 0.60)),
    "humus_maskonaive_negx_cumulus.jpg": (0.55, (0.10, 0.35)),
    "humus_nissibeach2_negx_cumulus.jpg": (0.50, (0.20, 0.50)),
    "humus_nissibeach2_negz_cumulus.jpg": (0.50, (0.15, 0.45)),
    "humus_ryfjallet_posx_cumulus.jpg": (0.70, (0.12, 0.40)),
    "polyhaven_rhodes_memorial_negz_cumulus.png": (0.65, (0.10, 0.35)),
    # the sky model finds the pink and orange streaks and the grey band (11 %) and calls
    # the yellow glow over the horizon sky (test_fiery_sunset_streaks_are_cloud_and_its_glow_sky)
    "polyhaven_the_sky_is_on_fire_negx_sunset.png": (0.55, (0.08, 0.50)),
}
SUNSETS = ("commons_sunnystormcloud_versageek_sunset.jpg", "polyhaven_the_sky_is_on_fire_negx_sunset.png")

_cache = {}


def _analysis(name):
    if name not in _cache:
        _cache[name] = analyze_photo(shared_file(f"photos/{name}"))
    return _cache[name]


@pytest.mark.parametrize("name", sorted(PHOTOS))
def test_shared_photo_ground_is_not_cloud_and_fraction_is_plausible(name):
    a = _analysis(name)
    ground_row, (lo, hi) = PHOTOS[name]
    h = a.mask.shape[0]
    bottom = a.mask[int(0.9 * h):].mean()
    if ground_row is None:
        # no ground: the sky region must reach the bottom edge; the hazy sky there is
        # mostly not cloud (a few cloud bases reach into the bottom tenth)
        assert a.region[-1].mean() > 0.9
        assert bottom < 0.10, bottom
    else:
        assert bottom == 0.0, f"{bottom:.4f} of the bottom tenth marked cloud"
        below = a.mask[int(ground_row * h):].mean()
        assert below < 0.005, f"{below:.4f} of the rows below {ground_row} (ground) marked cloud"
    assert lo <= a.cloud_fraction <= hi, a.cloud_fraction
    assert a.histogram.shape == (3, 64) and np.allclose(a.histogram.sum(axis=1), 1.0)
    assert a.sky_linear.shape == a.photo.linear.shape and np.isfinite(a.sky_linear).all()
    assert a.c_in.shape == (3,) and abs(a.c_in.max() - 1.0) < 1e-9 and a.c_in.min() > 0.2
    full = a.mask_full()
    assert full.shape == a.photo.full_size


@pytest.mark.parametrize("name", sorted(PHOTOS))
def test_shared_photo_overcast_and_colour_of_light(name):
    a = _analysis(name)
    if "overcast" in name:
        assert a.overcast and np.allclose(a.c_in, 1.0)
        assert any("overcast" in w for w in a.warnings)
        assert np.allclose(a.sky_linear, a.sky_linear[0, 0])          # the uniform fallback
    else:
        assert not a.overcast and not any("overcast" in w for w in a.warnings)
        # the sky fill keeps clear sky exactly and is smooth behind the clouds
        assert np.array_equal(a.sky_linear[a.anchor], a.photo.linear[a.anchor])
    if name in SUNSETS:
        assert a.c_in[0] > a.c_in[1] > a.c_in[2], a.c_in           # warm light
    elif "overcast" not in name:
        # daylight: near white (the sunlit tops of the CC0 cumulus are a little
        # yellow, blue 0.84 of red; a sunset's light is blue ≤ 0.6 of red)
        assert a.c_in.min() > 0.8, a.c_in


def test_fiery_sunset_streaks_are_cloud_and_its_glow_sky():
    """On the fiery sunset (512² px) the default mask holds the pink streak at the upper
    left and the grey band at the right, and keeps the clear lavender sky at the upper
    right and most of the glow band over the horizon out (the paper's chroma rule calls
    the whole glow band cloud)."""
    a = _analysis("polyhaven_the_sky_is_on_fire_negx_sunset.png")
    m = a.mask
    assert a.photo.linear.shape[:2] == (512, 512)
    assert m[20:110, 40:100].mean() > 0.8          # the pink streak
    assert m[195:225, 300:480].mean() > 0.5        # the grey band lit from below
    assert m[20:120, 380:500].mean() < 0.02        # clear sky
    assert m[215:245, 0:200].mean() < 0.2          # the yellow glow over the horizon


def test_sky_for_frame_stretches_the_sky_over_the_render_frame():
    a = analyze_photo(sky_photo(240, 320))
    s = a.sky_for_frame(60, 80)
    assert s.shape == (60, 80, 3) and s.dtype == np.float32
    # top of the frame is the top of the photo's sky: the deep blue
    assert s[0].mean(axis=0)[2] > s[0].mean(axis=0)[0] * 2
    big = a.sky_for_frame(480, 640)
    assert big.shape == (480, 640, 3)
    with pytest.raises(CloudInverseError):
        a.sky_for_frame(0, 10)


def test_synthetic_photo_mask_matches_the_painted_clouds():
    img = sky_photo(240, 320)
    a = analyze_photo(img)
    diff = np.abs(img.astype(int) - img[:, :1].astype(int)).sum(axis=2)   # against the row's clear sky
    diff[int(0.75 * 240):] = 0                                               # the ground
    core, painted = diff > 150, diff > 20        # cloud cores; anything touched by cloud paint
    assert (a.mask & core).sum() / core.sum() > 0.85
    assert (a.mask & painted).sum() / a.mask.sum() > 0.95
    assert not a.mask[int(0.75 * 240):].any()
    behind = core & a.mask
    # the sky fill behind the clouds is close to the clear-sky gradient painted there
    sky_truth = srgb_to_linear(sky_photo(240, 320, clouds=False) / 255.0)
    rows = slice(20, 150)
    err = np.abs(a.sky_linear[rows] - sky_truth[rows])[behind[rows]]
    assert err.mean() < 0.03, err.mean()


def test_clear_sky_is_refused():
    with pytest.raises(CloudInverseError, match="no clouds"):
        analyze_photo(sky_photo(120, 160, clouds=False))


def test_overcast_synthetic_gives_grey_c_in_a_warning_and_a_uniform_sky():
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(170, 2, (120, 160, 3)), 0, 255).astype(np.uint8)
    img[90:] = np.clip(rng.normal(70, 30, (30, 160, 3)), 0, 255).astype(np.uint8)
    a = analyze_photo(img)
    assert a.overcast and np.allclose(a.c_in, 1.0) and a.warnings
    assert np.allclose(a.sky_linear, a.sky_linear[0, 0])
    assert a.sky_full_srgb8().shape == (120, 160, 3)


@pytest.mark.parametrize("method", ["chroma", "sky_model"])
def test_tiny_20x20_photo_is_handled_with_a_warning(method):
    a = analyze_photo(sky_photo(20, 20, ground=False), method=method)
    assert a.mask.shape == (20, 20) and a.mask.any()
    assert any("only 20×20" in w for w in a.warnings)


def test_a_photo_that_is_almost_all_ground_says_so():
    img = sky_photo(240, 320)
    # 10 rows of cloudy sky over 230 of ground: the sky region is 4 % of the photo
    low = np.concatenate([img[80:90], np.tile(img[200:240], (6, 1, 1))[:230]], axis=0)
    for region in (None, RegionSpec(horizon=10)):
        a = analyze_photo(low, region=region)
        assert a.mask.any() and any("almost all ground" in w for w in a.warnings)
    assert not any("almost all ground" in w for w in analyze_photo(img).warnings)


def test_rgba_transparent_part_is_never_cloud():
    img = sky_photo(120, 160)
    rgba = np.dstack([img, np.full((120, 160), 255, np.uint8)])
    rgba[:, :40, 3] = 0
    a = analyze_photo(rgba)
    assert not a.mask[:, :40].any() and a.mask[:, 40:].any()
    assert not a.mask_full()[:, :40].any()
    assert any("transparent" in w for w in a.warnings)


def test_user_horizon_crop_and_masks_override_the_automatic_region():
    img = sky_photo(240, 320)
    full = analyze_photo(img)
    # horizon above the lower cloud: that cloud is outside the sky region
    a = analyze_photo(img, region=RegionSpec(horizon=80))
    assert not a.mask[81:].any() and a.region_info["source"] == "user horizon"
    # tilted horizon through two points
    t = analyze_photo(img, region=RegionSpec(horizon=(0, 60, 320, 140)))
    assert not t.mask[141:].any() and t.mask[:60].any()
    # crop to the left half
    c = analyze_photo(img, region=RegionSpec(crop=(0, 0, 160, 240)))
    assert not c.mask[:, 161:].any()
    # a painted sky-region mask (any size) and a painted cloud mask fed back
    reg = np.zeros((120, 160), np.uint8)
    reg[:50] = 255
    r = analyze_photo(img, region=RegionSpec(mask=reg))
    assert not r.mask[101:].any() and r.region_info["source"] == "user mask"
    painted = (full.mask_full().astype(np.uint8) * 255)
    painted[:, :100] = 0                       # the user erased the left clouds
    u = analyze_photo(img, cloud_mask=painted)
    assert not u.mask[:, :100].any() and u.classify_info["source"] == "user cloud mask"
    assert np.array_equal(u.mask[:, 110:], full.mask[:, 110:])
    # a painted mask covering the whole region leaves no sky to fill from: uniform fallback
    everything = analyze_photo(img, cloud_mask=np.full((240, 320), 255, np.uint8))
    assert any("no clear sky" in w for w in everything.warnings)
    assert np.allclose(everything.sky_linear, everything.sky_linear[0, 0])
    with pytest.raises(CloudInverseError, match="outside"):
        analyze_photo(img, region=RegionSpec(horizon=1000))
    with pytest.raises(CloudInverseError, match="no area"):
        analyze_photo(img, region=RegionSpec(crop=(10, 10, 10, 50)))


def test_c_in_is_the_colour_of_the_brightest_cloud_pixels():
    """c_in is the mean of the brightest few per cent (the sunlit tops), not of the
    brighter Otsu class, which here would take in the bluish, skylit mid-tones."""
    from cloud_inverse.core.photo.analysis import C_IN_MIN_PIXELS
    lin = np.zeros((40, 50, 3), np.float32)
    lin[:2] = [0.8, 0.6, 0.4]          # 100 px: bright, warm sunlit tops
    lin[2:20] = [0.35, 0.4, 0.5]       # 900 px: skylit mid-tones, bluish
    lin[20:] = [0.05, 0.05, 0.06]      # dark base
    c, info = estimate_c_in(lin, np.ones((40, 50), bool))
    assert np.allclose(c, [1.0, 0.75, 0.5]) and info["bright_pixels"] == max(C_IN_MIN_PIXELS, 60)
    clipped = lin.copy()
    clipped[:1, :25] = 1.0             # 25 clipped white pixels are left out
    c2, info2 = estimate_c_in(clipped, np.ones((40, 50), bool))
    assert np.allclose(c2, [1.0, 0.75, 0.5]) and info2["clipped_excluded"] == 25



def test_c_in_leaves_out_the_mask_border_where_cloud_and_sky_mix():
    """At sunset the mask's border pixels (half cloud, half the bright orange sky) are the
    brightest "cloud"; c_in is the colour of the cloud inside the border."""
    from cloud_inverse.core.photo.analysis import C_IN_EDGE_PX
    yy, xx = np.mgrid[:60, :80]
    r = np.hypot(yy - 30, xx - 40)
    mask = r < 20
    lin = np.zeros((60, 80, 3), np.float32)
    lin[mask] = [0.5, 0.45, 0.4]                                # the sunset-lit cloud
    lin[mask & (r >= 20.5 - C_IN_EDGE_PX)] = [0.9, 0.5, 0.15]   # its border, mixed with the glow
    c, info = estimate_c_in(lin, mask)
    assert np.allclose(c, [1.0, 0.9, 0.8]) and info["edge_px_excluded"] == C_IN_EDGE_PX
    tiny = r < 3                                                # too few pixels inside: all are used
    c2, info2 = estimate_c_in(lin, tiny)
    assert info2["edge_px_excluded"] == 0

def test_border_dp_is_the_exact_optimum_on_a_small_case():
    rng = np.random.default_rng(4)
    g = rng.normal(0, 1, (5, 3))
    lam = 0.7
    b = border_dp(g, lam)
    csum = np.vstack([np.zeros((1, 3)), np.cumsum(g, 0)])

    def cost(bb):
        return sum(csum[bb[x], x] for x in range(3)) + lam * sum(abs(bb[x] - bb[x - 1]) for x in range(1, 3))

    best = min(((i, j, k) for i in range(6) for j in range(6) for k in range(6)), key=cost)
    assert np.isclose(cost(tuple(b)), cost(best))


@pytest.mark.parametrize("method", ["sky_model", "chroma"])
def test_both_mask_methods_on_a_synthetic_photo(method):
    """analyze_photo(method=…): either classifier finds the synthetic clouds, keeps the
    ground out, and reports itself in classify_info (scalars only)."""
    import json
    img = sky_photo(180, 240)
    a = analyze_photo(img, method=method)
    assert a.classify_info["method"] == method and "confidence" in a.classify_info
    json.dumps(a.report())                                       # no arrays in the report
    assert a.mask.any() and not a.mask[int(0.76 * 180):].any()
    assert 0.05 < a.cloud_fraction < 0.7 and not a.overcast and not a.clear


def test_sky_model_keeps_the_users_region():
    """With a crop or a horizon the sky_model method neither refines nor grows the region."""
    img = sky_photo(180, 240)
    for spec in (RegionSpec(crop=(0, 0, 240, 120)), RegionSpec(horizon=120.0)):
        a = analyze_photo(img, region=spec, method="sky_model")
        assert not a.region[120:].any() and not a.mask[120:].any()
        assert "region_refined" not in a.classify_info


def test_unknown_mask_method_is_an_error():
    with pytest.raises(CloudInverseError, match="unknown cloud mask method"):
        analyze_photo(sky_photo(60, 80), method="nope")


def test_clear_sky_flagged_when_allowed():
    from cloud_inverse.core.photo.benchmark import analyse
    t = np.linspace(0, 1, 120, dtype=np.float32)[:, None, None]
    sky = np.broadcast_to(np.array([0.05, 0.15, 0.55], np.float32) + np.array([0.2, 0.23, 0.1], np.float32) * t,
                          (120, 160, 3)).copy()
    with pytest.raises(CloudInverseError, match="no clouds"):
        analyze_photo(sky, method="sky_model")
    a = analyze_photo(sky, method="sky_model", allow_clear=True)
    assert a.clear and np.allclose(a.c_in, 1.0)
    assert analyse(sky, "sky_model")["clear"]



def _soft_cloud_photo(h=240, w=320, edge=30.0):
    """(linear (h, w, 3) float32, coverage α (h, w)): a white cloud over a blue sky
    gradient whose coverage falls from 1 to 0 over ``edge`` px at its rim (a soft
    procedural cumulus), no ground."""
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    t = yy / h
    sky = np.stack([0.04 + 0.10 * t, 0.08 + 0.14 * t, 0.30 + 0.15 * t], -1).astype(np.float32)
    r = np.hypot((yy - 0.45 * h) / 0.6, xx - 0.5 * w)
    alpha = np.clip((0.3 * w - r) / edge + 0.5, 0.0, 1.0)
    return (0.8 * alpha[..., None] + sky * (1.0 - alpha[..., None])).astype(np.float32), alpha


def test_a_soft_clouds_translucent_rim_is_sky_as_the_truth_calls_it():
    """A soft cloud's rim, where the sky shows through more than half (α < 0.5), is
    brighter than the sky over a band many pixels wide, which the brightness rules took
    for cloud (IoU 0.87 here; render-back halos 0.75–0.80); the unmixing measures that
    α, and the rim along the clear sky is left to it. (A skylit shadowed side, a body
    rather than a rim, is guarded by the mask benchmark's skyamb images.)"""
    lin, alpha = _soft_cloud_photo()
    a = analyze_photo(lin)
    truth = alpha >= 0.5
    iou = (a.mask & truth).sum() / (a.mask | truth).sum()
    assert iou > 0.95, iou
    assert a.mask[alpha < 0.35].mean() < 0.02



def test_a_faint_warm_cloud_on_a_sunset_gradient_is_found():
    """A soft pink cloud on a sunset gradient is as smooth and as coloured as the sky
    around it: the seeds grew through it and the first look (chroma distance ≥ 1.5) saw
    nothing, so the analysis reported a clear sky (render-back seed 1, case04). Seeds do
    not grow into pixels brighter than their row's sky, and the first look that gives the
    cloud its colour takes distances ≥ 1."""
    from cloud_inverse.core.photo.benchmark.backgrounds import sunset_sky
    h, w = 240, 320
    sky = sunset_sky(h, w)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    r = np.hypot((yy - 0.55 * h) / 0.7, xx - 0.5 * w)
    alpha = np.clip((0.12 * w - r) / 12.0 + 0.5, 0.0, 0.9)
    cloud = np.array([0.77, 0.44, 0.37], np.float32)            # lit by the low sun: pink
    lin = cloud * alpha[..., None] + sky * (1.0 - alpha[..., None])
    a = analyze_photo(lin, allow_clear=True)
    truth = alpha >= 0.5
    iou = (a.mask & truth).sum() / (a.mask | truth).sum()
    assert iou > 0.9, iou
    assert a.c_in[2] < 0.7                                        # a warm light, not grey


def test_a_shadowed_base_rising_from_the_haze_band_is_cloud_not_sky_to_fill_from():
    """The cc0 cumulus photo: a skylit base at the lower right keeps the sky's tint and
    joins the smooth haze band below it, so it was a clear-sky seed, the mask called it
    sky and the fill behind the clouds took its darkness (a dark smudge in every
    composite: fill minimum 0.55 of the band beneath). It is a fifth darker than the
    band's own trend (sky_seeds._dark_parts): cloud now, and the fill stays near the band."""
    from cloud_inverse.core.colour import luminance
    a = _analysis("commons_cumulus_clouds_in_the_sky_cc0.jpg")
    Y = luminance(a.sky_linear)
    h, w = Y.shape
    rows, cols = slice(int(0.78 * h), int(0.88 * h)), slice(int(0.82 * w), int(0.90 * w))
    band = np.median(Y[int(0.93 * h):int(0.98 * h), cols])
    assert Y[rows, cols].min() / band > 0.75
    assert a.mask[rows, cols].mean() > 0.25
