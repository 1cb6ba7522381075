"""Optimisers over the five searched parameters (paper §4.2) and their baselines.

All share :class:`problem.Problem` (normalised parameter space, the κ_a linear search
inside the objective, the evaluation budget, top-k, progress/cancel) and return a
:class:`problem.SearchResult`. ``OPTIMIZERS`` maps names to ``run(problem, seed, **settings)``.
"""
from __future__ import annotations

from .problem import Problem, SearchResult, kappa_grid  # noqa: F401


def optimizers() -> dict:
    """name → run function; imported lazily so a caller pays only for what it uses."""
    from . import cmaes, ga, gd, memetic, random_search

    def ga_sga(problem, seed=0, **kw):
        """Goldberg's simple GA (plain binary, scaled roulette, 1/L mutation), run
        until the problem's budget is spent: the GA variant closest to the textbook."""
        kw.update(selection="roulette", gray=False, p_mutation=1.0 / 160, eps_O=0.0,
                  force_n_max=True, n_max=10 ** 9)
        r = ga.run(problem, seed, **kw)
        r.optimizer = "ga_sga"
        return r

    return {"ga": ga.run, "memetic": memetic.run, "ga_sga": ga_sga, "gd": gd.run, "gd1": gd.run_single, "cmaes": cmaes.run,
            "random": random_search.run}
