"""The paper's experiments (§5.1) on the project's own pipeline.

``experiment optimizers --runs N [--json]``: mean and std of the final O for each
optimiser over N runs with random starts (run i uses seed i), equal evaluation
budgets (the GA's n + (n−1)·n_max, its 100 generations forced as in the paper).
``experiment objectives --runs N``: Fig. 7, the histogram objective against the
pixel-wise squared difference on the aligned synthetic source (both scored by the
histogram O and by the display RMSE against the source).

``experiment cycles [--samples 1024 --cycles-seeds 2 --model-seeds 3] [--json]``: the
converged model-vs-Cycles check (SPEC §9, O ≤ 0.05): Cycles renders of the applied
parameters (their mean is the reference; the first two seeds against each other give
Cycles' own floor) against the model composed from one precompute per model seed (see
``cycles_experiment``). Default: the bench case (194×122×194 at 320×240, bench.TRUE_PARAMS),
~20 min on 2 cores.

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
    p.add_argument("which", choices=("optimizers", "objectives", "cycles"),
                   help="which experiment: optimizers (§5.1), objectives (Fig. 7), or cycles: the model "
                        "against converged Cycles renders of the same parameters (SPEC §9); its default, "
                        "the bench case at 2×1024 spp, takes ~20 min on 2 cores")
    p.add_argument("--runs", type=int, default=100, help="runs per optimiser (seeds 0..N-1)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--photo", help="a real photograph as the source (default: synthetic source)")
    p.add_argument("--volume", help="a .vdb density volume (default: the procedural cloud)")
    p.add_argument("--optimizers", default=DEFAULT_OPTIMIZERS, help=f"comma list (default {DEFAULT_OPTIMIZERS})")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--grid", type=int, default=None, help="shape of the procedural cloud's longest axis (default 194)")
    p.add_argument("--spp", type=int, default=None,
                   help="multiple-scattering paths per pixel in the precompute (default 64; cycles: the "
                        "backend's auto count, as the default PrecomputeConfig)")
    p.add_argument("--generations", type=int, default=100, help="GA generations (forced), sets the budget")
    p.add_argument("--objective", default="l1", help="histogram metric for 'optimizers'")
    p.add_argument("--cache", help="precompute cache folder (default: the user cache)")
    c = p.add_argument_group("cycles")
    c.add_argument("--shape", type=int, nargs=3, default=None, metavar=("NX", "NY", "NZ"),
                   help="procedural volume size (default 194 122 194; or --grid)")
    c.add_argument("--samples", type=int, default=1024, help="Cycles samples per pixel per seed (default 1024)")
    c.add_argument("--cycles-seeds", type=int, default=2,
                   help="Cycles renders (seeds 1..N); their mean is the reference (default 2)")
    c.add_argument("--model-seeds", type=int, default=3,
                   help="precomputes, one per seed 1..M, each scored against the reference (default 3)")
    c.add_argument("--params", default=None,
                   help="JSON object (or a .json file) of Params fields over the bench's synthetic "
                        "parameters, e.g. '{\"g\": 0.4, \"sigma_t\": 1.5}'")
    c.add_argument("--out", default=None, help="save the images here (.npy linear, .png display) and result.json")


# -- shared set-up: the volume, its precompute and a source ------------------------
def scene_for(args):
    from ..core.io import procedural
    if args.volume:
        from ..core.io import vdb
        vol = vdb.read_vdb(args.volume)
        return frame_volume(vol, args.width, args.height)
    shape = procedural.DEFAULT_SHAPE
    if getattr(args, "shape", None):
        return procedural.default_scene(tuple(args.shape), width=args.width, height=args.height)
    if args.grid:
        shape = tuple(max(8, int(round(s * args.grid / max(shape)))) for s in shape)
    return procedural.default_scene(shape, width=args.width, height=args.height)


def frame_volume(vol, width, height):
    """The procedural scene's framing for any volume: camera in front of it at 1.1× its
    width, looking slightly up, sun behind the camera's left shoulder."""
    from ..core.io import procedural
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
    from ..core.precompute import cache, engine as precompute
    cfg = precompute.PrecomputeConfig(spp=64 if args.spp is None else args.spp)
    t = time.perf_counter()
    pre = cache.cached_precompute(scene, cfg, folder=args.cache)
    log(f"precompute: {pre.n_pixels} cloud pixels, {time.perf_counter() - t:.1f} s"
        f"{' (cached)' if pre.meta.get('cache_hit') else ''}")
    return pre


def synthetic_source(pre, ranges: Ranges):
    """Fig. 5(a): known parameters inside the ranges (κ on the search grid) and a
    blue-gradient sky → (true Params, sky (H, W, 3), linear image (H, W, 3))."""
    from ..core.model import compose as model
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
    from ..core.model.objective import histograms
    if args.photo:
        from ..core.photo.analysis import analyze_photo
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
    if args.which == "cycles":
        return run_cycles(args)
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
                         "mean_evals": float(np.mean(evals)), "seconds": time.perf_counter() - t,
                         # recovery of a synthetic source: how many runs reach O ≤ 0.02
                         "runs_O_le_0.02": int((finals <= 0.02).sum()),
                         "finals": [round(float(x), 5) for x in finals]}
        r = results[name]
        log(f"{name:8s} O = {r['mean']:.4f} ± {r['std']:.4f}  (min {r['min']:.4f}, max {r['max']:.4f}, "
            f"{r['mean_evals']:.0f} evals/run, {r['seconds']:.1f} s)")
    return {"experiment": "optimizers", "runs": args.runs, "budget": budget, "objective": args.objective,
            "generations": args.generations, "results": results}


def objectives_experiment(pre, ranges, hist, c_in, sky, px, args, log) -> dict:
    from ..core.model import compose as model
    from ..core.colour import linear_to_srgb
    from ..core.model.objective import histograms, objective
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


# -- the model against Cycles (SPEC §9) -------------------------------------------
#: bands of distance to the silhouette (px, cv2.distanceTransform of the cloud mask) for
#: the ratio Cycles / model: the edge is where the pixel footprint and the MS filter
#: window act, the interior where multiple scattering carries the light
BANDS = ((0.0, 1.5), (1.5, 3.0), (3.0, 6.0), (6.0, np.inf))
#: Cycles' pixel filter width (px): the model samples each pixel at its centre, so Cycles'
#: 1.5 px default would blur the reference (as tests/test_apply.py)
CYCLES_FILTER_PX = 0.01
N_LEVELS = 64


def _band_name(lo: float, hi: float) -> str:
    return f"{lo:g}+" if not np.isfinite(hi) else f"{lo:g}-{hi:g}"


def _check_cycles_args(args) -> None:
    import os
    for name in ("samples", "cycles_seeds", "model_seeds", "width", "height"):
        v = getattr(args, name)
        if v < 1:
            raise CloudInverseError(f"--{name.replace('_', '-')} must be at least 1, got {v}")
    if args.spp is not None and args.spp < 1:
        raise CloudInverseError(f"--spp must be at least 1, got {args.spp}")
    if args.photo:
        raise CloudInverseError("the cycles experiment renders its own reference: --photo does not apply")
    if args.shape is not None:
        if args.volume:
            raise CloudInverseError("give --shape or --volume, not both")
        if min(args.shape) < 4:
            raise CloudInverseError(f"--shape needs at least 4 voxels per axis, got {list(args.shape)}")
    if args.volume and not os.path.isfile(args.volume):
        raise CloudInverseError(f".vdb file not found: {args.volume}")


def param_overrides(text: str | None) -> dict:
    """The Params fields given by ``--params``: a JSON object, or the path of a .json file
    holding one; checked for names and types ({} for None)."""
    import math
    import os
    if text is None:
        return {}
    raw = open(text, encoding="utf-8").read() if os.path.isfile(text) else text
    try:
        d = json.loads(raw)
    except json.JSONDecodeError as e:
        raise CloudInverseError(f"--params is neither JSON nor a file: {e.msg} at character {e.pos}") from None
    if not isinstance(d, dict):
        raise CloudInverseError("--params must be a JSON object of Params fields")
    fields = list(Params.__dataclass_fields__)
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise CloudInverseError(f"--params: unknown field(s) {unknown} (Params has {', '.join(fields)})")

    def num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    for k, v in d.items():
        ok = (isinstance(v, list) and len(v) == 3 and all(num(x) and x >= 0 for x in v)) \
            if k in ("kappa_a", "c_in") else num(v)
        if not ok:
            raise CloudInverseError(f"--params: bad value for {k}: {v!r}")
    return d


def cycles_params(overrides: dict, ranges: Ranges) -> Params:
    """The bench's synthetic parameters (bench.true_params, σ_t from ``ranges``) with
    ``overrides`` (param_overrides) over them; range-checked."""
    from .bench import true_params
    d = true_params(ranges).to_dict()
    d.update(overrides)
    p = Params.from_dict(d)
    if not (p.L_in >= 0 and -1 < p.g < 1 and p.sigma_t > 0 and 0 <= p.beta <= 1 and p.L_amb >= 0):
        raise CloudInverseError(f"--params out of range (L_in ≥ 0, −1 < g < 1, σ_t > 0, 0 ≤ β ≤ 1, "
                                f"L_amb ≥ 0): {p.to_dict()}")
    return p


def model_vs_reference(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray, dist: np.ndarray) -> dict:
    """Scores of a model image against a Cycles reference over the cloud pixels.

    pred, ref: (H, W, 3) linear; mask (H, W) bool; dist (H, W) px to the silhouette.
    O (eq. 2 at 64 levels) and RMSE relative to the reference (bench.compare_images),
    raw and with the same 3×3 box on both (takes out most Monte Carlo noise); the mean
    ratio Cycles / model over all cloud pixels and per band of ``dist`` (luminance =
    channel mean; None for an empty band).
    """
    import cv2
    from .bench import compare_images
    O, rmse = compare_images(pred, ref, mask, N_LEVELS)
    O_b, rmse_b = compare_images(cv2.blur(pred, (3, 3)), cv2.blur(ref, (3, 3)), mask, N_LEVELS)
    lp, lr = pred.mean(-1), ref.mean(-1)
    bands = {}
    for lo, hi in BANDS:
        sel = mask & (dist > lo) & (dist <= hi)
        bands[_band_name(lo, hi)] = float(lr[sel].mean() / max(lp[sel].mean(), 1e-12)) if sel.any() else None
    return {"O": O, "O_blur": O_b, "rmse": rmse, "rmse_blur": rmse_b,
            "mean_ratio": float(ref[mask].mean() / max(pred[mask].mean(), 1e-12)), "band_ratios": bands}


def _mean_std(rows: list[dict]) -> dict:
    """{metric: {mean, std}} over the per-seed rows (std over seeds, ddof 0); band ratios
    per band (None where a band is empty)."""
    out = {}
    for k in ("O", "O_blur", "rmse", "rmse_blur", "mean_ratio"):
        v = np.array([r[k] for r in rows])
        out[k] = {"mean": float(v.mean()), "std": float(v.std())}
    out["band_ratios"] = {}
    for b in rows[0]["band_ratios"]:
        v = [r["band_ratios"][b] for r in rows]
        out["band_ratios"][b] = None if None in v else {"mean": float(np.mean(v)), "std": float(np.std(v))}
    return out


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    return str(o)


def run_cycles(args) -> int:
    _check_cycles_args(args)
    overrides = param_overrides(args.params)
    log = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    out = cycles_experiment(args, overrides, log)
    if args.json:
        print(json.dumps(out, default=_jsonable))
    return 0


def cycles_experiment(args, overrides: dict, log) -> dict:
    """Model (one precompute per seed 1..M) against Cycles (the mean of seeds 1..N).

    Cycles renders the parameters written by Apply (blender.apply) into an empty file,
    pixel filter 0.01 px; the floor is Cycles seed 1 against seed 2, each at --samples spp
    (the reference, their mean, is less noisy than either). Returns the JSON object.

    Measured 2026-12-15 01:47 UTC, ``experiment cycles --width 160 --height 120 --samples 256``
    (bench cloud, 3460 cloud pixels, opencl, 3 px MS window, 154 s on 2 loaded cores): O 0.123 ±
    0.007 raw, 0.100 ± 0.010 blurred, RMSE 5.9 % / 2.6 %, mean ratio 1.004; floor O 0.082 —
    Cycles' noise at 256 spp, not the model, sets O there. The default (320×240, 2×1024 spp,
    3 model seeds, 13 min idle, 02:14 UTC): O 0.039 ± 0.003, blurred 0.043 ± 0.010, RMSE
    3.5 %, mean ratio 1.005, floor 0.026; ``--params '{"sigma_t": 1.02}'`` (midway between
    two σ nodes, 2 model seeds): O 0.052 ± 0.004 — and 0.041 ± 0.004 (mean ratio 1.002,
    floor 0.028, 03:54 UTC) once the model looked σ up cubically on 16 nodes.
    """
    import cv2
    from ..core.model import compose as model
    from ..core.precompute import engine as pc
    from .bench import compare_images, cycles_renders, synthetic_sky
    t_all = time.perf_counter()
    scene = scene_for(args)
    ranges = _ranges(scene)
    params = cycles_params(overrides, ranges)
    try:
        import bpy  # noqa: F401  (Cycles renders the reference; checked before the precomputes)
    except ImportError as e:
        raise CloudInverseError(f"the cycles experiment needs bpy (Blender as a Python module): {e}") from None
    W, H = int(scene.camera.width), int(scene.camera.height)
    sky = synthetic_sky(H, W)
    log(f"cycles experiment: volume {list(scene.volume.shape)}, {W}×{H}, params {params.to_dict()}")
    model_seeds = list(range(1, args.model_seeds + 1))
    cycles_seeds = list(range(1, args.cycles_seeds + 1))
    preds, pre_s, meta, mask, k_max, cfg = [], [], None, None, None, None
    for s in model_seeds:
        cfg = pc.PrecomputeConfig(seed=s, **({} if args.spp is None else {"spp": args.spp}))
        t = time.perf_counter()
        pre = pc.precompute(scene, cfg, backend="auto")
        pre_s.append(time.perf_counter() - t)
        if pre.n_pixels == 0:
            raise CloudInverseError("the cloud covers no pixel of the frame")
        preds.append(model.compose_image(pre, params, sky))
        if meta is None:
            meta, mask, k_max = pre.meta, pre.mask(), pre.k_max
        log(f"precompute seed {s}: {pre_s[-1]:.1f} s, {pre.n_pixels} cloud pixels, {pre.meta.get('backend')}")
        del pre
    log(f"Cycles: {len(cycles_seeds)} × {args.samples} spp, k_max {k_max} …")
    renders = cycles_renders(scene, params, k_max, sky, args.samples, cycles_seeds, (W, H),
                             filter_size=CYCLES_FILTER_PX, log=log)
    cyc = [img for img, _ in renders]
    ref = np.mean(cyc, axis=0)
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    rows = []
    for s, pred in zip(model_seeds, preds):
        r = {"seed": s, **model_vs_reference(pred, ref, mask, dist), "precompute_s": pre_s[len(rows)]}
        rows.append(r)
        log(f"model seed {s}: O {r['O']:.4f} (3×3 blur {r['O_blur']:.4f}), RMSE {100 * r['rmse']:.2f} % "
            f"({100 * r['rmse_blur']:.2f} %), mean ratio Cycles/model {r['mean_ratio']:.4f}, bands "
            + ", ".join(f"{b}: {'-' if v is None else f'{v:.4f}'}" for b, v in r["band_ratios"].items()))
    summary = _mean_std(rows)
    out = {"experiment": "cycles", "volume": list(scene.volume.shape), "image": [W, H],
           "cloud_pixels": int(mask.sum()), "params": params.to_dict(),
           "per_seed": rows, "summary": summary,
           "band_pixels": {_band_name(lo, hi): int((mask & (dist > lo) & (dist <= hi)).sum()) for lo, hi in BANDS},
           "floor_O": None, "floor_O_blur": None, "floor_rmse": None}
    if len(cyc) >= 2:
        # Cycles seed 1 against seed 2: the noise of ONE reference render; the mean of the
        # seeds that the model is scored against is less noisy than either
        out["floor_O"], out["floor_rmse"] = compare_images(cyc[0], cyc[1], mask, N_LEVELS)
        out["floor_O_blur"] = compare_images(cv2.blur(cyc[0], (3, 3)), cv2.blur(cyc[1], (3, 3)), mask, N_LEVELS)[0]
    out["config"] = {"cycles_samples": args.samples, "cycles_seeds": cycles_seeds,
                     "cycles_filter_px": CYCLES_FILTER_PX, "model_seeds": model_seeds, "n_levels": N_LEVELS,
                     "k_max": k_max, "backend": meta.get("backend"), "spp": meta.get("spp"),
                     "effective_spp": meta.get("effective_spp"), "paths_per_pixel": meta.get("paths_per_pixel"),
                     "ms_window": meta.get("ms_window"), "order_windows": meta.get("order_windows"),
                     "tail_window": meta.get("tail_window"), "code_version": meta.get("code_version"),
                     "precompute": cfg.to_dict()}
    out["timings"] = {"precompute_s": pre_s, "cycles_render_s": [s for _, s in renders],
                      "total_s": time.perf_counter() - t_all}
    sm = summary
    log(f"over {len(rows)} model seeds: O {sm['O']['mean']:.4f} ± {sm['O']['std']:.4f}, blurred "
        f"{sm['O_blur']['mean']:.4f} ± {sm['O_blur']['std']:.4f}, RMSE {100 * sm['rmse']['mean']:.2f} %, "
        f"mean ratio {sm['mean_ratio']['mean']:.4f}; Cycles floor O "
        f"{'-' if out['floor_O'] is None else format(out['floor_O'], '.4f')} "
        f"(seed 1 vs 2 at {args.samples} spp); {out['cloud_pixels']} cloud pixels, "
        f"{out['timings']['total_s']:.0f} s in all")
    if args.out:
        save_cycles_images(args.out, cyc, cycles_seeds, ref, preds, model_seeds, mask, sky, out)
        log(f"images and result.json in {args.out}")
    return out


def save_cycles_images(folder, cyc, cycles_seeds, ref, preds, model_seeds, mask, sky, result) -> None:
    """Write the experiment's images: linear .npy (H, W, 3) float32 and display .png
    (sRGB of the linear values, clipped) for each Cycles seed, the reference, each model
    seed; ratio_model<s>.png maps Cycles / model luminance after a 3×3 box on both over
    the cloud (white 1, red → 1.1 Cycles brighter, blue → 0.9; black off the cloud);
    mask.npy, sky.npy and result.json."""
    import os
    import cv2
    from ..core.colour import linear_to_srgb
    os.makedirs(folder, exist_ok=True)

    def save(name, img):
        np.save(os.path.join(folder, f"{name}.npy"), np.asarray(img, np.float32))
        disp = np.clip(linear_to_srgb(np.clip(img, 0.0, 1.0)), 0.0, 1.0)
        cv2.imwrite(os.path.join(folder, f"{name}.png"), (255 * disp[..., ::-1] + 0.5).astype(np.uint8))

    for s, img in zip(cycles_seeds, cyc):
        save(f"cycles_seed{s}", img)
    save("cycles_reference", ref)
    rb = cv2.blur(ref, (3, 3)).mean(-1)
    for s, img in zip(model_seeds, preds):
        save(f"model_seed{s}", img)
        ratio = rb / np.maximum(cv2.blur(img, (3, 3)).mean(-1), 1e-12)
        t = np.clip(np.abs(ratio - 1.0) / 0.1, 0.0, 1.0)
        rgb = np.ones(ratio.shape + (3,), np.float32)
        hi = ratio > 1.0
        rgb[..., 1] -= t
        rgb[..., 2] -= np.where(hi, t, 0.0)
        rgb[..., 0] -= np.where(hi, 0.0, t)
        rgb[~mask] = 0.0
        cv2.imwrite(os.path.join(folder, f"ratio_model{s}.png"), (255 * rgb[..., ::-1] + 0.5).astype(np.uint8))
    np.save(os.path.join(folder, "mask.npy"), mask)
    np.save(os.path.join(folder, "sky.npy"), sky)
    with open(os.path.join(folder, "result.json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=1, default=_jsonable)
