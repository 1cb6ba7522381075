"""Keyframe applied candidates so Blender's F-curves interpolate between parameter sets
(paper Fig. 13: a daytime set at frame 1, a sunset set at frame 250).

Every value Apply writes that can animate gets a key: the Principled Volume's Density,
Color, Anisotropy and Emission Color, the ambient factor, the sun's Strength and Color.
(Cycles bounces are integers and the sky image is an image: they do not interpolate.)
Blender 5.x keeps F-curves in an action's channelbag per slot (``Action.fcurves`` is
gone); 4.2 on the action itself — :func:`fcurves` hides the difference.
"""
from __future__ import annotations

import bpy

from ..core.errors import CloudInverseError
from .apply import TAG, volume_material

#: (node role, socket identifier) keyed in the material's node tree
MATERIAL_SOCKETS = (("Principled Volume", "Density"), ("Principled Volume", "Color"),
                    ("Principled Volume", "Anisotropy"), ("Principled Volume", "Emission Color"))
LAMP_PROPS = ("energy", "color")


def _node(nt, role):
    for n in nt.nodes:
        if n.get(TAG) == role:
            return n
    raise CloudInverseError(f"nothing applied yet (no '{role}' node): Apply a candidate first")


def _socket(node, identifier):
    return next(s for s in node.inputs if s.identifier == identifier)


def keyed_targets(volume_obj, sun_obj):
    """[(struct, property name, id block, data path)] for every animated value."""
    nt = volume_material(volume_obj).node_tree
    out = []
    for role, ident in MATERIAL_SOCKETS:
        s = _socket(_node(nt, role), ident)
        out.append((s, "default_value", nt, s.path_from_id("default_value")))
    amb = _node(nt, "Ambient").inputs[1]
    out.append((amb, "default_value", nt, amb.path_from_id("default_value")))
    for p in LAMP_PROPS:
        out.append((sun_obj.data, p, sun_obj.data, p))
    return out


def keyframe_applied(scene, volume_obj, sun_obj, frame: int) -> int:
    """Insert keys at ``frame`` on every value Apply wrote; returns the number of channels."""
    n = 0
    for struct, prop, _, _ in keyed_targets(volume_obj, sun_obj):
        struct.keyframe_insert(prop, frame=frame)
        v = getattr(struct, prop)
        n += len(v) if hasattr(v, "__len__") else 1
    return n


def fcurves(idblock):
    """The F-curves animating ``idblock`` (empty list when it has none)."""
    ad = idblock.animation_data
    if ad is None or ad.action is None:
        return []
    action = ad.action
    if hasattr(action, "fcurves") and bpy.app.version < (5, 0, 0):
        return list(action.fcurves)
    from bpy_extras import anim_utils
    bag = anim_utils.action_get_channelbag_for_slot(action, ad.action_slot)
    return [] if bag is None else list(bag.fcurves)


def evaluate(idblock, data_path: str, frame: float) -> list[float]:
    """Values of the F-curves of ``data_path`` at ``frame`` (one per array index)."""
    fc = sorted((f for f in fcurves(idblock) if f.data_path == data_path), key=lambda f: f.array_index)
    if not fc:
        raise CloudInverseError(f"'{data_path}' of {idblock.name} is not animated")
    return [f.evaluate(frame) for f in fc]


def evaluate_params(volume_obj, sun_obj, frame: float) -> dict:
    """The candidate parameters the F-curves give at ``frame`` (for checks and the panel)."""
    nt = volume_material(volume_obj).node_tree
    pv, amb = _node(nt, "Principled Volume"), _node(nt, "Ambient")
    path = lambda node, ident: _socket(node, ident).path_from_id("default_value")
    lamp = sun_obj.data
    return {"sigma_t": evaluate(nt, path(pv, "Density"), frame)[0],
            "beta": evaluate(nt, path(pv, "Color"), frame)[0],
            "g": evaluate(nt, path(pv, "Anisotropy"), frame)[0],
            "c_in": evaluate(nt, path(pv, "Emission Color"), frame)[:3],
            "L_amb": evaluate(nt, amb.inputs[1].path_from_id("default_value"), frame)[0],
            "L_in": evaluate(lamp, "energy", frame)[0],
            "sun_color": evaluate(lamp, "color", frame)}
