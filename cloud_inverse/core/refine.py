"""Refine Best: quiet terms around the best candidate, and a local polish on them.

The full precompute tabulates the terms on 16 σ × 11 g nodes, and each multiple-
scattering path is one sample of the joint (g, σ) mixture over all of them
(``precompute.backends.components``), so each node gets about 1/176 of a pixel's paths.
A candidate's image reads only its cubic stencil, 4 σ × 4 g nodes
(``model.compose.cubic_stencil``). A second precompute on those 16 nodes alone
(``PrecomputeConfig.sigma_nodes`` / ``g_nodes``) walks the same paths per pixel, and
each node gets 11× as many: the image of a dense candidate is far quieter, at about
the full precompute's time. Then a short local polish (``search.memetic.polish``) of
that candidate on the quiet terms, inside the nodes' span, so the candidate the panel
shows first, and that Apply writes, is the one whose quiet image matches the photo:
the model's Monte Carlo noise widens a dense candidate's histogram, and the search on
the full terms chose its parameters through that noise. The polish replaces the
candidate only for a gain of POLISH_MIN_GAIN, and one that ends on the nodes' span
edge is walked again around where it ended (ROUNDS).

Figures (docs/design-notes.md, "Refine Best"): on the bench cloud at σ_t 5, g 0.85,
the image's per-pixel noise (two seeds) 0.30 → 0.10, the image mean within 0.6 % of
the full terms', the walk 1.5× the full one's (dense paths are longer than the
grid's average).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from .model import compose as model
from .params import SEARCHED, Params
from .precompute import PrecomputeConfig
from .terms import Precomputed

#: evaluations of the polish on the quiet terms (a memetic run's final polish spends
#: a few thousand; this one starts at a converged candidate)
POLISH_BUDGET = 600
#: the O a polish must gain on the quiet terms to replace the candidate's parameters:
#: half the plausibility weight λ (search.plausible.WEIGHT, 2–4× the search's median
#: seed-to-seed spread of O). A smaller gain is a move along a near-degenerate valley:
#: on artist scene A a gain of 0.002 swapped a warm sun for a blue-white one and took
#: the candidate further from its Cycles render (docs/design-notes.md, "Refine Best")
POLISH_MIN_GAIN = 0.01


def stencil_nodes(grid: np.ndarray, x: float) -> np.ndarray:
    """The nodes (≤ 4,) of ``grid`` (increasing) that the cubic look-up of x reads."""
    idx, _ = model.cubic_stencil(grid, np.array([float(x)]))
    return np.asarray(grid, np.float64)[np.unique(idx[0])]


def refine_config(config: PrecomputeConfig, sigma: np.ndarray, g: np.ndarray, params: Params) -> PrecomputeConfig:
    """``config`` (the full precompute's, its σ nodes ``sigma`` (S,) and g nodes ``g``
    (G,): ``sigma_grid`` / ``g_grid`` of it) on the nodes of ``params``' stencil alone;
    the paths per pixel, the filter windows (widened at high g as on the whole g range:
    ``config.g_windows``) and the rest as the full precompute's. The narrowest window for
    every node was tried: better on a dense cloud against converged Cycles, far worse on
    a small thin one (docs/design-notes.md, "Refine Best", the windows)."""
    return dataclasses.replace(config, sigma_nodes=tuple(float(s) for s in stencil_nodes(sigma, params.sigma_t)),
                               g_nodes=tuple(float(v) for v in stencil_nodes(g, params.g)),
                               g_range=(float(g[0]), float(g[-1])))


def span_ranges(ranges, pre_q: Precomputed):
    """``ranges`` with σ_t and g narrowed to the quiet terms' nodes (their look-up
    clamps outside)."""
    def cut(r, grid):
        lo, hi = max(float(r[0]), float(grid[0])), min(float(r[1]), float(grid[-1]))
        return (lo, hi) if hi >= lo else (float(grid[0]), float(grid[-1]))
    return dataclasses.replace(ranges, sigma_t=cut(ranges.sigma_t, pre_q.sigma), g=cut(ranges.g, pre_q.g))


def polish(pre_q: Precomputed, candidate, settings, target, c_in, sky, light_stats=None,
           structure_target=None, budget: int = POLISH_BUDGET, cancel=None, progress=None):
    """``candidate`` (pipeline.Candidate, from the full terms) polished on the quiet
    terms ``pre_q``: the search's objective and light rule (``settings``; target (3,
    n_L) histogram, c_in (3,), sky (H, W, 3) linear at the terms' frame), its ranges
    narrowed to the nodes (:func:`span_ranges`), ``budget`` evaluations (0: none, the
    candidate only scored and imaged on the quiet terms), ranked by
    O + λ·P with Plausible Clouds as the search was; its best replaces the candidate's
    parameters when its score gains at least POLISH_MIN_GAIN, else they stay (their light
    colour and κ_a too: the light rule's choice between near-tied colours can flip between
    two realisations of the terms). → (the new Candidate, the same rank, its image on
    the quiet terms; {"O_full", "O_quiet", "O", "polished", "evaluations"}): O_full the
    candidate's O on the full terms, O_quiet on the quiet ones before the polish."""
    from . import pipeline
    from .search import memetic, plausible
    from .model import structure
    s = dataclasses.replace(settings, ranges=span_ranges(settings.ranges, pre_q))
    prob, obj = pipeline.make_problem(pre_q, target, c_in, sky, s, progress, cancel, budget,
                                      structure_target, light_stats)
    if s.plausible:
        prob.prior, prob.weight = plausible.penalty_p5, plausible.WEIGHT
    u0 = prob.to_u(candidate.params.vector()[None])[0]
    prior0 = float(plausible.penalty_p5(prob.to_params(u0[None]))[0]) if s.plausible else 0.0
    try:
        o_quiet = exact_o(obj, candidate.params)
        if budget > 0:
            memetic.polish(prob, u0, seed=s.seed)
        # by the score the search ranks by, O + λ·P
        polished = budget > 0 and o_quiet + prob.weight * prior0 - float(prob.top.o[0]) >= POLISH_MIN_GAIN
        if polished:
            best, o, prior = (prob.params(prob.top.u[0], prob.top.kappa[0]), float(prob.top.raw[0]),
                              float(prob.top.prior[0]))
        else:
            best, o, prior = candidate.params, o_quiet, prior0
    finally:
        obj.close()
    cand = pipeline.Candidate(candidate.rank, o, best, model.compose_image(pre_q, best, sky), prior, refined=True)
    if structure_target is not None:
        cand.structure = structure.candidate_distance(pre_q, cand.image, best.sigma_t, structure_target,
                                                      seed=s.seed)
    return cand, {"O_full": float(candidate.O), "O_quiet": o_quiet, "O": cand.O, "polished": polished,
                  "O_polish": float(prob.top.raw[0]) if len(prob.top) else None, "evaluations": prob.n_evals}


def exact_o(obj, params: Params) -> float:
    """O of ``params`` exactly as they are, its light colour and κ_a included, on the
    terms of ``obj`` (model.objective.KappaObjective): the κ grid's nodes nearest its κ_a."""
    sc = obj.channel_scores(params.vector()[None], np.asarray(params.c_in, np.float32)[None])[0]   # (K, 3)
    k = np.abs(obj.kappas[:, None] - np.asarray(params.kappa_a, np.float64)[None]).argmin(axis=0)
    return float(sc[k, np.arange(3)].mean())


#: quiet precomputes at most: a polish that ends on its nodes' span edge (not the search
#: range's) is walked again around where it ended, once
ROUNDS = 2


def at_span_edge(params: Params, pre_q: Precomputed, ranges) -> bool:
    """True when σ_t or g of ``params`` sits on an end of the quiet terms' nodes that is
    not an end of the search ``ranges``: the polish was held there, not done."""
    for x, grid, (lo, hi) in ((params.sigma_t, pre_q.sigma, ranges.sigma_t), (params.g, pre_q.g, ranges.g)):
        tol = 1e-6 * max(abs(float(grid[-1]) - float(grid[0])), 1e-12)
        if (abs(x - grid[0]) <= tol and grid[0] > lo + tol) or (abs(x - grid[-1]) <= tol and grid[-1] < hi - tol):
            return True
    return False


def refine_best(scene, config: PrecomputeConfig, pre: Precomputed, est, settings, analysis, *,
                backend="auto", folder=None, use_cache: bool = True, progress=None, cancel=None,
                budget: int = POLISH_BUDGET, rounds: int = ROUNDS, index: int = 0):
    """Refine Best on an estimate ``est`` (pipeline.Estimate) of ``analysis`` (a
    PhotoAnalysis) on the full terms ``pre`` of (scene, config): the quiet precompute
    around its candidate ``index`` (the first; a keyed sequence's chosen one, with
    budget 0: imaged and scored there, not moved), cached as any other, then
    :func:`polish`; again around the polished candidate when the polish ended on its
    nodes' span edge (:func:`at_span_edge`), up to ``rounds`` precomputes. Returns (est with that
    candidate replaced, the last quiet terms, the report for result.json: the last
    round's nodes, seconds, the O before and after, the parameters' changes, ``rounds``).
    progress(fraction, stage) spans every step; cancel() → True raises errors.Cancelled."""
    from . import pipeline
    from .precompute.cache import cached_precompute
    report = progress or (lambda f, s: None)
    first = cand = est.candidates[index]
    t0 = time.perf_counter()
    sky = analysis.sky_for_frame(pre.height, pre.width)          # the quiet terms' frame is the full ones'
    light_stats, target = pipeline.light_stats_of(analysis), pipeline.structure_target_of(analysis)
    info, n = {}, 0
    while n < max(1, int(rounds)):
        lo, hi = (0.0, 0.7) if n == 0 and rounds > 1 else (0.7, 1.0) if n else (0.0, 1.0)
        t = time.perf_counter()
        cfg = refine_config(config, pre.sigma, pre.g, cand.params)
        pre_q = cached_precompute(scene, cfg, backend=backend, folder=folder, cancel=cancel, use_cache=use_cache,
                                  progress=lambda f, s: report(lo + 0.9 * (hi - lo) * f, f"refine: {s}"))
        t1 = time.perf_counter()
        cand, step = polish(pre_q, cand, settings, analysis.histogram, analysis.c_in, sky, light_stats=light_stats,
                            structure_target=target, budget=budget, cancel=cancel,
                            progress=lambda f, s: report(lo + (hi - lo) * (0.9 + 0.1 * f), "refine: polish"))
        step.update({"sigma_nodes": list(cfg.sigma_nodes), "g_nodes": list(cfg.g_nodes),
                     "precompute_s": t1 - t + info.get("precompute_s", 0.0),
                     "precompute_cached": bool(pre_q.meta.get("cache_hit")),
                     "polish_s": time.perf_counter() - t1 + info.get("polish_s", 0.0),
                     "O_full": float(first.O), "O_quiet": info.get("O_quiet", step["O_quiet"]),
                     "polished": step["polished"] or info.get("polished", False)})
        info, n = step, n + 1
        if not (step["polished"] and at_span_edge(cand.params, pre_q, settings.ranges)):
            break
    before, after = first.params.to_dict(), cand.params.to_dict()
    info.update({"rounds": n, "params_before": {k: before[k] for k in SEARCHED},
                 "params_after": {k: after[k] for k in SEARCHED}})
    cands = list(est.candidates)
    cands[index] = cand
    out = dataclasses.replace(est, candidates=cands,
                              timings={**est.timings, "refine_s": time.perf_counter() - t0})
    report(1.0, "refine: done")
    return out, pre_q, info
