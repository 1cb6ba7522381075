"""The panel's keyed sequence headless (ui/sequence_ops.py): Add Key at two frames (a
third on a taken frame is refused), a key whose photo is unreadable, Estimate Sequence
(a background job pumped to its end), Apply Sequence keying every key's chosen set."""
from __future__ import annotations

import pytest

from blender_subprocess import needs_openvdb, run_bpy

pytestmark = pytest.mark.blender

SCRIPT = """
import math, cv2
from mathutils import Quaternion
from cloud_inverse.blender import apply, nodes, scene_io
from cloud_inverse.core.io import procedural

def write_photo(path, w, h, sky):
    yy, xx = np.mgrid[0:h, 0:w]
    photo = np.zeros((h, w, 3), np.uint8); photo[...] = sky          # BGR
    cloud = ((xx - w / 2) ** 2 / (w * w / 10) + (yy - h / 2) ** 2 / (h * h / 12)) < 1
    photo[cloud] = (225, 228, 232)
    cv2.imwrite(path, photo)
    return path

def run_op(op, *args, **kw):
    try:
        return sorted(op(*args, **kw)), None
    except RuntimeError as e:
        return ["CANCELLED"], str(e).strip().splitlines()[-1]

sc_core = procedural.default_scene(shape=(16, 10, 16), width=32, height=24)
obs = scene_io.build_scene(sc_core, TMP, density=1.0)
sc = bpy.context.scene
sun = obs["sun"]; q0 = sun.rotation_quaternion.copy()
sun.keyframe_insert("rotation_quaternion", frame=1)
sun.rotation_quaternion = Quaternion((1, 0, 0), math.radians(30)) @ q0
sun.keyframe_insert("rotation_quaternion", frame=20)
s = sc.cloud_inverse
s.backend, s.samples, s.n_m, s.k_max, s.ga_iterations, s.top_k = "numpy", 16, 4, 4, 2, 3
day = bpy.data.images.load(write_photo(os.path.join(TMP, "day.png"), 32, 24, (200, 140, 60)))
dusk = bpy.data.images.load(write_photo(os.path.join(TMP, "dusk.png"), 32, 24, (60, 120, 220)))
junk_path = os.path.join(TMP, "junk.png"); open(junk_path, "wb").write(b"\\x89PNG\\r\\n\\x1a\\n" + os.urandom(200))
junk = bpy.data.images.load(junk_path)
out = {}
for f, img in ((20, dusk), (1, day), (10, junk)):
    sc.frame_set(f); s.photo = img
    out[f"add_{f}"] = run_op(bpy.ops.cloud_inverse.key_add)
sc.frame_set(10); out["add_again"] = run_op(bpy.ops.cloud_inverse.key_add)
out["frames"] = [k.frame for k in s.keys]
sc.frame_set(5)
out["estimate"] = run_op(bpy.ops.cloud_inverse.estimate_sequence)
out["frame_after"] = sc.frame_current
out["keys"] = [(k.frame, k.status, k.reason, k.best_O, k.chosen.O, k.chosen.sigma_t) for k in s.keys]
out["apply"] = run_op(bpy.ops.cloud_inverse.apply_sequence)
vol = scene_io.find_volume_object(sc)
keyed = {}
for ch in apply.channels(vol, sun, sc):
    keyed[ch.data_path] = sorted({kp.co.x for f in nodes.fcurves(ch.id_block) if f.data_path == ch.data_path
                                  for kp in f.keyframe_points})
out["keyed"] = keyed
out["remove"] = run_op(bpy.ops.cloud_inverse.key_remove)
out["left"] = len(s.keys)
emit(out)
"""


@needs_openvdb
def test_panel_sequence_add_estimate_apply():
    out = run_bpy(SCRIPT)
    assert out["add_1"] == out["add_20"] == out["add_10"] == [["FINISHED"], None]
    assert out["add_again"][0] == ["CANCELLED"] and "already has a key" in out["add_again"][1]
    assert out["frames"] == [1, 10, 20]
    assert out["estimate"] == [["FINISHED"], None], out["estimate"]
    assert out["frame_after"] == 5
    keys = {k[0]: k for k in out["keys"]}
    assert keys[1][1] == keys[20][1] == "ok" and keys[10][1] == "failed" and keys[10][2]
    for f in (1, 20):
        assert keys[f][4] <= keys[f][3] + 0.02 + 1e-9 and keys[f][5] > 0
    assert out["apply"] == [["FINISHED"], None], out["apply"]
    assert out["keyed"] and all(v == [1.0, 20.0] for v in out["keyed"].values()), out["keyed"]
    assert out["remove"] == [["FINISHED"], None] and out["left"] == 2
    print(out["keys"])


GIVEN_SUN = """
import math, cv2
from cloud_inverse.blender import scene_io
from cloud_inverse.blender.ui import sequence_ops
from cloud_inverse.core.io import procedural
sc_core = procedural.default_scene(shape=(16, 10, 16), width=32, height=24)
obs = scene_io.build_scene(sc_core, TMP, density=1.0)
sc = bpy.context.scene
s = sc.cloud_inverse
photo = np.zeros((24, 32, 3), np.uint8); photo[...] = (200, 140, 60); photo[8:16, 10:22] = 230
path = os.path.join(TMP, "p.png"); cv2.imwrite(path, photo)
img = bpy.data.images.load(path)
for f, az, el, use in ((1, 200.0, 60.0, True), (9, 0.0, 0.0, False)):
    k = s.keys.add(); k.frame, k.photo, k.use_sun, k.sun_azimuth, k.sun_elevation = f, img, use, az, el
dirs = {f: [float(x) for x in inp.scene.sun.direction] for f, inp, _ in sequence_ops.read_key_inputs(bpy.context)}
emit({"dirs": dirs, "start": [float(x) for x in sc_core.sun.direction]})
"""


@needs_openvdb
def test_a_key_with_a_given_sun_keys_the_lamp():
    """Given Sun on a key: the lamp's rotation is keyed to (azimuth, elevation) at its
    frame before the keys are read; a key without it keeps the lamp's own direction."""
    import math
    out = run_bpy(GIVEN_SUN)
    a, e = math.radians(200), math.radians(60)
    to_sun = [math.sin(a) * math.cos(e), math.cos(a) * math.cos(e), math.sin(e)]
    assert out["dirs"]["1"] == pytest.approx([-v for v in to_sun], abs=1e-5), out
    # the key without a given sun keeps the lamp's own direction (before session 20 the
    # one keyframe at frame 1 held the given sun at frame 9 too)
    assert out["dirs"]["9"] == pytest.approx(out["start"], abs=1e-5), out
