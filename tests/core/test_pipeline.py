"""The estimation pipeline end to end on analytic terms: candidates, images, settings."""
import numpy as np
import pytest

from cloud_inverse.core.baselines import colour_transfer
from cloud_inverse.core.model import compose as model, objective
from cloud_inverse.core.errors import Cancelled, CloudInverseError
from cloud_inverse.core.pipeline import EstimateSettings, estimate
from cloud_inverse.core.search.ga import GASettings
from cloud_inverse.core.search.plausible import BAND_SHARE, WEIGHT
from cloud_inverse.core.search.synthetic import synthetic_ranges

from synthetic_case import TRUE, composed_source


@pytest.fixture(scope="module")
def case():
    pre, sky, img, px = composed_source(24, 32)
    return pre, sky, objective.histograms(px.T, 32), img


def _settings(**kw):
    return EstimateSettings(ranges=synthetic_ranges(), ga=GASettings(n_max=15, eps_O=0.0), top_k=4, **kw)


def test_candidates_ranked_distinct_with_images(case):
    pre, sky, hist, _ = case
    # the sky arrives at another size (the photo's) and is resized to the model's
    big_sky = np.repeat(np.repeat(sky, 2, 0), 2, 1)
    est = estimate(pre, _settings(seed=3), target_hist=hist, c_in=TRUE.c_in, sky=big_sky)
    c = est.candidates
    assert [x.rank for x in c] == list(range(1, len(c) + 1)) and len(c) >= 2
    # ranked by O + λ·P (the plausibility preference, on by default), O the raw difference
    assert all(a.O + WEIGHT * a.prior <= b.O + WEIGHT * b.prior for a, b in zip(c, c[1:]))
    assert c[0].O == pytest.approx(est.search.O)
    assert c[0].image.shape == (pre.height, pre.width, 3)
    assert c[0].params.c_in == TRUE.c_in
    # the image is the model's prediction: its histogram gives the candidate's O
    lin = c[0].image.reshape(-1, 3)[pre.pixels]
    assert objective.objective(objective.histograms(lin.T, 32), hist) == pytest.approx(c[0].O, abs=0.02)
    u = np.array([(x.params.vector() - [0, 0, 0, 0, 0]) / [10, 0.9, 1, 1, 1] for x in c])
    d = np.abs(u[:, None] - u[None]).max(-1) + np.eye(len(c))
    assert d.min() > 0.05


def test_same_seed_same_candidates(case):
    pre, sky, hist, _ = case
    a = estimate(pre, _settings(seed=7), target_hist=hist, c_in=TRUE.c_in, sky=sky)
    b = estimate(pre, _settings(seed=7), target_hist=hist, c_in=TRUE.c_in, sky=sky)
    assert [x.O for x in a.candidates] == [x.O for x in b.candidates]
    assert a.candidates[0].params == b.candidates[0].params


@pytest.mark.parametrize("opt", ["cmaes", "gd", "random"])
def test_other_optimizers_and_metrics_run(case, opt):
    pre, sky, hist, _ = case
    s = _settings(optimizer=opt, objective="bhattacharyya", budget=60)
    est = estimate(pre, s, target_hist=hist, c_in=TRUE.c_in, sky=sky)
    # the plausibility preference's band search adds BAND_SHARE × the box search's
    assert est.search.n_evals <= 60 * (1 + BAND_SHARE) and np.isfinite(est.candidates[0].O)


def test_pixel_objective_needs_aligned_source(case):
    pre, sky, hist, img = case
    with pytest.raises(CloudInverseError):
        estimate(pre, _settings(objective="pixel"), target_hist=hist, c_in=TRUE.c_in, sky=sky)
    est = estimate(pre, _settings(objective="pixel"), target_hist=hist, c_in=TRUE.c_in, sky=sky,
                   target_pixels=img.reshape(-1, 3)[pre.pixels])
    assert est.candidates[0].O < 0.05


def test_progress_and_cancel(case):
    pre, sky, hist, _ = case
    seen = []
    estimate(pre, _settings(), target_hist=hist, c_in=TRUE.c_in, sky=sky, progress=lambda f, s: seen.append(f))
    assert seen and seen[-1] == 1.0 and all(0 <= f <= 1 for f in seen)
    calls = []
    with pytest.raises(Cancelled):
        estimate(pre, _settings(), target_hist=hist, c_in=TRUE.c_in, sky=sky,
                 cancel=lambda: calls.append(1) or len(calls) > 3)


def test_presets_default_memetic_on_full_budget_and_paper_ga(case):
    pre, sky, hist, _ = case
    d = EstimateSettings.preset(ranges=synthetic_ranges())
    assert d.optimizer == "memetic" and d.eval_budget() == d.starts * (20 + 100 * 19) and d.starts == 2
    p = EstimateSettings.preset("paper", ranges=synthetic_ranges())
    assert p.optimizer == "ga" and (p.ga.eps_O, p.ga.n_suc, p.ga.n_max) == (0.5, 20, 100)
    # the paper's ε_O stops the GA once O < 0.5; the default spends its whole budget
    est = estimate(pre, p, target_hist=hist, c_in=TRUE.c_in, sky=sky)
    assert est.search.stop_reason == "eps_O" or est.search.O >= 0.5
    s = EstimateSettings.preset(ranges=synthetic_ranges(), budget=200)
    est = estimate(pre, s, target_hist=hist, c_in=TRUE.c_in, sky=sky)
    assert est.search.optimizer == "memetic" and est.search.n_evals == 2 * 200 * (1 + BAND_SHARE)
    one = estimate(pre, EstimateSettings.preset(ranges=synthetic_ranges(), budget=200, starts=1),
                   target_hist=hist, c_in=TRUE.c_in, sky=sky)
    assert one.search.n_evals == 200 * (1 + BAND_SHARE)
    with pytest.raises(CloudInverseError):
        EstimateSettings.preset("fastest")


def test_bad_settings_are_clear_errors(case):
    pre, sky, hist, _ = case
    with pytest.raises(CloudInverseError):
        estimate(pre, _settings(optimizer="simplex"), target_hist=hist, c_in=TRUE.c_in, sky=sky)
    with pytest.raises(CloudInverseError):
        estimate(pre, _settings(), target_hist=None, c_in=TRUE.c_in, sky=sky)


def test_reinhard_transfer_matches_target_statistics_on_cloud_pixels_only():
    rng = np.random.default_rng(0)
    src = rng.random((20, 30, 3)).astype(np.float32) * 0.5 + 0.1
    tgt = (rng.random((10, 10, 3)) * [0.3, 0.2, 0.1] + [0.5, 0.3, 0.1]).astype(np.float32)
    m = np.zeros((20, 30), bool)
    m[5:15, 5:25] = True
    out = colour_transfer.transfer(src, m, tgt, np.ones((10, 10), bool))
    assert np.allclose(out[~m], src[~m])
    lab_o, lab_t = colour_transfer.rgb_to_lab(out[m]), colour_transfer.rgb_to_lab(tgt.reshape(-1, 3))
    assert np.allclose(lab_o.mean(0), lab_t.mean(0), atol=1e-3)
    assert np.allclose(lab_o.std(0), lab_t.std(0), rtol=1e-2)
    x = rng.random((50, 3)) * 0.8 + 0.05
    assert np.allclose(colour_transfer.lab_to_rgb(colour_transfer.rgb_to_lab(x)), x, atol=1e-9)


def test_experiment_command_json(tmp_path):
    """`experiment optimizers --json` on a tiny procedural case: one JSON line with
    mean and std per optimiser, equal budgets (precompute through a temporary cache)."""
    import json
    import subprocess
    import sys
    pytest.importorskip("cloud_inverse.core.io.procedural")
    from conftest import REPO
    r = subprocess.run([sys.executable, "-m", "cloud_inverse", "experiment", "optimizers", "--runs", "2",
                        "--grid", "32", "--width", "48", "--height", "36", "--spp", "8", "--generations", "3",
                        "--optimizers", "ga,gd,cmaes,random", "--cache", str(tmp_path), "--json"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["budget"] == 20 + 3 * 19 and set(out["results"]) == {"ga", "gd", "cmaes", "random"}
    for v in out["results"].values():
        assert 0 <= v["mean"] <= 2 and v["std"] >= 0 and v["mean_evals"] <= out["budget"]
