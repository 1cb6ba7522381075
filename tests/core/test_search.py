"""The GA and the baselines on analytic terms: coding, operators, stopping,
reproducibility, budgets, top-k, and the synthetic recovery of paper Fig. 5."""
import os

import numpy as np
import pytest

from cloud_inverse.core.model import compose as model, objective
from cloud_inverse.core.errors import Cancelled
from cloud_inverse.core.search import Problem, kappa_grid, optimizers
from cloud_inverse.core.search import ga
from cloud_inverse.core.search.topk import TopK
from cloud_inverse.core.search.synthetic import synthetic_ranges

from synthetic_case import TRUE, composed_source


def make_objective(h=24, w=32, n_levels=32, params=TRUE, **kw):
    pre, sky, _, px = composed_source(h, w, params)
    target = objective.histograms(px.T, n_levels)
    return objective.KappaObjective(pre, target, params.c_in, model.sky_at_pixels(pre, sky),
                                    kappa_grid(synthetic_ranges()), **kw)


@pytest.fixture(scope="module")
def obj():
    return make_objective()


@pytest.mark.parametrize("gray", [False, True])
def test_genome_coding_roundtrip_32_bits(gray):
    u = np.random.default_rng(0).random((7, 5))
    bits = ga.encode(u, gray)
    assert bits.shape == (7, 160) and set(np.unique(bits)) <= {0, 1}
    assert np.allclose(ga.decode(bits, gray), u, atol=2 ** -32)


def test_scaled_fitness_keeps_mean_and_doubles_best():
    o = np.array([0.1, 0.3, 0.5, 0.9, 1.5])
    f = 1 / (o + 1)
    fs = ga.scaled_fitness(o, 2.0)
    assert fs.mean() == pytest.approx(f.mean()) and (fs >= 0).all()
    assert fs.max() == pytest.approx(2 * f.mean()) or fs.min() == pytest.approx(0, abs=1e-12)
    assert np.all(np.diff(fs[np.argsort(o)]) <= 1e-12)


def test_next_generation_keeps_elite_and_crosses_two_points():
    rng = np.random.default_rng(1)
    pop = np.zeros((20, 160), np.uint8)
    pop[10:] = 1
    o = np.linspace(1, 0, 20)
    new, n = ga.next_generation(rng, pop, o, ga.GASettings(p_mutation=0.0, p_crossover=1.0))
    assert n == 19 and (new[0] == pop[19]).all()
    for kid in new[1:]:
        changes = np.count_nonzero(np.diff(kid.astype(int)))
        assert changes in (0, 1, 2)       # two cut points, parents constant strings


def test_ga_reproducible_per_seed_and_seeds_differ(obj):
    runs = []
    for seed in (5, 5, 6):
        p = Problem(obj, synthetic_ranges(), TRUE.c_in)
        runs.append(ga.run(p, seed=seed, n_max=8, eps_O=0.0))
    assert runs[0].O == runs[1].O and runs[0].best == runs[1].best
    assert runs[0].history == runs[1].history
    assert runs[0].best != runs[2].best


def test_ga_stop_criteria(obj):
    p = Problem(obj, synthetic_ranges(), TRUE.c_in)
    r = ga.run(p, seed=0, eps_O=10.0)
    assert r.stop_reason == "eps_O" and r.n_iterations == 0 and r.n_evals == 20
    p = Problem(obj, synthetic_ranges(), TRUE.c_in)
    r = ga.run(p, seed=0, eps_O=0.0, n_suc=3, n_max=200)
    assert r.stop_reason in ("n_suc", "n_max")
    h = r.history
    assert r.stop_reason != "n_suc" or h[-1] == h[-4]
    p = Problem(obj, synthetic_ranges(), TRUE.c_in)
    r = ga.run(p, seed=0, eps_O=10.0, n_suc=1, n_max=7, force_n_max=True)
    assert r.stop_reason == "n_max" and r.n_iterations == 7 and r.n_evals == 20 + 7 * 19
    assert all(a >= b for a, b in zip(r.history, r.history[1:]))


@pytest.mark.parametrize("name", ["ga", "memetic", "ga_sga", "gd", "gd1", "cmaes", "random"])
def test_every_optimizer_respects_budget_and_reports(obj, name):
    seen = []
    p = Problem(obj, synthetic_ranges(), TRUE.c_in, budget=None if name == "ga" else 120,
                progress=lambda f, s: seen.append((f, s)))
    kw = {"n_max": 5} if name == "ga" else {}
    r = optimizers()[name](p, seed=2, **kw)
    assert r.n_evals <= (20 + 5 * 19 if name == "ga" else 120)
    assert np.isfinite(r.O) and r.O == min(o for o, _ in r.top)
    assert len(r.best.kappa_a) == 3 and r.best.c_in == TRUE.c_in
    lo, hi = synthetic_ranges().lo_hi()
    v = r.best.vector()
    assert np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12)
    assert seen or name == "gd1"


def test_cancel_raises_promptly(obj):
    n = []
    p = Problem(obj, synthetic_ranges(), TRUE.c_in, cancel=lambda: n.append(1) or len(n) > 2)
    with pytest.raises(Cancelled):
        ga.run(p, seed=0, n_max=50, eps_O=0.0)
    assert len(n) == 3


def test_topk_keeps_distinct_best():
    t = TopK(k=3, tol=0.05)
    t.add(np.array([[0.5] * 5, [0.51] * 5, [0.9] * 5, [0.1] * 5, [0.3] * 5]),
          np.array([0.2, 0.1, 0.3, 0.4, 0.5]), np.zeros((5, 3)))
    assert list(t.o) == [0.1, 0.3, 0.4]
    assert np.allclose(t.u[0], 0.51)        # the better of the two neighbours
    t.add(np.array([[0.52] * 5]), np.array([0.05]), np.zeros((1, 3)))
    assert list(t.o) == [0.05, 0.3, 0.4] and len(t) == 3


def test_memetic_reproducible_and_spends_the_budget(obj):
    r = [optimizers()["memetic"](Problem(obj, synthetic_ranges(), TRUE.c_in, budget=300), seed=4)
         for _ in range(2)]
    assert r[0].O == r[1].O and r[0].best == r[1].best
    assert r[0].n_evals == 300 and r[0].optimizer == "memetic"
    assert all(a >= b for a, b in zip(r[0].history, r[0].history[1:]))
    # without a budget it takes the GA's, n + (n - 1) n_max
    p = Problem(obj, synthetic_ranges(), TRUE.c_in)
    assert optimizers()["memetic"](p, seed=0, n_max=4).n_evals == 20 + 4 * 19


def test_brightness_space_round_trip_and_fixed_brightness(obj):
    """memetic._BrightnessSpace: y = u at the reference, to_u inverts to_y, and moving
    g or β at fixed y keeps the cloud's mean sun-lit and ambient brightness."""
    from cloud_inverse.core.search import memetic
    p = Problem(obj, synthetic_ranges(), TRUE.c_in, budget=100)
    seg = memetic._Segment(p, 100)
    u = np.random.default_rng(3).random((6, 5)) * 0.6 + 0.2
    bs = memetic._BrightnessSpace(seg, obj.mean_terms, u[0])
    y = bs.to_y(u)
    assert np.allclose(y[0], u[0]) and np.allclose(bs.to_u(y), u, atol=1e-9)
    y2 = np.repeat(y[:1], 3, 0)
    y2[:, 1] += [0.0, 0.1, -0.1]
    y2[:, 3] += [0.1, 0.0, -0.1]
    v = p.to_params(bs.to_u(y2))
    A, B = obj.mean_terms(v)
    v0 = p.to_params(u[:1])
    A0, B0 = obj.mean_terms(v0)
    assert np.allclose(v[:, 0] * A, v0[0, 0] * A0[0]) and np.allclose(v[:, 4] * B, v0[0, 4] * B0[0])


@pytest.mark.parametrize("kw", [{"space": "box", "ga_brightness": False, "n_probe": 1}, {"n_starts": 2}])
def test_memetic_variants_spend_the_budget(obj, kw):
    r = optimizers()["memetic"](Problem(obj, synthetic_ranges(), TRUE.c_in, budget=400), seed=1, **kw)
    assert r.n_evals == 400 and np.isfinite(r.O)


# -- synthetic recovery (paper Fig. 5): a source composed by the model from known
# parameters, recovered by the product's default search (memetic: two GA runs and
# CMA-ES polishes in brightness coordinates) on the GA's budget of 1920 evaluations.
# The case matters: a histogram ignores where pixels are, so the objective has a long
# curved near-degenerate valley (L_in, g, beta trade off at fixed mean brightness) whose
# floor away from the truth sits at O = 0.01-0.03 here (72x96, ~2.2k px, n_L = 32).
# The suite runs RECOVERY_SEEDS seeds and asserts that >= 95 % of them reach O <= 0.02;
# CLOUD_INVERSE_FULL_RECOVERY=1 runs 100 seeds for memetic, cmaes and the GA (the
# measured rates: docs/design-notes.md, "Synthetic recovery").
RECOVERY_BUDGET = 20 + 100 * 19
RECOVERY_SEEDS = 25


def _recover(obj, name, seed):
    p = Problem(obj, synthetic_ranges(), TRUE.c_in, budget=None if name == "ga" else RECOVERY_BUDGET)
    kw = {"eps_O": 0.0, "force_n_max": True} if name == "ga" else {}
    return optimizers()[name](p, seed=seed, **kw).O


@pytest.fixture(scope="module")
def recovery_obj():
    return make_objective(72, 96, 32, threads=1, backend="numpy")


def test_synthetic_recovery_ci(recovery_obj):
    finals = np.array([_recover(recovery_obj, "memetic", s) for s in range(RECOVERY_SEEDS)])
    assert np.sum(finals <= 0.02) >= int(np.ceil(0.95 * RECOVERY_SEEDS)), np.round(finals, 4)


@pytest.mark.skipif(not os.environ.get("CLOUD_INVERSE_FULL_RECOVERY"),
                    reason="100-seed recovery (minutes); set CLOUD_INVERSE_FULL_RECOVERY=1")
@pytest.mark.parametrize("name", ["memetic", "cmaes", "ga"])
def test_synthetic_recovery_95_of_100(recovery_obj, name):
    finals = np.array([_recover(recovery_obj, name, s) for s in range(100)])
    assert np.sum(finals <= 0.02) >= 95, (np.sum(finals <= 0.02), finals.mean())
