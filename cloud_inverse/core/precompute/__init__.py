"""The precompute (paper §4.3): per-pixel terms of eqs. 5–9 on a (g, σ_t) grid.

``config`` (what to compute: PrecomputeConfig, the node grids and filter windows),
``geometry`` (rays in index space, the sun depth), ``ms_filter`` (the multiple-
scattering filter), ``engine`` (the driver, ``precompute``), ``backends`` (the NumPy
and OpenCL kernels) and ``cache`` (the content-keyed disk cache). Callers import the
public names from here: ``from cloud_inverse.core.precompute import PrecomputeConfig, precompute``.
"""
from .config import (AUTO_SPP, CODE_VERSION, MS_REF_PIXELS, MS_WINDOW_REF, PrecomputeConfig, auto_ms_scale,
                     auto_spp, g_grid, ms_window, order_windows, sigma_grid, tail_window)
from .engine import precompute
from .geometry import (Geometry, clip_to_box, crop_to_density, prepare_geometry, sun_depth_lattice,
                       sun_depth_volume)

__all__ = ["AUTO_SPP", "CODE_VERSION", "MS_REF_PIXELS", "MS_WINDOW_REF", "PrecomputeConfig", "auto_ms_scale",
           "auto_spp", "g_grid", "ms_window", "order_windows", "sigma_grid", "tail_window", "precompute",
           "Geometry", "clip_to_box", "crop_to_density", "prepare_geometry", "sun_depth_lattice",
           "sun_depth_volume"]
