"""Gradient descent from random starts: the paper's baseline (§5.1, Fig. 9).

Finite-difference gradients (forward, step ``h`` in normalised parameter space) of
the same objective with the same κ_a search, then a backtracking line search along
the normalised negative gradient (steps ``step0``·2^-j, first improvement taken).
A start has converged when no step improves or the gradient vanishes: the
histogram objective is piecewise constant at fine scales and full of local minima,
which is the paper's point. ``run`` restarts from new random points until the
evaluation budget is spent (keeping the best); ``run_single`` is one start, as the
paper ran it.
"""
from __future__ import annotations

import numpy as np

from .problem import BudgetExhausted, Problem, SearchResult


def _descend(problem, rng, h, step0, n_line, history):
    x = rng.random(5)
    fx = problem.evaluate(x[None], partial=False)[0][0]
    history.append(problem.best_o)
    while True:
        probe = np.clip(x[None] + h * np.eye(5), 0, 1)
        dx = probe - x[None]
        fp = problem.evaluate(probe, partial=False)[0]
        grad = (fp - fx) / np.where(np.abs(dx.sum(1)) > 0, dx.sum(1), 1)
        norm = np.linalg.norm(grad)
        if not np.isfinite(norm) or norm == 0:
            return
        d = -grad / norm
        cand = np.clip(x[None] + (step0 * 0.5 ** np.arange(n_line))[:, None] * d[None], 0, 1)
        fc = problem.evaluate(cand, partial=False)[0]
        history.append(problem.best_o)
        better = np.nonzero(fc < fx)[0]
        if better.size == 0:
            return
        x, fx = cand[better[0]], fc[better[0]]


def run(problem: Problem, seed: int = 0, h: float = 0.01, step0: float = 0.2, n_line: int = 6,
        restarts: bool = True, **_) -> SearchResult:
    rng = np.random.default_rng(seed)
    history, starts = [], 0
    total = problem.remaining()
    try:
        while True:
            _descend(problem, rng, h, step0, n_line, history)
            starts += 1
            if problem.budget is not None:
                problem.report(1 - problem.remaining() / total, "gd")
            if not restarts:
                break
    except BudgetExhausted:
        pass
    return problem.result("gd" if restarts else "gd1", history, starts, seed,
                          "budget" if restarts else "converged")


def run_single(problem: Problem, seed: int = 0, **kw) -> SearchResult:
    return run(problem, seed, restarts=False, **kw)
