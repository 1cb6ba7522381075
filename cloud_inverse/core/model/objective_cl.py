"""OpenCL kernel for the κ_a search's histograms (the GA's hot loop), one fused pass.

For each (pixel chunk, individual) a work-item walks its pixels in blocks: the cloud
terms of a block as contiguous row sweeps, then for every channel and κ value k
L_cg = L_sky + (L_c − L_sky)·e^{−κ_k t_c} (all k in one float16 vector), mapped to
its display level through the same look-up table as the NumPy path and counted in a
private histogram; the chunks' histograms are summed on the host. Counts identical
to the straightforward per-pixel kernel ``fused_hist_ref`` (tested) and, up to
float32 summation order in the terms, to objective.KappaObjective's NumPy path.
Work-groups of one item: pocl's vectorisation across work-items costs twice the
time here. pocl on CPUs runs the work-items on all cores; a GPU works the same way.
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

/* Fused: the cloud terms (objective.TermTable) and the κ histograms of all three
   channels in one pass over the pixels, per (chunk, individual). */
__kernel void fused_hist(__global const float *table,  /* (J, P) orders + tail     */
                         __global const float *single, /* (S, P)                   */
                         __global const float *ambient,/* (S, P)                   */
                         __global const float *cosq,   /* (P,)                     */
                         __global const float *depth,  /* (P,)                     */
                         __global const float *sky,    /* (3, P)                   */
                         __global const float *att,    /* (P, 16) if K <= 16, else (P, K) */
                         __global const ushort *lut,
                         __global const int *rows,     /* (N, R)                   */
                         __global const float *wts,    /* (N, R)                   */
                         __global const int *sidx,     /* (N, 4) σ stencil rows    */
                         __global const float *ind,    /* (N, 7): 4 σ weights, Lb, g, sig */
                         __global const float *lamb,   /* (N,)                     */
                         __global uint *out,           /* (N, C, 3, K, L)          */
                         const int P, const int C, const int R,
                         const float cr, const float cg, const float cb, const float M)
{
    const int chunk = get_global_id(0), i = get_global_id(1);
    const int per = (P + C - 1) / C;
    const int p0 = chunk * per, p1 = min(P, p0 + per);
    uint h[3 * K * L];
    for (int j = 0; j < 3 * K * L; ++j) h[j] = 0;
    __global const float *iv = ind + i * 7;
    __global const int *si = sidx + i * 4;
    const float w0 = iv[0], w1 = iv[1], w2 = iv[2], w3 = iv[3];
    const float Lb = iv[4], g = iv[5], sig = iv[6], La = lamb[i];
    const float a1 = (1.0f - g * g) * 0.07957747154594767f, g2 = 1.0f + g * g;
    __global const int *ri = rows + i * R;
    __global const float *wi = wts + i * R;
    /* blocks of BP pixels: the terms as contiguous row sweeps (vectorisable, one
       stream at a time) into private arrays, then the histograms; same arithmetic
       and summation order per pixel as the per-pixel form */
    float litb[BP], trb[BP];
    for (int pb = p0; pb < p1; pb += BP) {
        const int n = min(BP, p1 - pb);
        __global const float *sg0 = single + (size_t)si[0] * P + pb, *sg1 = single + (size_t)si[1] * P + pb,
                             *sg2 = single + (size_t)si[2] * P + pb, *sg3 = single + (size_t)si[3] * P + pb;
        __global const float *am0 = ambient + (size_t)si[0] * P + pb, *am1 = ambient + (size_t)si[1] * P + pb,
                             *am2 = ambient + (size_t)si[2] * P + pb, *am3 = ambient + (size_t)si[3] * P + pb;
        for (int q = 0; q < n; ++q) {
            const float sg = w0 * sg0[q] + w1 * sg1[q] + w2 * sg2[q] + w3 * sg3[q];
            const float am = w0 * am0[q] + w1 * am1[q] + w2 * am2[q] + w3 * am3[q];
            const float den = fmax(g2 - 2.0f * g * cosq[pb + q], 1e-12f);
            const float phase = a1 / (den * sqrt(den));
            litb[q] = Lb * phase * sg + La * am;
            trb[q] = exp(-sig * depth[pb + q]);
        }
        for (int r = 0; r < R; ++r) {
            const float w = wi[r];
            __global const float *row = table + (size_t)ri[r] * P + pb;
            for (int q = 0; q < n; ++q) litb[q] += w * row[q];
        }
        for (int q = 0; q < n; ++q) {
            const int p = pb + q;
            const float lit = litb[q], tr = trb[q];
#if K <= 16
            /* all κ at once in one SIMD vector (att16 padded to 16 columns), then
               the scalar look-ups and counts */
            const float16 av = vload16(p, att);
            for (int c = 0; c < 3; ++c) {
                const float s = sky[(size_t)c * P + p];
                const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
                const float d = lit * cin + (tr - 1.0f) * s;
                const float16 v = clamp((float16)(s) + (float16)(d) * av, 0.0f, 1.0f);
                int ix[16];
                vstore16(convert_int16(v * M), 0, ix);   /* float → int: round to zero, as (int) */
                for (int k = 0; k < K; ++k) h[(c * K + k) * L + lut[ix[k]]] += 1u;
            }
#else
            __global const float *a = att + (size_t)p * K;
            for (int c = 0; c < 3; ++c) {
                const float s = sky[(size_t)c * P + p];
                const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
                const float d = lit * cin + (tr - 1.0f) * s;
                for (int k = 0; k < K; ++k) {
                    const float v = clamp(s + d * a[k], 0.0f, 1.0f);
                    h[(c * K + k) * L + lut[(int)(v * M)]] += 1u;
                }
            }
#endif
        }
    }
    __global uint *o = out + ((size_t)(i * C + chunk)) * 3 * K * L;
    for (int j = 0; j < 3 * K * L; ++j) o[j] = h[j];
}

/* The straightforward per-pixel form of fused_hist (the reference its blocked,
   vectorised form is tested against: identical counts). */
__kernel void fused_hist_ref(__global const float *table,  /* (J, P) orders + tail     */
                         __global const float *single, /* (S, P)                   */
                         __global const float *ambient,/* (S, P)                   */
                         __global const float *cosq,   /* (P,)                     */
                         __global const float *depth,  /* (P,)                     */
                         __global const float *sky,    /* (3, P)                   */
                         __global const float *att,    /* (P, K)                   */
                         __global const ushort *lut,
                         __global const int *rows,     /* (N, R)                   */
                         __global const float *wts,    /* (N, R)                   */
                         __global const int *sidx,     /* (N, 4) σ stencil rows    */
                         __global const float *ind,    /* (N, 7): 4 σ weights, Lb, g, sig */
                         __global const float *lamb,   /* (N,)                     */
                         __global uint *out,           /* (N, C, 3, K, L)          */
                         const int P, const int C, const int R,
                         const float cr, const float cg, const float cb, const float M)
{
    const int chunk = get_global_id(0), i = get_global_id(1);
    const int per = (P + C - 1) / C;
    const int p0 = chunk * per, p1 = min(P, p0 + per);
    uint h[3 * K * L];
    for (int j = 0; j < 3 * K * L; ++j) h[j] = 0;
    __global const float *iv = ind + i * 7;
    __global const int *si = sidx + i * 4;
    const float w0 = iv[0], w1 = iv[1], w2 = iv[2], w3 = iv[3];
    const float Lb = iv[4], g = iv[5], sig = iv[6], La = lamb[i];
    const float a1 = (1.0f - g * g) * 0.07957747154594767f, g2 = 1.0f + g * g;
    __global const int *ri = rows + i * R;
    __global const float *wi = wts + i * R;
    for (int p = p0; p < p1; ++p) {
        const float sg = w0 * single[(size_t)si[0] * P + p] + w1 * single[(size_t)si[1] * P + p]
                       + w2 * single[(size_t)si[2] * P + p] + w3 * single[(size_t)si[3] * P + p];
        const float am = w0 * ambient[(size_t)si[0] * P + p] + w1 * ambient[(size_t)si[1] * P + p]
                       + w2 * ambient[(size_t)si[2] * P + p] + w3 * ambient[(size_t)si[3] * P + p];
        const float den = fmax(g2 - 2.0f * g * cosq[p], 1e-12f);
        const float phase = a1 / (den * sqrt(den));
        float lit = Lb * phase * sg + La * am;
        for (int r = 0; r < R; ++r) lit += wi[r] * table[(size_t)ri[r] * P + p];
        const float tr = exp(-sig * depth[p]);
        __global const float *a = att + (size_t)p * K;
        for (int c = 0; c < 3; ++c) {
            const float s = sky[(size_t)c * P + p];
            const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
            const float d = lit * cin + (tr - 1.0f) * s;
            for (int k = 0; k < K; ++k) {
                const float v = clamp(s + d * a[k], 0.0f, 1.0f);
                h[(c * K + k) * L + lut[(int)(v * M)]] += 1u;
            }
        }
    }
    __global uint *o = out + ((size_t)(i * C + chunk)) * 3 * K * L;
    for (int j = 0; j < 3 * K * L; ++j) o[j] = h[j];
}
"""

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
        self.prg = cl.Program(self.ctx, _SRC).build(options=[f"-DK={self.K}", f"-DL={self.L}", f"-DBP={BLOCK_PIXELS}"])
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

    def counts(self, lit: np.ndarray, trans: np.ndarray, c_in) -> np.ndarray:
        """(N, P) float32 lit and trans → (N, K, 3, L) uint32 histogram counts."""
        cl = self.cl
        n = lit.shape[0]
        self._alloc(n)
        cl.enqueue_copy(self.queue, self.lit, np.ascontiguousarray(lit, np.float32))
        cl.enqueue_copy(self.queue, self.trans, np.ascontiguousarray(trans, np.float32))
        c = np.asarray(c_in, np.float32)
        self.kernel(self.queue, (self.C, 3, n), (1, 1, 1), self.lit, self.trans, self.sky, self.att, self.lut,
                    self.out, np.int32(self.P), np.int32(self.C),
                    c[0], c[1], c[2], self.M)
        m = n * 3 * self.C * self.K * self.L
        cl.enqueue_copy(self.queue, self.host[:m], self.out)
        h = self.host[:m].reshape(n, 3, self.C, self.K, self.L).sum(axis=2, dtype=np.uint32)
        return h.transpose(0, 2, 1, 3)
