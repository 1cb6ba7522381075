"""The precomputed per-pixel terms (paper §4.3): the contract between the precompute
engine (which fills them) and the model / search / Blender side (which read them).

Only cloud pixels (rays that meet density) are stored; ``pixels`` maps them back
into the (height, width) image, row 0 at the top.

Fields, P = number of cloud pixels, S = len(sigma), G = len(g), K = len(orders):

pixels     (P,)       int32   flat row-major index into the image
t_c        (P,)       float32 distance eye → first density along the ray, BU
cos_theta  (P,)       float32 cosine of the phase angle of single scattering:
                              dot(sun.direction, -ray_direction); 1 = forward
depth      (P,)       float32 ∫ρ dt along the whole ray, BU (optical depth per
                              unit sigma_t): τ to the background = exp(-σ·depth)
sigma      (S,)       float64 increasing grid of sigma_t, sigma[0] = 0 allowed
g          (G,)       float64 regular grid of g
single     (S, P)     float32 ∫ σ ρ τ(x_l,x) τ(x_v,x) dt, σ = sigma[s]   (eq. 5, 1st)
ambient    (S, P)     float32 ∫ ρ τ(x_v,x) dt                             (eq. 5, 2nd)
multiple   (K, G, S, P) float16 or float32: f_m^(k)(q, g, σ) for k = orders[j]  (eq. 7)
orders     (K,)       int     scattering orders held in ``multiple`` (2..n_m)
tail       (B, G, S, P) float16/32 or None: the orders above n_m = max(orders)
                              summed exactly for a few albedos,
                              tail[b] = Σ_{n_m<k≤k_max} tail_beta[b]^k f^(k);
                              between nodes the model interpolates in the shape
                              of a geometric series of orders (``tail_decay``)
tail_beta  (B,)       float64 or None: albedo nodes of ``tail``, increasing
meta["k_max"]                 highest order in the model (= max(orders) without a
                              tail): Apply writes Cycles volume bounces = k_max - 1
meta       dict       provenance (backend, samples per pixel, timings, cache key)
"""
from __future__ import annotations

import dataclasses

import io
import json
from dataclasses import dataclass, field

import numpy as np

FORMAT_VERSION = 1

#: the tail decay fit's candidates r (``Precomputed.tail_decay``) and the albedo nodes it fits
DECAY_GRID = np.linspace(0.02, 1.0, 197)
DECAY_MIN_BETA = 0.8


def geometric_tail(x: np.ndarray, first: int, last: int) -> np.ndarray:
    """Σ_{k=first}^{last} x^k, elementwise (x ≥ 0, any shape): the tail's albedo shape
    when its orders fall off as f^(k) ∝ r^k (x = r·β)."""
    x = np.asarray(x, np.float64)
    n = last - first + 1
    near1 = np.abs(1.0 - x) < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (x ** first - x ** (last + 1)) / (1.0 - x)
    return np.where(near1, float(n), s)


@dataclass
class Precomputed:
    height: int
    width: int
    pixels: np.ndarray
    t_c: np.ndarray
    cos_theta: np.ndarray
    depth: np.ndarray
    sigma: np.ndarray
    g: np.ndarray
    single: np.ndarray
    ambient: np.ndarray
    multiple: np.ndarray
    orders: np.ndarray
    tail: np.ndarray | None = None
    tail_beta: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    ARRAYS = ("pixels", "t_c", "cos_theta", "depth", "sigma", "g", "single", "ambient",
              "multiple", "orders", "tail", "tail_beta")

    @property
    def n_pixels(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def n_max(self) -> int:
        """Highest order held per order in ``multiple`` (1 when there is none)."""
        return int(self.orders.max()) if self.orders.size else 1

    @property
    def k_max(self) -> int:
        """Highest scattering order the model includes (tail included)."""
        return int(self.meta.get("k_max", self.n_max))

    def mask(self) -> np.ndarray:
        """(height, width) bool: True where the ray meets the cloud."""
        m = np.zeros(self.height * self.width, dtype=bool)
        m[self.pixels] = True
        return m.reshape(self.height, self.width)

    def at_pixels(self, cols: np.ndarray) -> "Precomputed":
        """The terms at pixel columns ``cols`` (indices into ``pixels``, any order): a
        smaller Precomputed over the same grids (model.looks, model.structure); it keeps
        this one's ``tail_decay``, so both interpolate the tail alike."""
        cut = {name: getattr(self, name)[..., cols] for name in
               ("pixels", "t_c", "cos_theta", "depth", "single", "ambient", "multiple")}
        if self.tail is not None:
            cut["tail"] = self.tail[..., cols]
        sub = dataclasses.replace(self, **cut)
        if self.tail is not None:
            sub._decay = (id(sub.tail), self.tail_decay())
        return sub

    def tail_decay(self) -> np.ndarray | None:
        """(G, S) float64: per (g, σ) node, the r whose geometric orders f^(k) ∝ r^k
        best give the tail's albedo nodes (relative least squares over the cloud's
        summed tail at nodes β ≥ DECAY_MIN_BETA, or at every β > 0 when fewer than two
        are; r on DECAY_GRID; 1 where under two of them hold light); None without a tail.

        Why: the tail Σ β^k f^(k) is convex in β, and a chord between nodes is too bright
        (render-back case00, σ_t 2.5, g 0.865: +1.7 % at β 0.93, +1.2 % at 0.965, O 0.05
        against an exact node). Interpolated in this shape the summed tail is within
        0.2 % there (docs/design-notes.md, "The tail between albedo nodes"). Computed
        once per tail array (0.1 s for 16,700 cloud pixels)."""
        if self.tail is None:
            return None
        memo = getattr(self, "_decay", None)
        if memo is not None and memo[0] == id(self.tail):
            return memo[1]
        beta = np.asarray(self.tail_beta, np.float64)
        T = self.tail.sum(axis=-1, dtype=np.float64)                            # (B, G, S)
        use = beta >= DECAY_MIN_BETA
        if use.sum() < 2:                       # (c, r) need two nodes: then all with light
            use = beta > 0
        if use.sum() < 2:
            self._decay = (id(self.tail), np.ones((self.g.size, self.sigma.size)))
            return self._decay[1]
        h = geometric_tail(DECAY_GRID[:, None] * beta[None, use], self.n_max + 1, self.k_max)  # (R, B')
        Tu = T[use].reshape(int(use.sum()), -1).T                               # (GS, B')
        ok = Tu > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(ok[:, None], h[None] / np.where(ok, Tu, 1.0)[:, None], 0.0)   # (GS, R, B')
        c = u.sum(-1) / np.maximum((u * u).sum(-1), 1e-300)
        err = (np.where(ok[:, None], c[..., None] * u - 1.0, 0.0) ** 2).sum(-1)       # (GS, R)
        r = DECAY_GRID[np.argmin(err, axis=1)]
        r = np.where(ok.sum(1) >= 2, r, 1.0).reshape(self.g.size, self.sigma.size)   # a node without light: 1
        self._decay = (id(self.tail), r)
        return r

    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in self.ARRAYS if getattr(self, k) is not None)

    def validate(self) -> None:
        """Raise ValueError when shapes or values are inconsistent (corrupt cache)."""
        P, S, G, K = self.n_pixels, self.sigma.size, self.g.size, self.orders.size
        want = {"t_c": (P,), "cos_theta": (P,), "depth": (P,), "single": (S, P),
                "ambient": (S, P), "multiple": (K, G, S, P)}
        for k, shp in want.items():
            if getattr(self, k).shape != shp:
                raise ValueError(f"precomputed '{k}' has shape {getattr(self, k).shape}, expected {shp}")
        if self.tail is not None and (self.tail_beta is None
                                      or self.tail.shape != (self.tail_beta.size, G, S, P)):
            raise ValueError("precomputed 'tail' has the wrong shape")
        if P and (self.pixels.min() < 0 or self.pixels.max() >= self.height * self.width):
            raise ValueError("precomputed pixel indices out of range")
        for k in ("t_c", "depth", "single", "ambient"):
            if not np.all(np.isfinite(getattr(self, k))):
                raise ValueError(f"precomputed '{k}' holds non-finite values")

    # -- (de)serialisation: one .npz, arrays plus a JSON header -----------------
    def save(self, path) -> None:
        arrays = {k: getattr(self, k) for k in self.ARRAYS if getattr(self, k) is not None}
        header = {"format": FORMAT_VERSION, "height": self.height, "width": self.width,
                  "meta": self.meta}
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        with open(path, "wb") as f:
            f.write(buf.getvalue())

    @classmethod
    def load(cls, path) -> "Precomputed":
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
            if header.get("format") != FORMAT_VERSION:
                raise ValueError(f"precomputed format {header.get('format')} != {FORMAT_VERSION}")
            kw = {k: (z[k] if k in z.files else None) for k in cls.ARRAYS}
        pre = cls(height=int(header["height"]), width=int(header["width"]), meta=header["meta"], **kw)
        pre.validate()
        return pre
