"""The paper's genetic algorithm (§4.2, after Goldberg 1989's simple GA).

- Genome: the five searched parameters (params.SEARCHED order), each quantised to a
  32-bit unsigned integer over its range (value = lo + int/(2^32−1)·(hi−lo)) and
  concatenated into one 160-bit string.
- n = 20 individuals, initialised with random bits.
- Fitness 1/(O+1) (O after the per-channel κ_a linear search, done inside the objective).
- Selection (the paper names none): binary tournament on fitness by default;
  ``selection="roulette"`` is Goldberg's SGA roulette wheel on linearly scaled fitness
  (the best expects ``c_mult`` = 2 copies, the mean 1, none negative; unscaled,
  1/(O+1) ∈ [0.33, 1] gives almost no selection pressure).
- The 32-bit strings are reflected Gray codes by default (``gray=False``: plain
  binary): a one-bit mutation then moves a parameter to a neighbouring level
  instead of across a Hamming cliff.
- Two-point crossover with probability ``p_crossover``; bit-flip mutation with
  probability ``p_mutation`` per bit (default 0.05).
- Defaults chosen on the synthetic source of ``experiment optimizers``, where they end
  at about half the final O of Goldberg's settings (``ga_sga``: plain binary, scaled
  roulette, 1/160 mutation); figures in docs/design-notes.md, "The GA's defaults".
- Elitism: the best individual is carried over unchanged (and not re-evaluated).
- Stop: best O < eps_O, or the best unchanged for n_suc generations, or n_max
  generations (paper 0.5, 20, 100); ``force_n_max`` runs all n_max (paper §5.1).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .problem import BudgetExhausted, Problem, SearchResult

BITS = 32
N_PARAMS = 5
_WEIGHTS = (2.0 ** np.arange(BITS - 1, -1, -1)) / (2.0 ** BITS - 1)


@dataclass
class GASettings:
    n_individuals: int = 20
    p_crossover: float = 0.9
    p_mutation: float = 0.05
    c_mult: float = 2.0
    selection: str = "tournament"    # or "roulette" (Goldberg's, on scaled fitness)
    tournament: int = 2
    gray: bool = True                # Gray-coded strings (no Hamming cliffs for bit mutation)
    eps_O: float = 0.5
    n_suc: int = 20
    n_max: int = 100
    force_n_max: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def decode(genomes: np.ndarray, gray: bool = False) -> np.ndarray:
    """(N, 160) bool/uint8 bits, MSB first per parameter → (N, 5) normalised in [0, 1].

    gray: the 32-bit strings are reflected Gray codes (binary bit i = XOR of Gray bits 0..i).
    """
    g = np.asarray(genomes, np.uint8).reshape(-1, N_PARAMS, BITS)
    if gray:
        g = np.cumsum(g, axis=-1, dtype=np.uint8) & 1
    return g.astype(np.float64) @ _WEIGHTS


def encode(u: np.ndarray, gray: bool = False) -> np.ndarray:
    """(N, 5) normalised → (N, 160) uint8 bits (nearest 32-bit level)."""
    q = np.round(np.clip(np.atleast_2d(u), 0, 1) * (2.0 ** BITS - 1)).astype(np.uint64)
    if gray:
        q = q ^ (q >> np.uint64(1))
    shifts = np.arange(BITS - 1, -1, -1, dtype=np.uint64)
    bits = (q[..., None] >> shifts) & np.uint64(1)
    return bits.reshape(q.shape[0], -1).astype(np.uint8)


def scaled_fitness(o: np.ndarray, c_mult: float = 2.0) -> np.ndarray:
    """Goldberg's linear scaling of f = 1/(O+1): f' = a f + b, mean kept, max = c_mult·mean."""
    f = 1.0 / (np.asarray(o, np.float64) + 1.0)
    fmax, fmin, favg = f.max(), f.min(), f.mean()
    if fmax - favg < 1e-12 * max(favg, 1e-300):
        return np.ones_like(f)
    if fmin > (c_mult * favg - fmax) / (c_mult - 1.0):
        a = (c_mult - 1.0) * favg / (fmax - favg)
        b = favg * (fmax - c_mult * favg) / (fmax - favg)
    else:  # scale as much as possible while keeping the worst at zero
        a = favg / (favg - fmin)
        b = -fmin * favg / (favg - fmin)
    return np.maximum(a * f + b, 0.0)


def _roulette(rng, weights, n):
    w = weights / weights.sum() if weights.sum() > 0 else np.full(weights.size, 1.0 / weights.size)
    return rng.choice(weights.size, size=n, p=w)


def next_generation(rng, pop, o, s: GASettings):
    """Elite + roulette-selected, crossed and mutated children → (new pop, n_children)."""
    n, L = pop.shape
    elite = int(np.argmin(o))
    n_child = n - 1
    n_pairs = (n_child + 1) // 2
    if s.selection == "tournament":
        entrants = rng.integers(0, n, size=(2 * n_pairs, s.tournament))
        winners = entrants[np.arange(2 * n_pairs), np.argmin(o[entrants], axis=1)]
        parents = winners.reshape(n_pairs, 2)
    else:
        parents = _roulette(rng, scaled_fitness(o, s.c_mult), 2 * n_pairs).reshape(n_pairs, 2)
    a, b = pop[parents[:, 0]].copy(), pop[parents[:, 1]].copy()
    cross = rng.random(n_pairs) < s.p_crossover
    cuts = np.sort(rng.integers(1, L, size=(n_pairs, 2)), axis=1)   # two-point crossover
    pos = np.arange(L)[None, :]
    seg = (pos >= cuts[:, :1]) & (pos < cuts[:, 1:]) & cross[:, None]
    a2 = np.where(seg, b, a)
    b2 = np.where(seg, a, b)
    kids = np.concatenate([a2, b2])[:n_child]
    flip = rng.random(kids.shape) < s.p_mutation
    kids = kids ^ flip.astype(kids.dtype)
    return np.concatenate([pop[elite:elite + 1], kids]), n_child


def run(problem: Problem, seed: int = 0, settings: GASettings | None = None, **kw) -> SearchResult:
    """The GA on ``problem``; kw override GASettings fields. Reproducible per seed."""
    s = settings or GASettings()
    if kw:
        s = GASettings(**{**asdict(s), **kw})
    rng = np.random.default_rng(seed)
    pop = rng.integers(0, 2, size=(s.n_individuals, BITS * N_PARAMS), dtype=np.uint8)
    history, it, reason = [], 0, "n_max"
    try:
        o, _ = problem.evaluate(decode(pop, s.gray))
        history.append(float(o.min()))
        unchanged = 0
        problem.report(0.0, "ga")
        while True:
            if not s.force_n_max and history[-1] < s.eps_O:
                reason = "eps_O"
                break
            if not s.force_n_max and unchanged >= s.n_suc:
                reason = "n_suc"
                break
            if it >= s.n_max:
                reason = "n_max"
                break
            pop, _ = next_generation(rng, pop, o, s)
            o_kids, _ = problem.evaluate(decode(pop[1:], s.gray))
            o = np.concatenate([[o.min()], o_kids])
            it += 1
            best = float(o.min())
            unchanged = unchanged + 1 if best >= history[-1] else 0
            history.append(min(best, history[-1]))
            problem.report(it / s.n_max, "ga")
    except BudgetExhausted:
        reason = "budget"
    problem.report(1.0, "ga")
    return problem.result("ga", history, it, seed, reason)
