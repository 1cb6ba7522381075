"""The cloud's material: a Principled Volume wired so that Cycles renders the model.

Density = σ_t × the grid's ``density`` attribute (Cycles' own Density Attribute),
Color = (β, β, β), Absorption Color = black (so extinction = σ_t ρ and scattering =
β σ_t ρ), Anisotropy = g, Emission Color = c_in (driven by the sun lamp's Color:
:mod:`.sun`), Emission Strength = L_amb × ρ × (Is Camera Ray). Cycles does not
multiply volume emission by density, hence the Attribute → Multiply; the camera-ray
factor keeps the emission out of scattered paths, since the model's ambient term (eq. 5,
second integral) is emission seen directly, never re-scattered.

:func:`write_material` builds that wiring; the parameter values themselves are written
through :func:`.apply.channels`, the one list of what Apply writes.
"""
from __future__ import annotations

import bpy

from ..core.errors import CloudInverseError
from .nodes import (PREFIX, TAG, active_output, ensure_node_tree, input_socket, link, output_socket,
                    tagged, unlink)

#: roles of the material nodes whose inputs hold parameters (see apply.channels)
PRINCIPLED, AMBIENT = "Principled Volume", "Ambient"


def volume_material(obj):
    """The material Apply writes into: the object's first material, or a new one."""
    if obj.data.materials and obj.data.materials[0] is not None:
        return obj.data.materials[0]
    mat = bpy.data.materials.new(PREFIX + "Cloud")
    mat[TAG] = "material"
    nt = ensure_node_tree(mat)
    for n in list(nt.nodes):  # 5.x gives a Principled BSDF: ours to drop, nobody uses it
        if n.bl_idname != "ShaderNodeOutputMaterial":
            nt.nodes.remove(n)
    obj.data.materials.append(mat)
    return mat


def applied_material(obj):
    """The material an earlier Apply wrote into (reading never creates one)."""
    mats = getattr(obj.data, "materials", None)
    if not mats or mats[0] is None or mats[0].node_tree is None:
        raise CloudInverseError(f"nothing applied yet ('{obj.name}' has no material): Apply a candidate first")
    return mats[0]


def write_material(mat, grid: str = "density") -> None:
    """The Principled Volume and its emission chain, per the mapping above: nodes, links
    and the values no parameter changes. grid: the float grid the estimate read
    (``scene_io.density_grid_name``), which the density attribute names."""
    nt = ensure_node_tree(mat)
    out = active_output(nt, "ShaderNodeOutputMaterial")
    pv = tagged(nt, PRINCIPLED, "ShaderNodeVolumePrincipled", (out.location.x - 300, out.location.y - 300))
    attr = tagged(nt, "Density Attribute", "ShaderNodeAttribute", (pv.location.x - 600, pv.location.y - 300))
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = grid
    lp = tagged(nt, "Light Path", "ShaderNodeLightPath", (pv.location.x - 600, pv.location.y - 500))
    mul = tagged(nt, AMBIENT, "ShaderNodeMath", (pv.location.x - 400, pv.location.y - 300))
    mul.operation = "MULTIPLY"
    cam = tagged(nt, "Ambient Camera Only", "ShaderNodeMath", (pv.location.x - 200, pv.location.y - 350))
    cam.operation = "MULTIPLY"
    link(nt, output_socket(attr, "Fac"), mul.inputs[0])
    link(nt, mul.outputs[0], cam.inputs[0])
    link(nt, lp.outputs["Is Camera Ray"], cam.inputs[1])
    link(nt, cam.outputs[0], input_socket(pv, "Emission Strength"))
    input_socket(pv, "Absorption Color").default_value = (0.0, 0.0, 0.0, 1.0)
    input_socket(pv, "Blackbody Intensity").default_value = 0.0
    pv.inputs["Density Attribute"].default_value = grid
    link(nt, pv.outputs["Volume"], out.inputs["Volume"])
    # Cycles shades a Volume object's bounding box with any Surface shader (an opaque
    # box): unlink it; the user's nodes themselves stay in the tree.
    unlink(nt, out.inputs["Surface"])

