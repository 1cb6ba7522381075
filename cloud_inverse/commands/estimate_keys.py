"""``estimate --blend S.blend --key FRAME:PHOTO[@AZ,EL] [--key …] --out DIR [--apply]``:
a keyed sunset sequence (issue 14, paper §6 Figs. 13, 15).

A key's sun is the lamp's evaluated direction at its frame (the artist's animation), or
given: ``@AZ,EL`` after the photo, degrees (blender/sun.py: azimuth clockwise from +Y
towards +X, elevation above the XY plane, where the light comes from), which keys the
lamp's rotation at that frame first. For each key, in frame order: the scene at that
frame (the sun lamp's evaluated direction, the camera), its own precompute (cached by camera and sun, so a rerun re-uses
every key already computed), its photograph's analysis and the search, keeping its
candidates. Then the coherent choice between keys (core/search/sequence.py: the least
variation of σ_t, β, g among each key's candidates within ``--margin`` of its best), and
DIR/result.json with one entry per key (frame, photo, sun direction, its best O, the
chosen O and parameters, the reason) and each key's candidate images in DIR/key_FRAME/.
Unless ``--no-refine``, each key's chosen set is then imaged and scored on its own quiet
precompute (core/refine.py, no polish: the choice stays as made; its candidate entry
``refined``, the key's ``refine``), so its PNG is what Cycles renders at that frame.
``--apply`` keys the chosen sets at their frames and blends the keys' skies
(blender/sequence.py), saved as DIR/applied.blend.

Bad input: two keys on one frame, or a malformed key, is a one-line error; a key whose
photo fails analysis (or whose scene cannot be estimated) is reported in result.json and
the others still run (all failing is an error); a sun that is not animated gives one
direction for all keys, said once; a key outside the scene's frame range is warned
about and still keyed.
"""
from __future__ import annotations

import dataclasses
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from ..core.errors import CloudInverseError
from . import common

#: what a run writes into DIR besides the key folders (a rerun removes them first)
OUTPUTS = ("result.json", "applied.blend")
KEY_DIR = "key_{frame}"


def _sun_suffix(photo: str):
    """'PHOTO@AZ,EL' → ('PHOTO', (az, el) degrees); a photo without such a suffix → (photo,
    None). Only two numbers after the last '@' make a suffix (a path may hold an '@')."""
    head, sep, tail = photo.rpartition("@")
    parts = tail.split(",")
    if not sep or len(parts) != 2:
        return photo, None
    try:
        az, el = (float(v) for v in parts)
    except ValueError:
        return photo, None
    if not (np.isfinite(az) and np.isfinite(el) and -90.0 <= el <= 90.0):
        raise CloudInverseError(f"a key's sun wants @AZIMUTH,ELEVATION in degrees, elevation in [-90, 90], "
                                f"got '@{tail}'")
    return head, (az, el)


def parse_keys(specs) -> list[tuple[int, str, tuple | None]]:
    """['FRAME:PHOTO[@AZ,EL]', …] → [(frame, photo path, sun (azimuth, elevation) degrees
    or None)] sorted by frame; CloudInverseError for a malformed key or two keys on one
    frame. The frame is what precedes the first ':' (a photo path may hold colons); the
    sun is given by two numbers after a final '@' (blender/sun.py's azimuth and elevation)."""
    keys, seen = [], {}
    for s in specs:
        frame, sep, photo = str(s).partition(":")
        try:
            f = int(frame.strip())
        except ValueError:
            f = None
        photo, sun = _sun_suffix(photo)
        if not sep or f is None or not photo:
            raise CloudInverseError("--key wants FRAME:PHOTO[@AZIMUTH,ELEVATION] (a whole frame number, a colon, "
                                    f"a photo, optionally the sun in degrees), got '{s}'")
        if f in seen:
            raise CloudInverseError(f"two keys on frame {f} ({seen[f]} and {photo}): one photograph per frame")
        seen[f] = photo
        keys.append((f, photo, sun))
    return sorted(keys, key=lambda k: k[0])


def run(args, model_size) -> int:
    """Check the inputs, read every key's scene and photo, then estimate and write.
    model_size: estimate.model_size, the single-photo command's resolution rule."""
    from ..core.photo import analyze_photo
    from ..core.photo.plate import aspect_note
    bpy = common.require_bpy("estimate")
    from ..blender import scene_io
    t0 = time.perf_counter()
    if args.composite:
        raise CloudInverseError("--composite takes one photograph (--photo), not a keyed sequence (--key)")
    keys = parse_keys(args.key)
    blend = common.require_file(args.blend, "scene")
    out = Path(args.out)
    scene = common.open_scene_for_estimate(bpy, blend, out, _own_outputs, [blend, *(p for _, p, _ in keys)],
                                           args.cache)
    # what every key needs, checked once (one error rather than one per key)
    scene_io.camera_from_scene(scene)
    sun_ob = scene_io.find_sun_object(scene, args.sun)
    vol_ob = scene_io.find_volume_object(scene, args.object)
    notes: list[str] = []
    lo, hi = scene.frame_start, scene.frame_end
    outside = [f for f, _, _ in keys if not lo <= f <= hi]
    if outside:
        notes.append(f"key frame(s) {', '.join(map(str, outside))} outside the scene's frame range {lo}–{hi}: "
                     "keyed anyway")

    given = [(f, sun) for f, _, sun in keys if sun is not None]
    if given:   # keyed on the lamp first, so each frame below reads its own direction
        from ..blender import sun as bl_sun
        bl_sun.key_given_directions(scene, sun_ob, dict(given), [f for f, _, sun in keys if sun is None])
        notes.append(f"the sun lamp '{sun_ob.name}' is keyed to the given direction at frame(s) "
                     f"{', '.join(str(f) for f, _ in given)}")
    entries, frame0 = [], scene.frame_current   # put back after the keys (applied.blend keeps it)
    for f, photo, sun in keys:
        e = {"frame": f, "photo": photo, "status": "ok", "reason": None, "timings": {},
             "sun_given": None if sun is None else list(sun)}
        entries.append(e)
        t = time.perf_counter()
        try:
            scene.frame_set(f)
            with warnings.catch_warnings(record=True):
                warnings.simplefilter("always")
                cs = scene_io.read_scene(scene, volume_name=args.object, sun_name=args.sun)
            for n in cs.meta.get("warnings", []):
                if n not in notes:
                    notes.append(n)
            W, H = model_size(cs.camera.width, cs.camera.height, args.width)
            if (cs.camera.width, cs.camera.height) != (W, H):
                cs = dataclasses.replace(cs, camera=dataclasses.replace(cs.camera, width=W, height=H))
            e["scene"], e["size"] = cs, (W, H)
            e["sun_direction"] = [float(x) for x in cs.sun.direction]
            e["timings"]["read_scene_s"] = time.perf_counter() - t
            common.require_file(photo, "photo")
            t = time.perf_counter()
            a = analyze_photo(photo, n_levels=args.levels, method=args.method)
            e["timings"]["analyze_s"] = time.perf_counter() - t
            r = scene.render
            note = aspect_note(a.photo.full_size, scene_io.render_size(scene), r.pixel_aspect_x / r.pixel_aspect_y)
            if note:
                a.warnings.append(note)
            e["analysis"] = a
        except CloudInverseError as err:
            e["status"], e["reason"] = "failed", str(err)
    scene.frame_set(frame0)
    ok = [e for e in entries if e["status"] == "ok"]
    dirs = [e["sun_direction"] for e in entries if "sun_direction" in e]
    sun_animated = len(dirs) < 2 or not np.allclose(dirs, dirs[0], atol=1e-9)
    if not sun_animated:
        notes.append(f"the sun lamp '{sun_ob.name}' is not animated: one sun direction for all {len(dirs)} keys "
                     "(animate its rotation for a sun that moves)")
    for n in notes:
        print(f"warning: {n}", file=sys.stderr)
    for e in entries:
        for w in (e["analysis"].warnings if "analysis" in e else []):
            print(f"warning: key {e['frame']}: {w}", file=sys.stderr)
        if e["status"] == "failed":
            print(f"warning: key {e['frame']} failed: {e['reason']}", file=sys.stderr)
    if not ok:
        raise CloudInverseError("no key could be estimated: " +
                                "; ".join(f"frame {e['frame']}: {e['reason']}" for e in entries))

    created = common.make_out_dir(out)
    _remove_previous_outputs(out)
    try:
        with common.quiet_compiler():
            return _estimate_and_write(args, scene, vol_ob, sun_ob, entries, notes, sun_animated, out, blend, t0)
    except BaseException:
        common.remove_empty(created)
        raise


def _estimate_and_write(args, scene, vol_ob, sun_ob, entries, notes, sun_animated, out, blend, t0) -> int:
    """Precompute and search every usable key, choose the sequence, write DIR."""
    import bpy
    from ..core.search import sequence
    n_ok = sum(e["status"] == "ok" for e in entries)
    done = 0
    for e in entries:
        if e["status"] != "ok":
            continue
        done += 1
        try:
            pre, settings, sky, est, t_run = common.precompute_and_search(
                args, e["scene"], e["analysis"], e["size"], warn_prefix=f"key {e['frame']}: ",
                refine=False)   # the coherent choice reads every key's candidates on one model
            e["timings"].update(t_run)
        except CloudInverseError as err:
            e["status"], e["reason"] = "failed", str(err)
            print(f"warning: key {e['frame']} failed: {err}", file=sys.stderr)
            continue
        e.update(pre=pre, ranges=settings.ranges, sky=sky, est=est, settings=settings)
        print(f"key {done}/{n_ok} (frame {e['frame']}): {pre.n_pixels} cloud pixels, precompute "
              f"{t_run['precompute_s']:.1f} s{' (cached)' if t_run['precompute_cached'] else ''}, "
              f"best O {min(c.O for c in est.candidates):.4f}", flush=True)
    usable = [e for e in entries if e["status"] == "ok"]
    if not usable:
        raise CloudInverseError("no key could be estimated: " +
                                "; ".join(f"frame {e['frame']}: {e['reason']}" for e in entries))

    choice = sequence.choose_sequence(
        [[(c.O, c.params) for c in e["est"].candidates] if e["status"] == "ok" else None for e in entries],
        sequence.union_ranges(e["ranges"] for e in usable), margin=args.margin)
    if not args.no_refine:
        # each key's chosen set imaged and scored on its own quiet terms, not moved: the
        # choice stays the coherent one (core/refine.py)
        for e, kc in zip(entries, choice.keys):
            if e["status"] == "ok" and kc.index is not None:
                e["est"], e["refine"] = common.refine_chosen(args, e["scene"], common.precompute_config(args),
                                                             e["pre"], e["est"], e["settings"], e["analysis"],
                                                             index=kc.index, budget=0)
                e["timings"]["refine_s"] = e["refine"]["seconds"]
    result_keys = []
    for e, kc in zip(entries, choice.keys):
        result_keys.append(_key_entry(e, kc, out))
    result = {"keys": result_keys,
              "sequence": {**{k: v for k, v in choice.to_dict().items() if k != "keys"},
                           "sun_animated": sun_animated, "interpolation": args.interpolation},
              "warnings": notes,
              "search": {"optimizer": args.optimizer, "seed": args.seed, "objective": args.objective,
                         "plausible": not args.no_plausible, "top_k": args.top_k,
                         "light": getattr(args, "light", "best"), "starts": getattr(args, "starts", 2)},
              "model": {"blend": str(blend)}, "timings": {}}
    if args.apply:
        from ..blender import sequence as bl_seq
        t = time.perf_counter()
        from ..core.model.haze import haze_effect
        keys = []
        for e, kc in zip(entries, choice.keys):
            if e["status"] == "ok":
                p = e["est"].candidates[kc.index].params
                keys.append(bl_seq.Key(e["frame"], p, e["pre"].k_max, e["sky"], haze_effect(e["pre"], p, e["sky"])))
        warns = bl_seq.apply_sequence(scene, vol_ob, sun_ob, keys, interpolation=args.interpolation)
        path = out / "applied.blend"
        with common.quiet_stdout():
            bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()), copy=True)
        for w in warns:
            print(f"warning: apply: {w}", file=sys.stderr)
        result["applied"] = {"blend": str(path), "frames": [k.frame for k in keys], "warnings": warns}
        result["timings"]["apply_s"] = time.perf_counter() - t
    tm = result["timings"]
    for name in ("read_scene_s", "analyze_s", "precompute_s", "estimate_s", "refine_s"):
        tm[name] = sum(e["timings"].get(name, 0.0) for e in entries)
    tm["total_s"] = time.perf_counter() - t0
    common.write_json(out / "result.json", result)
    for k in result_keys:
        c = k.get("chosen")
        print(f"frame {k['frame']}: " + (f"O {k['chosen_O']:.4f} (best {k['best_O']:.4f})"
                                         + (f", {c['O']:.4f} on its own quiet terms" if c["refined"] else "")
                                         + f" — {k['reason']}" if c else f"failed — {k['reason']}"))
    print(f"wrote {out / 'result.json'} ({len(usable)} of {len(entries)} keys"
          f"{', applied.blend' if args.apply else ''})")
    return 0


def _key_entry(e, kc, out: Path) -> dict:
    """One key of result.json (writing its candidate images into DIR/key_FRAME/)."""
    d = {"frame": e["frame"], "photo": e["photo"], "status": e["status"],
         "sun_direction": e.get("sun_direction"), "sun_given": e["sun_given"], "timings": e["timings"]}
    if e["status"] != "ok":
        d["reason"] = e["reason"]
        if "analysis" in e:
            d["analysis"] = e["analysis"].report()
        return d
    folder = out / KEY_DIR.format(frame=e["frame"])
    folder.mkdir(exist_ok=True)
    cands = common.write_candidates(out, e["est"].candidates, folder.name)
    chosen = cands[kc.index]
    W, H = e["size"]
    d.update({"best_O": kc.best_O, "chosen": chosen, "chosen_O": kc.O, "given_up_O": kc.given_up,
              "reason": kc.reason, "n_within_margin": kc.n_eligible, "candidates": cands,
              "refine": e.get("refine"),
              "analysis": e["analysis"].report(),
              "model": {"width": W, "height": H, "cloud_pixels": e["pre"].n_pixels, "k_max": e["pre"].k_max},
              "ranges": e["ranges"].to_dict()})
    return d


def _own_outputs(out: Path) -> list[Path]:
    return [*(out / n for n in OUTPUTS), *out.glob("key_*/candidate_[0-9][0-9].png")]


def _remove_previous_outputs(out: Path) -> None:
    """Remove what an earlier keyed estimate wrote into ``out``, nothing else (a key
    folder only when it is empty afterwards)."""
    common.remove_previous_outputs(_own_outputs(out))
    for d in out.glob("key_*"):
        if d.is_dir() and not any(d.iterdir()):
            shutil.rmtree(d, ignore_errors=True)
