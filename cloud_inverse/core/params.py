"""The rendering parameters the search estimates (paper Table 1) and their ranges.

Units: L_in is the sun's irradiance (Blender sun Strength, W/m²); g is the
Henyey–Greenstein asymmetry (Principled Volume Anisotropy); sigma_t is extinction
per unit density per Blender unit (Principled Volume Density); beta is the
single-scattering albedo (Principled Volume Color, grey); L_amb is ambient
emission per unit density per BU (Emission Strength = L_amb × density); kappa_a is
atmospheric extinction per BU for R, G, B; c_in is the linear-RGB colour of the
incident light (max channel 1).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: order of the five GA-searched parameters in a genome / parameter vector
SEARCHED = ("L_in", "g", "sigma_t", "beta", "L_amb")


@dataclass
class Params:
    L_in: float = 1.0
    g: float = 0.5
    sigma_t: float = 1.0
    beta: float = 0.9
    L_amb: float = 0.0
    kappa_a: tuple = (0.0, 0.0, 0.0)
    c_in: tuple = (1.0, 1.0, 1.0)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kappa_a"] = [float(x) for x in self.kappa_a]
        d["c_in"] = [float(x) for x in self.c_in]
        for k in SEARCHED:
            d[k] = float(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Params":
        return cls(**{k: (tuple(v) if k in ("kappa_a", "c_in") else float(v))
                      for k, v in d.items() if k in cls.__dataclass_fields__})

    def vector(self) -> np.ndarray:
        """The five searched parameters as a (5,) array in SEARCHED order."""
        return np.array([getattr(self, k) for k in SEARCHED], dtype=np.float64)


@dataclass
class Ranges:
    """Closed search intervals [lo, hi] for each searched parameter, and kappa_a."""

    L_in: tuple = (0.0, 10.0)
    g: tuple = (0.0, 0.9)
    sigma_t: tuple = (0.0, 1.0)
    beta: tuple = (0.0, 1.0)
    L_amb: tuple = (0.0, 1.0)
    kappa_a: tuple = (0.0, 1.0)
    kappa_step: float = 0.1

    def lo_hi(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (5,), hi (5,)) in SEARCHED order."""
        a = np.array([getattr(self, k) for k in SEARCHED], dtype=np.float64)
        return a[:, 0], a[:, 1]

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


#: steps of the κ_a linear search over its range (KAPPA_STEPS + 1 values per channel),
#: the paper's 10. Too coarse for a thin haze (render-back case10: O 0.189 at the hidden
#: truth on the grid against 0.082 at its own κ; 20 steps took its applied render 0.116 →
#: 0.086), but at 20 the operators' end-to-end test picks a candidate with a red-only
#: κ_a 0.01 that Cycles does not reproduce within its bounds (docs/design-notes.md,
#: "The κ_a grid")
KAPPA_STEPS = 10


def default_ranges(volume, camera=None, max_optical_depth: float = 40.0) -> Ranges:
    """Ranges suited to the volume at hand rather than the paper's unit-free [0, 1].

    sigma_t: up to the value that makes the densest straight path through the
    volume reach ``max_optical_depth`` (a thick cumulus); kappa_a: up to the value
    that makes the eye-to-cloud haze reach e^-3 over the camera distance.
    """
    rho = volume.density
    span = np.array(volume.shape) * volume.voxel_size()
    # optical depth per unit sigma of the longest column along any index axis
    col = max(float(rho.sum(axis=a).max()) * float(volume.voxel_size()[a]) for a in range(3))
    sig_hi = max_optical_depth / col if col > 0 else 1.0
    kap_hi = 1.0
    if camera is not None:
        lo, hi = volume.world_bounds()
        dist = float(np.linalg.norm(0.5 * (lo + hi) - camera.position))
        kap_hi = 3.0 / max(dist, 1e-6)
    else:
        kap_hi = 3.0 / float(np.linalg.norm(span))
    return Ranges(sigma_t=(0.0, _nice(sig_hi)), L_amb=(0.0, ambient_upper(sig_hi)),
                  kappa_a=(0.0, _nice(kap_hi)), kappa_step=_nice(kap_hi) / KAPPA_STEPS)


#: σ_t scales (per density unit per BU, the unrounded upper end of default_ranges'
#: σ_t range) for which L_amb's paper range [0, 1] holds: grids of densities ~1 and a
#: few to a few hundred BU across (the procedural cloud 4.3, the shared Disney cloud
#: 0.15, the dragon 11, the smoke 0.49). Outside, L_amb's range follows σ_t's.
AMBIENT_SIGMA_BAND = (0.1, 20.0)


def ambient_upper(sigma_scale: float) -> float:
    """Upper end of L_amb's range for a volume whose σ_t range ends at ``sigma_scale``.

    The ambient term is L_amb ∫ρτ dt, and where the cloud is optically thick
    ∫ρτ dt ≈ 1/σ_t: the ambient radiance is L_amb/σ_t, so L_amb's scale is σ_t's.
    Inside AMBIENT_SIGMA_BAND the paper's 1 stays (the usual volumes keep their
    ranges); outside, the bound is σ_t's scale over the nearer band edge, rounded up to
    1, 2 or 5 × 10^k: densities ×10⁴ on the procedural cloud (σ_t 4.3 → 4.3·10⁻⁴) give
    L_amb ≤ 0.005 instead of 1.
    """
    lo, hi = AMBIENT_SIGMA_BAND
    if not np.isfinite(sigma_scale) or sigma_scale <= 0:
        return 1.0
    f = sigma_scale / lo if sigma_scale < lo else sigma_scale / hi if sigma_scale > hi else 1.0
    return _nice(f)


def _nice(x: float) -> float:
    """Round up to 1, 2 or 5 × 10^k so ranges read well in the UI."""
    if x <= 0:
        return 1.0
    e = np.floor(np.log10(x))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10 ** e >= x * (1 - 1e-9):
            return float(m * 10 ** e)
    return float(10 ** (e + 1))
