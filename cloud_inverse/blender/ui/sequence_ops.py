"""The panel's keyed sequence (issue 14): Add Key (the current frame and the chosen
photo), Remove Key, Estimate Sequence (a background job: every key's analysis,
precompute and search, then the coherent choice, core/search/sequence.py) and Apply
Sequence (blender/sequence.py: keys at every key frame, the skies blended).

The keys' scenes are read on the main thread (the frame set to each key in turn, then
put back); the worker gets one plain JobInputs per key and never touches bpy. A key
whose photo fails analysis is marked failed with its reason, the others still run.
"""
from __future__ import annotations

import dataclasses

import bpy

from ...core.errors import Cancelled, CloudInverseError
from . import session
from .jobs import JobOperator, photo_input, read_job_inputs, region_spec


def _sorted_insert(keys, frame: int, photo):
    """Add a key to the collection, kept in frame order; CloudInverseError on a frame
    that already has one."""
    if any(k.frame == frame for k in keys):
        raise CloudInverseError(f"frame {frame} already has a key: one photograph per frame (remove it first)")
    k = keys.add()
    k.frame, k.photo = frame, photo
    order = sorted(range(len(keys)), key=lambda i: keys[i].frame)
    # move the new key (last) to its place
    keys.move(len(keys) - 1, order.index(len(keys) - 1))
    return order.index(len(keys) - 1)


class CLOUDINVERSE_OT_key_add(bpy.types.Operator):
    """Add a key at the current frame with the chosen photograph"""
    bl_idname = "cloud_inverse.key_add"
    bl_label = "Add Key"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        s = context.scene.cloud_inverse
        try:
            if s.photo is None:
                raise CloudInverseError("no photograph chosen: pick the photo of this key first")
            s.active_key = _sorted_insert(s.keys, context.scene.frame_current, s.photo)
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        return {"FINISHED"}


class CLOUDINVERSE_OT_key_remove(bpy.types.Operator):
    """Remove the selected key"""
    bl_idname = "cloud_inverse.key_remove"
    bl_label = "Remove Key"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        s = context.scene.cloud_inverse
        return 0 <= s.active_key < len(s.keys)

    def execute(self, context):
        s = context.scene.cloud_inverse
        s.keys.remove(s.active_key)
        s.active_key = max(0, min(s.active_key, len(s.keys) - 1))
        return {"FINISHED"}


def read_key_inputs(context) -> list:
    """[(frame, JobInputs or None, reason)] for every key, read at its frame on the main
    thread (the scene's frame is put back; a key with a given sun keys the lamp first).
    A key whose photo cannot be read gets None and the reason; a scene that cannot be
    read at all raises."""
    scene, s = context.scene, context.scene.cloud_inverse
    if not len(s.keys):
        raise CloudInverseError("no keys: add one per photograph (Add Key at its frame)")
    given = [k for k in s.keys if k.use_sun]
    if given:   # keyed on the lamp first (as estimate --key F:P@AZ,EL), so each frame reads its own
        from .. import scene_io, sun
        lamp = s.sun_object or scene_io.find_sun_object(scene)
        sun.key_given_directions(scene, lamp, {k.frame: (k.sun_azimuth, k.sun_elevation) for k in given},
                                 [k.frame for k in s.keys if not k.use_sun])
    frame0, out = scene.frame_current, []
    try:
        for k in s.keys:
            scene.frame_set(k.frame)
            base = read_job_inputs(context, photo=False, search=True)
            try:
                img = k.photo
                inp = dataclasses.replace(base, photo=photo_input(img), mask_method=s.mask_method,
                                          region=region_spec(s, (int(img.size[1]), int(img.size[0]))))
                out.append((k.frame, inp, None))
            except CloudInverseError as e:
                out.append((k.frame, None, str(e)))
    finally:
        scene.frame_set(frame0)
    return out


def work_sequence(keys, margin: float):
    """The worker: each key's analysis, precompute and search, then the choice. Returns
    {"keys": [{"frame", "reason", "analysis", "pre", "estimate", "sky", "ranges"}…],
    "choice": SequenceChoice}."""
    def fn(progress, cancel):
        from ...core.pipeline import estimate
        from ...core.precompute import cache
        from ...core.photo import analyze_photo
        from ...core.search import sequence
        n, res = len(keys), []
        for i, (frame, inp, reason) in enumerate(keys):
            r = {"frame": frame, "reason": reason}
            res.append(r)
            if inp is None:
                continue
            lo, span = i / n, 1.0 / n

            def sub(f, st, lo=lo, span=span, frame=frame):
                progress(lo + span * f, f"key {frame}: {st or 'search'}")
            try:
                sub(0.0, "photo analysis")
                a = analyze_photo(inp.photo, region=inp.region, method=inp.mask_method)
                pre = cache.cached_precompute(inp.scene, inp.precompute, backend=inp.backend, folder=inp.cache_dir,
                                              progress=lambda f, st: sub(0.05 + 0.65 * f, st), cancel=cancel)
                cam = inp.scene.camera
                sky = a.sky_for_frame(cam.height, cam.width)
                est = estimate(pre, inp.search, target_hist=a.histogram, c_in=a.c_in, sky=sky,
                               light_stats=a.light_stats(), progress=lambda f, st: sub(0.7 + 0.3 * f, st), cancel=cancel)
            except Cancelled:
                raise
            except CloudInverseError as e:
                r["reason"] = str(e)
                continue
            r.update(analysis=a, pre=pre, estimate=est, sky=sky, ranges=inp.ranges)
        ok = [r for r in res if "estimate" in r]
        if not ok:
            raise CloudInverseError("no key could be estimated: " +
                                    "; ".join(f"frame {r['frame']}: {r['reason']}" for r in res))
        choice = sequence.choose_sequence(
            [[(c.O, c.params) for c in r["estimate"].candidates] if "estimate" in r else None for r in res],
            sequence.union_ranges(r["ranges"] for r in ok), margin=margin)
        progress(1.0, "sequence chosen")
        return {"keys": res, "choice": choice}
    return fn


class CLOUDINVERSE_OT_estimate_sequence(JobOperator, bpy.types.Operator):
    """Estimate every key (its own photo, and the sun and camera at its frame), then choose
    the sets that vary least from key to key within the O margin"""
    bl_idname = "cloud_inverse.estimate_sequence"
    bl_label = "Estimate Sequence"

    def make_job(self, context):
        s = context.scene.cloud_inverse
        return work_sequence(read_key_inputs(context), s.margin), "estimate sequence"

    def finish(self, context, res):
        s, ses = context.scene.cloud_inverse, session.for_scene(context.scene)
        by_frame = {r["frame"]: (r, kc) for r, kc in zip(res["keys"], res["choice"].keys)}
        ses.sequence = {}
        for k in s.keys:
            r, kc = by_frame.get(k.frame, (None, None))
            if r is None or "estimate" not in r:
                k.status, k.reason = "failed", (r or {}).get("reason") or "not estimated"
                continue
            c = r["estimate"].candidates[kc.index]
            k.status, k.reason, k.best_O = "ok", kc.reason, float(kc.best_O)
            k.chosen.rank, k.chosen.O, k.chosen.k_max = c.rank, float(c.O), int(r["pre"].k_max)
            k.chosen.prior = float(c.prior)
            k.chosen.set_params(c.params)
            ses.sequence[k.frame] = {"sky": r["sky"], "pre": r["pre"]}


class CLOUDINVERSE_OT_apply_sequence(bpy.types.Operator):
    """Keyframe every key's chosen set at its frame and blend the keys' skies (the sun's
    rotation stays as animated)"""
    bl_idname = "cloud_inverse.apply_sequence"
    bl_label = "Apply Sequence"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not any(k.status == "ok" for k in context.scene.cloud_inverse.keys):
            cls.poll_message_set("Run Estimate Sequence first")
            return False
        return True

    def execute(self, context):
        from ...core.model.haze import haze_effect
        from .. import sequence
        from .operators import _targets
        s, ses = context.scene.cloud_inverse, session.for_scene(context.scene)
        seq = getattr(ses, "sequence", None) or {}
        try:
            keys = []
            for k in s.keys:
                if k.status != "ok":
                    continue
                p, got = k.chosen.params(), seq.get(k.frame)
                sky = got["sky"] if got else None    # a file opened later: no sky kept, black
                try:
                    haze = haze_effect(got["pre"], p, sky) if got else None
                except ValueError:   # no model image at hand: κ_a written as it is
                    haze = None
                keys.append(sequence.Key(k.frame, p, k.chosen.k_max, sky, haze))
            vol, sun = _targets(context)
            warns = sequence.apply_sequence(context.scene, vol, sun, keys, interpolation=s.interpolation)
        except CloudInverseError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        for w in warns:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"keyed {len(keys)} sets at frames {', '.join(str(k.frame) for k in keys)}")
        return {"FINISHED"}


classes = (CLOUDINVERSE_OT_key_add, CLOUDINVERSE_OT_key_remove, CLOUDINVERSE_OT_estimate_sequence,
           CLOUDINVERSE_OT_apply_sequence)

register, unregister = bpy.utils.register_classes_factory(classes)
