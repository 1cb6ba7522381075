"""Apply: the Principled Volume mapping, and the check that makes the product worth
anything — a Cycles render of an applied candidate reproduces the model's predicted image
(core.model.compose.compose_image from the precompute). The measurements behind the
bounds are in docs/design-notes.md (the Blender side).
"""
from __future__ import annotations

import os

import pytest

from blender_subprocess import needs_openvdb, run_bpy


MAPPING = """
from cloud_inverse.blender import apply
from cloud_inverse.core.params import Params
sc = bpy.context.scene
vol_ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol_ob)
sun_ob = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun_ob)
# a user material with their own nodes, a Surface shader and a note: kept, not destroyed
mat = bpy.data.materials.new("UserCloud")
if bpy.app.version < (5, 0, 0):
    mat.use_nodes = True
nt = mat.node_tree
note = nt.nodes.new("ShaderNodeValue"); note.name = "My Value"; note.outputs[0].default_value = 7.0
vol_ob.data.materials.append(mat)
assert sc.world is None
p = Params(L_in=4.5, g=0.35, sigma_t=2.5, beta=0.9, L_amb=0.2, kappa_a=(0.0, 0.0, 0.0), c_in=(1.0, 0.8, 0.6))
bad = None
try:
    apply.apply_candidate(sc, None, sun_ob, p, 8)
except Exception as e:
    bad = str(e)
untouched = sc.world is None and len(nt.nodes) == 3 - (bpy.app.version < (5, 0, 0) and 0)
sc.cycles.film_exposure = 2.5       # an artist's brighter film: Apply resets it
w = apply.apply_candidate(sc, vol_ob, sun_ob, p, 8, np.full((6, 8, 3), 0.3, np.float32))
n_nodes = len(nt.nodes)
wt = sc.world.node_tree
wout = next(n for n in wt.nodes if n.bl_idname == "ShaderNodeOutputWorld")
vol0 = wout.inputs["Volume"].is_linked
# a user volume node in the World: kept
uv = wt.nodes.new("ShaderNodeVolumePrincipled"); uv.name = "My Fog"
w2 = apply.apply_candidate(sc, vol_ob, sun_ob, Params(L_in=1.0, kappa_a=(0.1, 0.2, 0.3)), 4,
                           np.full((6, 8, 3), 0.3, np.float32))
p2 = apply.read_applied(vol_ob, sun_ob, sc)
W = {n.get("cloud_inverse"): n for n in wt.nodes if n.get("cloud_inverse")}
import mathutils
from cloud_inverse.blender import haze_box
hz = haze_box.find(sc)
hnt = hz.data.materials[0].node_tree if hz is not None else None
hout = next((n for n in hnt.nodes if n.bl_idname == "ShaderNodeOutputMaterial"), None) if hnt else None
cam = hout.inputs["Volume"].links[0].from_node if hout is not None and hout.inputs["Volume"].is_linked else None
lo, hi = (np.min([list(v.co) for v in hz.data.vertices], 0), np.max([list(v.co) for v in hz.data.vertices], 0)) if hz else (None, None)
atmo = {"linked": cam is not None and cam.get("cloud_inverse") == "Atmosphere Camera Only",
        "world_volume_free": not wout.inputs["Volume"].is_linked,
        "box_camera_only": hz is not None and hz.visible_camera and not (hz.visible_diffuse or hz.visible_shadow
                                                                       or hz.visible_volume_scatter),
        "box_holds_cloud": hz is not None and bool(np.all(lo <= np.min([list(vol_ob.matrix_world @ mathutils.Vector(c)) for c in vol_ob.bound_box], 0)))
                           and bool(np.all(hi >= np.max([list(vol_ob.matrix_world @ mathutils.Vector(c)) for c in vol_ob.bound_box], 0))),
        "box_kappa_driven": sorted(d.data_path for d in hnt.animation_data.drivers) if hnt is not None and hnt.animation_data else [],
        "fac": cam.inputs["Fac"].links[0].from_socket.name if cam else None,
        "slot1_empty": cam is not None and not cam.inputs[1].is_linked,
        "kappa": [W["Kappa"].inputs[i].default_value for i in "XYZ"],
        "absorb_from": W["Atmosphere Absorption"].inputs["Color"].links[0].from_node.get("cloud_inverse"),
        "absorb_density": W["Atmosphere Absorption"].inputs["Density"].default_value,
        "emit_sky": W["Atmosphere Emission Color"].inputs[0].links[0].from_node.get("cloud_inverse"),
        "emit_kappa": W["Atmosphere Emission Color"].inputs[1].links[0].from_node.get("cloud_inverse"),
        "one": list(W["Atmosphere Absorption Color"].inputs[0].default_value)}
n_world = len(wt.nodes)
apply.apply_candidate(sc, vol_ob, sun_ob, Params(L_in=1.0, kappa_a=(0.1, 0.2, 0.3)), 4, None)
atmo["no_sky_pure_absorption"] = not W["Atmosphere Emission Color"].inputs[0].is_linked
atmo["same_world_nodes"] = len(wt.nodes) == n_world
apply.apply_candidate(sc, vol_ob, sun_ob, p, 8, np.full((6, 8, 3), 0.3, np.float32))
atmo["unlinked_at_zero"] = not wout.inputs["Volume"].is_linked and haze_box.find(sc) is None \
    and "CI Haze" not in bpy.data.materials and "CI Haze" not in bpy.data.meshes
atmo["user_fog_kept"] = "My Fog" in wt.nodes
pv = next(n for n in nt.nodes if n.get("cloud_inverse") == "Principled Volume")
inp = {s.identifier: s for s in pv.inputs}
out_node = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
es = inp["Emission Strength"].links[0].from_node
chain = [es.operation, [l.from_node.bl_idname for s in es.inputs for l in s.links]]
amb = next(n for n in nt.nodes if n.get("cloud_inverse") == "Ambient")
wt = sc.world.node_tree
bg = next(n for n in wt.nodes if n.get("cloud_inverse") == "Background")
mix = bg.inputs["Color"].links[0].from_node
fac = [s for s in mix.inputs if s.identifier == "Factor_Float"][0]
# the Emission Color is driven by the sun's Color (c_in's one source): 3 drivers after
# 4 Applies (reused, not stacked), and a hand-recoloured sun recolours the emission
es = inp["Emission Color"]
ep = es.path_from_id("default_value")
def drivers():
    return [(f.array_index, f.driver.type, [(v.name, v.type, v.targets[0].id_type, v.targets[0].id.name,
             v.targets[0].data_path) for v in f.driver.variables], len(f.keyframe_points), len(f.modifiers))
            for f in nt.animation_data.drivers if f.data_path == ep]
drv = {"after_4_applies": drivers()}
sun_ob.data.color = (0.9, 0.5, 0.2)
bpy.context.view_layer.update()
drv["follows_sun"] = list(es.default_value)[:3]
drv["read_back_c_in"] = list(apply.read_applied(vol_ob, sun_ob, sc)["c_in"])
# a user's own driver on blue: kept, with a warning; red and green stay ours
nt.animation_data.drivers.remove(next(f for f in nt.animation_data.drivers if f.data_path == ep and f.array_index == 2))
uf = es.driver_add("default_value", 2); uf.driver.type = "SCRIPTED"; uf.driver.expression = "0.125"
drv["user_warn"] = apply.apply_candidate(sc, vol_ob, sun_ob, p, 8, np.full((6, 8, 3), 0.3, np.float32))
drv["with_user"] = drivers()
drv["user_expr"] = next(f.driver.expression for f in nt.animation_data.drivers if f.data_path == ep and f.array_index == 2)
emit({
    "drv": drv,
    "bad": bad, "untouched": untouched,
    "density": inp["Density"].default_value, "color": list(inp["Color"].default_value),
    "absorption": list(inp["Absorption Color"].default_value), "anisotropy": inp["Anisotropy"].default_value,
    "emission_color": list(inp["Emission Color"].default_value), "density_attr": inp["Density Attribute"].default_value,
    "chain": chain, "ambient": amb.inputs[1].default_value,
    "attr": [n.attribute_name for n in nt.nodes if n.bl_idname == "ShaderNodeAttribute"],
    "volume_linked": out_node.inputs["Volume"].links[0].from_node == pv,
    "surface_links": len(out_node.inputs["Surface"].links),
    "user_value_kept": "My Value" in nt.nodes and nt.nodes["My Value"].outputs[0].default_value == 7.0,
    "same_nodes_on_reapply": len(nt.nodes) == n_nodes,
    "sun": [sun_ob.data.energy, list(sun_ob.data.color), sun_ob.data.angle],
    "world_is_camera_only": fac.links[0].from_socket.name == "Is Camera Ray",
    "world_output": wt.nodes[[n.bl_idname for n in wt.nodes].index("ShaderNodeOutputWorld")].inputs["Surface"].links[0].from_node == bg,
    "bounces": [sc.cycles.volume_bounces, sc.cycles.max_bounces], "engine": sc.render.engine,
    "clamp": [sc.cycles.sample_clamp_direct, sc.cycles.sample_clamp_indirect],
    "film_exposure": sc.cycles.film_exposure,
    "view": [sc.view_settings.view_transform, sc.view_settings.look, sc.view_settings.exposure, sc.view_settings.gamma],
    "warnings": [w, w2], "reapplied": p2, "vol0": vol0, "atmo": atmo,
})
"""


@pytest.mark.blender
def test_principled_volume_mapping():
    r = run_bpy(MAPPING)
    assert r["bad"] and "Volume object" in r["bad"] and r["untouched"], "a bad target must write nothing"
    assert r["density"] == pytest.approx(2.5)
    assert r["color"][:3] == pytest.approx([0.9] * 3)
    assert r["absorption"][:3] == [0.0, 0.0, 0.0]
    assert r["anisotropy"] == pytest.approx(0.35)
    assert r["emission_color"][:3] == pytest.approx([1.0, 0.8, 0.6])
    assert r["density_attr"] == "density" and r["attr"] == ["density"]
    # Emission Strength = (L_amb × density attribute) × Is Camera Ray
    assert r["chain"][0] == "MULTIPLY" and sorted(r["chain"][1]) == ["ShaderNodeLightPath", "ShaderNodeMath"]
    assert r["ambient"] == pytest.approx(0.2)
    assert r["volume_linked"] and r["surface_links"] == 0
    assert r["user_value_kept"] and r["same_nodes_on_reapply"]
    assert r["sun"][0] == pytest.approx(4.5) and r["sun"][1] == pytest.approx([1.0, 0.8, 0.6]) and r["sun"][2] == 0.0
    assert r["world_is_camera_only"] and r["world_output"]
    assert r["bounces"][0] == 7 and r["bounces"][1] >= 7 and r["engine"] == "CYCLES"
    assert r["clamp"] == [0.0, 0.0], "Cycles' sample clamping darkens what the model predicts"
    assert r["film_exposure"] == 1.0, "Film > Exposure scales the render the model predicts"
    assert r["view"] == ["Standard", "None", 0.0, 1.0]
    assert r["warnings"][0] == [] and "haze volume" in r["warnings"][1][0]
    assert r["reapplied"]["L_in"] == pytest.approx(1.0) and r["reapplied"]["sigma_t"] == pytest.approx(1.0)
    # κ_a: no haze volume for κ_a = 0; a camera-ray-only one otherwise, absorption 1 − κ
    # and emission κ·sky from one κ node; unlinked again by a κ_a = 0 Apply
    a = r["atmo"]
    assert not r["vol0"] and a["unlinked_at_zero"] and a["user_fog_kept"]
    assert a["linked"] and a["fac"] == "Is Camera Ray" and a["slot1_empty"]
    # it renders in a box around camera and cloud, camera rays only, κ driven by the World's
    assert a["world_volume_free"] and a["box_camera_only"] and a["box_holds_cloud"]
    assert a["box_kappa_driven"] == [f'nodes["CI Kappa"].inputs[{i}].default_value' for i in range(3)]
    assert a["kappa"] == pytest.approx([0.1, 0.2, 0.3]) and r["reapplied"]["kappa_a"] == pytest.approx([0.1, 0.2, 0.3])
    assert a["absorb_from"] == "Atmosphere Absorption Color" and a["one"] == [1.0, 1.0, 1.0]
    assert a["absorb_density"] == 1.0
    assert a["emit_sky"] == "Sky" and a["emit_kappa"] == "Kappa"
    assert a["no_sky_pure_absorption"] and a["same_world_nodes"]
    # Emission Color = the sun's Color through 3 plain-copy drivers (AVERAGE of one
    # SINGLE_PROP variable, no keys or modifiers to map the value), reused on re-apply
    d = r["drv"]
    want = [(i, "AVERAGE", [["cloud_inverse_sun", "SINGLE_PROP", "LIGHT", "Sun", f"color[{i}]"]], 0, 0) for i in range(3)]
    assert [tuple(x) for x in d["after_4_applies"]] == want, d
    assert d["follows_sun"] == pytest.approx([0.9, 0.5, 0.2], abs=1e-6)
    assert d["read_back_c_in"] == pytest.approx([0.9, 0.5, 0.2], abs=1e-6)
    # a user's driver on a channel is left alone, and Apply says so
    assert d["user_expr"] == "0.125" and [tuple(x) for x in d["with_user"]][:2] == want[:2], d
    assert len(d["with_user"]) == 3 and any("your own driver on B" in w for w in d["user_warn"]), d


RENDER_VS_MODEL = """
import cv2
from cloud_inverse.core.io import procedural
from cloud_inverse.core import precompute as pc
from cloud_inverse.core.model import compose as model, objective
from cloud_inverse.core.params import Params
from cloud_inverse.blender import scene_io, apply, render, haze_box
W, H, SPP, K = {W}, {H}, {spp}, {k_max}
sc_core = procedural.default_scene(shape=(48, 30, 48), width=W, height=H, seed=0)
# σ_t and g on grid nodes (uniform σ grid here): the comparison is about the Blender
# mapping, not interpolation. ms_scale=1: any MS filter (box or ratio, window ≥ 3)
# measurably moves light between structures Cycles keeps apart (below)
cfg = pc.PrecomputeConfig(n_sigma=3, sigma_max=3.0, sigma_spacing=1.0, n_g=3, g_range=(0.0, {g_top}),
                          n_m=min(K, 4), k_max=K if K > 4 else None, spp={pspp}, ms_scale={ms},
                          seed=1, tail_beta={tail_beta})
pre = pc.precompute(sc_core, cfg, backend="auto")
yy, xx = np.mgrid[0:H, 0:W]
sky = np.stack([0.15 + 0.1 * xx / W, 0.25 + 0.05 * yy / H, 0.6 + 0 * xx], -1).astype(np.float32)
p = Params(L_in={L_in}, g={g}, sigma_t=1.5, beta={beta}, L_amb=0.05, c_in=(1.0, 0.9, 0.8), kappa_a={kappa})
pred = model.compose_image(pre, p, sky)
# the same with the tail's chord between albedo nodes (the linear weight the model took
# before model.tail_weights): what a render between nodes tells apart
_tw = model.tail_weights
model.tail_weights = lambda pre, g, s, b: model._grid_weights_irregular(pre.tail_beta, b)
pred_chord = model.compose_image(pre, p, sky)
model.tail_weights = _tw
obs = scene_io.build_scene(sc_core, TMP, density=None)
apply.apply_candidate(bpy.context.scene, obs["volume"], obs["sun"], p, pre.k_max, sky)
img, wall = render.render(samples=SPP, filter_size=0.01, seed=3)
cyc = img[..., :3]
m = pre.mask()
def stats(a, b):
    h1 = objective.histograms(np.moveaxis(a[m], -1, 0), 64)
    h2 = objective.histograms(np.moveaxis(b[m], -1, 0), 64)
    rmse = np.sqrt(np.mean((a[m] - b[m]) ** 2)) / np.sqrt(np.mean(b[m] ** 2))
    return objective.objective(h1, h2), float(rmse)
O_raw, rmse_raw = stats(cyc, pred)
# a 3×3 box blur of BOTH images takes out most Monte Carlo noise (Cycles' and the
# precompute's); a wrong mapping (a missing order, a factor, a colour) survives it
O_blur, rmse_blur = stats(cv2.blur(cyc, (3, 3)), cv2.blur(pred, (3, 3)))
# clear sky 3 px away from the silhouette (the pixel filter): L_sky, κ_a or not
far = cv2.erode((~m).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
att = np.exp(-np.asarray(p.kappa_a)[None] * pre.t_c[:, None])
emit({{"O_raw": O_raw, "rmse_raw": rmse_raw, "O_blur": O_blur, "rmse_blur": rmse_blur,
      "ratio": float(cyc[m].mean() / pred[m].mean()), "pixels": int(m.sum()), "render_s": wall,
      "ratio_chord": float(cyc[m].mean() / pred_chord[m].mean()),
      "ratio_rgb": (cyc[m].mean(0) / pred[m].mean(0)).tolist(),
      "sky_err": float(np.abs(cyc[far] - sky[far]).max()), "atten": [float(att.min()), float(att.max())],
      "world_volume": next(n for n in bpy.context.scene.world.node_tree.nodes
                           if n.bl_idname == "ShaderNodeOutputWorld").inputs["Volume"].is_linked,
      "haze_box": haze_box.find(bpy.context.scene) is not None,
      "bounces": bpy.context.scene.cycles.volume_bounces, "k_max": pre.k_max}})
"""

#: The test size: 96×72 (1380 cloud pixels), Cycles 128 spp, orders 1..4, model 1024 spp.
#: O here is set by Monte Carlo noise and by the finite pixel count, not by the mapping:
#: Cycles 128 spp against converged Cycles gives O_blur up to ~0.094. The limits leave
#: ~15 % over the worst measured seed, and fail a dropped order, a wrong c_in or L_in +2 %.
SMALL_CASE = dict(W=96, H=72, spp=128, k_max=4, pspp=1024, ms=1, kappa=(0.0, 0.0, 0.0), L_in=4.0, g=0.4,
                  g_top=0.8, beta=0.9, tail_beta=(0.0, 0.5, 0.9, 1.0))
SMALL_O_LIMIT = 0.11


@pytest.mark.blender
@needs_openvdb
def test_cycles_reproduces_model():
    r = run_bpy(RENDER_VS_MODEL.format(**SMALL_CASE))
    print(r)
    assert r["bounces"] == r["k_max"] - 1
    assert not r["world_volume"] and not r["haze_box"], "κ_a = 0 must leave no haze volume (it slows Cycles down)"
    assert r["sky_err"] <= 1e-4, r
    assert 0.985 <= r["ratio"] <= 1.015, r
    assert r["rmse_blur"] <= 0.025, r
    assert r["O_blur"] <= SMALL_O_LIMIT, r



#: Orders 5..32 summed at albedo nodes 0.8 and 1.0 only, the cloud's β 0.9 half-way:
#: Cycles (31 volume bounces) against the model's tail read between the nodes
#: (model.tail_weights) and against the chord between them (the linear weight before).
TAIL_CASE = dict(SMALL_CASE, k_max=32, beta=0.9, tail_beta=(0.0, 0.5, 0.8, 1.0))


@pytest.mark.blender
@needs_openvdb
def test_cycles_reproduces_the_tail_between_albedo_nodes():
    r = run_bpy(RENDER_VS_MODEL.format(**TAIL_CASE))
    print(r)
    assert r["bounces"] == 31
    assert r["ratio_chord"] <= 0.98, r      # the case tells the two apart (measured 0.951)
    assert 0.99 <= r["ratio"] <= 1.01, r    # measured 1.0009
    assert r["O_blur"] <= SMALL_O_LIMIT, r


@pytest.mark.blender
@needs_openvdb
def test_cycles_reproduces_model_at_high_g():
    """A water cloud's g (0.9, a node) under a bright sun: the multiple-scattering samples
    Cycles draws are bright (the phase function's peak), and Cycles' default Clamp
    Indirect (10) cut them (a front-lit cloud at g 0.9 rendered 20 % dark); Apply
    turns the clamp off."""
    r = run_bpy(RENDER_VS_MODEL.format(**dict(SMALL_CASE, L_in=8.0, g=0.9, g_top=0.9)))
    print(r)
    assert 0.985 <= r["ratio"] <= 1.015, r
    assert r["rmse_blur"] <= 0.07, r           # measured 0.046: both images noisier at high g

ATMOSPHERE = """
SPP = 16
from cloud_inverse.blender import render, world
sc = bpy.context.scene
cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam")); sc.collection.objects.link(cam); sc.camera = cam
cam.data.type = "ORTHO"; cam.data.ortho_scale = 4.0; cam.data.clip_start = 1e-3; cam.data.clip_end = 100.0
# an emissive quad 20 BU in front of the camera (which looks down −Z), over the left half
me = bpy.data.meshes.new("Q"); me.from_pydata([(-3, -3, -20), (0, -3, -20), (0, 3, -20), (-3, 3, -20)], [], [(0, 1, 2, 3)])
q = bpy.data.objects.new("Q", me); sc.collection.objects.link(q)
m = bpy.data.materials.new("E")
if bpy.app.version < (5, 0, 0):
    m.use_nodes = True
nt = m.node_tree
for n in list(nt.nodes):
    if n.bl_idname != "ShaderNodeOutputMaterial": nt.nodes.remove(n)
e = nt.nodes.new("ShaderNodeEmission"); e.inputs["Color"].default_value = (0.9, 0.5, 0.2, 1); e.inputs["Strength"].default_value = 1.0
nt.links.new(e.outputs[0], next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial").inputs["Surface"])
me.materials.append(m)
W, H = 32, 24
yy, xx = np.mgrid[0:H, 0:W]
sky = np.stack([0.1 + 0.3 * xx / W, 0.2 + 0.2 * yy / H, 0.6 + 0 * xx], -1).astype(np.float32)
kappa = (0.015, 0.025, 0.035)
world.write_world(sc, world.sky_image(sky), kappa)
sc.render.resolution_x, sc.render.resolution_y = W, H
img, wall = render.render(samples=SPP, filter_size=0.01, seed=1)
a = np.exp(-np.asarray(kappa) * (20.0 - 1e-3))
want_q = np.array([0.9, 0.5, 0.2]) * a + (1 - a) * sky
got = img[..., :3]
left, right = slice(2, W // 2 - 2), slice(W // 2 + 2, W - 2)
emit({"quad_err": float(np.abs(got[2:-2, left] - want_q[2:-2, left]).max()),
      "quad_rel_mean": (got[2:-2, left].mean((0, 1)) / want_q[2:-2, left].mean((0, 1))).tolist(),
      "sky_err": float(np.abs(got[2:-2, right] - sky[2:-2, right]).max()), "render_s": wall,
      "a": a.tolist(), "version": list(bpy.app.version)})
"""


@pytest.mark.blender
def test_haze_volume_is_eq3():
    """The κ_a volume alone (the haze box around camera and quad), no cloud, no OpenVDB
    (so 4.2 runs it too): an emissive quad 20 BU in front of an orthographic camera must render E e^{-κ t} + (1 − e^{-κ t}) L_sky
    and the open sky L_sky. At 16 spp Cycles 5.3 (null scattering: noisy, unbiased) is
    within 0.2 % per channel in mean, 4.2 (ray marching, analytic per step) within 1e-4;
    the sky within the texture filtering's 2.5e-4."""
    r = run_bpy(ATMOSPHERE)
    print(r)
    assert r["a"][2] < 0.55 < 0.7 < r["a"][0], r
    assert r["quad_rel_mean"] == pytest.approx([1.0, 1.0, 1.0], abs=0.01), r
    assert r["sky_err"] <= 1e-3, r


#: κ_a rendered (eq. 3) by the camera-ray haze box Apply writes. κ_a = (0.015, 0.025,
#: 0.035) /BU gives e^{-κ t_c} 0.45-0.79 on the cloud (t_c 16-23 BU). The volume also
#: acts inside the cloud on the camera ray, where the model (eq. 3) stops at the cloud
#: front, so Cycles is ~1 % brighter (blue, the largest κ, ~2 %): the wiring, not noise.
#: Bounds: mean ratio within [0.99, 1.03] (κ_a itself moves it by 21 %, so a κ off by ~15 %
#: or a missing term fails), channel spread ≤ 0.035, blurred RMSE ≤ 4.5 % (noise at 32 spp
#: is most of the measured 3.5 %). No O bound: at 32 spp it is noise. 80×60 at 32 spp
#: because a κ_a > 0 render is slower (a textured volume is heterogeneous).
KAPPA_CASE = dict(SMALL_CASE, W=80, H=60, spp=32, kappa=(0.015, 0.025, 0.035))


@pytest.mark.blender
@needs_openvdb
def test_cycles_renders_kappa_a():
    r = run_bpy(RENDER_VS_MODEL.format(**KAPPA_CASE))
    print(r)
    assert r["haze_box"] and not r["world_volume"]
    assert 0.45 <= r["atten"][0] and r["atten"][1] <= 0.8, r   # κ_a matters on this cloud
    assert r["sky_err"] <= 1e-4, r                              # clear sky stays L_sky
    assert 0.99 <= r["ratio"] <= 1.03, r
    assert max(r["ratio_rgb"]) - min(r["ratio_rgb"]) <= 0.035, r
    assert r["rmse_blur"] <= 0.045, r


#: The target at a larger size: 8590 cloud pixels, orders 1..8, Cycles 256 spp, model
#: 2048 spp, ms_scale 1 (at about Cycles' own noise floor at 256 spp).
@pytest.mark.blender
@needs_openvdb
@pytest.mark.skipif(not os.environ.get("CLOUD_INVERSE_FULL_CHECK"),
                    reason="several minutes on 2 cores: set CLOUD_INVERSE_FULL_CHECK=1")
def test_cycles_reproduces_model_full():
    r = run_bpy(RENDER_VS_MODEL.format(**dict(SMALL_CASE, W=240, H=180, spp=256, k_max=8, pspp=2048)), timeout=3000)
    print(r)
    assert r["rmse_raw"] <= 0.05, r
    assert r["O_blur"] <= 0.05, r


USER_WORLD_VOLUME = """
from cloud_inverse.blender import apply, haze_box, world
from cloud_inverse.core.params import Params

def setup():   # in a function: no Python references to data across the undo steps
    sc = bpy.context.scene
    vol_ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol_ob)
    sun_ob = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun_ob)
    sc.world = bpy.data.worlds.new("UserWorld")
    if bpy.app.version < (5, 0, 0):
        sc.world.use_nodes = True
    wt = sc.world.node_tree
    wout = next(n for n in wt.nodes if n.bl_idname == "ShaderNodeOutputWorld")
    fog = wt.nodes.new("ShaderNodeVolumePrincipled"); fog.name = "My Fog"
    wt.links.new(fog.outputs["Volume"], wout.inputs["Volume"])
    # candidates as Estimate leaves them (κ > 0, κ = 0), so the real Apply operator runs
    s = sc.cloud_inverse
    for i, k in enumerate([(0.1, 0.2, 0.3), (0.0, 0.0, 0.0)]):
        c = s.candidates.add(); c.set_params(Params(L_in=2.0, kappa_a=k)); c.rank = i + 1; c.k_max = 4

def reapply():  # straight through apply.apply_candidate, as `estimate --apply` does
    sc = bpy.context.scene
    return apply.apply_candidate(sc, sc.objects["Cloud"], sc.objects["Sun"], Params(L_in=2.0, kappa_a=(0.1, 0.2, 0.3)), 4)

setup()
def state():
    wt = bpy.context.scene.world.node_tree
    out = next(n for n in wt.nodes if n.bl_idname == "ShaderNodeOutputWorld")
    links = out.inputs["Volume"].links
    rec = bpy.context.scene.world.get(world.USER_VOLUME)
    return {"from": links[0].from_node.name if links else None, "fog_kept": "My Fog" in wt.nodes,
            "record": rec.get("node") if rec is not None else None,
            "box": haze_box.find(bpy.context.scene) is not None}

def apply_op(i):   # ('EXEC_DEFAULT', True): one undo step, as the panel's button pushes it
    return sorted(bpy.ops.cloud_inverse.apply_candidate("EXEC_DEFAULT", True, index=i))

res = {"start": state()}
bpy.ops.ed.undo_push(message="open")       # background mode starts with undo off
res["apply_kappa"] = [apply_op(0), state()]
res["warnings"] = reapply()
res["reapply_kappa"] = state()            # a second κ > 0 Apply keeps the record
res["undo"] = [sorted(bpy.ops.ed.undo()), state()]
res["redo"] = [sorted(bpy.ops.ed.redo()), state()]
res["apply_zero"] = [apply_op(1), state()]
res["undo_zero"] = [sorted(bpy.ops.ed.undo()), state()]
res["redo_zero"] = [sorted(bpy.ops.ed.redo()), state()]
# the user relinks a volume of their own while ours is linked: κ = 0 leaves theirs
apply_op(0)
wt = bpy.context.scene.world.node_tree
wout = next(n for n in wt.nodes if n.bl_idname == "ShaderNodeOutputWorld")
haze = wt.nodes.new("ShaderNodeVolumeScatter"); haze.name = "My Haze"
wt.links.new(haze.outputs["Volume"], wout.inputs["Volume"])
apply_op(1)
res["user_relinked"] = state()
# the user deletes their node while ours is linked: κ = 0 links nothing, forgets it
apply_op(0)
wt = bpy.context.scene.world.node_tree
wt.nodes.remove(wt.nodes["My Haze"])
apply_op(1)
res["user_deleted"] = state()
emit(res)
"""


@pytest.mark.blender
def test_user_world_volume_is_restored():
    """A user's own World Volume link: our κ_a > 0 Apply unlinks it (their node stays) and
    renders κ_a in the haze box; a κ_a = 0 Apply links theirs again and removes the box;
    undo/redo of each Apply (one step) swap the two."""
    r = run_bpy(USER_WORLD_VOLUME)
    print(r)
    ours = {"from": None, "fog_kept": True, "record": "My Fog", "box": True}
    assert r["start"] == {"from": "My Fog", "fog_kept": True, "record": None, "box": False}
    assert r["apply_kappa"] == [["FINISHED"], ours], r
    assert any("'My Fog' is unlinked" in w for w in r["warnings"]), r["warnings"]
    assert r["reapply_kappa"] == ours, r
    # undo: the step before the operator's Apply (the direct apply_candidate call above
    # pushed no step of its own, so it is folded into it); redo gives ours back
    assert r["undo"] == [["FINISHED"], r["start"]], r
    assert r["redo"] == [["FINISHED"], r["apply_kappa"][1]], r
    assert r["apply_zero"] == [["FINISHED"], r["start"]], r
    assert r["undo_zero"] == [["FINISHED"], r["apply_kappa"][1]], r
    assert r["redo_zero"] == [["FINISHED"], r["apply_zero"][1]], r
    # a volume the user links while our box renders is theirs to keep
    assert r["user_relinked"] == {"from": "My Haze", "fog_kept": True, "record": None, "box": False}, r
    assert r["user_deleted"] == {"from": None, "fog_kept": True, "record": None, "box": False}, r


INVISIBLE_HAZE = """
from cloud_inverse.blender import apply, world
from cloud_inverse.core.params import Params
sc = bpy.context.scene
vol_ob = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol_ob)
sun_ob = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun_ob)
p = Params(L_in=2.0, kappa_a=(0.0, 0.0005, 0.0))
from cloud_inverse.blender import haze_box
def linked():   # κ_a renders: in the haze box
    return haze_box.find(sc) is not None
res = {}
w = apply.apply_candidate(sc, vol_ob, sun_ob, p, 4, None, haze=0.5 / 255)
res["invisible"] = [linked(), apply.read_applied(vol_ob, sun_ob, sc)["kappa_a"], w]
w = apply.apply_candidate(sc, vol_ob, sun_ob, p, 4, None, haze=1.5 / 255)
res["visible"] = [linked(), apply.read_applied(vol_ob, sun_ob, sc)["kappa_a"], w]
w = apply.apply_candidate(sc, vol_ob, sun_ob, p, 4, None)
res["unknown"] = [linked(), apply.read_applied(vol_ob, sun_ob, sc)["kappa_a"], w]
emit(res)
"""


@pytest.mark.blender
def test_invisible_kappa_is_not_written():
    """A κ_a whose effect on the candidate's model image is under one 8-bit display level
    is written as 0 (no haze volume: Cycles as fast as without), and Apply says so with
    the figure; a visible one, or one with no model to judge it by, is written."""
    r = run_bpy(INVISIBLE_HAZE)
    print(r)
    on, k, w = r["invisible"]
    assert not on and k == [0.0, 0.0, 0.0], r
    assert any("not written" in x and "0.50/255" in x for x in w), w
    for case in ("visible", "unknown"):
        on, k, w = r[case]
        assert on and k == pytest.approx([0.0, 0.0005, 0.0]), r
        assert not any("not written" in x for x in w), w
