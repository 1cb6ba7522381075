"""The case the experiments run on: the volume and its framing, the precompute
through the cache, and for the search experiments the source (a synthetic image of
known parameters, or a photograph) with the search settings.
"""
from __future__ import annotations

import numpy as np

from ...core.errors import CloudInverseError
from ...core.params import Params, Ranges
from .. import common


def add_scene_arguments(p, spp_help: str) -> None:
    """--volume, --shape, --grid, --width, --height, --spp."""
    common.add_option(p, "volume")
    p.add_argument("--shape", type=int, nargs=3, default=None, metavar=("NX", "NY", "NZ"),
                   help="procedural volume size in voxels (default 194 122 194)")
    p.add_argument("--grid", type=int, default=None,
                   help="the procedural volume scaled to this many voxels along its longest axis (default 194)")
    common.add_option(p, "width")
    common.add_option(p, "height")
    common.add_option(p, "spp", help=spp_help)


def check_scene_arguments(args) -> None:
    common.require_at_least(args, width=1, height=1, spp=1, grid=8)
    if args.shape is not None:
        if args.volume:
            raise CloudInverseError("give --shape or --volume, not both")
        if min(args.shape) < 4:
            raise CloudInverseError(f"--shape needs at least 4 voxels per axis, got {list(args.shape)}")
    if args.volume:
        common.require_file(args.volume, ".vdb file")


def scene(args):
    """The core Scene of --volume, --shape or --grid (default: the procedural cloud
    at procedural.DEFAULT_SHAPE), framed at --width × --height."""
    from ...core.io.procedural import DEFAULT_SHAPE
    shape = args.shape
    if shape is None and args.grid:
        shape = tuple(max(8, int(round(s * args.grid / max(DEFAULT_SHAPE)))) for s in DEFAULT_SHAPE)
    return common.command_scene(args.volume, shape, args.width, args.height)


def ranges_for(scene) -> Ranges:
    from ...core.params import default_ranges
    return default_ranges(scene.volume, scene.camera)


# -- the search experiments (optimizers, objectives) ----------------------------------
#: multiple-scattering paths per pixel of the search experiments' precompute, far
#: fewer than the automatic count (500–3000): every run of every optimizer scores on
#: this one precompute, so its noise is common to all, and a cheap one keeps them quick
SEARCH_SPP = 64


def add_search_arguments(p) -> None:
    """The search experiments' options: the runs, the source, the scene, the budget."""
    p.add_argument("--runs", type=int, default=100, help="runs per optimizer, seeds 0..N-1 (default 100)")
    common.add_option(p, "json")
    common.add_option(p, "photo", help="a photograph as the source (default: the synthetic source)")
    add_scene_arguments(p, f"multiple-scattering paths per pixel in the precompute (default {SEARCH_SPP})")
    common.add_option(p, "generations", help="GA generations, forced: they set every optimizer's "
                                             "evaluation budget (default 100)")
    common.add_option(p, "cache")


def search_truth(ranges: Ranges) -> Params:
    """The synthetic source's known parameters (paper Fig. 5(a)): fixed fractions of
    the ranges, κ_a on the search's κ grid (so the κ search can find it exactly)."""
    from ...core.search import kappa_grid
    lo, hi = ranges.lo_hi()
    v = lo + np.array([0.35, 0.6 / 0.9, 0.3, 0.9, 0.1]) * (hi - lo)
    kg = kappa_grid(ranges)
    kap = tuple(float(kg[min(i, kg.size - 1)]) for i in (3, 2, 1))
    return Params(*map(float, v), kappa_a=kap, c_in=(1.0, 0.96, 0.9))


def search_case(args, log):
    """Check the options, then (scene, Precomputed, Ranges, common.Target, info) with
    info the JSON fields that say which source was used."""
    common.require_at_least(args, runs=1, generations=1)
    check_scene_arguments(args)
    if args.photo:
        common.require_file(args.photo, "photo")
    from ...core.precompute import PrecomputeConfig
    sc = scene(args)
    cfg = PrecomputeConfig(spp=SEARCH_SPP if args.spp is None else args.spp)
    pre, _ = common.precompute_cached(sc, cfg, folder=args.cache, log=log)
    ranges = ranges_for(sc)
    log(f"ranges: {ranges.to_dict()}")
    if args.photo:
        target = common.photo_target(args.photo, pre)
        log(f"photo: {args.photo}, c_in {np.round(target.c_in, 3).tolist()}")
        info = {"photo": str(args.photo)}
    else:
        target = common.synthetic_target(pre, search_truth(ranges))
        log(f"synthetic source: {target.truth.to_dict()}")
        info = {"source": "synthetic", "true": target.truth.to_dict()}
    info.update(volume=list(sc.volume.shape), image=[pre.width, pre.height], cloud_pixels=pre.n_pixels)
    return sc, pre, ranges, target, info


def search_settings(args, ranges: Ranges, objective: str = "l1", optimizer: str = "ga", seed: int = 0):
    """EstimateSettings of one run: the GA's --generations forced (they set the budget).
    The plausibility preference is off: these experiments compare the optimisers (and
    objectives) on the paper's objective alone, with equal evaluation budgets."""
    from ...core.pipeline import EstimateSettings
    from ...core.search.ga import GASettings
    ga = GASettings(n_max=args.generations, force_n_max=True)
    return EstimateSettings(ranges=ranges, optimizer=optimizer, ga=ga, objective=objective, seed=seed,
                            plausible=False)
