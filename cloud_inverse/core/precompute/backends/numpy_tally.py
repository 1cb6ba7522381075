"""The NumPy walk's sums over paths: per order, per (g, σ) node, per ray; and the tail.

Each sample of order k is a path with g-node weights gw (n, G) and optical depth U;
``Tally.add`` turns U into the σ-node weights of the path-level mixture
(``numpy_walk``) and adds outer(gw, σ weights) per ray (``_per_ray``). Orders held
per order go to the ``multiple`` table; orders above them are folded into the tail's
albedo nodes, tail[b] = Σ_k β_b^k f^(k).
"""
from __future__ import annotations

import numpy as np


class Tally:
    """The sums over paths of one chunk of r rays, per order: held orders straight into
    ``multiple`` (K, G, S, R) at columns c0:c1; orders above them through a small ring,
    folded into the tail's albedo nodes by one matrix product per RING orders.

    W: the walk's nodes (``numpy_walk._Walk``: sigma (S,), g (G,), the mixture's
    sig_mix and log_mix (M,), log_sig (S,)); order_slot: order → row of ``multiple``;
    N: paths per ray; tb: the tail's albedo nodes (B,) or None."""

    RING = 8

    def __init__(self, W, multiple, c0: int, c1: int, order_slot: dict, N: int, tb):
        self.W, self.multiple, self.c0, self.c1 = W, multiple, c0, c1
        self.order_slot, self.N, self.tb, self.r = order_slot, N, tb, c1 - c0
        G, S = W.g.size, W.sigma.size
        if tb is not None:
            self.ring = np.empty((self.RING, self.r, G * S), np.float32)
            self.ring_k = []
            self.tail_acc = np.zeros((tb.size, self.r * G * S), np.float32)

    def add(self, k: int, ray, gw, U, Ds, log_q) -> None:
        """Order-k contributions of n paths: ray (n,), g weights gw (n, G), U (n,), the
        sun depth Ds (n,) at the last vertex, log_q (n, M) of the paths."""
        W = self.W
        Ua = U[:, None]
        lm = k * W.log_mix[None] - W.sig_mix[None] * Ua - log_q              # (n, M)
        lmm = lm.max(axis=1, keepdims=True)
        log_mean = lmm + np.log(np.exp(lm - lmm).mean(axis=1, keepdims=True))
        sw = np.exp(k * W.log_sig[None] - W.sigma[None] * (Ua + Ds[:, None]) - log_mean)
        contrib = _per_ray(ray, gw, sw, self.r)                               # (r, G, S)
        if k in self.order_slot:
            self.multiple[self.order_slot[k], :, :, self.c0:self.c1] += np.moveaxis(contrib / self.N, 0, -1)
        elif self.tb is not None:
            self.ring[len(self.ring_k)] = contrib.reshape(self.r, -1)
            self.ring_k.append(k)
            if len(self.ring_k) == self.RING:
                self.flush()

    def flush(self) -> None:
        if self.ring_k:
            coef = (self.tb[:, None] ** np.array(self.ring_k)[None, :] / self.N).astype(np.float32)
            self.tail_acc[:] += coef @ self.ring[:len(self.ring_k)].reshape(len(self.ring_k), -1)
            self.ring_k.clear()

    def tail(self) -> np.ndarray:
        """The chunk's tail (B, G, S, r), after the last order."""
        self.flush()
        G, S = self.W.g.size, self.W.sigma.size
        return self.tail_acc.reshape(self.tb.size, self.r, G, S).transpose(0, 2, 3, 1)


def _per_ray(ray: np.ndarray, gw: np.ndarray, sw: np.ndarray, r: int) -> np.ndarray:
    """Σ over paths of the same ray of outer(gw, sw): (r, G, S) float64.

    ray (n,) is non-decreasing (paths stay sorted by ray when compacted)."""
    G, S = gw.shape[1], sw.shape[1]
    out = np.zeros((r, G, S))
    if ray.size == 0:
        return out
    # one segmented matmul: paths of a ray are contiguous
    starts = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]])
    ends = np.r_[starts[1:], ray.size]
    counts = ends - starts
    cmax = int(counts.max())
    # pad into (rays_present, cmax, ·) so one batched matmul does the sums
    pos_in = np.arange(ray.size) - np.repeat(starts, counts)
    rows = np.repeat(np.arange(starts.size), counts)
    A = np.zeros((starts.size, cmax, G))
    B = np.zeros((starts.size, cmax, S))
    A[rows, pos_in] = gw
    B[rows, pos_in] = sw
    out[ray[starts]] = np.matmul(A.transpose(0, 2, 1), B)
    return out
