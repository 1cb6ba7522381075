"""Memetic search: the paper's GA, then a local CMA-ES polish of its best candidate.

The histogram objective is steep near the optimum (0.5 % in one parameter moves O by
≈ 0.03 on the synthetic source), piecewise constant at fine scales and, because a
histogram ignores where pixels are, it has long curved near-degenerate valleys
(L_in, g and β trade off) and separate basins. A GA finds a basin but rarely its
bottom; a local CMA-ES finds the bottom of the basin it starts in, crawling along
the valley, which takes most of the budget. So: the GA (``ga.run``: same genome,
operators, κ_a search) for ``ga_fraction`` of the budget, then local CMA-ES runs
(``cmaes._one_run``, λ = ``lam``, step ``sigma`` in the normalised box, restarted
from the best with the step shrunk by ``shrink`` down to ``sigma_min``) until the
budget is spent or O ≤ ``o_stop``. ``n_starts`` > 1 splits the budget into
independent (GA + polish) segments against wrong basins; measured on the synthetic
recovery it loses (1 of 20 seeds at 48×64 with 2 starts against 13–16 with one):
the crawl needs the whole budget, so the default is 1. Also measured and dropped:
a longer GA phase (30–50 %: 2–5 of 20) and short probes from the GA's top-3
candidates (6 of 20). Same Problem (top-k, progress, cancel, budget) as every other
optimiser; reproducible per seed.
"""
from __future__ import annotations

from dataclasses import asdict

import numpy as np

from . import ga
from .cmaes import _one_run
from .problem import BudgetExhausted, Problem, SearchResult


class _Segment:
    """A view of the Problem with its own evaluation allowance and its own best."""

    def __init__(self, problem: Problem, allowance: int):
        self.p = problem
        self.budget = min(allowance, problem.remaining())
        self.n_evals = 0
        self.best_o, self.best_u = np.inf, None

    def remaining(self) -> int:
        return self.budget - self.n_evals

    def evaluate(self, u, partial=True):
        u = np.atleast_2d(u)
        left = self.remaining()
        if left <= 0 or (not partial and left < u.shape[0]):
            raise BudgetExhausted
        m = min(u.shape[0], left)
        o = np.full(u.shape[0], np.inf)
        kap = np.zeros((u.shape[0], 3))
        o[:m], kap[:m] = self.p.evaluate(u[:m], partial=False)
        self.n_evals += m
        i = int(np.argmin(o))
        if o[i] < self.best_o:
            self.best_o, self.best_u = float(o[i]), np.clip(u[i], 0, 1).copy()
        self.report(0.0, "memetic")  # the CMA-ES phase reports nothing itself
        return o, kap

    def report(self, fraction, stage):
        # progress of the whole search by evaluations spent, whichever phase asks
        b = self.p.budget or 1
        self.p.report(1.0 - self.p.remaining() / b, "memetic")

    def result(self, *a, **k):
        return None


class _BrightnessSpace:
    """The polish's coordinates: y = u with L_in and L_amb replaced by the cloud's mean
    sun-lit and ambient brightness, L_in·A(g, σ, β) and L_amb·B(σ) (objective.TermTable
    .mean_terms), scaled so that y = u at the reference point ``u_ref``.

    Why: the histogram pins the cloud's brightness down within a fraction of a percent,
    and in the box coordinates that constraint is a thin curved sheet (L_in against g and
    β, L_amb against σ); here it is two axes, and the valley left is in (g, β) alone.
    Points whose u leaves the box are evaluated clipped with a quadratic penalty, as
    cmaes._one_run does in the box."""

    def __init__(self, seg: "_Segment", mean_terms, u_ref):
        self.seg, self.mean_terms = seg, mean_terms
        lo, hi = seg.p.lo, seg.p.hi
        self.lo, self.span = lo[[0, 4]], np.maximum(hi[[0, 4]] - lo[[0, 4]], 1e-300)
        self.ref = np.maximum(self._ab(np.atleast_2d(u_ref)), 1e-30)[0]

    def _ab(self, u):
        a, b = self.mean_terms(self.seg.p.to_params(u))
        return np.stack([a, b], 1)

    def to_u(self, y):
        y = np.atleast_2d(np.asarray(y, np.float64))
        u = y.copy()
        u[:, 1:4] = np.clip(y[:, 1:4], 0, 1)
        ab = np.maximum(self._ab(u), 1e-30)
        v = (self.lo + y[:, [0, 4]] * self.span) * self.ref / ab
        u[:, [0, 4]] = (v - self.lo) / self.span
        u[:, 1:4] = y[:, 1:4]
        return u

    def to_y(self, u):
        u = np.atleast_2d(np.asarray(u, np.float64))
        y = u.copy()
        v = (self.lo + u[:, [0, 4]] * self.span) * self._ab(u) / self.ref
        y[:, [0, 4]] = (v - self.lo) / self.span
        return y

    # the problem interface cmaes._one_run uses
    @property
    def best_o(self):
        return self.seg.best_o

    @property
    def n_evals(self):
        return self.seg.n_evals

    @property
    def budget(self):
        return self.seg.budget

    def report(self, fraction, stage):
        self.seg.report(fraction, stage)

    def evaluate(self, y, partial=True):
        u = self.to_u(y)
        uc = np.clip(u, 0, 1)
        o, kap = self.seg.evaluate(uc, partial=partial)
        return o + ((u - uc) ** 2).sum(1), kap


def run(problem: Problem, seed: int = 0, settings: ga.GASettings | None = None, n_starts: int = 1,
        ga_fraction: float = 0.1, lam: int = 20, sigma: float = 0.15, sigma_min: float = 0.01,
        shrink: float = 0.5, o_stop: float = 0.0, space: str = "brightness", max_stall: int = 15, **kw) -> SearchResult:
    """settings/kw: the GA phase's GASettings (its ε_O is replaced by ``o_stop``);
    budget: the problem's, or the GA's n + (n−1)·n_max when the problem has none."""
    s = settings or ga.GASettings()
    fields = asdict(s)
    if kw:
        s = ga.GASettings(**{**fields, **{k: v for k, v in kw.items() if k in fields}})
    if problem.budget is None:
        problem.budget = s.n_individuals + (s.n_individuals - 1) * s.n_max
    total = problem.remaining()
    share = max(total // max(int(n_starts), 1), s.n_individuals + lam)
    n_gen = max(1, int((ga_fraction * share - s.n_individuals) // max(s.n_individuals - 1, 1)))
    gs = ga.GASettings(**{**asdict(s), "n_max": min(s.n_max, n_gen), "eps_O": o_stop,
                          "force_n_max": False})
    rng = np.random.default_rng([seed, 1])
    history, n_iter, start = [], 0, 0
    try:
        while problem.remaining() > 0 and problem.best_o > o_stop:
            seg = _Segment(problem, share if start < n_starts - 1 else problem.remaining())
            try:
                ga.run(seg, seed=int(rng.integers(2 ** 31)), settings=gs)
                history.append(problem.best_o)
                step = sigma
                mean_terms = getattr(problem.objective, "mean_terms", None) if space == "brightness" else None
                while seg.remaining() > 0 and problem.best_o > o_stop:
                    if mean_terms is None:
                        _one_run(seg, rng, lam, step, history, m0=seg.best_u, max_stall=max_stall)
                    else:
                        bs = _BrightnessSpace(seg, mean_terms, seg.best_u)
                        _one_run(bs, rng, lam, step, history, m0=seg.best_u, box=False, max_stall=max_stall)
                    step = max(step * shrink, sigma_min)
                    n_iter += 1
            except BudgetExhausted:
                pass
            start += 1
            history.append(problem.best_o)
            problem.report(1 - problem.remaining() / max(total, 1), "memetic")
    except BudgetExhausted:
        pass
    problem.report(1.0, "memetic")
    history = list(np.minimum.accumulate(history)) if history else []
    return problem.result("memetic", history, n_iter, seed, "o_stop" if problem.best_o <= o_stop else "budget")
