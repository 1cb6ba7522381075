"""How the background operators (Analyze Photo, Precompute, Estimate) run their work.

1. On the main thread, :func:`read_job_inputs` reads the scene and the panel into a
   :class:`JobInputs` (plain core data, settings already built) and validates them: a
   bad input is a one-line report and CANCELLED, before anything is written.
2. A :class:`core.job.Job` runs the pure-core work (``work_*``) in a worker thread, on
   that object alone: the worker never touches bpy.
3. ``Job.poll()`` brings progress and the result back to the main thread: from a modal
   timer in the UI (Esc cancels), or from a blocking pump in ``execute`` when Blender
   runs headless (``bpy.app.timers`` never fire in the bpy module). One code path.
4. :func:`store_result` (main thread) stores the result: the candidate list,
   thumbnails. A cancelled or failed job writes nothing.
"""
from __future__ import annotations

import dataclasses
import os
import time
import warnings
from typing import TYPE_CHECKING, Any

import bpy
import numpy as np

from ...core.errors import Cancelled, CloudInverseError
from ...core.io.vdb import VdbWarning
from ...core.job import CANCELLED, DONE, Job
from . import previews, session

if TYPE_CHECKING:  # core types, imported when a job starts
    from ...core.params import Ranges
    from ...core.photo import RegionSpec
    from ...core.pipeline import EstimateSettings
    from ...core.precompute import PrecomputeConfig
    from ...core.scene import Scene


@dataclasses.dataclass(frozen=True)
class JobInputs:
    """Everything a job's worker needs, read on the main thread (no bpy inside)."""
    scene: Scene | None = None                 # volume, camera (at the model's size), sun
    ranges: Ranges | None = None
    precompute: PrecomputeConfig | None = None
    backend: str = "auto"
    cache_dir: str | None = None               # None: the default cache folder
    photo: Any = None                          # a file path, or a core Photo Blender decoded
    region: RegionSpec | None = None           # where the sky is in the photo
    mask_method: str | None = None             # the cloud mask's classifier (None: the core's default)
    search: EstimateSettings | None = None
    first_look: bool = True                    # Estimate: quick first candidates (core.first_candidates)
    refine: bool = True                        # Estimate: Refine Best (core.refine)


# -- reading inputs (main thread) ---------------------------------------------------------

def _try_load(img) -> bool:
    try:
        img.reload()
        _ = img.pixels[0]
        return img.size[0] > 0
    except Exception:
        return False


def photo_input(img):
    """What core photo analysis accepts: the file on disk when there is one (full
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
    """The panel's sky-region inputs (mask, crop, horizon) as a core RegionSpec, in pixels
    of a photo of ``photo_size`` (height, width)."""
    from ...core.photo import RegionSpec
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


def precompute_config(s, ranges):
    from ...core.precompute import PrecomputeConfig
    return PrecomputeConfig(n_m=s.n_m, k_max=s.k_max if s.k_max > s.n_m else None, spp=s.samples or None,
                            path_factor=s.path_factor,
                            sigma_max=float(ranges.sigma_t[1]), g_range=tuple(float(x) for x in ranges.g),
                            seed=s.seed)


def search_settings(s, ranges):
    from ...core.pipeline import EstimateSettings
    from ...core.search.ga import GASettings
    return EstimateSettings(ranges=ranges, ga=GASettings(n_individuals=s.ga_size, n_max=s.ga_iterations),
                            seed=s.seed, top_k=s.top_k, plausible=s.plausible, starts=s.starts,
                            light=s.light)


def _model_scene(context, s):
    """The core Scene, its camera at the panel's share of the render resolution."""
    from .. import scene_io
    vol_name = s.volume_object.name if s.volume_object is not None else None
    sun_name = s.sun_object.name if s.sun_object is not None else None
    core_scene = scene_io.read_scene(context.scene, volume_name=vol_name, sun_name=sun_name)
    pct = s.resolution_percent / 100.0
    if pct == 1.0:
        return core_scene
    cam = core_scene.camera
    cam = dataclasses.replace(cam, width=max(8, int(round(cam.width * pct))),
                              height=max(6, int(round(cam.height * pct))))
    return dataclasses.replace(core_scene, camera=cam)


def read_job_inputs(context, photo: bool = True, scene: bool = True, search: bool = False) -> JobInputs:
    """What a job needs, as plain data; raises CloudInverseError on bad input."""
    from . import prefs
    s = context.scene.cloud_inverse
    kw = {}
    if scene:
        core_scene = _model_scene(context, s)
        ranges = s.ranges(core_scene.volume, core_scene.camera)
        p = prefs.get(context)
        kw.update(scene=core_scene, ranges=ranges, precompute=precompute_config(s, ranges),
                  backend=s.backend if s.backend != "auto" else (p.backend if p else "auto"),
                  cache_dir=(p.cache_dir if p and p.cache_dir else None))
        if search:
            kw["search"] = search_settings(s, ranges)
            kw["first_look"] = bool(s.first_look)
            kw["refine"] = bool(s.refine)
    if photo:
        img = s.photo
        kw.update(photo=photo_input(img),
                  region=region_spec(s, (int(img.size[1]), int(img.size[0])) if img is not None else None),
                  mask_method=s.mask_method)
    return JobInputs(**kw)


# -- pure work (worker thread: no bpy) ------------------------------------------------------

def _analyze(inp: JobInputs, progress):
    from ...core.photo import analyze_photo
    progress(0.0, "photo analysis")
    return analyze_photo(inp.photo, region=inp.region, method=inp.mask_method)


def work_analyze(inp: JobInputs):
    def fn(progress, cancel):
        a = _analyze(inp, progress)
        progress(1.0, "photo analysis")
        return {"analysis": a}
    return fn


def work_precompute(inp: JobInputs, lo: float = 0.0, hi: float = 1.0):
    def fn(progress, cancel):
        from ...core.precompute import cache
        sub = lambda f, st: progress(lo + (hi - lo) * f, st)
        pre = cache.cached_precompute(inp.scene, inp.precompute, backend=inp.backend,
                                      folder=inp.cache_dir, progress=sub, cancel=cancel)
        return {"pre": pre}
    return fn


def work_estimate(inp: JobInputs):
    """Analysis, precompute (a cache hit when nothing changed), search; when the full
    terms are not cached, a quick pass first whose candidates are published while the
    full precompute runs (core.first_candidates); with ``refine``, the full pass's
    candidates are published while Refine Best runs (core.refine)."""
    def fn(progress, cancel, publish):
        from ...core import first_candidates, refine
        a = _analyze(inp, progress)
        if cancel():
            raise Cancelled("estimate cancelled")
        share = REFINE_SHARE if inp.refine else 1.0
        res = first_candidates.estimate(inp.scene, inp.precompute, inp.search, a, backend=inp.backend,
                                        folder=inp.cache_dir, progress=lambda f, st: progress(share * f, st),
                                        cancel=cancel, publish=lambda r: publish({"analysis": a, **r}),
                                        quick=inp.first_look)
        if inp.refine:
            publish({"analysis": a, **res, "note": REFINE_NOTE})
            res["estimate"], _, _ = refine.refine_best(
                inp.scene, inp.precompute, res["pre"], res["estimate"], inp.search, a, backend=inp.backend,
                folder=inp.cache_dir, cancel=cancel,
                progress=lambda f, st: progress(share + (1 - share) * f, st))
        return {"analysis": a, **res}
    return fn


#: the share of Estimate's progress bar before Refine Best, and what the panel says
#: while it runs (the full pass's candidates shown)
REFINE_SHARE = 0.7
REFINE_NOTE = "Refining the best candidate (quiet precompute)…"
#: what the panel says over a quick pass's candidates
FIRST_LOOK_NOTE = "First look (quick precompute): refining…"


# -- results into Blender (main thread) -------------------------------------------------------

def store_result(context, res: dict) -> None:
    scene = context.scene
    s = scene.cloud_inverse
    ses = session.for_scene(scene)
    if "analysis" in res:
        a = res["analysis"]
        ses.analysis = a
        s.c_in = [float(x) for x in a.c_in]
        s.cloud_fraction = float(a.cloud_fraction)
    if "pre" in res:
        ses.pre = res["pre"]
    if "estimate" in res:
        est, pre = res["estimate"], res["pre"]
        ses.sky = res["sky"]
        ses.images = {c.rank: c.image for c in est.candidates}
        s.candidates.clear()
        for c in est.candidates:
            item = s.candidates.add()
            item.rank, item.O, item.k_max = c.rank, float(c.O), int(pre.k_max)
            item.prior = float(getattr(c, "prior", 0.0))
            item.refined = bool(getattr(c, "refined", False))
            item.structure = -1.0 if getattr(c, "structure", None) is None else float(c.structure)
            item.set_params(c.params)
        s.active_candidate = 0
        previews.set_thumbnails(scene, [(c.rank, c.image) for c in est.candidates])


def snapshot(context) -> dict:
    """What store_result overwrites, as plain data, so that a job that showed first
    candidates and then was cancelled or failed leaves the scene as it was."""
    scene = context.scene
    s, ses = scene.cloud_inverse, session.for_scene(scene)

    def props(item):
        return {p.identifier: (tuple(getattr(item, p.identifier)) if getattr(p, "is_array", False)
                               else getattr(item, p.identifier))
                for p in item.bl_rna.properties if not p.is_readonly and p.identifier != "name"}
    return {"candidates": [props(c) for c in s.candidates], "active": s.active_candidate,
            "c_in": tuple(s.c_in), "cloud_fraction": s.cloud_fraction,
            "session": (ses.analysis, ses.pre, ses.sky, dict(ses.images))}


def restore(context, snap: dict) -> None:
    """Undo store_result back to ``snapshot``'s state (thumbnails included)."""
    scene = context.scene
    s, ses = scene.cloud_inverse, session.for_scene(scene)
    s.candidates.clear()
    for d in snap["candidates"]:
        item = s.candidates.add()
        for k, v in d.items():
            setattr(item, k, v)
    s.active_candidate = snap["active"]
    s.c_in, s.cloud_fraction = snap["c_in"], snap["cloud_fraction"]
    ses.analysis, ses.pre, ses.sky, ses.images = snap["session"]
    previews.set_thumbnails(scene, sorted(ses.images.items()))


# -- the job-running operator base -------------------------------------------------------------

class JobOperator:
    """Mixin of the operators that run a job: subclasses define ``make_job(context) ->
    (fn, name)`` and may override ``finish``. Greyed out while any job runs."""

    # a finished job is an undo step of its own, so Ctrl+Z after Apply goes back to the
    # estimated scene (candidates, masks) rather than to before the estimate
    bl_options = {"REGISTER", "UNDO"}
    _timer = None
    _job = None
    _snap = None        # the scene before a partial result was shown (snapshot)
    _partials = 0

    @classmethod
    def poll(cls, context):
        if session.running_job() is not None:
            cls.poll_message_set("Cloud Inverse is running a job: wait for it or cancel it")
            return False
        return True

    def make_job(self, context):  # pragma: no cover - abstract
        raise NotImplementedError

    def finish(self, context, res):
        store_result(context, res)

    def _start(self, context) -> bool:
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", VdbWarning)
                fn, name = self.make_job(context)
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return False
        # the scene's notes (a grid other than 'density', lamps besides the sun, …)
        for note in dict.fromkeys(str(w.message) for w in caught if issubclass(w.category, VdbWarning)):
            self.report({"WARNING"}, note)
        ses = session.for_scene(context.scene)
        ses.job, ses.message, ses.partial_note = Job(fn, name=name).start(), "", ""
        self._job, self._snap, self._partials = ses.job, None, 0
        return True

    def _update(self, context) -> bool:
        """poll() the job (its progress is what the panel shows); True when finished.
        A partial result (first candidates) is shown at once; the scene as it was is
        kept to restore if the job does not finish."""
        job = self._job
        done = job.poll()
        if job.partials != self._partials:
            self._partials = job.partials
            ses = session.for_scene(context.scene)
            if self._snap is None:
                self._snap = snapshot(context)
            store_result(context, job.partial)
            ses.partial_note = job.partial.get("note", FIRST_LOOK_NOTE)
        if context.workspace is not None:
            try:
                context.workspace.status_text_set(f"Cloud Inverse: {job.stage} {100 * job.fraction:.0f}%"
                                                  if not done else None)
            except Exception:
                pass
        return done

    def _end(self, context):
        job, ses = self._job, session.for_scene(context.scene)
        ses.partial_note = ""
        if job.state != DONE and self._snap is not None:
            restore(context, self._snap)
        if job.state == DONE:
            try:
                self.finish(context, job.result)
            except CloudInverseError as e:
                if self._snap is not None:
                    restore(context, self._snap)
                ses.message = str(e)
                self.report({"ERROR"}, str(e))
                return {"CANCELLED"}
            ses.message = f"{job.name} done"
            self.report({"INFO"}, ses.message)
            return {"FINISHED"}
        ses.message = job.error or job.state.lower()
        if job.traceback:
            print(job.traceback)
        self.report({"WARNING"} if job.state == CANCELLED else {"ERROR"}, ses.message)
        return {"CANCELLED"}

    # headless and `bpy.ops.x()` from scripts: pump the same job to completion
    def execute(self, context):
        if not self._start(context):
            return {"CANCELLED"}
        while not self._update(context):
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

    def cancel(self, context):
        """Blender ends a modal operator without modal() (a file load, a closed window):
        stop the worker too; it writes nothing."""
        if self._job is not None:
            self._job.cancel()
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
