"""After Apply the scene is the artist's again (paper Figs. 10, 11, 15): they move the
camera and the sun and render, or edit the result by hand, and Cycles must still show
what the model predicts for the scene as it now stands.

One bpy script (the test cloud, 96×72) applies the bench's true parameters, then for
three situations reads the scene back (scene_io.read_scene, apply.read_applied),
precomputes the model for that view and compares it with a Cycles render:

* (a) as applied;
* (b) camera orbited 25° about the vertical through the cloud (location + rotation,
  still looking at it) and the sun moved to another elevation and azimuth (Figs. 10, 15);
* (c) hand edits on the datablocks, as an artist makes them (Fig. 11): the Principled
  Volume's Density × 0.6 and the Sun lamp's Color orange. Same view as (a), so the
  precompute of (a) (geometry only) serves it; the script checks the view is unchanged.
  c_in is read back from the Sun's Color, and the Emission Color follows it by driver;
* (d) as (c) with the sun's Strength 0: the ambient emission alone, whose colour in
  Cycles must be the recoloured sun's (the render's depsgraph evaluates the driver).
"""
from __future__ import annotations

import pytest

from blender_subprocess import needs_openvdb, run_bpy

pytestmark = pytest.mark.blender

SCRIPT = """
import math, time
import cv2
from mathutils import Vector
from cloud_inverse.core.io import procedural
from cloud_inverse.core import precompute as pc
from cloud_inverse.core.precompute import backends
from cloud_inverse.core.model import compose as model, objective
from cloud_inverse.core import pipeline
from cloud_inverse.core.params import Params, default_ranges
from cloud_inverse.commands import common
from cloud_inverse.blender import scene_io, apply, render

W, H, K, SPP = 96, 72, 4, __SPP__
sc_core = procedural.default_scene(shape=(48, 30, 48), width=W, height=H)
obs = scene_io.build_scene(sc_core, TMP, density=1.0)
vol_ob, sun_ob, cam_ob = obs["volume"], obs["sun"], obs["camera"]
scene = bpy.context.scene
p_true = common.true_params(default_ranges(sc_core.volume, sc_core.camera))
assert tuple(p_true.kappa_a) == (0.0, 0.0, 0.0)
sky_full = procedural.synthetic_sky(H, W)
apply.apply_candidate(scene, vol_ob, sun_ob, p_true, k_max=K, sky_image=sky_full)
backend = "opencl" if "opencl" in backends.available() else "numpy"

def O(a, b, m):
    return float(objective.objective(objective.histograms(np.moveaxis(a[m], -1, 0), 64),
                                     objective.histograms(np.moveaxis(b[m], -1, 0), 64)))

def situation(name, seed, pre=None, spp=SPP, c_in_alt=None):
    bpy.context.view_layer.update()
    core = scene_io.read_scene(scene)
    params = Params.from_dict(apply.read_applied(vol_ob, sun_ob, scene))
    t0 = time.perf_counter()
    if pre is None:
        pre = pc.precompute(core, pc.PrecomputeConfig.paper(k_max=K, spp=2000, seed=seed), backend=backend)
    pre_s = time.perf_counter() - t0
    sky = pipeline.resize_sky(sky_full, pre.height, pre.width)
    pred = model.compose_image(pre, params, sky)
    img, wall = render.render(samples=spp, filter_size=0.01, seed=seed)
    cyc = img[..., :3]
    m = pre.mask()
    # clear sky 2 px beyond the silhouette: the World's Window-mapped sky after the move
    far = cv2.erode((~m).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    # what the model says with another c_in (diagnostic: the colour Cycles would show if
    # the emission had kept it)
    pred_alt = pred if c_in_alt is None else model.compose_image(
        pre, Params.from_dict({**params.to_dict(), "c_in": list(c_in_alt)}), sky)
    res = {"params": params.to_dict(), "sun_color": list(sun_ob.data.color), "pixels": int(m.sum()),
           "ratio": float(cyc[m].mean() / pred[m].mean()),
           "ratio_rgb": (cyc[m].mean(0) / pred[m].mean(0)).tolist(),
           "O_raw": O(cyc, pred, m), "O_blur": O(cv2.blur(cyc, (3, 3)), cv2.blur(pred, (3, 3)), m),
           "ratio_rgb_alt_c_in": (cyc[m].mean(0) / pred_alt[m].mean(0)).tolist(),
           "sky_err": float(np.abs(cyc[far] - sky[far]).max()),
           "cyc_mean_rgb": cyc[m].mean(0).tolist(), "render_s": wall, "pre_s": pre_s,
           "cam": core.camera.camera_to_world.tolist(), "sun_dir": core.sun.direction.tolist()}
    return res, pre, cyc, m

out = {"backend": backend}
out["a"], pre_a, cyc_a, m_a = situation("a", 1)
cam0, sunq0 = cam_ob.matrix_world.copy(), sun_ob.rotation_quaternion.copy()

# (b) orbit the camera 25° about the vertical through the cloud's centre: location and
# Euler Z together (XYZ order: a world-Z turn adds to Z), so it keeps looking at the cloud
lo, hi = sc_core.volume.world_bounds()
c = Vector(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0))
a = math.radians(25.0)
d = cam_ob.location - c
cam_ob.location = c + Vector((d.x * math.cos(a) - d.y * math.sin(a), d.x * math.sin(a) + d.y * math.cos(a), d.z))
cam_ob.rotation_euler.z += a
# the sun lower (30° elevation) and 40° further round, still on the camera's side
to_sun0 = Vector(sunq0 @ Vector((0, 0, 1)))
az = math.atan2(to_sun0.y, to_sun0.x) + math.radians(40.0)
el = math.radians(30.0)
sun_ob.rotation_quaternion = Vector((math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                     math.sin(el))).to_track_quat("Z", "Y")
out["b"], pre_b, cyc_b, m_b = situation("b", 2)
out["b"]["to_sun0"], out["b"]["elev0_deg"] = list(to_sun0), math.degrees(math.asin(to_sun0.z))

# (c) back to the applied view; hand edits on the datablocks themselves
cam_ob.matrix_world = cam0
sun_ob.rotation_quaternion = sunq0
mat = vol_ob.data.materials[0]
# the Principled Volume the Material Output shows (the tree also keeps build_scene's own,
# unlinked since Apply linked its "CI Principled Volume": an artist edits the linked one)
mout = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n.is_active_output)
pv = mout.inputs["Volume"].links[0].from_node
out["c_pv_nodes"] = [n.name for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeVolumePrincipled"]
pv.inputs["Density"].default_value *= 0.6
sun_ob.data.color = (1.0, 0.55, 0.25)
bpy.context.view_layer.update()
core_c = scene_io.read_scene(scene)
out["c_same_view"] = bool(np.allclose(core_c.camera.camera_to_world, out["a"]["cam"], atol=1e-5)
                          and np.allclose(core_c.sun.direction, out["a"]["sun_dir"], atol=1e-5))
out["c"], _, cyc_c, m_c = situation("c", 3, pre=pre_a)
# (d) the ambient glow alone (sun Strength 0, its orange Color kept): the cloud shows its
# emission only, which Cycles colours through the Emission Color's driver; against the
# model with the applied c_in too, to show the colour did change
pv_es = next(s for s in pv.inputs if s.identifier == "Emission Color")
out["d_emission_color"] = list(pv_es.default_value)[:3]
sun_ob.data.energy = 0.0
out["d"], _, cyc_d, m_d = situation("d", 4, pre=pre_a, spp=64, c_in_alt=p_true.c_in)
# the emission itself: the image minus the sky seen through the cloud (the model with no
# light at all), in Cycles and in the model; its colour is c_in (× the same ρ-integral)
p_d = Params.from_dict(out["d"]["params"])
sky_d = pipeline.resize_sky(sky_full, pre_a.height, pre_a.width)
through = model.compose_image(pre_a, Params.from_dict({**p_d.to_dict(), "L_amb": 0.0}), sky_d)
e_cyc = (cyc_d - through)[m_d].mean(0)
e_model = (model.compose_image(pre_a, p_d, sky_d) - through)[m_d].mean(0)
out["d"]["emission_rgb_cycles"], out["d"]["emission_rgb_model"] = e_cyc.tolist(), e_model.tolist()

def differs(cyc, m):
    union = m | m_a
    return {"iou": float((m & m_a).sum() / union.sum()),
            "mean_rgb_change": (cyc[m].mean(0) / cyc_a[m_a].mean(0) - 1).tolist()}
out["b_vs_a"], out["c_vs_a"] = differs(cyc_b, m_b), differs(cyc_c, m_c)
out["sigma_t_applied"] = p_true.sigma_t
emit(out)
"""

#: Cycles samples per pixel: 256, not 512, to keep the test near 90 s on 2 cores. The
#: bound leaves ~25 % over the worst blurred O measured (0.095, camera and sun moved);
#: the per-situation figures are in docs/design-notes.md.
SPP = 256
O_BLUR_LIMIT = 0.12


@pytest.fixture(scope="module")
def result():
    r = run_bpy(SCRIPT.replace("__SPP__", str(SPP)))
    print(r)
    return r


def _check(s):
    """Cycles against the model of the scene as read back, over the model's cloud mask."""
    assert s["sky_err"] <= 1e-4, s          # the Window-mapped sky: still per pixel
    assert 0.98 <= s["ratio"] <= 1.02, s
    # per channel too: a mean over RGB hides a colour read back wrong
    for x in s["ratio_rgb"]:
        assert 0.98 <= x <= 1.02, s
    assert s["O_blur"] <= O_BLUR_LIMIT, s


@needs_openvdb
def test_as_applied(result):
    _check(result["a"])


@needs_openvdb
def test_camera_and_sun_moved(result):
    """Figs. 10, 15: the view and the sun change after Apply; the model of the new view
    (precomputed from the scene as read back) still matches Cycles."""
    b = result["b"]
    assert b["params"] == result["a"]["params"], "moving the camera and sun changes no parameter"
    d = result["b_vs_a"]   # not trivially the same picture
    assert d["iou"] < 0.95 or max(abs(x) for x in d["mean_rgb_change"]) > 0.05, d
    _check(b)


@needs_openvdb
def test_hand_edit_density(result):
    """Fig. 11: Density × 0.6 on the linked Principled Volume is read back and rendered as
    the model says. Checked on the red channel, where the orange sun (1, .55, .25) and the
    applied c_in (1, .95, .85) agree, so this holds apart from the colour handling (which
    test_hand_edit_sun_colour checks on all three)."""
    c = result["c"]
    assert result["c_same_view"]
    assert c["params"]["sigma_t"] == pytest.approx(0.6 * result["sigma_t_applied"], rel=1e-6)
    d = result["c_vs_a"]
    assert max(abs(x) for x in d["mean_rgb_change"]) > 0.05, d
    assert c["sky_err"] <= 1e-4, c
    assert 0.98 <= c["ratio_rgb"][0] <= 1.02, c


@needs_openvdb
def test_hand_edit_sun_colour(result):
    """Fig. 11a: the artist recolours the Sun lamp only. c_in is read back from it (its one
    source) and the cloud's ambient glow follows it through the Emission Color's drivers,
    so Cycles matches the model of the scene per channel."""
    c = result["c"]
    assert c["params"]["c_in"] == pytest.approx(c["sun_color"], abs=1e-6), c
    _check(c)


@needs_openvdb
def test_sun_colour_drives_emission(result):
    """Changing only the Sun's Color recolours the emission in Cycles (the render's
    depsgraph evaluates the driver): with the sun's Strength at 0 the cloud shows its
    ambient emission alone, and it matches the model with the orange c_in per channel,
    not the applied one."""
    d = result["d"]
    assert result["d_emission_color"] == pytest.approx(result["c"]["sun_color"], abs=1e-6)
    assert d["params"]["L_in"] == 0.0 and d["sky_err"] <= 1e-4, d
    for x in d["ratio_rgb"]:
        assert 0.98 <= x <= 1.02, d
    # had the emission kept the applied (1, .95, .85), green and blue would be ~9 % off
    assert max(d["ratio_rgb_alt_c_in"][1:]) < 0.95, d
    # the emission alone (image − sky through the cloud) has the sun's colour: G/R, B/R
    e, em = d["emission_rgb_cycles"], d["emission_rgb_model"]
    assert [e[1] / e[0], e[2] / e[0]] == pytest.approx([0.55, 0.25], abs=0.02), d
    for x, y in zip(e, em):
        assert x == pytest.approx(y, rel=0.03), d
