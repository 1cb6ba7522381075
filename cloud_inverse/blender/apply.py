"""Write a candidate into the scene so that Cycles renders what the model predicts (SPEC §5).

Mapping (checked against Cycles' ``kernel/svm/closure.h``; see tests/test_apply.py):

* Principled Volume: Density = σ_t (× the grid's ``density`` attribute, Cycles' own
  Density Attribute), Color = (β, β, β), Absorption Color = black (so extinction =
  σ_t ρ and scattering = β σ_t ρ), Anisotropy = g, Emission Color = c_in,
  Emission Strength = L_amb × ρ × (Is Camera Ray). Cycles does not multiply volume
  emission by density, hence the Attribute → Multiply. The camera-ray factor keeps
  the emission out of scattered paths: the model's ambient term (eq. 5, second
  integral) is emission seen directly, never re-scattered.
* Sun lamp: Strength = L_in, Color = c_in, angle 0 (a parallel light).
* World: the sky image behind the clouds, stretched over the frame by Window
  coordinates, shown to camera rays only (the clouds are lit by the sun alone);
  always present, since Cycles renders a heterogeneous volume black without a World.
* Cycles: volume bounces = k_max − 1 (orders 1..k_max), total bounces ≥ that,
  Standard view transform, exposure 0, gamma 1, look None.
* κ_a (eq. 3) is NOT written into the render: t_c (eye → first density) is not
  available to Cycles' compositor (volumes write no depth) and a world volume would
  attenuate inside and behind the cloud too. Apply stores κ_a on the scene
  (``scene["cloud_inverse_kappa_a"]``) and returns a warning when it is not zero.

Nodes the add-on creates are named ``CI <role>`` and carry ``node["cloud_inverse"] =
role``; re-applying updates them in place, and user nodes are never deleted.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core.errors import CloudInverseError
from ..core.params import Params

TAG = "cloud_inverse"
PREFIX = "CI "
IS_5X = bpy.app.version >= (5, 0, 0)


# -- small node helpers ---------------------------------------------------------------

def _tagged(nt, role, idname, location=(0, 0)):
    """The node of ``role`` we created earlier in ``nt``, or a new one (tagged)."""
    for n in nt.nodes:
        if n.get(TAG) == role and n.bl_idname == idname:
            return n
    n = nt.nodes.new(idname)
    n.name = n.label = PREFIX + role
    n[TAG] = role
    n.location = location
    return n


def _link(nt, out_socket, in_socket):
    for l in list(in_socket.links):
        if l.from_socket == out_socket:
            return
        nt.links.remove(l)
    nt.links.new(out_socket, in_socket)


def _input(node, identifier):
    for s in node.inputs:
        if s.identifier == identifier:
            return s
    raise KeyError(f"{node.bl_idname} has no input '{identifier}'")


def _output(node, identifier):
    for s in node.outputs:
        if s.identifier == identifier:
            return s
    raise KeyError(f"{node.bl_idname} has no output '{identifier}'")


def _ensure_node_tree(idblock):
    if not IS_5X and not idblock.use_nodes:
        idblock.use_nodes = True
    if idblock.node_tree is None:  # pragma: no cover - 5.x always has one
        idblock.use_nodes = True
    return idblock.node_tree


def _active_output(nt, idname):
    outs = [n for n in nt.nodes if n.bl_idname == idname]
    for n in outs:
        if getattr(n, "is_active_output", False):
            return n
    if outs:
        return outs[0]
    return _tagged(nt, "Output", idname, (400, 0))


def _mix_rgb(nt, role, location):
    """A colour mix node (ShaderNodeMix in RGBA mode); sockets by identifier."""
    m = _tagged(nt, role, "ShaderNodeMix", location)
    m.data_type = "RGBA"
    m.blend_type = "MIX"
    return m


# -- pieces of the scene -----------------------------------------------------------------

def volume_material(obj):
    """The material Apply writes into: the object's first material, or a new one."""
    if obj.data.materials and obj.data.materials[0] is not None:
        return obj.data.materials[0]
    mat = bpy.data.materials.new(PREFIX + "Cloud")
    mat[TAG] = "material"
    nt = _ensure_node_tree(mat)
    for n in list(nt.nodes):  # 5.x gives a Principled BSDF: ours to drop, nobody uses it
        if n.bl_idname != "ShaderNodeOutputMaterial":
            nt.nodes.remove(n)
    obj.data.materials.append(mat)
    return mat


def write_material(mat, params: Params) -> dict:
    """Principled Volume per the mapping above; returns the nodes written, by role."""
    nt = _ensure_node_tree(mat)
    out = _active_output(nt, "ShaderNodeOutputMaterial")
    pv = _tagged(nt, "Principled Volume", "ShaderNodeVolumePrincipled", (out.location.x - 300, out.location.y - 300))
    attr = _tagged(nt, "Density Attribute", "ShaderNodeAttribute", (pv.location.x - 600, pv.location.y - 300))
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = "density"
    lp = _tagged(nt, "Light Path", "ShaderNodeLightPath", (pv.location.x - 600, pv.location.y - 500))
    mul = _tagged(nt, "Ambient", "ShaderNodeMath", (pv.location.x - 400, pv.location.y - 300))
    mul.operation = "MULTIPLY"
    cam = _tagged(nt, "Ambient Camera Only", "ShaderNodeMath", (pv.location.x - 200, pv.location.y - 350))
    cam.operation = "MULTIPLY"
    _link(nt, _output(attr, "Fac"), mul.inputs[0])
    mul.inputs[1].default_value = float(params.L_amb)
    _link(nt, mul.outputs[0], cam.inputs[0])
    _link(nt, lp.outputs["Is Camera Ray"], cam.inputs[1])
    _link(nt, cam.outputs[0], _input(pv, "Emission Strength"))

    b = float(params.beta)
    c = [float(x) for x in params.c_in]
    _input(pv, "Color").default_value = (b, b, b, 1.0)
    _input(pv, "Density").default_value = float(params.sigma_t)
    _input(pv, "Absorption Color").default_value = (0.0, 0.0, 0.0, 1.0)
    _input(pv, "Anisotropy").default_value = float(params.g)
    _input(pv, "Emission Color").default_value = (*c, 1.0)
    _input(pv, "Blackbody Intensity").default_value = 0.0
    pv.inputs["Density Attribute"].default_value = "density"
    _link(nt, pv.outputs["Volume"], out.inputs["Volume"])
    # Cycles shades a Volume object's bounding box with any Surface shader (an opaque
    # box): unlink it; the user's nodes themselves stay in the tree.
    for l in list(out.inputs["Surface"].links):
        nt.links.remove(l)
    return {"principled": pv, "ambient": mul}


def sky_image_from_array(sky: np.ndarray, name: str = PREFIX + "Sky"):
    """(H, W, 3) linear RGB (row 0 at the top) → a float bpy Image, packed into the .blend."""
    sky = np.asarray(sky, dtype=np.float32)
    if sky.ndim != 3 or sky.shape[2] < 3:
        raise CloudInverseError(f"sky image must be (H, W, 3), got {sky.shape}")
    h, w = sky.shape[:2]
    img = bpy.data.images.get(name)
    if img is None or tuple(img.size) != (w, h) or not img.is_float:
        if img is not None:
            bpy.data.images.remove(img)
        img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    _set_linear(img)  # before the pixels: a colour-space change regenerates the buffer
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = sky[::-1, :, :3]  # Blender's row 0 is the bottom
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    img.file_format = "OPEN_EXR"  # packed as float, not 8-bit PNG
    img.pack()
    return img


def _set_linear(img):
    for name in ("Linear Rec.709", "Linear"):
        try:
            img.colorspace_settings.name = name
            return
        except TypeError:
            continue


def ensure_world(scene):
    """scene.world, created (black) when missing: Cycles needs one for heterogeneous VDBs."""
    if scene.world is None:
        scene.world = bpy.data.worlds.new(PREFIX + "World")
    return scene.world


def write_world(scene, sky_image=None) -> None:
    """World = sky image for camera rays, black for every other ray."""
    world = ensure_world(scene)
    nt = _ensure_node_tree(world)
    out = _active_output(nt, "ShaderNodeOutputWorld")
    x, y = out.location.x, out.location.y
    bg = _tagged(nt, "Background", "ShaderNodeBackground", (x - 200, y))
    mix = _mix_rgb(nt, "Camera Only", (x - 400, y))
    lp = _tagged(nt, "Light Path", "ShaderNodeLightPath", (x - 600, y + 200))
    _link(nt, lp.outputs["Is Camera Ray"], _input(mix, "Factor_Float"))
    _input(mix, "A_Color").default_value = (0.0, 0.0, 0.0, 1.0)
    if sky_image is not None:
        tc = _tagged(nt, "Window", "ShaderNodeTexCoord", (x - 1000, y - 100))
        tex = _tagged(nt, "Sky", "ShaderNodeTexImage", (x - 800, y - 100))
        tex.image = sky_image
        tex.extension = "EXTEND"
        tex.interpolation = "Linear"
        _link(nt, tc.outputs["Window"], tex.inputs["Vector"])
        _link(nt, tex.outputs["Color"], _input(mix, "B_Color"))
    else:
        _input(mix, "B_Color").default_value = (0.0, 0.0, 0.0, 1.0)
    _link(nt, _output(mix, "Result_Color"), bg.inputs["Color"])
    bg.inputs["Strength"].default_value = 1.0
    _link(nt, bg.outputs["Background"], out.inputs["Surface"])


def write_sun(sun_obj, params: Params) -> None:
    lamp = sun_obj.data
    lamp.energy = float(params.L_in)
    lamp.color = [float(x) for x in params.c_in]
    lamp.angle = 0.0


def write_render_settings(scene, k_max: int) -> None:
    """Cycles with orders 1..k_max of volume scattering, display as the model compares it."""
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    vb = max(int(k_max) - 1, 0)
    cy.volume_bounces = vb
    cy.max_bounces = max(cy.max_bounces, vb)
    # null-scattering volumes count their passes as transparent bounces in 5.x
    cy.transparent_max_bounces = max(cy.transparent_max_bounces, 64)
    vs = scene.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    vs.use_curve_mapping = False
    scene.display_settings.display_device = "sRGB"


# -- the whole candidate -----------------------------------------------------------------

def check_targets(scene, volume_obj, sun_obj) -> None:
    """Raise CloudInverseError before anything is written when a target is unusable."""
    if volume_obj is None or volume_obj.type != "VOLUME":
        raise CloudInverseError("no Volume object to apply to: choose the cloud's Volume object")
    if sun_obj is None or sun_obj.type != "LIGHT" or sun_obj.data.type != "SUN":
        raise CloudInverseError("no sun lamp in the scene: add a Sun light")


def apply_candidate(scene, volume_obj, sun_obj, params: Params, k_max: int, sky_image=None) -> list[str]:
    """Write ``params`` into the scene (material, sun, world, Cycles). Returns warnings.

    sky_image: a bpy Image (linear) or an (H, W, 3) array, or None for a black sky.
    Validates first, so a bad target leaves the scene untouched.
    """
    check_targets(scene, volume_obj, sun_obj)
    if isinstance(sky_image, np.ndarray):
        sky_image = sky_image_from_array(sky_image)
    write_material(volume_material(volume_obj), params)
    write_sun(sun_obj, params)
    write_world(scene, sky_image)
    write_render_settings(scene, k_max)
    kappa = [float(x) for x in params.kappa_a]
    scene[TAG + "_kappa_a"] = kappa
    scene[TAG + "_params"] = str(params.to_dict())
    warnings = []
    if any(k > 0 for k in kappa):
        warnings.append("atmospheric extinction κ_a = (%.3g, %.3g, %.3g) /BU is not rendered by Cycles "
                        "(stored on the scene only)" % tuple(kappa))
    return warnings


def read_applied(volume_obj, sun_obj) -> dict:
    """The parameters currently in the scene, read back from the nodes Apply wrote."""
    mat = volume_material(volume_obj)
    nt = mat.node_tree
    pv = next(n for n in nt.nodes if n.get(TAG) == "Principled Volume")
    amb = next(n for n in nt.nodes if n.get(TAG) == "Ambient")
    return {"sigma_t": _input(pv, "Density").default_value,
            "beta": _input(pv, "Color").default_value[0],
            "g": _input(pv, "Anisotropy").default_value,
            "c_in": tuple(_input(pv, "Emission Color").default_value[:3]),
            "L_amb": amb.inputs[1].default_value,
            "L_in": sun_obj.data.energy}
