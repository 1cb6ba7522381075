"""The κ_a search's histograms on an OpenCL device (the search's hot loop), one fused pass.

Kernels live in ``objective_kernels.cl`` beside this module. For each (pixel chunk,
individual) a work-item of ``fused_hist`` walks its pixels in blocks: the cloud terms
of a block as contiguous row sweeps, then for every channel and κ value k
L_cg = L_sky + (L_c − L_sky)·e^{−κ_k t_c} (all k in one float16 vector), mapped to
its display level through the same look-up table as the NumPy path and counted in a
private histogram; the chunks' histograms are summed on the host. Counts identical
to the straightforward per-pixel kernel ``fused_hist_ref`` (tested) and, up to
float32 summation order in the terms, to objective.KappaObjective's NumPy path.
Work-groups of one item: pocl's vectorisation across work-items costs twice the
time here. pocl on CPUs runs the work-items on all cores; a GPU works the same way.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .visible import VISIBLE_DEPTH

KERNEL_FILE = Path(__file__).with_name("objective_kernels.cl")

#: pixels per block in the fused kernel's private term arrays
BLOCK_PIXELS = 64

#: the fused kernel keeps 3·K·L counters per work-item: above this, the two-step path
FUSED_MAX_COUNTERS = 8192


class KappaHistCL:
    """Holds the context, the compiled kernel and the per-run constant buffers."""

    def __init__(self, sky: np.ndarray, att: np.ndarray, lut: np.ndarray, n_levels: int, chunks: int = 16,
                 terms=None):
        import pyopencl as cl
        self.cl = cl
        devs = [d for p in cl.get_platforms() for d in p.get_devices()]
        if not devs:
            raise RuntimeError("no OpenCL device")
        self.ctx = cl.Context([devs[0]])
        self.queue = cl.CommandQueue(self.ctx)
        self.P, self.K, self.L, self.C = sky.shape[1], att.shape[0], int(n_levels), int(chunks)
        self.prg = cl.Program(self.ctx, KERNEL_FILE.read_text()).build(options=[f"-DK={self.K}", f"-DL={self.L}", f"-DBP={BLOCK_PIXELS}",
                                                                            f"-DTD={float(VISIBLE_DEPTH)!r}f"])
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
            t = terms
            self.kfused = cl.Kernel(self.prg, "fused_hist")
            self.kfused_ref = cl.Kernel(self.prg, "fused_hist_ref")
            table = t.table if t.table.size else np.zeros((1, self.P), np.float32)
            self.t_table = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(table))
            self.t_single = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.single))
            self.t_amb = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.ambient))
            self.t_cos = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.cos, np.float32))
            self.t_depth = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(t.depth, np.float32))
            at = np.asarray(att, np.float32).T                     # (P, K)
            if self.K <= 16:                                       # the kernel's float16 rows
                at = np.concatenate([at, np.zeros((self.P, 16 - self.K), np.float32)], 1)
            self.t_att = cl.Buffer(self.ctx, ro, hostbuf=np.ascontiguousarray(at))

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
        reference: the per-pixel scalar kernel instead (for the tests)."""
        cl = self.cl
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
        if getattr(self, "_fn", 0) < n:
            self.f_out = cl.Buffer(self.ctx, mf.WRITE_ONLY, 4 * m)
            self.f_host = np.empty(m, np.uint32)
            self._fn = n
        c = np.asarray(c_in, np.float32)
        # one work-item per work-group: pocl's work-group vectorisation across items
        # (the default local size) is twice slower on these private histograms
        k, att = (self.kfused_ref, self.att) if reference else (self.kfused, self.t_att)
        k(self.queue, (self.C, n), (1, 1), self.t_table, self.t_single, self.t_amb, self.t_cos,
                    self.t_depth, self.sky, att, self.lut, b_rows, b_wts, b_sidx, b_ind, b_lamb, self.f_out,
                    np.int32(self.P), np.int32(self.C), np.int32(R), c[0], c[1], c[2], self.M)
        cl.enqueue_copy(self.queue, self.f_host[:m], self.f_out)
        h = self.f_host[:m].reshape(n, self.C, 3, self.K, self.L).sum(axis=1, dtype=np.uint32)
        return h.transpose(0, 2, 1, 3)

    def counts(self, lit: np.ndarray, trans: np.ndarray, visible: np.ndarray, c_in) -> np.ndarray:
        """(N, P) float32 lit and trans, (N, P) bool visible (the pixels counted) →
        (N, K, 3, L) uint32 histogram counts."""
        cl = self.cl
        n = lit.shape[0]
        self._alloc(n)
        cl.enqueue_copy(self.queue, self.lit, np.ascontiguousarray(lit, np.float32))
        # τ > 1 (never a transmittance) marks the pixels the histograms skip (visible.py)
        cl.enqueue_copy(self.queue, self.trans, np.ascontiguousarray(np.where(visible, trans, 2.0), np.float32))
        c = np.asarray(c_in, np.float32)
        self.kernel(self.queue, (self.C, 3, n), (1, 1, 1), self.lit, self.trans, self.sky, self.att, self.lut,
                    self.out, np.int32(self.P), np.int32(self.C),
                    c[0], c[1], c[2], self.M)
        m = n * 3 * self.C * self.K * self.L
        cl.enqueue_copy(self.queue, self.host[:m], self.out)
        h = self.host[:m].reshape(n, 3, self.C, self.K, self.L).sum(axis=2, dtype=np.uint32)
        return h.transpose(0, 2, 1, 3)
