"""``experiment optimizers --runs N [--json]``: the paper's optimizer comparison (§5.1).

Mean and std of the final O for each optimizer over N runs with random starts (run i
uses seed i) at equal evaluation budgets: the GA's n + (n−1)·n_max, its generations
forced as in the paper. The source is the synthetic image of known parameters
(case.search_truth) unless --photo is given; "runs_O_le_0.02" counts the runs that
recover it (O ≤ 0.02).
"""
from __future__ import annotations

import time

import numpy as np

from ...core.errors import CloudInverseError
from .. import common
from . import case

DEFAULT_OPTIMIZERS = "memetic,ga,ga_sga,gd,gd1,cmaes,random"
#: a run whose final O is at most this has recovered the synthetic source
RECOVERED_O = 0.02


def add_arguments(p) -> None:
    case.add_search_arguments(p)
    p.add_argument("--optimizers", default=DEFAULT_OPTIMIZERS,
                   help=f"comma-separated optimizers to compare (default {DEFAULT_OPTIMIZERS})")
    p.add_argument("--objective", default="l1", help="histogram distance the optimizers minimise (default l1, eq. 2)")


def run(args) -> int:
    from ...core.search import optimizers
    names = [n.strip() for n in args.optimizers.split(",") if n.strip()]
    runs_by = optimizers()
    bad = [n for n in names if n not in runs_by]
    if bad or not names:
        raise CloudInverseError(f"unknown optimizer(s) {bad or [args.optimizers]} (choose from {', '.join(runs_by)})")
    log = common.logger(args.json)
    _, pre, ranges, target, info = case.search_case(args, log)
    out = compare(pre, ranges, target, names, args, log)
    out.update(info)
    if args.json:
        common.print_json(out)
    return 0


def compare(pre, ranges, target, names, args, log) -> dict:
    """Run each optimizer ``args.runs`` times on one budget → the JSON object."""
    from ...core.pipeline import make_problem
    from ...core.search import optimizers
    runs_by = optimizers()
    budget = case.search_settings(args, ranges, args.objective).eval_budget()
    results = {}
    for name in names:
        finals, evals, t = [], [], time.perf_counter()
        for seed in range(args.runs):
            s = case.search_settings(args, ranges, args.objective, name, seed)
            prob, obj = make_problem(pre, target.hist, target.c_in, target.sky, s,
                                     budget=None if name == "ga" else budget)
            try:
                res = runs_by[name](prob, seed=seed, **({"settings": s.ga} if name in ("ga", "memetic") else {}))
            finally:
                obj.close()
            finals.append(res.O)
            evals.append(res.n_evals)
        finals = np.array(finals)
        results[name] = r = {"mean": float(finals.mean()), "std": float(finals.std()),
                             "min": float(finals.min()), "max": float(finals.max()),
                             "mean_evals": float(np.mean(evals)), "seconds": time.perf_counter() - t,
                             "runs_O_le_0.02": int((finals <= RECOVERED_O).sum()),
                             "finals": [round(float(x), 5) for x in finals]}
        log(f"{name:8s} O = {r['mean']:.4f} ± {r['std']:.4f}  (min {r['min']:.4f}, max {r['max']:.4f}, "
            f"{r['mean_evals']:.0f} evals/run, {r['seconds']:.1f} s, {r['runs_O_le_0.02']} runs O ≤ {RECOVERED_O})")
    return {"experiment": "optimizers", "runs": args.runs, "budget": budget, "objective": args.objective,
            "generations": args.generations, "results": results}
