"""The κ_a search's histograms on an OpenCL device (the search's hot loop), one fused pass.

Kernels live in ``objective_kernels.cl`` beside this module. For each (pixel chunk,
individual) a work-item of ``fused_hist`` walks its pixels in blocks: the cloud terms
of a block as contiguous row sweeps (from float16 bit patterns when the table came
from float16: half the bytes, the same values), the visible pixels gathered, then for
every channel and κ value k L_cg = L_sky + (L_c − L_sky)·e^{−κ_k t_c} as loops over
the block's pixels, mapped to its display level through the same look-up table as
the NumPy path and counted in a private histogram; the chunks' histograms are summed
on the host. Counts identical to the straightforward per-pixel kernel
``fused_hist_ref`` (tested) and, up to float32 summation order in the terms, to
objective.KappaObjective's NumPy path. Work-groups of one item: pocl's vectorisation
across work-items costs twice the time here. pocl on CPUs runs the work-items on all
cores; a GPU works the same way.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .visible import VISIBLE_DEPTH

KERNEL_FILE = Path(__file__).with_name("objective_kernels.cl")

#: the fused kernel's private arrays hold about (K + 3 + TERM_BLOCKS)·BP words: BP pixels
#: per histogram block, at most this many and fewer for many κ values (an L1 cache's worth)
BLOCK_PIXELS = 128

#: fused_hist computes the terms TERM_BLOCKS·BP pixels at a time: longer row sweeps
TERM_BLOCKS = 16


def block_pixels(n_kappa: int) -> int:
    """Pixels per block of ``fused_hist`` for K = n_kappa: 16 ≤ BP ≤ BLOCK_PIXELS, a
    multiple of 8, its (K, BP) index array at most 2048 words where that allows."""
    return int(min(BLOCK_PIXELS, max(16, 2048 // max(int(n_kappa), 1) // 8 * 8)))


#: the fused kernel keeps 3·K·L counters per work-item: above this, the two-step path
FUSED_MAX_COUNTERS = 8192


def _lap(clock, name: str, t0: float) -> float:
    """Add the time since t0 to clock's stage ``name``; returns now."""
    t = time.perf_counter()
    clock.seconds[name] = clock.seconds.get(name, 0.0) + t - t0
    clock.calls[name] = clock.calls.get(name, 0) + 1
    return t


def _per_individual(c_in, n: int) -> np.ndarray:
    """c_in (3,) or (n, 3) → (n, 3) float32 C-contiguous, the kernels' per-individual colour."""
    c = np.asarray(c_in, np.float32)
    return np.ascontiguousarray(np.broadcast_to(c.reshape(-1, 3), (n, 3)))


class KappaHistCL:
    """Holds the context, the compiled kernel and the per-run constant buffers;
    ``clock``: a StageClock (objective.py) timing the stages of each call, or None."""

    clock = None

    def __init__(self, sky: np.ndarray, att: np.ndarray, lut: np.ndarray, n_levels: int, chunks: int | None = None,
                 terms=None):
        import pyopencl as cl
        self.cl = cl
        from ..precompute.backends import opencl_backend
        devs = [d for _, d in opencl_backend.usable_devices()]
        if not devs:
            raise RuntimeError(opencl_backend.no_device_reason())
        self.ctx = cl.Context([devs[0]])
        self.queue = cl.CommandQueue(self.ctx)
        # pixel chunks per individual: enough work-items to balance the cores (the
        # individuals' visible pixels differ), few enough that the chunks' histograms
        # stay cheap to zero, write and sum (16 → 4 on 2 cores: −10 to −15 % per call)
        cu = int(getattr(devs[0], "max_compute_units", 1) or 1)
        chunks = min(16, max(4, 2 * cu)) if chunks is None else chunks
        self.P, self.K, self.L, self.C = sky.shape[1], att.shape[0], int(n_levels), int(chunks)
        # fused_hist's table: float16 bit patterns where that is exact (half the bytes)
        half = terms is not None and getattr(terms, "half_exact", False)
        lut8 = self.L <= 256
        bp = block_pixels(self.K)
        from ..precompute.backends.opencl_backend import is_pocl_cpu
        opts = [f"-DK={self.K}", f"-DL={self.L}", f"-DBP={bp}", f"-DBO={TERM_BLOCKS * bp}",
                f"-DINLINE_BUILTINS={int(is_pocl_cpu(devs[0].platform, devs[0]))}",
                f"-DTD={float(VISIBLE_DEPTH)!r}f", f"-DLUT_T={'uchar' if lut8 else 'ushort'}"]
        self.prg = cl.Program(self.ctx, KERNEL_FILE.read_text()).build(options=opts + (["-DTABLE_HALF"] if half else []))
        self.kernel = cl.Kernel(self.prg, "kappa_hist")
        mf = cl.mem_flags
        self.sky = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(sky, np.float32))
        self.att = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(np.asarray(att, np.float32).T))
        self.lut = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(lut, np.uint16))
        self.M = np.float32(lut.size - 1)
        self._n = 0
        self.fused = terms is not None and 3 * self.K * self.L <= FUSED_MAX_COUNTERS
        if self.fused:
            ro = mf.READ_ONLY | mf.COPY_HOST_PTR
            t = self.terms = terms
            self.kfused = cl.Kernel(self.prg, "fused_hist")
            self.kfused_ref = cl.Kernel(self.prg, "fused_hist_ref")
            if not t.table.size:
                table = np.zeros((1, self.P), np.uint16 if half else np.float32)
            else:
                table = t.table_half_bits() if half else t.table
            self.t_table = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(table))
            # the reference kernel reads float32 terms (built on its first use when the
            # fast kernel's table is float16)
            self.t_table_f32 = None if half else self.t_table
            self.t_single = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.single))
            self.t_amb = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.ambient))
            self.t_cos = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.cos, np.float32))
            self.t_depth = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.depth, np.float32))
            self.t_att = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(att, np.float32))   # (K, P)
            self.t_lut = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(lut, np.uint8 if lut8 else np.uint16))

    def _alloc(self, n):
        if n > self._n:
            mf = self.cl.mem_flags
            self.lit = self.cl.Buffer(self.ctx, mf.READ_ONLY, 4 * n * self.P)
            self.trans = self.cl.Buffer(self.ctx, mf.READ_ONLY, 4 * n * self.P)
            self.out = self.cl.Buffer(self.ctx, mf.WRITE_ONLY, 4 * n * 3 * self.C * self.K * self.L)
            self.host = np.empty(n * 3 * self.C * self.K * self.L, np.uint32)
            self._n = n

    def counts_fused(self, co: dict, c_in, reference: bool = False) -> np.ndarray:
        """TermTable.coefficients(p5) → (N, K, 3, L) uint32 counts, terms computed on the device;
        c_in (3,) or (N, 3) the light's colour (per individual); reference: the per-pixel
        scalar kernel instead (for the tests)."""
        cl, clock = self.cl, self.clock
        if clock is not None:
            clock_t = time.perf_counter()
        n = co["si"].shape[0]
        R = max(co["rows"].shape[1], 1)
        rows = np.zeros((n, R), np.int32)
        wts = np.zeros((n, R), np.float32)
        rows[:, :co["rows"].shape[1]] = co["rows"]
        wts[:, :co["wts"].shape[1]] = co["wts"]
        ind = np.concatenate([co["sw"], np.stack([co["Lb"], co["g"], co["sig"]], 1)], 1).astype(np.float32)
        sidx = np.ascontiguousarray(co["si"], np.int32)
        mf = cl.mem_flags
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR
        b_rows = cl.Buffer(self.ctx, ro, hostbuf=rows)
        b_wts = cl.Buffer(self.ctx, ro, hostbuf=wts)
        b_ind = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(ind))
        b_sidx = cl.Buffer(self.ctx, ro, hostbuf=sidx)
        b_lamb = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(co["L_amb"], np.float32))
        m = n * self.C * 3 * self.K * self.L
        if getattr(self, "_fm", 0) < m:                # by size: n and the chunk count may change
            self.f_out = cl.Buffer(self.ctx, mf.WRITE_ONLY, 4 * m)
            self.f_host = np.empty(m, np.uint32)
            self._fm = m
        b_cin = cl.Buffer(self.ctx, ro, hostbuf=_per_individual(c_in, n))
        # one work-item per work-group: pocl's work-group vectorisation across items
        # (the default local size) is twice slower on these private histograms
        if reference:
            if self.t_table_f32 is None:
                table = self.terms.table if self.terms.table.size else np.zeros((1, self.P), np.float32)
                self.t_table_f32 = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(table))
            k, table, att, lut = self.kfused_ref, self.t_table_f32, self.att, self.lut
        else:
            k, table, att, lut = self.kfused, self.t_table, self.t_att, self.t_lut
        if clock is not None:                      # profile: the host's share, then the device's
            self.queue.finish()
            clock_t = _lap(clock, "upload (host → device)", clock_t)
        k(self.queue, (self.C, n), (1, 1), table, self.t_single, self.t_amb, self.t_cos,
          self.t_depth, self.sky, att, lut, b_rows, b_wts, b_sidx, b_ind, b_lamb, self.f_out,
          np.int32(self.P), np.int32(self.C), np.int32(R), b_cin, self.M)
        if clock is not None:
            self.queue.finish()
            clock_t = _lap(clock, "kernel", clock_t)
        cl.enqueue_copy(self.queue, self.f_host[:m], self.f_out)
        h = self.f_host[:m].reshape(n, self.C, 3, self.K, self.L).sum(axis=1, dtype=np.uint32)
        if clock is not None:
            _lap(clock, "readback + chunk sum", clock_t)
        return h.transpose(0, 2, 1, 3)

    def counts(self, lit: np.ndarray, trans: np.ndarray, visible: np.ndarray, c_in) -> np.ndarray:
        """(N, P) float32 lit and trans, (N, P) bool visible (the pixels counted), c_in (3,)
        or (N, 3) → (N, K, 3, L) uint32 histogram counts."""
        cl = self.cl
        n = lit.shape[0]
        self._alloc(n)
        cl.enqueue_copy(self.queue, self.lit, np.ascontiguousarray(lit, np.float32))
        # τ > 1 (never a transmittance) marks the pixels the histograms skip (visible.py)
        cl.enqueue_copy(self.queue, self.trans, np.ascontiguousarray(np.where(visible, trans, 2.0), np.float32))
        mf = cl.mem_flags
        b_cin = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=_per_individual(c_in, n))
        self.kernel(self.queue, (self.C, 3, n), (1, 1, 1), self.lit, self.trans, self.sky, self.att, self.lut,
                    self.out, np.int32(self.P), np.int32(self.C), b_cin, self.M)
        m = n * 3 * self.C * self.K * self.L
        cl.enqueue_copy(self.queue, self.host[:m], self.out)
        h = self.host[:m].reshape(n, 3, self.C, self.K, self.L).sum(axis=2, dtype=np.uint32)
        return h.transpose(0, 2, 1, 3)
