"""``estimate --blend scene.blend --photo P --out DIR [--object NAME] [--seed S] [--apply]``:
the scene's camera, Volume object and sun lamp → precompute (cached) →
photo analysis → the search → DIR/result.json and one PNG per candidate;
``--apply`` writes the best candidate into the scene and saves DIR/applied.blend;
``--composite`` (with --apply) also sets up Composite into Photo (blender/composite.py)
in applied.blend and renders it to DIR/composite.png.
"""
from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

from ..core import limits
from ..core.errors import CloudInverseError
from . import common


def add_arguments(p):
    p.add_argument("--blend", required=True, help="the .blend with a Volume object, a camera and a sun")
    common.add_option(p, "photo", help="photograph of real clouds (or --key for a keyed sequence)")
    p.add_argument("--key", action="append", metavar="FRAME:PHOTO[@AZ,EL]",
                   help="a key of a sunset sequence instead of --photo: estimate at scene frame FRAME (the sun "
                        "and camera as animated there, or the sun given by @AZIMUTH,ELEVATION in degrees, which "
                        "keys the lamp there) from PHOTO; repeat for each key (commands/estimate_keys.py)")
    p.add_argument("--margin", type=common.float_in((0.0, 2.0), "the O margin"), default=0.02,
                   help="with --key: the O each key may give up against its own best for a coherent sequence "
                        "(default 0.02)")
    p.add_argument("--interpolation", choices=("bezier", "linear"), default="bezier",
                   help="with --key --apply: the keyframes' interpolation (default bezier, Blender's)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--object", help="the Volume object's name (default: the only one)")
    p.add_argument("--sun", help="the sun lamp's name (default: the only one)")
    common.add_option(p, "seed", help="random seed of the search (default 0)")
    p.add_argument("--apply", action="store_true", help="write the best candidate and save applied.blend")
    p.add_argument("--composite", action="store_true",
                   help="with --apply: set up Composite into Photo in applied.blend (the photo with its clouds "
                        "removed, ours in front of its sky and behind its ground) and render it with Cycles to "
                        "composite.png (8-bit sRGB, Standard view) at the scene's render size, scaled down to "
                        f"at most {COMPOSITE_MAX_SIDE} px on the longer side")
    p.add_argument("--composite-samples", type=common.int_in(limits.SAMPLES, "the sample count"), default=64,
                   help="Cycles samples per pixel of composite.png, denoised with OpenImageDenoise (default 64)")
    p.add_argument("--optimizer", default="memetic",
                   help="memetic (default: the GA, then a local CMA-ES polish), ga (the paper's), cmaes, gd, gd1, random")
    p.add_argument("--objective", default="l1", help="l1 (eq. 2), correlation, chi2, intersection, bhattacharyya, emd")
    common.add_option(p, "top_k")
    common.add_option(p, "no_plausible")
    common.add_option(p, "no_refine")
    common.add_option(p, "structure")
    common.add_option(p, "structure_search")
    common.add_option(p, "light")
    common.add_option(p, "starts")
    common.add_option(p, "generations")
    common.add_option(p, "eps", help="stop threshold ε_O (default: 0.5, the paper's, for --optimizer ga; none otherwise)")
    common.add_option(p, "n_suc")
    common.add_option(p, "levels")
    common.add_option(p, "method")
    common.add_option(p, "spp")
    common.add_option(p, "path_factor")
    common.add_option(p, "width", default=None,
                      help="model width in pixels (default: the scene's render width, at most 320)")
    common.add_option(p, "cache")
    p.add_argument("--no-cache", action="store_true", help="recompute even when a cached entry exists")


#: the longer side of composite.png at most (px): Cycles on 2 cores takes ~12 s per
#: 320×240 at 64 samples, so a 1920×1080 scene would take minutes for a preview
COMPOSITE_MAX_SIDE = 640

#: file names this command writes into DIR (a rerun into the same DIR removes the
#: previous run's first, so no stale candidate sits beside a new result.json)
OUTPUTS = ("result.json", "applied.blend", "composite.png")
CANDIDATE_GLOB = "candidate_[0-9][0-9].png"


def model_size(w: int, h: int, width: int | None) -> tuple[int, int]:
    """The estimation resolution (px): the render's aspect (w × h px, the percentage
    applied) at ``width`` (default: the render's width, at most 320, the paper's).
    CloudInverseError when the render or the result is outside core.limits."""
    if w < 1 or h < 1:
        raise CloudInverseError(f"the scene's render size is {w}×{h} px (resolution × percentage rounds to "
                                "zero): raise Output > Format > Resolution or its %")
    tw = int(width or min(320, w))
    return common.require_frame(tw, int(round(h * tw / w)), "the model's image")


def run(args) -> int:
    """Validate every input (files, scene, photo, --out) before DIR exists, then search."""
    from ..core.photo import analyze_photo

    if args.key is not None:
        if args.photo is not None:
            raise CloudInverseError("--photo and --key exclude each other: one photo, or one --key FRAME:PHOTO per key")
        from . import estimate_keys
        return estimate_keys.run(args, model_size)   # passed in: estimate_keys does not import this module
    if args.photo is None:
        raise CloudInverseError("estimate needs --photo P (or --key FRAME:PHOTO, repeated, for a keyed sequence)")
    bpy = common.require_bpy("estimate")
    from ..blender import scene_io
    timings = {}
    t0 = time.perf_counter()
    if args.composite and not args.apply:
        raise CloudInverseError("--composite needs --apply (it composites the applied candidate into the photo)")
    blend = common.require_file(args.blend, "scene")
    common.require_file(args.photo, "photo")
    out = Path(args.out)
    # a bad --out or cache fails now, not after the search; nothing created yet
    scene = common.open_scene_for_estimate(bpy, blend, out, _own_outputs, (blend, args.photo), args.cache)
    with warnings.catch_warnings(record=True):  # the volume's notes are printed below, one line each
        warnings.simplefilter("always")
        core_scene = scene_io.read_scene(scene, volume_name=args.object, sun_name=args.sun)
    scene_notes = list(dict.fromkeys(core_scene.meta.get("warnings", [])))
    W, H = model_size(core_scene.camera.width, core_scene.camera.height, args.width)
    cam = core_scene.camera
    if (cam.width, cam.height) != (W, H):
        import dataclasses
        cam = dataclasses.replace(cam, width=W, height=H)
        core_scene = dataclasses.replace(core_scene, camera=cam)
    timings["read_scene_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    analysis = analyze_photo(args.photo, n_levels=args.levels, method=args.method)
    timings["analyze_s"] = time.perf_counter() - t
    from ..core.photo.plate import aspect_note
    r = scene.render
    note = aspect_note(analysis.photo.full_size, scene_io.render_size(scene), r.pixel_aspect_x / r.pixel_aspect_y)
    if note:   # the World's sky (and --composite) stretch the photo over the frame
        analysis.warnings.append(note)
    for w in [*scene_notes, *analysis.warnings]:
        print(f"warning: {w}", file=sys.stderr)

    # the inputs are valid (scene read, photo decoded): only now make DIR, and take the
    # folders made back out if the run fails before writing into them
    created = common.make_out_dir(out)
    common.remove_previous_outputs(_own_outputs(out))
    try:
        with common.quiet_compiler():
            return _search_and_write(args, core_scene, scene, analysis, out, blend, (W, H), timings, t0)
    except BaseException:
        common.remove_empty(created)
        raise


def _search_and_write(args, core_scene, scene, analysis, out, blend, size, timings, t0) -> int:
    """Precompute, search, then write DIR's images, result.json (and applied.blend)."""
    import bpy
    from ..blender import scene_io
    from ..core.model.haze import haze_effect
    if args.apply:
        from ..blender import apply as bl_apply

    pre, settings, sky, est, t_run = common.precompute_and_search(args, core_scene, analysis, size)
    timings.update(t_run)
    ranges = settings.ranges
    W, H = size
    timings.update({k: v for k, v in est.timings.items() if k not in timings})

    cands = common.write_candidates(out, est.candidates)
    result = {"candidates": cands, "analysis": analysis.report(), "timings": timings,
              "search": {"optimizer": est.search.optimizer, "seed": args.seed, "n_evals": est.search.n_evals,
                         "n_iterations": est.search.n_iterations, "stop_reason": est.search.stop_reason,
                         "history": est.search.history, "objective": args.objective,
                         "plausible": settings.plausible, "prior_weight": est.search.weight,
                         "structure_weight": settings.structure, "structure_search": settings.structure_search,
                         "light": settings.light, "starts": settings.starts, "refine": est.refine},
              "ranges": ranges.to_dict(), "model": {"width": W, "height": H, "cloud_pixels": pre.n_pixels,
                                                   "k_max": pre.k_max, "blend": str(blend)},
              # what was read, and the object-space factor Cycles renders the grid with
              "scene": {**{k: core_scene.meta.get(k) for k in ("volume_object", "sun_object", "camera_object",
                                                               "frame", "density_scale")},
                        "notes": list(dict.fromkeys(core_scene.meta.get("warnings", [])))}}
    if args.apply:
        t = time.perf_counter()
        vol_ob = scene_io.find_volume_object(scene, args.object)
        sun_ob = scene_io.find_sun_object(scene, args.sun)
        best_p = est.candidates[0].params
        warns = bl_apply.apply_candidate(scene, vol_ob, sun_ob, best_p, pre.k_max, sky_image=sky,
                                         haze=haze_effect(pre, best_p, sky))
        if args.composite:   # before the save: applied.blend keeps the compositor set up
            from ..core import framing
            result["composite"] = _composite(args, scene, analysis, out, timings)
            warns += result["composite"].pop("warnings")
            hidden = framing.hidden_share(pre.pixels, analysis.region, W, H)
            result["composite"]["hidden_share"] = hidden
            warns += framing.hidden_warning(hidden)
        path = out / "applied.blend"
        with common.quiet_stdout():      # Blender's "Info: Saved copy as …": the line below says it
            bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()), copy=True)
        result["applied"] = {"blend": str(path), "rank": 1, "warnings": warns}
        for w in warns:
            print(f"warning: apply: {w}", file=sys.stderr)
        timings["apply_s"] = time.perf_counter() - t - timings.get("composite_s", 0.0)
    timings["total_s"] = time.perf_counter() - t0
    common.write_json(out / "result.json", result)
    best = est.candidates[0]
    print(f"best O = {best.O:.4f}  {json.dumps(cands[0]['params'])}")
    print(f"wrote {out / 'result.json'} and {len(cands)} candidate image(s)"
          + (f", {out / 'applied.blend'}" if args.apply else ""))
    return 0


def composite_size(w: int, h: int) -> tuple[int, int]:
    """composite.png's size (px): the render's w × h, scaled down to COMPOSITE_MAX_SIDE on
    the longer side (never up)."""
    s = min(1.0, COMPOSITE_MAX_SIDE / max(w, h))
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def _composite(args, scene, analysis, out: Path, timings: dict) -> dict:
    """Composite into Photo for ``--composite``: set up for composite.png's size (so its
    plate needs no resampling), render it with Cycles through the compositor, then set up
    again for the scene's own size, which applied.blend keeps (F12 / a farm render).
    Returns {"image", "width", "height", "samples", "warnings"}; the seconds go to
    ``timings["composite_s"]``."""
    from ..blender import composite, render, scene_io
    t = time.perf_counter()
    w, h = composite_size(*scene_io.render_size(scene))
    warns = composite.enable(scene, composite.images_for(analysis, (w, h)))
    img, wall = render.render(scene, samples=args.composite_samples, resolution=(w, h), compositor=True,
                              denoise=True, seed=args.seed)
    common.write_png(out / "composite.png", img[..., :3])
    composite.enable(scene, analysis)
    timings["composite_render_s"] = wall
    timings["composite_s"] = time.perf_counter() - t
    print(f"wrote {out / 'composite.png'} ({w}×{h}, {args.composite_samples} samples, {wall:.1f} s)")
    return {"image": "composite.png", "width": w, "height": h, "samples": args.composite_samples,
            "warnings": warns}


def _own_outputs(out: Path) -> list[Path]:
    """The paths in ``out`` that this command writes (OUTPUTS and candidate PNGs)."""
    return [*(out / n for n in OUTPUTS), *out.glob(CANDIDATE_GLOB)]

