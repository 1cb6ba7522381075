"""Keyframe applied candidates so Blender's F-curves interpolate between parameter sets
(paper Fig. 13: a daytime set at frame 1, a sunset set at frame 250).

Every value Apply writes from a parameter gets a key: the values of
:func:`.apply.channels`, the same list Apply writes through. c_in is keyed on the sun's
Color only: the Emission Color is driven by it (:mod:`.sun`), so it follows the keyed
colour at every frame and has no F-curve of its own to conflict. κ_a is keyed on the
World's ``CI Kappa`` node, which feeds both the absorption and the sky emission of the
atmosphere volume, so they interpolate together. Keyframing builds the atmosphere nodes
even for κ_a = 0, so a κ_a = 0 set keyed beside a κ_a > 0 one renders its own κ (κ is
then animated and a later κ_a = 0 Apply keeps it); the haze box that renders them
(:mod:`.haze_box`) comes only once some key holds a κ_a > 0, so keying sets that all
have κ_a = 0 leaves renders as fast as without. Cycles bounces are integers and the sky
is an image: they do not interpolate.
"""
from __future__ import annotations

from ..core.errors import CloudInverseError
from .apply import channels, gather
from .nodes import TAG, fcurves
from .world import write_atmosphere


def keyframe_applied(scene, volume_obj, sun_obj, frame: int, atmosphere: bool = True) -> int:
    """Insert keys at ``frame`` on every value Apply wrote; returns the number of channels.
    ``atmosphere=False`` leaves κ_a out (neither linked nor keyed): a keyed sequence in
    which no key writes a κ_a (blender/sequence.py) keeps its renders fast."""
    if atmosphere:
        kappa = [float(k) for k in scene.get(TAG + "_kappa_a", (0.0, 0.0, 0.0))]
        write_atmosphere(scene, kappa, force=True)  # keyed κ needs the nodes
    n = 0
    for ch in channels(volume_obj, sun_obj, scene):
        if not atmosphere and ch.param == "kappa_a":
            continue
        ch.owner.keyframe_insert(ch.prop, frame=frame)
        v = getattr(ch.owner, ch.prop)
        n += len(v) if hasattr(v, "__len__") else 1
    return n


def evaluate(idblock, data_path: str, frame: float) -> list[float]:
    """Values of the F-curves of ``data_path`` at ``frame`` (one per array index)."""
    fc = sorted((f for f in fcurves(idblock) if f.data_path == data_path), key=lambda f: f.array_index)
    if not fc:
        raise CloudInverseError(f"'{data_path}' of {idblock.name} is not animated")
    return [f.evaluate(frame) for f in fc]


def evaluate_params(volume_obj, sun_obj, frame: float, scene=None) -> dict:
    """The candidate parameters the F-curves give at ``frame`` (for checks and the panel);
    with ``scene``, κ_a too ("kappa_a", R, G, B per BU). "sun_color" repeats c_in: the
    sun's Color, the one keyed source of c_in."""
    chans = channels(volume_obj, sun_obj, scene)
    out = gather(chans, [ch.read(evaluate(ch.id_block, ch.data_path, frame)) for ch in chans])
    out["sun_color"] = list(out["c_in"])
    return out
