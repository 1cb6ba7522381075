"""``bench``: measure the precompute, the search and Cycles on one case (SPEC §7, §9).

Default case: the paper's Fig. 1 size, a procedural cloud of 194×122×194 voxels
seen at 320×240, 16×11 (σ_t, g) grid, n_m = 4 plus the higher-order tail, the best
available backend. The source image is synthetic (composed by the model from known
parameters, paper Fig. 5) so the bench needs no photograph; ``--photo`` uses one.

Prints progress on stderr and one JSON object on the last line of stdout. A field
that could not be measured is null, with the reason under "notes".
"""
from __future__ import annotations

import json
import platform
import sys
import tempfile
import time

import numpy as np

from ..core.model import compose as model, objective
from ..core.io import procedural
from ..core.errors import CloudInverseError
from ..core.params import Params, default_ranges

#: the parameters the synthetic source is made with (a bright, fairly thick cumulus)
TRUE_PARAMS = dict(L_in=4.0, g=0.6, beta=0.95, L_amb=0.05)


def add_arguments(p):
    p.add_argument("--json", action="store_true", help="(always on) print the JSON object last")
    p.add_argument("--volume", help="a .vdb instead of the procedural cloud")
    p.add_argument("--shape", type=int, nargs=3, default=list(procedural.DEFAULT_SHAPE),
                   metavar=("NX", "NY", "NZ"), help="procedural volume size (default 194 122 194)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--backend", default="auto", help="auto | numpy | opencl | all (each timed)")
    p.add_argument("--spp", type=int, default=None, help="multiple-scattering paths per pixel")
    p.add_argument("--paper", action="store_true", help="orders 2..4 only (the paper's n_m = 4, no tail)")
    p.add_argument("--photo", help="estimate against this photograph instead of a synthetic source")
    p.add_argument("--cycles-samples", type=int, default=64, help="Cycles samples per pixel")
    p.add_argument("--cycles-denoise", action="store_true",
                   help="OpenImageDenoise on the Cycles render (as an artist's final render)")
    p.add_argument("--cycles-floor", action="store_true",
                   help="render Cycles twice (two seeds) and report their O against each other "
                        "(equally noisy, so not the floor for the noise-free model: see experiment cycles)")
    p.add_argument("--no-cycles", action="store_true", help="skip the Cycles render")
    p.add_argument("--no-noise", action="store_true",
                   help="skip the second precompute (another seed) that measures the noise of f_m")
    p.add_argument("--seed", type=int, default=0)


def _log(msg):
    print(f"bench: {msg}", file=sys.stderr, flush=True)


def _scene(args):
    if args.volume:
        from ..core.io import vdb
        vol = vdb.read_vdb(args.volume)
        return procedural.scene_for_volume(vol, args.width, args.height), list(vol.shape)
    sc = procedural.default_scene(tuple(args.shape), args.width, args.height, seed=args.seed)
    return sc, list(sc.volume.shape)


def true_params(ranges) -> Params:
    """The synthetic source's parameters: TRUE_PARAMS, σ_t at 0.35 of the volume's
    range (default_ranges), no haze, a warm sun colour."""
    return Params(sigma_t=0.35 * ranges.sigma_t[1], kappa_a=(0.0, 0.0, 0.0), c_in=(1.0, 0.95, 0.85),
                  **TRUE_PARAMS)


def synthetic_sky(h, w):
    """A plain daylight gradient (linear RGB), brighter towards the horizon."""
    t = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    top, bottom = np.array([0.05, 0.12, 0.35], np.float32), np.array([0.35, 0.45, 0.6], np.float32)
    return np.broadcast_to(top + (bottom - top) * t, (h, w, 3)).copy()


def _source(args, pre, ranges):
    """(target histogram (3, n_L), c_in (3,), sky (H, W, 3), true Params or None)."""
    n_levels = 64
    if args.photo:
        from ..core.photo import analysis as ph
        an = ph.analyze_photo(ph.load_photo(args.photo), n_levels=n_levels)
        return an.histogram, np.asarray(an.c_in), an.sky_for_frame(pre.height, pre.width), None
    sky = synthetic_sky(pre.height, pre.width)
    true = true_params(ranges)
    img = model.compose_image(pre, true, sky)
    hist = objective.rgb_histograms(img.reshape(-1, 3)[pre.pixels], n_levels)
    return hist, np.asarray(true.c_in), sky, true


def compare_images(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray, n_levels: int = 64) -> tuple[float, float]:
    """(O, relative RMSE) of a reference render against the model over cloud pixels.

    pred, ref: (H, W, 3) linear; mask (H, W) bool. O is eq. 2 in display space;
    RMSE is over linear RGB, relative to the RMS of the reference.
    """
    a, b = pred[mask], ref[mask]
    ha = objective.rgb_histograms(a, n_levels)
    hb = objective.rgb_histograms(b, n_levels)
    O = float(objective.objective(ha, hb))
    rmse = float(np.sqrt(np.mean((a - b) ** 2)) / max(np.sqrt(np.mean(b ** 2)), 1e-12))
    return O, rmse


def ms_noise(pre_a, pre_b, params: Params, sky: np.ndarray) -> dict:
    """Monte Carlo noise of the multiple-scattering terms, from two seeds.

    Per-pixel relative noise of one run, sqrt(mean((a − b)²) / 2) / mean(a), over
    cloud pixels at the (g, σ) node nearest ``params``: per stored order, the tail
    (albedo node nearest β), and the whole composed image (linear, all channels).
    """
    gi = int(np.argmin(np.abs(pre_a.g - params.g)))
    si = int(np.argmin(np.abs(pre_a.sigma - params.sigma_t)))

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.sqrt(np.mean((a - b) ** 2) / 2.0) / max(abs(a.mean()), 1e-30))

    out = {"g": float(pre_a.g[gi]), "sigma_t": float(pre_a.sigma[si])}
    for j, k in enumerate(pre_a.orders):
        out[f"order_{int(k)}"] = rel(pre_a.multiple[j, gi, si], pre_b.multiple[j, gi, si])
    if pre_a.tail is not None:
        bi = int(np.argmin(np.abs(pre_a.tail_beta - params.beta)))
        out["tail"] = rel(pre_a.tail[bi, gi, si], pre_b.tail[bi, gi, si])
    ia, ib = model.compose_image(pre_a, params, sky), model.compose_image(pre_b, params, sky)
    m = pre_a.mask()
    out["image"] = rel(ia[m], ib[m])
    return out


def _cycles(core_scene, pre, cand, sky, samples, seeds, denoise=False):
    """Render the applied candidate in Cycles once per seed.

    Returns a list of (image (H, W, 3) linear, seconds), one per seed. The pixel
    filter is ~0 (0.01 px) as in tests/test_apply.py and ``experiment cycles``: the
    model samples each pixel at its centre, and Cycles' default 1.5 px filter would
    blur the reference against it."""
    return cycles_renders(core_scene, cand.params, pre.k_max, sky, samples, seeds,
                          (pre.width, pre.height), denoise=denoise, filter_size=0.01)


def cycles_renders(core_scene, params: Params, k_max: int, sky, samples: int, seeds,
                   resolution: tuple[int, int], denoise: bool = False, filter_size: float | None = None,
                   log=None):
    """Apply ``params`` to a fresh empty Blender scene built from ``core_scene`` and
    render it in Cycles once per seed (also ``experiment cycles``).

    sky: (H, W, 3) linear or None; resolution (width, height) px; filter_size: Cycles'
    pixel filter width in px (None: the scene's, 1.5). Returns a list of
    (image (H, W, 3) linear, seconds), one per seed."""
    import bpy
    from ..blender import apply, render, scene_io
    # an empty file: the startup file's cube and point light would be in the render
    bpy.ops.wm.read_homefile(use_empty=True)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        obs = scene_io.build_scene(core_scene, tmp)
        apply.apply_candidate(bpy.context.scene, obs["volume"], obs["sun"], params,
                              k_max=k_max, sky_image=sky)
        for seed in seeds:
            img, secs = render.render(bpy.context.scene, samples=samples, seed=seed,
                                      resolution=resolution, denoise=denoise, filter_size=filter_size)
            out.append((img[..., :3], secs))
            if log is not None:
                log(f"Cycles seed {seed}: {secs:.1f} s")
    return out


def run(args) -> int:
    from ..core.precompute import engine as pc
    from ..core.precompute import backends
    from ..core import pipeline

    notes = {}
    out = dict(precompute_s=None, precompute_backend=None, precomputed_mb=None, ga_iteration_ms=None,
               estimate_s=None, cycles_render_s=None, speedup_per_candidate=None, speedup_end_to_end=None,
               model_vs_cycles_O=None, model_vs_cycles_rmse=None, volume=None, image=[args.width, args.height])
    scene, shape = _scene(args)
    out["volume"] = shape
    ranges = default_ranges(scene.volume, scene.camera)
    kw = {} if args.spp is None else {"spp": args.spp}
    cfg = pc.PrecomputeConfig.paper(seed=args.seed, **kw) if args.paper else pc.PrecomputeConfig(seed=args.seed, **kw)
    names = backends.available() if args.backend == "all" else [args.backend]
    per_backend = {}
    pre = None
    for name in names:
        _log(f"precompute on {name} …")
        t0 = time.perf_counter()
        p = pc.precompute(scene, cfg, backend=name)
        dt = time.perf_counter() - t0
        per_backend[p.meta.get("backend", name)] = round(dt, 3)
        _log(f"  {dt:.1f} s, {p.nbytes() / 1e6:.1f} MB, {p.n_pixels} cloud pixels")
        if pre is None:
            pre, out["precompute_s"], out["precompute_backend"] = p, dt, p.meta.get("backend", name)
    out["precompute_backends_s"] = per_backend
    out["precomputed_mb"] = pre.nbytes() / 1e6
    out["cloud_pixels"] = pre.n_pixels
    out["k_max"] = pre.k_max

    hist, c_in, sky, true = _source(args, pre, ranges)
    if not args.no_noise:
        import dataclasses
        _log("second precompute (seed + 1) for the noise of f_m …")
        pre_b = pc.precompute(scene, dataclasses.replace(cfg, seed=cfg.seed + 1), backend=names[0])
        probe = true if true is not None else true_params(ranges)
        out["ms_noise"] = ms_noise(pre, pre_b, probe, sky)
        del pre_b
    settings = pipeline.EstimateSettings(ranges=ranges, seed=args.seed)
    _log("estimate (GA) …")
    t0 = time.perf_counter()
    est = pipeline.estimate(pre, settings, target_hist=hist, c_in=c_in, sky=sky)
    out["estimate_s"] = time.perf_counter() - t0
    out["ga_iteration_ms"] = est.timings.get("ga_iteration_ms")
    out["ga_iterations"] = est.timings.get("n_iterations")
    out["best_O"] = est.candidates[0].O if est.candidates else None
    _log(f"  {out['estimate_s']:.2f} s, {out['ga_iterations']} iterations, best O {out['best_O']}")

    if args.no_cycles:
        notes["cycles"] = "skipped (--no-cycles)"
    else:
        try:
            _log(f"Cycles render of the best candidate ({args.cycles_samples} spp) …")
            seeds = [args.seed, args.seed + 1] if args.cycles_floor else [args.seed]
            renders = _cycles(scene, pre, est.candidates[0], pipeline.resize_sky(sky, pre.height, pre.width),
                              args.cycles_samples, seeds, denoise=args.cycles_denoise)
            (ref, secs) = renders[0]
            out["cycles_render_s"] = secs
            out["cycles_denoise"] = bool(args.cycles_denoise)
            pred, mask = est.candidates[0].image, pre.mask()
            O, rmse = compare_images(pred, ref, mask)
            out["model_vs_cycles_O"], out["model_vs_cycles_rmse"] = O, rmse
            # Cycles' own noise at this sample count dominates the raw figures; the
            # same 3×3 box on both images (as tests/test_apply.py) shows the model error
            import cv2
            Ob, rmseb = compare_images(cv2.blur(pred, (3, 3)), cv2.blur(ref, (3, 3)), mask)
            out["model_vs_cycles_O_blur3"], out["model_vs_cycles_rmse_blur3"] = Ob, rmseb
            out["model_vs_cycles_mean_ratio"] = float(ref[mask].mean() / max(pred[mask].mean(), 1e-12))
            out["cycles_samples"] = args.cycles_samples
            if args.cycles_floor:
                # Cycles against itself at this sample count: both equally noisy, so their
                # histograms agree far better than either agrees with the noise-free model
                # (64 spp: 0.034 against model 0.29); the model's floor needs converged
                # references (experiment cycles)
                out["cycles_vs_cycles_O"], out["cycles_vs_cycles_rmse"] = compare_images(renders[1][0], ref, mask)
            _log(f"  {secs:.1f} s; model vs Cycles O {O:.4f}, relative RMSE {rmse:.4f}")
        except ImportError as e:
            notes["cycles"] = f"bpy not importable: {e}"
        except CloudInverseError as e:
            notes["cycles"] = str(e)

    if out["cycles_render_s"] and out["ga_iteration_ms"]:
        per_candidate_s = out["ga_iteration_ms"] / 1000.0 / settings.ga.n_individuals
        out["speedup_per_candidate"] = out["cycles_render_s"] / per_candidate_s
        out["speedup_end_to_end"] = 1000 * out["cycles_render_s"] / (out["precompute_s"] + out["estimate_s"])
    out["machine"] = {"python": platform.python_version(), "cpu_count": __import__("os").cpu_count()}
    if notes:
        out["notes"] = notes
    print(json.dumps(out, default=lambda o: float(o) if isinstance(o, np.floating) else str(o)))
    return 0
