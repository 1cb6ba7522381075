"""`estimate --key FRAME:PHOTO …` (issue 14) through the command line, in a subprocess
with bpy: a small procedural scene whose sun goes down between frames 1 and 21, three
keys from shared photographs, result.json with one entry per key, each key's candidate
images, applied.blend keyed at every key; a rerun re-uses every key's precompute; bad
input as the issue lists it."""
import json
import subprocess
import sys

import pytest

from conftest import REPO, shared_file

PHOTOS = ("photos/humus_nissibeach2_negx_cumulus.jpg", "photos/commons_cumulus_clouds_in_the_sky_cc0.jpg",
          "photos/polyhaven_the_sky_is_on_fire_negx_sunset.png")

MAKE_BLEND = r"""
import sys, math, bpy
from mathutils import Quaternion
from cloud_inverse.core.io import procedural
from cloud_inverse.blender import scene_io
bpy.ops.wm.read_factory_settings(use_empty=True)
sc = procedural.default_scene((40, 26, 40), width=64, height=48)
obs = scene_io.build_scene(sc, sys.argv[2])
s = bpy.context.scene
s.render.resolution_x, s.render.resolution_y = 64, 48
s.frame_start, s.frame_end = 1, 21
if sys.argv[3] == "animated":
    sun = obs["sun"]
    q0 = sun.rotation_quaternion.copy()
    sun.keyframe_insert("rotation_quaternion", frame=1)
    sun.rotation_quaternion = Quaternion((1, 0, 0), math.radians(35)) @ q0   # the sun goes down
    sun.keyframe_insert("rotation_quaternion", frame=21)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""

KEYS_OF = r"""
import sys, json, bpy
from cloud_inverse.blender import apply, nodes, scene_io, sequence, world
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
sc = bpy.context.scene
vol, sun = scene_io.find_volume_object(sc), scene_io.find_sun_object(sc)
keyed = {}
for ch in apply.channels(vol, sun, sc):
    fcs = [f for f in nodes.fcurves(ch.id_block) if f.data_path == ch.data_path]
    keyed[ch.data_path] = sorted({kp.co.x for f in fcs for kp in f.keyframe_points})
print("RESULT " + json.dumps({"keyed": keyed, "sky": world.sky_output(sc.world.node_tree).node.name,
                              "rot": len([f for f in nodes.fcurves(sun) if f.data_path == "rotation_quaternion"])}))
"""

FAST = ["--generations", "4", "--spp", "8", "--width", "64", "--top-k", "3"]


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _blend(d, kind):
    r = _run("-c", MAKE_BLEND, str(d / f"{kind}.blend"), str(d), kind)
    assert r.returncode == 0, r.stderr[-2000:]
    return d / f"{kind}.blend"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    pytest.importorskip("bpy")
    from cloud_inverse.core.io import vdb
    if not vdb.have_openvdb():
        pytest.skip("OpenVDB's Python module is not available here (the bpy 4.2 wheel ships none)")
    d = tmp_path_factory.mktemp("scene")
    return {"animated": _blend(d, "animated"), "still": _blend(d, "still")}


def _keys(frames, photos):
    out = []
    for f, p in zip(frames, photos):
        out += ["--key", f"{f}:{p}"]
    return out


@pytest.mark.blender
def test_three_keys_estimate_choose_apply_and_rerun(scenes, tmp_path):
    photos = [shared_file(p) for p in PHOTOS]
    out, cache = tmp_path / "out", tmp_path / "cache"
    args = ["-m", "cloud_inverse", "estimate", "--blend", str(scenes["animated"]), *_keys((1, 11, 21), photos),
            "--out", str(out), "--cache", str(cache), "--seed", "2", "--apply", *FAST]
    r = _run(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "not animated" not in r.stderr
    res = json.loads((out / "result.json").read_text())
    ks = res["keys"]
    assert [k["frame"] for k in ks] == [1, 11, 21] and all(k["status"] == "ok" for k in ks)
    assert len({tuple(k["sun_direction"]) for k in ks}) == 3, "each key reads the sun at its own frame"
    assert res["sequence"]["sun_animated"] is True and res["sequence"]["margin"] == 0.02
    for k, p in zip(ks, photos):
        assert k["photo"] == str(p)
        assert k["given_up_O"] <= 0.02 + 1e-12 and k["chosen_O"] == pytest.approx(k["best_O"] + k["given_up_O"])
        assert k["reason"] and set(k["chosen"]["params"]) == {"L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a", "c_in"}
        assert k["chosen"] in k["candidates"]
        # the chosen set imaged and scored on its own quiet terms, its parameters as chosen
        first, ref = k["candidates"][0], k["refine"]
        assert k["best_O"] == (ref["O_full"] if first["refined"] else first["O"])
        assert [c["refined"] for c in k["candidates"]].count(True) == 1 and k["chosen"]["refined"]
        assert k["chosen"]["O"] == pytest.approx(ref["O"]) and ref["O_full"] == pytest.approx(k["chosen_O"])
        assert not ref["polished"] and ref["params_after"] == ref["params_before"]
        for c in k["candidates"]:
            assert c["image"].startswith(f"key_{k['frame']}/") and (out / c["image"]).is_file()
        assert k["timings"]["precompute_cached"] is False
    assert res["applied"]["frames"] == [1, 11, 21] and (out / "applied.blend").is_file()
    # applied.blend: every value Apply writes is keyed at every key, the sky blends, the
    # sun keeps the artist's rotation keys
    r = _run("-c", KEYS_OF, str(out / "applied.blend"))
    got = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])
    assert got["keyed"] and all(v == [1.0, 11.0, 21.0] for v in got["keyed"].values()), got
    assert got["sky"] == "CI Sky Blend 3" and got["rot"] == 4
    # a rerun into the same folder re-uses every key's precompute and chooses the same
    r = _run(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    res2 = json.loads((out / "result.json").read_text())
    assert all(k["timings"]["precompute_cached"] for k in res2["keys"])
    assert [k["chosen"]["params"] for k in res2["keys"]] == [k["chosen"]["params"] for k in ks]


@pytest.mark.blender
def test_bad_keys(scenes, tmp_path):
    photos = [shared_file(p) for p in PHOTOS[:2]]
    base = ["-m", "cloud_inverse", "estimate", "--blend", str(scenes["still"]), "--cache", str(tmp_path / "cache"),
            *FAST]
    # two keys on one frame, a malformed key, --photo with --key: one line, rc 2, nothing made
    for i, (extra, needle) in enumerate(((_keys((5, 5), photos), "two keys on frame 5"),
                                         (["--key", "five:" + str(photos[0])], "FRAME:PHOTO"),
                                         (["--key", "1:" + str(photos[0]), "--photo", str(photos[0])],
                                          "exclude each other"))):
        out = tmp_path / f"o{i}"
        r = _run(*base, *extra, "--out", str(out))
        errs = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("warning: ")]
        assert r.returncode == 2 and len(errs) == 1 and needle in errs[0], (extra, r.stderr[-2000:])
        assert not out.exists()
    # a sun without animation (one direction, said once), a key outside the frame range
    # (warned, still keyed), a key whose photo fails analysis (the others still run)
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 2)
    out = tmp_path / "out"
    r = _run(*base, *_keys((1, 11, 40), (photos[0], junk, photos[1])), "--out", str(out), "--apply")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stderr.count("not animated") == 1, r.stderr
    assert "40 outside the scene's frame range 1–21" in r.stderr
    res = json.loads((out / "result.json").read_text())
    ks = {k["frame"]: k for k in res["keys"]}
    assert ks[11]["status"] == "failed" and "photo" in ks[11]["reason"].lower() and "chosen" not in ks[11]
    assert ks[1]["status"] == ks[40]["status"] == "ok"
    assert ks[1]["sun_direction"] == ks[40]["sun_direction"] and res["sequence"]["sun_animated"] is False
    assert res["applied"]["frames"] == [1, 40]
    # every key failing is an error
    r = _run(*base, *_keys((1, 2), (junk, tmp_path / "missing.jpg")), "--out", str(tmp_path / "none"))
    errs = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("warning: ")]
    assert r.returncode == 2 and len(errs) == 1 and "no key could be estimated" in errs[0], r.stderr
    assert not (tmp_path / "none").exists()


@pytest.mark.blender
def test_keys_with_a_given_sun(scenes, tmp_path):
    """``--key FRAME:PHOTO@AZ,EL``: the lamp (not animated here) is keyed to that direction
    at that frame first, so each key is estimated under its own sun."""
    import math
    photos = [shared_file(p) for p in PHOTOS[:2]]
    out = tmp_path / "out"
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(scenes["still"]), "--cache", str(tmp_path / "c"),
             "--key", f"1:{photos[0]}@200,60", "--key", f"9:{photos[1]}@240,10", "--out", str(out), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "keyed to the given direction at frame(s) 1, 9" in r.stderr and "not animated" not in r.stderr
    res = json.loads((out / "result.json").read_text())
    for k, (az, el) in zip(res["keys"], ((200, 60), (240, 10))):
        assert k["sun_given"] == [az, el]
        a, e = math.radians(az), math.radians(el)
        to_sun = [math.sin(a) * math.cos(e), math.cos(a) * math.cos(e), math.sin(e)]
        assert k["sun_direction"] == pytest.approx([-v for v in to_sun], abs=1e-5)   # the light travels away
    assert res["sequence"]["sun_animated"] is True


@pytest.mark.blender
def test_a_given_sun_leaves_the_other_keys_under_the_lamp(scenes, tmp_path):
    """One key with ``@AZ,EL`` and one without, the lamp not animated: the key without
    keeps the lamp's own direction. Keying the lamp at the given frame alone gave its
    rotation to every frame (one keyframe holds everywhere), so both keys had the given
    sun and the second key's precompute was the first's."""
    import math
    photos = [shared_file(p) for p in PHOTOS[:2]]
    out = tmp_path / "out"
    r = _run("-m", "cloud_inverse", "estimate", "--blend", str(scenes["still"]), "--cache", str(tmp_path / "c"),
             "--key", f"1:{photos[0]}", "--key", f"9:{photos[1]}@240,10", "--out", str(out), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    lamp = _run("-c", "import sys, json, bpy\nbpy.ops.wm.open_mainfile(filepath=sys.argv[1])\n"
                "m = bpy.data.objects['Sun'].matrix_world\nprint('RESULT ' + json.dumps([-m[i][2] for i in range(3)]))",
                str(scenes["still"]))
    own = json.loads([ln for ln in lamp.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])
    assert res["keys"][0]["sun_given"] is None
    assert res["keys"][0]["sun_direction"] == pytest.approx(own, abs=1e-5)
    a, e = math.radians(240), math.radians(10)
    given = [-math.sin(a) * math.cos(e), -math.cos(a) * math.cos(e), -math.sin(e)]
    assert res["keys"][1]["sun_direction"] == pytest.approx(given, abs=1e-5)
