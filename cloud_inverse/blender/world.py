"""The World Apply writes: the photo's sky behind the clouds, and κ_a's atmosphere nodes.

* Sky: the sky image stretched over the frame by Window coordinates and shown to camera
  rays only (the clouds are lit by the sun alone). A World is always present, since
  Cycles renders a heterogeneous volume black without one.
* κ_a (eq. 3): camera-ray-only volume nodes (:func:`write_atmosphere`): absorption κ_a
  and emission κ_a·L_sky(q) (the same sky texture, Window coordinates), both from one
  ``CI Kappa`` node (R, G, B per BU, what keyframes key). Along a camera ray this is
  L_c e^{-κ t_c} + (1 − e^{-κ t_c}) L_sky in front of the cloud, and L_sky on clear sky.
  The nodes live here, beside the sky they read, but render in a box around the camera
  and the cloud (:mod:`.haze_box`, whose material copies them and is driven by them): as
  the World's Volume, every clear-sky ray was tracked through a textured volume to
  infinity, several times the render. Unlike the model, the volume keeps acting inside
  the cloud on the camera ray, which brightens the cloud by about 1 %. With κ_a = 0 (and
  κ not keyframed) there is no box, so renders stay as fast.
* A user's own World Volume link is recorded on the World (:data:`USER_VOLUME`) when
  Apply writes a κ_a (the model has no other haze), and relinked by the next κ_a = 0 Apply.
"""
from __future__ import annotations

import bpy

from . import haze_box, images
from .nodes import (PREFIX, TAG, active_output, ensure_node_tree, fcurves, find, input_socket,
                    is_animated, link, mix_rgb, output_socket, tagged, unlink)

#: role of the Combine XYZ node holding κ_a (R, G, B per BU in X, Y, Z)
KAPPA = "Kappa"
KAPPA_SOCKETS = ("X", "Y", "Z")

#: World custom property: the user's node and output socket that fed the World Output's
#: Volume before our κ_a volume took the socket over, {"node": name, "socket": identifier}.
#: On the World (an ID), so undo and save keep it with the links it describes.
USER_VOLUME = TAG + "_user_volume"


def ensure_world(scene):
    """``scene.world``, created black when missing: Cycles needs a World to render a
    heterogeneous volume."""
    if scene.world is None:
        world = bpy.data.worlds.new(PREFIX + "World")
        world.color = (0.0, 0.0, 0.0)
        nt = ensure_node_tree(world)
        bg = next((n for n in nt.nodes if n.type == "BACKGROUND"), None)
        if bg is not None:
            bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        scene.world = world
    return scene.world


def sky_image(sky):
    """(H, W, 3) linear RGB (row 0 at the top) → the float Image the World shows, packed."""
    return images.sky_to_image(sky, PREFIX + "Sky")


def write_world(scene, sky_image=None, kappa=(0.0, 0.0, 0.0)) -> None:
    """World = ``sky_image`` (a bpy Image, or None: black) for camera rays, black for every
    other ray; κ_a as a camera-ray World Volume (:func:`write_atmosphere`)."""
    world = ensure_world(scene)
    nt = ensure_node_tree(world)
    out = active_output(nt, "ShaderNodeOutputWorld")
    x, y = out.location.x, out.location.y
    bg = tagged(nt, "Background", "ShaderNodeBackground", (x - 200, y))
    mix = mix_rgb(nt, "Camera Only", (x - 400, y))
    lp = tagged(nt, "Light Path", "ShaderNodeLightPath", (x - 600, y + 200))
    link(nt, lp.outputs["Is Camera Ray"], input_socket(mix, "Factor_Float"))
    input_socket(mix, "A_Color").default_value = (0.0, 0.0, 0.0, 1.0)
    if sky_image is not None:
        tc = tagged(nt, "Window", "ShaderNodeTexCoord", (x - 1000, y - 100))
        tex = tagged(nt, "Sky", "ShaderNodeTexImage", (x - 800, y - 100))
        tex.image = sky_image
        tex.extension = "EXTEND"
        tex.interpolation = "Linear"
        link(nt, tc.outputs["Window"], tex.inputs["Vector"])
        link(nt, tex.outputs["Color"], input_socket(mix, "B_Color"))
    else:
        unlink(nt, input_socket(mix, "B_Color"))  # a sky from an earlier Apply
        input_socket(mix, "B_Color").default_value = (0.0, 0.0, 0.0, 1.0)
    link(nt, output_socket(mix, "Result_Color"), bg.inputs["Color"])
    bg.inputs["Strength"].default_value = 1.0
    link(nt, bg.outputs["Background"], out.inputs["Surface"])
    write_atmosphere(scene, kappa)


def kappa_node(scene):
    """The κ_a node of ``scene``'s World (None without a scene, a World or an Apply)."""
    if scene is None or scene.world is None or scene.world.node_tree is None:
        return None
    return find(scene.world.node_tree, KAPPA, "ShaderNodeCombineXYZ")


def _set_kappa(kn, kappa) -> None:
    for ident, k in zip(KAPPA_SOCKETS, kappa):
        kn.inputs[ident].default_value = k


def write_atmosphere(scene, kappa, force: bool = False) -> bool:
    """κ_a (eq. 3), seen by camera rays only; returns whether it renders (the haze box).

    absorption κ (Volume Absorption, Color = 1 − κ, Density 1: Cycles' absorption is
    (1 − Color)·Density) plus emission κ·L_sky(q) (the World's sky texture, Window
    coordinates: a point on a camera ray projects to its own pixel), both × Is Camera
    Ray. Along a camera ray that meets the cloud front at t_c this is exactly
    L_c e^{-κ t_c} + (1 − e^{-κ t_c}) L_sky, and a clear-sky ray sees L_sky whatever its
    length in the volume. Scattered and shadow rays see nothing. One Combine XYZ node
    holds κ (R, G, B per BU) for both, so keyframes interpolate one value. The nodes are
    built in the World and carried by :mod:`.haze_box` (refitted to the camera and the
    cloud on every call).
    With κ = 0 (and κ not keyframed, and not ``force``) the box is removed: no volume,
    no slower render; ``force`` (a keyframe) builds the nodes to key, and the box comes
    only once κ > 0 now or at some key. Nodes are kept, user nodes untouched: a user's
    own World Volume link is unlinked while a κ_a renders, recorded
    (:data:`USER_VOLUME`) and relinked by the κ = 0 Apply.
    """
    world = ensure_world(scene)
    nt = ensure_node_tree(world)
    out = active_output(nt, "ShaderNodeOutputWorld")
    kappa = [max(float(k), 0.0) for k in kappa]
    kn = kappa_node(scene)
    if not (force or any(k > 0 for k in kappa) or is_animated(nt, kn)):
        for l in list(out.inputs["Volume"].links):
            if l.from_node.get(TAG) == "Atmosphere Camera Only":   # a file from before the box
                nt.links.remove(l)
        _restore_user_volume(world, nt, out)
        if kn is not None:
            _set_kappa(kn, kappa)
        haze_box.remove(scene)
        return False
    x, y = out.location.x, out.location.y - 400
    kn = tagged(nt, KAPPA, "ShaderNodeCombineXYZ", (x - 1000, y - 300))
    _set_kappa(kn, kappa)
    one_minus = tagged(nt, "Atmosphere Absorption Color", "ShaderNodeVectorMath", (x - 800, y - 300))
    one_minus.operation = "SUBTRACT"
    one_minus.inputs[0].default_value = (1.0, 1.0, 1.0)
    link(nt, kn.outputs["Vector"], one_minus.inputs[1])
    absorb = tagged(nt, "Atmosphere Absorption", "ShaderNodeVolumeAbsorption", (x - 600, y - 300))
    link(nt, output_socket(one_minus, "Vector"), absorb.inputs["Color"])
    absorb.inputs["Density"].default_value = 1.0
    source = tagged(nt, "Atmosphere Emission Color", "ShaderNodeVectorMath", (x - 800, y - 100))
    source.operation = "MULTIPLY"
    link(nt, kn.outputs["Vector"], source.inputs[1])
    sky = sky_output(nt)
    if sky is not None:
        link(nt, sky, source.inputs[0])
    else:  # black sky: pure absorption
        unlink(nt, source.inputs[0])
        source.inputs[0].default_value = (0.0, 0.0, 0.0)
    emit = tagged(nt, "Atmosphere Emission", "ShaderNodeEmission", (x - 600, y - 100))
    link(nt, output_socket(source, "Vector"), emit.inputs["Color"])
    emit.inputs["Strength"].default_value = 1.0
    add = tagged(nt, "Atmosphere", "ShaderNodeAddShader", (x - 400, y - 200))
    link(nt, absorb.outputs[0], add.inputs[0])
    link(nt, emit.outputs[0], add.inputs[1])
    lp = tagged(nt, "Light Path", "ShaderNodeLightPath", (x - 600, y + 600))
    cam = tagged(nt, "Atmosphere Camera Only", "ShaderNodeMixShader", (x - 200, y - 200))
    link(nt, lp.outputs["Is Camera Ray"], cam.inputs["Fac"])
    unlink(nt, cam.inputs[1])  # slot 1 (not camera) stays empty: no volume
    link(nt, add.outputs[0], cam.inputs[2])
    # the box carries the atmosphere (haze_box: the same image for a part of the cost); the
    # World's own Volume is emptied: a user's volume there is recorded, relinked at κ = 0
    _remember_user_volume(world, out)
    unlink(nt, out.inputs["Volume"])
    if any(k > 0 for k in kappa) or _keyed_above_zero(nt, kn):
        return haze_box.write(scene)
    haze_box.remove(scene)   # keyed, but 0 at every key so far: nothing to render yet
    return False


def _keyed_above_zero(nt, kn) -> bool:
    """True when a key of ``kn``'s inputs (the κ node) holds a κ > 0."""
    prefix = 'nodes["%s"]' % kn.name
    return any(kp.co[1] > 0 for f in fcurves(nt) if f.data_path.startswith(prefix) for kp in f.keyframe_points)


def sky_output(nt):
    """The output socket of ours that feeds the camera-ray sky (the ``Sky`` texture, or a
    keyed sequence's sky blend, blender/sequence.py), or None for a black sky."""
    mix = find(nt, "Camera Only", "ShaderNodeMix")
    if mix is None:
        return None
    links = input_socket(mix, "B_Color").links
    return links[0].from_socket if links and links[0].from_node.get(TAG) is not None else None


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
