"""The plausibility preference: cloud-like albedo β and asymmetry g when the histogram
cannot tell candidates apart (EstimateSettings.plausible, on by default).

A histogram ignores where pixels are and how the cloud would look under another sun,
so on real photographs very different clouds reach nearly the same O, and the plain
search often ends on an absorbing, isotropic one (β 0.5–0.6, g ≈ 0) that no water
cloud is (single-scattering albedo ≈ 1, Henyey–Greenstein g ≈ 0.8–0.9) and that looks
wrong once the sun or the camera moves (paper Figs. 10, 15). The rule, in two parts:

1. Score S = O + λ·P(β, g) (:func:`penalty`): P = 0 inside the plausible band
   (β ≥ BAND_BETA[0], g ∈ BAND_G) and rises to 1 far outside, λ = ``WEIGHT``. Since
   0 ≤ P < 1, the candidate ranked first by S is never more than λ worse in raw O than
   the best of the box search (step 2): the preference decides near-ties only. λ is
   2–4× the plain search's median seed-to-seed range of O on the shared photographs,
   O it cannot resolve itself (figures: docs/design-notes.md, "The plausibility
   preference").
2. A search constrained to the band (:func:`band_ranges`) supplies the plausible
   candidates: after the search over the whole box (exactly the search without the
   preference), the same optimiser runs in the band on ``BAND_SHARE`` × its
   evaluations more, and the two top lists are merged by S. Splitting one budget
   between the two instead cost the memetic search most of its precision (it is tuned
   on the full budget), and a penalty alone rarely left the implausible basin.

Candidates keep their raw O (the histogram difference); P is reported beside it.
Every optimiser works unchanged: both searches are plain runs on raw O, and S only
ranks their merged candidates (a Problem given ``prior`` would search on S itself:
the "penalty alone" alternative of the design notes). With the structure term
(Problem's ``structure``, issue #17) the merge ranks by O + λ·P + w_s·D, and ``scored``
says which searches run on O + w_s·D: "both", "band" (the box search matches the
histogram alone, as without the term) or "rank" (neither: D only ranks the merged
candidates). With "band" the first candidate's score is never above the box search's
best's, with "rank" never above the histogram-only search's first (same seed); on the
render-back cases a search on O + w_s·D sometimes ended in a worse basin than the
histogram's (notes: issue #17).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..params import Ranges
from .problem import Problem, SearchResult
from .topk import TopK

#: the plausible band of water clouds: albedo at least 0.97, g in [0.6, 0.9]
BAND_BETA = (0.97, 1.0)
BAND_G = (0.6, 0.9)
#: how far outside the band (in β and in g) the penalty reaches 1 − 1/e ≈ 0.63
SCALE_BETA = 0.3
SCALE_G = 0.3
#: λ: at most this much raw O is given up for plausibility (P < 1)
WEIGHT = 0.02
#: evaluations of the band search, as a share of the box search's (spent on top of them)
BAND_SHARE = 1.0


def penalty(beta, g) -> np.ndarray:
    """P(β, g) in [0, 1): 0 in the band, 1 − exp(−d) outside, d the L1 distance to the
    band in units of SCALE_BETA and SCALE_G. Linear at the band's edge (a candidate
    just outside pays little), bounded far away (so λ bounds the O given up)."""
    beta, g = np.asarray(beta, np.float64), np.asarray(g, np.float64)
    d = (np.maximum(BAND_BETA[0] - beta, 0.0) / SCALE_BETA
         + (np.maximum(BAND_G[0] - g, 0.0) + np.maximum(g - BAND_G[1], 0.0)) / SCALE_G)
    return -np.expm1(-d)


def penalty_p5(p5: np.ndarray) -> np.ndarray:
    """:func:`penalty` of parameter rows p5 (N, 5) in params.SEARCHED order → (N,)."""
    p5 = np.atleast_2d(p5)
    return penalty(p5[:, 3], p5[:, 1])


def band_ranges(ranges: Ranges) -> Ranges | None:
    """``ranges`` with β and g narrowed to the plausible band; None when the user's
    ranges leave the band no width (then only the box search runs)."""
    out = {}
    for name, band in (("beta", BAND_BETA), ("g", BAND_G)):
        lo, hi = (float(x) for x in getattr(ranges, name))
        lo, hi = max(lo, band[0]), min(hi, band[1])
        if not hi > lo:
            return None
        out[name] = (lo, hi)
    return dataclasses.replace(ranges, **out)


#: which searches score the structure term (search's ``scored``)
STRUCTURE_SCORED = ("both", "band", "rank")


def search(run, problem: Problem, weight: float | None = None, share: float | None = None,
           scored: str = "both") -> SearchResult:
    """Run optimiser ``run(problem) -> SearchResult`` with the preference.

    1. ``run(problem)`` exactly as without the preference (the box, raw O, the
       problem's budget: None lets the optimiser's own stop rules end it);
    2. ``run`` again on a Problem over :func:`band_ranges`, with ``share`` (default
       BAND_SHARE) × the evaluations step 1 spent, on top of them;
    3. both top lists merged by S = O + λ·P (λ = ``weight``, default WEIGHT) into
       ``problem.top`` (its size kept), best first.

    Since step 1's best is in the merged list with P < 1, the first candidate's raw O is
    at most λ above what the search would have returned without the preference (same
    seed). Returns step 1's result with the merged top list, both steps' evaluations,
    iterations and history (best raw O so far) counted; ``problem`` then scores S.
    ``scored`` (STRUCTURE_SCORED): the steps that run with the problem's structure term
    ("band": step 2 only; "rank": neither); it ranks the merge in any case."""
    weight = WEIGHT if weight is None else float(weight)
    share = BAND_SHARE if share is None else float(share)
    progress = problem.progress
    whole = 1.0 + max(share, 0.0)
    if progress is not None:
        problem.progress = lambda f, st: progress(f / whole, st)
    if scored not in STRUCTURE_SCORED:
        raise ValueError(f"scored must be one of {STRUCTURE_SCORED}, not {scored!r}")
    structure = problem.structure
    if scored != "both":
        problem.structure = None
    res = run(problem)
    problem.progress, problem.structure = progress, structure
    band = band_ranges(problem.ranges)
    runs = [(problem, res)]
    if band is not None and share > 0:
        budget = None if problem.budget is None else max(1, int(round(share * problem.n_evals)))
        sub = Problem(problem.objective, band, problem.c_in, budget=budget, top_k=problem.top.k,
                      top_tol=problem.top.tol, cancel=problem.cancel, look=problem.look, look_d=problem.look_d,
                      structure=None if scored == "rank" else problem.structure,
                      structure_weight=problem.structure_weight,
                      progress=None if progress is None else (lambda f, st: progress((1 + share * f) / whole, st)))
        runs.append((sub, run(sub)))
    # re-score both candidate lists by S in the box's coordinates (the box's first, so of
    # two equal entries the box search's stays, as it would without the band)
    pool = [(p.to_params(t.u), t.kappa, t.raw) for p, _ in runs for t in [p.top if p.shown is None else p.shown]]
    problem.top, problem.shown = TopK(problem.top.k, problem.top.tol), problem.new_shown()
    problem.best_o, problem.best_u, problem.best_kappa = np.inf, None, None
    problem.prior, problem.weight = penalty_p5, weight
    for values, kappa, raw in pool:
        problem.offer(values, kappa, raw)
    out = problem.result(res.optimizer, res.history, res.n_iterations, res.seed, res.stop_reason)
    for _, r in runs[1:]:
        out.n_evals += r.n_evals
        out.n_iterations += r.n_iterations
        out.history = list(np.minimum.accumulate(list(out.history) + list(r.history)))
    return out
