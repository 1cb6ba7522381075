"""Applying a keyed sequence (blender/sequence.py, issue 14): every value Apply writes is
keyed at every key, the sun's own rotation animation is left as it was, and the World's
sky blends from one key's sky to the next (exactly each key's sky at its frame).
No .vdb needed (an empty Volume object), so it runs on the bpy 4.2 wheel too."""
from __future__ import annotations

import pytest

from blender_subprocess import run_bpy

pytestmark = pytest.mark.blender

SCRIPT = """
import math
from mathutils import Quaternion
from cloud_inverse.blender import apply, keyframes, nodes, sequence, world
from cloud_inverse.core.params import Params
sc = bpy.context.scene
vol_ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol_ob)
sun_ob = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun_ob)
sun_ob.rotation_mode = "QUATERNION"
sun_ob.keyframe_insert("rotation_quaternion", frame=1)
sun_ob.rotation_quaternion = Quaternion((1, 0, 0), math.radians(60))
sun_ob.keyframe_insert("rotation_quaternion", frame=30)
rot_before = [[tuple(kp.co) for kp in f.keyframe_points] for f in nodes.fcurves(sun_ob)]
sets = {1: Params(L_in=6.0, g=0.7, sigma_t=2.0, beta=0.95, L_amb=0.05, c_in=(1.0, 0.98, 0.95)),
        15: Params(L_in=4.0, g=0.6, sigma_t=2.5, beta=0.9, L_amb=0.1, c_in=(1.0, 0.8, 0.6), kappa_a=(0.01, 0.02, 0.03)),
        30: Params(L_in=2.0, g=0.5, sigma_t=3.0, beta=0.85, L_amb=0.2, c_in=(1.0, 0.5, 0.3))}
skies = {1: (0.2, 0.4, 0.9), 15: (0.6, 0.5, 0.5), 30: (0.9, 0.4, 0.1)}
keys = [sequence.Key(f, p, 4, np.full((6, 8, 3), skies[f], np.float32)) for f, p in sets.items()]
sc.frame_set(7)
warns = sequence.apply_sequence(sc, vol_ob, sun_ob, keys[::-1], interpolation=INTERP)
out = {"frame_after": sc.frame_current, "warns": len(warns)}
chans = apply.channels(vol_ob, sun_ob, sc)
out["keyed"] = {}
for ch in chans:
    fcs = [f for f in nodes.fcurves(ch.id_block) if f.data_path == ch.data_path]
    out["keyed"][ch.data_path] = sorted({(kp.co.x, kp.interpolation) for f in fcs for kp in f.keyframe_points})
out["at"] = {f: keyframes.evaluate_params(vol_ob, sun_ob, f, sc) for f in (1, 8, 15, 22, 30)}
out["rot_after"] = [[tuple(kp.co) for kp in f.keyframe_points] for f in nodes.fcurves(sun_ob)
                    if f.data_path == "rotation_quaternion"]
out["rot_before"] = rot_before
nt = sc.world.node_tree
out["sky_out"] = world.sky_output(nt).node.name
emis = nodes.find(nt, "Atmosphere Emission Color")
out["atmos_sky"] = emis.inputs[0].links[0].from_node.name if emis.inputs[0].links else None
from cloud_inverse.blender import haze_box
hz = haze_box.find(sc)        # a key has a κ_a: the haze box carries the blended sky too
fac, box_fac = {}, {}
for f in (1, 8, 15, 22, 30):
    sc.frame_set(f)
    fac[f] = [nodes.input_socket(nodes.find(nt, sequence.blend_role(i)), "Factor_Float").default_value for i in (1, 2)]
    hnt = hz.data.materials[0].evaluated_get(bpy.context.evaluated_depsgraph_get()).node_tree
    box_fac[f] = [nodes.input_socket(nodes.find(hnt, sequence.blend_role(i)), "Factor_Float").default_value
                  for i in (1, 2)]
out["fac"], out["box_fac"] = fac, box_fac
out["tex_images"] = [nodes.find(nt, sequence.sky_key_role(i)).image.name for i in range(3)]
out["tex_px"] = [list(nodes.find(nt, sequence.sky_key_role(i)).image.pixels[:3]) for i in range(3)]
# a later single-key Apply shows its own sky again (the chain is left unused)
apply.apply_candidate(sc, vol_ob, sun_ob, sets[1], 4, sky_image=np.zeros((6, 8, 3), np.float32))
out["sky_out_after_apply"] = world.sky_output(nt).node.name
emit(out)
"""


@pytest.mark.parametrize("interp", ["bezier", "linear"])
def test_sequence_keys_every_channel_and_blends_the_sky(interp):
    out = run_bpy(SCRIPT.replace("INTERP", repr(interp)))
    assert out["frame_after"] == 7
    mode = {"bezier": "BEZIER", "linear": "LINEAR"}[interp]
    assert len(out["keyed"]) >= 9        # σ_t, β, g, L_amb, L_in, c_in, κ_a ×3
    for path, kps in out["keyed"].items():
        assert kps == [[1.0, mode], [15.0, mode], [30.0, mode]], (path, kps)
    at = out["at"]
    assert at["1"]["sigma_t"] == pytest.approx(2.0, abs=1e-5) and at["15"]["beta"] == pytest.approx(0.9, abs=1e-5)
    assert at["30"]["L_in"] == pytest.approx(2.0, abs=1e-5) and at["30"]["c_in"][1] == pytest.approx(0.5, abs=1e-5)
    assert at["15"]["kappa_a"] == pytest.approx([0.01, 0.02, 0.03], abs=1e-6)
    assert at["1"]["kappa_a"] == pytest.approx([0, 0, 0], abs=1e-6)
    assert 2.0 < at["8"]["sigma_t"] < 2.5 and 2.5 < at["22"]["sigma_t"] < 3.0
    if interp == "linear":
        assert at["8"]["sigma_t"] == pytest.approx(2.0 + 0.5 * 7 / 14, abs=1e-4)
    # the artist's sun animation is untouched
    assert out["rot_after"] == out["rot_before"] and len(out["rot_after"]) == 4
    # the sky: the blend chain feeds the camera-ray sky and the atmosphere's emission;
    # factor i is 0 up to key i−1, 1 from key i on: each key shows exactly its own sky
    assert out["sky_out"] == "CI Sky Blend 3" and out["atmos_sky"] == "CI Sky Blend 3"
    fac = out["fac"]
    assert fac["1"] == [0.0, 0.0] and fac["15"] == [pytest.approx(1.0), 0.0] and fac["30"] == [1.0, 1.0]
    assert 0 < fac["8"][0] < 1 and fac["8"][1] == 0 and fac["22"][0] == 1 and 0 < fac["22"][1] < 1
    if interp == "linear":
        assert fac["8"][0] == pytest.approx(0.5, abs=1e-4)
    for f, v in out["box_fac"].items():     # the haze box's copy of the chain, driven by the World's
        assert v == pytest.approx(fac[f], abs=1e-6), (f, v, fac[f])
    assert out["tex_images"] == ["CI Sky Key 1", "CI Sky Key 15", "CI Sky Key 30"]
    for px, want in zip(out["tex_px"], ((0.2, 0.4, 0.9), (0.6, 0.5, 0.5), (0.9, 0.4, 0.1))):
        assert px == pytest.approx(list(want), abs=1e-5)
    assert out["sky_out_after_apply"] == "CI Sky"
