"""The 3D viewport sidebar tab "Cloud Inverse": inputs, settings, progress, candidates."""
from __future__ import annotations

import bpy

from . import previews, session
from .props import LABELS


class CLOUDINVERSE_UL_candidates(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        ic = previews.icon_id(context.scene, item.rank)
        row = layout.row(align=True)
        if ic:
            row.label(text="", icon_value=ic)
        # the histogram's O and the structure distance side by side: they can disagree
        row.label(text=f"#{item.rank}  difference {item.O:.3f}"
                       + (f"  structure {item.structure:.3f}" if item.structure >= 0 else "")
                       + ("  refined" if item.refined else ""))
        row.label(text=f"{LABELS['sigma_t']} {item.sigma_t:.3g}  {LABELS['beta']} {item.beta:.2f}  "
                       f"{LABELS['g']} {item.g:.2f}")


class _Panel:
    """The tab's panels: each draws into one column, from the scene's settings."""
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Cloud Inverse"

    def draw(self, context):
        self.draw_settings(context, self.layout.column(), context.scene.cloud_inverse)

    def draw_settings(self, context, col, s):  # pragma: no cover - abstract
        raise NotImplementedError


class CLOUDINVERSE_PT_main(_Panel, bpy.types.Panel):
    bl_idname = "CLOUDINVERSE_PT_main"
    bl_label = "Cloud Inverse"

    def draw_settings(self, context, col, s):
        col.prop(s, "volume_object")
        col.prop(s, "sun_object")
        col.template_ID(s, "photo", open="image.open")
        col.prop(s, "mask")
        col.prop(s, "use_crop")
        if s.use_crop:
            col.prop(s, "crop")
        col.prop(s, "horizon")
        col.prop(s, "mask_method")
        row = col.row(align=True)
        row.operator("cloud_inverse.analyze_photo", icon="IMAGE_DATA")
        row.operator("cloud_inverse.precompute", icon="PHYSICS")
        col.operator("cloud_inverse.estimate", icon="VIEWZOOM")
        if s.cloud_fraction > 0:
            row = col.row()
            row.label(text=f"cloud {100 * s.cloud_fraction:.0f}% of the photo")
            row.prop(s, "c_in", text="")
        ses = session.for_scene(context.scene)
        if ses.running:
            col.progress(factor=ses.progress, type="BAR", text=f"{ses.stage} {100 * ses.progress:.0f}%")
            col.operator("cloud_inverse.cancel", icon="CANCEL")
        elif ses.message:
            col.label(text=ses.message)


class CLOUDINVERSE_PT_settings(_Panel, bpy.types.Panel):
    bl_label = "Settings"
    bl_parent_id = "CLOUDINVERSE_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw_settings(self, context, col, s):
        col.prop(s, "auto_ranges")
        for k in ("range_L_in", "range_g", "range_sigma_t", "range_beta", "range_L_amb", "range_kappa_a"):
            row = col.row()
            row.enabled = not (s.auto_ranges and k in ("range_sigma_t", "range_kappa_a"))
            row.prop(s, k)
        col.separator()
        for k in ("ga_size", "ga_iterations", "starts", "seed", "top_k", "plausible", "light",
                  "first_look", "refine", "backend", "resolution_percent", "samples", "path_factor", "n_m", "k_max"):
            col.prop(s, k)


class CLOUDINVERSE_PT_candidates(_Panel, bpy.types.Panel):
    bl_label = "Candidates"
    bl_parent_id = "CLOUDINVERSE_PT_main"

    def draw_settings(self, context, col, s):
        if not len(s.candidates):
            col.label(text="Run Estimate to get candidates")
            return
        note = session.for_scene(context.scene).partial_note
        if note:
            col.label(text=note, icon="TIME")
        col.template_list("CLOUDINVERSE_UL_candidates", "", s, "candidates", s, "active_candidate", rows=3)
        c = s.active()
        if c is None:
            return
        ic = previews.icon_id(context.scene, c.rank)
        if ic:
            col.template_icon(icon_value=ic, scale=6.0)
        box = col.box()
        box.label(text=f"Difference from the photo: {c.O:.4f} (colours)")
        if c.structure >= 0:
            box.label(text=f"Structure difference: {c.structure:.3f} (contrast, edges, light and shade)")
        if c.prior > 0:
            box.label(text=f"Unlike a real cloud: {c.prior:.2f} (albedo, anisotropy)")
        for k in ("L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a", "c_in"):
            box.prop(c, k)
        row = col.row(align=True)
        row.operator("cloud_inverse.apply_candidate", icon="CHECKMARK").index = s.active_candidate
        row.operator("cloud_inverse.keyframe_candidate", icon="KEY_HLT").index = s.active_candidate
        col.prop(s, "composite")   # read by Apply (and Keyframe): operators._composite_step


class CLOUDINVERSE_UL_keys(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.label(text=f"frame {item.frame}", icon="KEYFRAME_HLT" if item.status == "ok" else
                  "ERROR" if item.status == "failed" else "KEYFRAME")
        row.label(text=item.photo.name if item.photo else "(no photo)")
        if item.status == "ok":
            row.label(text=f"difference {item.chosen.O:.3f}")


class CLOUDINVERSE_PT_sequence(_Panel, bpy.types.Panel):
    """Keys of a sunset sequence: one photograph per frame (ui/sequence_ops.py)."""
    bl_label = "Sequence"
    bl_parent_id = "CLOUDINVERSE_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw_settings(self, context, col, s):
        row = col.row()
        row.template_list("CLOUDINVERSE_UL_keys", "", s, "keys", s, "active_key", rows=3)
        side = row.column(align=True)
        side.operator("cloud_inverse.key_add", icon="ADD", text="")
        side.operator("cloud_inverse.key_remove", icon="REMOVE", text="")
        if 0 <= s.active_key < len(s.keys):
            k = s.keys[s.active_key]
            col.prop(k, "photo")
            row = col.row(align=True)
            row.prop(k, "use_sun")
            sub = row.row(align=True)
            sub.active = k.use_sun
            sub.prop(k, "sun_azimuth")
            sub.prop(k, "sun_elevation")
            if k.reason:
                col.label(text=k.reason)
        col.prop(s, "margin")
        col.prop(s, "interpolation")
        row = col.row(align=True)
        row.operator("cloud_inverse.estimate_sequence", icon="VIEWZOOM")
        row.operator("cloud_inverse.apply_sequence", icon="KEY_HLT")


classes = (CLOUDINVERSE_UL_candidates, CLOUDINVERSE_PT_main, CLOUDINVERSE_PT_settings, CLOUDINVERSE_PT_candidates,
           CLOUDINVERSE_UL_keys, CLOUDINVERSE_PT_sequence)

register, unregister = bpy.utils.register_classes_factory(classes)
