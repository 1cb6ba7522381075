"""Composite into Photo (paper Fig. 14): the render becomes the photograph with its own
clouds removed and the synthetic cloud in front of its sky, behind its ground.

Built in Blender's compositor, so that any final render (F12, ``blender -b`` on a farm,
at any resolution) gives it:

* Cycles renders the cloud alone with ``film_transparent``: premultiplied RGB and
  alpha = 1 − transmittance through the cloud (with κ_a > 0 the render stays opaque,
  over the World's sky, which in the sky region is the plate: one alpha cannot carry
  the haze's per-channel transmittance);
* two packed images from core/photo/plate.py: the clean plate (linear float EXR) and
  the ground matte (Non-Color, 1 outside the photo's sky region), stored at the scene's
  render size (100 %; area-averaged from the photo once, or the photo's own pixels when
  the sizes match: core.photo.plate.plate_size), each through a Scale node (Render
  Size, Stretch, bilinear): the same pixels when the render keeps that size, a bilinear
  resize when the artist renders another (a percentage preview, a new resolution);
* Alpha Over (premultiplied) puts the render over the plate, and a Mix whose factor is
  the ground matte brings the plate back over the ground:
  ``out = cloud_rgb·(1 − ground) + plate·(1 − alpha·(1 − ground))``.

Why the compositor and not the World: a World (or a holdout) could show the photo to
camera rays, but a holdout of the ground would need geometry shaped like the photo's
ground, and the World's image passes through Cycles' pixel filter and sampling noise;
the compositor works on the final pixels exactly and costs nothing in the render.

Blender 5.x keeps the compositor in a node group (``scene.compositing_node_group``, the
first image input of its active Group Output is the result); 4.2 in ``scene.node_tree``
with ``use_nodes`` and a Composite node. Either way the nodes are tagged (nodes.TAG),
inserted between the output and what fed it (the user's own nodes stay and keep
working: their result is the foreground), found again by a second :func:`enable` (no
duplicates), and removed by :func:`disable`, which restores what :data:`STATE` (a scene
custom property: on the scene, so undo and save keep it with the nodes) remembers:
film_transparent, use_compositing, 4.2's use_nodes, 5.x's node group, the output's feed.
"""
from __future__ import annotations

import contextlib
import warnings

import bpy
import numpy as np

from ..core.errors import CloudInverseError
from . import images
from .nodes import IS_5X, TAG, find, input_socket, link, output_socket, tagged

STATE = TAG + "_composite"
PLATE_IMAGE = images.PREFIX + "Clean Plate"
MATTE_IMAGE = images.PREFIX + "Ground Matte"
GROUP_NAME = images.PREFIX + "Composite"
#: roles of the compositor nodes this module creates
RENDER, PLATE, MATTE = "Composite Render", "Composite Plate", "Composite Matte"
PLATE_SCALE, MATTE_SCALE, OVER, HOLDOUT = ("Composite Plate Scale", "Composite Matte Scale", "Composite Over",
                                           "Composite Ground Holdout")
ROLES = (RENDER, PLATE, MATTE, PLATE_SCALE, MATTE_SCALE, OVER, HOLDOUT)


@contextlib.contextmanager
def _quiet():
    """5.x flags compositing_node_group and use_nodes for removal in 6.0: they are the API
    that exists now, so the warnings say nothing the user can act on."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


def _group(scene):
    with _quiet():
        return scene.compositing_node_group


def _set_group(scene, ng) -> None:
    with _quiet():
        scene.compositing_node_group = ng


def _output_5x(ng):
    """The first image input of ``ng``'s active Group Output (made when missing)."""
    if not any(i.item_type == "SOCKET" and i.in_out == "OUTPUT" for i in ng.interface.items_tree):
        ng.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    outs = [n for n in ng.nodes if n.bl_idname == "NodeGroupOutput"]
    out = next((n for n in outs if n.is_active_output), outs[0] if outs else None)
    if out is None:
        out = tagged(ng, "Composite Output", "NodeGroupOutput", (600, 0))
    return next(s for s in out.inputs if s.identifier != "__extend__")


def _tree(scene):
    """(the scene's compositor node tree, the input socket whose image is the render's
    result), made when the scene has none (5.x: our own group; 4.2: use_nodes)."""
    if IS_5X:
        ng = _group(scene)
        if ng is None:
            ng = bpy.data.node_groups.new(GROUP_NAME, "CompositorNodeTree")
            ng[TAG] = "group"
            _set_group(scene, ng)
        return ng, _output_5x(ng)
    if not scene.use_nodes or scene.node_tree is None:
        scene.use_nodes = True   # 4.2 makes its default tree: Render Layers → Composite
    return scene.node_tree, _output_42(scene.node_tree)


def _output_42(nt):
    outs = [n for n in nt.nodes if n.bl_idname == "CompositorNodeComposite"]
    out = next((n for n in outs if getattr(n, "is_active_output", False)), outs[0] if outs else None)
    if out is None:
        out = tagged(nt, "Composite Output", "CompositorNodeComposite", (600, 0))
    return out.inputs["Image"]


def is_enabled(scene) -> bool:
    """True when :func:`enable` set the composite up in ``scene`` (and no disable since)."""
    return scene.get(STATE) is not None


def _remember(scene, out_socket) -> None:
    """Record, once (the first enable), what enable changes, for :func:`disable`."""
    if scene.get(STATE) is not None:
        return
    feed = next((l.from_socket for l in out_socket.links if l.from_node.get(TAG) is None), None)
    rec = {"film_transparent": bool(scene.render.film_transparent),
           "use_compositing": bool(scene.render.use_compositing),
           "feed_node": feed.node.name if feed is not None else "",
           "feed_socket": feed.identifier if feed is not None else ""}
    scene[STATE] = rec


def _arrays(source):
    """(plate (H, W, 3) float32 linear, matte (H, W) float32) from a (plate, matte) pair."""
    plate, matte = (np.asarray(a, np.float32) for a in source)
    if plate.ndim != 3 or plate.shape[2] < 3 or matte.shape != plate.shape[:2]:
        raise CloudInverseError(f"composite: plate {plate.shape} and matte {matte.shape} must be (H, W, 3) "
                                "and (H, W)")
    return plate[..., :3], matte


def images_for(analysis, frame: tuple[int, int] | None = None):
    """(plate (h, w, 3) float32 linear, matte (h, w) float32) for renders of ``frame``
    (width, height) px (core.photo.plate.plate_size: the frame's size when it fits in
    the photo's, else the photo's own)."""
    from ..core.photo import plate as core_plate
    size = core_plate.plate_size(analysis, frame)
    return core_plate.clean_plate(analysis, size), core_plate.ground_matte(analysis, size)


def _image_node(nt, role, image, loc):
    n = tagged(nt, role, "CompositorNodeImage", loc)
    n.image = image
    return n


def _scale(nt, role, loc):
    """A Scale node to the render size, stretched (the World stretches the sky the same way)."""
    n = tagged(nt, role, "CompositorNodeScale", loc)
    if IS_5X:
        input_socket(n, "Type").default_value = "Render Size"
        input_socket(n, "Frame Type").default_value = "Stretch"
        # bilinear, as 4.2's only choice: the same result in both, exact area averages at
        # 50 % previews (Anisotropic blurs ~1 px more, Bicubic rings on the ground's edges)
        input_socket(n, "Interpolation").default_value = "Bilinear"
        for ax in ("Extension X", "Extension Y"):
            input_socket(n, ax).default_value = "Extend"
    else:
        n.space = "RENDER_SIZE"
        n.frame_method = "STRETCH"
    return n


def enable(scene, source=None) -> list[str]:
    """Set the composite up in ``scene``; returns warnings (κ_a > 0: :func:`_kappa_warning`).

    source: a core PhotoAnalysis (the plate and matte are made from it for the scene's
    render size at 100 %, :func:`images_for`), a (plate (H, W, 3) float32 linear, matte (H, W)
    float32 in [0, 1]) pair, or None: the images an earlier enable packed (a file
    reopened without its analysis). Idempotent; the user's compositor nodes stay.
    CloudInverseError when source is None and no plate was packed before.
    """
    if source is None:
        plate_img, matte_img = bpy.data.images.get(PLATE_IMAGE), bpy.data.images.get(MATTE_IMAGE)
        if plate_img is None or matte_img is None:
            raise CloudInverseError("Composite into Photo needs the photo analysis: run Analyze Photo (or Estimate) "
                                    "first")
    else:
        if not isinstance(source, tuple):   # sized for the full (100 %) render: F12 on a farm
            source = images_for(source, (scene.render.resolution_x, scene.render.resolution_y))
        plate, matte = _arrays(source)
        plate_img = images.sky_to_image(plate, PLATE_IMAGE)
        matte_img = images.matte_to_image(matte, MATTE_IMAGE)
    had_group = IS_5X and _group(scene) is not None
    had_nodes = (not IS_5X) and bool(scene.use_nodes)
    nt, out = _tree(scene)
    _remember(scene, out)
    rec = scene[STATE]
    if IS_5X and "group" not in rec:
        rec["group"] = "" if not had_group else _group(scene).name
    if not IS_5X and "use_nodes" not in rec:
        rec["use_nodes"] = had_nodes
    x, y = out.node.location.x - 900, out.node.location.y
    fg = _feed(scene, nt, out, (x - 200, y + 200))
    plate_n = _image_node(nt, PLATE, plate_img, (x - 200, y - 100))
    matte_n = _image_node(nt, MATTE, matte_img, (x - 200, y - 400))
    ps = _scale(nt, PLATE_SCALE, (x + 100, y - 100))
    ms = _scale(nt, MATTE_SCALE, (x + 100, y - 400))
    link(nt, plate_n.outputs["Image"], input_socket(ps, "Image"))
    link(nt, matte_n.outputs["Image"], input_socket(ms, "Image"))
    over = tagged(nt, OVER, "CompositorNodeAlphaOver", (x + 400, y + 100))
    hold = tagged(nt, HOLDOUT, "ShaderNodeMix" if IS_5X else "CompositorNodeMixRGB", (x + 650, y))
    if IS_5X:
        input_socket(over, "Fac").default_value = 1.0
        input_socket(over, "Type").default_value = "Over"
        input_socket(over, "Straight Alpha").default_value = False  # Cycles' render is premultiplied
        link(nt, ps.outputs["Image"], input_socket(over, "Background"))
        link(nt, fg, input_socket(over, "Foreground"))
        hold.data_type, hold.blend_type, hold.clamp_factor = "RGBA", "MIX", True
        link(nt, ms.outputs["Image"], input_socket(hold, "Factor_Float"))
        link(nt, over.outputs["Image"], input_socket(hold, "A_Color"))
        link(nt, ps.outputs["Image"], input_socket(hold, "B_Color"))
        result = output_socket(hold, "Result_Color")
    else:
        over.use_premultiply = False   # the foreground is premultiplied (Cycles' render)
        over.premul = 0.0
        over.inputs["Fac"].default_value = 1.0
        link(nt, ps.outputs["Image"], input_socket(over, "Image"))
        link(nt, fg, input_socket(over, "Image_001"))
        hold.blend_type, hold.use_alpha, hold.use_clamp = "MIX", False, False
        link(nt, ms.outputs["Image"], input_socket(hold, "Fac"))
        link(nt, over.outputs["Image"], input_socket(hold, "Image"))
        link(nt, ps.outputs["Image"], input_socket(hold, "Image_001"))
        result = hold.outputs["Image"]
    link(nt, result, out)
    # With haze the render stays opaque: a clear-sky ray through the haze box is partly
    # absorbed per channel, and Alpha Over's one alpha would tint the sky (κ_a (0, 0.06, 0)
    # turned a sunset's sky green). Opaque, eq. 3 gives exactly the World's sky there,
    # which in the sky region is the plate (the fill where the photo had clouds, the
    # photo elsewhere), and the matte still brings the photo's ground back over it.
    scene.render.film_transparent = not _has_haze(scene)
    scene.render.use_compositing = True
    return _kappa_warning(scene)


def _has_haze(scene) -> bool:
    """κ_a > 0 in the World's Kappa node (world.write_atmosphere)."""
    from . import world
    kn = world.kappa_node(scene)
    return kn is not None and any(kn.inputs[i].default_value > 0 for i in world.KAPPA_SOCKETS)


def _kappa_warning(scene) -> list[str]:
    """κ_a > 0: the composite renders opaque (:func:`enable`), so the sky region is the
    World's sky as Cycles renders it, through its pixel filter and the haze volume's
    sampling noise, rather than the plate's exact pixels."""
    if not _has_haze(scene):
        return []
    return ["Composite into Photo with haze (κ_a > 0): the sky region is rendered (the World's sky, which is the "
            "photo's clear sky and the fill behind its clouds) through Cycles' pixel filter and sampling noise "
            "rather than copied from the photo; a candidate with κ_a = 0 composites the photo's own pixels"]


def _feed(scene, nt, out, loc):
    """The image the composite puts in front: what fed the output before the first
    enable (the user's own result, by default the Render Layers), else our Render Layers."""
    rec = scene[STATE]
    node = nt.nodes.get(str(rec.get("feed_node", "")))
    if node is not None and node.get(TAG) is None:
        sock = next((s for s in node.outputs if s.identifier == str(rec.get("feed_socket", ""))), None)
        if sock is not None:
            return sock
    rl = tagged(nt, RENDER, "CompositorNodeRLayers", loc)
    rl.scene = scene
    return rl.outputs["Image"]


def disable(scene) -> bool:
    """Take the composite out of ``scene``: our nodes and images removed, the output fed
    as before, film_transparent, use_compositing (and 4.2's use_nodes, 5.x's node group)
    as they were. Returns False when it was not enabled (nothing changed)."""
    raw = scene.get(STATE)
    if raw is None:
        return False
    rec = {k: (v if isinstance(v, (bool, int, float)) else str(v)) for k, v in raw.items()}
    del scene[STATE]
    nt = _group(scene) if IS_5X else scene.node_tree
    if nt is not None:
        out = (_output_5x(nt) if IS_5X else _output_42(nt))
        ours = [n for n in nt.nodes if n.get(TAG) in ROLES]
        for l in list(out.links):
            if l.from_node.get(TAG) in ROLES:
                nt.links.remove(l)
        feed = nt.nodes.get(rec.get("feed_node", ""))
        sock = None if feed is None else next((s for s in feed.outputs if s.identifier == rec.get("feed_socket")),
                                                None)
        if sock is not None and not out.is_linked:
            nt.links.new(sock, out)
        for n in ours:
            nt.nodes.remove(n)
    if IS_5X and nt is not None and nt.get(TAG) == "group" and not rec.get("group"):
        _drop_group(scene, nt)
    if not IS_5X and "use_nodes" in rec:
        scene.use_nodes = bool(rec["use_nodes"])
    scene.render.film_transparent = bool(rec["film_transparent"])
    scene.render.use_compositing = bool(rec["use_compositing"])
    for name in (PLATE_IMAGE, MATTE_IMAGE):
        img = bpy.data.images.get(name)
        if img is not None and img.users == 0:
            bpy.data.images.remove(img)
    return True


def _drop_group(scene, ng) -> None:
    """Remove our own compositor group and the scene effect that holds it (5.x), unless
    the user has put nodes of their own in it since."""
    if any(n.get(TAG) is None for n in ng.nodes):
        return
    for eff in list(getattr(scene, "compositor_effects", ())):
        if eff.node_group == ng:
            scene.compositor_effects.remove(eff)
    if _group(scene) == ng:
        _set_group(scene, None)
    if ng.users == 0:
        bpy.data.node_groups.remove(ng)


def compositor_nodes(scene) -> dict:
    """{role: node} of the composite's nodes in ``scene``'s compositor (tests, reports)."""
    nt = _group(scene) if IS_5X else scene.node_tree
    return {} if nt is None else {r: n for r in ROLES if (n := find(nt, r)) is not None}
