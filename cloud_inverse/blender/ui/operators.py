"""Operators: Analyze Photo, Precompute, Estimate (background jobs: :mod:`.jobs`),
Cancel, and Apply / Keyframe a candidate.

Each ``poll()`` greys its button out while the panel's state makes it pointless: no job
operator while a job runs, Cancel while none does, Apply and Keyframe until a candidate
is selected. Bad input (no volume, no sun, no photo, an unreadable file) is reported by
``execute`` in one line, with nothing written.
"""
from __future__ import annotations

import bpy
from bpy.props import IntProperty

from ...core.errors import CloudInverseError
from .. import apply as bl_apply
from .. import keyframes
from . import session
from .jobs import JobOperator, read_job_inputs, work_analyze, work_estimate, work_precompute


class CLOUDINVERSE_OT_analyze_photo(JobOperator, bpy.types.Operator):
    """Find the clouds, the sky behind them and the light colour in the photograph"""
    bl_idname = "cloud_inverse.analyze_photo"
    bl_label = "Analyze Photo"

    def make_job(self, context):
        return work_analyze(read_job_inputs(context, scene=False)), "photo analysis"


class CLOUDINVERSE_OT_precompute(JobOperator, bpy.types.Operator):
    """Precompute the per-pixel light transport terms for the volume, camera and sun"""
    bl_idname = "cloud_inverse.precompute"
    bl_label = "Precompute"

    def make_job(self, context):
        return work_precompute(read_job_inputs(context, photo=False)), "precompute"


class CLOUDINVERSE_OT_estimate(JobOperator, bpy.types.Operator):
    """Search the rendering parameters that match the photograph (precomputes first when
    the cached terms are stale)"""
    bl_idname = "cloud_inverse.estimate"
    bl_label = "Estimate"

    def make_job(self, context):
        return work_estimate(read_job_inputs(context, search=True)), "estimate"


class CLOUDINVERSE_OT_cancel(bpy.types.Operator):
    """Stop the running Cloud Inverse job (the scene stays as it was)"""
    bl_idname = "cloud_inverse.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        if session.running_job() is None:
            cls.poll_message_set("Nothing is running")
            return False
        return True

    def execute(self, context):
        session.running_job().cancel()
        return {"FINISHED"}


def _targets(context):
    from .. import scene_io
    s = context.scene.cloud_inverse
    vol = s.volume_object or scene_io.find_volume_object(context.scene)
    sun = s.sun_object or scene_io.find_sun_object(context.scene)
    return vol, sun


def _sky_for_render(context):
    """The analysis sky at the render resolution, or None (black sky)."""
    from .. import scene_io
    ses = session.for_scene(context.scene)
    if ses.analysis is None:
        return ses.sky
    w, h = scene_io.render_size(context.scene)
    return ses.analysis.sky_for_frame(h, w)


def _haze(context, params):
    """κ_a's largest change to the candidate's model image (display values, Apply's
    ``haze``), or None without this session's precompute and sky (a file opened later:
    κ_a is then written as it is)."""
    ses = session.for_scene(context.scene)
    if ses.pre is None or ses.sky is None:
        return None
    from ...core.model.haze import haze_effect
    try:
        return haze_effect(ses.pre, params, ses.sky)
    except ValueError:   # a sky of another size than the precompute: no model image
        return None


def _composite_source(context):
    """What Composite into Photo will be made from (the session's photo analysis, or
    None: the images an earlier Apply packed); CloudInverseError when the box is checked
    and there is neither. Unchecked: None."""
    from .. import composite
    s, ses = context.scene.cloud_inverse, session.for_scene(context.scene)
    if not s.composite or ses.analysis is not None:
        return ses.analysis if s.composite else None
    if bpy.data.images.get(composite.PLATE_IMAGE) is None:
        raise CloudInverseError("Composite into Photo needs the photo analysis of this session: run Analyze Photo "
                                "(or Estimate), then Apply again")
    return None


def _composite_step(context, source) -> list[str]:
    """After the candidate is written: set Composite into Photo up (box checked) or take
    it out (unchecked, when an earlier Apply set it up); the photo-vs-camera aspect
    warning (core.photo.plate.aspect_note) whenever the analysis is at hand."""
    from ...core.photo.plate import aspect_note
    from .. import composite, scene_io
    scene, warns = context.scene, []
    if scene.cloud_inverse.composite:
        warns += composite.enable(scene, source)
    else:
        composite.disable(scene)
    an = session.for_scene(scene).analysis
    if an is not None:
        r = scene.render
        note = aspect_note(an.photo.full_size, scene_io.render_size(scene), r.pixel_aspect_x / r.pixel_aspect_y)
        if note:
            warns.append(note)
    return warns


class _CandidateOperator:
    """Mixin of Apply and Keyframe: write candidate ``index`` (-1: the selected one) into
    the scene; one undo step. Greyed out until a candidate is selected."""
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Candidate", default=-1, description="Index in the list (-1: the selected one)")
    keys_after = False   # Keyframe keys what Apply wrote: keyframed channels are no warning then

    @classmethod
    def poll(cls, context):
        s = context.scene.cloud_inverse
        if not len(s.candidates):
            cls.poll_message_set("No candidates yet: run Estimate first")
            return False
        if s.active() is None:
            cls.poll_message_set("Select a candidate in the list")
            return False
        return True

    def candidate(self, context):
        s = context.scene.cloud_inverse
        i = s.active_candidate if self.index < 0 else self.index
        if not 0 <= i < len(s.candidates):
            raise CloudInverseError(f"no candidate {i + 1} (there are {len(s.candidates)})")
        return s.candidates[i]

    def after_apply(self, context, c, vol, sun) -> str:
        """What to do once the candidate is in the scene; returns the INFO report."""
        return f"applied candidate {c.rank} (O = {c.O:.3f})"

    def execute(self, context):
        try:
            c = self.candidate(context)
            vol, sun = _targets(context)
            source = _composite_source(context)   # checked before anything is written
            p = c.params()
            warns = bl_apply.apply_candidate(context.scene, vol, sun, p, c.k_max, _sky_for_render(context),
                                             haze=_haze(context, p), keying=self.keys_after)
            warns += _composite_step(context, source)
            info = self.after_apply(context, c, vol, sun)
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        for w in warns:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, info)
        return {"FINISHED"}


class CLOUDINVERSE_OT_apply_candidate(_CandidateOperator, bpy.types.Operator):
    """Write the candidate into the scene: Principled Volume, sun, world and Cycles settings"""
    bl_idname = "cloud_inverse.apply_candidate"
    bl_label = "Apply"


class CLOUDINVERSE_OT_keyframe_candidate(_CandidateOperator, bpy.types.Operator):
    """Apply the candidate and keyframe every parameter it sets at the current frame"""
    bl_idname = "cloud_inverse.keyframe_candidate"
    bl_label = "Keyframe"

    frame: IntProperty(name="Frame", default=-1, description="-1: the current frame")
    keys_after = True

    def after_apply(self, context, c, vol, sun) -> str:
        f = context.scene.frame_current if self.frame < 0 else self.frame
        n = keyframes.keyframe_applied(context.scene, vol, sun, f)
        return f"keyframed candidate {c.rank} at frame {f} ({n} channels)"


classes = (CLOUDINVERSE_OT_analyze_photo, CLOUDINVERSE_OT_precompute, CLOUDINVERSE_OT_estimate,
           CLOUDINVERSE_OT_cancel, CLOUDINVERSE_OT_apply_candidate, CLOUDINVERSE_OT_keyframe_candidate)

register, unregister = bpy.utils.register_classes_factory(classes)
