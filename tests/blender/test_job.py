"""The background job: cancel mid-precompute and mid-search within a second, and a
cancelled operator leaves every datablock as it was."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from cloud_inverse.core.errors import Cancelled, CloudInverseError
from cloud_inverse.core.job import CANCELLED, DONE, FAILED, Job

from blender_subprocess import needs_openvdb
from conftest import REPO

#: what "within a second" is checked against: the requirement plus slack for a loaded
#: 2-core CI machine (the measured figure is printed; run with -s to see it)
CANCEL_LIMIT_S = 2.0


def _cancel_when(job, pred, timeout=120.0):
    """Pump ``job`` on this (main) thread; cancel when pred(job) first holds.
    Returns seconds from the cancel request to the job's end."""
    t_cancel = None
    t0 = time.perf_counter()
    while not job.poll():
        if t_cancel is None and pred(job):
            job.cancel()
            t_cancel = time.perf_counter()
        assert time.perf_counter() - t0 < timeout, f"job still running at stage {job.stage}"
        time.sleep(0.01)
    assert t_cancel is not None, f"job finished ({job.state}) before the cancel point"
    return time.perf_counter() - t_cancel


def test_job_result_progress_and_errors():
    seen = []

    def fn(progress, cancel):
        for i in range(5):
            progress(i / 5, "counting")
        return 42

    job = Job(fn, on_progress=lambda f, s: seen.append((f, s))).start()
    assert job.pump(interval=0.01) == DONE and job.result == 42
    assert [f for f, _ in seen] == [0.0, 0.2, 0.4, 0.6, 0.8] and job.fraction == 1.0

    def bad(progress, cancel):
        raise CloudInverseError("no sun lamp")

    job = Job(bad).start()
    assert job.pump(interval=0.01) == FAILED and job.error == "no sun lamp"
    with pytest.raises(CloudInverseError, match="no sun lamp"):
        Job(bad).start().wait_result(interval=0.01)

    def bug(progress, cancel):
        return 1 / 0

    job = Job(bug, name="thing").start()
    assert job.pump(interval=0.01) == FAILED and "ZeroDivisionError" in job.error and job.traceback


def test_worker_runs_off_the_main_thread_and_progress_cancels():
    main = threading.get_ident()
    where = []

    def fn(progress, cancel):
        where.append(threading.get_ident())
        while True:                      # never asks cancel(): progress() raises instead
            progress(0.5, "spinning")
            time.sleep(0.001)

    job = Job(fn).start()
    dt = _cancel_when(job, lambda j: j.stage == "spinning")
    assert job.state == CANCELLED and where and where[0] != main
    assert dt < CANCEL_LIMIT_S
    with pytest.raises(Cancelled):
        job.wait_result()


def test_cancel_mid_precompute_within_a_second():
    from cloud_inverse.core import precompute
    from cloud_inverse.core.io import procedural
    sc = procedural.default_scene(shape=(40, 26, 40), width=64, height=48)
    cfg = precompute.PrecomputeConfig(n_sigma=3, n_g=3, n_m=2, k_max=16, spp=4096, ms_scale=1)
    job = Job(lambda p, c: precompute.precompute(sc, cfg, backend="numpy", progress=p, cancel=c),
              name="precompute").start()
    dt = _cancel_when(job, lambda j: j.stage == "multiple scattering" and j.fraction > 0.25)
    print(f"precompute cancelled {dt * 1000:.0f} ms after the request")
    assert job.state == CANCELLED and job.result is None
    assert dt < CANCEL_LIMIT_S


def test_cancel_mid_search_within_a_second():
    from cloud_inverse.core.pipeline import EstimateSettings, estimate
    from cloud_inverse.core.search.ga import GASettings
    from cloud_inverse.core.search.synthetic import synthetic_precomputed, synthetic_ranges
    from cloud_inverse.core.io.procedural import synthetic_sky
    pre = synthetic_precomputed()
    sky = synthetic_sky(pre.height, pre.width)
    hist = np.full((3, 64), 1 / 64)
    st = EstimateSettings(ranges=synthetic_ranges(),
                          ga=GASettings(n_individuals=20, n_max=100000, eps_O=0.0, n_suc=100000))
    job = Job(lambda p, c: estimate(pre, st, target_hist=hist, c_in=(1, 1, 1), sky=sky, progress=p, cancel=c),
              name="estimate").start()
    # once a few generations ran (set-up such as an OpenCL kernel build is not search)
    dt = _cancel_when(job, lambda j: j.stage in ("ga", "memetic") and j.fraction > 2.5e-5)
    print(f"search cancelled {dt * 1000:.0f} ms after the request")
    assert job.state == CANCELLED
    assert dt < CANCEL_LIMIT_S


# -- the operator path: cancelling leaves the scene as it was ---------------------------------

#: a subprocess's start: the operators on a procedural scene of w × h with a photo of a
#: white cloud on a blue sky; cancel_at(pred) cancels the scene's job when pred(job) holds
_SCENE_HEAD = r"""
import os, sys, tempfile, threading, time, json
sys.path.insert(0, {repo!r})
tmp = tempfile.mkdtemp(); os.environ["CLOUD_INVERSE_CACHE"] = os.path.join(tmp, "cache")
import numpy as np, bpy, cv2
from cloud_inverse import blender as B
from cloud_inverse.blender import scene_io
from cloud_inverse.blender.ui import jobs, session
from cloud_inverse.core.io import procedural
B.register()
bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
scene = bpy.context.scene
W, H = {w}, {h}
scene_io.build_scene(procedural.default_scene(shape=(40, 26, 40), width=W, height=H), tmp, density=1.0)
yy, xx = np.mgrid[0:H, 0:W]
photo = np.zeros((H, W, 3), np.uint8); photo[...] = (200, 140, 60)               # BGR: blue sky
photo[((xx - W / 2) / (0.3125 * W)) ** 2 + ((yy - H / 2) / (0.255 * H)) ** 2 < 1] = (235, 235, 235)  # a cloud
cv2.imwrite(os.path.join(tmp, "photo.png"), photo)
s = scene.cloud_inverse
s.photo = bpy.data.images.load(os.path.join(tmp, "photo.png"))

def cancel_at(pred):
    ses = session.for_scene(scene)    # here, on the main thread: the watcher reads no bpy data
    def watch():
        while True:
            job = ses.job                 # read only: poll() is the main thread's
            if job is not None and not job.finished and pred(job):
                job.cancel(); return
            time.sleep(0.005)
    threading.Thread(target=watch, daemon=True).start()
"""

def _run_script(script: str, **fmt) -> dict:
    """Run ``script`` (formatted with the repo and fmt) in a separate process: the
    operators register classes and load files (global state). Its RESULT line as a dict."""
    import json
    code = script.format(repo=str(REPO), **fmt)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    line = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
    assert line, p.stdout[-2000:] + p.stderr[-2000:]
    out = json.loads(line[0][7:])
    print(out)
    return out


_OPERATOR_SCRIPT = _SCENE_HEAD + r"""
s.backend, s.n_m, s.k_max, s.samples = "numpy", 2, 16, {spp}
s.ga_iterations, s.ga_size = 100000, 20

def snapshot():
    d = {{}}
    for coll in ("objects", "materials", "worlds", "images", "lights", "volumes", "cameras",
                 "node_groups", "actions", "scenes", "textures"):
        d[coll] = sorted(x.name for x in getattr(bpy.data, coll))
    d["world"] = scene.world.name if scene.world else None
    d["lights"] = [(l.name, l.energy, tuple(l.color), l.angle) for l in bpy.data.lights]
    d["materials_nodes"] = [(m.name, sorted(n.name for n in m.node_tree.nodes)) for m in bpy.data.materials]
    d["cycles"] = (scene.render.engine, scene.cycles.volume_bounces, scene.view_settings.view_transform)
    d["candidates"] = len(s.candidates)
    return d

out = {{}}
before = snapshot()
for name, pred in (("precompute", lambda j: j.stage == "multiple scattering"),
                   # late in the search: its share of the bar ends where Refine Best's begins
                   ("search", lambda j: j.stage in ("ga", "memetic") and j.fraction > 0.7 * jobs.REFINE_SHARE),
                   ("refine", lambda j: j.stage.startswith("refine: multiple"))):
    s.seed += 1                       # a precompute not cached: each cancel finds its stage
    if name == "refine":
        s.ga_iterations = 3           # a search that ends
    cancel_at(pred)
    t = time.perf_counter()
    r = bpy.ops.cloud_inverse.estimate()
    ses = session.for_scene(scene)
    out[name] = {{"result": sorted(r), "stage": ses.stage, "message": ses.message,
                  "wall_s": time.perf_counter() - t, "same": snapshot() == before}}
print("RESULT " + json.dumps(out))
"""


@pytest.mark.blender
@needs_openvdb
def test_cancelled_estimate_leaves_every_datablock_as_it_was():
    out = _run_script(_OPERATOR_SCRIPT, spp=256, w=64, h=48)
    for name in ("precompute", "search", "refine"):
        r = out[name]
        assert r["result"] == ["CANCELLED"], r
        assert "cancelled" in r["message"], r
        assert r["same"], f"cancel mid-{name} changed the scene"


_FIRST_LOOK_SCRIPT = _SCENE_HEAD + r"""
s.backend, s.n_m, s.k_max, s.samples = "numpy", 2, 8, {spp}
s.ga_iterations, s.ga_size, s.top_k = 3, 8, 3

stored = []
real_store = jobs.store_result
def spy(context, res):
    stored.append((bool(res.get("first")), res.get("note")))
    real_store(context, res)
jobs.store_result = spy

def listing():
    return [(c.rank, round(c.O, 6), round(c.sigma_t, 6)) for c in s.candidates]

out = {{}}
r = bpy.ops.cloud_inverse.estimate()                 # first run: a quick pass, then the full one
out["first_run"] = {{"result": sorted(r), "stored": list(stored), "listing": listing(),
                    "refined": [c.refined for c in s.candidates]}}
stored[:] = []
s.refine = False                                     # the full terms cached: one result, as found
r = bpy.ops.cloud_inverse.estimate()
out["unrefined"] = {{"result": sorted(r), "stored": list(stored), "listing": listing()}}
s.refine = True
r = bpy.ops.cloud_inverse.estimate()                 # both precomputes cached now
out["again"] = {{"result": sorted(r), "listing": listing()}}
before, stored[:] = listing(), []
s.seed = 1                                           # another precompute: not cached
cancel_at(lambda j: j.partials >= 1 and j.stage == "multiple scattering")
r = bpy.ops.cloud_inverse.estimate()
ses = session.for_scene(scene)
out["cancelled"] = {{"result": sorted(r), "stored": list(stored), "listing": listing(), "before": before,
                    "message": ses.message, "partial_note": ses.partial_note}}
print("RESULT " + json.dumps(out))
"""


@pytest.mark.blender
@needs_openvdb
def test_first_candidates_show_and_a_cancel_restores_the_previous_ones():
    out = _run_script(_FIRST_LOOK_SCRIPT, spp=64, w=160, h=120)
    first = out["first_run"]
    assert first["result"] == ["FINISHED"]
    # the quick pass's candidates were stored first, then the full pass's replaced them
    # while Refine Best ran (the panel saying so), then the refined ones
    from cloud_inverse.blender.ui.jobs import REFINE_NOTE
    assert first["stored"] == [[True, None], [False, REFINE_NOTE], [False, None]] and len(first["listing"]) >= 1
    # Refine Best replaces the first candidate only (the list marks it), and off it is not run
    assert first["refined"] == [True] + [False] * (len(first["listing"]) - 1)
    un = out["unrefined"]
    assert un["result"] == ["FINISHED"] and un["stored"] == [[False, None]]
    assert un["listing"][1:] == first["listing"][1:] and un["listing"][0] != first["listing"][0]
    assert out["again"]["listing"] == first["listing"], "Refine Best is not reproducible from the cache"
    c = out["cancelled"]
    assert c["result"] == ["CANCELLED"] and "cancelled" in c["message"]
    assert [f for f, _ in c["stored"]] == [True], "the quick pass was not shown before the cancel"
    assert c["listing"] == c["before"], "a cancel after the first look did not restore the candidates"
    assert not c["partial_note"]
