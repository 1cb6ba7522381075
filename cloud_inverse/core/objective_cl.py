"""OpenCL kernel for the κ_a search's histograms (the GA's hot loop), one fused pass.

For each (individual i, channel c, pixel chunk) a work-item walks its pixels once
and, for every κ value k, forms L_cg = L_sky + (L_c − L_sky)·e^{−κ_k t_c}, maps it
to its display level through the same look-up table as the NumPy path and counts
it in a private histogram; the chunks' histograms are summed on the host. Same
counts as objective.KappaObjective's NumPy path (tested). pocl on CPUs runs the
work-items on all cores; a GPU device works the same way.
"""
from __future__ import annotations

import numpy as np

_SRC = r"""
/* K (κ values) and L (levels) are compile-time constants so the histogram is private */
__kernel void kappa_hist(__global const float *lit,    /* (N, P) sun + ambient   */
                         __global const float *trans,  /* (N, P) τ to the sky    */
                         __global const float *sky,    /* (3, P)                 */
                         __global const float *att,    /* (P, K) e^{-κ t_c}      */
                         __global const ushort *lut,   /* (M + 1,) levels        */
                         __global uint *out,           /* (N, 3, C, K, L)        */
                         const int P, const int C,
                         const float cr, const float cg, const float cb, const float M)
{
    const int chunk = get_global_id(0), c = get_global_id(1), i = get_global_id(2);
    const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
    const int per = (P + C - 1) / C;
    const int p0 = chunk * per, p1 = min(P, p0 + per);
    uint h[K * L];
    for (int j = 0; j < K * L; ++j) h[j] = 0;
    __global const float *li = lit + (size_t)i * P, *tr = trans + (size_t)i * P;
    __global const float *sk = sky + (size_t)c * P;
    for (int p = p0; p < p1; ++p) {
        const float s = sk[p];
        const float d = li[p] * cin + (tr[p] - 1.0f) * s;
        __global const float *a = att + (size_t)p * K;
        for (int k = 0; k < K; ++k) {
            const float v = clamp(s + d * a[k], 0.0f, 1.0f);
            h[k * L + lut[(int)(v * M)]] += 1u;
        }
    }
    __global uint *o = out + ((size_t)((i * 3 + c) * C + chunk)) * K * L;
    for (int j = 0; j < K * L; ++j) o[j] = h[j];
}
"""


class KappaHistCL:
    """Holds the context, the compiled kernel and the per-run constant buffers."""

    def __init__(self, sky: np.ndarray, att: np.ndarray, lut: np.ndarray, n_levels: int, chunks: int = 8):
        import pyopencl as cl
        self.cl = cl
        devs = [d for p in cl.get_platforms() for d in p.get_devices()]
        if not devs:
            raise RuntimeError("no OpenCL device")
        self.ctx = cl.Context([devs[0]])
        self.queue = cl.CommandQueue(self.ctx)
        self.P, self.K, self.L, self.C = sky.shape[1], att.shape[0], int(n_levels), int(chunks)
        self.prg = cl.Program(self.ctx, _SRC).build(options=[f"-DK={self.K}", f"-DL={self.L}"])
        self.kernel = cl.Kernel(self.prg, "kappa_hist")
        mf = cl.mem_flags
        self.sky = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(sky, np.float32))
        self.att = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(np.asarray(att, np.float32).T))
        self.lut = cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(lut, np.uint16))
        self.M = np.float32(lut.size - 1)
        self._n = 0

    def _alloc(self, n):
        if n > self._n:
            mf = self.cl.mem_flags
            self.lit = self.cl.Buffer(self.ctx, mf.READ_ONLY, 4 * n * self.P)
            self.trans = self.cl.Buffer(self.ctx, mf.READ_ONLY, 4 * n * self.P)
            self.out = self.cl.Buffer(self.ctx, mf.WRITE_ONLY, 4 * n * 3 * self.C * self.K * self.L)
            self.host = np.empty(n * 3 * self.C * self.K * self.L, np.uint32)
            self._n = n

    def counts(self, lit: np.ndarray, trans: np.ndarray, c_in) -> np.ndarray:
        """(N, P) float32 lit and trans → (N, K, 3, L) uint32 histogram counts."""
        cl = self.cl
        n = lit.shape[0]
        self._alloc(n)
        cl.enqueue_copy(self.queue, self.lit, np.ascontiguousarray(lit, np.float32))
        cl.enqueue_copy(self.queue, self.trans, np.ascontiguousarray(trans, np.float32))
        c = np.asarray(c_in, np.float32)
        self.kernel(self.queue, (self.C, 3, n), None, self.lit, self.trans, self.sky, self.att, self.lut,
                    self.out, np.int32(self.P), np.int32(self.C),
                    c[0], c[1], c[2], self.M)
        m = n * 3 * self.C * self.K * self.L
        cl.enqueue_copy(self.queue, self.host[:m], self.out)
        h = self.host[:m].reshape(n, 3, self.C, self.K, self.L).sum(axis=2, dtype=np.uint32)
        return h.transpose(0, 2, 1, 3)
