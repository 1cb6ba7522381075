"""``demo [--out DIR] [--photo P | --synthetic]``: the main job end to end on a real photograph.

1. the photograph: by default the CC0 photo the package ships (``assets/``, a crop of
   Poly Haven's "Rhodes Memorial": cumulus over trees and a colonnade), or ``--photo P``;
   ``--synthetic``: the model's image of KNOWN parameters (common.true_params) over
   procedural.synthetic_sky instead, so the estimate can be judged against the truth;
2. a procedural cumulus (core.io.procedural.default_scene) seen by a camera of the
   photograph's aspect, framed into the photograph's sky (core.framing: the camera
   dollies back and shifts its lens until the cloud lies above the ground; ``--framing
   centre`` keeps it at the image centre);
3. photo analysis → precompute (cached) → the search;
4. the best candidate applied to the cloud in a Blender scene, Composite into Photo set
   up (blender/composite.py: the photo's clouds replaced by its filled sky, ours in front
   of the sky and behind the ground), rendered in Cycles through the compositor;
5. DIR/contact_sheet.png (photograph | the top candidates as the model predicts them |
   the Cycles render composited into the photograph), DIR/composite.png, DIR/demo.blend,
   DIR/result.json.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..core import limits
from ..core.errors import CloudInverseError
from . import common

#: the photograph the demo ships (CC0; its licence beside it)
DEMO_PHOTO = Path(__file__).resolve().parents[1] / "assets" / "demo_photo_rhodes_memorial.jpg"


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    common.add_option(p, "photo", help=f"photograph of real clouds (default: the shipped {DEMO_PHOTO.name})")
    p.add_argument("--synthetic", action="store_true",
                   help="use the model's image of known parameters as the photograph (the truth is then known)")
    p.add_argument("--shape", default="97x61x97", help="procedural volume size in voxels NXxNYxNZ (default 97x61x97)")
    common.add_option(p, "width", default=320)
    common.add_option(p, "height", default=None,
                      help="image height in pixels (default: the photograph's aspect at --width; 240 with --synthetic)")
    common.add_option(p, "spp")
    common.add_option(p, "path_factor")
    common.add_option(p, "k_max")
    common.add_option(p, "samples", default=64, help="Cycles samples of the final render, denoised (default 64)")
    common.add_option(p, "generations")
    common.add_option(p, "eps", default=0.05,
                      help="GA stops below this O (paper: 0.5, which stops a noise-free synthetic source early)")
    common.add_option(p, "top_k", default=4, help="candidates on the contact sheet (default 4)")
    common.add_option(p, "light")
    common.add_option(p, "no_refine")
    common.add_option(p, "seed", help="seed of the cloud, the precompute and the search (default 0)")
    common.add_option(p, "backend")
    common.add_option(p, "cache", help="precompute cache folder (default: DIR/cache)")
    p.add_argument("--framing", choices=("sky", "centre"), default="sky",
                   help="where the cloud stands: in the photograph's sky region (default), or at the "
                        "image centre as the procedural scene frames it")


def _shape(text):
    try:
        s = tuple(int(v) for v in text.lower().split("x"))
        if len(s) == 3 and min(s) >= 8 and max(s) <= limits.SHAPE_SIDE[1]:
            return s
    except ValueError:
        pass
    raise CloudInverseError(f"--shape must be NXxNYxNZ with each between 8 and {limits.SHAPE_SIDE[1]}, "
                            f"got '{text}'")


def _frame(args, photo_size) -> tuple[int, int]:
    """(W, H) of the model and the render: --width, and --height or the photo's aspect."""
    W = int(args.width)
    if args.height is not None:
        H = int(args.height)
    elif photo_size is None:
        H = int(round(W * 0.75))
    else:
        H = int(round(W * photo_size[0] / photo_size[1]))
    if W < 16 or H < 12:
        raise CloudInverseError(f"--width/--height must be at least 16×12, got {W}×{H}")
    return W, H


def run(args) -> int:
    bpy = common.require_bpy("demo")
    from ..core.photo import analyze_photo
    if args.synthetic and args.photo is not None:
        raise CloudInverseError("give --photo or --synthetic, not both")
    photo_path = None if args.synthetic else common.require_file(args.photo or DEMO_PHOTO, "photo")
    shape = _shape(args.shape)
    out = Path(args.out)
    common.check_out_dir(out)   # a bad --out or photo fails before DIR exists
    log = common.logger(False, "demo: ")
    t_all = time.perf_counter()
    timings = {}
    analysis = None
    if photo_path is not None:
        t = time.perf_counter()
        analysis = analyze_photo(str(photo_path))
        timings["analyze_s"] = time.perf_counter() - t
        for w in analysis.warnings:
            log(f"warning: {w}")
    W, H = _frame(args, None if analysis is None else analysis.photo.full_size)
    common.make_out_dir(out)
    with common.quiet_compiler():
        return _demo(args, bpy, shape, out, W, H, photo_path, analysis, timings, t_all, log)


def _demo(args, bpy, shape, out, W, H, photo_path, analysis, timings, t_all, log) -> int:
    import cv2
    from ..blender import composite
    from ..blender import render as bl_render
    from ..core import framing
    from ..core.io import procedural
    from ..core.model.haze import haze_effect
    from ..core.model.visible import visible_pixels
    from ..core.params import default_ranges
    from ..core.photo import analyze_photo
    from ..core.pipeline import EstimateSettings, estimate
    from ..core.precompute import PrecomputeConfig
    from ..core.search.ga import GASettings

    # 1. the scene and its precompute (cached) -----------------------------------------
    core_scene = procedural.default_scene(shape=shape, width=W, height=H, seed=args.seed)
    framed = None
    if analysis is not None and args.framing == "sky":
        core_scene, framed = framing.frame_into_sky(core_scene, analysis.region, seed=args.seed)
        log(f"cloud framed into the sky: scale {framed.scale:.2f}, box {framed.to_dict()['box_after']} px"
            + (f" ({framed.note})" if framed.note else ""))
    ranges = default_ranges(core_scene.volume, core_scene.camera)
    log(f"procedural cloud {shape[0]}×{shape[1]}×{shape[2]} voxels, image {W}×{H}")
    last = {"stage": None}

    def progress(f, stage):
        if stage != last["stage"]:
            last["stage"] = stage
            print(f"  {stage} ({100 * f:.0f}%)", flush=True)

    cfg = PrecomputeConfig(spp=args.spp, path_factor=args.path_factor, k_max=args.k_max if args.k_max > 4 else None,
                           sigma_max=float(ranges.sigma_t[1]), g_range=tuple(ranges.g), seed=args.seed)
    pre, t_pre = common.precompute_cached(core_scene, cfg, backend=args.backend,
                                          folder=args.cache or (out / "cache"), progress=progress)
    timings.update(t_pre)
    # 2. the source: the user's photograph, or the model's image of known parameters ---
    truth = None
    if photo_path is None:
        target = common.synthetic_target(pre, common.true_params(ranges))
        truth = target.truth
        photo_path = out / "source.png"
        common.write_png(photo_path, target.image)
        log(f"source = the model's image of known parameters {json.dumps(truth.to_dict())}")
        t = time.perf_counter()
        analysis = analyze_photo(str(photo_path))   # it goes through photo analysis like any photo
        timings["analyze_s"] = time.perf_counter() - t
    # 3. the search -------------------------------------------------------------------
    sky_frame = analysis.sky_for_frame(H, W)
    st = EstimateSettings(ranges=ranges, ga=GASettings(n_max=args.generations, eps_O=args.eps), seed=args.seed,
                          top_k=args.top_k, light=args.light)
    t = time.perf_counter()
    est = estimate(pre, st, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky_frame,
                   light_stats=analysis.light_stats(), progress=progress)
    timings["estimate_s"] = time.perf_counter() - t
    refined = None
    if not args.no_refine:
        from ..core import refine
        t = time.perf_counter()
        est, _, refined = refine.refine_best(core_scene, cfg, pre, est, st, analysis, backend=args.backend,
                                             folder=args.cache or (out / "cache"), progress=progress)
        timings["refine_s"] = time.perf_counter() - t
        log(f"Refine Best: O {refined['O_full']:.4f} on the full terms, {refined['O_quiet']:.4f} on its own "
            f"quiet ones, " + (f"{refined['O']:.4f} polished there" if refined["polished"] else
                               "kept (the polish gained less than 0.01)") + f" ({timings['refine_s']:.0f} s)")
    best = est.candidates[0]
    log(f"best O = {best.O:.4f} {json.dumps(best.params.to_dict())}")

    # 4. apply, composite into the photo, render: the scene is saved as demo.blend -----
    t = time.perf_counter()
    scene, _, warns = common.applied_blender_scene(core_scene, best.params, pre.k_max, sky_frame, out,
                                                   haze=haze_effect(pre, best.params, sky_frame))
    into_photo = truth is None
    hidden = None
    if into_photo:
        warns += composite.enable(scene, composite.images_for(analysis, (W, H)))
        hidden = framing.hidden_share(pre.pixels, analysis.region, W, H)
        warns += framing.hidden_warning(hidden)
    for w in warns:
        log(f"warning: {w}")
    img, timings["cycles_render_s"] = bl_render.render(scene, samples=args.samples, seed=args.seed + 2,
                                                       denoise=True, compositor=into_photo or None)
    timings["apply_render_s"] = time.perf_counter() - t
    cyc = np.maximum(img[..., :3], 0.0)
    # the model against Cycles where both show the cloud: its visible pixels, in the sky
    # region (the ground hides the rest of ours in the composite)
    m = np.zeros(H * W, bool)
    m[pre.pixels[visible_pixels(pre, best.params.sigma_t)]] = True
    m = m.reshape(H, W) & cv2.resize(analysis.region.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    O_model_cycles = common.compare_images(best.image, cyc, m, analysis.n_levels)[0] if m.any() else None
    log(f"Cycles render vs the model's prediction over the visible cloud: O = "
        f"{'-' if O_model_cycles is None else f'{O_model_cycles:.4f}'}")

    # 5. outputs ----------------------------------------------------------------------
    photo8 = cv2.cvtColor(cv2.imread(str(photo_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    tiles = [(photo8, "source" if truth else "photograph", "model, known params" if truth else photo_path.name)]
    tiles += [(common.srgb8(c.image), f"#{c.rank} model O={c.O:.3f}",
               f"b={c.params.beta:.3f} g={c.params.g:.2f} s={c.params.sigma_t:.2f}") for c in est.candidates]
    tiles.append((common.srgb8(cyc), "Cycles, into the photo" if into_photo else "Cycles #1",
                  f"{args.samples} spp; vs model O={O_model_cycles:.3f}" if O_model_cycles is not None else None))
    common.write_png(out / "contact_sheet.png", common.contact_sheet(tiles, height=H))
    common.write_png(out / ("composite.png" if into_photo else "render.png"), cyc)
    blend = out / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend.resolve()))
    timings["total_s"] = time.perf_counter() - t_all
    common.write_json(out / "result.json", {
        "photo": str(photo_path), "truth": None if truth is None else truth.to_dict(),
        "candidates": [{"rank": c.rank, "O": c.O, "params": c.params.to_dict()} for c in est.candidates],
        "model_vs_cycles_O": O_model_cycles, "composited": into_photo,
        "analysis": analysis.report(), "warnings": warns, "timings": timings,
        "framing": None if framed is None else framed.to_dict(), "hidden_share": hidden,
        "volume": list(shape), "image": [W, H], "k_max": pre.k_max, "cycles_samples": args.samples,
        "search": {"light": args.light, "n_iterations": est.search.n_iterations, "n_evals": est.search.n_evals,
                   "stop_reason": est.search.stop_reason, "refine": refined},
    })
    log(f"wrote {out / 'contact_sheet.png'}, {blend}, {out / 'result.json'} in {timings['total_s']:.0f} s")
    return 0
