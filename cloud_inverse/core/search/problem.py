"""What every optimiser searches: normalised parameters → O, with a budget.

The five searched parameters (params.SEARCHED) are mapped from u ∈ [0, 1]^5 onto
their Ranges; κ_a comes out of the objective's per-channel linear search. Each
call of :meth:`Problem.evaluate` counts its individuals against ``budget`` (one
individual = one composed cloud image, every κ value of its linear search included),
offers them to the top-k list and polls cancel().

With a ``prior`` (search.plausible), what the optimisers see and the top-k list ranks
is the score S = O + weight·prior(values); the raw O and the prior are kept beside it,
so candidates still report the histogram difference. Without one, S is O. With a
``structure`` term (model.structure.ModelStructure, issue #17) S gains
structure_weight·D(values, kappa), D the distance between the candidate's and the
photograph's structure descriptors, kept beside O as well. With a
``look`` the candidates come from a second list, distinct by their predicted images
(topk.TopK's look); the optimisers' own list (``top``, which the memetic search reads)
stays as without it.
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
    top: list = field(default_factory=list)   # [(O, Params)] distinct, best (lowest S) first
    seed: int | None = None
    stop_reason: str = ""
    prior: list = field(default_factory=list)  # the prior P of each top entry (0 without one)
    weight: float = 0.0                        # λ of S = O + λ·P (0: no prior)
    structure: list = field(default_factory=list)  # the structure distance D of each top entry
    structure_weight: float = 0.0                  # w_s of S = O + λ·P + w_s·D (0: off)

    def to_dict(self) -> dict:
        return {"optimizer": self.optimizer, "O": self.O, "params": self.best.to_dict(),
                "n_evals": self.n_evals, "n_iterations": self.n_iterations,
                "history": [float(h) for h in self.history], "seed": self.seed,
                "stop_reason": self.stop_reason, "weight": self.weight,
                "structure_weight": self.structure_weight,
                "top": [{"O": o, "prior": float(q), "structure": float(d), "params": p.to_dict()}
                        for (o, p), q, d in zip(self.top, self.prior,
                                                self.structure or [0.0] * len(self.top))]}


#: the look-distinct candidate list holds this many × top_k sets and shows the first
#: top_k: a set that beats several look-alikes replaces them all, and near the end of a
#: search (the polish) that would leave fewer than top_k
SHOWN_RESERVE = 4


class BudgetExhausted(Exception):
    """Raised inside an optimiser when the evaluation budget is spent."""


class Problem:
    """objective: a callable p5 (N, 5) → (O (N,), kappa (N, 3)) such as
    objective.KappaObjective; ranges: the search box; c_in: goes into every Params
    (unless the objective has a ``light``, p5 (N, 5) → (N, 3): then each its own);
    prior: None or p5 (N, 5) → (N,) ≥ 0, added to O times ``weight``; look: None or
    (p5 (N, 5), kappa (N, 3)) → (N, D) display values of the images (model.looks.Looks),
    with look_d the mean difference under which two sets are one candidate; structure:
    None or (p5 (N, 5), kappa (N, 3)) → (N,) ≥ 0 structure distance, added to O times
    ``structure_weight`` (model.structure.ModelStructure)."""

    def __init__(self, objective, ranges: Ranges, c_in=(1.0, 1.0, 1.0), budget: int | None = None,
                 top_k: int = 5, top_tol: float = 0.05, progress=None, cancel=None,
                 prior=None, weight: float = 0.0, look=None, look_d: float = 0.0,
                 structure=None, structure_weight: float = 0.0):
        self.objective, self.ranges = objective, ranges
        self.c_in = tuple(float(x) for x in np.asarray(c_in).reshape(3))
        self.lo, self.hi = ranges.lo_hi()
        if np.any(self.hi < self.lo):
            raise CloudInverseError(f"a search range has hi < lo: {ranges.to_dict()}")
        self.budget = budget
        self.n_evals = 0
        self.top = TopK(top_k, top_tol)
        self.look, self.look_d = look, float(look_d)
        self.shown = self.new_shown()
        self.best_o, self.best_u, self.best_kappa = np.inf, None, None   # best_o: lowest S
        self.progress, self.cancel = progress, cancel
        self.prior, self.weight = prior, float(weight)
        self.structure, self.structure_weight = structure, float(structure_weight)

    def to_params(self, u: np.ndarray) -> np.ndarray:
        """(N, 5) normalised → (N, 5) parameter values."""
        return self.lo + np.clip(u, 0.0, 1.0) * (self.hi - self.lo)

    def new_shown(self) -> TopK | None:
        """An empty candidate list distinct by looks (None without ``look``)."""
        if self.look is None:
            return None
        return TopK(SHOWN_RESERVE * self.top.k, self.top.tol,
                    look=lambda u, kap: self.look(self.to_params(u), kap), d_min=self.look_d)

    def to_u(self, values: np.ndarray) -> np.ndarray:
        """(N, 5) parameter values → (N, 5) normalised (the inverse of to_params)."""
        span = np.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        return np.clip((np.atleast_2d(values) - self.lo) / span, 0.0, 1.0)

    def params(self, u, kappa) -> Params:
        """Params of normalised u (5,) at kappa (3,), with the light colour the objective
        lit it by (its per-candidate rule's, or ``c_in``). A light that picks one of
        several rules per row (light_colour.BestOfLights) is asked again by scoring
        exactly these values, and kappa is that score's: the pick it remembers is keyed by
        the values' bytes, which a round trip through another box's coordinates changes
        (the plausible band's candidates), and is forgotten when its memo fills (a search
        evaluates more rows than it holds); it then gave the first rule's colour, not the
        one the candidate's O was found with (artist scene A: O 0.365 reported, 0.540 for
        the colour written)."""
        v = self.to_params(np.asarray(u)[None])
        light = getattr(self.objective, "light", None)
        if light is not None and hasattr(light, "options"):
            kappa = self.objective(v)[1][0]
        c_in = self.c_in if light is None else tuple(float(x) for x in light(v)[0])
        return Params(*(float(x) for x in v[0]), kappa_a=tuple(float(k) for k in kappa), c_in=c_in)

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
        values = self.to_params(u[:m])
        o[:m], kappa[:m] = self.objective(values)
        self.n_evals += m
        if self.prior is None and self.structure is None:
            self.top.add(u[:m], o[:m], kappa[:m])
            if self.shown is not None:
                self.shown.add(u[:m], o[:m], kappa[:m])
        else:
            raw = o[:m].copy()
            o[:m], pen, st = self.score(values, kappa[:m], raw)
            for t in (self.top, self.shown):
                if t is not None:
                    t.add(u[:m], o[:m], kappa[:m], raw=raw, prior=pen, structure=st)
        self._keep_best(u, o, kappa)
        return o, kappa

    def score(self, values: np.ndarray, kappa: np.ndarray, raw: np.ndarray):
        """(S, prior, structure) (N,) each for parameter rows values (N, 5), their kappa
        (N, 3) and raw O (N,): S = O + weight·prior + structure_weight·structure."""
        raw = np.asarray(raw, np.float64)
        zero = np.zeros_like(raw)
        pen = zero if self.prior is None else np.asarray(self.prior(values), np.float64)
        st = zero if self.structure is None else np.asarray(self.structure(values, kappa), np.float64)
        return raw + self.weight * pen + self.structure_weight * st, pen, st

    def offer(self, values: np.ndarray, kappa: np.ndarray, raw: np.ndarray) -> None:
        """Take parameter sets found elsewhere (values (N, 5), kappa (N, 3), their raw O
        (N,)) into the top list and the best, scored (S) here; not counted as evaluations
        (search.plausible merges the band search's candidates with the box search's)."""
        if not len(raw):
            return
        u = self.to_u(values)
        raw = np.asarray(raw, np.float64)
        s, pen, st = self.score(values, np.atleast_2d(kappa), raw)
        for t in (self.top, self.shown):
            if t is not None:
                t.add(u, s, np.atleast_2d(kappa), raw=raw, prior=pen, structure=st)
        self._keep_best(u, s, np.atleast_2d(kappa))

    def _keep_best(self, u, o, kappa):
        i = int(np.argmin(o))
        if o[i] < self.best_o:
            self.best_o, self.best_u, self.best_kappa = float(o[i]), u[i].copy(), kappa[i].copy()

    def report(self, fraction: float, stage: str):
        if self.progress is not None:
            self.progress(float(min(max(fraction, 0.0), 1.0)), stage)

    def result(self, name: str, history, n_iterations: int, seed, stop_reason: str) -> SearchResult:
        if self.best_u is None:
            raise CloudInverseError("the search evaluated nothing (budget 0?)")
        t = self.top if self.shown is None else self.shown
        n = self.top.k                   # the shown list's first top_k
        top = [(float(o), self.params(u, k)) for u, o, k in zip(t.u[:n], t.raw[:n], t.kappa[:n])]
        # the raw O of the best: a list's first entry is the best S ever seen (an entry
        # leaves only for a better one), so its raw O is the best's
        scored = self.prior is not None or self.structure is not None
        best_o = float(t.raw[0]) if scored and len(t) else self.best_o
        return SearchResult(name, self.params(self.best_u, self.best_kappa), best_o,
                            list(map(float, history)), self.n_evals, n_iterations, top, seed, stop_reason,
                            [float(q) for q in t.prior[:n]], self.weight if self.prior is not None else 0.0,
                            [float(d) for d in t.structure[:n]],
                            self.structure_weight if self.structure is not None else 0.0)
