"""The operators headless, on a saved .blend, end to end: estimate, apply, render in
Cycles; every bad input reported in one line with nothing written; the Apply/Keyframe
operators are single undo steps."""
from __future__ import annotations

import pytest

from blender_subprocess import needs_openvdb, run_bpy

pytestmark = pytest.mark.blender

COMMON = """
import cv2
from cloud_inverse.blender import scene_io, render, apply
from cloud_inverse.blender.ui import session
from cloud_inverse.core.io import procedural
from cloud_inverse.core.model import compose as model, objective

def write_photo(path, w=64, h=48):
    yy, xx = np.mgrid[0:h, 0:w]
    photo = np.zeros((h, w, 3), np.uint8); photo[...] = (200, 140, 60)          # BGR: blue sky
    cloud = ((xx - w / 2) ** 2 / (w * w / 10) + (yy - h / 2) ** 2 / (h * h / 12)) < 1
    photo[cloud] = (225, 228, 232)
    cv2.imwrite(path, photo)
    return path

def snapshot():
    d = {}
    for coll in ("objects", "materials", "worlds", "images", "lights", "volumes", "cameras", "actions"):
        d[coll] = sorted(x.name for x in getattr(bpy.data, coll))
    sc = bpy.context.scene
    d["world"] = sc.world.name if sc.world else None
    d["lights"] = [(l.name, l.energy, tuple(l.color)) for l in bpy.data.lights]
    d["nodes"] = [(m.name, sorted(n.name for n in m.node_tree.nodes)) for m in bpy.data.materials if m.node_tree]
    d["cycles"] = (sc.render.engine, sc.cycles.volume_bounces, sc.view_settings.view_transform)
    d["candidates"] = len(sc.cloud_inverse.candidates)
    return d

def run_op(op, *args, **kw):
    try:
        return sorted(op(*args, **kw)), None
    except RuntimeError as e:      # headless, an ERROR report raises with its message
        return ["CANCELLED"], str(e).strip().splitlines()[-1]
"""

END_TO_END = COMMON + """
from cloud_inverse.core.precompute import backends
def write_shaded_photo(path, w, h):
    # a cumulus-like blob over a blue sky (BGR): sun-lit top, grey base
    yy, xx = np.mgrid[0:h, 0:w]
    photo = np.zeros((h, w, 3), np.uint8); photo[...] = (200, 140, 60)
    cloud = ((xx - w / 2) ** 2 / (w * w / 10) + (yy - h / 2) ** 2 / (h * h / 12)) < 1
    shade = np.clip(1.0 - (yy - h * 0.25) / (h * 0.6), 0.45, 1.0)
    photo[cloud] = (np.array([232, 228, 225])[None] * shade[cloud][:, None]).astype(np.uint8)
    cv2.imwrite(path, photo)
    return path

sc_core = procedural.default_scene(shape=(64, 40, 64), width=160, height=120)
scene_io.build_scene(sc_core, TMP, density=1.0)
s = bpy.context.scene.cloud_inverse
s.photo = bpy.data.images.load(write_shaded_photo(os.path.join(TMP, "photo.png"), 160, 120))
# a cloud's albedo and a forward phase function: multiple scattering carries the image
s.range_beta, s.range_g = (0.9, 1.0), (0.5, 0.9)
s.backend = "opencl" if "opencl" in backends.available() else "numpy"
s.n_m, s.k_max, s.samples = 4, 4, 3000
s.ga_size, s.ga_iterations, s.top_k, s.seed = 20, 15, 3, 1
blend = os.path.join(TMP, "scene.blend")
bpy.ops.wm.save_as_mainfile(filepath=blend)
bpy.ops.wm.open_mainfile(filepath=blend)            # what a user (or a farm) starts from
bpy.ops.ed.undo_push(message="open")                # background mode starts with undo off
s = bpy.context.scene.cloud_inverse
# ('EXEC_DEFAULT', True): push undo steps as the panel's buttons do (bpy.ops from a
# script pushes none); two steps make bpy.ops.ed.undo() work in the bpy module
r_est = run_op(bpy.ops.cloud_inverse.estimate, "EXEC_DEFAULT", True)
cands = [(c.rank, c.O, c.sigma_t, c.beta, c.g, c.L_in, c.L_amb, c.prior, c.structure) for c in s.candidates]
from cloud_inverse.blender.ui import previews
thumb = previews.get(bpy.context.scene, 1)
thumb_px = np.array(thumb.image_pixels_float[:]) if thumb is not None else np.zeros(0)
before = snapshot()
r_apply = run_op(bpy.ops.cloud_inverse.apply_candidate, "EXEC_DEFAULT", True, index=0)
after = snapshot()
img, wall = render.render(samples=2048, filter_size=0.01, seed=2)
pred = session.for_scene(bpy.context.scene).images[1]
pre = session.for_scene(bpy.context.scene).pre
m = pre.mask()
cyc = img[..., :3]
def O(a, b):
    return objective.objective(objective.histograms(np.moveaxis(a[m], -1, 0), 64),
                               objective.histograms(np.moveaxis(b[m], -1, 0), 64))
def local5(a, b):
    return [float(x) for x in np.percentile(cv2.blur(a, (5, 5))[m] / np.maximum(cv2.blur(b, (5, 5))[m], 1e-9), [5, 95])]
# the model's own noise at this precompute's paths: the same candidate from a precompute
# of another seed (the panel's image is one draw of it)
import dataclasses
from cloud_inverse.blender.ui import jobs
from cloud_inverse.core.precompute import cache
inp = jobs.read_job_inputs(bpy.context, photo=False, scene=True)
pre2 = cache.cached_precompute(inp.scene, dataclasses.replace(inp.precompute, seed=inp.precompute.seed + 1),
                               backend=inp.backend, folder=inp.cache_dir)
pred2 = model.compose_image(pre2, s.candidates[0].params(), session.for_scene(bpy.context.scene).sky)
res = ({"estimate": r_est, "apply": r_apply, "candidates": cands, "thumb": [len(thumb_px), float(thumb_px.std()) if len(thumb_px) else 0],
      "changed": before != after, "O_raw": O(cyc, pred), "O_blur": O(cv2.blur(cyc, (3, 3)), cv2.blur(pred, (3, 3))),
      "ratio": float(cyc[m].mean() / pred[m].mean()), "render_s": wall, "local5": local5(cyc, pred),
      "model_O_raw": O(pred2, pred), "model_local5": local5(pred2, pred),
      "undo_flags": [sorted(bpy.types.CLOUD_INVERSE_OT_apply_candidate.bl_options),
                     sorted(bpy.types.CLOUD_INVERSE_OT_keyframe_candidate.bl_options)],
      "undo_headless": bpy.ops.ed.undo.poll()})
# Ctrl+Z after Apply: back to the scene right after Estimate (its candidates kept, since
# Estimate is an undo step of its own); redo gives the applied scene again
undo = sorted(bpy.ops.ed.undo())
undone = snapshot()
redo = sorted(bpy.ops.ed.redo())
res.update({"undo": undo, "undone_is_before": undone == before, "undone_candidates": undone["candidates"],
            "redo": redo, "redone_is_after": snapshot() == after})
emit(res)
"""


@needs_openvdb
def test_estimate_apply_render_on_a_saved_blend():
    r = run_bpy(END_TO_END)
    print(r)
    assert r["estimate"] == [["FINISHED"], None], r["estimate"]
    assert len(r["candidates"]) == 3 and r["candidates"][0][0] == 1
    # ranked by O + λ·P (Plausible Clouds, on by default), O the raw difference
    from cloud_inverse.core.search.plausible import WEIGHT
    score = [c[1] + WEIGHT * c[7] for c in r["candidates"]]
    assert score == sorted(score) and all(0 <= c[7] < 1 for c in r["candidates"])
    assert all(c[8] >= 0 for c in r["candidates"])    # the panel's structure column is measured
    assert r["thumb"][0] > 0 and r["thumb"][1] > 0.01, "the thumbnail has pixels (icon_id is 0 headless)"
    assert r["apply"] == [["FINISHED"], None] and r["changed"]
    # the Cycles render of the applied best candidate against the model's image of it,
    # over the cloud's pixels (3760 at 160×120), 2048 spp: the mean, the histogram, and
    # the local ratio per channel (5×5 boxes, 5th–95th percentile). O alone is too
    # sensitive to judge a flat candidate (a 0.12 % offset gave O 0.046 after a 3×3 box
    # against Cycles' own 0.017). The histogram and the local ratio are judged against
    # the model's own noise at this test's 3000 paths (the same candidate from another
    # precompute seed), plus Cycles' share: a dense sun-lit candidate's model image varies
    # by ±3 % locally between seeds, Cycles' by ±1.5 %; figures in docs/design-notes.md
    assert 0.99 <= r["ratio"] <= 1.01, r
    assert r["O_raw"] <= max(0.05, r["model_O_raw"] + 0.03), r
    lo, hi = min(0.98, r["model_local5"][0] - 0.01), max(1.02, r["model_local5"][1] + 0.01)
    assert max(lo, 0.95) <= r["local5"][0] and r["local5"][1] <= min(hi, 1.05), r
    # one undo step each (the UNDO flag), and undo after Apply restores the scene as it
    # was after Estimate, candidates included; redo re-applies
    assert r["undo_flags"] == [["REGISTER", "UNDO"], ["REGISTER", "UNDO"]]
    assert r["undo"] == ["FINISHED"] and r["undone_is_before"] and r["undone_candidates"] == 3, r
    assert r["redo"] == ["FINISHED"] and r["redone_is_after"], r



BAD = COMMON + """
from cloud_inverse.core.io.vdb import import_openvdb
vdb = import_openvdb()
sc = bpy.context.scene
sc_core = procedural.default_scene(shape=(16, 10, 16), width=32, height=24)
photo_path = write_photo(os.path.join(TMP, "photo.png"), 32, 24)
junk = os.path.join(TMP, "junk.png"); open(junk, "wb").write(b"\\x89PNG\\r\\n\\x1a\\n" + os.urandom(200))
vec = vdb.Vec3SGrid(); vec.name = "velocity"; vec.copyFromArray(np.ones((4, 4, 4, 3), np.float32))
vec_path = os.path.join(TMP, "velocity.vdb"); vdb.write(vec_path, grids=[vec])

def fresh(volume=True, camera=True, sun=True, photo=photo_path):
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    sc = bpy.context.scene
    if volume:
        scene_io.add_volume_object(sc_core.volume, TMP, sc, density=1.0)
    if camera:
        scene_io.add_camera(sc_core.camera, sc)
    if sun:
        scene_io.add_sun(sc_core.sun, sc)
    s = sc.cloud_inverse
    s.backend, s.samples, s.k_max, s.ga_iterations = "numpy", 16, 4, 2
    if photo:
        s.photo = bpy.data.images.load(photo, check_existing=False)
    return sc

cases = {}
def case(name, op=None, **kw):
    before = snapshot()
    res, msg = run_op(op or bpy.ops.cloud_inverse.estimate, **kw)
    cases[name] = {"result": res, "message": msg, "unchanged": snapshot() == before}

fresh(volume=False); case("no volume")
sc = fresh(volume=False)
ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(ob)
ob.data.filepath = os.path.join(TMP, "missing.vdb"); case("volume not loaded")
sc = fresh(volume=False)
scene_io.add_volume_from_file(vec_path, sc, density=None); case("no density grid")
fresh(camera=False); case("no camera")
fresh(sun=False); case("no sun")
fresh(photo=None); case("photo missing")
sc = fresh(); img = sc.cloud_inverse.photo; img.filepath = os.path.join(TMP, "gone.png"); case("photo file gone")
fresh(photo=junk); case("photo unreadable")
fresh(); case("apply without candidates", bpy.ops.cloud_inverse.apply_candidate)
# the fuzz suite's grids, cameras and suns (issue #16), through the operator
def grid_file(name, arr, cls=None, nan_at=None):
    g = (cls or vdb.FloatGrid)(); g.name = "density"; g.copyFromArray(arr)
    if nan_at is not None:      # copyFromArray leaves NaN voxels off: set one on by hand
        g.getAccessor().setValueOn(nan_at, float("nan"))
    path = os.path.join(TMP, name + ".vdb"); vdb.write(path, grids=[g]); return path
blob = np.zeros((8, 8, 8), np.float32); blob[2:6, 2:6, 2:6] = 1.0
grids = {"nan grid": grid_file("nan", blob, nan_at=(3, 3, 3)),
         "empty grid": grid_file("empty", np.zeros((8, 8, 8), np.float32)),
         "vector density grid": grid_file("vec_density", np.ones((4, 4, 4, 3), np.float32), vdb.Vec3SGrid)}
for name, path in grids.items():
    sc = fresh(volume=False)
    try:
        scene_io.add_volume_from_file(path, sc, density=None)
    except Exception as e:     # Blender itself refusing the file is a fine end too
        cases[name] = {"result": ["CANCELLED"], "message": "add: " + str(e), "unchanged": True}
        continue
    case(name)
sc = fresh(); sc.camera.data.type = "ORTHO"; case("orthographic camera")
sc = fresh(); sc.camera.data.type = "PANO"; case("panoramic camera")
sc = fresh(); sc.camera.data.clip_end = 0.01; case("clip end before the cloud")
sc = fresh(); sc.render.resolution_percentage = 1; case("1 % resolution")
sc = fresh(); scene_io.add_sun(sc_core.sun, sc, name="Sun 2"); case("two suns")
sc = fresh(); scene_io.add_volume_object(sc_core.volume, TMP, sc, name="Cloud 2", density=1.0); case("two volumes")
sc = fresh(); cam2 = scene_io.add_camera(sc_core.camera, sc, name="Camera 2")      # the active one now
cam2.rotation_euler.x += 3.14159; case("active camera looks away")
emit(cases)
"""


@needs_openvdb
def test_bad_inputs_are_reported_and_nothing_is_written():
    cases = run_bpy(BAD)
    for name, c in cases.items():
        print(f"{name}: {c}")
    want = {"no volume": "no Volume object", "volume not loaded": "not found",
            "no density grid": "no float density grid", "no camera": "no active camera",
            "no sun": "no Sun light", "photo missing": "no photograph",
            "photo file gone": "not found", "photo unreadable": "photo",
            "apply without candidates": "no candidates",
            "nan grid": "NaN", "empty grid": "empty", "vector density grid": "float",
            "orthographic camera": "perspective", "panoramic camera": "perspective",
            "clip end before the cloud": "Clip End", "1 % resolution": "rounds to",
            "two suns": "2 Sun lights", "two volumes": "2 Volume objects", "active camera looks away": "cloud"}
    for name, needle in want.items():
        c = cases[name]
        assert c["result"] == ["CANCELLED"], (name, c)
        assert c["message"] and needle.lower() in c["message"].lower(), (name, c["message"])
        assert "\\n" not in c["message"] and len(c["message"]) < 300, (name, c["message"])
        assert c["unchanged"], f"{name}: the scene changed"


POLL = """
import time
from cloud_inverse.blender.ui import session
from cloud_inverse.core.job import Job
from cloud_inverse.core.params import Params
sc = bpy.context.scene
ops = bpy.ops.cloud_inverse
def polls():
    return {n: getattr(ops, n).poll() for n in ("analyze_photo", "precompute", "estimate", "cancel",
                                                 "apply_candidate", "keyframe_candidate")}
res = {"empty": polls()}
c = sc.cloud_inverse.candidates.add(); c.set_params(Params()); c.rank = 1
res["candidate"] = polls()
sc.cloud_inverse.active_candidate = 3          # nothing selected
res["none_selected"] = polls()
sc.cloud_inverse.active_candidate = 0
ses = session.for_scene(sc)
ses.job = Job(lambda progress, cancel: [time.sleep(0.01) for _ in range(1000) if not cancel()], name="spin").start()
res["running"] = polls()
res["cancel"] = sorted(ops.cancel())
ses.job.pump(interval=0.01, timeout=10)
res["after"] = polls()
try:
    sc.cloud_inverse.candidates.clear()
    ops.apply_candidate()
    res["message"] = None
except RuntimeError as e:
    res["message"] = str(e)
# runtime state is not saved with the scene; the preferences hold what is read
settings = type(sc.cloud_inverse).bl_rna.properties.keys()
res["saved_state"] = [k for k in ("running", "progress", "stage", "message") if k in settings]
from cloud_inverse.blender.ui import prefs
res["prefs"] = sorted(k for k in prefs.CLOUDINVERSE_AP_preferences.bl_rna.properties.keys() if k not in ("rna_type", "bl_idname"))
emit(res)
"""


def test_buttons_grey_out_by_state():
    r = run_bpy(POLL)
    job_ops = ("analyze_photo", "precompute", "estimate")
    assert r["empty"] == {**dict.fromkeys(job_ops, True), "cancel": False,
                          "apply_candidate": False, "keyframe_candidate": False}, r
    assert r["candidate"]["apply_candidate"] and r["candidate"]["keyframe_candidate"], r
    assert not r["none_selected"]["apply_candidate"] and not r["none_selected"]["keyframe_candidate"], r
    assert r["running"] == {**dict.fromkeys(job_ops, False), "cancel": True,
                            "apply_candidate": True, "keyframe_candidate": True}, r
    assert r["cancel"] == ["FINISHED"] and r["after"] == r["candidate"], r
    assert r["message"] and "no candidates yet" in r["message"].lower(), r
    assert r["saved_state"] == [] and r["prefs"] == ["backend", "cache_dir"], r


SETTINGS = """
from cloud_inverse.blender.ui import jobs
from cloud_inverse.core.params import Ranges
s = bpy.context.scene.cloud_inverse
res = {"defaults": [s.light, s.starts]}
d = jobs.search_settings(s, Ranges())
res["default_search"] = [d.light, d.starts]
s.light, s.starts = "photo", 3
o = jobs.search_settings(s, Ranges())
res["set_search"] = [o.light, o.starts]
emit(res)
"""


def test_the_panels_light_and_starts_settings_reach_the_search():
    """Light Colour and Search Starts (Settings) are the search's light rule and number of
    starts: Best of Two with two starts by default, as the CLI's defaults."""
    r = run_bpy(SETTINGS)
    assert r["defaults"] == ["best", 2] and r["default_search"] == ["best", 2], r
    assert r["set_search"] == ["photo", 3], r


NOTES = COMMON + """
sc_core = procedural.default_scene(shape=(24, 16, 24), width=64, height=48)
scene_io.build_scene(sc_core, TMP, density=1.0)
lamp = bpy.data.objects.new("Fill", bpy.data.lights.new("Fill", "POINT"))
bpy.context.scene.collection.objects.link(lamp)
s = bpy.context.scene.cloud_inverse
s.photo = bpy.data.images.load(write_photo(os.path.join(TMP, "photo.png")))
s.backend, s.samples, s.k_max, s.ga_iterations, s.top_k = "numpy", 16, 4, 2, 2
# headless, Blender prints an operator's reports on the process's stdout (fd 1)
sys.stdout.flush()
saved, cap = os.dup(1), tempfile.TemporaryFile()
os.dup2(cap.fileno(), 1)
try:
    res = run_op(bpy.ops.cloud_inverse.estimate, "EXEC_DEFAULT")
finally:
    sys.stdout.flush()
    os.dup2(saved, 1)
    os.close(saved)
cap.seek(0)
emit({"result": res[0], "printed": cap.read().decode("utf-8", "replace")})
"""


@needs_openvdb
def test_the_scenes_notes_reach_blenders_report_system():
    """A lamp besides the sun lights the cloud in Cycles and not in the model: Estimate
    still runs, and reports it as a warning (not only on the console's Python warnings)."""
    r = run_bpy(NOTES)
    assert r["result"] == ["FINISHED"], r
    lines = [ln for ln in r["printed"].splitlines() if ln.lower().startswith("warning") and "Fill" in ln]
    assert lines and "lights besides the sun" in lines[0], r["printed"][-2000:]
