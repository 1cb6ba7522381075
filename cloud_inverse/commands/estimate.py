"""``estimate --blend scene.blend --photo P --out DIR [--object NAME] [--seed S] [--apply]``:
the scene's camera, Volume object and sun lamp → precompute (cached) →
photo analysis → the search → DIR/result.json and one PNG per candidate;
``--apply`` writes the best candidate into the scene and saves DIR/applied.blend.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..core.errors import CloudInverseError
from . import common


def add_arguments(p):
    p.add_argument("--blend", required=True, help="the .blend with a Volume object, a camera and a sun")
    common.add_option(p, "photo", required=True, help="photograph of real clouds")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--object", help="the Volume object's name (default: the only one)")
    p.add_argument("--sun", help="the sun lamp's name (default: the only one)")
    common.add_option(p, "seed", help="random seed of the search (default 0)")
    p.add_argument("--apply", action="store_true", help="write the best candidate and save applied.blend")
    p.add_argument("--optimizer", default="memetic",
                   help="memetic (default: the GA, then a local CMA-ES polish), ga (the paper's), cmaes, gd, gd1, random")
    p.add_argument("--objective", default="l1", help="l1 (eq. 2), correlation, chi2, intersection, bhattacharyya, emd")
    p.add_argument("--top-k", type=int, default=5, help="candidates kept (distinct)")
    common.add_option(p, "generations")
    p.add_argument("--eps", type=float, default=None,
                   help="stop threshold ε_O (default: 0.5, the paper's, for --optimizer ga; none otherwise)")
    p.add_argument("--n-suc", type=int, default=20, help="GA stop after the best is unchanged this long")
    p.add_argument("--levels", type=int, default=64, help="histogram levels n_L")
    common.add_option(p, "method")
    common.add_option(p, "spp")
    common.add_option(p, "width", default=None,
                      help="model width in pixels (default: the scene's render width, at most 320)")
    common.add_option(p, "cache")
    p.add_argument("--no-cache", action="store_true", help="recompute even when a cached entry exists")


def model_size(w: int, h: int, width: int | None) -> tuple[int, int]:
    """The estimation resolution: the render's aspect at ``width`` (default ≤ 320, paper)."""
    tw = width or min(320, w)
    return max(1, int(tw)), max(1, int(round(h * tw / w)))


def run(args) -> int:
    """Validate every input (files, scene, photo, --out) before DIR exists, then search."""
    from ..core.photo import analyze_photo

    bpy = common.require_bpy("estimate")
    from ..blender import scene_io
    timings = {}
    t0 = time.perf_counter()
    blend = common.require_file(args.blend, "scene")
    common.require_file(args.photo, "photo")
    common.require_at_least(args, spp=1, width=1, generations=1, top_k=1, n_suc=1, levels=2)
    out = Path(args.out)
    common.check_out_dir(out)  # a bad --out fails now, not after the search; nothing created yet
    try:
        bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
    except RuntimeError as e:
        raise CloudInverseError(f"cannot open {blend}: {str(e).splitlines()[0]}") from None
    scene = bpy.context.scene
    core_scene = scene_io.read_scene(scene, volume_name=args.object, sun_name=args.sun)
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

    # the inputs are valid (scene read, photo decoded): only now make DIR, and take the
    # folders made back out if the run fails before writing into them
    created = common.make_out_dir(out)
    try:
        return _search_and_write(args, core_scene, scene, analysis, out, blend, (W, H), timings, t0)
    except BaseException:
        common.remove_empty(created)
        raise


def _search_and_write(args, core_scene, scene, analysis, out, blend, size, timings, t0) -> int:
    """Precompute, search, then write DIR's images, result.json (and applied.blend)."""
    import bpy
    from ..blender import scene_io
    from ..core.params import default_ranges
    from ..core.pipeline import EstimateSettings, estimate
    from ..core.precompute import PrecomputeConfig
    from ..core.search.ga import GASettings
    if args.apply:
        from ..blender import apply as bl_apply

    pre, t_pre = common.precompute_cached(core_scene, PrecomputeConfig(spp=args.spp), folder=args.cache,
                                          use_cache=not args.no_cache)
    timings.update(t_pre)

    ranges = default_ranges(core_scene.volume, core_scene.camera)
    eps = args.eps if args.eps is not None else (0.5 if args.optimizer == "ga" else 0.0)
    ga = GASettings(n_max=args.generations, eps_O=eps, n_suc=args.n_suc)
    settings = EstimateSettings(ranges=ranges, optimizer=args.optimizer, ga=ga, objective=args.objective,
                                seed=args.seed, top_k=args.top_k)
    W, H = size
    sky = analysis.sky_for_frame(H, W)
    t = time.perf_counter()
    est = estimate(pre, settings, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky)
    timings["estimate_s"] = time.perf_counter() - t
    timings.update({k: v for k, v in est.timings.items() if k not in timings})

    cands = []
    for c in est.candidates:
        name = f"candidate_{c.rank:02d}.png"
        common.write_png(out / name, c.image)
        p = c.params.to_dict()
        cands.append({"rank": c.rank, "O": c.O, "image": name,
                      "params": {k: p[k] for k in ("L_in", "g", "sigma_t", "beta", "L_amb", "kappa_a", "c_in")}})
    result = {"candidates": cands, "analysis": analysis.report(), "timings": timings,
              "search": {"optimizer": est.search.optimizer, "seed": args.seed, "n_evals": est.search.n_evals,
                         "n_iterations": est.search.n_iterations, "stop_reason": est.search.stop_reason,
                         "history": est.search.history, "objective": args.objective},
              "ranges": ranges.to_dict(), "model": {"width": W, "height": H, "cloud_pixels": pre.n_pixels,
                                                   "k_max": pre.k_max, "blend": str(blend)}}
    if args.apply:
        t = time.perf_counter()
        vol_ob = scene_io.find_volume_object(scene, args.object)
        sun_ob = scene_io.find_sun_object(scene, args.sun)
        warns = bl_apply.apply_candidate(scene, vol_ob, sun_ob, est.candidates[0].params, pre.k_max, sky_image=sky)
        path = out / "applied.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()), copy=True)
        result["applied"] = {"blend": str(path), "rank": 1, "warnings": warns}
        timings["apply_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    common.write_json(out / "result.json", result)
    best = est.candidates[0]
    print(f"best O = {best.O:.4f}  {json.dumps(cands[0]['params'])}")
    print(f"wrote {out / 'result.json'} and {len(cands)} candidate image(s)")
    return 0
