"""The top-k DISTINCT parameter sets seen during a whole search, with their O.

Two sets are the same candidate when every searched parameter, normalised to its
range, differs by at most ``tol`` (Chebyshev distance in [0, 1]^5): the better of
the two is kept, so the list shows k genuinely different looks, not k copies of
the elite. With a ``look`` (model.looks, the plausibility preference) two sets are
the same candidate when their predicted images differ by less than ``d_min`` in mean
absolute display value instead: along the histogram's near-degenerate valleys sets far
apart in the box give the same picture. The ranking value ``o`` is the search's score
(O, or O + λ·P with the plausibility preference, + w_s·D with the structure term);
``raw``, ``prior`` and ``structure`` ride along (raw = o, prior = structure = 0 when
none is given).
"""
from __future__ import annotations

import numpy as np


class TopK:
    """k: the list's size; tol: the Chebyshev distance in the normalised box under which
    two sets are one candidate; look: None or (u (N, 5), kappa (N, 3)) → (N, D) display
    values of their images, with ``d_min`` the mean absolute difference under which two
    sets are one candidate (then ``tol`` is not used)."""

    def __init__(self, k: int = 5, tol: float = 0.05, look=None, d_min: float = 0.0):
        self.k, self.tol = max(1, int(k)), float(tol)
        self.look, self.d_min = look, float(d_min)
        self.u = np.zeros((0, 5))        # normalised parameters, best first
        self.o = np.zeros(0)
        self.kappa = np.zeros((0, 3))
        self.extra = np.zeros((0, 3))    # (raw O, prior, structure distance) of each entry
        self.desc = None                 # (len, D) the entries' looks (with ``look``)

    @property
    def raw(self) -> np.ndarray:
        return self.extra[:, 0]

    @property
    def prior(self) -> np.ndarray:
        return self.extra[:, 1]

    @property
    def structure(self) -> np.ndarray:
        return self.extra[:, 2]

    def add(self, u: np.ndarray, o: np.ndarray, kappa: np.ndarray, raw=None, prior=None,
            structure=None) -> None:
        """Offer N sets: u (N, 5) in [0, 1], o (N,) the ranking score, kappa (N, 3);
        raw (N,) their O (default o), prior (N,) their prior and structure (N,) their
        structure distance (default 0)."""
        u, o, kappa = np.atleast_2d(u), np.atleast_1d(o), np.atleast_2d(kappa)
        zero = np.zeros(o.shape)
        extra = np.stack([o if raw is None else np.atleast_1d(raw),
                          zero if prior is None else np.atleast_1d(prior),
                          zero if structure is None else np.atleast_1d(structure)], 1)
        worst = self.o[-1] if self.o.size >= self.k else np.inf
        order = np.argsort(o, kind="stable")
        desc = None
        if self.look is not None:
            # one batched call for every set that may enter (the worst only falls)
            may = order[o[order] < worst] if self.o.size >= self.k else order
            desc = np.zeros((o.size, 0))
            if may.size:
                # in the look's own dtype (float32: half the bytes for look_distance)
                d = np.asarray(self.look(u[may], kappa[may])).reshape(may.size, -1)
                desc = np.zeros((o.size, d.shape[1]), d.dtype)
                desc[may] = d
        for i in order:
            if o[i] >= worst and self.o.size >= self.k:
                break
            self._insert(u[i], float(o[i]), kappa[i], extra[i], None if desc is None else desc[i])
            worst = self.o[-1] if self.o.size >= self.k else np.inf

    def _insert(self, u, o, kappa, extra, desc=None):
        if self.o.size:
            if desc is None:
                near = np.abs(self.u - u).max(axis=1) <= self.tol
            else:
                near = look_distance(self.desc, desc) < self.d_min
            if near.any():
                if o >= self.o[near].min():
                    return
                keep = ~near                # the new one replaces every neighbour it beats
                self.u, self.o, self.kappa = self.u[keep], self.o[keep], self.kappa[keep]
                self.extra = self.extra[keep]
                if desc is not None:
                    self.desc = self.desc[keep]
        pos = int(np.searchsorted(self.o, o, side="right"))
        self.u = np.insert(self.u, pos, u, axis=0)[: self.k]
        self.o = np.insert(self.o, pos, o)[: self.k]
        self.kappa = np.insert(self.kappa, pos, kappa, axis=0)[: self.k]
        self.extra = np.insert(self.extra, pos, extra, axis=0)[: self.k]
        if desc is not None:
            base = np.zeros((0, desc.size), desc.dtype) if self.desc is None else self.desc
            self.desc = np.insert(base, pos, desc, axis=0)[: self.k]

    def __len__(self) -> int:
        return int(self.o.size)


def look_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean absolute display difference between looks a (..., D) and b (..., D): two
    sets are one candidate below TopK's ``d_min``."""
    return np.abs(np.asarray(a) - np.asarray(b)).mean(-1)
