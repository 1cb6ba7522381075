"""Write a candidate into the scene so that Cycles renders what the model predicts (SPEC §5).

Mapping (checked against Cycles' ``kernel/svm/closure.h``; see tests/test_apply.py):

* Principled Volume: Density = σ_t (× the grid's ``density`` attribute, Cycles' own
  Density Attribute), Color = (β, β, β), Absorption Color = black (so extinction =
  σ_t ρ and scattering = β σ_t ρ), Anisotropy = g, Emission Color = c_in (driven
  by the sun lamp's Color, :func:`drive_emission_colour`), Emission Strength =
  L_amb × ρ × (Is Camera Ray). Cycles does not multiply volume emission by density,
  hence the Attribute → Multiply. The camera-ray factor keeps the emission out of
  scattered paths: the model's ambient term (eq. 5, second
  integral) is emission seen directly, never re-scattered.
* Sun lamp: Strength = L_in, Color = c_in, angle 0 (a parallel light). The model has one
  c_in for the sun and the ambient term, so the lamp's Color is its single source: three
  drivers (no Python expression, so no auto-run needed) copy it into the Emission Color,
  and an artist who recolours the sun by hand (Fig. 11a) recolours the ambient glow too.
* World: the sky image behind the clouds, stretched over the frame by Window
  coordinates, shown to camera rays only (the clouds are lit by the sun alone);
  always present, since Cycles renders a heterogeneous volume black without a World.
* Cycles: volume bounces = k_max − 1 (orders 1..k_max), total bounces ≥ that,
  Standard view transform, exposure 0, gamma 1, look None.
* κ_a (eq. 3): a World Volume for camera rays only (:func:`write_atmosphere`):
  absorption κ_a and emission κ_a·L_sky(q) (the same sky texture, Window coordinates),
  both from one ``CI Kappa`` node (R, G, B per BU, what keyframes key). Along a camera
  ray this is exactly L_c e^{-κ t_c} + (1 − e^{-κ t_c}) L_sky in front of the cloud, and
  L_sky on clear sky (tests: an emissive quad matches eq. 3 to 0.15 % on 5.3, 1e-4 on
  4.2). Unlike the model, the volume keeps acting inside the cloud on the camera ray:
  measured +1.1 % cloud brightness (blue, the largest κ, +2 %) for e^{-κ t_c} 0.45–0.79.
  With κ_a = 0 (and κ not keyframed) no volume is linked: renders stay as fast. With
  κ_a > 0 Cycles 5.x renders ~20× slower (a texture makes the world volume heterogeneous,
  and Cycles then estimates its majorant on every volume segment of every ray); Apply
  says so in a warning. ``scene["cloud_inverse_kappa_a"]`` keeps the values too. A user's
  own World Volume link is recorded on the World when ours replaces it, and relinked by
  the next κ_a = 0 Apply.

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

def _find(nt, role, idname):
    """The node of ``role`` (and type ``idname``) we created earlier in ``nt``, or None."""
    return next((n for n in nt.nodes if n.get(TAG) == role and n.bl_idname == idname), None)


def _tagged(nt, role, idname, location=(0, 0)):
    """The node of ``role`` we created earlier in ``nt``, or a new one (tagged)."""
    n = _find(nt, role, idname)
    if n is not None:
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


def write_world(scene, sky_image=None, kappa=(0.0, 0.0, 0.0)) -> None:
    """World = sky image for camera rays, black for every other ray; κ_a as a camera-ray
    world volume (:func:`write_atmosphere`)."""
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
        for l in list(_input(mix, "B_Color").links):  # a sky from an earlier Apply
            nt.links.remove(l)
        _input(mix, "B_Color").default_value = (0.0, 0.0, 0.0, 1.0)
    _link(nt, _output(mix, "Result_Color"), bg.inputs["Color"])
    bg.inputs["Strength"].default_value = 1.0
    _link(nt, bg.outputs["Background"], out.inputs["Surface"])
    write_atmosphere(scene, kappa)


def _kappa_node(nt):
    return _find(nt, "Kappa", "ShaderNodeCombineXYZ")


def world_kappa_node(scene):
    """The κ_a node of ``scene``'s World (None without a scene, a World or an Apply)."""
    if scene is None or scene.world is None or scene.world.node_tree is None:
        return None
    return _kappa_node(scene.world.node_tree)


def _set_kappa(kn, kappa) -> None:
    kn.inputs["X"].default_value, kn.inputs["Y"].default_value, kn.inputs["Z"].default_value = kappa


def _animated(nt, node) -> bool:
    """True when an F-curve of ``nt`` drives one of ``node``'s inputs (keyframed κ_a)."""
    ad = nt.animation_data
    if node is None or ad is None or ad.action is None:
        return False
    from .keyframes import fcurves  # late: keyframes imports this module
    prefix = 'nodes["%s"]' % node.name
    return any(f.data_path.startswith(prefix) for f in fcurves(nt))


def write_atmosphere(scene, kappa, force: bool = False) -> bool:
    """κ_a (eq. 3) as a World Volume seen by camera rays only; returns whether it is linked.

    absorption κ (Volume Absorption, Color = 1 − κ, Density 1: Cycles' absorption is
    (1 − Color)·Density) plus emission κ·L_sky(q) (the World's sky texture, Window
    coordinates: a point on a camera ray projects to its own pixel), both × Is Camera
    Ray. Along a camera ray that meets the cloud front at t_c this is exactly
    L_c e^{-κ t_c} + (1 − e^{-κ t_c}) L_sky, and a clear-sky ray (infinite path) sees
    L_sky. Scattered and shadow rays see nothing. One Combine XYZ node holds κ
    (R, G, B per BU) for both, so keyframes interpolate one value.
    With κ = 0 (and κ not keyframed, and not ``force``) the Volume is unlinked: no
    world volume, no slower render. Nodes are kept, user nodes untouched: a user's own
    World Volume link that ours replaces is recorded (:data:`USER_VOLUME`) and relinked
    by the κ = 0 Apply that unlinks ours.
    """
    world = ensure_world(scene)
    nt = _ensure_node_tree(world)
    out = _active_output(nt, "ShaderNodeOutputWorld")
    kappa = [max(float(k), 0.0) for k in kappa]
    kn = _kappa_node(nt)
    use = force or any(k > 0 for k in kappa) or _animated(nt, kn)
    if not use:
        for l in list(out.inputs["Volume"].links):
            if l.from_node.get(TAG) == "Atmosphere Camera Only":
                nt.links.remove(l)
        _restore_user_volume(world, nt, out)
        if kn is not None:
            _set_kappa(kn, kappa)
        return False
    x, y = out.location.x, out.location.y - 400
    kn = _tagged(nt, "Kappa", "ShaderNodeCombineXYZ", (x - 1000, y - 300))
    _set_kappa(kn, kappa)
    one_minus = _tagged(nt, "Atmosphere Absorption Color", "ShaderNodeVectorMath", (x - 800, y - 300))
    one_minus.operation = "SUBTRACT"
    one_minus.inputs[0].default_value = (1.0, 1.0, 1.0)
    _link(nt, kn.outputs["Vector"], one_minus.inputs[1])
    absorb = _tagged(nt, "Atmosphere Absorption", "ShaderNodeVolumeAbsorption", (x - 600, y - 300))
    _link(nt, _output(one_minus, "Vector"), absorb.inputs["Color"])
    absorb.inputs["Density"].default_value = 1.0
    source = _tagged(nt, "Atmosphere Emission Color", "ShaderNodeVectorMath", (x - 800, y - 100))
    source.operation = "MULTIPLY"
    _link(nt, kn.outputs["Vector"], source.inputs[1])
    tex = _find(nt, "Sky", "ShaderNodeTexImage")
    sky_linked = tex is not None and any(l.to_node.get(TAG) == "Camera Only" for l in tex.outputs["Color"].links)
    if sky_linked:
        _link(nt, tex.outputs["Color"], source.inputs[0])
    else:  # black sky: pure absorption
        for l in list(source.inputs[0].links):
            nt.links.remove(l)
        source.inputs[0].default_value = (0.0, 0.0, 0.0)
    emit = _tagged(nt, "Atmosphere Emission", "ShaderNodeEmission", (x - 600, y - 100))
    _link(nt, _output(source, "Vector"), emit.inputs["Color"])
    emit.inputs["Strength"].default_value = 1.0
    add = _tagged(nt, "Atmosphere", "ShaderNodeAddShader", (x - 400, y - 200))
    _link(nt, absorb.outputs[0], add.inputs[0])
    _link(nt, emit.outputs[0], add.inputs[1])
    lp = _tagged(nt, "Light Path", "ShaderNodeLightPath", (x - 600, y + 600))
    cam = _tagged(nt, "Atmosphere Camera Only", "ShaderNodeMixShader", (x - 200, y - 200))
    _link(nt, lp.outputs["Is Camera Ray"], cam.inputs["Fac"])
    for l in list(cam.inputs[1].links):  # slot 1 (not camera) stays empty: no volume
        nt.links.remove(l)
    _link(nt, add.outputs[0], cam.inputs[2])
    _remember_user_volume(world, out)
    _link(nt, cam.outputs[0], out.inputs["Volume"])
    return True


#: World custom property: the user's node and output socket that fed the World Output's
#: Volume before our κ_a volume took the socket over, {"node": name, "socket": identifier}.
#: On the World (an ID), so undo and save keep it with the links it describes.
USER_VOLUME = TAG + "_user_volume"


def _remember_user_volume(world, out) -> None:
    """Record the user's link into ``out``'s Volume (if any) before we replace it.

    A link from one of our nodes (a re-apply) keeps the earlier record: it still names
    what the user had. A user's link made since then replaces the record."""
    for l in out.inputs["Volume"].links:
        if l.from_node.get(TAG) is None:
            world[USER_VOLUME] = {"node": l.from_node.name, "socket": l.from_socket.identifier}


def _restore_user_volume(world, nt, out) -> None:
    """Relink the recorded user volume into ``out``'s Volume, if the socket is free and
    the node (by name) and its output are still there; then forget the record. A socket
    the user has linked again meanwhile is left as it is."""
    rec = world.get(USER_VOLUME)
    if rec is None:
        return
    # plain strings first: the group is freed by the del (reading it after crashes bpy)
    name, ident = str(rec.get("node", "")), str(rec.get("socket", ""))
    del world[USER_VOLUME]
    if out.inputs["Volume"].is_linked:
        return
    node = nt.nodes.get(name)
    sock = None if node is None else next((s for s in node.outputs if s.identifier == ident), None)
    if sock is not None:
        nt.links.new(sock, out.inputs["Volume"])


def user_volume(scene):
    """The name of the user's World volume node our κ_a volume displaces, or None."""
    w = scene.world
    rec = None if w is None else w.get(USER_VOLUME)
    return None if rec is None else str(rec.get("node", ""))


def write_sun(sun_obj, params: Params) -> None:
    lamp = sun_obj.data
    lamp.energy = float(params.L_in)
    lamp.color = [float(x) for x in params.c_in]
    lamp.angle = 0.0


#: name of the one variable of the drivers Apply puts on the Emission Color: it marks
#: them as ours (an F-curve has no custom properties), so a re-apply reuses them and a
#: user's own driver on the socket is left alone
SUN_VAR = TAG + "_sun"


def _is_our_driver(fc) -> bool:
    vs = fc.driver.variables
    return len(vs) == 1 and vs[0].name == SUN_VAR


def drive_emission_colour(mat, sun_obj) -> list[str]:
    """Drive the Principled Volume's Emission Color channels 0..2 by the sun lamp's
    ``color[i]`` (AVERAGE of one SINGLE_PROP variable: a copy, evaluated by the depsgraph
    and so by Cycles at every frame). Returns warnings.

    Our drivers (variable :data:`SUN_VAR`) are reused and retargeted to this sun, never
    stacked; a channel the user drives themselves keeps their driver (with a warning:
    the ambient colour then need not follow the sun)."""
    nt = mat.node_tree
    pv = next(n for n in nt.nodes if n.get(TAG) == "Principled Volume")
    sock = _input(pv, "Emission Color")
    path = sock.path_from_id("default_value")
    ad = nt.animation_data or nt.animation_data_create()
    existing = {fc.array_index: fc for fc in ad.drivers if fc.data_path == path}
    user = []
    for i in range(3):
        fc = existing.get(i)
        if fc is not None and not _is_our_driver(fc):
            user.append("RGB"[i])
            continue
        if fc is None:
            fc = sock.driver_add("default_value", i)
            for v in list(fc.driver.variables):
                fc.driver.variables.remove(v)
        for m in list(fc.modifiers):  # a plain copy: no mapping curve, no generator
            fc.modifiers.remove(m)
        fc.keyframe_points.clear()    # driver_add gives (0,0),(1,1) Bezier keys: not exact
        d = fc.driver
        d.type = "AVERAGE"
        v = d.variables[0] if len(d.variables) else d.variables.new()
        v.name, v.type = SUN_VAR, "SINGLE_PROP"
        t = v.targets[0]
        t.id_type = "LIGHT"
        t.id = sun_obj.data
        t.data_path = "color[%d]" % i
    if user:
        return [f"the Emission Color of '{mat.name}' has your own driver on {'/'.join(user)}: left as it is, "
                "so the cloud's ambient colour there need not follow the sun's Color (the model assumes it does)"]
    return []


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
    mat = volume_material(volume_obj)
    write_material(mat, params)
    write_sun(sun_obj, params)
    warnings = drive_emission_colour(mat, sun_obj)
    kappa = [float(x) for x in params.kappa_a]
    write_world(scene, sky_image, kappa)
    write_render_settings(scene, k_max)
    scene[TAG + "_kappa_a"] = kappa
    scene[TAG + "_params"] = str(params.to_dict())
    if any(k > 0 for k in kappa):
        warnings.append("atmospheric extinction κ_a = (%.3g, %.3g, %.3g) /BU is rendered by a camera-ray World "
                        "Volume: Cycles renders much slower (about 20× on the test cloud), and the volume also "
                        "acts inside the cloud (about +1 %% brightness there)" % tuple(kappa))
        mine = user_volume(scene)
        if mine:
            warnings.append(f"your World volume '{mine}' is unlinked while κ_a > 0 (kept in the World's nodes); "
                            "an Apply with κ_a = 0 links it again")
    return warnings


def read_applied(volume_obj, sun_obj, scene=None) -> dict:
    """The parameters currently in the scene, read back from the nodes Apply wrote
    (with ``scene``: κ_a from its World's Kappa node, zeros when there is none).
    c_in is the sun lamp's Color, its one source (the Emission Color follows it)."""
    mat = volume_material(volume_obj)
    nt = mat.node_tree
    pv = next(n for n in nt.nodes if n.get(TAG) == "Principled Volume")
    amb = next(n for n in nt.nodes if n.get(TAG) == "Ambient")
    return {"sigma_t": _input(pv, "Density").default_value,
            "beta": _input(pv, "Color").default_value[0],
            "g": _input(pv, "Anisotropy").default_value,
            "c_in": tuple(sun_obj.data.color),
            "L_amb": amb.inputs[1].default_value,
            "L_in": sun_obj.data.energy,
            **_read_kappa(scene)}


def _read_kappa(scene) -> dict:
    if scene is None:
        return {}
    kn = world_kappa_node(scene)
    if kn is None:
        return {"kappa_a": (0.0, 0.0, 0.0)}
    return {"kappa_a": tuple(kn.inputs[i].default_value for i in ("X", "Y", "Z"))}
