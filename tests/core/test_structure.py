"""Structure descriptors and the structure term of the search (model/structure.py, issue #17)."""
import numpy as np
import pytest

from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.model import compose as model, objective, structure as st
from cloud_inverse.core.model.visible import visible_pixels
from cloud_inverse.core.pipeline import EstimateSettings, estimate
from cloud_inverse.core.search import Problem, kappa_grid, optimizers
from cloud_inverse.core.search.ga import GASettings
from cloud_inverse.core.search.synthetic import synthetic_ranges

from synthetic_case import TRUE, composed_source


def _blob(n: int, soft: float = 0.0, seed: int = 0):
    """A cloud-like test image at n × n px: (display (n, n, 3), mask (n, n)). A disc of
    radius 0.4 frame with a lit top, a shaded base and a few bumps, its edge faded over
    ``soft`` of the radius (0: crisp). Drawn from continuous coordinates, so two sizes
    show the same picture."""
    y, x = (np.mgrid[0:n, 0:n] + 0.5) / n - 0.5
    r = np.hypot(x, y) / 0.4
    rng = np.random.default_rng(seed)
    bumps = sum(0.08 * np.sin(2 * np.pi * (fx * x + fy * y) + ph)
                for fx, fy, ph in rng.uniform([-4, -4, 0], [4, 4, 6.3], (6, 3)))
    v = 0.55 - 0.5 * y + bumps
    fade = np.clip((1 - r) / soft, 0, 1) if soft > 0 else 1.0
    v = np.clip(0.15 + (v - 0.15) * fade, 0, 1)
    mask = r < 1
    return np.repeat(v[..., None], 3, -1).astype(np.float32), mask


def test_descriptors_ignore_resolution_but_see_a_soft_edge():
    d_small = st.image_descriptors(*_blob(60))
    d_big = st.image_descriptors(*_blob(180))
    d_soft = st.image_descriptors(*_blob(180, soft=0.6))
    same = float(st.distance(d_small, d_big))
    assert same < 0.03
    assert float(st.distance(d_big, d_soft)) > 3 * same
    # the profile of a soft edge rises from the silhouette inwards; a crisp one stays flat
    prof = st.GROUPS[1][1]
    assert d_soft[prof][0] < d_big[prof][0] - 0.1


def test_descriptors_are_ratios_so_a_gain_drops_out():
    img, mask = _blob(80)
    a = st.image_descriptors(np.clip(img, 0.2, 1), mask)
    b = st.image_descriptors(0.8 * np.clip(img, 0.2, 1), mask)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_distance_is_zero_on_itself_and_counts_a_missing_group_as_one():
    d = st.image_descriptors(*_blob(50))
    assert float(st.distance(d, d)) == 0.0
    e = d.copy()
    e[st.GROUPS[2][1]] = np.nan
    assert float(st.distance(d, e)) == pytest.approx(1 / 3)


def test_sample_is_seeded_and_inside_the_mask():
    _, mask = _blob(100)
    a, b = st.sample(mask, 200, seed=4), st.sample(mask, 200, seed=4)
    assert np.array_equal(a.centre, b.centre) and 100 <= a.centre.size <= 300
    assert mask.ravel()[a.centre].all()
    ok = a.nx >= 0
    assert mask.ravel()[a.nx[ok]].all()
    assert not np.array_equal(a.centre, st.sample(mask, 200, seed=5).centre)


@pytest.fixture(scope="module")
def case():
    pre, sky, img, px = composed_source(24, 32)
    vis = np.zeros(pre.height * pre.width, bool)
    vis[pre.pixels[visible_pixels(pre, TRUE.sigma_t)]] = True
    target = st.photo_descriptors(img, vis.reshape(pre.height, pre.width))
    return pre, sky, img, px, target


def test_the_search_side_matches_the_full_image_function(case):
    pre, sky, img, _, target = case
    ms = st.ModelStructure(pre, model.sky_at_pixels(pre, sky), TRUE.c_in, target)
    d = ms(TRUE.vector()[None], np.array([TRUE.kappa_a]))
    assert d.shape == (1,) and d[0] < 0.01
    assert st.candidate_distance(pre, img, TRUE.sigma_t, target) < 0.01
    # another cloud is further away
    other = TRUE.vector().copy()
    other[2] *= 0.3
    assert ms(other[None], np.array([TRUE.kappa_a]))[0] > d[0]


def test_problem_scores_o_plus_weighted_structure_and_keeps_both(case):
    pre, sky, _, px, target = case
    sky_px = model.sky_at_pixels(pre, sky)
    obj = objective.KappaObjective(pre, objective.histograms(px.T, 32), TRUE.c_in, sky_px,
                                   kappa_grid(synthetic_ranges()), threads=1)
    ms = st.ModelStructure(pre, sky_px, TRUE.c_in, target)
    prob = Problem(obj, synthetic_ranges(), TRUE.c_in, budget=40, structure=ms, structure_weight=2.0)
    u = np.random.default_rng(0).random((8, 5))
    s, kappa = prob.evaluate(u)
    raw, _ = obj(prob.to_params(u))
    np.testing.assert_allclose(s, raw + 2.0 * ms(prob.to_params(u), kappa), rtol=1e-6)
    res = optimizers()["random"](prob, seed=0)
    top = res.to_dict()["top"]
    assert res.structure_weight == 2.0 and len(res.structure) == len(res.top)
    assert all(t["O"] + 2.0 * t["structure"] == pytest.approx(o) for t, o in zip(top, prob.top.o))
    assert res.O == pytest.approx(top[0]["O"])


def test_estimate_reports_structure_and_the_term_needs_the_photos_descriptors(case):
    pre, sky, _, px, target = case
    hist = objective.histograms(px.T, 32)
    s = EstimateSettings(ranges=synthetic_ranges(), ga=GASettings(n_max=6, eps_O=0.0), top_k=3, structure=1.0)
    est = estimate(pre, s, target_hist=hist, c_in=TRUE.c_in, sky=sky, structure_target=target)
    assert all(c.structure is not None and c.structure >= 0 for c in est.candidates)
    assert est.search.structure_weight == 1.0
    off = estimate(pre, EstimateSettings(ranges=synthetic_ranges(), ga=GASettings(n_max=6, eps_O=0.0), top_k=3),
                   target_hist=hist, c_in=TRUE.c_in, sky=sky)
    assert all(c.structure is None for c in off.candidates) and off.search.structure_weight == 0.0
    with pytest.raises(CloudInverseError, match="structure"):
        estimate(pre, s, target_hist=hist, c_in=TRUE.c_in, sky=sky)


def test_estimate_takes_a_structure_weight_off_by_default():
    import argparse
    from cloud_inverse.commands import estimate as cmd
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    base = ["--blend", "s.blend", "--photo", "p.jpg", "--out", "o"]
    assert p.parse_args(base).structure == 0.0
    assert p.parse_args(base + ["--structure", "2.5"]).structure == 2.5
    assert p.parse_args(base + ["--structure-search", "rank"]).structure_search == "rank"
    with pytest.raises(SystemExit):
        p.parse_args(base + ["--structure", "-1"])


@pytest.mark.parametrize("scored", ["band", "rank"])
def test_split_never_ranks_first_a_worse_score_than_the_histogram_only_search(case, scored):
    pre, sky, _, px, target = case
    hist = objective.histograms(px.T, 32)

    def settings(**kw):
        return EstimateSettings(ranges=synthetic_ranges(), ga=GASettings(n_max=6, eps_O=0.0), top_k=3, seed=2, **kw)
    plain = estimate(pre, settings(), target_hist=hist, c_in=TRUE.c_in, sky=sky, structure_target=target)
    split = estimate(pre, settings(structure=5.0, structure_search=scored), target_hist=hist, c_in=TRUE.c_in,
                     sky=sky, structure_target=target)
    ms = st.ModelStructure(pre, model.sky_at_pixels(pre, sky), TRUE.c_in, target, seed=2)
    b = plain.candidates[0].params
    s_plain = plain.candidates[0].O + 5.0 * ms(b.vector()[None], np.array([b.kappa_a]))[0]
    s_split = split.candidates[0].O + 5.0 * split.search.structure[0]
    # the plausibility penalty (λ·P < λ) may reorder near-ties either way
    assert s_split <= s_plain + 0.02 + 1e-9


def test_quantiles_interpolate_between_order_statistics():
    x = np.array([[3.0, 0.0, 1.0, 2.0, np.inf]])
    q = st._quantiles(x, np.array([4]), np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(q, [[0.0, 1.5, 3.0]])
    assert np.isnan(st._quantiles(np.full((1, 3), np.inf), np.array([0]), np.array([0.5]))).all()


def test_smoothing_keeps_the_sky_out_and_flat_clouds_flat():
    _, mask = _blob(60)
    img = np.where(mask[..., None], 0.7, 0.05).astype(np.float32) * np.ones(3, np.float32)
    out = st.smooth_in_mask(img, mask, 2)
    np.testing.assert_allclose(out[mask], 0.7, rtol=1e-6)
    np.testing.assert_array_equal(out[~mask], img[~mask])
    assert st.smooth_in_mask(img, mask, 0) is img
    # the box grows with the cloud's size: the same share of it at any resolution
    assert st.smooth_px(20.0) == 1 and st.smooth_px(50.0) == 2


def test_grain_moves_the_smoothed_descriptors_less():
    """Pixel-scale noise (the model's Monte-Carlo grain) raises the local contrast of
    an otherwise smooth cloud; the descriptors of photo_descriptors (smoothed at a share
    of the cloud's size) see less of it than those of the raw brightness."""
    from cloud_inverse.core.colour import linear_to_srgb, srgb_to_linear
    disp, mask = _blob(240)
    lin = srgb_to_linear(disp)
    noisy = np.clip(lin * (1 + 0.15 * np.random.default_rng(1).standard_normal(lin.shape[:2]))[..., None], 0, 1)
    raw = float(st.distance(st.image_descriptors(linear_to_srgb(noisy), mask, st.FULL_SAMPLES),
                            st.image_descriptors(linear_to_srgb(lin), mask, st.FULL_SAMPLES)))
    smooth = float(st.distance(st.photo_descriptors(noisy, mask), st.photo_descriptors(lin, mask)))
    assert smooth < 0.6 * raw


def test_smoothed_terms_compose_the_smoothed_image(case):
    """The model's radiance is linear in the terms: composing the box-averaged terms
    gives the box average of the composed sun and ambient light (g = 0: the phase is
    the same for every pixel)."""
    pre = case[0]
    p5 = TRUE.vector()[None].copy()
    p5[0, 1] = 0.0
    lit = objective.TermTable(pre)(p5)[0][0]
    img = np.zeros(pre.height * pre.width, np.float32)
    img[pre.pixels] = lit
    want = st.smooth_in_mask(img.reshape(pre.height, pre.width), pre.mask(), 1).ravel()[pre.pixels]
    cols = np.arange(0, pre.n_pixels, 3)
    got = objective.TermTable(st.smoothed_terms(pre, cols, 1))(p5)[0][0]
    np.testing.assert_allclose(got, want[cols], rtol=2e-3, atol=1e-6)
    assert st.smoothed_terms(pre, cols, 0).single.shape == (pre.sigma.size, cols.size)


def test_visibility_nodes_are_finer_than_the_sigma_grid(case):
    pre, sky, _, _, target = case
    ms = st.ModelStructure(pre, model.sky_at_pixels(pre, sky), TRUE.c_in, target)
    assert set(np.round(pre.sigma, 12)) <= set(np.round(ms.sigma, 12))
    assert ms.sigma.size > pre.sigma.size and np.all(np.diff(ms.sigma) > 0)
    assert ms.node(np.array([ms.sigma[3] + 1e-9, ms.sigma[3] - 1e-9])).tolist() == [3, 2]
