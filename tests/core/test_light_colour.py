"""The light's colour per candidate (core/model/light_colour.py): the photo's cloud colour
less the sky the candidate shows through, from its brightest pixels or from all of them,
the colour whose display means are the photo histogram's, and each candidate scored
under two rules keeping the better."""
import cv2
import numpy as np
import pytest

from cloud_inverse.core import pipeline
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.model import compose as model
from cloud_inverse.core.model.light_colour import (EDGE_PX, BestOfLights, BrightPixelLight, CloudMeanLight,
                                                   DisplayMeanLight, Sunlit, inner_depth)
from cloud_inverse.core.model.objective import KappaObjective, histograms
from cloud_inverse.core.model.visible import VISIBLE_DEPTH
from cloud_inverse.core.search.synthetic import synthetic_precomputed, synthetic_ranges

from synthetic_case import composed_source

SKY = np.array([0.05, 0.09, 0.30])        # a blue sky behind the cloud (linear)


@pytest.fixture(scope="module")
def pre():
    return synthetic_precomputed(48, 64)


def _sky_px(pre):
    return np.broadcast_to(SKY.astype(np.float32), (pre.n_pixels, 3)).copy()


def test_inner_depth_is_the_silhouettes_erosion_at_every_sigma(pre):
    """σ·inner_depth ≥ ln 2 is the visible silhouette at σ eroded by EDGE_PX: one
    min-filter serves every candidate."""
    inner = inner_depth(pre)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * EDGE_PX + 1,) * 2)
    for sig in (0.03, 0.1, 0.5, 1.0):
        vis = np.zeros(pre.height * pre.width, np.uint8)
        vis[pre.pixels] = np.float32(sig) * pre.depth.astype(np.float32) >= VISIBLE_DEPTH
        er = cv2.erode(vis.reshape(pre.height, pre.width), disc, borderType=cv2.BORDER_REPLICATE)
        assert np.array_equal(er.ravel()[pre.pixels] > 0, np.float32(sig) * inner >= VISIBLE_DEPTH)


def test_a_thin_candidate_sheds_the_sky_a_dense_one_keeps_the_photos_colour(pre):
    """Bright pixels measured as c·X + τ̄·S̄ (a translucent cloud lit by a warm-white
    sun over a blue sky): the candidate whose own bright pixels show that τ̄ gets c
    back; a dense candidate (τ̄ ≈ 0) keeps the measured colour, the photo's c_in."""
    c_true = np.array([1.0, 0.95, 0.85])
    thin = np.array([[4.0, 0.7, 0.06, 1.0, 0.0]])
    dense = np.array([[4.0, 0.7, 1.0, 1.0, 0.0]])
    probe = BrightPixelLight(pre, _sky_px(pre), np.ones(3), SKY, np.ones(3))
    tau = probe.tau_bright(np.vstack([thin, dense]))
    assert tau[0] > 0.2 and tau[1] < 0.01
    bright = 0.6 * c_true + tau[0] * SKY                     # what the photo's brightest pixels hold
    c_photo = bright / bright.max()
    assert c_photo[2] > c_true[2] + 0.05                     # bluer than the light
    light = BrightPixelLight(pre, _sky_px(pre), bright, SKY, c_photo)
    c = light(np.vstack([thin, dense]))
    # the thin one's bright pixels, picked with the photo's colour, are the same ones
    assert np.allclose(c[0], c_true, atol=0.02), c[0]
    assert np.allclose(c[1], c_photo, atol=0.01), c[1]
    assert np.allclose(c.max(axis=1), 1.0)
    assert np.array_equal(light(thin), c[:1])                # remembered rows: the same answer


def test_a_sky_brighter_than_the_cloud_leaves_a_colour_not_a_black_channel(pre):
    from cloud_inverse.core.model.light_colour import FLOOR
    light = BrightPixelLight(pre, _sky_px(pre), np.array([0.1, 0.1, 0.1]), np.array([0.1, 0.2, 0.9]), np.ones(3))
    c = light(np.array([[4.0, 0.7, 0.06, 1.0, 0.0]]))[0]
    assert c.min() >= FLOOR - 1e-12 and c.max() == 1.0


def test_the_search_reports_each_candidates_own_colour():
    """With light stats the candidates carry the colour they were scored with (what Apply
    writes as the sun's colour); with light "photo" every candidate has the photo's c_in."""
    pre2, sky_img, _, px = composed_source(24, 32)
    hist = histograms(px.T, 32)
    c_photo = np.array([0.95, 0.97, 1.0])
    stats = (0.5 * c_photo, np.array([0.05, 0.1, 0.3]), 0.3 * c_photo)
    base = dict(ranges=synthetic_ranges(), budget=200, plausible=False, starts=1)
    sky_px = model.sky_at_pixels(pre2, sky_img)
    rules = {"sky_corrected": BrightPixelLight(pre2, sky_px, stats[0], stats[1], c_photo),
             "mean": CloudMeanLight(pre2, sky_px, stats[2], c_photo),
             "histogram": DisplayMeanLight(pre2, sky_px, hist, c_photo)}
    for rule, light in rules.items():
        est = pipeline.estimate(pre2, pipeline.EstimateSettings(**base, light=rule), target_hist=hist, c_in=c_photo,
                                sky=sky_img, light_stats=stats)
        for c in est.candidates:
            p = c.params
            want = light(np.array([[p.L_in, p.g, p.sigma_t, p.beta, p.L_amb]]))[0]
            assert np.allclose(p.c_in, want, atol=1e-6), rule
    # two rules: every candidate carries one of the two, the one it was scored with
    for pair, names in (("both", ("sky_corrected", "mean")), ("best", ("sky_corrected", "histogram"))):
        est = pipeline.estimate(pre2, pipeline.EstimateSettings(**base, light=pair), target_hist=hist, c_in=c_photo,
                                sky=sky_img, light_stats=stats)
        for c in est.candidates:
            p = c.params
            row = np.array([[p.L_in, p.g, p.sigma_t, p.beta, p.L_amb]])
            assert any(np.allclose(p.c_in, rules[n](row)[0], atol=1e-6) for n in names), pair
    off = pipeline.estimate(pre2, pipeline.EstimateSettings(**base, light="photo"), target_hist=hist, c_in=c_photo,
                            sky=sky_img, light_stats=stats)
    assert all(np.allclose(c.params.c_in, c_photo) for c in off.candidates)


def test_a_full_memo_keeps_the_remembered_rows_of_the_batch_that_clears_it(pre, monkeypatch):
    """A batch of remembered and new rows that overflows the memo: every row still gets
    its colour (the remembered ones used to be dropped with the memo: KeyError)."""
    from cloud_inverse.core.model import light_colour
    monkeypatch.setattr(light_colour, "MEMO", 3)
    light = BrightPixelLight(pre, _sky_px(pre), np.ones(3), SKY, np.ones(3))
    rows = np.array([[4.0, 0.7, s, 1.0, 0.0] for s in (0.06, 0.1, 0.3, 1.0)])
    first = light(rows[:2])
    both = light(rows[[0, 1, 2, 3]])                  # 2 remembered + 2 new > MEMO
    assert np.array_equal(both[:2], first)
    assert np.allclose(both, light.colours(rows))


def test_the_cloud_mean_rule_gives_the_colour_whose_mean_is_the_photos(pre):
    """A photo whose cloud mean is c·X̄ + mean_V(τ·S) (the candidate's own image, lit by
    c): the rule gives c back, for thin and dense candidates alike."""
    c_true = np.array([1.0, 0.62, 0.25])
    sky_px = (_sky_px(pre) * np.linspace(0.5, 1.5, pre.n_pixels, dtype=np.float32)[:, None])
    for p5 in (np.array([[4.0, 0.7, 0.06, 1.0, 0.0]]), np.array([[4.0, 0.7, 1.0, 1.0, 0.1]])):
        L = model.cloud_radiance(pre, p5, c_true, sky_px)[0]                 # (P, 3)
        vis = np.float32(p5[0, 2]) * pre.depth.astype(np.float32) >= VISIBLE_DEPTH
        light = CloudMeanLight(pre, sky_px, L[vis].mean(0), np.ones(3), max_pixels=pre.n_pixels)
        assert np.allclose(light(p5)[0], c_true, atol=1e-4), p5


def test_the_display_mean_rule_gives_the_colour_whose_histogram_means_are_the_photos(pre):
    """A photo histogram that is the candidate's own display histogram over its visible
    pixels, lit by a sunset's colour over a graded sky: the rule gives that colour back,
    thin and dense candidates alike, and whatever L_in the row carries (the colour is
    the ratio of the scales that match each channel's mean)."""
    c_true = np.array([1.0, 0.62, 0.25])
    sky_px = (_sky_px(pre) * np.linspace(0.5, 1.5, pre.n_pixels, dtype=np.float32)[:, None])
    for p5 in (np.array([[4.0, 0.7, 0.06, 1.0, 0.0]]), np.array([[4.0, 0.7, 1.0, 1.0, 0.1]])):
        L = model.cloud_radiance(pre, p5, c_true, sky_px)[0]                 # (P, 3)
        vis = np.float32(p5[0, 2]) * pre.depth.astype(np.float32) >= VISIBLE_DEPTH
        hist = histograms(L[vis].T, 256)
        light = DisplayMeanLight(pre, sky_px, hist, np.ones(3), max_pixels=pre.n_pixels)
        assert np.allclose(light(p5)[0], c_true, atol=0.01), p5
        dim = p5 * np.array([[0.7, 1, 1, 1, 0.7]])                           # L_in and L_amb × 0.7
        assert np.allclose(light(dim)[0], c_true, atol=0.02), dim


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_each_individual_is_scored_under_both_rules_and_keeps_the_better(pre, backend):
    """With BestOfLights the objective's O is the lower of the two rules' O for every
    individual, its κ_a the winner's, and the light then answers the winner's colour."""
    sky_px = _sky_px(pre)
    _, _, _, px = composed_source(48, 64)
    hist = histograms(px.T, 32)
    bright = BrightPixelLight(pre, sky_px, np.array([0.5, 0.5, 0.55]), SKY, np.array([0.9, 0.9, 1.0]))
    mean = CloudMeanLight(pre, sky_px, np.array([0.3, 0.28, 0.26]), np.array([0.9, 0.9, 1.0]))
    p5 = np.array([[4.0, 0.7, s, 1.0, 0.0] for s in (0.04, 0.1, 0.3, 1.0)])
    kap = np.array([0.0, 0.01])
    both_light = BestOfLights([bright, mean])
    try:
        objs = {n: KappaObjective(pre, hist, np.ones(3), sky_px, kap, backend=backend, light=light)
                for n, light in (("bright", bright), ("mean", mean), ("both", both_light))}
    except CloudInverseError:
        pytest.skip("no OpenCL device")
    one = {n: objs[n](p5) for n in ("bright", "mean")}
    o, k = objs["both"](p5)
    assert np.allclose(o, np.minimum(one["bright"][0], one["mean"][0]))
    r = both_light.rule_of(p5)
    assert np.array_equal(r, (one["mean"][0] < one["bright"][0]).astype(int))
    for i in range(p5.shape[0]):
        winner = (bright, mean)[r[i]]
        assert np.allclose(k[i], one[("bright", "mean")[r[i]]][1][i])
        assert np.allclose(both_light(p5[i:i + 1])[0], winner(p5[i:i + 1])[0])


def test_without_the_cloud_mean_the_rules_that_need_it_fall_back_to_the_bright_pixels():
    """An analysis made before Ī was measured (light_stats (M, S̄, None), or a 2-tuple)
    still gets the default rule, not the photo's colour or an error."""
    pre2, sky_img, _, px = composed_source(24, 32)
    hist = histograms(px.T, 32)
    c_photo = np.array([0.95, 0.97, 1.0])
    for stats in ((0.5 * c_photo, np.array([0.05, 0.1, 0.3]), None), (0.5 * c_photo, np.array([0.05, 0.1, 0.3]))):
        for rule in ("mean", "both"):
            _, obj = pipeline.make_problem(pre2, hist, c_photo, sky_img,
                                           pipeline.EstimateSettings(ranges=synthetic_ranges(), light=rule),
                                           light_stats=stats)
            # Plausible Clouds (the default) keeps the rule's colours to a sun's
            assert isinstance(obj.light, Sunlit) and isinstance(obj.light.rule, BrightPixelLight), (rule, len(stats))
            obj.close()
        # the histogram's means come from the photo's histogram, which every analysis has
        _, obj = pipeline.make_problem(pre2, hist, c_photo, sky_img,
                                       pipeline.EstimateSettings(ranges=synthetic_ranges(), light="best"),
                                       light_stats=stats)
        assert [type(r.rule) for r in obj.light.lights] == [BrightPixelLight, DisplayMeanLight]
        obj.close()


def test_a_suns_colour_is_no_bluer_than_white():
    """sunlight(c): G ≤ (1+s)·R and B ≤ (1+s)·G; colours that obey come back as they are,
    the others go to the nearest that obeys (least squares after dividing channel i by
    (1+s)^i: checked against a brute-force search over a grid of colours that obey)."""
    from cloud_inverse.core.model.light_colour import SUN_SLACK, sun_colour, sunlight
    rng = np.random.default_rng(0)
    w = (1.0 + SUN_SLACK) ** np.arange(3.0)
    c = rng.uniform(0.05, 1.0, (400, 3))
    s = sunlight(c)
    assert np.all(s[:, 1] <= (1 + SUN_SLACK) * s[:, 0] + 1e-12)
    assert np.all(s[:, 2] <= (1 + SUN_SLACK) * s[:, 1] + 1e-12)
    ok = (c[:, 1] <= (1 + SUN_SLACK) * c[:, 0]) & (c[:, 2] <= (1 + SUN_SLACK) * c[:, 1])
    assert ok.any() and (~ok).any()
    assert np.array_equal(s[ok], c[ok])
    assert np.allclose(sunlight(s), s)                                   # a projection
    g = np.linspace(0.0, 1.0, 41)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[(grid[:, 0] >= grid[:, 1]) & (grid[:, 1] >= grid[:, 2])]  # R ≥ G ≥ B after scaling
    for ci, si in zip(c[~ok][:20], s[~ok][:20]):
        d_grid = ((grid - ci / w) ** 2).sum(1).min()
        assert ((si - ci) ** 2 / w ** 2).sum() <= d_grid + 1e-9
    # a thin cloud's blue "sun" (render-back case12) becomes a white one, max channel 1
    sun = sun_colour(np.array([0.42, 0.55, 1.0]))
    assert sun.max() == 1.0 and np.all(np.diff(sun) <= SUN_SLACK) and sun.min() > 0.85
    warm = np.array([1.0, 0.62, 0.25])
    assert np.array_equal(sun_colour(warm), warm)


def test_with_plausible_clouds_every_candidates_sun_is_a_suns():
    """Plausible Clouds on: a blue photo colour and the blue light rules it feeds give
    suns no bluer than white (within the slack) for every candidate; off, the photo's
    colour stands as it was."""
    from cloud_inverse.core.model.light_colour import SUN_SLACK
    pre2, sky_img, _, px = composed_source(24, 32)
    hist = histograms(px.T, 32)
    c_blue = np.array([0.5, 0.7, 1.0])
    stats = (0.5 * c_blue, np.array([0.05, 0.1, 0.3]), 0.3 * c_blue)
    base = dict(ranges=synthetic_ranges(), budget=200, starts=1)
    for rule in ("photo", "best"):
        est = pipeline.estimate(pre2, pipeline.EstimateSettings(**base, light=rule), target_hist=hist,
                                c_in=c_blue, sky=sky_img, light_stats=stats)
        for c in est.candidates:
            col = np.asarray(c.params.c_in)
            assert col.max() == pytest.approx(1.0)
            assert np.all(col[1:] <= (1 + SUN_SLACK) * col[:-1] + 1e-9), (rule, col)
    off = pipeline.estimate(pre2, pipeline.EstimateSettings(**base, light="photo", plausible=False),
                            target_hist=hist, c_in=c_blue, sky=sky_img, light_stats=stats)
    assert all(np.allclose(c.params.c_in, c_blue) for c in off.candidates)


def test_a_candidates_colour_is_the_one_its_O_was_found_with_after_a_round_trip_and_a_full_memo():
    """BestOfLights remembers each row's winning rule by the row's bytes: a candidate
    re-expressed in another box's coordinates (the plausible band's, merged into the
    box's list) or found before the memo filled was given the first rule's colour, not
    the one its O was found with (artist scene A: O 0.365 reported, 0.540 for the colour
    Apply wrote). Problem.params asks again, so both agree."""
    from cloud_inverse.core import refine
    from cloud_inverse.core.model import light_colour
    from cloud_inverse.core.search import Problem
    from cloud_inverse.core.search.problem import kappa_grid
    pre2, sky_img, _, px = composed_source(24, 32)
    sky_px = model.sky_at_pixels(pre2, sky_img)
    hist = histograms(px.T, 32)
    from synthetic_case import TRUE
    blue, true = np.array([0.8, 0.9, 1.0]), np.array(TRUE.c_in)
    rules = BestOfLights([lambda p5: np.broadcast_to(blue, (len(p5), 3)),      # the first rule loses
                          lambda p5: np.broadcast_to(true, (len(p5), 3))])
    ranges = synthetic_ranges()
    obj = KappaObjective(pre2, hist, blue, sky_px, kappa_grid(ranges), light=rules, backend="numpy")
    prob = Problem(obj, ranges, blue)
    u = prob.to_u(TRUE.vector()[None])
    o, _ = prob.evaluate(u)
    assert rules.rule_of(prob.to_params(u))[0] == 1                           # the true colour wins
    trip = prob.to_u(prob.to_params(u) * (1 + 1e-15))                         # another box's coordinates
    light_colour_memo = light_colour.MEMO
    try:
        light_colour.MEMO = 1                                                   # and a memo that forgets
        rules.choose(np.zeros((2, 5)), np.zeros(2, int))
        p = prob.params(trip[0], np.zeros(3))
    finally:
        light_colour.MEMO = light_colour_memo
    assert np.allclose(p.c_in, true)
    assert refine.exact_o(obj, p) == pytest.approx(o[0], abs=1e-9)
    obj.close()
