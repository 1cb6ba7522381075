"""demo: the main job end to end on a procedural cloud (SPEC §7).

1. a procedural cumulus (core/procedural.default_scene) put into a Blender scene;
2. a source image: by default the model's image of KNOWN parameters over a synthetic
   blue sky (so the estimate can be judged against the truth), or ``--photo P``;
3. the full pipeline: photo analysis → precompute (cached) → the paper's GA;
4. the best candidate applied to the scene (blender/apply.py) and rendered in Cycles;
5. DIR/contact_sheet.png (source | top candidates as the model predicts them | the
   Cycles render of the best, each labelled with O), DIR/demo.blend, DIR/result.json.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..core.errors import CloudInverseError


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--photo", default=None, help="a photograph to match instead of the synthetic source")
    p.add_argument("--shape", default="97x61x97", help="procedural volume voxels NXxNYxNZ (default 97x61x97)")
    p.add_argument("--width", type=int, default=160, help="image width in pixels (default 160)")
    p.add_argument("--height", type=int, default=120, help="image height in pixels (default 120)")
    p.add_argument("--spp", type=int, default=None,
                   help="precompute multiple-scattering paths per pixel (default: the backend's automatic count)")
    p.add_argument("--k-max", type=int, default=16, help="highest scattering order (Cycles bounces = k_max - 1)")
    p.add_argument("--samples", type=int, default=128, help="Cycles samples per pixel (default 128)")
    p.add_argument("--generations", type=int, default=100, help="GA iterations at most")
    p.add_argument("--eps", type=float, default=0.05,
                   help="GA stops below this O (paper: 0.5, which stops a noise-free synthetic source early)")
    p.add_argument("--top-k", type=int, default=4, help="candidates on the contact sheet")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="auto", help="precompute backend: auto, numpy, opencl")
    p.add_argument("--cache", default=None, help="precompute cache folder (default: DIR/cache)")


def _shape(text):
    try:
        s = tuple(int(v) for v in text.lower().split("x"))
        assert len(s) == 3 and min(s) >= 8
        return s
    except (ValueError, AssertionError):
        raise CloudInverseError(f"--shape must be NXxNYxNZ with each at least 8, got '{text}'") from None


def _srgb8(linear):
    import numpy as np
    from ..core.colour import linear_to_srgb
    return np.round(linear_to_srgb(linear[..., :3]) * 255).astype(np.uint8)


def _label(img8, text, sub=None):
    """Tile with a caption strip under it (RGB uint8)."""
    import cv2
    import numpy as np
    h, w = img8.shape[:2]
    strip = np.full((34, w, 3), 255, np.uint8)
    cv2.putText(strip, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    if sub:
        cv2.putText(strip, sub, (4, 29), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (60, 60, 60), 1, cv2.LINE_AA)
    return np.concatenate([img8, strip], axis=0)


def contact_sheet(tiles, gap=4):
    """[(RGB uint8 image, caption, sub-caption)] → one row (RGB uint8)."""
    import cv2
    import numpy as np
    h = max(t[0].shape[0] for t in tiles)
    out = []
    for img, text, sub in tiles:
        if img.shape[0] != h:
            img = cv2.resize(img, (int(img.shape[1] * h / img.shape[0]), h), interpolation=cv2.INTER_AREA)
        out.append(_label(img, text, sub))
        out.append(np.full((h + 34, gap, 3), 255, np.uint8))
    return np.concatenate(out[:-1], axis=1)


def synthetic_sky(height, width):
    """(H, W, 3) linear clear-sky gradient: deeper blue at the top, paler at the horizon."""
    import numpy as np
    v = (np.arange(height, dtype=np.float32)[:, None] + 0.5) / height
    top, horizon = np.array([0.05, 0.13, 0.45], np.float32), np.array([0.30, 0.42, 0.70], np.float32)
    sky = top + (horizon - top) * v[..., None] ** 1.5
    return np.broadcast_to(sky, (height, width, 3)).astype(np.float32).copy()


def run(args) -> int:
    import cv2
    import numpy as np

    try:
        import bpy
    except ImportError:
        raise CloudInverseError("demo needs Blender's Python module (bpy): run it with .venv/bin/python") from None
    from ..blender import apply as bl_apply
    from ..blender import render as bl_render
    from ..blender import scene_io
    from ..core.precompute import cache
    from ..core.model import compose as model, objective
    from ..core.io import procedural
    from ..core.params import Params, default_ranges
    from ..core.photo.analysis import analyze_photo
    from ..core.pipeline import EstimateSettings, estimate
    from ..core.precompute.engine import PrecomputeConfig
    from ..core.search.ga import GASettings

    t_all = time.perf_counter()
    timings = {}
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CloudInverseError(f"cannot create output folder {out}: {e.strerror or e}") from None
    if args.photo is not None and not Path(args.photo).is_file():
        raise CloudInverseError(f"photo not found: {args.photo}")
    if args.width < 16 or args.height < 12:
        raise CloudInverseError("--width/--height must be at least 16×12")
    shape = _shape(args.shape)
    W, H = int(args.width), int(args.height)

    # 1. the scene ---------------------------------------------------------------------------
    t = time.perf_counter()
    core_scene = procedural.default_scene(shape=shape, width=W, height=H, seed=args.seed)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    obs = scene_io.build_scene(core_scene, out, scene=scene, density=1.0)
    vol_ob, sun_ob = obs["volume"], obs["sun"]
    ranges = default_ranges(core_scene.volume, core_scene.camera)
    timings["scene_s"] = time.perf_counter() - t
    print(f"demo: procedural cloud {shape[0]}×{shape[1]}×{shape[2]} voxels, image {W}×{H}")

    cfg = PrecomputeConfig(spp=args.spp, k_max=args.k_max if args.k_max > 4 else None,
                           sigma_max=float(ranges.sigma_t[1]), g_range=tuple(ranges.g), seed=args.seed)
    # 2. the precompute (cached) ------------------------------------------------------------
    last = {"stage": None}

    def progress(f, stage):
        if stage != last["stage"]:
            last["stage"] = stage
            print(f"  {stage} ({100 * f:.0f}%)", flush=True)

    t = time.perf_counter()
    pre = cache.cached_precompute(core_scene, cfg, backend=args.backend,
                                  folder=args.cache or (out / "cache"), progress=progress)
    timings["precompute_s"] = time.perf_counter() - t
    timings["precompute_cached"] = bool(pre.meta.get("cache_hit"))
    truth = None
    # 3. the source image: the model's image of known parameters (noise-free, so the
    # search can be judged against the truth), or the user's photograph ---------------------
    t = time.perf_counter()
    if args.photo is None:
        s_hi = float(ranges.sigma_t[1])
        truth = Params(L_in=5.0, g=0.6, sigma_t=round(0.3 * s_hi, 4), beta=0.95, L_amb=0.08,
                       c_in=(1.0, 0.93, 0.82))
        src = model.compose_image(pre, truth, synthetic_sky(H, W))
        photo_path = out / "source.png"
        cv2.imwrite(str(photo_path), cv2.cvtColor(_srgb8(src), cv2.COLOR_RGB2BGR))
        print(f"demo: source = the model's image of known parameters {json.dumps(truth.to_dict())}")
    else:
        photo_path = Path(args.photo)
    timings["source_s"] = time.perf_counter() - t
    # 4. analysis and search ----------------------------------------------------------------
    t = time.perf_counter()
    analysis = analyze_photo(str(photo_path))
    timings["analyze_s"] = time.perf_counter() - t
    sky_frame = analysis.sky_for_frame(H, W)
    st = EstimateSettings(ranges=ranges, ga=GASettings(n_max=args.generations, eps_O=args.eps), seed=args.seed,
                          top_k=max(1, args.top_k))
    t = time.perf_counter()
    est = estimate(pre, st, target_hist=analysis.histogram, c_in=analysis.c_in, sky=sky_frame, progress=progress)
    timings["estimate_s"] = time.perf_counter() - t
    best = est.candidates[0]
    print(f"demo: best O = {best.O:.4f} {json.dumps(best.params.to_dict())}")

    # 5. apply and render ------------------------------------------------------------------------
    t = time.perf_counter()
    warns = bl_apply.apply_candidate(scene, vol_ob, sun_ob, best.params, pre.k_max, sky_frame)
    img, wall = bl_render.render(scene, samples=args.samples, seed=args.seed + 2)
    timings["cycles_render_s"] = wall
    timings["apply_render_s"] = time.perf_counter() - t
    cyc = img[..., :3]
    m = pre.mask()
    n_l = analysis.n_levels
    h_cyc = objective.histograms(np.moveaxis(cyc[m], -1, 0), n_l)
    h_pred = objective.histograms(np.moveaxis(best.image[m], -1, 0), n_l)
    O_model_cycles = objective.objective(h_cyc, h_pred)
    O_cycles_photo = objective.objective(h_cyc, analysis.histogram)
    rmse = float(np.sqrt(np.mean((cyc[m] - best.image[m]) ** 2)) / max(np.sqrt(np.mean(best.image[m] ** 2)), 1e-12))
    print(f"demo: Cycles render vs the model's prediction: O = {O_model_cycles:.4f}, relative RMSE = {rmse:.4f}; "
          f"render vs photo O = {O_cycles_photo:.4f}")

    # 6. outputs -----------------------------------------------------------------------------------
    photo8 = cv2.cvtColor(cv2.imread(str(photo_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    tiles = [(photo8, "source" if truth is not None else "photo", "model, known params" if truth else photo_path.name)]
    for c in est.candidates:
        tiles.append((_srgb8(c.image), f"#{c.rank} model O={c.O:.3f}",
                      f"s={c.params.sigma_t:.2f} b={c.params.beta:.2f} g={c.params.g:.2f}"))
    tiles.append((_srgb8(cyc), f"Cycles #1 O={O_cycles_photo:.3f}", f"vs model O={O_model_cycles:.3f}"))
    sheet = contact_sheet(tiles)
    cv2.imwrite(str(out / "contact_sheet.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(out / "render.png"), cv2.cvtColor(_srgb8(cyc), cv2.COLOR_RGB2BGR))
    blend = out / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend.resolve()))
    timings["total_s"] = time.perf_counter() - t_all
    result = {
        "truth": None if truth is None else truth.to_dict(),
        "candidates": [{"rank": c.rank, "O": c.O, "params": c.params.to_dict()} for c in est.candidates],
        "model_vs_cycles_O": O_model_cycles, "model_vs_cycles_rmse": rmse, "cycles_vs_photo_O": O_cycles_photo,
        "analysis": analysis.report(), "warnings": warns, "timings": timings,
        "volume": list(shape), "image": [W, H], "k_max": pre.k_max, "cycles_samples": args.samples,
        "search": {"n_iterations": est.search.n_iterations, "n_evals": est.search.n_evals,
                   "stop_reason": est.search.stop_reason},
    }
    with open(out / "result.json", "w") as f:
        json.dump(result, f, indent=1, default=float)
    print(f"demo: wrote {out / 'contact_sheet.png'}, {blend}, {out / 'result.json'} "
          f"in {timings['total_s']:.0f} s")
    return 0
