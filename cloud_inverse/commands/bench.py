"""``bench [--json]``: measure the precompute, the search and Cycles on one case.

Default case: the paper's Fig. 1 size, a procedural cloud of 194×122×194 voxels seen
at 320×240, the precompute's default (σ_t, g) grid, n_m = 4 plus the higher-order
tail, the best available backend. The source image is synthetic (the model's image
of the known parameters common.true_params, paper Fig. 5), so the bench needs no
photograph; ``--photo`` uses one.

Prints progress on stderr and one JSON object on the last line of stdout. A field
that could not be measured is null, with the reason under "notes".
"""
from __future__ import annotations

import dataclasses
import os
import platform
import time

import numpy as np

from ..core import limits
from ..core.errors import CloudInverseError
from ..core.io.procedural import DEFAULT_SHAPE
from ..core.model.objective import KappaObjective, StageClock
from ..core.params import Params, default_ranges
from . import common


def add_arguments(p):
    common.add_option(p, "json", help="(always on) print one JSON object on the last line of stdout")
    common.add_option(p, "volume")
    p.add_argument("--shape", type=common.int_in(limits.SHAPE_SIDE, "a side (voxels)"), nargs=3,
                   default=list(DEFAULT_SHAPE), metavar=("NX", "NY", "NZ"),
                   help="procedural volume size in voxels (default 194 122 194)")
    common.add_option(p, "width")
    common.add_option(p, "height")
    common.add_option(p, "backend", help="precompute backend: auto, numpy, opencl, or all (each timed; default auto)")
    common.add_option(p, "spp")
    common.add_option(p, "path_factor")
    p.add_argument("--paper", action="store_true", help="orders 2..4 only (the paper's n_m = 4, no tail)")
    common.add_option(p, "photo")
    p.add_argument("--cycles-samples", type=common.OPTIONS["samples"]["type"], default=64,
                   help="Cycles samples per pixel (default 64)")
    p.add_argument("--cycles-denoise", action="store_true",
                   help="OpenImageDenoise on the Cycles render (as an artist's final render)")
    p.add_argument("--cycles-floor", action="store_true",
                   help="render Cycles twice (two seeds) and report their O against each other "
                        "(equally noisy, so not the floor for the noise-free model: see experiment cycles)")
    p.add_argument("--no-cycles", action="store_true", help="skip the Cycles render")
    p.add_argument("--no-noise", action="store_true",
                   help="skip the second precompute (another seed) that measures the noise of f_m")
    common.add_option(p, "seed", help="seed of the cloud, the precompute and the search (default 0)")
    p.add_argument("--profile", action="store_true",
                   help="per-stage profile of the precompute and of a search iteration: a table on "
                        "stderr and the JSON's \"profile\"")


def ms_noise(pre_a, pre_b, params: Params, sky: np.ndarray) -> dict:
    """Monte Carlo noise of the multiple-scattering terms, from two seeds.

    Per-pixel relative noise of one run, sqrt(mean((a − b)²) / 2) / mean(a), over
    cloud pixels at the (g, σ) node nearest ``params``: per stored order, the tail
    (albedo node nearest β), and the whole composed image (linear, all channels).
    """
    from ..core.model import compose as model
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


def run(args) -> int:
    from ..core import pipeline
    from ..core.precompute import backends
    from ..core import precompute as pc

    common.require_frame(args.width, args.height)
    if args.photo:
        common.require_file(args.photo, "photo")
    log = common.logger(True, "bench: ")
    notes = {}
    out = dict(precompute_s=None, precompute_backend=None, precomputed_mb=None, ga_iteration_ms=None,
               estimate_s=None, cycles_render_s=None, speedup_per_candidate=None, speedup_end_to_end=None,
               model_vs_cycles_O=None, model_vs_cycles_rmse=None, volume=None, image=[args.width, args.height])
    scene = common.command_scene(args.volume, args.shape, args.width, args.height, seed=args.seed)
    out["volume"] = list(scene.volume.shape)
    ranges = default_ranges(scene.volume, scene.camera)
    kw = ({} if args.spp is None else {"spp": args.spp}) | {"path_factor": args.path_factor}
    cfg = pc.PrecomputeConfig.paper(seed=args.seed, **kw) if args.paper else pc.PrecomputeConfig(seed=args.seed, **kw)
    names = backends.available() if args.backend == "all" else [args.backend]
    per_backend = {}
    pre = None
    for name in names:
        log(f"precompute on {name} …")
        t0 = time.perf_counter()
        p = pc.precompute(scene, cfg, backend=name)
        dt = time.perf_counter() - t0
        per_backend[p.meta.get("backend", name)] = round(dt, 3)
        log(f"  {dt:.1f} s, {p.nbytes() / 1e6:.1f} MB, {p.n_pixels} cloud pixels")
        if pre is None:
            pre, out["precompute_s"], out["precompute_backend"] = p, dt, p.meta.get("backend", name)
    out["precompute_backends_s"] = per_backend
    out["precomputed_mb"] = pre.nbytes() / 1e6
    out["cloud_pixels"] = pre.n_pixels
    out["k_max"] = pre.k_max

    target = (common.photo_target(args.photo, pre) if args.photo
              else common.synthetic_target(pre, common.true_params(ranges)))
    if not args.no_noise:
        log("second precompute (seed + 1) for the noise of f_m …")
        pre_b = pc.precompute(scene, dataclasses.replace(cfg, seed=cfg.seed + 1), backend=names[0])
        out["ms_noise"] = ms_noise(pre, pre_b, target.truth or common.true_params(ranges), target.sky)
        del pre_b
    settings = pipeline.EstimateSettings(ranges=ranges, seed=args.seed)
    log("estimate (GA) …")
    clock = StageClock() if args.profile else None
    KappaObjective.PROFILE = clock
    try:
        t0 = time.perf_counter()
        est = pipeline.estimate(pre, settings, target_hist=target.hist, c_in=target.c_in, sky=target.sky)
        out["estimate_s"] = time.perf_counter() - t0
    finally:
        KappaObjective.PROFILE = None
    out["ga_iteration_ms"] = est.timings.get("ga_iteration_ms")
    out["ga_iterations"] = est.timings.get("n_iterations")
    out["best_O"] = est.candidates[0].O if est.candidates else None
    log(f"  {out['estimate_s']:.2f} s, {out['ga_iterations']} iterations, best O {out['best_O']}")

    out["first_candidates"] = first_candidates_figures(scene, cfg, names[0], pre, target, settings, est, log)

    if args.no_cycles:
        notes["cycles"] = "skipped (--no-cycles)"
    else:
        try:
            out.update(_cycles_figures(args, scene, pre, est.candidates[0], target.sky, log))
        except ImportError as e:
            notes["cycles"] = f"bpy not importable: {e}"
        except CloudInverseError as e:
            notes["cycles"] = str(e)

    if out["cycles_render_s"] and out["ga_iteration_ms"]:
        per_candidate_s = out["ga_iteration_ms"] / 1000.0 / settings.ga.n_individuals
        out["speedup_per_candidate"] = out["cycles_render_s"] / per_candidate_s
        out["speedup_end_to_end"] = 1000 * out["cycles_render_s"] / (out["precompute_s"] + out["estimate_s"])
    if args.profile:
        out["profile"] = {"precompute": precompute_profile(pre),
                          "estimate": estimate_profile(est, clock, settings.ga.n_individuals),
                          "search_iteration": iteration_profile(pre, target, settings)}
        print_profile(out["profile"], log)
    out["machine"] = {"python": platform.python_version(), "cpu_count": os.cpu_count()}
    if notes:
        out["notes"] = notes
    common.print_json(out)
    return 0


def _cycles_figures(args, scene, pre, best, sky, log) -> dict:
    """Render the best candidate in Cycles (one seed, two with --cycles-floor) and
    score the model's image of it against the render: the bench's Cycles fields."""
    log(f"Cycles render of the best candidate ({args.cycles_samples} spp) …")
    seeds = [args.seed, args.seed + 1] if args.cycles_floor else [args.seed]
    renders = common.cycles_renders(scene, best.params, pre.k_max, sky, args.cycles_samples, seeds,
                                    (pre.width, pre.height), denoise=args.cycles_denoise)
    ref, secs = renders[0]
    mask = pre.mask()
    # at 64 spp Cycles' own grain dominates the raw figures; the blurred ones show the model's error
    s = common.model_vs_render(best.image, ref, mask)
    log(f"  {secs:.1f} s; model vs Cycles O {s['O']:.4f}, relative RMSE {s['rmse']:.4f}")
    out = {"cycles_render_s": secs, "cycles_denoise": bool(args.cycles_denoise),
           "model_vs_cycles_O": s["O"], "model_vs_cycles_rmse": s["rmse"],
           "model_vs_cycles_O_blur3": s["O_blur"], "model_vs_cycles_rmse_blur3": s["rmse_blur"],
           "model_vs_cycles_mean_ratio": s["mean_ratio"], "cycles_samples": args.cycles_samples}
    if args.cycles_floor:
        # two equally noisy renders agree far better than either agrees with the
        # noise-free model: the model's floor needs converged references (experiment cycles)
        out["cycles_vs_cycles_O"], out["cycles_vs_cycles_rmse"] = common.compare_images(renders[1][0], ref, mask)
    return out


def first_candidates_figures(scene, cfg, backend, pre, target, settings, est, log) -> dict:
    """What the panel shows first when the precompute is not cached (core.first_candidates):
    seconds from Estimate to the quick pass's candidates (its precompute and search; the
    photo analysis is not counted), their best's O on the quick terms and re-scored on the
    full ones, beside the full search's best O."""
    from ..core import first_candidates as fc
    from ..core import pipeline
    from ..core import precompute as pc
    from ..core.model import compose as model
    from ..core.precompute import backends
    be = backends.get(backend)
    qs, qcfg = fc.quick_inputs(scene, cfg, be)
    t0 = time.perf_counter()
    q = pc.precompute(qs, qcfg, backend=be)
    t1 = time.perf_counter()
    qest = pipeline.estimate(q, settings, target_hist=target.hist, c_in=target.c_in, sky=target.sky)
    t2 = time.perf_counter()
    obj = KappaObjective(pre, target.hist, target.c_in, model.sky_at_pixels(pre, target.sky),
                         pipeline.kappa_grid(settings.ranges))
    try:
        on_full = float(obj(qest.candidates[0].params.vector()[None])[0][0])
    finally:
        obj.close()
    out = {"seconds": t2 - t0, "precompute_s": t1 - t0, "search_s": t2 - t1, "size": [q.width, q.height],
           "spp": qcfg.spp, "best_O_quick": qest.candidates[0].O, "best_O_on_full_terms": on_full,
           "full_best_O": est.candidates[0].O}
    log(f"  first candidates in {out['seconds']:.1f} s ({q.width}×{q.height}, {qcfg.spp} spp): best O "
        f"{out['best_O_quick']:.4f}, {on_full:.4f} on the full terms (full search {out['full_best_O']:.4f})")
    return out


# -- bench --profile: where the time goes ---------------------------------------------
def precompute_profile(pre) -> dict:
    """Seconds per precompute stage (engine's meta["timings"]) and the cache write.

    The random walk tallies every order 2..n_m and the tail along the same paths, so
    "multiple scattering walk" is one stage for all of them; the filter is per order."""
    import tempfile
    from ..core.precompute.cache import PrecomputeCache
    t = dict(pre.meta.get("timings", {}))
    st = {"geometry + sun depth": t.get("geometry_s"), "visible rays + single scattering": t.get("primary_s"),
          "multiple scattering walk (orders 2..n_m and tail)": t.get("multiple_s")}
    st.update({f"filter order {k[len('filter_order_'):-2]}": v for k, v in t.items() if k.startswith("filter_order_")})
    st["filter tail"] = t.get("filter_tail_s")
    st["store float16"] = t.get("store_s")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        PrecomputeCache(tmp).store("bench-profile", pre)
        st["cache write"] = time.perf_counter() - t0
    return {"stages_s": st, "total_s": t.get("total_s")}


def estimate_profile(est, clock, n_individuals: int) -> dict:
    """The estimate's search split into the objective's stages (clock, summed over the
    run) and the rest (the optimiser, top-k and look bookkeeping), per iteration
    (n_individuals evaluations)."""
    n_it = max(est.timings.get("n_evals", 0), 1) / n_individuals
    search = est.timings.get("search_s", 0.0)
    st = {k: 1000 * v / n_it for k, v in clock.seconds.items()} if clock else {}
    st["optimiser, top-k, looks (the rest)"] = 1000 * (search - sum(clock.seconds.values())) / n_it if clock else None
    return {"iterations": n_it, "search_s": search, "stages_ms_per_iteration": st}


def iteration_profile(pre, target, settings, iterations: int = 30) -> dict:
    """One search iteration by stage, timed over ``iterations`` GA-like generations on
    a fresh problem: decode (ga.decode of n random genomes), the objective's stages,
    top-k bookkeeping (Problem.evaluate minus the objective). Milliseconds per
    iteration: best (min) and median over the generations."""
    from ..core import pipeline
    from ..core.search import ga
    n = settings.ga.n_individuals
    prob, obj = pipeline.make_problem(pre, target.hist, target.c_in, target.sky, settings)
    rng = np.random.default_rng(settings.seed)
    rows = []
    try:
        for it in range(iterations + 1):
            genomes = rng.integers(0, 2, size=(n, ga.BITS * ga.N_PARAMS), dtype=np.uint8)
            obj.clock = StageClock()
            t0 = time.perf_counter()
            u = ga.decode(genomes, settings.ga.gray)
            t1 = time.perf_counter()
            prob.evaluate(u)
            t2 = time.perf_counter()
            r = {"decode": t1 - t0, **obj.clock.seconds}
            r["top-k bookkeeping (evaluate − objective)"] = (t2 - t1) - sum(obj.clock.seconds.values())
            r["total"] = t2 - t0
            if it:                                     # the first is a warm-up
                rows.append(r)
    finally:
        obj.close()
    keys = list(rows[0])
    return {"iterations": iterations, "backend": obj.backend,
            "best_ms": {k: 1000 * min(r.get(k, 0.0) for r in rows) for k in keys},
            "median_ms": {k: 1000 * float(np.median([r.get(k, 0.0) for r in rows])) for k in keys}}


def print_profile(prof: dict, log) -> None:
    """The profile as tables on stderr."""
    pc = prof["precompute"]
    log(f"profile: precompute {pc['total_s'] or 0:.2f} s")
    for k, v in pc["stages_s"].items():
        log(f"  {k:52s} {'-' if v is None else f'{v:8.3f} s'}")
    es = prof["estimate"]
    log(f"profile: estimate search {es['search_s']:.2f} s, {es['iterations']:.0f} iterations (ms per iteration)")
    for k, v in es["stages_ms_per_iteration"].items():
        log(f"  {k:52s} {'-' if v is None else f'{v:8.2f} ms'}")
    it = prof["search_iteration"]
    log(f"profile: one search iteration on {it['backend']} ({it['iterations']} generations; best / median ms)")
    for k in it["best_ms"]:
        log(f"  {k:52s} {it['best_ms'][k]:8.2f} {it['median_ms'][k]:8.2f}")
