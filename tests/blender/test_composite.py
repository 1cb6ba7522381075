"""Composite into Photo (paper Fig. 14), in Blender's own compositor: a render through it
is the photograph with its clouds removed and the synthetic cloud in front of its sky,
behind its ground; disable gives the scene back as it was; the panel's Apply honours the
checkbox in one undo step. Real bpy (5.x and 4.2: run the file under both venvs).

The cloud is a Volume object whose density a geometry-nodes Volume Cube makes (no .vdb:
the bpy 4.2 wheel has no OpenVDB), so the whole file runs on 4.2 as well.
"""
from __future__ import annotations

import pytest

from blender_subprocess import run_bpy

SCENE = """
import math
sys.path.insert(0, os.path.join({repo!r}, "tests", "support"))
from composite_photo import ground_photo
from cloud_inverse.blender import apply, composite, render
from cloud_inverse.core.colour import linear_to_srgb8
from cloud_inverse.core.params import Params
from cloud_inverse.core.photo import RegionSpec, analyze_photo
from cloud_inverse.core.photo import plate as core_plate

W, H = {W}, {H}
sc = bpy.context.scene
sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam")); sc.collection.objects.link(cam); sc.camera = cam
cam.location = (0.0, -8.0, 0.0); cam.rotation_euler = (math.pi / 2, 0.0, 0.0)   # looks along +Y
sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN")); sc.collection.objects.link(sun)
sun.rotation_euler = (0.7, 0.3, 0.4)
vol = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud")); sc.collection.objects.link(vol)
gn = bpy.data.node_groups.new("Cloud GN", "GeometryNodeTree")
gn.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
go = gn.nodes.new("NodeGroupOutput")
vc = gn.nodes.new("GeometryNodeVolumeCube")
vc.inputs["Min"].default_value = (-1.0, -1.0, -1.0); vc.inputs["Max"].default_value = (1.0, 1.0, 1.0)
for a in "XYZ":
    vc.inputs["Resolution " + a].default_value = 24
pos = gn.nodes.new("GeometryNodeInputPosition")
ln = gn.nodes.new("ShaderNodeVectorMath"); ln.operation = "LENGTH"
mr = gn.nodes.new("ShaderNodeMapRange")      # density 1 at the centre, 0 from radius 0.95 on
mr.inputs["From Max"].default_value = 0.95; mr.inputs["To Min"].default_value = 1.0
mr.inputs["To Max"].default_value = 0.0
gn.links.new(pos.outputs["Position"], ln.inputs[0])
gn.links.new(ln.outputs["Value"], mr.inputs["Value"])
gn.links.new(mr.outputs["Result"], vc.inputs["Density"])
gn.links.new(vc.outputs["Volume"], go.inputs[0])
vol.modifiers.new("Cloud", "NODES").node_group = gn
vol.location = (0.8, 0.0, -0.9)   # over the sky, the tower and the ground strip
P = Params(L_in=3.0, g=0.5, sigma_t=4.0, beta=0.95, L_amb=0.1, kappa_a=(0.0, 0.0, 0.0), c_in=(1.0, 0.95, 0.9))
photo, sky_region = ground_photo({PH}, {PW})
an = analyze_photo(photo, region=RegionSpec(mask=sky_region))
apply.apply_candidate(sc, vol, sun, P, 4, an.sky_for_frame(H, W))
"""

RENDER = SCENE + """
user_ft, user_comp = sc.render.film_transparent, sc.render.use_compositing
w1 = composite.enable(sc, an)
n1 = sorted(composite.compositor_nodes(sc))
composite.enable(sc, an)                                  # idempotent
n2 = sorted(composite.compositor_nodes(sc))
nt = (sc.compositing_node_group if bpy.app.version >= (5, 0, 0) else sc.node_tree)
n_tree = len(nt.nodes)
RES = ({RW}, {RH})                                         # the render; the plate is stored for (W, H)
cloud, _ = render.render(sc, samples=8, seed=1, resolution=RES, compositor=False)   # the cloud alone: its alpha
comp, wall = render.render(sc, samples=8, seed=1, resolution=RES, compositor=True)
got = linear_to_srgb8(comp[..., :3]).astype(int)
import cv2
size = core_plate.plate_size(an, (W, H))
plate, matte, rep = (core_plate.clean_plate(an, size), core_plate.ground_matte(an, size),
                     core_plate.replaced(an, size))
if size == photo.shape[:2]:
    want_photo = photo.astype(int)          # the photograph itself
else:                                       # the plate is the photo outside `rep` (tests/core/test_plate.py)
    want_photo = linear_to_srgb8(plate).astype(int)
if size != (RES[1], RES[0]):                # the compositor's bilinear Scale
    up = lambda a: cv2.resize(a, RES, interpolation=cv2.INTER_LINEAR)
    want_photo = linear_to_srgb8(up(plate)).astype(int)
    rep, matte, plate = up(rep.astype(np.float32)) > 0, up(matte), up(plate)
plate8 = linear_to_srgb8(plate).astype(int)
alpha = cloud[..., 3]
# "no cloud": alpha 0 here and in the 8-neighbourhood (the pixel filter's reach)
clear = cv2.erode((alpha <= 1e-6).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
ground = matte >= 0.999
sky = matte <= 0.001
changed = np.abs(got - plate8).max(-1) > 1
res = {{"version": list(bpy.app.version), "render_s": wall, "warnings": w1, "nodes": n1, "same_nodes": n1 == n2,
       "n_tree_same": n_tree == len(nt.nodes),
       "max_diff_clear": int(np.abs(got - want_photo)[clear & ~rep].max()),
       "n_clear": int((clear & ~rep).sum()),
       "mean_diff_clear": float(np.abs(got - want_photo)[clear & ~rep].mean()),
       "max_diff_ground": int(np.abs(got - want_photo)[ground].max()),
       "cloud_on_ground": int((ground & (alpha > 0.05)).sum()),
       "max_diff_filled": int(np.abs(got - plate8)[clear & rep].max()),
       "n_filled": int((clear & rep).sum()),
       "changed_outside_sky": int((changed & ~sky & ~(matte < 0.999)).sum()),
       "changed_in_sky": int((changed & sky).sum()),
       "cloud_in_sky": int((sky & (alpha > 0.05)).sum()),
       "film_transparent": sc.render.film_transparent, "use_compositing": sc.render.use_compositing}}
"""

RENDER_EQUAL = RENDER + """
composite.disable(sc)
res["after_disable"] = {{"film_transparent": sc.render.film_transparent == user_ft,
                        "use_compositing": sc.render.use_compositing == user_comp,
                        "nodes": sorted(composite.compositor_nodes(sc)), "enabled": composite.is_enabled(sc),
                        "images": [n for n in (composite.PLATE_IMAGE, composite.MATTE_IMAGE) if n in bpy.data.images],
                        "groups": [g.name for g in bpy.data.node_groups if g.bl_idname == "CompositorNodeTree"],
                        "use_nodes": bool(sc.use_nodes)}}
res["disable_again"] = composite.disable(sc)
emit(res)
"""


def _check_render(r):
    assert r["same_nodes"] and r["n_tree_same"], r          # enabling twice duplicates nothing
    assert r["n_clear"] > 200 and r["n_filled"] > 10, r
    # outside both clouds and the sky region's complement: the photograph, to 1/255
    assert r["max_diff_clear"] <= 1, r
    # the ground holds the cloud out: the photo there, though the cloud lies behind it
    assert r["cloud_on_ground"] > 10 and r["max_diff_ground"] <= 1, r
    # the photo's own cloud is gone: the filled sky there
    assert r["max_diff_filled"] <= 1, r
    # the synthetic cloud shows in the sky, and changes nothing outside it
    assert r["cloud_in_sky"] > 20 and r["changed_in_sky"] > 20 and r["changed_outside_sky"] == 0, r


@pytest.mark.blender
def test_composite_render_equals_photo_outside_the_cloud():
    """Render size = photo size: the exact photo pixels outside the clouds and on the
    ground, the fill where the photo's cloud was, our cloud in the sky only; disable
    restores the scene."""
    from conftest import REPO
    r = run_bpy(RENDER_EQUAL.format(repo=str(REPO), W=64, H=48, PW=64, PH=48, RW=64, RH=48))
    print(r)
    _check_render(r)
    assert r["film_transparent"] and r["use_compositing"], r
    d = r["after_disable"]
    assert d["film_transparent"] and d["use_compositing"] and d["nodes"] == [] and not d["enabled"], d
    assert d["images"] == [] and d["groups"] == [], d
    assert r["disable_again"] is False


@pytest.mark.blender
def test_composite_resizes():
    """A photo twice the render size is stored area-averaged at the render size (exact
    there, as above); a render at another size (here 1.5×) gets it through the
    compositor's bilinear Scale: in 5.x the same pixels as OpenCV's bilinear resize
    (within 2/255); 4.2's Scale samples about half a pixel off and darkens the outermost
    row and column, so there only the mean is bounded (measured 1.2/255, max 69)."""
    from conftest import REPO
    r = run_bpy(RENDER.format(repo=str(REPO), W=64, H=48, PW=128, PH=96, RW=64, RH=48) + "\nemit(res)\n")
    print(r)
    _check_render(r)
    r = run_bpy(RENDER.format(repo=str(REPO), W=64, H=48, PW=128, PH=96, RW=96, RH=72) + "\nemit(res)\n")
    print(r)
    if r["version"][0] >= 5:
        assert r["max_diff_clear"] <= 2 and r["max_diff_ground"] <= 2 and r["max_diff_filled"] <= 2, r
    else:
        assert r["mean_diff_clear"] <= 3, r
    assert r["cloud_on_ground"] > 10 and r["cloud_in_sky"] > 20 and r["changed_in_sky"] > 20, r


OPERATOR = SCENE + """
from cloud_inverse.blender.ui import session
IS5 = bpy.app.version >= (5, 0, 0)
s = sc.cloud_inverse
c = s.candidates.add(); c.set_params(Params(L_in=7.0, sigma_t=4.0, beta=0.95)); c.rank = 1; c.k_max = 4
# the user's own compositor: a node of theirs between the render and the output
if IS5:
    ng = bpy.data.node_groups.new("My Compositor", "CompositorNodeTree")
    ng.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    rl = ng.nodes.new("CompositorNodeRLayers"); go = ng.nodes.new("NodeGroupOutput")
    sc.compositing_node_group = ng
    out_sock = go.inputs[0]
else:
    sc.use_nodes = True
    ng = sc.node_tree
    rl = next(n for n in ng.nodes if n.bl_idname == "CompositorNodeRLayers")
    out_sock = next(n for n in ng.nodes if n.bl_idname == "CompositorNodeComposite").inputs["Image"]
grade = ng.nodes.new("CompositorNodeInvert"); grade.name = "My Grade"; grade.inputs["Fac"].default_value = 0.0
ng.links.new(rl.outputs["Image"], grade.inputs["Color"]); ng.links.new(grade.outputs["Color"], out_sock)

def tree():
    return bpy.context.scene.compositing_node_group if IS5 else bpy.context.scene.node_tree

def state():
    sc = bpy.context.scene
    nt = tree()
    out = composite._output_5x(nt) if IS5 else composite._output_42(nt)
    over = composite.compositor_nodes(sc).get(composite.OVER)
    fg = None
    if over is not None:
        sock = over.inputs[2] if not IS5 else over.inputs["Foreground"]
        fg = sock.links[0].from_node.name if sock.links else None
    return {{"enabled": composite.is_enabled(sc), "n_nodes": len(composite.compositor_nodes(sc)),
            "out_from": out.links[0].from_node.name if out.links else None, "foreground": fg,
            "film_transparent": sc.render.film_transparent, "grade_kept": "My Grade" in nt.nodes,
            "group": nt.name, "plate": composite.PLATE_IMAGE in bpy.data.images,
            "sun": round(sc.objects["Sun"].data.energy, 3)}}

def apply_op():   # ('EXEC_DEFAULT', True): one undo step, as the panel's button pushes it
    return sorted(bpy.ops.cloud_inverse.apply_candidate("EXEC_DEFAULT", True, index=0))

res = {{"start": state()}}
bpy.ops.ed.undo_push(message="open")       # background mode starts with undo off
bpy.context.scene.cloud_inverse.composite = True
try:                                       # checked, no analysis, nothing packed: refused, nothing written
    res["no_analysis"] = [apply_op(), state()]
except RuntimeError as e:                  # bpy.ops raises an operator's ERROR report
    res["no_analysis"] = [str(e).strip(), state()]
session.for_scene(bpy.context.scene).analysis = an
res["on"] = [apply_op(), state()]
res["again"] = [apply_op(), state()]
res["undo"] = [sorted(bpy.ops.ed.undo()), state()]      # to the first Apply
res["undo2"] = [sorted(bpy.ops.ed.undo()), state()]     # to before it
res["redo"] = [sorted(bpy.ops.ed.redo()), state()]
bpy.context.scene.cloud_inverse.composite = False
res["off"] = [apply_op(), state()]
res["undo_off"] = [sorted(bpy.ops.ed.undo()), state()]
emit(res)
"""


@pytest.mark.blender
def test_apply_operator_honours_the_checkbox_in_one_undo_step():
    """The panel's Apply with Composite into Photo: refused in one line without an
    analysis (nothing written); the user's compositor node stays and its result is the
    foreground; applying twice duplicates nothing; undo/redo swap the whole setup;
    unchecked, Apply takes it out and the user's link comes back."""
    from conftest import REPO
    r = run_bpy(OPERATOR.format(repo=str(REPO), W=64, H=48, PW=64, PH=48))
    print(r)
    start = r["start"]
    assert start["out_from"] == "My Grade" and not start["enabled"] and not start["film_transparent"], r
    msg, after = r["no_analysis"]
    assert "needs the photo analysis" in msg and msg.count("\n") == 0 and after == start, r
    ok, on = r["on"]
    assert ok == ["FINISHED"] and on["enabled"] and on["film_transparent"] and on["plate"], r
    assert on["out_from"] == "CI Composite Ground Holdout" and on["foreground"] == "My Grade", r
    assert on["grade_kept"] and on["group"] == start["group"] and on["sun"] == 7.0, r
    assert r["again"] == r["on"], r
    assert r["undo"] == [["FINISHED"], on] and r["undo2"] == [["FINISHED"], start], r
    assert r["redo"] == [["FINISHED"], on], r
    ok, off = r["off"]
    assert ok == ["FINISHED"] and off == dict(start, sun=7.0), r
    assert r["undo_off"] == [["FINISHED"], on], r


MAKE_BLEND = r"""
import sys, bpy
from cloud_inverse.core.io import procedural
from cloud_inverse.blender import scene_io
bpy.ops.wm.read_factory_settings(use_empty=True)
sc = procedural.default_scene((40, 26, 40), width=64, height=48)
scene_io.build_scene(sc, sys.argv[2])
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""

CHECK_BLEND = r"""
import sys, json, bpy
from cloud_inverse.blender import composite
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
sc = bpy.context.scene
print("CHECK " + json.dumps({"enabled": composite.is_enabled(sc), "nodes": len(composite.compositor_nodes(sc)),
                             "film_transparent": sc.render.film_transparent,
                             "plate": list(bpy.data.images[composite.PLATE_IMAGE].size),
                             "packed": bpy.data.images[composite.PLATE_IMAGE].packed_file is not None}))
"""


def _cli(*args, timeout=900):
    import subprocess
    import sys
    from conftest import REPO
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.mark.blender
def test_estimate_apply_composite_writes_composite_png(tmp_path):
    """``estimate --apply --composite``: composite.png (8-bit sRGB, the render's size) is
    the photo on its ground, to 1/255; applied.blend keeps the compositor set up with the
    plate packed; the photo's square aspect against the 4:3 camera is one warning;
    ``--composite`` without ``--apply`` is a one-line error."""
    import json

    import cv2
    import numpy as np
    from conftest import shared_file
    from cloud_inverse.core.io import vdb
    if not vdb.have_openvdb():
        pytest.skip("OpenVDB's Python module is not available here (the bpy 4.2 wheel ships none)")
    from cloud_inverse.core.colour import linear_to_srgb8
    from cloud_inverse.core.photo import analyze_photo
    from cloud_inverse.core.photo import plate as core_plate
    photo = shared_file("photos/humus_nissibeach2_negx_cumulus.jpg")
    r = _cli("-c", MAKE_BLEND, str(tmp_path / "scene.blend"), str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "out"
    base = ["-m", "cloud_inverse", "estimate", "--blend", str(tmp_path / "scene.blend"), "--photo", str(photo),
            "--out", str(out), "--cache", str(tmp_path / "cache"), "--generations", "3", "--spp", "8",
            "--top-k", "1"]
    r = _cli(*base, "--composite")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--composite needs --apply" in r.stderr, r.stderr
    assert not out.exists()
    r = _cli(*base, "--apply", "--composite", "--composite-samples", "4")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "photo's aspect 2048:2048" in r.stderr and "stretched" in r.stderr, r.stderr
    res = json.loads((out / "result.json").read_text())
    hidden = res["composite"].pop("hidden_share")
    assert res["composite"] == {"image": "composite.png", "width": 64, "height": 48, "samples": 4}, res["composite"]
    assert 0.0 <= hidden <= 1.0 and (hidden <= 0.25 or any("lies over the photograph's ground" in w
                                                           for w in res["applied"]["warnings"])), hidden
    assert res["timings"]["composite_s"] >= res["timings"]["composite_render_s"] > 0
    png = cv2.imread(str(out / "composite.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == (48, 64, 3), png.shape
    got = cv2.cvtColor(png, cv2.COLOR_BGR2RGB).astype(int)
    an = analyze_photo(str(photo))                       # as estimate analyses it (the defaults)
    plate8 = linear_to_srgb8(core_plate.clean_plate(an, (48, 64))).astype(int)
    ground = core_plate.ground_matte(an, (48, 64)) >= 0.999
    assert ground.sum() > 100, ground.sum()
    assert np.abs(got - plate8)[ground].max() <= 1
    r = _cli("-c", CHECK_BLEND, str(out / "applied.blend"))
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("CHECK "))
    chk = json.loads(line[6:])
    hazy = any(k > 0 for k in res["candidates"][0]["params"]["kappa_a"]) \
        and not any("is not written" in w for w in res["applied"]["warnings"])   # as Apply wrote it
    # transparent over the plate; opaque with haze (test_composite_with_chromatic_haze…)
    assert chk["enabled"] and chk["nodes"] >= 6 and chk["film_transparent"] != hazy and chk["packed"], chk
    assert chk["plate"] == [64, 48], chk     # stored for the scene's own 64×48


HAZE_RENDER = SCENE.replace("kappa_a=(0.0, 0.0, 0.0)", "kappa_a=(0.0, 0.15, 0.0)") + """
w = composite.enable(sc, an)
RES = (W, H)
comp, wall = render.render(sc, samples=32, seed=1, resolution=RES, compositor=True, denoise=True)
cloud_a = None
got = linear_to_srgb8(comp[..., :3]).astype(int)
size = core_plate.plate_size(an, (W, H))
plate8 = linear_to_srgb8(core_plate.clean_plate(an, size)).astype(int)
matte = core_plate.ground_matte(an, size)
import cv2
# clear sky far from our cloud (its box projects right of the centre): the columns left of it
yy, xx = np.mgrid[0:H, 0:W]
far = (matte <= 0.001) & (xx < W // 4)
emit({{"film_transparent": sc.render.film_transparent, "warnings": w,
      "sky_mean_diff": (got[far] - plate8[far]).mean(0).tolist(), "n": int(far.sum()),
      "ground_max": int(np.abs(got - plate8)[matte >= 0.999].max())}})
"""


@pytest.mark.blender
def test_composite_with_chromatic_haze_keeps_the_sky_colour():
    """κ_a (0, 0.15, 0) /BU: the render stays opaque (one alpha cannot carry a green-only
    transmittance: Alpha Over tinted a sunset sky green), so the sky away from our cloud
    is the plate's colour, and the ground is still the photograph."""
    from conftest import REPO
    r = run_bpy(HAZE_RENDER.format(repo=str(REPO), W=64, H=48, PW=64, PH=48))
    print(r)
    assert not r["film_transparent"] and any("κ_a > 0" in x for x in r["warnings"]), r
    assert r["n"] > 50 and max(abs(v) for v in r["sky_mean_diff"]) <= 3, r
    assert r["ground_max"] <= 1, r
