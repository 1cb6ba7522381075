"""Keyframed parameter sets (paper Fig. 13): a daytime set at frame 1 and a sunset set at
frame 250 evaluate to each set at their frames and interpolate in between."""
from __future__ import annotations

import pytest

from blender_subprocess import run_bpy

pytestmark = pytest.mark.blender

SCRIPT = """
from cloud_inverse.blender import keyframes, nodes
# no .vdb needed to keyframe (and the bpy 4.2 wheel cannot write one): an empty Volume
sc = bpy.context.scene
vol_ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol_ob)
sun_ob = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun_ob)
obs = {"volume": vol_ob, "sun": sun_ob}
s = bpy.context.scene.cloud_inverse
day = dict(L_in=6.0, g=0.7, sigma_t=2.0, beta=0.95, L_amb=0.05, c_in=(1.0, 0.98, 0.95), kappa_a=(0.02, 0.03, 0.04))
sunset = dict(L_in=2.5, g=0.4, sigma_t=3.0, beta=0.8, L_amb=0.2, c_in=(1.0, 0.55, 0.3), kappa_a=(0, 0, 0))
for i, p in enumerate((day, sunset)):
    c = s.candidates.add(); c.rank = i + 1; c.k_max = 4
    for k, v in p.items():
        setattr(c, k, v)
r1 = bpy.ops.cloud_inverse.keyframe_candidate(index=0, frame=1)
r2 = bpy.ops.cloud_inverse.keyframe_candidate(index=1, frame=250)
vol, sun = obs["volume"], obs["sun"]
out = {"ops": [sorted(r1), sorted(r2)],
       "at": {f: keyframes.evaluate_params(vol, sun, f, sc) for f in (1, 60, 125.5, 200, 250)}}
from cloud_inverse.blender import haze_box
# the sunset set has κ_a = 0, keyed after a κ_a > 0 set: the atmosphere (the haze box) stays
out["volume_linked"] = haze_box.find(sc) is not None
# and a later κ_a = 0 Apply keeps it (κ is animated)
bpy.ops.cloud_inverse.apply_candidate(index=1)
out["volume_linked_after_apply"] = haze_box.find(sc) is not None
# what the scene holds at a frame (not only the F-curves): frame_set drives the sockets
bpy.context.scene.frame_set(125)
from cloud_inverse.blender import apply
out["scene_125"] = apply.read_applied(vol, sun, bpy.context.scene)
# the box's κ follows the World's keyed κ through its drivers
hm = haze_box.find(sc).data.materials[0].evaluated_get(bpy.context.evaluated_depsgraph_get())
out["box_kappa_125"] = [hm.node_tree.nodes["CI Kappa"].inputs[i].default_value for i in range(3)]
# c_in is keyed on the sun only; the Emission Color follows it through its driver
nt = vol.data.materials[0].node_tree
pv = next(n for n in nt.nodes if n.get("cloud_inverse") == "Principled Volume")
es = next(s for s in pv.inputs if s.identifier == "Emission Color")
ep = es.path_from_id("default_value")
out["emission_125"] = list(es.default_value)[:3]
out["sun_125"] = list(sun.data.color)
out["emission_fcurves"] = [f.array_index for f in nodes.fcurves(nt) if f.data_path == ep]
out["emission_drivers"] = sorted(f.array_index for f in nt.animation_data.drivers if f.data_path == ep)
# an Apply onto keyframed channels says the animation wins; one that keys next does not
out["apply_warns"] = apply.apply_candidate(sc, vol, sun, s.candidates[0].params(), 4)
out["keying_warns"] = apply.apply_candidate(sc, vol, sun, s.candidates[0].params(), 4, keying=True)
emit(out)
"""


def test_two_keyframed_sets_interpolate():
    out = run_bpy(SCRIPT)
    assert out["ops"] == [["FINISHED"], ["FINISHED"]]
    at = out["at"]
    day = dict(L_in=6.0, g=0.7, sigma_t=2.0, beta=0.95, L_amb=0.05, c_in=(1.0, 0.98, 0.95))
    sunset = dict(L_in=2.5, g=0.4, sigma_t=3.0, beta=0.8, L_amb=0.2, c_in=(1.0, 0.55, 0.3))
    for frame, want in (("1", day), ("250", sunset)):
        for k, v in want.items():
            got = at[frame][k]
            if k == "c_in":
                assert got == pytest.approx(list(v), abs=1e-5), (frame, k)
                assert at[frame]["sun_color"] == pytest.approx(list(v), abs=1e-5)
            else:
                assert got == pytest.approx(v, abs=1e-5), (frame, k, got)
    for k in ("L_in", "g", "sigma_t", "beta", "L_amb"):
        a, b = day[k], sunset[k]
        vals = [at[f][k] for f in ("1", "60", "125.5", "200", "250")]
        lo, hi = min(a, b), max(a, b)
        assert all(lo - 1e-6 <= v <= hi + 1e-6 for v in vals), (k, vals)
        # monotone from one set to the other, and halfway at the midpoint (Bezier, symmetric keys)
        d = [y - x for x, y in zip(vals, vals[1:])]
        assert all(x * (b - a) >= -1e-9 for x in d), (k, vals)
        assert vals[2] == pytest.approx(0.5 * (a + b), rel=1e-3), (k, vals)
    # green of c_in (the sun's colour) fades 0.98 → 0.55
    assert 0.55 < at["125.5"]["c_in"][1] < 0.98
    keyed = [w for w in out["apply_warns"] if "keyframed" in w]
    assert len(keyed) == 1 and "sigma_t" in keyed[0] and "L_in" in keyed[0], out["apply_warns"]
    assert not any("keyframed" in w for w in out["keying_warns"])
    assert out["scene_125"]["sigma_t"] == pytest.approx(at["125.5"]["sigma_t"], abs=0.05)
    # κ_a (World "Kappa" node, one value for absorption and sky emission) interpolates too
    assert at["1"]["kappa_a"] == pytest.approx([0.02, 0.03, 0.04], abs=1e-6)
    assert at["250"]["kappa_a"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    assert at["125.5"]["kappa_a"] == pytest.approx([0.01, 0.015, 0.02], rel=1e-3)
    assert out["scene_125"]["kappa_a"][2] == pytest.approx(at["125.5"]["kappa_a"][2], abs=0.002)
    assert out["volume_linked"] and out["volume_linked_after_apply"]
    assert out["box_kappa_125"] == pytest.approx(out["scene_125"]["kappa_a"], abs=1e-6)
    # one source for c_in: the sun's keyed Color; the Emission Color is driven, not keyed
    assert out["emission_fcurves"] == [] and out["emission_drivers"] == [0, 1, 2], out
    assert out["scene_125"]["c_in"] == pytest.approx(at["125.5"]["c_in"], abs=0.01)
    assert out["emission_125"] == pytest.approx(out["sun_125"], abs=1e-6), out
    assert 0.55 < out["emission_125"][1] < 0.98


NO_HAZE = """
from cloud_inverse.blender import haze_box, keyframes
sc = bpy.context.scene
vol_ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol_ob)
sun_ob = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun_ob)
s = sc.cloud_inverse
for i, (L, k) in enumerate(((6.0, (0, 0, 0)), (2.5, (0, 0, 0)), (3.0, (0.0, 0.02, 0.0)))):
    c = s.candidates.add(); c.rank = i + 1; c.k_max = 4; c.L_in = L; c.kappa_a = k
out = {"ops": [sorted(bpy.ops.cloud_inverse.keyframe_candidate(index=0, frame=1)),
               sorted(bpy.ops.cloud_inverse.keyframe_candidate(index=1, frame=50))]}
out["box_after_two_clear_keys"] = haze_box.find(sc) is not None
out["kappa_50"] = keyframes.evaluate_params(vol_ob, sun_ob, 50, sc)["kappa_a"]
bpy.ops.cloud_inverse.keyframe_candidate(index=2, frame=100)
out["box_after_a_hazy_key"] = haze_box.find(sc) is not None
out["kappa_1_100"] = [keyframes.evaluate_params(vol_ob, sun_ob, f, sc)["kappa_a"] for f in (1, 100)]
emit(out)
"""


def test_keys_that_all_have_no_haze_make_no_haze_volume():
    """κ_a = 0 at every key so far: κ is keyed (so a later hazy key cannot leak into the
    earlier frames) but no haze box renders yet; the first key with κ_a > 0 brings it."""
    out = run_bpy(NO_HAZE)
    assert out["ops"] == [["FINISHED"], ["FINISHED"]]
    assert not out["box_after_two_clear_keys"] and out["kappa_50"] == [0.0, 0.0, 0.0]
    assert out["box_after_a_hazy_key"]
    assert out["kappa_1_100"][0] == pytest.approx([0, 0, 0]) and out["kappa_1_100"][1] == pytest.approx([0, 0.02, 0])
