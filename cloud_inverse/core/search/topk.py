"""The top-k DISTINCT parameter sets seen during a whole search, with their O.

Two sets are the same candidate when every searched parameter, normalised to its
range, differs by at most ``tol`` (Chebyshev distance in [0, 1]^5): the better of
the two is kept, so the list shows k genuinely different looks, not k copies of
the elite.
"""
from __future__ import annotations

import numpy as np


class TopK:
    def __init__(self, k: int = 5, tol: float = 0.05):
        self.k, self.tol = max(1, int(k)), float(tol)
        self.u = np.zeros((0, 5))        # normalised parameters, best first
        self.o = np.zeros(0)
        self.kappa = np.zeros((0, 3))

    def add(self, u: np.ndarray, o: np.ndarray, kappa: np.ndarray) -> None:
        """Offer N sets: u (N, 5) in [0, 1], o (N,), kappa (N, 3)."""
        u, o, kappa = np.atleast_2d(u), np.atleast_1d(o), np.atleast_2d(kappa)
        worst = self.o[-1] if self.o.size >= self.k else np.inf
        for i in np.argsort(o, kind="stable"):
            if o[i] >= worst and self.o.size >= self.k:
                break
            self._insert(u[i], float(o[i]), kappa[i])
            worst = self.o[-1] if self.o.size >= self.k else np.inf

    def _insert(self, u, o, kappa):
        if self.o.size:
            near = np.abs(self.u - u).max(axis=1) <= self.tol
            if near.any():
                if o >= self.o[near].min():
                    return
                keep = ~near                # the new one replaces every neighbour it beats
                self.u, self.o, self.kappa = self.u[keep], self.o[keep], self.kappa[keep]
        pos = int(np.searchsorted(self.o, o, side="right"))
        self.u = np.insert(self.u, pos, u, axis=0)[: self.k]
        self.o = np.insert(self.o, pos, o)[: self.k]
        self.kappa = np.insert(self.kappa, pos, kappa, axis=0)[: self.k]

    def __len__(self) -> int:
        return int(self.o.size)
