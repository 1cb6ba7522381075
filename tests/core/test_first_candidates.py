"""First candidates from a quick precompute while the full one runs (issue 15):
published once, at half the image side, only when the full terms are not cached; the
final result is the full pass's; a Job hands the partial result to the main thread."""
import dataclasses
import cv2
import numpy as np
import pytest

from cloud_inverse.core import first_candidates as fc
from cloud_inverse.core.errors import Cancelled
from cloud_inverse.core.io import procedural
from cloud_inverse.core.job import CANCELLED, DONE, Job
from cloud_inverse.core.photo import analyze_photo
from cloud_inverse.core.pipeline import EstimateSettings
from cloud_inverse.core.precompute import PrecomputeConfig
from cloud_inverse.core.precompute.backends import get
from cloud_inverse.core.search.ga import GASettings


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("first")
    yy, xx = np.mgrid[0:120, 0:160]
    photo = np.zeros((120, 160, 3), np.uint8)
    photo[...] = (200, 140, 60)                                              # BGR: blue sky
    photo[((xx - 80) ** 2 / 1600 + (yy - 60) ** 2 / 600) < 1] = (235, 235, 235)
    cv2.imwrite(str(tmp / "photo.png"), photo)
    scene = procedural.default_scene(shape=(40, 26, 40), width=160, height=120)
    cfg = PrecomputeConfig(n_m=2, k_max=8, spp=32, seed=0)
    search = EstimateSettings(ga=GASettings(n_individuals=8, n_max=3), plausible=False, top_k=3)
    return scene, cfg, search, analyze_photo(str(tmp / "photo.png")), tmp / "cache"


def test_quick_inputs_halve_the_side_and_the_paths(inputs):
    scene, cfg, *_ = inputs
    qs, qcfg = fc.quick_inputs(scene, cfg, get("numpy"))
    assert (qs.camera.width, qs.camera.height) == (80, 60)
    assert qcfg.spp == 16 and qcfg.n_m == cfg.n_m and qcfg.seed == cfg.seed and qcfg.ms_scale == fc.MIN_WINDOW
    # the framing stays: only the resolution changes
    assert np.array_equal(qs.camera.camera_to_world, scene.camera.camera_to_world)
    # with the automatic count too the preview keeps its share of the paths: its fewer
    # pixels do not raise it to the full pass's total (config.paths_per_pixel)
    auto = dataclasses.replace(cfg, spp=None)
    _, qauto = fc.quick_inputs(scene, auto, get("numpy"))
    assert auto.resolved("numpy").small_cloud_paths
    assert not qauto.small_cloud_paths and qauto.spp < auto.resolved("numpy").spp
    # nor the path factor's
    _, qfinal = fc.quick_inputs(scene, dataclasses.replace(cfg, path_factor=4), get("numpy"))
    assert qfinal.path_factor == 1 and qfinal.spp == qcfg.spp


def test_first_candidates_are_published_once_then_the_full_pass(inputs):
    scene, cfg, search, analysis, cache = inputs
    got = []
    res = fc.estimate(scene, cfg, search, analysis, backend="numpy", folder=cache, publish=got.append)
    assert len(got) == 1 and got[0]["first"]
    q = got[0]
    assert (q["pre"].width, q["pre"].height) == (80, 60) and q["sky"].shape[:2] == (60, 80)
    assert len(q["estimate"].candidates) >= 1
    assert (res["pre"].width, res["pre"].height) == (160, 120) and "first" not in res
    assert res["estimate"].candidates[0].image.shape == (120, 160, 3)
    # the full terms are cached now: no quick pass the second time
    again = []
    fc.estimate(scene, cfg, search, analysis, backend="numpy", folder=cache, publish=again.append)
    assert again == [] and fc.is_cached(scene, cfg, get("numpy"), cache)


def test_a_small_model_or_no_publisher_skips_the_quick_pass(inputs, tmp_path):
    scene, cfg, search, analysis, _ = inputs
    small = procedural.default_scene(shape=(40, 26, 40), width=64, height=48)
    assert not fc.wants_quick(small, cfg, get("numpy"), tmp_path)
    got = []
    fc.estimate(scene, cfg, search, analysis, backend="numpy", folder=tmp_path, publish=got.append, quick=False)
    assert got == []


def test_job_hands_a_partial_result_over_and_cancel_stops_after_it():
    def fn(progress, cancel, publish):
        publish({"first": True})
        progress(0.5, "full precompute")
        return {"final": True}

    job = Job(fn).start()
    assert job.pump(interval=0.01) == DONE
    assert job.partial == {"first": True} and job.partials == 1 and job.result == {"final": True}

    def slow(progress, cancel, publish):
        publish({"first": True})
        while True:
            progress(0.5, "full precompute")

    job = Job(slow).start()
    while job.partials == 0:
        job.poll()
    job.cancel()
    assert job.pump(interval=0.01) == CANCELLED and job.partial == {"first": True}
    # two-argument callables are called as before
    assert Job(lambda p, c: 7).start().wait_result(interval=0.01) == 7
    with pytest.raises(Cancelled):
        j = Job(slow).start()
        j.cancel()
        j.wait_result(interval=0.01)


def test_a_failing_quick_pass_leaves_the_full_pass_to_judge(inputs, tmp_path, monkeypatch):
    """The preview is optional: an error in it (here forced) publishes nothing and the full
    pass still runs; a cancel in it is a cancel."""
    scene, cfg, search, analysis, _ = inputs
    real = fc.cached_precompute

    def fails_small(sc, *a, **kw):
        if sc.camera.width < scene.camera.width:
            raise fc.CloudInverseError("the cloud covers too few pixels")
        return real(sc, *a, **kw)
    monkeypatch.setattr(fc, "cached_precompute", fails_small)
    got = []
    res = fc.estimate(scene, cfg, search, analysis, backend="numpy", folder=tmp_path, publish=got.append)
    assert got == [] and res["pre"].width == 160

    def cancels(sc, *a, **kw):
        raise Cancelled("estimate cancelled")
    monkeypatch.setattr(fc, "cached_precompute", cancels)
    with pytest.raises(Cancelled):
        fc.estimate(scene, cfg, search, analysis, backend="numpy", folder=tmp_path / "b", publish=got.append)
