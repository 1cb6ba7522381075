"""``experiment objectives --runs N [--json]``: paper Fig. 7, the histogram objective
against the pixel-wise squared difference.

The GA runs N times with each objective on the aligned synthetic source (so the
pixel-wise one is defined); both results are scored by the histogram O and by the
display RMSE against the source.
"""
from __future__ import annotations

import numpy as np

from ...core.errors import CloudInverseError
from .. import common
from . import case


def add_arguments(p) -> None:
    case.add_search_arguments(p)


def run(args) -> int:
    if args.photo:
        raise CloudInverseError("the objectives experiment needs the aligned synthetic source: --photo does not apply")
    log = common.logger(args.json)
    _, pre, ranges, target, info = case.search_case(args, log)
    out = compare(pre, ranges, target, args, log)
    out.update(info)
    if args.json:
        common.print_json(out)
    return 0


def compare(pre, ranges, target, args, log) -> dict:
    """GA runs with the histogram ("l1") and the pixel-wise ("pixel") objective → the JSON object."""
    from ...core.colour import linear_to_srgb
    from ...core.model import compose as model
    from ...core.model.objective import objective, rgb_histograms
    from ...core.pipeline import make_problem
    from ...core.search import ga
    results = {}
    px, hist = target.pixels, target.hist
    for metric in ("l1", "pixel"):
        o_hist, rmse = [], []
        for seed in range(args.runs):
            s = case.search_settings(args, ranges, metric, "ga", seed)
            prob, obj = make_problem(pre, px if metric == "pixel" else hist, target.c_in, target.sky, s)
            try:
                res = ga.run(prob, seed=seed, settings=s.ga)
            finally:
                obj.close()
            img = model.compose_image(pre, res.best, target.sky).reshape(-1, 3)[pre.pixels]
            o_hist.append(objective(rgb_histograms(img, hist.shape[1]), hist))
            rmse.append(float(np.sqrt(np.mean((linear_to_srgb(img) - linear_to_srgb(px)) ** 2))))
        results[metric] = r = {"O_mean": float(np.mean(o_hist)), "O_std": float(np.std(o_hist)),
                               "rmse_mean": float(np.mean(rmse)), "rmse_best": float(np.min(rmse)),
                               "rmse_worst": float(np.max(rmse))}
        log(f"objective {metric:5s}: histogram O {r['O_mean']:.4f} ± {r['O_std']:.4f}, display RMSE "
            f"{r['rmse_mean']:.4f} (best {r['rmse_best']:.4f}, worst {r['rmse_worst']:.4f})")
    return {"experiment": "objectives", "runs": args.runs, "results": results}
