// OpenCL kernels of the κ_a search's histograms (model/objective_cl.py loads them).
//
// Compile-time constants (build options -D...):
//   K   number of κ values tried per channel      L   number of display levels n_L
//   BP  pixels per block in fused_hist's private term arrays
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
                         const float cr, const float cg, const float cb, const float M)
{
    const int chunk = get_global_id(0), c = get_global_id(1), i = get_global_id(2);
    const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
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

/* The arguments of fused_hist and fused_hist_ref: the cloud terms of objective.TermTable
   and, per individual, its look-up (TermTable.coefficients). */
#define FUSED_ARGS                                                            \
    __global const float *table,  /* (J, P) orders + tail                  */ \
    __global const float *single, /* (S, P)                                */ \
    __global const float *ambient,/* (S, P)                                */ \
    __global const float *cosq,   /* (P,)                                  */ \
    __global const float *depth,  /* (P,)                                  */ \
    __global const float *sky,    /* (3, P)                                */ \
    __global const float *att,    /* fused_hist: (P, 16) if K <= 16, else (P, K); ref: (P, K) */ \
    __global const ushort *lut,                                               \
    __global const int *rows,     /* (N, R)                                */ \
    __global const float *wts,    /* (N, R)                                */ \
    __global const int *sidx,     /* (N, 4) σ stencil rows                 */ \
    __global const float *ind,    /* (N, 7): 4 σ weights, Lb, g, sig       */ \
    __global const float *lamb,   /* (N,)                                  */ \
    __global uint *out,           /* (N, C, 3, K, L)                       */ \
    const int P, const int C, const int R,                                    \
    const float cr, const float cg, const float cb, const float M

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

/* Fused: the cloud terms and the κ histograms of all three channels in one pass over
   the pixels, in blocks of BP pixels: the terms as contiguous row sweeps (vectorisable,
   one stream at a time) into private arrays, then the histograms; the same arithmetic
   and summation order per pixel as fused_hist_ref, hence the same counts. */
__kernel void fused_hist(FUSED_ARGS)
{
    FUSED_PROLOGUE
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
            const float od = sig * depth[pb + q];
            trb[q] = od >= TD ? exp(-od) : 2.0f;      /* 2: not visible, skipped */
        }
        for (int r = 0; r < R; ++r) {
            const float w = wi[r];
            __global const float *row = table + (size_t)ri[r] * P + pb;
            for (int q = 0; q < n; ++q) litb[q] += w * row[q];
        }
        for (int q = 0; q < n; ++q) {
            const int p = pb + q;
            const float lit = litb[q], tr = trb[q];
            if (tr > 1.0f) continue;
#if K <= 16
            /* all κ at once in one SIMD vector (att padded to 16 columns), then the
               scalar look-ups and counts */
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
            for (int c = 0; c < 3; ++c) {
                const float s = sky[(size_t)c * P + p];
                const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
                const float d = lit * cin + (tr - 1.0f) * s;
                count_kappas(h + c * K * L, att + (size_t)p * K, s, d, lut, M);
            }
#endif
        }
    }
    FUSED_STORE
}

/* The straightforward per-pixel form of fused_hist: the reference its blocked,
   vectorised form is tested against (identical counts). */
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
            const float cin = c == 0 ? cr : (c == 1 ? cg : cb);
            const float d = lit * cin + (tr - 1.0f) * s;
            count_kappas(h + c * K * L, att + (size_t)p * K, s, d, lut, M);
        }
    }
    FUSED_STORE
}
