"""The sun lamp Apply writes, and the drivers that make it the one source of c_in.

Sun lamp: Strength = L_in, Color = c_in, angle 0 (a parallel light). The model has one
c_in for the sun and the ambient term, so the lamp's Color is its single source: three
drivers (no Python expression, so no auto-run needed) copy it into the cloud's Emission
Color, and an artist who recolours the sun by hand (paper Fig. 11a) recolours the ambient
glow too.
"""
from __future__ import annotations

import math

from mathutils import Vector

from .material import PRINCIPLED
from .nodes import TAG, applied_node, copy_driver, input_socket

#: name of the one variable of the drivers Apply puts on the Emission Color: it marks
#: them as ours (an F-curve has no custom properties), so a re-apply reuses them and a
#: user's own driver on the socket is left alone
SUN_VAR = TAG + "_sun"


def write_sun(sun_obj) -> None:
    """What Apply sets on the lamp besides its parameters: a parallel light (angle 0)."""
    sun_obj.data.angle = 0.0


def _is_our_driver(fc) -> bool:
    vs = fc.driver.variables
    return len(vs) == 1 and vs[0].name == SUN_VAR


def emission_colour_socket(nt):
    """The Principled Volume's Emission Color input (c_in, driven by the sun)."""
    return input_socket(applied_node(nt, PRINCIPLED), "Emission Color")


def drive_emission_colour(mat, sun_obj) -> list[str]:
    """Drive the Principled Volume's Emission Color channels 0..2 by the sun lamp's
    ``color[i]`` (AVERAGE of one SINGLE_PROP variable: a copy, evaluated by the depsgraph
    and so by Cycles at every frame). Returns warnings.

    Our drivers (variable :data:`SUN_VAR`) are reused and retargeted to this sun, never
    stacked; a channel the user drives themselves keeps their driver (with a warning:
    the ambient colour then need not follow the sun)."""
    nt = mat.node_tree
    sock = emission_colour_socket(nt)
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
        copy_driver(fc, SUN_VAR, "LIGHT", sun_obj.data, "color[%d]" % i)
    if user:
        return [f"the Emission Color of '{mat.name}' has your own driver on {'/'.join(user)}: left as it is, "
                "so the cloud's ambient colour there need not follow the sun's Color (the model assumes it does)"]
    return []


def direction_from_angles(azimuth_deg: float, elevation_deg: float):
    """The unit vector towards the sun (world, Z up): azimuth clockwise from +Y (north)
    towards +X (east), elevation above the XY plane, both in degrees."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return Vector((math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)))


def _rotation_path(sun_obj) -> str:
    return {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(
        sun_obj.rotation_mode, "rotation_euler")


def key_given_directions(scene, sun_obj, given: dict, other_frames) -> None:
    """Key the lamp to the given suns {frame: (azimuth, elevation) degrees}, keeping the
    direction it has at ``other_frames`` (the keys without a given sun): those frames
    are keyed first at the rotation the lamp has there now, or a lamp with no animation
    would take the given sun's rotation at every frame once keyed. The scene's frame
    is put back."""
    if not given:
        return
    path = _rotation_path(sun_obj)
    frame0, keep = scene.frame_current, {}
    try:
        for f in sorted(set(other_frames) - set(given)):   # read all first: a key changes the curve
            scene.frame_set(f)
            keep[f] = tuple(getattr(sun_obj, path))
    finally:
        scene.frame_set(frame0)
    for f, value in keep.items():
        setattr(sun_obj, path, value)
        sun_obj.keyframe_insert(path, frame=f)
    for f, (az, el) in given.items():
        key_direction(sun_obj, f, az, el)


def key_direction(sun_obj, frame: int, azimuth_deg: float, elevation_deg: float) -> None:
    """Point the sun lamp so that its light comes from (azimuth, elevation) and key its
    rotation at ``frame`` (a sun lamp shines along its local −Z). The lamp keeps its
    rotation mode; a quaternion or Euler key, whichever it uses."""
    to_sun = direction_from_angles(azimuth_deg, elevation_deg)
    q = (-to_sun).to_track_quat("-Z", "Y")
    if sun_obj.rotation_mode == "QUATERNION":
        sun_obj.rotation_quaternion = q
    elif sun_obj.rotation_mode == "AXIS_ANGLE":
        axis, angle = q.to_axis_angle()
        sun_obj.rotation_axis_angle = (angle, *axis)
    else:
        sun_obj.rotation_euler = q.to_euler(sun_obj.rotation_mode, sun_obj.rotation_euler)
    sun_obj.keyframe_insert(_rotation_path(sun_obj), frame=frame)

