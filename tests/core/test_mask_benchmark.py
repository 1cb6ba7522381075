"""core/photo/benchmark/ and core/photo/sky_model.py: compositing, the
truth, degradation, the metrics, seeded reproducibility, and the new cloud mask on
small generated composites (pure NumPy/OpenCV, seconds)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file
from cloud_inverse.core.photo import benchmark as B
from cloud_inverse.core.photo import sky_model as S

H, W = 120, 160


def _blue_sky(h=H, w=W):
    """A clear-sky gradient (linear): deep blue at the top, paler at the bottom."""
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    top = np.array([0.05, 0.15, 0.55], np.float32)
    low = np.array([0.25, 0.38, 0.65], np.float32)
    return np.broadcast_to(top + (low - top) * t, (h, w, 3)).copy()


def _blob_layer(h=H, w=W, cx=0.5, cy=0.4, r=0.22, colour=(0.9, 0.9, 0.88), shadow=True):
    """A cloud-like layer: alpha a soft disc, premultiplied rgb lit on the left and
    dark neutral grey on the right (a side-lit cloud), colour the light's."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.hypot((xx - cx * w) / (r * w), (yy - cy * h) / (r * w))
    alpha = np.clip((1.0 - d) * 6.0, 0.0, 1.0)
    lit = np.clip(1.0 - (xx - (cx - r) * w) / (2 * r * w), 0.05, 1.0) if shadow else np.ones_like(xx)
    rgb = alpha[..., None] * lit[..., None] * np.asarray(colour, np.float32)
    return rgb.astype(np.float32), alpha.astype(np.float32)


def test_composite_over_and_ground_occludes():
    bg = _blue_sky()
    rgb, a = _blob_layer()
    ground = np.zeros((H, W), bool)
    ground[100:] = True
    ground[40:, 70:76] = True                      # a pole standing in front of the cloud
    g_rgb = np.full((H, W, 3), 0.3, np.float32)
    out, alpha = B.composite(bg, [(rgb, a)], ground, g_rgb)
    # "over": rgb + (1 − α)·background, off the ground
    sky = ~ground
    np.testing.assert_allclose(out[sky], (rgb + (1 - a)[..., None] * bg)[sky], atol=1e-6)
    # the ground is in front of the cloud: its own colour, alpha 0
    assert np.all(out[ground] == 0.3) and np.all(alpha[ground] == 0)
    np.testing.assert_allclose(alpha[sky], a[sky], atol=1e-6)


def test_two_layers_alpha_is_union_coverage():
    bg = _blue_sky()
    l1, l2 = _blob_layer(cx=0.4), _blob_layer(cx=0.6)
    _, alpha = B.composite(bg, [l1, l2])
    np.testing.assert_allclose(alpha, 1 - (1 - l1[1]) * (1 - l2[1]), atol=1e-6)


def test_place_layer_scales_places_and_exposes():
    rgb, a = _blob_layer(h=60, w=80)
    p = B.Placement("x", width=0.5, cx=0.25, bottom=0.5, exposure=0.8)
    prgb, pa, gain = B.place_layer(rgb, a, p, frame=(H, W))
    ys, xs = np.nonzero(pa > 0.01)
    assert abs((xs.max() - xs.min() + 1) - 0.5 * W) <= 3
    assert abs(0.5 * (xs.max() + xs.min()) - 0.25 * W) <= 3
    assert abs(ys.max() + 1 - 0.5 * H) <= 3
    dense = pa >= 0.5
    assert abs(np.percentile(prgb[dense].max(axis=1), 99) - 0.8) < 0.08
    assert gain > 0


def test_degrade_is_seeded_and_sensor_like():
    bg = _blue_sky()
    a, info_a = B.degrade(bg, seed=3)
    b, info_b = B.degrade(bg, seed=3)
    c, _ = B.degrade(bg, seed=4)
    assert a.dtype == np.uint8 and a.shape == (H, W, 3)
    assert np.array_equal(a, b) and info_a == info_b
    assert not np.array_equal(a, c)
    assert 70 <= info_a["jpeg_quality"] <= 95 and 0.3 <= info_a["blur_px"] <= 0.9
    # close to the clean image, but not equal (noise + JPEG)
    clean = (B.linear_to_srgb(bg) * 255).round()
    diff = np.abs(a.astype(np.float32) - clean)
    assert 0.3 < diff.mean() < 4.0


def test_metrics():
    t = np.zeros((10, 10), bool)
    t[2:6, 2:6] = True
    p = np.zeros_like(t)
    p[2:6, 2:8] = True
    assert B.iou(t, t) == 1.0 and B.iou(p, t) == pytest.approx(16 / 24)
    assert B.iou(np.zeros_like(t), np.zeros_like(t)) == 1.0
    lin = np.random.default_rng(0).random((10, 10, 3)).astype(np.float32)
    assert B.mask_histogram_O(lin, t, t) == 0.0
    assert 0 < B.mask_histogram_O(lin, p, t) <= 2.0
    assert B.mask_histogram_O(lin, np.zeros_like(t), t) == 2.0
    assert B.c_in_error([2.0, 2.0, 1.0], [1.0, 1.0, 0.5]) == pytest.approx([0, 0, 0])
    assert max(B.c_in_error([1, 0.9, 0.8], [1, 1, 1])) == pytest.approx(0.2)
    obj = np.zeros_like(t)
    obj[0, :5] = True
    assert B.ground_marked(p, obj) == 0.0 and B.ground_marked(obj, obj) == 1.0
    assert B.ground_marked(p, np.zeros_like(t)) is None
    ground = np.zeros_like(t)
    ground[8:] = True                                   # two ground rows, the sky above
    region = ~ground
    region[8, :5] = True                                # half a ground row taken for sky
    region[2, 2:4] = False                              # two cloud pixels left out
    assert B.region_errors(region, ground, t) == (pytest.approx(5 / 20), pytest.approx(2 / 16))
    assert B.region_errors(region, np.zeros_like(t), np.zeros_like(t)) == (None, None)


def test_summary_counts_flags():
    rows = [{"image": "a", "kind": "cloud", "iou": 0.9, "hist_O": 0.05, "overcast_flag": False, "clear_flag": False,
             "seconds": 0.1, "c_in_err_max": 0.01},
            {"image": "b", "kind": "overcast", "overcast_flag": True, "clear_flag": False, "seconds": 0.1},
            {"image": "c", "kind": "clear", "overcast_flag": False, "clear_flag": True, "seconds": 0.1}]
    s = B.summarise(rows)
    assert s["iou_mean"] == 0.9 and s["overcast_flagged"] == "1/1" and s["clear_flagged"] == "1/1"
    assert s["overcast_false_on_clouds"] == "0/1"


def _photo(bg, layers, ground=None, seed=0):
    lin, alpha = B.composite(bg, layers, ground)
    s8, _ = B.degrade(lin, seed)
    return B.srgb_to_linear(s8.astype(np.float32) / 255.0), alpha >= B.TRUTH_ALPHA


def test_sky_model_finds_a_shadowed_cloud():
    """Issue 12 point 1 in miniature: a side-lit cloud whose shadowed half is dark
    neutral grey on a blue sky is cloud over its whole area."""
    lin, truth = _photo(_blue_sky(), [_blob_layer()], seed=1)
    region = np.ones((H, W), bool)
    mask, info = S.classify_sky_model(lin, region)
    assert info["method"] == "sky_model" and not info["overcast"] and not info["clear"]
    assert 0.0 <= info["confidence"] <= 1.0
    assert mask.shape == (H, W) and mask.dtype == bool
    assert B.iou(mask, truth) >= 0.85, B.iou(mask, truth)
    # the dark half is found too
    dark = truth & (np.arange(W)[None, :] > 0.55 * W)
    assert (mask & dark).sum() >= 0.8 * dark.sum()
    assert info["soft"].shape == (H, W)


def test_sky_model_flags_overcast_and_clear():
    grey = np.full((H, W, 3), 0.3, np.float32) * np.array([1.0, 1.0, 1.04], np.float32)
    lin, _ = _photo(grey, [], seed=2)
    _, info = S.classify_sky_model(lin, np.ones((H, W), bool))
    assert info["overcast"]
    lin, _ = _photo(_blue_sky(), [], seed=3)
    mask, info = S.classify_sky_model(lin, np.ones((H, W), bool))
    assert not info["overcast"] and info["clear"] and mask.sum() < 0.01 * mask.size


def test_analyse_runs_both_methods_on_a_composite():
    bg = _blue_sky()
    ground = np.zeros((H, W), bool)
    ground[95:] = True
    bg[ground] = np.array([0.08, 0.07, 0.04], np.float32) * (1 + 0.5 * np.random.default_rng(0).random(
        (int(ground.sum()), 1))).astype(np.float32)
    lin, truth = _photo(bg, [_blob_layer(cy=0.35, shadow=False)], ground, seed=5)
    for m in B.METHODS:
        r = B.analyse(lin, m)
        assert r["mask"].shape == (H, W) and not r["overcast"]
        assert B.iou(r["mask"], truth) > 0.6, (m, B.iou(r["mask"], truth))
        assert max(B.c_in_error(r["c_in"], [0.9, 0.9, 0.88])) < 0.1
    with pytest.raises(ValueError):
        B.analyse(lin, "nope")


def test_sky_model_is_deterministic_and_fast_enough():
    import time
    lin, _ = _photo(_blue_sky(480, 640), [_blob_layer(480, 640)], seed=6)
    region = np.ones(lin.shape[:2], bool)
    t = time.perf_counter()
    m1, _ = S.classify_sky_model(lin, region)
    dt = time.perf_counter() - t
    m2, _ = S.classify_sky_model(lin, region)
    assert np.array_equal(m1, m2)
    assert dt < 3.0


def test_suite_definition_is_consistent():
    specs = B.default_suite()
    names = [s.name for s in specs]
    assert len(names) == len(set(names))
    bgs = {b.name for b in B.BACKGROUNDS}
    assert all(s.background in bgs for s in specs)
    kinds = {k: sum(s.kind == k for s in specs) for k in ("cloud", "ground_object", "overcast", "clear")}
    assert all(v >= 3 for v in kinds.values()), kinds
    assert any(s.name.startswith("side_lit_plain") for s in specs)


def test_backgrounds_and_objects_from_the_shared_photos():
    shared_file("photos/commons_cumulonimbus_malpensa_ximonic.jpg")
    data = shared_file("photos/polyhaven_rhodes_memorial_negz_cumulus.png").parents[1]
    spec = next(b for b in B.BACKGROUNDS if b.name == "malpensa")
    bg = B.build_background(spec, data)
    assert bg.rgb.shape == (*B.FRAME, 3) and bg.ground.any() and not bg.ground[0].any()
    # the filled sky holds no cloud: every sky pixel is clearly blue
    sky = bg.rgb[~bg.ground]
    assert (sky[:, 2] > 1.3 * sky[:, 0]).mean() > 0.99
    again = B.build_background(spec, data)
    assert np.array_equal(bg.rgb, again.rgb)
    m, rgb = B.make_object(B.ObjectSpec("tower", 0.5, 0.05, 0.5, seed=1), bg.border, data)
    assert m.any() and (m & ~bg.ground).sum() > 0.5 * m.sum()      # it stands in the sky
    assert rgb[m].mean() > 0.1


def test_ground_speckled_object_and_enclosed_snow_are_ground():
    """A speckled (snow-between-rocks) candidate touching a found object is object; a
    smooth cloud touching it only along its base stays cloud."""
    from cloud_inverse.core.photo import ground as G
    rng = np.random.default_rng(0)
    lin = np.full((80, 80, 3), 0.3, np.float32)
    speck = (rng.random((80, 80)) < 0.4).astype(np.float32)
    lin[40:, :40] = (0.05 + 0.8 * speck[40:, :40])[..., None]           # rock with snow patches
    obj = np.zeros((80, 80), bool)
    obj[60:, :40] = True                                                 # the object found so far
    cand = np.zeros((80, 80), bool)
    cand[40:60, :40] = True                                              # speckled candidate above it
    cand[20:60, 45:75] = True                                            # a smooth cloud
    obj[60:, 45:75] = True                                               # … standing on the object too
    tex = G.speckle_texture(lin)
    out = G._textured_neighbours(cand, obj, tex)
    assert out[45:55, 5:35].all() and not out[25:55, 50:70].any()
    ring_cand = np.zeros((80, 80), bool)
    ring_cand[66:70, 10:14] = True                                       # an island inside the object
    obj2 = obj.copy()
    obj2[66:70, 10:14] = False
    assert G._enclosed_islands(ring_cand, obj2, np.zeros_like(obj2))[66:70, 10:14].all()
    assert not G._enclosed_islands(cand & (np.arange(80)[None, :] > 44), obj, np.zeros_like(obj)).any()


def test_an_island_in_rough_sky_is_ground_unless_it_reaches_the_top_of_the_frame():
    """_rough_islands: a candidate enclosed by rough "sky" is a snow field's lit patch,
    but one reaching the frame's top row is a cloud whose ring the edge cuts (the
    cumulus at the top of nissibeach2 negz, in a grainy sky, was taken for snow)."""
    from cloud_inverse.core.photo import ground as G
    region = np.ones((80, 80), bool)
    region[70:] = False
    texture = np.full((80, 80), 2 * G.ROUGH_TEXTURE, np.float32)      # rough all over
    cand = np.zeros((80, 80), bool)
    cand[0:12, 30:50] = True                                           # at the top edge
    cand[40:50, 30:50] = True                                          # inside the rough sky
    out = G._rough_islands(cand, region, texture, np.zeros_like(cand))
    assert out[40:50, 30:50].all() and not out[0:12].any()


def test_a_towers_lit_tip_is_ground_and_a_cloud_behind_it_is_not():
    """_capping_islands: a small candidate within a tall, narrow object's columns, just
    above it (across a dark 2-px gap), is its tip; a wide cloud touching the object's
    top, or one lying beside it, stays cloud."""
    from cloud_inverse.core.photo import ground as G
    obj = np.zeros((100, 100), bool)
    obj[40:100, 60:72] = True                                            # a tower 12 px wide, 60 tall
    tip = np.zeros_like(obj)
    tip[30:38, 61:71] = True                                             # its tip, 2 px above it
    behind = np.zeros_like(obj)
    behind[10:41, 30:95] = True                                          # a cloud behind the tower's top
    behind &= ~obj
    beside = np.zeros_like(obj)
    beside[50:70, 20:59] = True                                          # a cloud beside the tower
    assert G._capping_islands(tip, obj).sum() == tip.sum()
    assert not G._capping_islands(behind, obj).any()
    assert not G._capping_islands(beside, obj).any()
    wide = np.zeros_like(obj)
    wide[60:100, 0:100] = True                                           # roofs: wide, not tall
    roof_cloud = np.zeros_like(obj)
    roof_cloud[50:58, 40:50] = True
    assert not G._capping_islands(roof_cloud, wide).any()


def test_a_skylit_shadow_reaching_the_horizon_gives_no_seeds():
    """consistent_seeds keeps the haze band's seeds within TREND_EDGE_PX of the region's
    lower edge, but not those under a rejected (too bright) blob in their column."""
    from cloud_inverse.core.photo import sky_seeds as S
    h, w = 60, 80
    lin = np.zeros((h, w, 3), np.float32)
    lin[:] = (0.05, 0.10, 0.25)                                          # blue sky
    lin[30:50, 50:70] = (0.12, 0.22, 0.50)                               # a skylit shadow, twice as bright …
    region = np.zeros((h, w), bool)
    region[:50] = True                                                   # … reaching the region's edge
    seeds = region.copy()
    keep = S.consistent_seeds(lin, seeds, region)
    assert not keep[30:50, 52:68].any()                                  # none in the shadow, the edge rows too
    assert keep[46:50, 5:40].all()                                       # the haze band elsewhere stays


def test_cloud_base_cut_off_by_the_border_is_given_back():
    """extend_below_border grows a cloud's smooth base below an automatic border and stops
    at the step in colour where the real horizon is."""
    from cloud_inverse.core.photo import ground as G
    lin = np.zeros((60, 40, 3), np.float32)
    lin[:] = (0.1, 0.2, 0.5)                                             # sky
    lin[10:35, 10:30] = (0.30, 0.25, 0.20)                               # a warm dark cloud base down to row 34
    lin[35:] = (0.05, 0.12, 0.08)                                        # the ground from row 35
    region = np.zeros((60, 40), bool)
    region[:30] = True                                                   # the border is 5 rows too high
    cloud = region & (np.arange(60)[:, None] >= 10) & (np.arange(40)[None, :] >= 10) & (np.arange(40)[None, :] < 30)
    base = G.extend_below_border(lin, region, cloud)
    assert base[30:35, 12:28].all() and not base[35:].any() and not (base & region).any()


def test_layer_case_key_is_stable_without_ambient_colour():
    """Adding the ambient_colour field did not change the cache key of the older cases."""
    cl = pytest.importorskip("cloud_inverse.blender.cloud_layers")
    import dataclasses
    case = cl.LayerCase("k", "procedural:8x8x8:1")
    assert case.key() != dataclasses.replace(case, ambient_colour=(0.5, 0.7, 1.0)).key()
    by = {c.name: c for c in cl.DEFAULT_CASES}
    assert by["wdas_side_day"].key() == "76736fc68ddcc86d"


def _bank(shadow_gain: float, seed: int = 0):
    """A cumulus bank filling the middle rows (linear (120, 160, 3)): smooth blue sky above
    and below, sunlit white cloud between with two textured skylit lobes, the sky's tint
    at shadow_gain times the sky's brightness above them; sensor noise everywhere."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    lin = np.empty((h, w, 3), np.float32)
    lin[:] = (0.10, 0.18, 0.40)                                          # the clear sky …
    lin[100:] = (0.13, 0.21, 0.42)                                       # … a little paler low down
    lin[25:100] = (0.70, 0.70, 0.68)                                     # the bank's sunlit cloud
    shade = 1.0 + 0.08 * _unit_blur(rng.standard_normal((h, w)).astype(np.float32), 1.5)
    for y0, x0 in ((40, 20), (55, 95)):                                  # two skylit lobes, 30 × 40 px
        lobe = (slice(y0, y0 + 30), slice(x0, x0 + 40))
        lin[lobe] = shadow_gain * np.array((0.10, 0.18, 0.40), np.float32) * shade[lobe][..., None]
    lin *= 1.0 + 0.004 * rng.standard_normal((h, w, 1)).astype(np.float32)
    return lin


def _unit_blur(a, sigma):
    """a (h, w) blurred (Gaussian σ px) and scaled to unit standard deviation: shading."""
    import cv2
    b = cv2.GaussianBlur(a, (0, 0), sigma)
    return b / max(float(b.std()), 1e-6)


def test_a_cumulus_banks_skylit_lobes_are_cloud_not_sky_seeds():
    """The bank's shadowed lobes keep the sky's tint and fill their rows, so the seeds'
    trend cannot reject them; texture and being darker than the clear sky above them
    do (sky_seeds.shadowed_seeds), and the mask then calls them cloud."""
    from cloud_inverse.core.photo import sky_seeds as SS
    lin = _bank(0.75)
    region = np.ones(lin.shape[:2], bool)
    seeds = SS.extend_seeds(lin, region, SS.consistent_seeds(lin, SS.sky_seeds(lin, region), region))
    assert seeds[45:65, 25:55].mean() > 0.9                              # the lobes pass every colour test
    kept, shadowed = SS.shadowed_seeds(lin, seeds)
    assert shadowed[45:65, 25:55].all() and shadowed[60:80, 100:130].all()
    assert kept[2:20].mean() > 0.9 and kept[104:118].mean() > 0.9        # the clear sky stays
    cloud, info = S.classify_sky_model(lin, region)
    assert cloud[42:68, 22:58].mean() > 0.95 and cloud[57:83, 97:133].mean() > 0.95
    assert not cloud[:20].any() and not cloud[105:].any()
    assert info["shadowed_seeds_fraction"] > 0.1


def test_textured_sky_brighter_than_the_sky_above_stays_sky():
    """Thin wisps on a sky that darkens upwards are as textured as a lobe, but brighter than
    the clear sky above them: they stay seeds."""
    from cloud_inverse.core.photo import sky_seeds as SS
    lin = _bank(1.15)
    region = np.ones(lin.shape[:2], bool)
    seeds = SS.extend_seeds(lin, region, SS.consistent_seeds(lin, SS.sky_seeds(lin, region), region))
    kept, shadowed = SS.shadowed_seeds(lin, seeds)
    assert not shadowed.any() and np.array_equal(kept, seeds)
