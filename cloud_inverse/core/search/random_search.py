"""Uniform random search in the box: the floor any optimiser must beat."""
from __future__ import annotations

import numpy as np

from .problem import BudgetExhausted, Problem, SearchResult


def run(problem: Problem, seed: int = 0, batch: int = 20, budget: int | None = None, **_) -> SearchResult:
    """Batches of ``batch`` uniform samples until the problem's budget (or ``budget``) is spent."""
    rng = np.random.default_rng(seed)
    if budget is not None:
        problem.budget = problem.n_evals + budget
    if problem.budget is None:
        raise ValueError("random search needs an evaluation budget")
    history, it = [], 0
    total = problem.remaining()
    try:
        while problem.remaining() > 0:
            problem.evaluate(rng.random((batch, 5)))
            it += 1
            history.append(problem.best_o)
            problem.report(1 - problem.remaining() / total, "random")
    except BudgetExhausted:
        pass
    return problem.result("random", history, it, seed, "budget")
