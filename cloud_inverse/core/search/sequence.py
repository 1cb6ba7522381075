"""The coherent choice between keys of a sunset sequence (issue 14, paper §6 Figs. 13, 15).

Each key (a frame with its own photograph and sun direction) is estimated on its own
and keeps its near-best candidates. Several of them often match the photo about
equally well while looking different (a dense dark cloud and a thin bright one share
a histogram), and picking each key's best independently can make the sequence jump
between such basins from one key to the next. :func:`choose_sequence` picks one
candidate per key so that the look-defining parameters (σ_t, β, g) vary least along
the keys, among the candidates within ``margin`` of O of their key's best: a dynamic
programme over the keys (Viterbi), exact, O(K · C²) for K keys of C candidates. A key's
best is its rank-1 candidate, what a single-photo estimate applies (with Plausible
Clouds it need not have the lowest O: the ranking may put a cloud-like set first).

Distance between two parameter sets (dimensionless): the squared Euclidean distance of
(log σ_t, β, g), each normalised by its range: σ_t by log(hi / floor) with floor =
hi · SIGMA_FLOOR (σ_t below the floor counts as the floor; log because a change from
1 to 2 looks like one from 10 to 20), β and g by hi − lo. Squared, so the programme
prefers several small steps to one jump. The programme minimises the summed distance
plus O_WEIGHT × the O given up, so a key leaves its best only where that buys a real
drop in variation. Ties break towards the better rank.

Pure NumPy, no randomness.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CloudInverseError
from ..params import Params, Ranges

#: the look-defining parameters whose variation along the keys is minimised
LOOK = ("sigma_t", "beta", "g")
#: default O a key may give up against its own best for a coherent sequence (the issue's target)
MARGIN = 0.02
#: σ_t's log scale starts at this fraction of its range's top (σ_t = 0 has no log)
SIGMA_FLOOR = 1e-2
#: weight of the O given up in the programme's cost (Σ look distance + O_WEIGHT · Σ O
#: given up): a key leaves its own best only for a larger drop in look variation. At 1,
#: giving up the whole margin 0.02 must buy a squared look distance of 0.02 (σ_t by
#: ×1.9, or g by 0.13 of 0.9, or β by 0.14): a jump between basins (a dense dark cloud
#: against a thin bright one, ~0.3–0.5) is always worth it, a g of 0.86 against 0.9 is not
O_WEIGHT = 1.0


@dataclass
class KeyChoice:
    """What the sequence took at one key.

    index: the chosen candidate's position in that key's list (None: the key had no
    usable candidate); O: its objective; best_O: the O of the key's own best (rank 1);
    given_up: O − best_O (≤ the margin; negative when a lower-O candidate ranked below
    the best is taken); n_eligible: candidates within the margin; reason: one sentence
    for result.json."""
    index: int | None
    O: float | None
    best_O: float | None
    given_up: float | None
    n_eligible: int
    reason: str


@dataclass
class SequenceChoice:
    """The chosen sequence: one KeyChoice per key (input order); variation: the summed
    distance between consecutive usable keys of the chosen sets; independent_variation:
    the same for each key's own best; margin, o_weight: the O margin and weight used."""
    keys: list = field(default_factory=list)
    variation: float = 0.0
    independent_variation: float = 0.0
    margin: float = MARGIN
    o_weight: float = O_WEIGHT

    def to_dict(self) -> dict:
        return {"look": list(LOOK), "margin": self.margin, "o_weight": self.o_weight, "variation": self.variation,
                "independent_variation": self.independent_variation,
                "keys": [{"index": k.index, "O": k.O, "best_O": k.best_O, "given_up_O": k.given_up,
                          "n_eligible": k.n_eligible, "reason": k.reason} for k in self.keys]}


def look_vector(params: Params, ranges: Ranges) -> np.ndarray:
    """(3,) normalised (log σ_t, β, g) of ``params`` on ``ranges`` (see the module doc)."""
    s_hi = max(float(ranges.sigma_t[1]), 1e-300)
    floor = max(float(ranges.sigma_t[0]), s_hi * SIGMA_FLOOR)
    span = max(np.log(s_hi / floor), 1e-12)
    s = np.log(max(float(params.sigma_t), floor) / floor) / span
    b = (float(params.beta) - ranges.beta[0]) / max(ranges.beta[1] - ranges.beta[0], 1e-12)
    g = (float(params.g) - ranges.g[0]) / max(ranges.g[1] - ranges.g[0], 1e-12)
    return np.array([s, b, g], np.float64)


def look_distance(a: Params, b: Params, ranges: Ranges) -> float:
    """Squared distance of two parameter sets' looks (dimensionless, see the module doc)."""
    d = look_vector(a, ranges) - look_vector(b, ranges)
    return float(d @ d)


def choose_sequence(keys, ranges: Ranges, margin: float = MARGIN, o_weight: float = O_WEIGHT) -> SequenceChoice:
    """One candidate per key: the most coherent sequence within ``margin`` of O.

    keys: one list per key, in frame order, of (O, Params) candidates in rank order (the
    first is the key's own best; an empty list or None: a key that failed, skipped, and
    its neighbours are chained directly). ranges: the search ranges (normalisation).
    margin: the O a candidate may lose against its key's best and still be taken (≥ 0).
    o_weight: the cost of O given up against look variation (O_WEIGHT). Returns a
    SequenceChoice: the least Σ look distance + o_weight · Σ O given up.
    """
    if not np.isfinite(margin) or margin < 0:
        raise CloudInverseError(f"the O margin must be a number ≥ 0, got {margin}")
    usable = []   # (key position, [(candidate index, O, Params)] eligible, best O)
    out = [None] * len(keys)
    for k, cands in enumerate(keys):
        ok = [(i, float(o), p) for i, (o, p) in enumerate(cands or []) if np.isfinite(o)]
        if not ok:
            out[k] = KeyChoice(None, None, None, None, 0, "no candidate (the key failed)")
            continue
        best = ok[0][1]
        elig = [c for c in ok if c is ok[0] or c[1] <= best + margin]   # rank order kept
        usable.append((k, elig, best))
    if not usable:
        return SequenceChoice(out, 0.0, 0.0, margin, o_weight)

    # Viterbi: cost[j] = least total cost of a sequence ending in eligible candidate j
    vec = [np.array([look_vector(p, ranges) for _, _, p in elig]) for _, elig, _ in usable]
    gave = [np.maximum([o - best for _, o, _ in elig], 0.0) for _, elig, best in usable]
    cost = o_weight * gave[0]
    back = []
    for t in range(1, len(usable)):
        d = vec[t - 1][:, None, :] - vec[t][None, :, :]
        total = cost[:, None] + np.einsum("ijk,ijk->ij", d, d)
        prev = np.argmin(total, axis=0)          # first minimum: the better rank wins ties
        back.append(prev)
        cost = total[prev, np.arange(len(prev))] + o_weight * gave[t]
    pick = [int(np.argmin(cost))]
    for prev in reversed(back):
        pick.append(int(prev[pick[-1]]))
    pick.reverse()

    def variation(idx):
        return float(sum(np.sum((vec[t][idx[t]] - vec[t - 1][idx[t - 1]]) ** 2) for t in range(1, len(idx))))

    chosen_var, indep_var = variation(pick), variation([0] * len(usable))
    for t, (k, elig, best) in enumerate(usable):
        i, o, _ = elig[pick[t]]
        lost = o - best
        if pick[t] == 0:
            why = "its own best"
        else:
            what = (f"took rank {i + 1} (the same O)" if abs(lost) < 5e-5 else
                    f"took rank {i + 1}, giving up O {lost:.4f} (within the margin {margin:g})" if lost > 0 else
                    f"took rank {i + 1} (O {-lost:.4f} lower, ranked below the best as less cloud-like)")
            why = (f"{what} for a coherent sequence: look variation {chosen_var:.4f} against "
                   f"{indep_var:.4f} with each key's own best")
        out[k] = KeyChoice(i, o, best, lost, len(elig), why)
    return SequenceChoice(out, chosen_var, indep_var, margin, o_weight)


def union_ranges(ranges) -> Ranges:
    """The smallest Ranges holding every one of ``ranges`` (σ_t, β, g; the rest from the
    first): one normalisation for keys whose cameras gave different default ranges."""
    ranges = list(ranges)
    if not ranges:
        return Ranges()
    r0 = ranges[0]
    kw = {k: (min(getattr(r, k)[0] for r in ranges), max(getattr(r, k)[1] for r in ranges)) for k in LOOK}
    return Ranges(L_in=r0.L_in, L_amb=r0.L_amb, kappa_a=r0.kappa_a, kappa_step=r0.kappa_step, **kw)
