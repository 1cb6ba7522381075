"""The paper's experiments (§5.1) on the project's own pipeline.

``experiment optimizers --runs N [--json]``: mean and std of the final O for each
optimiser over N runs with random starts (run i uses seed i), equal evaluation
budgets (the GA's n + (n−1)·n_max, its 100 generations forced as in the paper).
``experiment objectives --runs N``: Fig. 7, the histogram objective against the
pixel-wise squared difference on the aligned synthetic source (both scored by the
histogram O and by the display RMSE against the source).

Source: by default a synthetic image composed by the model from known parameters
(Fig. 5(a)) on the procedural default cloud; ``--photo P`` uses a photograph.
Volume: the procedural default (or ``--volume V.vdb``), precomputed through the cache.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from ..core.errors import CloudInverseError
from ..core.params import Params, Ranges

DEFAULT_OPTIMIZERS = "memetic,ga,ga_sga,gd,gd1,cmaes,random"


def add_arguments(p):
    p.add_argument("which", choices=("optimizers", "objectives"), help="which experiment")
    p.add_argument("--runs", type=int, default=100, help="runs per optimiser (seeds 0..N-1)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--photo", help="a real photograph as the source (default: synthetic source)")
    p.add_argument("--volume", help="a .vdb density volume (default: the procedural cloud)")
    p.add_argument("--optimizers", default=DEFAULT_OPTIMIZERS, help=f"comma list (default {DEFAULT_OPTIMIZERS})")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--grid", type=int, default=None, help="shape of the procedural cloud's longest axis (default 194)")
    p.add_argument("--spp", type=int, default=64, help="multiple-scattering paths per pixel in the precompute")
    p.add_argument("--generations", type=int, default=100, help="GA generations (forced), sets the budget")
    p.add_argument("--objective", default="l1", help="histogram metric for 'optimizers'")
    p.add_argument("--cache", help="precompute cache folder (default: the user cache)")


# -- shared set-up: the volume, its precompute and a source ------------------------
def scene_for(args):
    from ..core import procedural
    if args.volume:
        from ..core import vdb
        vol = vdb.read_vdb(args.volume)
        return frame_volume(vol, args.width, args.height)
    shape = procedural.DEFAULT_SHAPE
    if args.grid:
        shape = tuple(max(8, int(round(s * args.grid / max(shape)))) for s in shape)
    return procedural.default_scene(shape, width=args.width, height=args.height)


def frame_volume(vol, width, height):
    """The procedural scene's framing for any volume: camera in front of it at 1.1× its
    width, looking slightly up, sun behind the camera's left shoulder."""
    from ..core import procedural
    from ..core.scene import Camera, Scene, Sun
    lo, hi = vol.world_bounds()
    centre, span = 0.5 * (lo + hi), hi - lo
    dist = 1.1 * float(max(span[0], span[2]))
    eye = np.array([centre[0], lo[1] - dist, lo[2] + 0.25 * span[2]])
    target = np.array([centre[0], centre[1], lo[2] + 0.45 * span[2]])
    cam = Camera(camera_to_world=procedural.look_at(eye, target), width=int(width), height=int(height),
                 lens_mm=35.0, sensor_width_mm=36.0, sensor_height_mm=24.0, sensor_fit="AUTO",
                 clip_start=0.01 * dist, clip_end=100.0 * dist)
    to_sun = np.array([-0.45, -0.55, 0.70])
    return Scene(volume=vol, camera=cam, sun=Sun(direction=-to_sun / np.linalg.norm(to_sun), name="Sun"),
                 meta={"source": "vdb"})


def precomputed_for(scene, args, log):
    from ..core import cache, precompute
    cfg = precompute.PrecomputeConfig(spp=args.spp)
    t = time.perf_counter()
    pre = cache.cached_precompute(scene, cfg, folder=args.cache)
    log(f"precompute: {pre.n_pixels} cloud pixels, {time.perf_counter() - t:.1f} s"
        f"{' (cached)' if pre.meta.get('cache_hit') else ''}")
    return pre


def synthetic_source(pre, ranges: Ranges):
    """Fig. 5(a): known parameters inside the ranges (κ on the search grid) and a
    blue-gradient sky → (true Params, sky (H, W, 3), linear image (H, W, 3))."""
    from ..core import model
    from ..core.search import kappa_grid
    lo, hi = ranges.lo_hi()
    v = lo + np.array([0.35, 0.6 / 0.9, 0.3, 0.9, 0.1]) * (hi - lo)
    kg = kappa_grid(ranges)
    kap = tuple(float(kg[min(i, kg.size - 1)]) for i in (3, 2, 1))
    true = Params(*map(float, v), kappa_a=kap, c_in=(1.0, 0.96, 0.9))
    h = np.linspace(0, 1, pre.height)[:, None, None]
    sky = (np.array([0.10, 0.22, 0.55]) * (0.6 + 0.6 * h) * np.ones((1, pre.width, 1))).astype(np.float32)
    return true, sky, model.compose_image(pre, true, sky)


def source_inputs(pre, args, ranges, log):
    """(target histogram (3, n_L), c_in, sky (H, W, 3), aligned pixels (P, 3) or None, info)."""
    from ..core.objective import histograms
    if args.photo:
        from ..core.photo import analyze_photo
        a = analyze_photo(args.photo)
        log(f"photo: {args.photo}, cloud fraction {a.cloud_fraction:.3f}, c_in {np.round(a.c_in, 3).tolist()}")
        return a.histogram, a.c_in, a.sky_for_frame(pre.height, pre.width), None, {"photo": str(args.photo)}
    true, sky, img = synthetic_source(pre, ranges)
    px = img.reshape(-1, 3)[pre.pixels]
    log(f"synthetic source: {true.to_dict()}")
    return histograms(px.T, 64), np.array(true.c_in), sky, px, {"source": "synthetic", "true": true.to_dict()}


def _ranges(scene):
    from ..core.params import default_ranges
    return default_ranges(scene.volume, scene.camera)


# -- the experiments -------------------------------------------------------------
def run(args) -> int:
    if args.runs < 1:
        raise CloudInverseError("--runs must be at least 1")
    from ..core.search import optimizers
    bad = [n for n in args.optimizers.split(",") if n.strip() and n.strip() not in optimizers()]
    if bad:
        raise CloudInverseError(f"unknown optimizer(s) {bad} (choose from {', '.join(optimizers())})")
    if args.photo and not __import__("os").path.isfile(args.photo):
        raise CloudInverseError(f"photo not found: {args.photo}")
    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    scene = scene_for(args)
    pre = precomputed_for(scene, args, log)
    ranges = _ranges(scene)
    log(f"ranges: {ranges.to_dict()}")
    hist, c_in, sky, px, info = source_inputs(pre, args, ranges, log)
    if args.which == "optimizers":
        out = optimizers_experiment(pre, ranges, hist, c_in, sky, args, log)
    else:
        if px is None:
            raise CloudInverseError("the objectives experiment needs the aligned synthetic source (no --photo)")
        out = objectives_experiment(pre, ranges, hist, c_in, sky, px, args, log)
    out.update(info)
    out["volume"] = list(scene.volume.shape)
    out["image"] = [pre.width, pre.height]
    out["cloud_pixels"] = pre.n_pixels
    if args.json:
        print(json.dumps(out))
    return 0


def _settings(args, ranges, objective="l1", optimizer="ga", seed=0):
    from ..core.pipeline import EstimateSettings
    from ..core.search.ga import GASettings
    ga = GASettings(n_max=args.generations, force_n_max=True)
    return EstimateSettings(ranges=ranges, optimizer=optimizer, ga=ga, objective=objective, seed=seed)


def optimizers_experiment(pre, ranges, hist, c_in, sky, args, log) -> dict:
    from ..core.pipeline import make_problem
    from ..core.search import optimizers
    runs_by = optimizers()
    names = [n.strip() for n in args.optimizers.split(",") if n.strip()]
    bad = [n for n in names if n not in runs_by]
    if bad:
        raise CloudInverseError(f"unknown optimizer(s) {bad} (choose from {', '.join(runs_by)})")
    s0 = _settings(args, ranges, args.objective)
    budget = s0.eval_budget()
    results = {}
    for name in names:
        finals, evals, t = [], [], time.perf_counter()
        for seed in range(args.runs):
            s = _settings(args, ranges, args.objective, name, seed)
            prob, obj = make_problem(pre, hist, c_in, sky, s, budget=None if name == "ga" else budget)
            try:
                res = runs_by[name](prob, seed=seed, **({"settings": s.ga} if name in ("ga", "memetic") else {}))
            finally:
                obj.close()
            finals.append(res.O)
            evals.append(res.n_evals)
        finals = np.array(finals)
        results[name] = {"mean": float(finals.mean()), "std": float(finals.std()),
                         "min": float(finals.min()), "max": float(finals.max()),
                         "mean_evals": float(np.mean(evals)), "seconds": time.perf_counter() - t}
        r = results[name]
        log(f"{name:8s} O = {r['mean']:.4f} ± {r['std']:.4f}  (min {r['min']:.4f}, max {r['max']:.4f}, "
            f"{r['mean_evals']:.0f} evals/run, {r['seconds']:.1f} s)")
    return {"experiment": "optimizers", "runs": args.runs, "budget": budget, "objective": args.objective,
            "generations": args.generations, "results": results}


def objectives_experiment(pre, ranges, hist, c_in, sky, px, args, log) -> dict:
    from ..core import model
    from ..core.colour import linear_to_srgb
    from ..core.objective import histograms, objective
    from ..core.pipeline import make_problem
    from ..core.search import ga
    results = {}
    for metric in ("l1", "pixel"):
        o_hist, rmse = [], []
        for seed in range(args.runs):
            s = _settings(args, ranges, metric, "ga", seed)
            prob, obj = make_problem(pre, px if metric == "pixel" else hist, c_in, sky, s)
            try:
                res = ga.run(prob, seed=seed, settings=s.ga)
            finally:
                obj.close()
            img = model.compose_image(pre, res.best, sky).reshape(-1, 3)[pre.pixels]
            o_hist.append(objective(histograms(img.T, hist.shape[1]), hist))
            rmse.append(float(np.sqrt(np.mean((linear_to_srgb(img) - linear_to_srgb(px)) ** 2))))
        results[metric] = {"O_mean": float(np.mean(o_hist)), "O_std": float(np.std(o_hist)),
                           "rmse_mean": float(np.mean(rmse)), "rmse_best": float(np.min(rmse)),
                           "rmse_worst": float(np.max(rmse))}
        r = results[metric]
        log(f"objective {metric:5s}: histogram O {r['O_mean']:.4f} ± {r['O_std']:.4f}, display RMSE "
            f"{r['rmse_mean']:.4f} (best {r['rmse_best']:.4f}, worst {r['rmse_worst']:.4f})")
    return {"experiment": "objectives", "runs": args.runs, "results": results}
