"""Memetic search: the paper's GA, then local CMA-ES polishes of its best candidates.

The histogram objective is steep near the optimum, piecewise constant at fine scales
and, because a histogram ignores where pixels are, it has long curved near-degenerate
valleys and separate basins. On the synthetic source (known parameters), along the
valley the cloud's mean sun-lit brightness L_in·A(g, σ, β) and mean ambient
brightness L_amb·B(σ) (objective.TermTable.mean_terms) stay within 1 % while L_in
runs from 2.4 to 10, g from 0.57 to 0.79 and β from 0.95 to 0.58. So both phases
search in brightness coordinates (:class:`_BrightnessSpace`: L_in and L_amb replaced
by those two brightnesses), where that thin sheet becomes two axes:

1. ``n_ga`` independent runs of the GA (``ga.run``: same genome, operators, κ_a
   search; its genes read as brightness coordinates about the box centre), together
   ``ga_fraction`` of the budget;
2. ``n_probe`` short polishes (``probe`` evaluations each) from the GA runs' bests
   (then the distinct best so far): one GA's top candidates can all sit in one wrong
   basin or clipped corner;
3. local CMA-ES (``cmaes._one_run``, λ = ``lam``, step ``sigma``, initial axes
   ``y_scale``: the brightness axes are about 5× sharper) from the best probe,
   restarted from the best with the step shrunk by ``shrink`` down to ``sigma_min``,
   until the budget is spent or O ≤ ``o_stop``.

``space="box"`` polishes in the normalised box instead and ``ga_brightness=False``
runs the GA on the box genome; ``n_starts`` > 1 splits the budget into independent
(GA + polish) segments. The settings' figures, and the variants measured and dropped:
docs/design-notes.md, "The memetic search". Same Problem (top-k, progress, cancel,
budget) as every other optimiser; reproducible per seed.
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
        self.root = getattr(problem, "root", problem)      # the Problem under nested segments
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
        b = self.root.budget or 1
        self.root.report(1.0 - self.root.remaining() / b, "memetic")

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

    def __init__(self, seg: "_Segment", mean_terms, u_ref, penalty: bool = True):
        self.seg, self.mean_terms, self.penalty = seg, mean_terms, penalty
        lo, hi = seg.root.lo, seg.root.hi
        self.lo, self.span = lo[[0, 4]], np.maximum(hi[[0, 4]] - lo[[0, 4]], 1e-300)
        self.ref = np.maximum(self._ab(np.atleast_2d(u_ref)), 1e-30)[0]

    def _ab(self, u):
        a, b = self.mean_terms(self.seg.root.to_params(u))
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
        return (o + ((u - uc) ** 2).sum(1) if self.penalty else o), kap

    def result(self, *a, **k):
        return None


def _space_factory(objective, space):
    """(segment, u_ref, penalty=True) → search coordinates, or None for the box."""
    if space == "brightness" and hasattr(objective, "mean_terms"):
        return lambda seg, u, penalty=True: _BrightnessSpace(seg, objective.mean_terms, u, penalty)
    return None


def _polish(seg, u0, rng, mean_terms, lam, sigma, sigma_min, shrink, o_stop, max_stall, y_scale, history) -> int:
    """Local CMA-ES runs from u0 until ``seg``'s allowance is spent (BudgetExhausted) or
    O ≤ o_stop, each restarted from the segment's best with the step shrunk; → runs."""
    step, n, u = sigma, 0, u0
    C0 = None if y_scale is None else np.diag(np.asarray(y_scale, float) ** 2)
    try:
        while seg.remaining() > 0 and seg.root.best_o > o_stop:
            if mean_terms is None:
                _one_run(seg, rng, lam, step, history, m0=u, max_stall=max_stall)
            else:
                space = mean_terms(seg, u)
                _one_run(space, rng, lam, step, history, m0=space.to_y(u)[0], box=False,
                         max_stall=max_stall, C0=C0)
            step = max(step * shrink, sigma_min)
            u = seg.best_u
            n += 1
    except BudgetExhausted:
        n += 1
    return n


def run(problem: Problem, seed: int = 0, settings: ga.GASettings | None = None, n_starts: int = 1,
        ga_fraction: float = 0.2, lam: int = 20, sigma: float = 0.3, sigma_min: float = 0.01,
        shrink: float = 0.5, o_stop: float = 0.0, space: str = "brightness", max_stall: int = 15,
        ga_brightness: bool = True, y_scale=(0.2, 1.0, 0.5, 1.0, 0.2), n_probe: int = 2, probe: int = 240,
        n_ga: int = 2, **kw) -> SearchResult:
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
    n_ga = max(1, int(n_ga))
    n_gen = max(1, int((ga_fraction * share / n_ga - s.n_individuals) // max(s.n_individuals - 1, 1)))
    gs = ga.GASettings(**{**asdict(s), "n_max": min(s.n_max, n_gen), "eps_O": o_stop,
                          "force_n_max": False})
    rng = np.random.default_rng([seed, 1])
    history, n_iter, start = [], 0, 0
    try:
        while problem.remaining() > 0 and problem.best_o > o_stop:
            seg = _Segment(problem, share if start < n_starts - 1 else problem.remaining())
            try:
                mean_terms = _space_factory(problem.objective, space)
                # n_ga independent GA runs: each one's best is a probe start below
                starts = []
                for _ in range(n_ga):
                    sub = _Segment(seg, s.n_individuals + (s.n_individuals - 1) * gs.n_max)
                    gseg = sub if mean_terms is None or not ga_brightness else \
                        mean_terms(sub, np.full(5, 0.5), penalty=False)
                    ga.run(gseg, seed=int(rng.integers(2 ** 31)), settings=gs)
                    if sub.best_u is not None:
                        starts.append(sub.best_u)
                history.append(problem.best_o)
                polish = dict(lam=lam, sigma=sigma, sigma_min=sigma_min, shrink=shrink, o_stop=o_stop,
                              max_stall=max_stall, y_scale=y_scale, history=history)
                m0 = seg.best_u
                if n_probe > 1:
                    # short polishes of the GA's distinct best candidates; the best goes on
                    # (each at most an equal share with the final polish on small budgets)
                    allowance = min(int(probe), seg.remaining() // (n_probe + 1))
                    probes = [(seg.best_o, seg.best_u)]
                    for u0 in problem.top.u.copy():       # then the distinct best of all
                        if len(starts) >= n_probe:
                            break
                        if all(np.abs(u0 - x).max() > problem.top.tol for x in starts):
                            starts.append(u0)
                    for u0 in starts[:max(n_probe, 1)]:
                        sub = _Segment(seg, allowance)
                        n_iter += _polish(sub, u0, rng, mean_terms, **polish)
                        if sub.best_u is not None:
                            probes.append((sub.best_o, sub.best_u))
                    m0 = min(probes, key=lambda t: t[0])[1]
                n_iter += _polish(seg, m0, rng, mean_terms, **polish)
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


def polish(problem: Problem, u0, seed: int = 0, sigma: float = 0.1, lam: int = 20,
           y_scale=(0.2, 1.0, 0.5, 1.0, 0.2)) -> int:
    """The memetic search's last phase alone: local CMA-ES runs in brightness
    coordinates from normalised u0 (5,), restarted from the best with the step halved
    (down to 0.01), until ``problem``'s budget is spent; → runs. u0 is evaluated first,
    so the problem's best is never worse than u0's (core.refine polishes a candidate on
    quieter terms with it)."""
    if problem.budget is None:
        raise ValueError("polish needs a problem with a budget")
    rng = np.random.default_rng([seed, 2])
    seg = _Segment(problem, problem.remaining())
    try:
        seg.evaluate(np.atleast_2d(u0))
    except BudgetExhausted:
        return 0
    return _polish(seg, np.asarray(u0, np.float64), rng, _space_factory(problem.objective, "brightness"),
                   lam=lam, sigma=sigma, sigma_min=0.01, shrink=0.5, o_stop=0.0, max_stall=15,
                   y_scale=y_scale, history=[])
