"""The plausibility preference (search.plausible, model.looks, EstimateSettings.plausible)
on the analytic terms: the penalty and the band, off = the search as it was, on gives
up at most λ of O, recovers a plausible truth, picks the plausible one of two sets with
identical histograms, works with every optimiser, and spreads the top-k over looks."""
import numpy as np
import pytest

from cloud_inverse.core.model import compose as model, looks, objective
from cloud_inverse.core.params import Params
from cloud_inverse.core.pipeline import EstimateSettings, estimate
from cloud_inverse.core.search import Problem, kappa_grid, optimizers, plausible as plaus
from cloud_inverse.core.search.ga import GASettings
from cloud_inverse.core.search.synthetic import synthetic_precomputed, synthetic_ranges
from cloud_inverse.core.search.topk import TopK, look_distance
from cloud_inverse.core.io.procedural import synthetic_sky

from synthetic_case import TRUE, composed_source

#: a water cloud: in the band, inside the synthetic ranges
PLAUSIBLE = Params(L_in=3.0, g=0.8, sigma_t=0.35, beta=0.99, L_amb=0.1, kappa_a=(0.05, 0.03, 0.0),
                   c_in=TRUE.c_in)
FAST = GASettings(n_max=15, eps_O=0.0)


def _case(h, w, params, pre=None):
    if pre is None:
        pre, sky, _, px = composed_source(h, w, params)
    else:
        sky = synthetic_sky(pre.height, pre.width)
        px = model.compose_image(pre, params, sky).reshape(-1, 3)[pre.pixels]
    return pre, sky, objective.histograms(px.T, 32)


def _estimate(case, **kw):
    pre, sky, hist = case
    kw.setdefault("ranges", synthetic_ranges())
    return estimate(pre, EstimateSettings(**kw), target_hist=hist, c_in=TRUE.c_in, sky=sky)


def test_penalty_is_zero_in_the_band_and_bounded_outside():
    b, g = np.meshgrid(np.linspace(0.97, 1.0, 7), np.linspace(0.6, 0.9, 7))
    assert np.all(plaus.penalty(b, g) == 0)
    beta = np.linspace(0.0, 0.97, 50)
    p = plaus.penalty(beta, 0.75)
    assert np.all(np.diff(p) < 0) and np.all((p >= 0) & (p < 1))      # falls towards the band
    p = plaus.penalty(1.0, np.linspace(0.0, 0.6, 50))
    assert np.all(np.diff(p) < 0) and plaus.penalty(1.0, 0.95) > 0        # and above it
    # the motivating cloud (β 0.59, g 0, absorbing and isotropic) pays nearly the whole λ
    assert 0.9 < plaus.penalty(0.59, 0.0) < 1
    # just outside the band the penalty is small (linear at the edge)
    assert plaus.penalty(0.96, 0.75) == pytest.approx(0.01 / plaus.SCALE_BETA, rel=0.02)


def test_band_ranges_intersect_the_user_ranges():
    r = plaus.band_ranges(synthetic_ranges())
    assert r.beta == plaus.BAND_BETA and r.g == plaus.BAND_G and r.L_in == synthetic_ranges().L_in
    narrow = synthetic_ranges()
    narrow.g = (0.7, 0.99)
    assert plaus.band_ranges(narrow).g == (0.7, plaus.BAND_G[1])
    narrow.beta = (0.0, 0.5)
    assert plaus.band_ranges(narrow) is None


def test_problem_with_a_prior_scores_o_plus_weight_times_prior_and_keeps_raw_o():
    pre, sky, hist = _case(24, 32, TRUE)
    obj = objective.KappaObjective(pre, hist, TRUE.c_in, model.sky_at_pixels(pre, sky),
                                   kappa_grid(synthetic_ranges()))
    u = np.random.default_rng(0).random((8, 5))
    raw, _ = Problem(obj, synthetic_ranges(), TRUE.c_in).evaluate(u)
    p = Problem(obj, synthetic_ranges(), TRUE.c_in, prior=plaus.penalty_p5, weight=0.5, top_k=8)
    s, _ = p.evaluate(u)
    pen = plaus.penalty_p5(p.to_params(u))
    assert np.allclose(s, raw + 0.5 * pen) and pen.max() > 0
    i = np.argsort(s)
    assert np.allclose(p.top.o, s[i]) and np.allclose(p.top.raw, raw[i]) and np.allclose(p.top.prior, pen[i])
    r = p.result("x", [], 0, 0, "")
    assert r.O == pytest.approx(raw[i[0]]) and r.prior[0] == pytest.approx(pen[i[0]]) and r.weight == 0.5


@pytest.mark.parametrize("opt", ["memetic", "ga", "cmaes"])
def test_off_is_the_search_without_the_preference_bit_for_bit(opt):
    """plausible=False runs the optimiser on a plain Problem, as before the preference:
    the same candidates, O and parameters to the bit as that code path run by hand."""
    pre, sky, hist = case = _case(24, 32, TRUE)
    s = EstimateSettings(ranges=synthetic_ranges(), ga=FAST, optimizer=opt, seed=3, top_k=4, plausible=False)
    est = _estimate(case, ga=FAST, optimizer=opt, seed=3, top_k=4, plausible=False)
    obj = objective.KappaObjective(pre, hist, TRUE.c_in, model.sky_at_pixels(pre, sky), kappa_grid(s.ranges))
    p = Problem(obj, s.ranges, TRUE.c_in, budget=None if opt == "ga" else s.eval_budget(), top_k=4)
    kw = {"settings": FAST} if opt == "ga" else {"settings": FAST, "n_starts": s.starts} if opt == "memetic" else {}
    r = optimizers()[opt](p, seed=3, **kw)
    assert [(c.O, c.params) for c in est.candidates] == r.top
    assert est.search.history == r.history and est.search.n_evals == r.n_evals
    assert all(c.prior == 0.0 for c in est.candidates) and est.search.weight == 0.0


@pytest.mark.parametrize("opt", ["memetic", "ga", "cmaes", "gd", "random"])
def test_on_adds_a_band_search_gives_up_at_most_lambda_and_is_reproducible(opt):
    case = _case(24, 32, TRUE)
    kw = dict(ga=FAST, optimizer=opt, seed=5, top_k=4, budget=None if opt in ("ga", "memetic") else 200)
    off = _estimate(case, plausible=False, **kw)
    on = [_estimate(case, **kw) for _ in range(2)]
    assert [(c.O, c.params, c.prior) for c in on[0].candidates] == [(c.O, c.params, c.prior) for c in on[1].candidates]
    c = on[0].candidates
    assert c[0].O <= off.candidates[0].O + plaus.WEIGHT          # O given up ≤ λ (P < 1)
    assert all(0 <= x.prior < 1 for x in c) and on[0].search.weight == plaus.WEIGHT
    score = [x.O + plaus.WEIGHT * x.prior for x in c]
    assert score == sorted(score) and c[0].O == on[0].search.O
    # the band search spends up to BAND_SHARE × the box search's evaluations on top of
    # them (the GA, without a budget, to its own stop rules)
    n, n_off = on[0].search.n_evals, off.search.n_evals
    assert n_off < n <= n_off + round(plaus.BAND_SHARE * n_off) or opt == "ga"


def test_plausible_truth_is_recovered_at_the_o_of_off():
    """A water cloud as the source: on ends in the band, at O within λ of off (seeds 0, 1)."""
    case = _case(24, 32, PLAUSIBLE)
    for seed in range(2):
        off = _estimate(case, seed=seed, plausible=False).candidates[0]
        on = _estimate(case, seed=seed).candidates[0]
        assert on.prior == 0.0 and on.O <= off.O + plaus.WEIGHT, (seed, on, off.O)
        assert abs(on.params.g - PLAUSIBLE.g) < 0.15 and on.params.beta >= 0.97


def test_identical_histograms_the_plausible_set_wins():
    """Terms in which g does nothing (no single scattering, one g-free order) and β only
    through L_in·β²: an absorbing, isotropic source and a water cloud with L_in·β² equal
    give the same image. σ_t and L_amb are held at the source's (zero-width ranges), so
    the search's own noise stays below λ. Off ends anywhere on the valley; on ends in
    the band at the same O (within λ)."""
    pre = synthetic_precomputed(24, 32, orders=(2,), tail_beta=None)
    pre.single[:] = 0
    pre.multiple[:] = pre.multiple.mean(axis=1, keepdims=True)
    imp = Params(L_in=5.0, g=0.1, sigma_t=0.35, beta=0.6, L_amb=0.1, kappa_a=(0.05, 0.03, 0.0), c_in=TRUE.c_in)
    twin = Params(L_in=5.0 * 0.36, g=0.75, sigma_t=0.35, beta=1.0, L_amb=0.1, kappa_a=imp.kappa_a, c_in=TRUE.c_in)
    sky = synthetic_sky(pre.height, pre.width)
    assert np.allclose(model.compose_image(pre, imp, sky), model.compose_image(pre, twin, sky), rtol=1e-5)
    case = _case(0, 0, imp, pre)
    r = synthetic_ranges()
    r.sigma_t, r.L_amb = (imp.sigma_t, imp.sigma_t), (imp.L_amb, imp.L_amb)
    offs = [_estimate(case, seed=s, ranges=r, plausible=False).candidates[0] for s in range(3)]
    ons = [_estimate(case, seed=s, ranges=r).candidates[0] for s in range(3)]
    assert sum(plaus.penalty(c.params.beta, c.params.g) > 0 for c in offs) >= 2, [c.params for c in offs]
    for on, off in zip(ons, offs):
        assert on.prior == 0.0 and on.O <= off.O + plaus.WEIGHT, (on, off.O)


def test_topk_by_looks_keeps_the_better_of_two_alike():
    """TopK with a look: sets whose looks differ by less than d_min are one candidate
    (the better kept), however far apart in the box."""
    t = TopK(k=3, tol=0.05, look=lambda u, kap: u[:, :1] * 0.1, d_min=0.02)   # look = 0.1·u₀
    u = np.array([[0.0, 0, 0, 0, 0], [0.1, 1, 1, 1, 1], [0.5, 0, 0, 0, 0], [0.9, 0, 0, 0, 0], [1.0, 0, 0, 0, 0]])
    t.add(u, np.array([0.2, 0.1, 0.3, 0.4, 0.5]), np.zeros((5, 3)))
    # 0.0 and 0.1 look alike (0.01 apart): the better (0.1) stays; 0.9 and 1.0 likewise
    assert list(t.o) == [0.1, 0.3, 0.4] and np.allclose(t.u[:, 0], [0.1, 0.5, 0.9])
    t.add(np.array([[0.45, 1, 1, 1, 1]]), np.array([0.05]), np.zeros((1, 3)))
    assert list(t.o) == [0.05, 0.1, 0.4] and np.allclose(t.desc[:, 0], [0.045, 0.01, 0.09])


def test_on_spreads_the_top_k_over_distinct_looks():
    """With the preference the candidates' images differ by at least one histogram level
    on average (1/n_L over the cloud pixels); without it the top-k sit closer."""
    pre, sky, hist = case = _case(24, 32, TRUE)
    look = looks.Looks(pre, model.sky_at_pixels(pre, sky), TRUE.c_in, max_pixels=10 ** 6)

    def min_gap(est):
        lk = look(np.stack([c.params.vector() for c in est.candidates]),
                  np.array([c.params.kappa_a for c in est.candidates]))
        return (look_distance(lk[:, None], lk[None]) + np.eye(len(lk))).min()

    on = _estimate(case, seed=1, top_k=4)
    off = _estimate(case, seed=1, top_k=4, plausible=False)
    assert len(on.candidates) == 4 and min_gap(on) >= 1.0 / 32 > min_gap(off)


def test_looks_are_the_composed_images():
    pre, sky, _ = _case(24, 32, TRUE)
    sky_px = model.sky_at_pixels(pre, sky)
    lk = looks.Looks(pre, sky_px, TRUE.c_in, max_pixels=10 ** 6)(
        np.stack([TRUE.vector(), PLAUSIBLE.vector()]), np.array([TRUE.kappa_a, PLAUSIBLE.kappa_a]))
    from cloud_inverse.core.colour import linear_to_srgb
    ref = linear_to_srgb(np.clip(model.compose_image(pre, PLAUSIBLE, sky).reshape(-1, 3)[pre.pixels], 0, 1))
    assert lk.shape == (2, pre.n_pixels * 3) and np.allclose(lk[1], ref.ravel(), atol=1e-5)
    sub = looks.Looks(pre, sky_px, TRUE.c_in, max_pixels=50)(TRUE.vector(), np.array(TRUE.kappa_a))
    assert 3 * 50 // 2 <= sub.shape[1] <= 3 * 50


def test_cli_flag_turns_it_off():
    from cloud_inverse import cli
    base = ["estimate", "--blend", "s.blend", "--photo", "p.jpg", "--out", "o"]
    assert cli.build_parser().parse_args(base).no_plausible is False
    assert cli.build_parser().parse_args([*base, "--no-plausible"]).no_plausible is True
    assert EstimateSettings().plausible is True
