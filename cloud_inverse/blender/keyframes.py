"""Keyframe applied candidates so Blender's F-curves interpolate between parameter sets
(paper Fig. 13: a daytime set at frame 1, a sunset set at frame 250).

Every value Apply writes that can animate gets a key: the Principled Volume's Density,
Color and Anisotropy, the ambient factor, the sun's Strength and Color (c_in: the
Emission Color is driven by the lamp's Color, see apply.drive_emission_colour, so it
follows the keyed colour at every frame and has no F-curve of its own to conflict), and
κ_a (the World's ``CI Kappa`` node, which drives both the absorption and the sky
emission of the atmosphere volume, so they interpolate together). Keyframing links the
atmosphere volume even for κ_a = 0, so a κ_a = 0 set keyed beside a κ_a > 0 one renders
its own κ (the volume is then animated and a later κ_a = 0 Apply keeps it).
(Cycles bounces are integers and the sky image is an image: they do not interpolate.)
Blender 5.x keeps F-curves in an action's channelbag per slot (``Action.fcurves`` is
gone); 4.2 on the action itself — :func:`fcurves` hides the difference.
"""
from __future__ import annotations

import bpy

from ..core.errors import CloudInverseError
from . import apply as _apply
from .apply import TAG, volume_material

#: (node role, socket identifier) keyed in the material's node tree
MATERIAL_SOCKETS = (("Principled Volume", "Density"), ("Principled Volume", "Color"),
                    ("Principled Volume", "Anisotropy"))
LAMP_PROPS = ("energy", "color")
KAPPA_SOCKETS = ("X", "Y", "Z")  # κ_a R, G, B per BU on the World's "Kappa" node


def _node(nt, role):
    for n in nt.nodes:
        if n.get(TAG) == role:
            return n
    raise CloudInverseError(f"nothing applied yet (no '{role}' node): Apply a candidate first")


def _socket(node, identifier):
    return next(s for s in node.inputs if s.identifier == identifier)


def keyed_targets(volume_obj, sun_obj, scene=None):
    """[(struct, property name, id block, data path)] for every animated value
    (κ_a too when ``scene``'s World holds the atmosphere nodes)."""
    nt = volume_material(volume_obj).node_tree
    out = []
    for role, ident in MATERIAL_SOCKETS:
        s = _socket(_node(nt, role), ident)
        out.append((s, "default_value", nt, s.path_from_id("default_value")))
    amb = _node(nt, "Ambient").inputs[1]
    out.append((amb, "default_value", nt, amb.path_from_id("default_value")))
    for p in LAMP_PROPS:
        out.append((sun_obj.data, p, sun_obj.data, p))
    kn = _apply.world_kappa_node(scene)
    if kn is not None:
        wnt = scene.world.node_tree
        for ident in KAPPA_SOCKETS:
            s = _socket(kn, ident)
            out.append((s, "default_value", wnt, s.path_from_id("default_value")))
    return out


def keyframe_applied(scene, volume_obj, sun_obj, frame: int) -> int:
    """Insert keys at ``frame`` on every value Apply wrote; returns the number of channels."""
    kappa = [float(k) for k in scene.get(TAG + "_kappa_a", (0.0, 0.0, 0.0))]
    _apply.write_atmosphere(scene, kappa, force=True)  # keyed κ needs the volume linked
    n = 0
    for struct, prop, _, _ in keyed_targets(volume_obj, sun_obj, scene):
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


def evaluate_params(volume_obj, sun_obj, frame: float, scene=None) -> dict:
    """The candidate parameters the F-curves give at ``frame`` (for checks and the panel);
    with ``scene``, κ_a too ("kappa_a", R, G, B per BU)."""
    nt = volume_material(volume_obj).node_tree
    pv, amb = _node(nt, "Principled Volume"), _node(nt, "Ambient")
    path = lambda node, ident: _socket(node, ident).path_from_id("default_value")
    lamp = sun_obj.data
    colour = evaluate(lamp, "color", frame)   # c_in: the Emission Color follows the lamp
    out = {"sigma_t": evaluate(nt, path(pv, "Density"), frame)[0],
           "beta": evaluate(nt, path(pv, "Color"), frame)[0],
           "g": evaluate(nt, path(pv, "Anisotropy"), frame)[0],
           "c_in": colour,
           "L_amb": evaluate(nt, amb.inputs[1].path_from_id("default_value"), frame)[0],
           "L_in": evaluate(lamp, "energy", frame)[0],
           "sun_color": list(colour)}
    kn = _apply.world_kappa_node(scene)
    if kn is not None:
        wnt = scene.world.node_tree
        out["kappa_a"] = [evaluate(wnt, path(kn, i), frame)[0] for i in KAPPA_SOCKETS]
    return out
