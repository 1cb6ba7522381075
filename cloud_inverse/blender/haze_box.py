"""κ_a's volume: a box around the camera and the cloud that carries the World's atmosphere.

Eq. 3 needs the haze only between the camera and the cloud front: on clear sky its
absorption and emission cancel for any path length (L_sky e^{-κt} + L_sky (1 − e^{-κt})).
As a World Volume every clear-sky camera ray is tracked through a textured, so
heterogeneous, volume to infinity, and a κ_a > 0 render cost Cycles ~8× one without;
the same nodes in a closed box that holds the camera and the cloud give the same image
(mean 0.63133 against 0.63136) for a small part of that overhead (80×60, 16 spp, the
shared Disney cloud: World 142.6 s, box 78.1 s, κ_a = 0 65.0 s; docs/design-notes.md).

The World's atmosphere nodes (blender/world.py: the keyed ``CI Kappa`` node, the sky
chain a sequence keys) stay the one source: the box's material (:data:`NAME`) is a copy of
the node graph that feeds them, rebuilt by :func:`write` on every Apply, and each input
the World animates, and κ_a itself, is *driven* by the World's socket (a copy, no Python
expression), so keyframes, a sequence's sky blend and a value edited by hand in the World
reach the box at every frame. The box is fitted at Apply, with a margin
(:data:`MARGIN`): a camera moved out of it later sees less haze until the next Apply.
Camera rays only (object ray visibility and the nodes' Is Camera Ray), drawn as a
wireframe so it hides nothing in the viewport.
"""
from __future__ import annotations

import bpy
from mathutils import Vector

from .nodes import PREFIX, TAG, copy_driver, ensure_node_tree, fcurves

#: name of the box's object, mesh and material, and its TAG role
NAME = PREFIX + "Haze"
ROLE = "Haze"
#: the box reaches this share of the camera-and-cloud extent beyond it on every side
MARGIN = 0.25
#: the driver variable that marks a driver as ours
VAR = TAG + "_world"
#: the node that outputs the World's atmosphere (world.write_atmosphere)
ROOT_ROLE = "Atmosphere Camera Only"
#: properties a copied node keeps (those our atmosphere and sky nodes set)
_NODE_PROPS = ("operation", "data_type", "blend_type", "clamp_factor", "clamp_result", "factor_mode",
               "image", "interpolation", "extension", "projection", "from_instancer")
#: face loops of the box's corners, indexed 4·x + 2·y + z, wound so normals face out:
#: Cycles tells entering from leaving a volume by them
_FACES = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))


def find(scene):
    """The haze box of ``scene`` (an object with our role linked to it), or None."""
    return next((o for o in scene.objects if o.get(TAG) == ROLE), None)


#: object types whose bounds the box holds: what a camera ray can meet
_SEEN = {"MESH", "VOLUME", "CURVE", "CURVES", "SURFACE", "META", "FONT", "POINTCLOUD"}


def box_corners(scene) -> list[tuple]:
    """The 8 corners (world BU) of the box around the scene camera and every object it
    can see rendered (the cloud, and any ground or geometry: eq. 3's haze lies in front of
    whatever a camera ray meets), grown by MARGIN of its size (at least 1 BU) on each side."""
    pts = []
    cam = scene.camera
    if cam is not None:
        pts.append(cam.matrix_world.translation.copy())
        if getattr(cam.data, "type", "") == "ORTHO":   # rays start over the whole view plane
            h = 0.5 * cam.data.ortho_scale
            pts += [cam.matrix_world @ Vector((x, y, 0.0)) for x in (-h, h) for y in (-h, h)]
    for ob in scene.objects:
        if ob.type in _SEEN and not ob.hide_render and ob.get(TAG) != ROLE:
            pts += [ob.matrix_world @ Vector(c) for c in ob.bound_box]
    if not pts:
        pts = [Vector((0.0, 0.0, 0.0))]
    lo = [min(p[i] for p in pts) for i in range(3)]
    hi = [max(p[i] for p in pts) for i in range(3)]
    pad = [max(MARGIN * (h - l), 1.0) for l, h in zip(lo, hi)]
    lo = [l - p for l, p in zip(lo, pad)]
    hi = [h + p for h, p in zip(hi, pad)]
    return [(b[0], b[1], b[2]) for b in ((x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                         for z in (lo[2], hi[2]))]


def _object(scene):
    ob = find(scene)
    if ob is None:
        me = bpy.data.meshes.new(NAME)
        ob = bpy.data.objects.new(NAME, me)
        ob[TAG] = ROLE
        scene.collection.objects.link(ob)
    me = ob.data
    me.clear_geometry()
    me.from_pydata(box_corners(scene), [], _FACES)
    me.update()
    ob.matrix_world.identity()
    ob.display_type = "WIRE"
    ob.hide_render = False
    ob.visible_camera = True
    for a in ("visible_diffuse", "visible_glossy", "visible_transmission", "visible_volume_scatter",
              "visible_shadow"):
        setattr(ob, a, False)
    return ob


def _material(ob):
    mat = bpy.data.materials.get(NAME)
    if mat is None or mat.get(TAG) != ROLE:
        mat = bpy.data.materials.new(NAME)
        mat[TAG] = ROLE
    ensure_node_tree(mat)
    if len(ob.data.materials) == 0:
        ob.data.materials.append(mat)
    else:
        ob.data.materials[0] = mat
    return mat


def _copy_graph(src_nt, root, dst_nt) -> dict:
    """Copy ``root`` and every node upstream of it from ``src_nt`` into the empty
    ``dst_nt``: same names (so the World's data paths name the copies), node settings,
    unlinked input values and links. Returns {name: copied node}."""
    made = {}

    def copy(node):
        if node.name in made:
            return made[node.name]
        m = dst_nt.nodes.new(node.bl_idname)
        m.name, m.label, m.location = node.name, node.label, node.location
        if node.get(TAG) is not None:
            m[TAG] = node[TAG]
        for prop in _NODE_PROPS:
            if hasattr(node, prop):
                setattr(m, prop, getattr(node, prop))
        made[node.name] = m
        for i, s in enumerate(node.inputs):
            if hasattr(s, "default_value") and not s.is_linked:
                m.inputs[i].default_value = s.default_value
            for l in s.links:
                f = copy(l.from_node)
                out = next(o for o in f.outputs if o.identifier == l.from_socket.identifier)
                dst_nt.links.new(out, m.inputs[i])
        return m

    copy(root)
    return made


def _drive(dst_nt, node, i, world, src_path) -> None:
    """Drive input ``i`` of ``node`` (every channel) by the World's socket at ``src_path``."""
    sock = node.inputs[i]
    n = len(sock.default_value) if hasattr(sock.default_value, "__len__") else 0
    for idx in range(max(n, 1)):
        fc = sock.driver_add("default_value", idx) if n else sock.driver_add("default_value")
        copy_driver(fc, VAR, "WORLD", world, "node_tree." + src_path + ("[%d]" % idx if n else ""))


def write(scene) -> bool:
    """Fit the box to the camera and the cloud and rebuild its material from the World's
    atmosphere (the node graph that feeds ``CI Atmosphere Camera Only``); returns whether
    there is one to carry (False: the World has none, and the box is removed)."""
    world = scene.world
    wnt = None if world is None else world.node_tree
    root = None if wnt is None else next((n for n in wnt.nodes if n.get(TAG) == ROOT_ROLE), None)
    if root is None:
        remove(scene)
        return False
    ob = _object(scene)
    mnt = _material(ob).node_tree
    if mnt.animation_data is not None:
        for fc in list(mnt.animation_data.drivers):
            mnt.animation_data.drivers.remove(fc)
    for n in list(mnt.nodes):
        mnt.nodes.remove(n)
    made = _copy_graph(wnt, root, mnt)
    out = mnt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (root.location.x + 250, root.location.y)
    mnt.links.new(made[root.name].outputs[0], out.inputs["Volume"])
    animated = {fc.data_path for fc in fcurves(wnt)}
    for name, node in made.items():
        src = wnt.nodes[name]
        for i, s in enumerate(src.inputs):
            if s.is_linked or not hasattr(s, "default_value"):
                continue
            path = s.path_from_id("default_value")
            if path in animated or src.get(TAG) == "Kappa":
                _drive(mnt, node, i, world, path)
    return True


def remove(scene) -> None:
    """Delete the haze box (its object, mesh and material) from ``scene``'s data."""
    ob = find(scene)
    if ob is None:
        return
    me = ob.data
    mats = [m for m in me.materials if m is not None and m.get(TAG) == ROLE]
    bpy.data.objects.remove(ob)
    if me.users == 0:
        bpy.data.meshes.remove(me)
    for m in mats:
        if m.users == 0:
            bpy.data.materials.remove(m)
