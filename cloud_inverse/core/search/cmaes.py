"""CMA-ES (Hansen's (μ/μ_w, λ) evolution strategy with rank-one and rank-μ updates,
cumulative step-size adaptation; "The CMA Evolution Strategy: A Tutorial", 2016),
a small numpy implementation in the normalised box [0, 1]^5.

Box constraint: candidates are evaluated clipped into the box, with a quadratic
penalty on the distance outside, so the distribution is pulled back inside.
Restarts when the step size collapses or the best stalls, until the evaluation
budget is spent, alternating global ones (random mean, IPOP: population doubled)
and local ones (around the best so far, σ = ``local_sigma``): the histogram
objective is piecewise constant at fine scales, so a converged run often sits on a
plateau next to a better one. λ = 20 by default, the GA's n.
"""
from __future__ import annotations

import numpy as np

from .problem import BudgetExhausted, Problem, SearchResult


def _one_run(problem, rng, lam, sigma0, history, m0=None, max_stall=15, tol_sigma=1e-7, tol_o=1e-4,
             box=True, C0=None, sigma_stop=0.0):
    """One CMA-ES run until the step collapses (below ``tol_sigma``, or ``sigma_stop``)
    or the best stalls (``max_stall`` generations without a ``tol_o`` improvement).
    box: candidates clipped into [0, 1]^5 with a quadratic penalty outside; False:
    ``problem`` takes any point (its own coordinates and constraint handling,
    memetic._BrightnessSpace). C0: the initial covariance (identity). Returns the final
    (step σ, covariance C) so a caller can go on from them."""
    n = 5
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / (w ** 2).sum()
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, np.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chin = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
    m = rng.random(n) if m0 is None else np.array(m0, np.float64)
    sigma = sigma0
    C = np.eye(n) if C0 is None else np.array(C0, np.float64)
    pc, ps = np.zeros(n), np.zeros(n)
    ev0, B = np.linalg.eigh(C)
    D = np.sqrt(np.maximum(ev0, 1e-20))
    best_run, stall, gen = np.inf, 0, 0
    while True:
        z = rng.standard_normal((lam, n))
        y = z @ (B * D).T
        x = m + sigma * y
        xc = np.clip(x, 0, 1) if box else x
        o, _ = problem.evaluate(xc, partial=True)
        f = o + ((x - xc) ** 2).sum(1)
        history.append(problem.best_o)
        problem.report(problem.n_evals / max(problem.budget, 1), "cmaes")
        gen += 1
        idx = np.argsort(f)[:mu]
        if f[idx[0]] < best_run - tol_o:
            best_run, stall = f[idx[0]], 0
        else:
            stall += 1
        yw = w @ y[idx]
        m = m + sigma * yw
        invsqrtC = B @ np.diag(1 / D) @ B.T
        ps = (1 - cs) * ps + np.sqrt(cs * (2 - cs) * mueff) * (invsqrtC @ yw)
        hsig = np.linalg.norm(ps) / np.sqrt(1 - (1 - cs) ** (2 * gen)) / chin < 1.4 + 2 / (n + 1)
        pc = (1 - cc) * pc + hsig * np.sqrt(cc * (2 - cc) * mueff) * yw
        yk = y[idx]
        C = ((1 - c1 - cmu) * C + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * C)
             + cmu * (yk.T * w) @ yk)
        sigma *= np.exp((cs / damps) * (np.linalg.norm(ps) / chin - 1))
        sigma = min(sigma, 1.0)
        C = np.triu(C) + np.triu(C, 1).T
        evals, B = np.linalg.eigh(C)
        D = np.sqrt(np.maximum(evals, 1e-20))
        if not np.all(np.isfinite(C)):
            return sigma0, None
        if sigma * D.max() < max(tol_sigma, sigma_stop) or stall >= max_stall:
            return sigma, C


def run(problem: Problem, seed: int = 0, lam: int = 20, sigma0: float = 0.3, local_sigma: float = 0.05,
        **_) -> SearchResult:
    rng = np.random.default_rng(seed)
    if problem.budget is None:
        raise ValueError("CMA-ES needs an evaluation budget")
    history, restarts = [], 0
    total = problem.remaining()
    n_global = 0
    try:
        while problem.remaining() > 0:
            if restarts % 2 == 1 and problem.best_u is not None:
                # local restart: a small search around the best so far (plateaus stall CSA)
                _one_run(problem, rng, lam, local_sigma, history, m0=problem.best_u)
            else:
                _one_run(problem, rng, lam * 2 ** n_global, sigma0, history)
                n_global += 1
            restarts += 1
            problem.report(1 - problem.remaining() / total, "cmaes")
    except BudgetExhausted:
        pass
    return problem.result("cmaes", history, len(history), seed, "budget")
