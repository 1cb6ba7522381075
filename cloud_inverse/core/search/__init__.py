"""Optimisers over the five searched parameters (paper §4.2) and their baselines.

All share :class:`problem.Problem` (normalised parameter space, the κ_a linear search
inside the objective, the evaluation budget, top-k, progress/cancel) and return a
:class:`problem.SearchResult`. ``OPTIMIZERS`` maps names to ``run(problem, seed, **settings)``.
"""
from __future__ import annotations

from .problem import Problem, SearchResult, kappa_grid  # noqa: F401


def optimizers() -> dict:
    """name → run function; imported lazily so a caller pays only for what it uses."""
    from . import cmaes, ga, gd, random_search
    return {"ga": ga.run, "gd": gd.run, "gd1": gd.run_single, "cmaes": cmaes.run,
            "random": random_search.run}
