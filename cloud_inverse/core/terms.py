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
                              the model interpolates linearly in β between nodes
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
        smaller Precomputed over the same grids (model.looks, model.structure)."""
        cut = {name: getattr(self, name)[..., cols] for name in
               ("pixels", "t_c", "cos_theta", "depth", "single", "ambient", "multiple")}
        if self.tail is not None:
            cut["tail"] = self.tail[..., cols]
        return dataclasses.replace(self, **cut)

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
