"""Apply: write a candidate into the scene so that Cycles renders what the model predicts.

A candidate (core Params) goes into four places, each its own module:

* the cloud's material, a Principled Volume (:mod:`.material`);
* the sun lamp, whose Color drives the material's emission colour (:mod:`.sun`);
* the World: the photo's sky for camera rays, and κ_a's camera-ray volume (carried by a box
  around camera and cloud, :mod:`.haze_box`)
  (:mod:`.world`);
* Cycles: volume bounces = k_max − 1 (orders 1..k_max), total bounces ≥ that, no sample
  clamping, film exposure 1, Standard view transform, exposure 0, gamma 1, look None
  (:func:`write_render_settings`).

:func:`channels` is the one list of the values a parameter set changes: Apply writes
through it, :func:`read_applied` reads back through it, and keyframes key and evaluate
exactly those values. The mapping was checked against Cycles' ``kernel/svm/closure.h``
(tests/blender/test_apply.py renders it against the model).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..core.errors import CloudInverseError
from ..core.model import haze as haze_model
from ..core.params import Params
from . import haze_box, material, nodes, scene_io, sun, world
from .nodes import TAG, applied_node, input_socket


@dataclass(frozen=True)
class Channel:
    """One value Apply writes from a parameter: ``getattr(owner, prop)``.

    ``part`` says how the property holds parameter ``param``: None, the whole value (a
    number, or c_in's colour); ``"grey"``, a colour whose R = G = B is the value (β in
    the Principled Volume's Color); an int i, element i of a vector parameter (κ_a's
    R, G, B on the Kappa node's X, Y, Z).
    """
    param: str
    owner: Any          # a node socket, or the sun's Light
    prop: str
    id_block: Any       # the ID whose F-curves and drivers animate it
    part: Any = None

    @property
    def data_path(self) -> str:
        return self.prop if self.owner == self.id_block else self.owner.path_from_id(self.prop)

    def write(self, params: Params) -> None:
        v = getattr(params, self.param)
        if isinstance(self.part, int):
            v = v[self.part]
        if self.part == "grey":
            v = (float(v),) * 3 + (1.0,)
        elif hasattr(v, "__len__"):  # a colour: RGB, alpha 1 where the property has one
            v = [float(x) for x in v] + [1.0] * (len(getattr(self.owner, self.prop)) - len(v))
        else:
            v = float(v)
        setattr(self.owner, self.prop, v)

    def read(self, value=None):
        """The parameter's value (or element) this channel holds: from the scene, or from
        ``value`` (the property's value as a sequence, e.g. F-curves evaluated)."""
        v = getattr(self.owner, self.prop) if value is None else value
        if self.part == "grey":
            return float(v[0])
        if not hasattr(v, "__len__"):
            return float(v)
        return float(v[0]) if len(v) == 1 else tuple(float(x) for x in v[:3])


def channels(volume_obj, sun_obj, scene=None, include_driven: bool = False) -> list[Channel]:
    """Every value Apply writes from a parameter set, on an applied scene: the Principled
    Volume's Density (σ_t), Color (β) and Anisotropy (g), the ambient factor (L_amb), the
    sun's Strength (L_in) and Color (c_in), and with ``scene`` κ_a when its World holds
    the Kappa node. ``include_driven`` adds the Emission Color: Apply writes c_in there too
    (so it is right before the depsgraph runs its drivers), but it follows the sun's Color,
    so it is neither keyed nor read back."""
    nt = material.applied_material(volume_obj).node_tree
    pv = applied_node(nt, material.PRINCIPLED)
    amb = applied_node(nt, material.AMBIENT).inputs[1]
    lamp = sun_obj.data
    out = [Channel("sigma_t", input_socket(pv, "Density"), "default_value", nt),
           Channel("beta", input_socket(pv, "Color"), "default_value", nt, "grey"),
           Channel("g", input_socket(pv, "Anisotropy"), "default_value", nt),
           Channel("L_amb", amb, "default_value", nt),
           Channel("L_in", lamp, "energy", lamp),
           Channel("c_in", lamp, "color", lamp)]
    if include_driven:
        out.append(Channel("c_in", sun.emission_colour_socket(nt), "default_value", nt))
    kn = world.kappa_node(scene)
    if kn is not None:
        wnt = scene.world.node_tree
        out += [Channel("kappa_a", input_socket(kn, ident), "default_value", wnt, i)
                for i, ident in enumerate(world.KAPPA_SOCKETS)]
    return out


def _animated_note(volume_obj, sun_obj, scene) -> list[str]:
    """A line when F-curves (the artist's, or an earlier Keyframe's) animate values Apply
    writes: the animation overrides them at the next frame change and in every render."""
    keyed = sorted({ch.param for ch in channels(volume_obj, sun_obj, scene)
                    if any(f.data_path == ch.data_path for f in nodes.fcurves(ch.id_block))})
    if not keyed:
        return []
    return [f"{', '.join(keyed)} {'is' if len(keyed) == 1 else 'are'} keyframed in this scene: the animation "
            "overrides what Apply wrote at the next frame change and in every render; Keyframe the candidate at "
            "this frame (or clear those keys) for Cycles to render it"]


def gather(chans, values) -> dict:
    """{param: value} from one value per channel (vector parameters split over several
    channels, κ_a, become a tuple in channel order)."""
    out: dict = {}
    for ch, v in zip(chans, values):
        if isinstance(ch.part, int):
            out.setdefault(ch.param, []).append(v)
        else:
            out[ch.param] = v
    return {k: tuple(v) if isinstance(v, list) else v for k, v in out.items()}


def write_render_settings(scene, k_max: int) -> None:
    """Cycles with orders 1..k_max of volume scattering, display as the model compares it."""
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    vb = max(int(k_max) - 1, 0)
    cy.volume_bounces = vb
    cy.max_bounces = max(cy.max_bounces, vb)
    # null-scattering volumes count their passes as transparent bounces in 5.x
    cy.transparent_max_bounces = max(cy.transparent_max_bounces, 64)
    # Cycles clamps indirect samples at 10 by default: a peaked phase function (g ≳ 0.8,
    # water clouds) makes bright multiple-scattering samples, and the clamp took 20 % off
    # a front-lit cloud at g = 0.9 (the model has no clamp; docs/design-notes.md §3)
    cy.sample_clamp_direct = 0.0
    cy.sample_clamp_indirect = 0.0
    # Film > Exposure scales the whole render (2 doubles it) before the view transform
    cy.film_exposure = 1.0
    vs = scene.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    vs.use_curve_mapping = False
    scene.display_settings.display_device = "sRGB"


def check_targets(scene, volume_obj, sun_obj) -> None:
    """Raise CloudInverseError before anything is written when a target is unusable."""
    if volume_obj is None or volume_obj.type != "VOLUME":
        raise CloudInverseError("no Volume object to apply to: choose the cloud's Volume object")
    if sun_obj is None or sun_obj.type != "LIGHT" or sun_obj.data.type != "SUN":
        raise CloudInverseError("no sun lamp in the scene: add a Sun light")


def apply_candidate(scene, volume_obj, sun_obj, params: Params, k_max: int, sky_image=None,
                    haze: float | None = None, keying: bool = False) -> list[str]:
    """Write ``params`` into the scene (material, sun, world, Cycles). Returns warnings.

    sky_image: a bpy Image (linear) or an (H, W, 3) array, or None for a black sky.
    haze: the largest change κ_a makes to the candidate's model image, in display values
    (core.model.haze.haze_effect), or None when no model is at hand. Under one 8-bit
    level (haze.HAZE_VISIBLE) κ_a is written as 0 and the warnings say so: the World
    Volume it needs costs Cycles several times the render for a haze no one can see.
    keying: the caller keys the values at this frame next (Keyframe, a sequence), so
    keyframed channels are no warning.
    Validates first, so a bad target leaves the scene untouched.
    """
    check_targets(scene, volume_obj, sun_obj)
    if isinstance(sky_image, np.ndarray):
        sky_image = world.sky_image(sky_image)
    mat = material.volume_material(volume_obj)
    material.write_material(mat, scene_io.density_grid_name(volume_obj))
    sun.write_sun(sun_obj)
    kappa = [float(x) for x in params.kappa_a]
    skipped = []
    if any(k > 0 for k in kappa) and not haze_model.is_visible(haze):
        skipped = [f"κ_a = ({kappa[0]:.3g}, {kappa[1]:.3g}, {kappa[2]:.3g}) /BU is not written (0 instead): it changes "
                   f"the candidate's model image by at most {haze * 255:.2f}/255 in display values, under one 8-bit "
                   "level, and the haze volume it needs would make Cycles slower"]
        kappa = [0.0, 0.0, 0.0]
    world.write_world(scene, sky_image, kappa)
    written = replace(params, kappa_a=tuple(max(k, 0.0) for k in kappa))  # as the World holds it
    for ch in channels(volume_obj, sun_obj, scene, include_driven=True):
        ch.write(written)
    warnings = skipped + sun.drive_emission_colour(mat, sun_obj)
    if not keying:
        warnings += _animated_note(volume_obj, sun_obj, scene)
    write_render_settings(scene, k_max)
    scene[TAG + "_kappa_a"] = kappa
    scene[TAG + "_params"] = str(params.to_dict())
    if any(k > 0 for k in kappa):
        warnings.append("atmospheric extinction κ_a = (%.3g, %.3g, %.3g) /BU is rendered by a camera-ray haze "
                        "volume, the box '%s' around the camera and the cloud: Cycles renders somewhat slower, "
                        "a camera moved out of the box sees less haze (Apply again after a large move), and the "
                        "volume also acts inside the cloud (about +1 %% brightness there)"
                        % (*kappa, haze_box.NAME))
        mine = world.user_volume(scene)
        if mine:
            warnings.append(f"your World volume '{mine}' is unlinked while κ_a > 0 (kept in the World's nodes); "
                            "an Apply with κ_a = 0 links it again")
    return warnings


def read_applied(volume_obj, sun_obj, scene=None) -> dict:
    """The parameters currently in the scene, read back from the values Apply wrote
    (with ``scene``: κ_a from its World's Kappa node, zeros when there is none).
    c_in is the sun lamp's Color, its one source (the Emission Color follows it)."""
    chans = channels(volume_obj, sun_obj, scene)
    out = gather(chans, [ch.read() for ch in chans])
    if scene is not None and "kappa_a" not in out:
        out["kappa_a"] = (0.0, 0.0, 0.0)
    return out
