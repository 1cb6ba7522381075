"""Operators: analyse photo, precompute, estimate, apply / keyframe candidate, cancel.

Every job-running operator works the same way:

1. ``gather`` (main thread) reads the scene into plain core inputs and validates them:
   a bad input is a one-line report and CANCELLED, before anything is written.
2. A :class:`core.job.Job` runs the pure-core work in a worker thread (no bpy there).
3. ``Job.poll()`` brings progress and the result back to the main thread: from a modal
   timer in the UI (Esc cancels), or from a blocking pump in ``execute`` when Blender
   runs headless (``bpy.app.timers`` never fire in the bpy module). One code path.
4. ``finish`` (main thread) stores the result: the candidate list, thumbnails. A
   cancelled or failed job writes nothing.
"""
from __future__ import annotations

import dataclasses
import os

import bpy
import numpy as np
from bpy.props import BoolProperty, IntProperty

from ...core.errors import Cancelled, CloudInverseError
from ...core.job import CANCELLED, DONE, Job
from .. import apply as bl_apply
from .. import keyframes
from . import previews
from .props import session

#: the running job, one at a time (the worker threads share the 2 CPU cores anyway)
_RUNNING: dict = {"job": None, "scene": None}


# -- reading inputs (main thread) ---------------------------------------------------------

def _settings(context):
    return context.scene.cloud_inverse


def _prefs(context):
    from . import prefs
    return prefs.get(context)


def _try_load(img) -> bool:
    try:
        img.reload()
        _ = img.pixels[0]
        return img.size[0] > 0
    except Exception:
        return False


def photo_input(img):
    """What core.photo.analyze_photo accepts: the file on disk when there is one (full
    fidelity), else the image as Blender decoded it (blender/images.py: EXR included)."""
    if img is None:
        raise CloudInverseError("no photograph chosen: pick an image in the Cloud Inverse panel")
    if img.source == "FILE" and img.packed_file is None and img.filepath:
        path = bpy.path.abspath(img.filepath, library=img.library)
        if not os.path.isfile(path):
            raise CloudInverseError(f"photo '{img.name}': file not found: {path}")
        if not path.lower().endswith((".exr", ".hdr")):
            return path
    if not img.has_data and not _try_load(img):
        raise CloudInverseError(f"photo '{img.name}' could not be loaded (unreadable image)")
    from .. import images
    return images.image_to_photo(img)


def region_spec(s, photo_size=None):
    from ...core.photo.sky_region import RegionSpec
    mask = None
    if s.mask is not None:
        from .. import images
        if not s.mask.has_data and not _try_load(s.mask):
            raise CloudInverseError(f"sky mask '{s.mask.name}' could not be loaded")
        mask = images.image_to_mask(s.mask).astype(np.float32)
    crop = horizon = None
    if photo_size is not None:
        h, w = photo_size
        if s.use_crop:
            x0, y0, x1, y1 = s.crop
            if not (x1 > x0 and y1 > y0):
                raise CloudInverseError("the crop rectangle is empty: x1 must exceed x0 and y1 exceed y0")
            crop = (int(x0 * w), int(y0 * h), int(np.ceil(x1 * w)), int(np.ceil(y1 * h)))
        if s.horizon >= 0:
            horizon = float(s.horizon * h)
    return RegionSpec(crop=crop, horizon=horizon, mask=mask)


def _photo_size(img):
    return (int(img.size[1]), int(img.size[0])) if img is not None else None


def read_inputs(context, need_photo=True, need_scene=True) -> dict:
    """Everything a job needs, as plain data; raises CloudInverseError on bad input."""
    from .. import scene_io
    scene = context.scene
    s = _settings(context)
    out = {}
    if need_scene:
        vol_name = s.volume_object.name if s.volume_object is not None else None
        sun_name = s.sun_object.name if s.sun_object is not None else None
        core_scene = scene_io.read_scene(scene, volume_name=vol_name, sun_name=sun_name)
        cam = core_scene.camera
        pct = s.resolution_percent / 100.0
        if pct != 1.0:
            cam = dataclasses.replace(cam, width=max(8, int(round(cam.width * pct))),
                                      height=max(6, int(round(cam.height * pct))))
            core_scene = dataclasses.replace(core_scene, camera=cam)
        out["scene"] = core_scene
        out["ranges"] = s.ranges(core_scene.volume, core_scene.camera)
        out["config"] = precompute_config(s, out["ranges"])
        prefs = _prefs(context)
        out["backend"] = s.backend if s.backend != "auto" else (prefs.backend if prefs else "auto")
        out["cache_dir"] = (prefs.cache_dir if prefs and prefs.cache_dir else None)
    if need_photo:
        out["photo"] = photo_input(s.photo)
        out["region"] = region_spec(s, _photo_size(s.photo))
    return out


def precompute_config(s, ranges):
    from ...core.precompute.engine import PrecomputeConfig
    return PrecomputeConfig(n_m=s.n_m, k_max=s.k_max if s.k_max > s.n_m else None, spp=s.samples or None,
                            sigma_max=float(ranges.sigma_t[1]), g_range=tuple(float(x) for x in ranges.g),
                            seed=s.seed)


# -- pure work (worker thread: no bpy) ------------------------------------------------------

def work_analyse(inp):
    def fn(progress, cancel):
        from ...core.photo.analysis import analyze_photo
        progress(0.0, "photo analysis")
        a = analyze_photo(inp["photo"], region=inp["region"])
        progress(1.0, "photo analysis")
        return {"analysis": a}
    return fn


def work_precompute(inp, lo=0.0, hi=1.0):
    def fn(progress, cancel):
        from ...core.precompute import cache
        sub = lambda f, st: progress(lo + (hi - lo) * f, st)
        pre = cache.cached_precompute(inp["scene"], inp["config"], backend=inp["backend"],
                                      folder=inp["cache_dir"], progress=sub, cancel=cancel)
        return {"pre": pre}
    return fn


def work_estimate(inp, analysis=None, settings_kw=None):
    """Analysis (unless given), precompute (cache hit when nothing changed), search."""
    def fn(progress, cancel):
        from ...core.photo.analysis import analyze_photo
        from ...core.pipeline import EstimateSettings, estimate
        from ...core.search.ga import GASettings
        a = analysis
        if a is None:
            progress(0.0, "photo analysis")
            a = analyze_photo(inp["photo"], region=inp["region"])
        if cancel():
            raise Cancelled("estimate cancelled")
        pre = work_precompute(inp, 0.05, 0.7)(progress, cancel)["pre"]
        kw = dict(settings_kw or {})
        ga = GASettings(n_individuals=kw.pop("ga_size", 20), n_max=kw.pop("ga_iterations", 100))
        st = EstimateSettings(ranges=inp["ranges"], ga=ga, **kw)
        cam = inp["scene"].camera
        sky = a.sky_for_frame(cam.height, cam.width)
        sub = lambda f, stg: progress(0.7 + 0.3 * f, stg or "search")
        est = estimate(pre, st, target_hist=a.histogram, c_in=a.c_in, sky=sky, progress=sub, cancel=cancel)
        return {"analysis": a, "pre": pre, "estimate": est, "sky": sky}
    return fn


# -- results into Blender (main thread) -------------------------------------------------------

def store_result(context, res: dict) -> None:
    scene = context.scene
    s = _settings(context)
    ses = session(scene)
    if "analysis" in res:
        a = res["analysis"]
        ses["analysis"] = a
        s.c_in = [float(x) for x in a.c_in]
        s.cloud_fraction = float(a.cloud_fraction)
    if "pre" in res:
        ses["pre"] = res["pre"]
    if "estimate" in res:
        est, pre = res["estimate"], res["pre"]
        ses["sky"] = res["sky"]
        ses["images"] = {c.rank: c.image for c in est.candidates}
        s.candidates.clear()
        for c in est.candidates:
            item = s.candidates.add()
            item.rank, item.O, item.k_max = c.rank, float(c.O), int(pre.k_max)
            item.set_params(c.params)
        s.active_candidate = 0
        previews.set_thumbnails(scene, [(c.rank, c.image) for c in est.candidates])


# -- the job-running operator base -------------------------------------------------------------

class _JobOperator:
    """Mixin: subclasses define make_job(context) -> (fn, name) and may override finish."""

    # a finished job is an undo step of its own, so Ctrl+Z after Apply goes back to the
    # estimated scene (candidates, masks) rather than to before the estimate
    bl_options = {"REGISTER", "UNDO"}
    _timer = None
    _job = None

    def make_job(self, context):  # pragma: no cover - abstract
        raise NotImplementedError

    def finish(self, context, res):
        store_result(context, res)

    def _start(self, context):
        if _RUNNING["job"] is not None and not _RUNNING["job"].finished:
            self.report({"ERROR"}, "Cloud Inverse is already running a job: wait or cancel it")
            return False
        try:
            fn, name = self.make_job(context)
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return False
        s = _settings(context)
        s.running, s.progress, s.stage, s.message = True, 0.0, "starting", ""
        self._job = Job(fn, name=name).start()
        _RUNNING["job"], _RUNNING["scene"] = self._job, context.scene.name
        return True

    def _update(self, context) -> bool:
        """poll() the job and mirror progress into the props; True when finished."""
        job = self._job
        done = job.poll()
        s = _settings(context)
        s.progress, s.stage = job.fraction, job.stage
        if context.workspace is not None:
            try:
                context.workspace.status_text_set(f"Cloud Inverse: {job.stage} {100 * job.fraction:.0f}%"
                                                  if not done else None)
            except Exception:
                pass
        return done

    def _end(self, context):
        job = self._job
        s = _settings(context)
        s.running = False
        _RUNNING["job"] = None
        if job.state == DONE:
            try:
                self.finish(context, job.result)
            except CloudInverseError as e:
                s.message = str(e)
                self.report({"ERROR"}, str(e))
                return {"CANCELLED"}
            s.message = f"{job.name} done"
            for w in getattr(self, "_warnings", []):
                self.report({"WARNING"}, w)
            self.report({"INFO"}, s.message)
            return {"FINISHED"}
        s.message = job.error or job.state.lower()
        if job.traceback:
            print(job.traceback)
        self.report({"WARNING"} if job.state == CANCELLED else {"ERROR"}, s.message)
        return {"CANCELLED"}

    # headless and `bpy.ops.x()` from scripts: pump the same job to completion
    def execute(self, context):
        if not self._start(context):
            return {"CANCELLED"}
        while not self._update(context):
            import time
            time.sleep(0.05)
        return self._end(context)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._job.cancel()
        if event.type != "TIMER" and event.type != "ESC":
            return {"PASS_THROUGH"}
        if not self._update(context):
            for area in context.screen.areas if context.screen else ():
                if area.type == "VIEW_3D":
                    area.tag_redraw()
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        return self._end(context)


def _ga_kw(s):
    return {"ga_size": s.ga_size, "ga_iterations": s.ga_iterations, "seed": s.seed, "top_k": s.top_k}


class CLOUDINVERSE_OT_analyse_photo(_JobOperator, bpy.types.Operator):
    """Find the clouds, the sky behind them and the light colour in the photograph"""
    bl_idname = "cloud_inverse.analyse_photo"
    bl_label = "Analyse Photo"

    def make_job(self, context):
        return work_analyse(read_inputs(context, need_scene=False)), "photo analysis"


class CLOUDINVERSE_OT_precompute(_JobOperator, bpy.types.Operator):
    """Precompute the per-pixel light transport terms for the volume, camera and sun"""
    bl_idname = "cloud_inverse.precompute"
    bl_label = "Precompute"

    def make_job(self, context):
        return work_precompute(read_inputs(context, need_photo=False)), "precompute"


class CLOUDINVERSE_OT_estimate(_JobOperator, bpy.types.Operator):
    """Search the rendering parameters that match the photograph (precomputes first when
    the cached terms are stale)"""
    bl_idname = "cloud_inverse.estimate"
    bl_label = "Estimate"

    def make_job(self, context):
        s = _settings(context)
        inp = read_inputs(context)
        return work_estimate(inp, None, _ga_kw(s)), "estimate"


class CLOUDINVERSE_OT_cancel(bpy.types.Operator):
    """Stop the running Cloud Inverse job (the scene stays as it was)"""
    bl_idname = "cloud_inverse.cancel"
    bl_label = "Cancel"

    def execute(self, context):
        job = _RUNNING["job"]
        if job is None or job.finished:
            self.report({"INFO"}, "nothing is running")
            return {"CANCELLED"}
        job.cancel()
        return {"FINISHED"}


def _candidate(context, index):
    s = _settings(context)
    if not len(s.candidates):
        raise CloudInverseError("no candidates yet: run Estimate first")
    i = s.active_candidate if index < 0 else index
    if not 0 <= i < len(s.candidates):
        raise CloudInverseError(f"no candidate {i + 1} (there are {len(s.candidates)})")
    return s.candidates[i]


def _targets(context):
    from .. import scene_io
    s = _settings(context)
    vol = s.volume_object or scene_io.find_volume_object(context.scene)
    sun = s.sun_object or scene_io.find_sun_object(context.scene)
    return vol, sun


def _sky_for_render(context):
    """The analysis sky at the render resolution, or None (black sky)."""
    from .. import scene_io
    ses = session(context.scene)
    a = ses.get("analysis")
    if a is None:
        return ses.get("sky")
    w, h = scene_io.render_size(context.scene)
    return a.sky_for_frame(h, w)


class CLOUDINVERSE_OT_apply_candidate(bpy.types.Operator):
    """Write the candidate into the scene: Principled Volume, sun, world and Cycles settings"""
    bl_idname = "cloud_inverse.apply_candidate"
    bl_label = "Apply"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Candidate", default=-1, description="Index in the list (-1: the active one)")

    def execute(self, context):
        try:
            c = _candidate(context, self.index)
            vol, sun = _targets(context)
            bl_apply.check_targets(context.scene, vol, sun)
            warns = bl_apply.apply_candidate(context.scene, vol, sun, c.params(), c.k_max, _sky_for_render(context))
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        for w in warns:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"applied candidate {c.rank} (O = {c.O:.3f})")
        return {"FINISHED"}


class CLOUDINVERSE_OT_keyframe_candidate(bpy.types.Operator):
    """Apply the candidate and keyframe every parameter it sets at the current frame"""
    bl_idname = "cloud_inverse.keyframe_candidate"
    bl_label = "Keyframe"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Candidate", default=-1)
    frame: IntProperty(name="Frame", default=-1, description="-1: the current frame")

    def execute(self, context):
        try:
            c = _candidate(context, self.index)
            vol, sun = _targets(context)
            bl_apply.check_targets(context.scene, vol, sun)
            bl_apply.apply_candidate(context.scene, vol, sun, c.params(), c.k_max, _sky_for_render(context))
            f = context.scene.frame_current if self.frame < 0 else self.frame
            n = keyframes.keyframe_applied(context.scene, vol, sun, f)
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"keyframed candidate {c.rank} at frame {f} ({n} channels)")
        return {"FINISHED"}


classes = (CLOUDINVERSE_OT_analyse_photo, CLOUDINVERSE_OT_precompute, CLOUDINVERSE_OT_estimate,
           CLOUDINVERSE_OT_cancel, CLOUDINVERSE_OT_apply_candidate, CLOUDINVERSE_OT_keyframe_candidate)


def register():
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    job = _RUNNING["job"]
    if job is not None:
        job.cancel()
    _RUNNING["job"] = None
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
