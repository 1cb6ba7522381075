// OpenCL kernels of the κ_a search's histograms (model/objective_cl.py loads them).
//
// Compile-time constants (build options -D...):
//   K   number of κ values tried per channel      L   number of display levels n_L
//   BP  pixels per block in fused_hist's private term arrays
//   TABLE_HALF  fused_hist's table holds float16 bit patterns (else float32)
//   LUT_T       fused_hist's look-up table type: uchar when L <= 256, else ushort
//   INLINE_BUILTINS  1 on pocl's CPU driver: sqrt inline (IEEE there, as the builtin)
//   TD  a pixel counts only where the cloud's optical depth σ_t·depth ≥ TD (visible.py,
//       VISIBLE_DEPTH = ln 2: coverage ≥ 0.5): the pixels a photograph's mask calls cloud.
//       kappa_hist gets τ from the host, with τ > 1 marking the pixels to skip.
// K and L are constants so that each work-item's histogram is a private array.
//
// Every kernel maps L_cg = L_sky + (L_c − L_sky)·e^{−κ_k t_c}, clamped to [0, 1], to its
// display level through the look-up table lut (M + 1 entries: the level of the linear
// value j / M), and counts it in a private histogram; the host sums the pixel chunks'
// histograms. P cloud pixels, C pixel chunks, N individuals.

#define INV_4PI 0.07957747154594767f

/* Count one pixel of one channel for every κ value: h[k·L + level], k < K.
   s: L_sky; d: L_c − L_sky; a: the pixel's K values e^{−κ_k t_c}. */
inline void count_kappas(uint *h, __global const float *a, const float s, const float d,
                         __global const ushort *lut, const float M)
{
    for (int k = 0; k < K; ++k) {
        const float v = clamp(s + d * a[k], 0.0f, 1.0f);
        h[k * L + lut[(int)(v * M)]] += 1u;
    }
}

/* The pixel range [p0, p1) of work-item chunk `chunk` of C. */
#define CHUNK_RANGE                                                           \
    const int per = (P + C - 1) / C;                                          \
    const int p0 = chunk * per, p1 = min(P, p0 + per);

/* Two-step form: the cloud terms come from the host. One work-item per
   (pixel chunk, channel c, individual i). */
__kernel void kappa_hist(__global const float *lit,    /* (N, P) sun + ambient   */
                         __global const float *trans,  /* (N, P) τ to the sky    */
                         __global const float *sky,    /* (3, P)                 */
                         __global const float *att,    /* (P, K) e^{-κ t_c}      */
                         __global const ushort *lut,   /* (M + 1,) levels        */
                         __global uint *out,           /* (N, 3, C, K, L)        */
                         const int P, const int C,
                         __global const float *cin3,   /* (N, 3) c_in per individual */
                         const float M)
{
    const int chunk = get_global_id(0), c = get_global_id(1), i = get_global_id(2);
    const float cin = cin3[i * 3 + c];
    CHUNK_RANGE
    uint h[K * L];
    for (int j = 0; j < K * L; ++j) h[j] = 0;
    __global const float *li = lit + (size_t)i * P, *tr = trans + (size_t)i * P;
    __global const float *sk = sky + (size_t)c * P;
    for (int p = p0; p < p1; ++p) {
        if (tr[p] > 1.0f) continue;
        const float s = sk[p];
        const float d = li[p] * cin + (tr[p] - 1.0f) * s;
        count_kappas(h, att + (size_t)p * K, s, d, lut, M);
    }
    __global uint *o = out + ((size_t)((i * 3 + c) * C + chunk)) * K * L;
    for (int j = 0; j < K * L; ++j) o[j] = h[j];
}

/* The arguments of fused_hist_ref (fused_hist takes the same, with its own table,
   att and lut layouts): the cloud terms of objective.TermTable and, per individual,
   its look-up (TermTable.coefficients). */
#define FUSED_ARGS                                                            \
    __global const float *table,  /* (J, P) orders + tail                  */ \
    __global const float *single, /* (S, P)                                */ \
    __global const float *ambient,/* (S, P)                                */ \
    __global const float *cosq,   /* (P,)                                  */ \
    __global const float *depth,  /* (P,)                                  */ \
    __global const float *sky,    /* (3, P)                                */ \
    __global const float *att,    /* (P, K) e^{-κ_k t_c}                 */ \
    __global const ushort *lut,                                               \
    __global const int *rows,     /* (N, R)                                */ \
    __global const float *wts,    /* (N, R)                                */ \
    __global const int *sidx,     /* (N, 4) σ stencil rows                 */ \
    __global const float *ind,    /* (N, 7): 4 σ weights, Lb, g, sig       */ \
    __global const float *lamb,   /* (N,)                                  */ \
    __global uint *out,           /* (N, C, 3, K, L)                       */ \
    const int P, const int C, const int R,                                    \
    __global const float *cin3,   /* (N, 3) c_in per individual            */ \
    const float M

/* One work-item per (pixel chunk, individual i): its pixel range, its zeroed private
   histogram h (3, K, L), and individual i's look-up: σ stencil rows si and weights
   w0..w3, Lb = L_in·β, g, sig = σ_t, La = L_amb, the Henyey–Greenstein constants
   a1 = (1 − g²)/4π and g2 = 1 + g², the table rows ri and their weights wi. */
#define FUSED_PROLOGUE                                                        \
    const int chunk = get_global_id(0), i = get_global_id(1);                 \
    CHUNK_RANGE                                                               \
    uint h[3 * K * L];                                                        \
    for (int j = 0; j < 3 * K * L; ++j) h[j] = 0;                             \
    __global const float *iv = ind + i * 7;                                   \
    __global const int *si = sidx + i * 4;                                    \
    const float w0 = iv[0], w1 = iv[1], w2 = iv[2], w3 = iv[3];               \
    const float Lb = iv[4], g = iv[5], sig = iv[6], La = lamb[i];             \
    const float a1 = (1.0f - g * g) * INV_4PI, g2 = 1.0f + g * g;             \
    __global const int *ri = rows + i * R;                                    \
    __global const float *wi = wts + i * R;

/* Write the private histogram h (3, K, L) to the work-item's slot of out. */
#define FUSED_STORE                                                           \
    __global uint *o = out + ((size_t)(i * C + chunk)) * 3 * K * L;           \
    for (int j = 0; j < 3 * K * L; ++j) o[j] = h[j];

/* Table entries: float32, or float16 bit patterns (TABLE_HALF) when the table came
   from float16 and so converts back exactly. */
#ifdef TABLE_HALF
#define TABLE_T ushort
/* float16 bits → float32, exact for normal, subnormal and zero values (the table
   holds no inf/nan); plain integer and float arithmetic, no builtin call, so that the
   row sweeps vectorise (pocl's vload_half is an out-of-line call per element) */
inline float table_value(const uint h)
{
    const uint a = h & 0x7fffu, sgn = (h & 0x8000u) << 16;
    const float sub = (float)a * 5.9604644775390625e-8f;      /* a·2^-24: exact */
    return as_float(sgn | (a < 0x400u ? as_uint(sub) : (a << 13) + 0x38000000u));
}
#else
#define TABLE_T float
#define table_value(x) (x)
#endif
#ifndef LUT_T
#define LUT_T ushort                  /* uchar when L <= 256: half the cache footprint */
#endif
#ifndef BO
#define BO (16 * BP)                  /* pixels per term block (a multiple of BP) */
#endif
/* pocl's CPU driver calls sqrt out of line, which stops the loop's vectorisation;
   its sqrt is IEEE, as __builtin_sqrtf (-DINLINE_BUILTINS=1 by the host there only) */
#if INLINE_BUILTINS
#define SQRT_INLINE(x) __builtin_sqrtf(x)
#else
#define SQRT_INLINE(x) sqrt(x)
#endif

/* Fused: the cloud terms and the κ histograms of all three channels, each step a loop
   over a block's pixels that the compiler vectorises: the terms of BO pixels as
   contiguous row sweeps (four rows a sweep), then per block of BP pixels its visible
   ones, per channel and κ the display index of every pixel, and last the counts of
   the visible ones, the K κ values of one pixel in turn (distinct counters: no
   store-to-load chain).
   pocl calls even clamp/fmax/sqrt out of line, and a call in a loop stops its
   vectorisation: the hot loops use none (clamp written out, NaN → 0 as clamp).
   Per pixel the same arithmetic, in the same order, as fused_hist_ref: the same
   counts (tested). Private arrays: about BO + (K + 3)·BP words. */
__kernel void fused_hist(__global const TABLE_T *table,  /* (J, P) orders + tail       */
                         __global const float *single,   /* (S, P)                     */
                         __global const float *ambient,  /* (S, P)                     */
                         __global const float *cosq,     /* (P,)                       */
                         __global const float *depth,    /* (P,)                       */
                         __global const float *sky,      /* (3, P)                     */
                         __global const float *att,      /* (K, P) e^{-κ_k t_c}        */
                         __global const LUT_T *lut,      /* (M + 1,) levels            */
                         __global const int *rows,       /* (N, R)                     */
                         __global const float *wts,      /* (N, R)                     */
                         __global const int *sidx,       /* (N, 4) σ stencil rows      */
                         __global const float *ind,      /* (N, 7): 4 σ weights, Lb, g, sig */
                         __global const float *lamb,     /* (N,)                       */
                         __global uint *out,             /* (N, C, 3, K, L)            */
                         const int P, const int C, const int R,
                         __global const float *cin3,     /* (N, 3) c_in per individual */
                         const float M)
{
    FUSED_PROLOGUE
    float lit[BO], tr[BP], dv[BP];
    int vq[BP], ix[K * BP];
    for (int po = p0; po < p1; po += BO) {
        /* terms of BO pixels: long contiguous row sweeps (the table rows of one
           individual lie far apart: short sweeps leave the prefetcher behind) */
        const int no = min(BO, p1 - po);
        __global const float *sg0 = single + (size_t)si[0] * P + po, *sg1 = single + (size_t)si[1] * P + po,
                             *sg2 = single + (size_t)si[2] * P + po, *sg3 = single + (size_t)si[3] * P + po;
        __global const float *am0 = ambient + (size_t)si[0] * P + po, *am1 = ambient + (size_t)si[1] * P + po,
                             *am2 = ambient + (size_t)si[2] * P + po, *am3 = ambient + (size_t)si[3] * P + po;
        for (int q = 0; q < no; ++q) {
            const float sg = w0 * sg0[q] + w1 * sg1[q] + w2 * sg2[q] + w3 * sg3[q];
            const float am = w0 * am0[q] + w1 * am1[q] + w2 * am2[q] + w3 * am3[q];
            const float den0 = g2 - 2.0f * g * cosq[po + q];
            const float den = den0 > 1e-12f ? den0 : 1e-12f;              /* fmax(den0, 1e-12) */
            const float phase = a1 / (den * SQRT_INLINE(den));
            lit[q] = Lb * phase * sg + La * am;
        }
        int r = 0;
        for (; r + 4 <= R; r += 4) {       /* four rows a sweep, summed in row order */
            const float wa = wi[r], wb = wi[r + 1], wc = wi[r + 2], wd = wi[r + 3];
            __global const TABLE_T *ra = table + (size_t)ri[r] * P + po, *rb = table + (size_t)ri[r + 1] * P + po,
                                   *rc = table + (size_t)ri[r + 2] * P + po, *rd = table + (size_t)ri[r + 3] * P + po;
            for (int q = 0; q < no; ++q) {
                float x = lit[q];
                x += wa * table_value(ra[q]);
                x += wb * table_value(rb[q]);
                x += wc * table_value(rc[q]);
                x += wd * table_value(rd[q]);
                lit[q] = x;
            }
        }
        for (; r < R; ++r) {
            const float w = wi[r];
            __global const TABLE_T *row = table + (size_t)ri[r] * P + po;
            for (int q = 0; q < no; ++q) lit[q] += w * table_value(row[q]);
        }
        for (int pb = 0; pb < no; pb += BP) {
            /* the block's visible pixels (σ_t·depth ≥ TD), in order, and their τ */
            const int n = min(BP, no - pb);
            int nv = 0;
            for (int q = 0; q < n; ++q) {
                const float od = sig * depth[po + pb + q];
                tr[q] = 2.0f;
                if (od >= TD) { tr[q] = exp(-od); vq[nv++] = q; }
            }
            if (nv == 0) continue;
            const float *lb = lit + pb;
            for (int c = 0; c < 3; ++c) {
                const float cin = cin3[i * 3 + c];
                __global const float *sk = sky + (size_t)c * P + po + pb;
                for (int q = 0; q < n; ++q) dv[q] = lb[q] * cin + (tr[q] - 1.0f) * sk[q];
                for (int k = 0; k < K; ++k) {
                    __global const float *ak = att + (size_t)k * P + po + pb;
                    int *ik = ix + k * BP;
                    for (int q = 0; q < n; ++q) {
                        const float x = sk[q] + dv[q] * ak[q];
                        const float v = x > 0.0f ? (x < 1.0f ? x : 1.0f) : 0.0f;   /* clamp(x, 0, 1) */
                        ik[q] = (int)(v * M);
                    }
                }
                uint *hc = h + c * K * L;
                for (int j = 0; j < nv; ++j) {
                    const int q = vq[j];
                    for (int k = 0; k < K; ++k) hc[k * L + lut[ix[k * BP + q]]] += 1u;
                }
            }
        }
    }
    FUSED_STORE
}

/* The straightforward per-pixel form of fused_hist: the reference its blocked,
   vectorised form is tested against (identical counts), always float32 terms and a
   ushort look-up table. */
__kernel void fused_hist_ref(FUSED_ARGS)
{
    FUSED_PROLOGUE
    for (int p = p0; p < p1; ++p) {
        const float sg = w0 * single[(size_t)si[0] * P + p] + w1 * single[(size_t)si[1] * P + p]
                       + w2 * single[(size_t)si[2] * P + p] + w3 * single[(size_t)si[3] * P + p];
        const float am = w0 * ambient[(size_t)si[0] * P + p] + w1 * ambient[(size_t)si[1] * P + p]
                       + w2 * ambient[(size_t)si[2] * P + p] + w3 * ambient[(size_t)si[3] * P + p];
        const float den = fmax(g2 - 2.0f * g * cosq[p], 1e-12f);
        const float phase = a1 / (den * sqrt(den));
        float lit = Lb * phase * sg + La * am;
        for (int r = 0; r < R; ++r) lit += wi[r] * table[(size_t)ri[r] * P + p];
        const float od = sig * depth[p];
        if (od < TD) continue;
        const float tr = exp(-od);
        for (int c = 0; c < 3; ++c) {
            const float s = sky[(size_t)c * P + p];
            const float cin = cin3[i * 3 + c];
            const float d = lit * cin + (tr - 1.0f) * s;
            count_kappas(h + c * K * L, att + (size_t)p * K, s, d, lut, M);
        }
    }
    FUSED_STORE
}
