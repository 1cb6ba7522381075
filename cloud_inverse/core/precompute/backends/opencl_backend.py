"""OpenCL backend (pyopencl): the two precompute kernels of ``backends/__init__.py``.

Runs on any OpenCL device: pocl's CPU device where nothing else exists, a GPU where
one does. Kernels live in ``kernels.cl`` beside this module. Work is enqueued in
chunks of rays sized to take ~0.25 s each, so ``progress`` is reported and ``cancel``
honoured between chunks. Random numbers are the stratified ones of
``components.strat_table`` on shifts from Philox4x32-10 keyed by the seed with counter
(ray, order, stream): results do not depend on the chunking or the device's
work-group layout. The estimator, step lattice and keywords follow the NumPy
reference (numpy_backend.py; estimator described in numpy_walk.py) exactly, so the
two agree to float rounding on the primary terms and within Monte Carlo noise on
the walk.

Memory: the volumes (density, sun depth, a uint8 macro-cell grid for empty-space
skipping) plus ≤ 96 MB (CPU) / ≤ 512 MB (GPU) of per-ray sums per launch.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ...errors import Cancelled, CloudInverseError
from .components import component_bases, strat_table
from .sun_lattice import SunLattice

KERNEL_FILE = Path(__file__).with_name("kernels.cl")
MACRO = 4             # macro-cell size (voxels) for empty-space skipping
CHUNK_SECONDS = 0.25  # target duration of one enqueued chunk (cancel latency)

_NO_OPENCL = ("OpenCL backend unavailable: {why}. Install a GPU's OpenCL driver or the "
              "'pocl-binary-distribution' package, or use the NumPy backend")


#: a kernel every OpenCL C compiler builds: a device whose compiler fails on it is
#: listed by its platform but cannot run anything (pocl 3.0's LLVM does not know AMD's
#: Zen 5: "unknown target CPU 'generic'")
_PROBE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = sqrt(2.0f); }"

#: devices that failed the probe: label → the compiler's first line (for messages)
UNUSABLE: dict[str, str] = {}
_probed: dict[tuple, bool] = {}


def _builds(platform, device) -> bool:
    """True when ``device``'s compiler builds _PROBE (once per process and device)."""
    key = (platform.int_ptr, device.int_ptr)
    if key not in _probed:
        import pyopencl as cl
        try:
            cl.Program(cl.Context([device]), _PROBE).build()
            _probed[key] = True
        except Exception as e:
            _probed[key] = False
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()] or [type(e).__name__]
            # the build log's own error line says why; the exception's first line only "failed"
            UNUSABLE[_label(platform, device)] = next((ln for ln in lines if ln.startswith("error")), lines[0])
    return _probed[key]


def _platform_devices():
    """[(platform, device)] for every OpenCL device here whose compiler works, GPUs
    first; [] without OpenCL (the ones whose compiler fails: ``UNUSABLE``)."""
    try:
        import pyopencl as cl
        plats = cl.get_platforms()
    except Exception:
        return []
    out = []
    for p in plats:
        try:
            out += [(p, d) for d in p.get_devices()]
        except Exception:
            continue
    out = [(p, d) for p, d in out if _builds(p, d)]
    out.sort(key=lambda pd: 0 if pd[1].type & cl.device_type.GPU else 1)
    return out


def usable_devices():
    """[(platform, device)] of the usable OpenCL devices, best first (the search's
    objective takes the first, as the precompute's 'auto' does)."""
    return _platform_devices()


def no_device_reason() -> str:
    """Why no OpenCL device is usable, for messages."""
    if not UNUSABLE:
        return "no OpenCL platform or device found"
    return "no OpenCL device whose compiler works: " + "; ".join(
        f"{label}: {why}" for label, why in UNUSABLE.items())


def _label(platform, device) -> str:
    import pyopencl as cl
    kind = "GPU" if device.type & cl.device_type.GPU else "CPU" if device.type & cl.device_type.CPU else "other"
    return f"{device.name.strip()} ({kind}, {platform.name.strip()})"


def devices() -> list[str]:
    """Labels of the usable OpenCL devices, best first (GPUs before CPUs); [] when none."""
    return [_label(p, d) for p, d in _platform_devices()]


def _pick_device(device):
    found = _platform_devices()
    if not found:
        raise CloudInverseError(_NO_OPENCL.format(why=no_device_reason()))
    if device is None or device == "" or device == "auto":
        return found[0]
    if isinstance(device, (int, np.integer)):
        if not 0 <= int(device) < len(found):
            raise CloudInverseError(f"OpenCL device index {device} out of range (0..{len(found) - 1})")
        return found[int(device)]
    if str(device).strip().isdigit():
        return _pick_device(int(str(device).strip()))
    want = str(device).lower()
    for p, d in found:
        if want in _label(p, d).lower():
            return p, d
    raise CloudInverseError(f"no OpenCL device matches '{device}' (have: {', '.join(devices())})")


def _macro_cells(density: np.ndarray) -> np.ndarray:
    """(mx, my, mz) uint8: 1 where a macro cell may hold non-zero trilinear density.

    Cell c covers index positions [MACRO*c - 1, MACRO*c + MACRO - 1) per axis, so its
    trilinear values depend on voxels MACRO*c - 1 .. MACRO*c + MACRO - 1 (one beyond).
    """
    n = np.array(density.shape)
    m = (n + 1 + MACRO - 1) // MACRO
    pad = np.zeros(tuple(m * MACRO + 1), dtype=bool)     # pad[i + 1] = voxel i
    pad[1:n[0] + 1, 1:n[1] + 1, 1:n[2] + 1] = density > 0
    core = pad[:-1, :-1, :-1].reshape(m[0], MACRO, m[1], MACRO, m[2], MACRO).any(axis=(1, 3, 5))
    # include the voxel one past each cell (first voxel of the next cell)
    nxt = np.zeros(tuple(m + 1), dtype=bool)
    nxt[:-1, :-1, :-1] = core
    out = np.zeros(tuple(m), dtype=bool)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                out |= nxt[a:a + m[0], b:b + m[1], c:c + m[2]]
    return np.ascontiguousarray(out, dtype=np.uint8)


#: random_walk's σ-node weights by the kernels' inline exp (kernels.cl FAST_EXP); False:
#: the builtin exp (the tests compare the two)
FAST_EXP = True


def is_pocl_cpu(platform, device) -> bool:
    """True on pocl's CPU driver, where the kernels' inline builtins are verified."""
    import pyopencl as cl
    return "portable computing language" in platform.name.lower() and bool(device.type & cl.device_type.CPU)


class OpenCLBackend:
    """March primary rays and random-walk multiple scattering on an OpenCL device.

    device: None/'auto' (first GPU, else first device), an index into ``devices()`` or
    a substring of a device label. fast_math: build with -cl-fast-relaxed-math (no
    measurable gain on pocl; results unchanged). interleave: element-major per-ray
    sums (coalesced on GPUs; default: on for GPUs).
    """

    name = "opencl"

    def __init__(self, device=None, fast_math: bool = False, chunk_seconds: float = CHUNK_SECONDS,
                 interleave: bool | None = None):
        try:
            import pyopencl as cl
        except Exception as e:  # pragma: no cover - depends on the installation
            raise CloudInverseError(_NO_OPENCL.format(why=f"pyopencl cannot be imported ({e})")) from e
        self.cl = cl
        platform, dev = _pick_device(device)
        self.device_label = _label(platform, dev)
        self.is_gpu = bool(dev.type & cl.device_type.GPU)
        # kernels.cl's inline builtins: checked bit for bit against pocl's own on its CPU
        # driver (other compilers keep their builtins: their sqrt need not be IEEE)
        self.inline_builtins = is_pocl_cpu(platform, dev)
        try:
            self.ctx = cl.Context([dev])
            self.queue = cl.CommandQueue(self.ctx)
        except Exception as e:
            raise CloudInverseError(_NO_OPENCL.format(why=f"cannot open {self.device_label} ({e})")) from e
        self.fast_math = fast_math
        self.interleave = self.is_gpu if interleave is None else bool(interleave)
        # device memory for the walk's per-ray sums: bounds the rays per launch
        self.walk_bytes = int(min(dev.global_mem_size // 8, 512 << 20)) if self.is_gpu else 96 << 20
        self.chunk_seconds = chunk_seconds
        self.local_size = None  # work-group size; None: 64 on GPUs, 1 on CPUs (measured best on pocl)
        self._programs = {}
        self._vol_cache = None
        self._grid_t = np.dtype([(k, np.int32) for k in ("nx", "ny", "nz", "mx", "my", "mz")])

    # -- building --------------------------------------------------------------------
    def _program(self, **defs):
        key = tuple(sorted(defs.items()))
        if key not in self._programs:
            opts = [f"-D{k}={int(v)}" for k, v in sorted(defs.items())] + [f"-DMB={MACRO}"]
            if self.inline_builtins:
                opts.append("-DINLINE_BUILTINS=1")
            if self.fast_math:
                opts.append("-cl-fast-relaxed-math")
            try:
                prg = self.cl.Program(self.ctx, KERNEL_FILE.read_text()).build(options=opts)
                self._programs[key] = {n: self.cl.Kernel(prg, n) for n in ("march_primary", "random_walk")}
            except Exception as e:
                raise CloudInverseError(f"OpenCL kernel build failed on {self.device_label}: "
                                        f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from e
        return self._programs[key]

    def _volumes(self, density, sun_depth):
        """Device buffers [density, sun lattice table, its plane offsets, sun params,
        macro cells], the int4 lattice dims and the grid_t (uploaded once per volume)."""
        cl = self.cl
        density = np.ascontiguousarray(density, dtype=np.float32)
        if density.ndim != 3:
            raise CloudInverseError("density must be a 3-D array")
        if isinstance(sun_depth, SunLattice):
            lat = sun_depth
            if tuple(lat.shape) != density.shape:
                raise CloudInverseError("the sun lattice was built for another density grid")
        else:
            sun_depth = np.ascontiguousarray(sun_depth, dtype=np.float32)
            if sun_depth.shape != density.shape:
                raise CloudInverseError("density and sun_depth must be 3-D arrays of the same shape")
            lat = None
        # the precompute calls once per chunk of rays with the same volumes: upload once
        sun_key = (id(lat), lat.table.shape) if lat is not None else (sun_depth.shape, hash(sun_depth.tobytes()))
        key = ((density.shape, hash(density.tobytes())), sun_key)  # ~5 ms / 6 MB
        if self._vol_cache is not None and self._vol_cache[0] == key:
            return self._vol_cache[1]
        if lat is None:
            lat = SunLattice.from_voxels(sun_depth)
        table, off = lat.padded()
        macro = _macro_cells(density)
        mf = cl.mem_flags
        bufs = [cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)
                for a in (density, table, np.ascontiguousarray(off, np.float32), lat.params(), macro)]
        dims = np.array(list(lat.table.shape) + [0], np.int32).view(cl.cltypes.int4)[0]
        grid = np.array([tuple(density.shape) + tuple(macro.shape)], dtype=self._grid_t)[0]
        # keep the lattice alive while cached (its id is part of the key)
        self._vol_cache = (key, (bufs, dims, grid), lat)
        return bufs, dims, grid

    def _rays(self, origins, dirs, t0, t1):
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        R = o.shape[0]
        ray = np.empty((R, 8), np.float32)
        ray[:, 0:3], ray[:, 3:6] = o, d
        ray[:, 6] = np.asarray(t0, np.float64).reshape(R)
        ray[:, 7] = np.asarray(t1, np.float64).reshape(R)
        mf = self.cl.mem_flags
        return R, self.cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=ray)

    def _const(self, a, dtype=np.float32):
        a = np.ascontiguousarray(np.atleast_1d(a), dtype=dtype)
        mf = self.cl.mem_flags
        return self.cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)

    def _chunks(self, R, first, launch, cancel, progress, cap=1 << 30):
        """Enqueue ``launch(r0, n, local)`` over [0, R) in chunks of at most ``cap`` rays
        that take ~chunk_seconds each, checking ``cancel`` between them."""
        r0, n = 0, max(1, int(first))
        local = self.local_size or (64 if self.is_gpu else 1)
        while r0 < R:
            if cancel is not None and cancel():
                raise Cancelled("precompute cancelled")
            n = min(n, R - r0, cap)
            tic = time.perf_counter()
            launch(r0, n, local)
            self.queue.finish()
            dt = time.perf_counter() - tic
            r0 += n
            if progress is not None:
                progress(r0 / R)
            rate = n / max(dt, 1e-4)
            n = int(np.clip(rate * self.chunk_seconds, local, max(local, 4 * n)))
        if cancel is not None and cancel():
            raise Cancelled("precompute cancelled")

    # -- kernels -----------------------------------------------------------------------
    def march_primary(self, density, sun_depth, origins, dirs, t0, t1, step, sigma,
                      cancel=None, progress=None) -> dict:
        """See backends/__init__.py. Returns t_c, depth (R,), single, ambient (S, R) float32."""
        cl = self.cl
        sigma = np.asarray(sigma, np.float64).reshape(-1)
        S = sigma.size
        if not step > 0:
            raise CloudInverseError(f"march step must be > 0 BU, got {step}")
        R = int(np.asarray(origins).reshape(-1, 3).shape[0])
        out = {"t_c": np.asarray(t1, np.float32).reshape(R).copy(), "depth": np.zeros(R, np.float32),
               "single": np.zeros((S, R), np.float32), "ambient": np.zeros((S, R), np.float32)}
        if R == 0:
            return out
        (bd, bs, bo_, bp, bm), dims, grid = self._volumes(density, sun_depth)
        R, bray = self._rays(origins, dirs, t0, t1)
        mf = cl.mem_flags
        bo = {k: cl.Buffer(self.ctx, mf.WRITE_ONLY, size=v.nbytes) for k, v in out.items()}
        bsig = self._const(sigma)
        reg = S < 3 or np.allclose(np.diff(sigma), sigma[1] - sigma[0], rtol=1e-6, atol=0)
        knl = self._program(NS=S, NG=1, NK=0, NB=0, KMAX=1, NM=1, REG_SIGMA=int(reg), FAST_EXP=0, STRAT=0,
                            INTERLEAVE=0, SUN_MIS=0)["march_primary"]

        def launch(r0, n, local):
            gs = ((n + local - 1) // local) * local
            knl(self.queue, (gs,), (local,), bd, bs, bo_, dims, bp, bm, grid, bray, np.float32(step), bsig,
                np.int32(R), np.int32(r0), bo["t_c"], bo["depth"], bo["single"], bo["ambient"])

        self._chunks(R, 4096, launch, cancel, progress)
        for k, v in out.items():
            cl.enqueue_copy(self.queue, v, bo[k])
        self.queue.finish()
        return out

    def random_walk(self, density, sun_depth, origins, dirs, t0, t1, to_sun, sigma, g, orders,
                    n_paths, seed, cancel=None, progress=None, *, k_max=None, tail_beta=None,
                    step=None, linear=None, strata=None, sun_mis=False, windows=None, view_step=None,
                    stratify=False):
        """f_m^(k) for k in ``orders`` and, with ``tail_beta``, the tail table.

        Same keywords and estimator as the NumPy reference: k_max (highest order
        walked, default max(orders)); tail_beta (B,) albedo nodes of the tail (orders
        max(orders)+1..k_max); step (BU) of the distance inversion (default 1 voxel);
        linear (3, 3) index→world linear map (None: index space is world up to a
        uniform scale); strata (R,) int: ray r's paths take the joint (g, σ)
        components strata[r]·N + 0..N-1 (mod G·M, plus a random offset per window;
        None: a random start per ray); windows (R,) int: each ray's MS filter window,
        rays of one window share the offset (None: one window per ray; the same
        ``components.component_bases`` as the reference); view_step (BU): the first
        segment's step, on the view ray (default: step; as the reference); stratify: the
        paths of one component stratify their random numbers (components.strat_table;
        as the reference); sun_mis: 1/True also draws the last direction of
        every order from the path's HG lobe about the sun, 2 the last two (the
        NumPy reference's strategies B and C under the balance heuristic; far less
        noise at high g). to_sun: (3,) WORLD vector. seed: int or int sequence.
        Returns multiple (K, G, S, R) float32, or (multiple, tail (B, G, S, R)).
        """
        cl = self.cl
        sigma = np.asarray(sigma, np.float64).reshape(-1)
        g = np.asarray(g, np.float64).reshape(-1)
        orders = [int(k) for k in np.atleast_1d(orders)]
        S, G, K = sigma.size, g.size, len(orders)
        n_m = max(orders) if orders else 1
        k_max = max(n_m, n_m if k_max is None else int(k_max))
        B = 0 if tail_beta is None else int(np.size(tail_beta))
        if any(k < 2 for k in orders):
            raise CloudInverseError("multiple-scattering orders must be ≥ 2")
        if np.any(np.abs(g) >= 1):
            raise CloudInverseError("g nodes must lie in (-1, 1)")
        origins = np.asarray(origins, np.float64).reshape(-1, 3)
        dirs = np.asarray(dirs, np.float64).reshape(-1, 3)
        R, N = origins.shape[0], int(n_paths)
        multiple = np.zeros((K, G, S, R), np.float32)
        tail = np.zeros((B, G, S, R), np.float32) if B else None
        done = (lambda: multiple) if tail_beta is None else (lambda: (multiple, tail))
        if R == 0 or N < 1 or K + B == 0 or k_max < 2 or not np.any(sigma > 0):
            return done()
        if linear is None:  # angles preserved: world directions = normalised index ones
            i2w = np.eye(3)
            w2i = np.eye(3) * float(np.mean(np.linalg.norm(dirs, axis=1)))
        else:
            i2w = np.asarray(linear, np.float64)[:3, :3]
            w2i = np.linalg.inv(i2w)
        if step is None:
            step = 1.0 / float(np.mean(np.linalg.norm(dirs, axis=1)))
        view_step = step if view_step is None else view_step
        if not (step > 0 and view_step > 0):
            raise CloudInverseError(f"march steps must be > 0 BU, got {step}, {view_step}")
        to_sun = np.asarray(to_sun, np.float64).reshape(3)
        to_sun = to_sun / np.linalg.norm(to_sun)

        (bd, bs, bo_, bp, bm), dims, grid = self._volumes(density, sun_depth)
        _, bray = self._rays(origins, dirs, t0, t1)
        slot = -np.ones(k_max + 1, np.int32)
        for j, k in enumerate(orders):
            slot[k] = j
        args = [self._const(w2i.reshape(-1)), self._const(i2w.reshape(-1)),
                np.array(list(to_sun) + [0.0], np.float32).view(cl.cltypes.float4)[0],
                np.float32(step), np.float32(view_step), self._const(sigma), self._const(g),
                # β_b^k of the tail's nodes (B, k_max + 1), in float64 then rounded
                self._const(np.asarray(tail_beta, np.float64).reshape(-1, 1) ** np.arange(k_max + 1)
                            if B else [0.0]), self._const(slot, np.int32)]
        ss = np.random.SeedSequence(np.atleast_1d(np.asarray(seed, dtype=np.int64)).tolist()
                                    if np.ndim(seed) else int(seed))
        key = ss.generate_state(2, np.uint32).view(cl.cltypes.uint2)[0]
        # first joint (g, σ) component of each ray's paths: the NumPy reference's
        # rule (per-window random offsets, independent across windows)
        C = G * int(np.count_nonzero(sigma > 0))
        base = component_bases(R, N, C, seed, strata, windows).astype(np.int32)
        args.append(self._const(base, np.int32))
        args.append(self._const(strat_table(k_max, N, C).reshape(-1), np.uint32))
        knl = self._program(NS=S, NG=G, NK=K, NB=B, KMAX=k_max, NM=n_m, REG_SIGMA=0,
                            FAST_EXP=int(FAST_EXP), STRAT=int(bool(stratify)),
                            INTERLEAVE=int(self.interleave), SUN_MIS=min(int(sun_mis), 2))["random_walk"]
        nacc, nscr = (K + B) * G * S, (k_max - 1) * G * S
        acc_host = np.zeros((R, K + B, G, S), np.float32)
        cap = int(np.clip(self.walk_bytes // ((nacc + nscr) * 4), 64, 1 << 18))
        mf = cl.mem_flags
        bscr = cl.Buffer(self.ctx, mf.READ_WRITE | mf.HOST_NO_ACCESS, size=cap * nscr * 4)
        bacc = cl.Buffer(self.ctx, mf.WRITE_ONLY, size=cap * nacc * 4)

        def launch(r0, n, local):
            gs = ((n + local - 1) // local) * local
            knl(self.queue, (gs,), (local,), bd, bs, bo_, dims, bp, bm, grid, bray, *args,
                np.int32(N), key, np.int32(r0 + n), np.int32(r0), bscr, bacc, np.int32(cap))
            if self.interleave:
                tmp = np.empty((nacc, cap), np.float32)
                cl.enqueue_copy(self.queue, tmp, bacc)
                acc_host[r0:r0 + n] = tmp[:, :n].T.reshape(n, K + B, G, S)
            else:
                cl.enqueue_copy(self.queue, acc_host[r0:r0 + n], bacc)  # reads n rays

        self._chunks(R, 16, launch, cancel, progress, cap=cap)
        acc_host *= np.float32(1.0 / N)
        allk = np.moveaxis(acc_host, 0, -1)  # (K+B, G, S, R)
        multiple[...] = allk[:K]
        if B:
            tail[...] = allk[K:]
        return done()
