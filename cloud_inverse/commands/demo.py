"""``demo [--out DIR]``: the main job end to end on a procedural cloud.

1. a procedural cumulus (core.io.procedural.default_scene);
2. a source image: by default the model's image of KNOWN parameters
   (common.true_params) over procedural.synthetic_sky, so the estimate can be judged
   against the truth, or ``--photo P``;
3. the full pipeline: photo analysis of the source → precompute (cached) → the search;
4. the best candidate applied to the cloud in a Blender scene and rendered in Cycles;
5. DIR/contact_sheet.png (source | top candidates as the model predicts them | the
   Cycles render of the best, each labelled with O), DIR/demo.blend, DIR/result.json.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..core import limits
from ..core.errors import CloudInverseError
from . import common


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    common.add_option(p, "photo")
    p.add_argument("--shape", default="97x61x97", help="procedural volume size in voxels NXxNYxNZ (default 97x61x97)")
    common.add_option(p, "width", default=160)
    common.add_option(p, "height", default=120)
    common.add_option(p, "spp")
    common.add_option(p, "k_max")
    common.add_option(p, "samples")
    common.add_option(p, "generations")
    common.add_option(p, "eps", default=0.05,
                      help="GA stops below this O (paper: 0.5, which stops a noise-free synthetic source early)")
    common.add_option(p, "top_k", default=4, help="candidates on the contact sheet (default 4)")
    common.add_option(p, "seed", help="seed of the cloud, the precompute and the search (default 0)")
    common.add_option(p, "backend")
    common.add_option(p, "cache", help="precompute cache folder (default: DIR/cache)")


def _shape(text):
    try:
        s = tuple(int(v) for v in text.lower().split("x"))
        if len(s) == 3 and min(s) >= 8 and max(s) <= limits.SHAPE_SIDE[1]:
            return s
    except ValueError:
        pass
    raise CloudInverseError(f"--shape must be NXxNYxNZ with each between 8 and {limits.SHAPE_SIDE[1]}, "
                            f"got '{text}'")


def run(args) -> int:
    bpy = common.require_bpy("demo")
    from ..blender import render as bl_render
    from ..core.io import procedural
    from ..core.model import objective
    from ..core.params import default_ranges
    from ..core.photo import analyze_photo
    from ..core.pipeline import EstimateSettings, estimate
    from ..core.precompute import PrecomputeConfig
    from ..core.search.ga import GASettings

    t_all = time.perf_counter()
    if args.photo is not None:
        common.require_file(args.photo, "photo")
    if args.width < 16 or args.height < 12:
        raise CloudInverseError(f"--width/--height must be at least 16×12, got {args.width}×{args.height}")
    shape = _shape(args.shape)
    out = Path(args.out)
    common.make_out_dir(out)
    W, H = int(args.width), int(args.height)
    log = common.logger(False, "demo: ")

    # 1. the scene ---------------------------------------------------------------------
    core_scene = procedural.default_scene(shape=shape, width=W, height=H, seed=args.seed)
    ranges = default_ranges(core_scene.volume, core_scene.camera)
    log(f"procedural cloud {shape[0]}×{shape[1]}×{shape[2]} voxels, image {W}×{H}")
    last = {"stage": None}

    def progress(f, stage):
        if stage != last["stage"]:
            last["stage"] = stage
            print(f"  {stage} ({100 * f:.0f}%)", flush=True)

    # 2. the precompute (cached) -------------------------------------------------------
    cfg = PrecomputeConfig(spp=args.spp, k_max=args.k_max if args.k_max > 4 else None,
                           sigma_max=float(ranges.sigma_t[1]), g_range=tuple(ranges.g), seed=args.seed)
    pre, timings = common.precompute_cached(core_scene, cfg, backend=args.backend,
                                            folder=args.cache or (out / "cache"), progress=progress)
    # 3. the source: the model's image of known parameters, or the user's photograph ---
    truth = None
    if args.photo is None:
        target = common.synthetic_target(pre, common.true_params(ranges))
        truth = target.truth
        photo_path = out / "source.png"
        common.write_png(photo_path, target.image)
        log(f"source = the model's image of known parameters {json.dumps(truth.to_dict())}")
    else:
        photo_path = Path(args.photo)
    # 4. analysis and search: the source goes through photo analysis like any photo ----
    t = time.perf_counter()
    analysis = analyze_photo(str(photo_path))
    timings["analyze_s"] = time.perf_counter() - t
    sky_frame = analysis.sky_for_frame(H, W)
    st = EstimateSettings(ranges=ranges, ga=GASettings(n_max=args.generations, eps_O=args.eps), seed=args.seed,
                          top_k=args.top_k)
    t = time.perf_counter()
    est = estimate(pre, st, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky_frame, progress=progress)
    timings["estimate_s"] = time.perf_counter() - t
    best = est.candidates[0]
    log(f"best O = {best.O:.4f} {json.dumps(best.params.to_dict())}")

    # 5. apply and render: the Blender scene is built here and saved as demo.blend ------
    t = time.perf_counter()
    scene, _, warns = common.applied_blender_scene(core_scene, best.params, pre.k_max, sky_frame, out)
    img, timings["cycles_render_s"] = bl_render.render(scene, samples=args.samples, seed=args.seed + 2)
    timings["apply_render_s"] = time.perf_counter() - t
    cyc = img[..., :3]
    m = pre.mask()
    O_model_cycles, rmse = common.compare_images(best.image, cyc, m, analysis.n_levels)
    O_cycles_photo = objective.objective(objective.rgb_histograms(cyc[m], analysis.n_levels), analysis.histogram)
    log(f"Cycles render vs the model's prediction: O = {O_model_cycles:.4f}, relative RMSE = {rmse:.4f}; "
        f"render vs photo O = {O_cycles_photo:.4f}")

    # 6. outputs -----------------------------------------------------------------------
    import cv2
    photo8 = cv2.cvtColor(cv2.imread(str(photo_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    tiles = [(photo8, "source" if truth else "photo", "model, known params" if truth else photo_path.name)]
    tiles += [(common.srgb8(c.image), f"#{c.rank} model O={c.O:.3f}",
               f"s={c.params.sigma_t:.2f} b={c.params.beta:.2f} g={c.params.g:.2f}") for c in est.candidates]
    tiles.append((common.srgb8(cyc), f"Cycles #1 O={O_cycles_photo:.3f}", f"vs model O={O_model_cycles:.3f}"))
    common.write_png(out / "contact_sheet.png", common.contact_sheet(tiles))
    common.write_png(out / "render.png", cyc)
    blend = out / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend.resolve()))
    timings["total_s"] = time.perf_counter() - t_all
    common.write_json(out / "result.json", {
        "truth": None if truth is None else truth.to_dict(),
        "candidates": [{"rank": c.rank, "O": c.O, "params": c.params.to_dict()} for c in est.candidates],
        "model_vs_cycles_O": O_model_cycles, "model_vs_cycles_rmse": rmse, "cycles_vs_photo_O": O_cycles_photo,
        "analysis": analysis.report(), "warnings": warns, "timings": timings,
        "volume": list(shape), "image": [W, H], "k_max": pre.k_max, "cycles_samples": args.samples,
        "search": {"n_iterations": est.search.n_iterations, "n_evals": est.search.n_evals,
                   "stop_reason": est.search.stop_reason},
    })
    log(f"wrote {out / 'contact_sheet.png'}, {blend}, {out / 'result.json'} in {timings['total_s']:.0f} s")
    return 0
