"""Refine Best (core.refine): the quiet precompute on the best candidate's own σ and g
nodes gives the same image with less Monte Carlo noise, and the polish on it never
ranks the candidate worse than it scored there before."""
import dataclasses

import cv2
import numpy as np
import pytest

from cloud_inverse.core import pipeline, refine
from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.io import procedural
from cloud_inverse.core.model import compose as model
from cloud_inverse.core.params import Params
from cloud_inverse.core.photo import analyze_photo
from cloud_inverse.core.precompute import PrecomputeConfig, g_grid, precompute, sigma_grid
from cloud_inverse.core.precompute.config import g_windows
from cloud_inverse.core.search.ga import GASettings
from cloud_inverse.core.search.plausible import WEIGHT


@pytest.fixture(scope="module")
def scene():
    return procedural.default_scene(shape=(40, 26, 40), width=96, height=72)


CFG = PrecomputeConfig(n_m=2, k_max=8, spp=90, seed=0, n_sigma=8, n_g=6)
DENSE = Params(L_in=6.0, g=0.8, sigma_t=0.9, beta=1.0, L_amb=0.05)


def test_the_nodes_are_the_cubic_stencil_and_the_windows_those_of_the_whole_range(scene):
    pre_s, pre_g = sigma_grid(CFG, scene.volume), g_grid(CFG)
    nodes = refine.stencil_nodes(pre_s, 0.5 * (pre_s[3] + pre_s[4]))
    assert np.allclose(nodes, pre_s[2:6])
    assert np.allclose(refine.stencil_nodes(pre_s, pre_s[-1]), pre_s[-4:])     # the end: shifted inward
    cfg = refine.refine_config(CFG, pre_s, pre_g, DENSE)
    assert len(cfg.sigma_nodes) == 4 and len(cfg.g_nodes) == 4
    assert np.allclose(sigma_grid(cfg, scene.volume), cfg.sigma_nodes) and np.allclose(g_grid(cfg), cfg.g_nodes)
    # a node widens its filter window as on the full grid, not as the top of its part
    full = dict(zip(np.round(pre_g, 9), g_windows(CFG, 3, pre_g)))
    assert max(full.values()) > 3
    assert g_windows(cfg, 3, g_grid(cfg)) == [full[round(g, 9)] for g in cfg.g_nodes]
    assert "sigma_nodes" in cfg.to_dict() and "sigma_nodes" not in CFG.to_dict()   # old cache keys kept


def test_a_polish_held_at_its_nodes_edge_is_walked_again_but_not_at_the_ranges_end():
    from cloud_inverse.core.params import Ranges
    q = type("P", (), {"sigma": np.array([1.0, 2.0, 3.0, 4.0]), "g": np.array([0.6, 0.7, 0.8, 0.9])})()
    r = Ranges(sigma_t=(0.1, 10.0), g=(0.0, 0.9))
    inner = Params(sigma_t=2.5, g=0.75)
    assert not refine.at_span_edge(inner, q, r)
    assert refine.at_span_edge(dataclasses.replace(inner, sigma_t=1.0), q, r)
    assert refine.at_span_edge(dataclasses.replace(inner, g=0.6), q, r)
    assert not refine.at_span_edge(dataclasses.replace(inner, g=0.9), q, r)          # the range's own end


@pytest.mark.parametrize("bad", [dict(sigma_nodes=(1.0, 0.5)), dict(sigma_nodes=(-1.0, 2.0)),
                                 dict(g_nodes=(0.2, 1.0)), dict(g_nodes=())])
def test_bad_node_lists_are_refused(bad):
    with pytest.raises(CloudInverseError, match="increasing"):
        dataclasses.replace(CFG, **bad).validate()


def test_the_quiet_terms_give_the_same_image_with_less_noise(scene):
    sky = np.full((72, 96, 3), (0.2, 0.35, 0.8), np.float32)
    full = [precompute(scene, dataclasses.replace(CFG, seed=s), backend="numpy") for s in (0, 1)]
    cfg = refine.refine_config(CFG, full[0].sigma, full[0].g, DENSE)
    quiet = [precompute(scene, dataclasses.replace(cfg, seed=s), backend="numpy") for s in (0, 1)]
    m = full[0].mask()
    assert np.array_equal(m, quiet[0].mask())
    im = {k: [model.compose_image(p, DENSE, sky)[m] for p in v] for k, v in (("full", full), ("quiet", quiet))}
    noise = {k: np.sqrt(np.mean((a - b) ** 2) / 2) / a.mean() for k, (a, b) in im.items()}
    mean_full = 0.5 * (im["full"][0].mean() + im["full"][1].mean())
    mean_quiet = 0.5 * (im["quiet"][0].mean() + im["quiet"][1].mean())
    assert abs(mean_quiet / mean_full - 1) < 0.02, (mean_quiet, mean_full)
    # 48 (g, σ) components against 16: each node gets 3× the paths
    assert noise["quiet"] < 0.8 * noise["full"], noise


def test_refine_best_polishes_on_the_quiet_terms_and_says_what_it_did(scene, tmp_path):
    yy, xx = np.mgrid[0:72, 0:96]
    photo = np.zeros((72, 96, 3), np.uint8)
    photo[...] = (200, 140, 60)                                              # BGR: blue sky
    photo[((xx - 48) ** 2 / 600 + (yy - 36) ** 2 / 250) < 1] = (225, 228, 230)
    cv2.imwrite(str(tmp_path / "photo.png"), photo)
    analysis = analyze_photo(str(tmp_path / "photo.png"))
    pre = precompute(scene, CFG, backend="numpy")
    settings = pipeline.EstimateSettings(ga=GASettings(n_individuals=8, n_max=3), top_k=3, budget=200)
    sky = analysis.sky_for_frame(pre.height, pre.width)
    est = pipeline.estimate(pre, settings, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky,
                            light_stats=analysis.light_stats())
    # exact_o scores a candidate as it is: on the terms it was found on, its own O
    _, obj = pipeline.make_problem(pre, analysis.histogram, analysis.c_in, sky, settings,
                                   light_stats=analysis.light_stats())
    for c in est.candidates:
        assert refine.exact_o(obj, c.params) == pytest.approx(c.O, abs=1e-6)
    obj.close()
    out, pre_q, info = refine.refine_best(scene, CFG, pre, est, settings, analysis, backend="numpy",
                                         use_cache=False, budget=120)
    first = out.candidates[0]
    assert out.candidates[1:] == est.candidates[1:] and first.rank == 1
    assert info["O"] <= info["O_quiet"] + WEIGHT and info["O"] == pytest.approx(first.O)
    # the polish replaces the parameters only for a gain above the objective's resolution
    if not info["polished"]:
        assert first.params.vector() == pytest.approx(est.candidates[0].params.vector())
    assert info["O_full"] == pytest.approx(est.candidates[0].O) and info["evaluations"] <= 121
    assert pre_q.sigma[0] <= first.params.sigma_t <= pre_q.sigma[-1] and pre_q.g[0] <= first.params.g <= pre_q.g[-1]
    assert np.allclose(first.image, model.compose_image(pre_q, first.params, sky))
    assert set(info) >= {"sigma_nodes", "g_nodes", "precompute_s", "polish_s", "params_before", "params_after"}
    assert 1 <= info["rounds"] <= refine.ROUNDS
