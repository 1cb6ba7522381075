"""What every optimiser searches: normalised parameters → O, with a budget.

The five searched parameters (params.SEARCHED) are mapped from u ∈ [0, 1]^5 onto
their Ranges; κ_a comes out of the objective's per-channel linear search. Each
call of :meth:`Problem.evaluate` counts its individuals against ``budget`` (one
individual = one composed cloud image, every κ value of its linear search included),
offers them to the top-k list and polls cancel().
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import Cancelled, CloudInverseError
from ..params import Params, Ranges
from .topk import TopK


def kappa_grid(ranges: Ranges) -> np.ndarray:
    """κ values of the linear search: lo, lo + step, … ≤ hi (paper: 0, 0.1, …, 1)."""
    lo, hi = (float(x) for x in ranges.kappa_a)
    step = float(ranges.kappa_step)
    if step <= 0 or hi < lo:
        raise CloudInverseError(f"bad kappa_a range {ranges.kappa_a} / step {step}")
    n = int(np.floor((hi - lo) / step + 1e-9)) + 1
    return lo + step * np.arange(n)


@dataclass
class SearchResult:
    optimizer: str
    best: Params                     # incl. kappa_a and c_in
    O: float
    history: list                    # best O after each iteration (GA generation / batch)
    n_evals: int
    n_iterations: int
    top: list = field(default_factory=list)   # [(O, Params)] distinct, best first
    seed: int | None = None
    stop_reason: str = ""

    def to_dict(self) -> dict:
        return {"optimizer": self.optimizer, "O": self.O, "params": self.best.to_dict(),
                "n_evals": self.n_evals, "n_iterations": self.n_iterations,
                "history": [float(h) for h in self.history], "seed": self.seed,
                "stop_reason": self.stop_reason,
                "top": [{"O": o, "params": p.to_dict()} for o, p in self.top]}


class BudgetExhausted(Exception):
    """Raised inside an optimiser when the evaluation budget is spent."""


class Problem:
    """objective: a callable p5 (N, 5) → (O (N,), kappa (N, 3)) such as
    objective.KappaObjective; ranges: the search box; c_in: goes into every Params."""

    def __init__(self, objective, ranges: Ranges, c_in=(1.0, 1.0, 1.0), budget: int | None = None,
                 top_k: int = 5, top_tol: float = 0.05, progress=None, cancel=None):
        self.objective, self.ranges = objective, ranges
        self.c_in = tuple(float(x) for x in np.asarray(c_in).reshape(3))
        self.lo, self.hi = ranges.lo_hi()
        if np.any(self.hi < self.lo):
            raise CloudInverseError(f"a search range has hi < lo: {ranges.to_dict()}")
        self.budget = budget
        self.n_evals = 0
        self.top = TopK(top_k, top_tol)
        self.best_o, self.best_u, self.best_kappa = np.inf, None, None
        self.progress, self.cancel = progress, cancel

    def to_params(self, u: np.ndarray) -> np.ndarray:
        """(N, 5) normalised → (N, 5) parameter values."""
        return self.lo + np.clip(u, 0.0, 1.0) * (self.hi - self.lo)

    def params(self, u, kappa) -> Params:
        v = self.to_params(np.asarray(u)[None])[0]
        return Params(*(float(x) for x in v), kappa_a=tuple(float(k) for k in kappa), c_in=self.c_in)

    def remaining(self) -> int:
        return np.iinfo(np.int64).max if self.budget is None else self.budget - self.n_evals

    def evaluate(self, u: np.ndarray, partial: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """O (N,) and kappa (N, 3) for normalised u (N, 5), clipped into the box.

        With a budget, only the first ``remaining()`` rows are evaluated when
        ``partial`` (the rest get O = inf); BudgetExhausted when nothing is left,
        or (not ``partial``) when fewer than N evaluations are left.
        """
        if self.cancel is not None and self.cancel():
            raise Cancelled("estimation cancelled")
        u = np.clip(np.atleast_2d(np.asarray(u, np.float64)), 0.0, 1.0)
        n = u.shape[0]
        left = self.remaining()
        if left <= 0:
            raise BudgetExhausted
        if not partial and left < n:
            raise BudgetExhausted
        m = min(n, left)
        o = np.full(n, np.inf)
        kappa = np.zeros((n, 3))
        o[:m], kappa[:m] = self.objective(self.to_params(u[:m]))
        self.n_evals += m
        self.top.add(u[:m], o[:m], kappa[:m])
        i = int(np.argmin(o))
        if o[i] < self.best_o:
            self.best_o, self.best_u, self.best_kappa = float(o[i]), u[i].copy(), kappa[i].copy()
        return o, kappa

    def report(self, fraction: float, stage: str):
        if self.progress is not None:
            self.progress(float(min(max(fraction, 0.0), 1.0)), stage)

    def result(self, name: str, history, n_iterations: int, seed, stop_reason: str) -> SearchResult:
        if self.best_u is None:
            raise CloudInverseError("the search evaluated nothing (budget 0?)")
        top = [(float(o), self.params(u, k)) for u, o, k in zip(self.top.u, self.top.o, self.top.kappa)]
        return SearchResult(name, self.params(self.best_u, self.best_kappa), self.best_o,
                            list(map(float, history)), self.n_evals, n_iterations, top, seed, stop_reason)
