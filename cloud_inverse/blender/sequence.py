"""Apply a keyed sequence (issue 14): one parameter set per key frame, keyframed, and the
World's sky blending from one key's photograph sky to the next.

At each key, in frame order: Apply (:func:`.apply.apply_candidate`) with that key's
parameters and sky, then :func:`.keyframes.keyframe_applied` at its frame, so every value
Apply writes (Principled Volume, sun Strength and Color, ambient, κ_a) has a key there and
Blender's F-curves interpolate between keys. The sun's rotation is not touched: the
artist's animation is what each key was estimated with.

The sky: key i's sky is an image texture of its own (``CI Sky Key <frame>``, Window
coordinates as the single-key sky), and a chain of colour mixes blends them:
blend_1 = sky_1, blend_i = mix(blend_{i−1}, sky_i, f_i), with f_i keyed 0 at key i−1's
frame and 1 at key i's (constant outside, Blender's default extrapolation). At a key
frame the World shows exactly that key's sky; between two keys it fades from one to the
next. The chain's result feeds the World's camera-ray sky and the κ_a atmosphere's
emission (:func:`.world.sky_output`). A later single-key Apply links its own sky again
and the chain is simply left unused.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..core.errors import CloudInverseError
from ..core.model import haze as haze_model
from ..core.params import Params
from . import apply, images, keyframes, world
from .nodes import PREFIX, TAG, fcurves, find, input_socket, link, mix_rgb, output_socket, tagged

#: keyframe interpolations the CLI offers, to Blender's names
INTERPOLATIONS = {"bezier": "BEZIER", "linear": "LINEAR"}


@dataclass
class Key:
    """One key to apply: frame (scene frame), params (core Params), k_max (highest
    scattering order of its precompute), sky ((H, W, 3) linear array at the model's
    frame, or a bpy Image, or None for a black sky), haze (core.model.haze.haze_effect
    of the set, display values; None: not known)."""
    frame: int
    params: Params
    k_max: int
    sky: Any = None
    haze: float | None = None


def sky_key_role(i: int) -> str:
    return f"Sky Key {i + 1}"


def blend_role(i: int) -> str:
    return f"Sky Blend {i + 1}"


def apply_sequence(scene, volume_obj, sun_obj, keys, interpolation: str = "bezier") -> list[str]:
    """Key every value Apply writes at each key's frame, and blend the skies; returns
    Apply's warnings (once each). keys: Key list (any order; frames distinct).
    The scene's current frame is restored afterwards."""
    if interpolation not in INTERPOLATIONS:
        raise CloudInverseError(f"unknown interpolation '{interpolation}' (choose from {', '.join(INTERPOLATIONS)})")
    keys = sorted(keys, key=lambda k: k.frame)
    if not keys:
        raise CloudInverseError("no key to apply")
    if len({k.frame for k in keys}) != len(keys):
        raise CloudInverseError("two keys on one frame: one parameter set per frame")
    apply.check_targets(scene, volume_obj, sun_obj)
    frame0 = scene.frame_current
    skies = [images.sky_to_image(k.sky, f"{PREFIX}Sky Key {k.frame}") if _is_array(k.sky) else k.sky
             for k in keys]
    # κ_a is keyed only when some key's haze is written at all (Apply leaves an invisible
    # one out): a linked atmosphere volume makes every frame's render several times slower
    atmosphere = any(any(x > 0 for x in k.params.kappa_a) and haze_model.is_visible(k.haze) for k in keys)
    warns: list[str] = []
    for k, sky in zip(keys, skies):
        scene.frame_set(k.frame)   # the artist's sun at this key (Apply leaves its rotation alone)
        for w in apply.apply_candidate(scene, volume_obj, sun_obj, k.params, k.k_max, sky_image=sky, haze=k.haze,
                                       keying=True):
            if w not in warns:
                warns.append(w)
        keyframes.keyframe_applied(scene, volume_obj, sun_obj, k.frame, atmosphere=atmosphere)
    if len({k.k_max for k in keys}) > 1:   # bounces are integers: the largest serves every key
        apply.write_render_settings(scene, max(k.k_max for k in keys))
        warns.append("the keys' precomputes have different scattering orders: Cycles renders the highest")
    factors = write_sky_blend(scene, skies, [k.frame for k in keys])
    set_interpolation(scene, volume_obj, sun_obj, factors, INTERPOLATIONS[interpolation])
    scene.frame_set(frame0)
    return warns


def _is_array(x) -> bool:
    return hasattr(x, "shape") and hasattr(x, "dtype")


def write_sky_blend(scene, skies, frames) -> list:
    """The keyed chain of sky textures (module doc); skies: bpy Images (None: black), one
    per key in frame order. Returns the keyed factor sockets."""
    nt = world.ensure_world(scene).node_tree
    cam = find(nt, "Camera Only", "ShaderNodeMix")
    if cam is None:
        raise CloudInverseError("the World has no sky from Apply: apply a candidate first")
    tc = find(nt, "Window", "ShaderNodeTexCoord") or tagged(nt, "Window", "ShaderNodeTexCoord", (-1400, 0))
    x, y = cam.location.x, cam.location.y
    socks, factors = [], []
    for i, img in enumerate(skies):
        tex = tagged(nt, sky_key_role(i), "ShaderNodeTexImage", (x - 900, y - 300 - 280 * i))
        tex.image = img
        tex.extension, tex.interpolation = "EXTEND", "Linear"
        link(nt, tc.outputs["Window"], tex.inputs["Vector"])
        socks.append(tex.outputs["Color"])
    cur = socks[0]
    for i in range(1, len(skies)):
        mix = mix_rgb(nt, blend_role(i), (x - 600 + 60 * i, y - 300 - 280 * i))
        link(nt, cur, input_socket(mix, "A_Color"))
        link(nt, socks[i], input_socket(mix, "B_Color"))
        fac = input_socket(mix, "Factor_Float")
        _clear_keys(nt, fac)
        for v, f in ((0.0, frames[i - 1]), (1.0, frames[i])):
            fac.default_value = v
            fac.keyframe_insert("default_value", frame=f)
        factors.append(fac)
        cur = output_socket(mix, "Result_Color")
    link(nt, cur, input_socket(cam, "B_Color"))
    kappa = [float(k) for k in scene.get(TAG + "_kappa_a", (0.0, 0.0, 0.0))]
    world.write_atmosphere(scene, kappa)   # its emission follows the blended sky
    return factors


def _clear_keys(nt, sock) -> None:
    """Remove the F-curve of ``sock``'s default_value (a sky blend from an earlier run)."""
    path = sock.path_from_id("default_value")
    for fc in fcurves(nt):
        if fc.data_path == path:
            fc.keyframe_points.clear()


def set_interpolation(scene, volume_obj, sun_obj, factors, mode: str) -> None:
    """Every key on the applied channels and the sky factors gets interpolation ``mode``."""
    paths = {}
    for ch in apply.channels(volume_obj, sun_obj, scene):
        paths.setdefault(ch.id_block, set()).add(ch.data_path)
    for s in factors:
        paths.setdefault(s.id_data, set()).add(s.path_from_id("default_value"))
    for idb, ps in paths.items():
        for fc in fcurves(idb):
            if fc.data_path in ps:
                for kp in fc.keyframe_points:
                    kp.interpolation = mode
                fc.update()
