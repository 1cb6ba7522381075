"""Node-tree helpers shared by Apply (material, world, sun) and keyframes.

Nodes the add-on creates are named ``CI <role>`` and carry ``node["cloud_inverse"] =
role`` (:data:`TAG`): re-applying finds them by role and updates them in place, and
nodes without the tag (the user's) are never deleted. Sockets are looked up by
identifier (``A_Color``), which, unlike names, is unique on Mix nodes in 4.2 and 5.x.
This module imports no other module of the add-on.
"""
from __future__ import annotations

import bpy

from ..core.errors import CloudInverseError

TAG = "cloud_inverse"
PREFIX = "CI "
IS_5X = bpy.app.version >= (5, 0, 0)


def find(nt, role: str, idname: str | None = None):
    """The node of ``role`` (and type ``idname``, when given) we created in ``nt``, or None."""
    return next((n for n in nt.nodes if n.get(TAG) == role and (idname is None or n.bl_idname == idname)), None)


def applied_node(nt, role: str):
    """The node of ``role`` an earlier Apply created; CloudInverseError when there is none."""
    n = find(nt, role)
    if n is None:
        raise CloudInverseError(f"nothing applied yet (no '{role}' node): Apply a candidate first")
    return n


def tagged(nt, role: str, idname: str, location=(0, 0)):
    """The node of ``role`` we created earlier in ``nt``, or a new one (tagged)."""
    n = find(nt, role, idname)
    if n is not None:
        return n
    n = nt.nodes.new(idname)
    n.name = n.label = PREFIX + role
    n[TAG] = role
    n.location = location
    return n


def link(nt, out_socket, in_socket) -> None:
    """``out_socket`` → ``in_socket``, replacing whatever fed ``in_socket`` before."""
    for l in list(in_socket.links):
        if l.from_socket == out_socket:
            return
        nt.links.remove(l)
    nt.links.new(out_socket, in_socket)


def unlink(nt, in_socket) -> None:
    """Remove every link into ``in_socket`` (the nodes stay)."""
    for l in list(in_socket.links):
        nt.links.remove(l)


def input_socket(node, identifier: str):
    for s in node.inputs:
        if s.identifier == identifier:
            return s
    raise KeyError(f"{node.bl_idname} has no input '{identifier}'")


def output_socket(node, identifier: str):
    for s in node.outputs:
        if s.identifier == identifier:
            return s
    raise KeyError(f"{node.bl_idname} has no output '{identifier}'")


def ensure_node_tree(idblock):
    """The node tree of a material or World (4.2 needs ``use_nodes``; 5.x always has one)."""
    if not IS_5X and not idblock.use_nodes:
        idblock.use_nodes = True
    if idblock.node_tree is None:  # pragma: no cover - 5.x always has one
        idblock.use_nodes = True
    return idblock.node_tree


def find_output(nt, idname: str):
    """The active output node of type ``idname``, else the first, else None (reads only)."""
    outs = [n for n in nt.nodes if n.bl_idname == idname]
    return next((n for n in outs if getattr(n, "is_active_output", False)), outs[0] if outs else None)


def active_output(nt, idname: str):
    """The active output node of type ``idname`` (else the first, else a new tagged one)."""
    out = find_output(nt, idname)
    return out if out is not None else tagged(nt, "Output", idname, (400, 0))


def mix_rgb(nt, role: str, location):
    """A colour mix node (ShaderNodeMix in RGBA mode); its sockets by identifier."""
    m = tagged(nt, role, "ShaderNodeMix", location)
    m.data_type = "RGBA"
    m.blend_type = "MIX"
    return m


def fcurves(idblock) -> list:
    """The F-curves animating ``idblock`` (empty list when it has none). Blender 5.x keeps
    them in the action's channelbag of the ID's slot (``Action.fcurves`` is gone); 4.2 on
    the action itself."""
    ad = idblock.animation_data
    if ad is None or ad.action is None:
        return []
    action = ad.action
    if hasattr(action, "fcurves") and not IS_5X:
        return list(action.fcurves)
    from bpy_extras import anim_utils
    bag = anim_utils.action_get_channelbag_for_slot(action, ad.action_slot)
    return [] if bag is None else list(bag.fcurves)


def is_animated(nt, node) -> bool:
    """True when an F-curve of ``nt`` animates one of ``node``'s inputs."""
    if node is None:
        return False
    prefix = 'nodes["%s"]' % node.name
    return any(f.data_path.startswith(prefix) for f in fcurves(nt))


def copy_driver(fc, var_name: str, id_type: str, id_block, data_path: str) -> None:
    """Make driver F-curve ``fc`` a plain copy of one property: AVERAGE of a single
    SINGLE_PROP variable ``var_name`` reading ``data_path`` of ``id_block`` (no Python
    expression, so no auto-run needed); its modifiers and keys go (driver_add gives
    (0,0),(1,1) Bezier keys, which would map the value instead of copying it)."""
    for m in list(fc.modifiers):
        fc.modifiers.remove(m)
    fc.keyframe_points.clear()
    d = fc.driver
    d.type = "AVERAGE"
    for v in list(d.variables)[1:]:
        d.variables.remove(v)
    v = d.variables[0] if len(d.variables) else d.variables.new()
    v.name, v.type = var_name, "SINGLE_PROP"
    t = v.targets[0]
    t.id_type, t.id = id_type, id_block
    t.data_path = data_path

