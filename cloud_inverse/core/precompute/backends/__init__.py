"""Compute backends for the precompute's two expensive kernels.

Every backend module (``numpy_backend``, ``opencl_backend``) provides a class with
``name`` ('numpy' / 'opencl') and the two methods below, with the same answers
within Monte Carlo noise (the same estimator, sampled with different random
streams). The precompute (``geometry.py``, ``engine.py``) does the geometry (rays →
index space, clipping to the volume box, the sun optical depth) and calls these. A module whose backend
needs a device also has ``devices() -> list[str]`` (labels, best first; [] when
none), which ``available()`` uses; its instances say ``device_label`` and
``is_gpu`` (``config.auto_spp`` gives GPUs more paths). ``get(name, **kw)``
passes kw to the class (OpenCL: device, fast_math, chunk_seconds, interleave).

Coordinates: the volume is sampled in INDEX space with trilinear interpolation of
voxel-centred values (voxel (i,j,k) at index (i,j,k); zero outside). A ray is
``o + t·d`` with o in index coordinates and d the index-space image of a WORLD unit
vector, so ``t`` is a distance in Blender units and ∫ρ dt is in BU.

march_primary(density, sun_depth, origins, dirs, t0, t1, step, sigma, cancel=None
              [, progress=None]) -> dict(t_c (R,), depth (R,), single (S, R), ambient (S, R)) float32
    density: (nx, ny, nz) float32; sun_depth: ∫ρ ds (BU) towards the sun, a
    ``sun_lattice.SunLattice`` (geometry.sun_depth_lattice: look-ups on the sun's own
    lattice) or an (nx, ny, nz) float32 volume of it at the voxel centres (trilinear
    look-ups, less exact under the lit surface); origins/dirs (R, 3) float64; t0/t1 (R,) the segment
    inside the volume box; step in BU; sigma (S,) the σ_t grid.
    single[s]  = ∫ σ_s ρ exp(-σ_s (D_view(t) + D_sun(x(t)))) dt
    ambient[s] = ∫ ρ exp(-σ_s D_view(t)) dt,  D_view(t) = ∫_t0^t ρ dt'
    depth = D_view(t1); t_c = first t with ρ > 0 (t1 when none).
    (progress: OpenCL only; the precompute does not pass it.)

random_walk(density, sun_depth, origins, dirs, t0, t1, to_sun, sigma, g, orders,
            n_paths, seed, cancel=None, progress=None, *, k_max=None, tail_beta=None,
            step=None, linear=None, strata=None, sun_mis=False, windows=None, view_step=None,
            stratify=False)
    -> multiple (K, G, S, R) float32, or the tuple (multiple, tail (B, G, S, R))
       when tail_beta is given
    multiple[k] = f_m^(k) of eq. 7 for k in orders (all ≥ 2), for every (g, σ)
    node, one set of sampled paths re-weighted per node (estimator: numpy_walk.py).
    to_sun: (3,) WORLD unit vector towards the sun. Keyword-only:
      k_max      highest order walked (default max(orders))
      tail_beta  (B,) increasing albedo nodes: tail[b] = Σ_{max(orders)<k≤k_max}
                 tail_beta[b]^k f^(k)
      step       BU step of the optical-depth → distance inversion (default 1 voxel)
      linear     (3, 3) index→world linear map, so that phase angles are measured in
                 world space (None: index space is world up to a uniform scale)
      strata     (R,) int: ray r's paths take the joint (g, σ) sampling components
                 strata[r]·N + 0..N−1 (mod G·M, plus a random offset per window),
                 so the rays of one MS filter window cover the components evenly
                 (None: a random start per ray)
      windows    (R,) int: window id of each ray; rays of one window share the
                 offset, windows draw independent ones from (seed, id) (None: one
                 window per ray; components.component_bases, both backends)
      stratify   the paths of one (g, σ) component stratify their random numbers
                 (components.strat_table: a rank-1 lattice on a random shift per ray
                 and dimension; unbiased, less per-pixel noise; default False)
      view_step  BU step of the first segment, on the view ray, and of its optical
                 depth Dv (default: step). That segment's step lattice starts at the box
                 face for every path of a ray, so a coarse step there biases x_1
                 systematically (the precompute passes its primary step, half a voxel)
      sun_mis    0/False: plain walk; 1/True: also draw the last direction of
                 every order from the path's HG lobe about the sun; 2: also the
                 last two; the strategies are combined by the balance heuristic
                 (numpy_walk.py). All levels are unbiased; both backends implement
                 all three. The precompute passes strata and
                 sun_mis only to backends whose random_walk accepts them, so a
                 third-party backend without them still works.
    The first vertex is drawn on the view segment (truncated exponential), see
    numpy_walk.py. seed: an int or a sequence of ints (numpy SeedSequence
    entropy); the same seed gives the same result on the same backend.
    progress(fraction) with fraction in [0, 1] of this call's rays; cancel() → True
    raises errors.Cancelled between chunks.
"""
from __future__ import annotations


def available() -> list[str]:
    """Names of the backends usable here, best first."""
    names = []
    try:
        from . import opencl_backend
        if opencl_backend.devices():
            names.append("opencl")
    except Exception:  # no pyopencl, no platform: the NumPy path always works
        pass
    names.append("numpy")
    return names


def get(name: str = "auto", **kw):
    """Instantiate a backend by name ('auto' = best available)."""
    if name == "auto":
        name = available()[0]
    if name == "numpy":
        from .numpy_backend import NumpyBackend
        return NumpyBackend(**kw)
    if name == "opencl":
        from .opencl_backend import OpenCLBackend
        return OpenCLBackend(**kw)
    from ...errors import CloudInverseError
    raise CloudInverseError(f"unknown compute backend '{name}' (choose from auto, numpy, opencl)")
