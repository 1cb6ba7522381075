// OpenCL kernels of the precompute (see backends/__init__.py for the contract).
//
// Compile-time constants (build options -D...):
//   NS   number of sigma_t nodes        NG  number of g nodes
//   NK   number of orders held          NB  number of tail albedo nodes (0 = no tail)
//   KMAX highest order walked           NM  highest order held per order (max(orders))
//   MB   macro-cell size in voxels (empty-space skipping)
//   REG_SIGMA 1 when sigma is a regular grid (march_primary's fast exponentials)
//   STRAT 1: random_walk's paths of one component stratify their random numbers (strat_rnd)
//   FAST_EXP 1: random_walk's σ-node weights take their exps from exp_nonpos (inline,
//   vectorised; within 2 ulp), 0: from the builtin exp
//   SUN_MIS 1: random_walk also draws the last direction of each order from the HG
//   lobe about the sun (balance heuristic with the walk's own direction); 2: also
//   the last two (strategy C), three strategies under the balance heuristic

//   INLINE_BUILTINS 1: the simple builtins inline (pocl's CPU driver; see below)
//   INTERLEAVE 1: per-ray sums stored element-major (stride = rays per launch) so a
//   GPU's neighbouring work items touch neighbouring addresses; 0: ray-major (CPU)
#if INTERLEAVE
#define AT(base, i) base[(size_t)(i) * chunk_stride]
#else
#define AT(base, i) base[i]
#endif

// orders above TAIL_AFTER feed the tail (none without tail nodes)
#if NB > 0
#define TAIL_AFTER NM
#else
#define TAIL_AFTER KMAX
#endif
//
// Volumes are (nx, ny, nz) C-order float32, sampled in index space with trilinear
// interpolation of voxel-centred values, zero outside. Distances t are in BU: a ray
// is o + t*d with d the index-space image of a world unit vector.

// ---- inline forms of the simple builtins -----------------------------------------
// pocl's CPU driver calls even fmin/fmax/floor/mad/dot/fabs/clamp/sqrt/mul_hi out of
// line (a function call per use, ~12 per march step, 4 per random number); these are
// the same operations, bit for bit, inline (the walk −25 % on 2 cores): fmin/fmax as
// IEEE minNum/maxNum (a NaN operand gives the other), floor and sqrt as IEEE, mad as
// a product then a sum (pocl's mad is not fused: no contraction here), dot as the
// three products summed left to right, mul_hi as the high word of the 64-bit product.
// Forcing the walk's own helpers (trilinear, march) inline did not help (+8 %).
#if INLINE_BUILTINS              /* -D by the host on pocl's CPU driver only */
#define CI_F __attribute__((overloadable, always_inline)) inline
CI_F float ci_fmin(float a, float b) { return __builtin_fminf(a, b); }
CI_F float ci_fmax(float a, float b) { return __builtin_fmaxf(a, b); }
CI_F float3 ci_fmin(float3 a, float3 b) {
    return (float3)(__builtin_fminf(a.x, b.x), __builtin_fminf(a.y, b.y), __builtin_fminf(a.z, b.z));
}
CI_F float3 ci_fmax(float3 a, float3 b) {
    return (float3)(__builtin_fmaxf(a.x, b.x), __builtin_fmaxf(a.y, b.y), __builtin_fmaxf(a.z, b.z));
}
CI_F float ci_floor(float x) { return __builtin_floorf(x); }
CI_F float3 ci_floor(float3 x) { return (float3)(__builtin_floorf(x.x), __builtin_floorf(x.y), __builtin_floorf(x.z)); }
CI_F float ci_fabs(float x) { return __builtin_fabsf(x); }
CI_F float ci_sqrt(float x) { return __builtin_sqrtf(x); }
CI_F float ci_clamp(float x, float lo, float hi) { return __builtin_fminf(__builtin_fmaxf(x, lo), hi); }
CI_F float ci_mad(float a, float b, float c) {
#pragma OPENCL FP_CONTRACT OFF
    const float m = a * b;
    return m + c;
}
CI_F float ci_dot(float3 a, float3 b) {
#pragma OPENCL FP_CONTRACT OFF
    const float3 m = a * b;
    const float s = m.x + m.y;
    return s + m.z;
}
CI_F uint ci_mul_hi(uint a, uint b) { return (uint)(((ulong)a * (ulong)b) >> 32); }
// pocl declares these as macros too: undefined first, so the build log stays empty
#undef fmin
#define fmin(a, b) ci_fmin(a, b)
#undef fmax
#define fmax(a, b) ci_fmax(a, b)
#undef floor
#define floor(x) ci_floor(x)
#undef fabs
#define fabs(x) ci_fabs(x)
#undef sqrt
#define sqrt(x) ci_sqrt(x)
#undef clamp
#define clamp(x, lo, hi) ci_clamp(x, lo, hi)
#undef mad
#define mad(a, b, c) ci_mad(a, b, c)
#undef dot
#define dot(a, b) ci_dot(a, b)
#undef mul_hi
#define mul_hi(a, b) ci_mul_hi(a, b)
#endif

// trilinear's hot path inline and its grid-edge path out of line on pocl's CPU driver
// (the walk −5 %); other compilers choose
#if INLINE_BUILTINS
#define CI_HOT inline __attribute__((always_inline))
#define CI_COLD __attribute__((noinline))
#else
#define CI_HOT inline
#define CI_COLD inline
#endif

#define INV_4PI 0.07957747154594767f
#define TWO_PI 6.283185307179586f

typedef struct { int nx, ny, nz, mx, my, mz; } grid_t;

// ---- trilinear look-up, zero outside -------------------------------------------
inline float fetch(__global const float *v, grid_t G, int i, int j, int k) {
    if (i < 0 || j < 0 || k < 0 || i >= G.nx || j >= G.ny || k >= G.nz) return 0.0f;
    return v[((size_t)i * G.ny + j) * G.nz + k];
}

// the look-up of a cell that touches the grid's edge (out of line: rare)
CI_COLD float trilinear_edge(__global const float *v, grid_t G, int i, int j, int k, float3 a) {
    if (i < -1 || j < -1 || k < -1 || i >= G.nx || j >= G.ny || k >= G.nz) return 0.0f;
    float c000 = fetch(v, G, i, j, k),         c001 = fetch(v, G, i, j, k + 1);
    float c010 = fetch(v, G, i, j + 1, k),     c011 = fetch(v, G, i, j + 1, k + 1);
    float c100 = fetch(v, G, i + 1, j, k),     c101 = fetch(v, G, i + 1, j, k + 1);
    float c110 = fetch(v, G, i + 1, j + 1, k), c111 = fetch(v, G, i + 1, j + 1, k + 1);
    float c00 = mad(a.z, c001 - c000, c000), c01 = mad(a.z, c011 - c010, c010);
    float c10 = mad(a.z, c101 - c100, c100), c11 = mad(a.z, c111 - c110, c110);
    float c0 = mad(a.y, c01 - c00, c00), c1 = mad(a.y, c11 - c10, c10);
    return mad(a.x, c1 - c0, c0);
}

// inline: the interior cell's eight loads and the interpolation (the same operations in
// the same order as trilinear_edge's)
CI_HOT float trilinear(__global const float *v, grid_t G, float3 p) {
    float3 f = floor(p);
    float3 a = p - f;
    int i = (int)f.x, j = (int)f.y, k = (int)f.z;
    if (!(i >= 0 && j >= 0 && k >= 0 && i < G.nx - 1 && j < G.ny - 1 && k < G.nz - 1))
        return trilinear_edge(v, G, i, j, k, a);
    size_t b = ((size_t)i * G.ny + j) * G.nz + k;
    size_t sy = G.nz, sx = (size_t)G.ny * G.nz;
    float c000 = v[b],           c001 = v[b + 1];
    float c010 = v[b + sy],      c011 = v[b + sy + 1];
    float c100 = v[b + sx],      c101 = v[b + sx + 1];
    float c110 = v[b + sx + sy], c111 = v[b + sx + sy + 1];
    float c00 = mad(a.z, c001 - c000, c000), c01 = mad(a.z, c011 - c010, c010);
    float c10 = mad(a.z, c101 - c100, c100), c11 = mad(a.z, c111 - c110, c110);
    float c0 = mad(a.y, c01 - c00, c00), c1 = mad(a.y, c11 - c10, c10);
    return mad(a.x, c1 - c0, c0);
}

// ---- sun optical depth on the sun's lattice (backends/sun_lattice.py) ---------------
// lat: the padded table (nq + 3, wy + 3, wz + 3) flat; loff: window origin per padded
// plane; LD = (nq, wy, wz, 0); par: A (row-major 9), b (3), to_sun (3, index per BU),
// step_bu. Bilinear value of padded plane pq at lattice column (u, v) (u, v already +1).
inline float sun_plane(__global const float *lat, __global const float2 *loff, int4 LD,
                       int pq, float u, float v) {
    float2 o = loff[pq];
    u = clamp(u - o.x, 0.0f, (float)(LD.y + 1));
    v = clamp(v - o.y, 0.0f, (float)(LD.z + 1));
    int iu = (int)u, iv = (int)v;
    float au = u - iu, av = v - iv;
    size_t su = (size_t)(LD.z + 3);
    size_t b = ((size_t)pq * (LD.y + 3) + iu) * su + iv;
    float c0 = mad(av, lat[b + 1] - lat[b], lat[b]);
    float c1 = mad(av, lat[b + su + 1] - lat[b + su], lat[b + su]);
    return mad(au, c1 - c0, c0);
}

// D_sun at p (crop index space): D on the next sweep plane towards the sun plus the
// piece to it by Simpson (rho_p: the density at p); step_bu == 0 (a voxel-centred
// volume): linear between the two planes around p, i.e. trilinear. As SunLattice.sample.
inline float sun_depth_at(__global const float *lat, __global const float2 *loff, int4 LD,
                          __constant float *par, __global const float *density, grid_t G,
                          float3 p, float rho_p) {
    float c = par[0] * p.x + par[1] * p.y + par[2] * p.z + par[9];
    float u = par[3] * p.x + par[4] * p.y + par[5] * p.z + (par[10] + 1.0f);
    float v = par[6] * p.x + par[7] * p.y + par[8] * p.z + (par[11] + 1.0f);
    float sbu = par[15];
    if (sbu == 0.0f) {
        float cp = clamp(c + 2.0f, 0.0f, (float)(LD.x + 1));
        int q = (int)cp;
        float f = cp - q;
        float p0 = sun_plane(lat, loff, LD, q, u, v);
        return mad(f, sun_plane(lat, loff, LD, q + 1, u, v) - p0, p0);
    }
    float cq = ceil(c);
    int q = (int)clamp(cq + 2.0f, 0.0f, (float)(LD.x + 2));
    float D = sun_plane(lat, loff, LD, q, u, v);
    float t = fmax(cq - c, 0.0f) * sbu;
    if (t > 0.0f) {
        float3 ts = (float3)(par[12], par[13], par[14]);
        float rm = trilinear(density, G, p + ts * (0.5f * t));
        float r1 = trilinear(density, G, p + ts * t);
        D += t * (1.0f / 6.0f) * (rho_p + 4.0f * rm + r1);
    }
    return D;
}

// ---- empty-space skipping -------------------------------------------------------
// Macro cell c covers index positions [MB*c - 1, MB*c + MB - 1) per axis; macro[c] is 0
// only when every trilinear value inside it is 0. Returns the BU distance along the
// ray from p to the exit of the empty cell holding p, or -1 when that cell is not empty.
inline float empty_exit(__global const uchar *macro, grid_t G, float3 p, float3 inv_d) {
    float3 q = (p + 1.0f) * (1.0f / MB);
    int cx = (int)floor(q.x), cy = (int)floor(q.y), cz = (int)floor(q.z);
    if (cx >= 0 && cy >= 0 && cz >= 0 && cx < G.mx && cy < G.my && cz < G.mz
        && macro[((size_t)cx * G.my + cy) * G.mz + cz]) return -1.0f;
    float3 lo = (float3)(cx, cy, cz) * MB - 1.0f;
    float3 hi = lo + (float)MB;
    float3 t_lo = (lo - p) * inv_d, t_hi = (hi - p) * inv_d;
    float3 t_far = fmax(t_lo, t_hi);
    return fmax(fmin(fmin(t_far.x, t_far.y), t_far.z), 0.0f);
}

// Exit distance (BU) of the ray p + t d from the density support box (-1, n).
inline float box_exit(grid_t G, float3 p, float3 inv_d) {
    float3 lo = (float3)(-1.0f), hi = (float3)(G.nx, G.ny, G.nz);
    float3 t_lo = (lo - p) * inv_d, t_hi = (hi - p) * inv_d;
    float3 t_far = fmax(t_lo, t_hi);
    return fmax(fmin(fmin(t_far.x, t_far.y), t_far.z), 0.0f);
}

inline float3 safe_inv(float3 d) {
    const float big = 1e30f;
    return (float3)(fabs(d.x) > 1e-20f ? 1.0f / d.x : big,
                    fabs(d.y) > 1e-20f ? 1.0f / d.y : big,
                    fabs(d.z) > 1e-20f ? 1.0f / d.z : big);
}

// m v for a (3, 3) row-major matrix m
inline float3 mat3_mul(__constant float *m, float3 v) {
    return (float3)(m[0] * v.x + m[1] * v.y + m[2] * v.z,
                    m[3] * v.x + m[4] * v.y + m[5] * v.z,
                    m[6] * v.x + m[7] * v.y + m[8] * v.z);
}

// Ray r of the (R, 8) ray table: origin, direction (index space), t0, t1
inline void load_ray(__global const float *ray, int r, float3 *o, float3 *d, float *t0, float *t1) {
    __global const float *q = ray + (size_t)r * 8;
    *o = (float3)(q[0], q[1], q[2]);
    *d = (float3)(q[3], q[4], q[5]);
    *t0 = q[6];
    *t1 = q[7];
}

// ---- primary rays ---------------------------------------------------------------
// One work item per ray. Steps of `step` BU from t0, the last one partial; density
// constant over a step (its midpoint value) and the eq. 5 integrals exact over it:
//   single  += e^{-σ(Dv + Ds)} (1 - e^{-σρh}),  ambient += e^{-σDv} (1 - e^{-σρh}) / σ.
// t_c is the start of the first step with ρ > 0 (as the NumPy reference).
__kernel void march_primary(__global const float *density, __global const float *sun_lat,
                            __global const float2 *sun_off, int4 sun_dims, __constant float *sun_par,
                            __global const uchar *macro, grid_t G,
                            __global const float *ray,  // (R, 8): o.xyz, d.xyz, t0, t1
                            float step, __constant float *sigma,
                            int R, int r0,
                            __global float *t_c, __global float *depth,
                            __global float *single, __global float *ambient) {
    int r = r0 + get_global_id(0);
    if (r >= R) return;
    float3 o, d;
    float t0, t1;
    load_ray(ray, r, &o, &d, &t0, &t1);
    float sg[NS], am[NS], ev[NS];  // ev[s] = e^{-σ_s Dv}, updated by one factor a step
    for (int s = 0; s < NS; ++s) { sg[s] = 0.0f; am[s] = 0.0f; ev[s] = 1.0f; }
    float Dv = 0.0f, tc = t1;
    int first = 1;
    if (t1 > t0) {
        int n = (int)ceil((t1 - t0) / step);
        float3 inv_d = safe_inv(d);
        int i = 0;
        while (i < n) {
            float t = t0 + i * step;
            float h = fmin(step, t1 - t);
            if (h <= 0.0f) break;
            float tm = t + 0.5f * h;
            float3 x = o + d * tm;
            float e = empty_exit(macro, G, x, inv_d);
            if (e >= 0.0f) {  // skip to the first step whose midpoint may lie past the cell
                i = max(i + 1, (int)floor((tm + e - t0) / step));
                continue;
            }
            float rho = trilinear(density, G, x);
            if (rho > 0.0f) {
                if (first) { tc = t; first = 0; }
                float ds = sun_depth_at(sun_lat, sun_off, sun_dims, sun_par, density, G, x, rho);
                float rh = rho * h;
#if REG_SIGMA
                // regular grid σ_s = σ_0 + s Δ: e^{-σ_s D} = e^{-σ_0 D} (e^{-Δ D})^s, so two
                // exps per look-up instead of NS
                float dsg = sigma[NS > 1 ? 1 : 0] - sigma[0];
                float es = exp(-sigma[0] * ds), rs = exp(-dsg * ds);
                float ea = exp(-sigma[0] * rh), ra = exp(-dsg * rh);
#endif
                for (int s = 0; s < NS; ++s) {
                    float sig = sigma[s];
#if REG_SIGMA
                    float tsun = es; es *= rs;
                    float x = sig * rh;
                    // 1 - e^{-x}: series where the difference would cancel in float
                    float ab = x < 0.01f ? x * (1.0f - 0.5f * x * (1.0f - x * (1.0f / 3.0f))) : 1.0f - ea;
                    ea *= ra;
#else
                    float tsun = exp(-sig * ds);
                    float ab = -expm1(-sig * rh);
#endif
                    am[s] += sig > 0.0f ? ev[s] * ab / sig : rh;
                    sg[s] += ev[s] * tsun * ab;
                    ev[s] *= 1.0f - ab;
                }
                Dv += rh;
            }
            ++i;
        }
    }
    t_c[r] = tc;
    depth[r] = Dv;
    for (int s = 0; s < NS; ++s) { single[(size_t)s * R + r] = sg[s]; ambient[(size_t)s * R + r] = am[s]; }
}

// ---- counter-based RNG: Philox4x32-10 -------------------------------------------
// rounds from..9 of Philox4x32-10 from the state (x, y, z, w) and the round-0 key k;
// scalar lanes and one 64-bit product per multiplier (lo and hi words at once): the
// same bits as a uint4 form, without the vector lane inserts that compiled to
inline uint4 philox_from(int from, uint x, uint y, uint z, uint w, uint2 k) {
    uint k0 = k.x + (uint)from * 0x9E3779B9u, k1 = k.y + (uint)from * 0xBB67AE85u;
    for (int i = from; i < 10; ++i) {
        const ulong p0 = (ulong)0xD2511F53u * (ulong)x, p1 = (ulong)0xCD9E8D57u * (ulong)z;
        const uint nx = (uint)(p1 >> 32) ^ y ^ k0, nz = (uint)(p0 >> 32) ^ w ^ k1;
        y = (uint)p1;
        w = (uint)p0;
        x = nx;
        z = nz;
        k0 += 0x9E3779B9u;
        k1 += 0xBB67AE85u;
    }
    return (uint4)(x, y, z, w);
}

inline uint4 philox(uint4 c, uint2 k) { return philox_from(0, c.x, c.y, c.z, c.w, k); }

// philox((ray, path, k, tag), key) with round 0's products of ray (pr) and of k (pk)
// given: the walk's counters keep ray for a ray and k for an order (the same bits)
inline uint4 philox_rk(ulong pr, ulong pk, uint path, uint tag, uint2 key) {
    return philox_from(1, (uint)(pk >> 32) ^ path ^ key.x, (uint)pk, (uint)(pr >> 32) ^ tag ^ key.y, (uint)pr, key);
}

// uniform in (0, 1]
inline float u01(uint x) { return ((x >> 8) + 1) * (1.0f / 16777216.0f); }

// -log(u01(x)), an Exp(1) distance: Cephes' logf inline (within 1e-7 relative;
// pocl's log is an out-of-line call, three per vertex)
inline float neg_log_u01(uint x) {
    const float v = u01(x);
    int e = (as_int(v) >> 23) - 126;                      // v = m 2^e, m in [0.5, 1)
    float m = as_float((as_int(v) & 0x007FFFFF) | 0x3F000000);
    const int lo = m < 0.70710678f;
    e -= lo;
    m = lo ? m + m - 1.0f : m - 1.0f;
    const float z = m * m;
    float y = 7.0376836292e-2f;
    y = y * m - 1.1514610310e-1f;
    y = y * m + 1.1676998740e-1f;
    y = y * m - 1.2420140846e-1f;
    y = y * m + 1.4249322787e-1f;
    y = y * m - 1.6668057665e-1f;
    y = y * m + 2.0000714765e-1f;
    y = y * m - 2.4999993993e-1f;
    y = y * m + 3.3333331174e-1f;
    y = y * m * z;
    const float fe = (float)e;
    y += -2.12194440e-4f * fe;
    y += -0.5f * z;
    return -((m + y) + 0.693359375f * fe);
}

// ---- stratified random numbers of the walk (components.py, strat_table) -------------
// A ray's path p = j·C + c (C = G·M joint components, c = p mod C, j < n_c, n_c =
// ⌊N/C⌋ + [c < N mod C]: the paths that share component c) takes, in every dimension
// (order k, stream, lane), the 32-bit number  s + c·α + j·B  (mod 2^32): s a random
// shift per ray and dimension (Philox at path index STRAT_PATH, drawn once per ray),
// α an odd multiplier per dimension (a rank-1 lattice over the components) and B a
// rank-1 lattice step over the n_c paths of a component (at n_c = 2 they lie 1/2 apart
// in every dimension), both from the host's table stab (KMAX+1, 3 streams, [α, B for
// ⌊N/C⌋ paths, B for ⌊N/C⌋+1], 4 lanes). Every path's numbers are still independent
// uniforms (s is), so the estimator is unchanged in expectation, with less variance.
// STRAT 0 (the default, config.stratify): Philox at (ray, path, order, stream) instead,
// independent numbers per path.
#define STRAT_PATH 0xFFFFFFFFu
#define STREAM_A 0
#define STREAM_B 1
#define STREAM_C 2
__constant uint STREAM_TAG[3] = {0xD1EC7u, 0x5A11u, 0xC2C2u};
inline uint4 strat_rnd(const uint4 *shift, __constant uint *stab, int k, int st, uint cpos, uint j, int extra) {
    __constant uint *t = stab + (size_t)(k * 3 + st) * 12;
    const uint4 a = (uint4)(t[0], t[1], t[2], t[3]);
    __constant uint *b = t + 4 + 4 * extra;
    return shift[k * 3 + st] + cpos * a + j * (uint4)(b[0], b[1], b[2], b[3]);
}

inline float hg(float c, float g) {
    float den = 1.0f + g * g - 2.0f * g * c;
    den = fmax(den, 1e-12f);
    return (1.0f - g * g) * INV_4PI / (den * sqrt(den));
}

inline float hg_sample_cos(float g, float xi) {
    if (fabs(g) < 1e-3f) return 1.0f - 2.0f * xi;
    float s = (1.0f - g * g) / (1.0f - g + 2.0f * g * xi);
    return clamp((1.0f + g * g - s * s) / (2.0f * g), -1.0f, 1.0f);
}

// (cos 2πx, sin 2πx) for x in [0, 1]: the quadrant, then Cephes' sinf/cosf polynomials on
// [-π/4, π/4] (within ~2e-7; inline: pocl's sin and cos each reduce the argument out of line)
inline float2 cossin_2pi(float x) {
    const float q = floor(4.0f * x + 0.5f);
    const float r = (x - 0.25f * q) * TWO_PI;
    const float r2 = r * r;
    const float sn = ((-1.9515295891e-4f * r2 + 8.3321608736e-3f) * r2 - 1.6666654611e-1f) * r2 * r + r;
    const float cs = ((2.443315711809948e-5f * r2 - 1.388731625493765e-3f) * r2 + 4.166664568298827e-2f) * r2 * r2
                     - 0.5f * r2 + 1.0f;
    const int iq = (int)q & 3;
    return (float2)(iq == 0 ? cs : iq == 1 ? -sn : iq == 2 ? -cs : sn,
                    iq == 0 ? sn : iq == 1 ? cs : iq == 2 ? -sn : -cs);
}

// The frame (u, v) about the unit vector w that rotate_dir turns in.
inline void dir_frame(float3 w, float3 *u, float3 *v) {
    float3 a = fabs(w.x) > 0.9f ? (float3)(0.0f, 1.0f, 0.0f) : (float3)(1.0f, 0.0f, 0.0f);
    *u = normalize(cross(a, w));
    *v = cross(w, *u);
}

// Unit vector at angle acos(c) from w, azimuth 2π·xi in w's frame (u, v).
inline float3 rotate_in_frame(float3 w, float3 u, float3 v, float c, float xi) {
    float s = sqrt(fmax(0.0f, 1.0f - c * c));
    float2 cp = cossin_2pi(xi);
    return normalize(u * (s * cp.x) + v * (s * cp.y) + w * c);
}

inline float3 rotate_dir(float3 w, float c, float xi) {
    float3 u, v;
    dir_frame(w, &u, &v);
    return rotate_in_frame(w, u, v, c, xi);
}

// March p + t d (index space, BU) over [0, tmax]: steps of `step` from 0, the last one
// partial, density constant over a step (its midpoint value), as march_primary; empty
// macro cells are skipped. find 1: the distance where the optical depth per unit sigma
// reaches u, or -1 when the ray leaves [0, tmax] first; find 0: the optical depth over
// [0, tmax] (the same lattice and sums, so a u below it is always reached there).
inline float march(__global const float *density, __global const uchar *macro, grid_t G,
                   float3 p, float3 d, float3 inv_d, float tmax, float step, int find, float u) {
    if (tmax <= 0.0f) return find ? -1.0f : 0.0f;
    int n = (int)ceil(tmax / step);
    float D = 0.0f;
    int i = 0;
    while (i < n) {
        float t = i * step;
        float h = fmin(step, tmax - t);
        if (h <= 0.0f) break;
        float tm = t + 0.5f * h;
        float3 x = p + d * tm;
        float e = empty_exit(macro, G, x, inv_d);
        if (e >= 0.0f) {
            i = max(i + 1, (int)floor((tm + e) / step));
            continue;
        }
        float rho = trilinear(density, G, x);
        if (find) {
            float du = rho * h;
            if (du >= u - D && rho > 0.0f) return t + (u - D) / rho;
            D += du;
        } else {
            D += rho * h;
        }
        ++i;
    }
    return find ? -1.0f : D;
}

inline float march_to_depth(__global const float *density, __global const uchar *macro,
                            grid_t G, float3 p, float3 d, float3 inv_d, float tmax, float step, float u) {
    return march(density, macro, G, p, d, inv_d, tmax, step, 1, u);
}

inline float march_depth(__global const float *density, __global const uchar *macro,
                         grid_t G, float3 p, float3 d, float tmax, float step) {
    return march(density, macro, G, p, d, safe_inv(d), tmax, step, 0, 0.0f);
}

// e^x for x <= 0 (NaN: NaN), inline and branch-free: Cephes' expf (2^n times a degree-7
// polynomial on |r| <= ln2/2, within 2 ulp of e^x); 0 below -87.3 (no denormals). The
// σ-node weights take NS of these per sample, as one vectorised loop (pocl's exp is an
// out-of-line call per element)
inline float exp_nonpos(float x) {
    const float xc = fmax(x, -87.3f);
    const float n = floor(xc * 1.44269504088896341f + 0.5f);
    float r = xc - n * 0.693359375f;
    r = r + n * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * (r * r) + r + 1.0f;
    const float e = p * as_float(((int)n + 127) << 23);
    return x < -87.3f ? 0.0f : e;
}

// ---- multiple scattering --------------------------------------------------------
// Estimator of numpy_walk.py (path-level one-sample MIS): each path takes a σ node m
// (of the M nodes with σ > 0) and a g node j ONCE, as the joint component
// (comp_base[ray] + path) mod G·M (stratified, uniform marginal; comp_base from the
// host's components.component_bases: one random offset per filter window), then
// samples every u_i ~ Exp(σ_m) (u_1 truncated to the view segment's optical depth
// Dv: the first vertex is forced into the cloud, q_m = 1 - e^{-σ_m Dv}) and every
// direction from HG(g_j). At vertex k, with U = Σ u_i, the weights are
//   σ-node s: σ_s^k e^{-σ_s U} / ((1/M) Σ_m σ_m^k e^{-σ_m U} / q_m) · e^{-σ_s D_sun(x_k)}
//   g-node n: Π_{i<k} p(cos_i, g_n) / ((1/G) Σ_j Π_{i<k} p(cos_i, g_j)) · p(cos_sun, g_n)
// and the order-k contribution is their outer product. With SUN_MIS, the direction
// leaving x_{k-1} is also drawn from HG(g_j) about the sun (strategy B, ending at its
// own x_k); both strategies are weighted by the balance heuristic: the g-node n
// factor becomes Π_{i<k-1} p_i(g_n) p(cos_turn, g_n) p(cos_sun, g_n) / ((1/G) Σ_j
// Π_{i<k-1} p_i(g_j) [p(cos_turn, g_j) + p(cos_sun, g_j)]), as numpy_walk.py.
// Each path's sum is weighted N/(C·n_c) (n_c: the ray's paths of its component), so
// every component's mean counts 1/C whatever N mod C; its random numbers are the
// stratified ones above (strat_rnd). One work item per ray, looping over its paths
// (no atomics; the random shifts' Philox counter is (ray, STRAT_PATH, order, stream),
// so results do not depend on the launch layout). Per ray a
// scratch of the sums for every order 2..KMAX (KMAX-1, NG, NS); at the end
// out (NK+NB, NG, NS) gets the held orders and the tail Σ_{k>NM} β_b^k F_k, still
// summed over paths (the host divides by n_paths).
// σ-node weights of a vertex of order k at optical depth U (per unit σ) whose sun
// depth is ds: sv[s] = σ_s^k e^{-σ_s (U + ds)} / ((1/M) Σ_m σ_m^k e^{-σ_m U} / q_m),
// as a_s q_s e^{-σ_s ds} M / Σ_m a_m with a_s = e^{k log σ_s - σ_s U - log q_s - max}
// (a_s q_s e^{-σ_s ds} = e^{k log σ_s - σ_s (U + ds) - max})
// (logs: σ^k under/overflows float at high k; q: the ray's q_s); 0 at σ = 0. Every
// loop over the nodes vectorises: the exps are exp_nonpos (FAST_EXP 0: the builtin
// exp, for the tests), the max and the sum go by 8 lanes (sigma_weights was a fifth of
// the walk with NS scalar exps and in-order sums).
#if FAST_EXP
#define EXPN(x) exp_nonpos(x)
#else
#define EXPN(x) exp(x)
#endif
inline void sigma_weights(__constant float *sigma, const float *lsig, const float *lq, const float *q,
                          int M, int k, float U, float ds, float *sv) {
    float a[NS], m8[8], s8[8];
    for (int s = 0; s < NS; ++s) a[s] = sigma[s] > 0.0f ? k * lsig[s] - sigma[s] * U - lq[s] : -INFINITY;
    for (int i = 0; i < 8; ++i) m8[i] = -INFINITY;
    for (int s = 0; s < NS; ++s) m8[s & 7] = fmax(m8[s & 7], a[s]);
    const float lmax = fmax(fmax(fmax(m8[0], m8[4]), fmax(m8[2], m8[6])), fmax(fmax(m8[1], m8[5]), fmax(m8[3], m8[7])));
    for (int s = 0; s < NS; ++s) a[s] = sigma[s] > 0.0f ? EXPN(a[s] - lmax) : 0.0f;
    for (int i = 0; i < 8; ++i) s8[i] = 0.0f;
    for (int s = 0; s < NS; ++s) s8[s & 7] += a[s];
    const float mean = ((s8[0] + s8[4]) + (s8[2] + s8[6])) + ((s8[1] + s8[5]) + (s8[3] + s8[7]));
    const float c = (float)M / mean;
    // a_s q_s e^{-σ_s ds} as one exp (≤ 0: log q_s ≤ 0)
    for (int s = 0; s < NS; ++s)
        sv[s] = sigma[s] > 0.0f ? EXPN(k * lsig[s] - sigma[s] * (U + ds) - lmax) * c : 0.0f;
}

// A direction drawn from HG(g) about the sun (ts, world; *v) and a distance u ~ Exp(sig)
// in optical depth per unit sigma (*u), from the random numbers rnd.xyz, marched from p
// along *d (the index-space image of *v): the BU distance to the vertex, or -1 when the
// ray leaves the box first. Strategies B and C.
inline float sun_lobe_segment(__global const float *density, __global const uchar *macro, grid_t G,
                              __constant float *w2i, float3 ts, float3 tsu, float3 tsv, float step,
                              float3 p, float g, float sig, uint4 rnd, float3 *v, float3 *d, float *u) {
    *v = rotate_in_frame(ts, tsu, tsv, hg_sample_cos(g, u01(rnd.x)), u01(rnd.y));
    *u = neg_log_u01(rnd.z) / sig;
    *d = mat3_mul(w2i, *v);
    const float3 inv_d = safe_inv(*d);
    return march_to_depth(density, macro, G, p, *d, inv_d, box_exit(G, p, inv_d), step, *u);
}

// F[a + j NS + s] += gv[j] * id * sv[s]: one sample's outer(g weights, σ weights),
// g weights scaled by id (the balance heuristic's 1/mean density)
inline void tally(__global float *F, int a, const float *gv, float id, const float *sv, int chunk_stride) {
    for (int j = 0; j < NG; ++j)
        for (int s = 0; s < NS; ++s) AT(F, a + j * NS + s) += gv[j] * id * sv[s];
}

// D_sun at a walk vertex x (inside random_walk)
#define SUN_D(x) sun_depth_at(sun_lat, sun_off, sun_dims, sun_par, density, G, (x), trilinear(density, G, (x)))
#define NO (KMAX - 1)
#define WANTED(k) ((k) >= 2 && (slot[k] >= 0 || (k) > TAIL_AFTER))
__kernel void random_walk(__global const float *density, __global const float *sun_lat,
                          __global const float2 *sun_off, int4 sun_dims, __constant float *sun_par,
                          __global const uchar *macro, grid_t G,
                          __global const float *ray,     // (R, 8): o, d (index), t0, t1
                          __constant float *w2i,         // (9,) world -> index, row-major
                          __constant float *i2w,         // (9,) index -> world, row-major
                          float4 to_sun,                 // world unit vector (xyz)
                          float step, float view_step,  // BU; view_step: the first segment's
                          __constant float *sigma, __constant float *gnode,
                          __constant float *beta,        // (max(NB,1), KMAX+1) beta_b^k of the tail nodes
                          __constant int *slot,          // (KMAX+1,) order -> slot or -1
                          __global const int *comp_base, // (R,) first component of the ray's paths
                          __constant uint *stab,         // (KMAX+1, 3, 3, 4) stratification table
                          int n_paths, uint2 key, int R, int r0,
                          __global float *scratch,       // (chunk, NO, NG, NS)
                          __global float *acc,           // (chunk, NK+NB, NG, NS)
                          int chunk_stride) {            // rays per launch (INTERLEAVE stride)
    int r = r0 + get_global_id(0);
    if (r >= R) return;
    const int NGS = NG * NS;
#if INTERLEAVE
    __global float *F = scratch + (r - r0);
    __global float *out = acc + (r - r0);
#else
    __global float *F = scratch + (size_t)(r - r0) * NO * NGS;
    __global float *out = acc + (size_t)(r - r0) * (NK + NB) * NGS;
#endif
    for (int i = 0; i < NO * NGS; ++i) AT(F, i) = 0.0f;

    float3 o, d0;
    float t0, t1;
    load_ray(ray, r, &o, &d0, &t0, &t1);
    float3 w0 = normalize(mat3_mul(i2w, d0));
    float3 ts = to_sun.xyz;
    float3 tsu, tsv;  // the sun direction's frame (strategies B and C turn about it)
    dir_frame(ts, &tsu, &tsv);

    int M = 0;
    float lsig[NS], lq[NS], qv[NS];
    float3 p0 = o + d0 * t0;
    float Dv = march_depth(density, macro, G, p0, d0, t1 - t0, view_step);
    for (int s = 0; s < NS; ++s) {
        lsig[s] = sigma[s] > 0.0f ? log(sigma[s]) : -INFINITY;
        qv[s] = sigma[s] > 0.0f ? -expm1(-sigma[s] * Dv) : 0.0f;        // q_s
        lq[s] = sigma[s] > 0.0f ? log(qv[s]) : 0.0f;                   // log q_s
        if (sigma[s] > 0.0f) ++M;
    }
    if (M > 0 && t1 > t0 && Dv > 0.0f) {
#if STRAT
        uint4 shift[(KMAX + 1) * 3];  // the ray's random shift per (order, stream)
        for (int k = 1; k <= KMAX; ++k)
            for (int st = 0; st < 3; ++st)
                shift[k * 3 + st] = philox((uint4)(r, STRAT_PATH, (uint)k, STREAM_TAG[st]), key);
#define RND(st) strat_rnd(shift, stab, k, st, cpos, jrep, extra)
#else
#define RND(st) philox_rk(pr1, pk1, (uint)path, STREAM_TAG[st], key)
#endif
#if !STRAT
        const ulong pr1 = (ulong)0xD2511F53u * (ulong)(uint)r;  // philox_rk's round 0
#endif
        float wg[NG], gv[NG], sv[NS];
        // hg(dw·sun, g_j) of the current walk direction dw, and of the one before it
        // (dwp): each is evaluated once per direction and reused by A, B and C
        float hsn[NG], hsp[NG], hv[NG];
#if SUN_MIS
        float hbt[NG], hbs[NG];  // B's turn at x_{k-1} and its sun connection (C reuses them)
        float wgp[NG];  // Π p(cos_i, g_j) BEFORE the last turn, in wg's normalisation
#endif
#if SUN_MIS >= 2
        float wgpp[NG]; // ... and before the one before
#endif
        for (int path = 0; path < n_paths; ++path) {
            // joint (g, σ) component, stratified over the ray's paths (base: host)
            int comp = (int)(((uint)comp_base[r] + (uint)path) % (uint)(NG * M));
            int m = comp / NG, jl = comp % NG;
            float sig_m = 0.0f;
            float q_m = 0.0f;  // the ray's q at σ_m
            for (int s = 0, c = 0; s < NS; ++s) if (sigma[s] > 0.0f) { if (c == m) { sig_m = sigma[s]; q_m = qv[s]; } ++c; }
            float g_l = gnode[jl];
            // the path's place among those of its component (strat_rnd) and its weight
            // N/(C·n_c): each component's mean counts 1/C whatever its n_c (N ≥ C)
            const uint NC = (uint)(NG * M), cpos = (uint)path % NC, jrep = (uint)path / NC;
            const int extra = cpos < (uint)n_paths % NC;
            const uint ncnt = (uint)n_paths / NC + (uint)extra;
            const float pw = n_paths >= (int)NC ? (float)n_paths / (float)(NC * ncnt) : 1.0f;
            for (int j = 0; j < NG; ++j) wg[j] = 1.0f;   // Π p(cos_i, g_j), renormalised
            {
                const float cs0 = dot(w0, ts);
                for (int j = 0; j < NG; ++j) { hsn[j] = hg(cs0, gnode[j]); hsp[j] = hsn[j]; }
            }
#if SUN_MIS
            for (int j = 0; j < NG; ++j) wgp[j] = 1.0f;
            float3 dwp = w0;  // direction arriving at the current vertex x_{k-1}
#endif
#if SUN_MIS >= 2
            for (int j = 0; j < NG; ++j) wgpp[j] = 1.0f;
#endif
            float3 p = p0, di = d0, dw = w0, inv_di = safe_inv(d0);
            float tmax = t1 - t0, U = 0.0f;
            for (int k = 1; k <= KMAX; ++k) {
#if !STRAT
                const ulong pk1 = (ulong)0xCD9E8D57u * (ulong)(uint)k;  // philox_rk's round 0
#endif
                uint4 rnd = RND(STREAM_A);
                const int wanted = WANTED(k);
                // strategy A's segment first: its vertex x_k and sun depth do not depend
                // on B or C, and their memory look-ups then overlap B's and C's work (the
                // same operations; the tallies keep their order)
                float u;
                if (k == 1) {  // Exp(σ_m) truncated to [0, Dv]
                    u = fmin(-log1p(-(1.0f - u01(rnd.x)) * q_m) / sig_m, Dv * (1.0f - 1e-6f));
                } else {
                    u = neg_log_u01(rnd.x) / sig_m;
                }
                const float t = march_to_depth(density, macro, G, p, di, inv_di, tmax, k == 1 ? view_step : step, u);
                const float3 pa = p + di * t;
                const float ds_a = t >= 0.0f && wanted ? SUN_D(pa) : 0.0f;
#if SUN_MIS >= 2
                // strategy C of order k+1 continues B's branch of order k
                const int c_next = k >= 2 && k < KMAX && WANTED(k + 1);
#endif
#if SUN_MIS
#if SUN_MIS >= 2
                if (wanted || c_next) {
#else
                if (wanted) {
#endif
                    // strategy B: the direction leaving x_{k-1} drawn from the path's HG
                    // lobe about the sun instead of the walk's own turn (a dead-end
                    // branch); balance heuristic with strategy A below
                    float3 wb, db;
                    float ub;
                    float tb = sun_lobe_segment(density, macro, G, w2i, ts, tsu, tsv, step, p, g_l, sig_m,
                                                RND(STREAM_B), &wb, &db, &ub);
                    if (tb >= 0.0f) {
                        const float ct = dot(dwp, wb), cs = dot(wb, ts);
                        for (int j = 0; j < NG; ++j) { hbt[j] = hg(ct, gnode[j]); hbs[j] = hg(cs, gnode[j]); }
                    }
                    if (tb >= 0.0f && wanted) {  // B's own sample of order k
                        float3 xb = p + db * tb;
                        sigma_weights(sigma, lsig, lq, qv, M, k, U + ub, SUN_D(xb), sv);
                        float den = 0.0f;
                        for (int j = 0; j < NG; ++j) {
                            float pa = wgp[j] * hbt[j];
                            float hs = hbs[j];
                            den += pa + wgp[j] * hs;
#if SUN_MIS >= 2
                            if (k >= 3) den += wgpp[j] * hsp[j] * hs;  // C's density
#endif
                            gv[j] = pa * hs;
                        }
                        tally(F, (k - 2) * NGS, gv, (NG * pw) / den, sv, chunk_stride);
                    }
#if SUN_MIS >= 2
                    if (tb >= 0.0f && c_next) {
                        // strategy C, order k+1: a second direction about the sun from
                        // B's vertex y1 (x_{k-1} → y1 → y2 → sun)
                        float3 y1 = p + db * tb;
                        float3 v2, d2;
                        float u2;
                        float t2 = sun_lobe_segment(density, macro, G, w2i, ts, tsu, tsv, step, y1, g_l, sig_m,
                                                    RND(STREAM_C), &v2, &d2, &u2);
                        if (t2 >= 0.0f) {
                            float3 y2 = y1 + d2 * t2;
                            sigma_weights(sigma, lsig, lq, qv, M, k + 1, U + ub + u2, SUN_D(y2), sv);
                            const float c12 = dot(wb, v2), cs2 = dot(v2, ts);
                            float h12[NG];
                            for (int j = 0; j < NG; ++j) { h12[j] = hg(c12, gnode[j]); hv[j] = hg(cs2, gnode[j]); }
                            float den = 0.0f;
                            for (int j = 0; j < NG; ++j) {
                                // hbt: the turn at x_{k-1} (w_prev·v1), hbs: v1 about the sun
                                float h1 = hbt[j], hs2 = hv[j];
                                den += wgp[j] * (h1 * h12[j] + h1 * hs2 + hbs[j] * hs2);
                                gv[j] = wgp[j] * h1 * h12[j] * hs2;
                            }
                            tally(F, (k - 1) * NGS, gv, (NG * pw) / den, sv, chunk_stride);
                        }
                    }
#endif
                }
#endif
                if (t < 0.0f) break;  // escaped
                p = pa;
                U += u;
                if (wanted) {
                    // strategy A: sun connection at the walk's own vertex x_k
                    sigma_weights(sigma, lsig, lq, qv, M, k, U, ds_a, sv);
                    float den = 0.0f;
                    for (int j = 0; j < NG; ++j) {
                        float hs = hsn[j];  // hg(dw·sun)
                        den += wg[j];
#if SUN_MIS
                        den += wgp[j] * hs;
#endif
#if SUN_MIS >= 2
                        if (k >= 3) den += wgpp[j] * hsp[j] * hs;  // hsp: hg(dwp·sun)
#endif
                        gv[j] = wg[j] * hs;
                    }
                    tally(F, (k - 2) * NGS, gv, (NG * pw) / den, sv, chunk_stride);
                }
                if (k == KMAX) break;
                float c = hg_sample_cos(g_l, u01(rnd.y));
                float3 nw = rotate_dir(dw, c, u01(rnd.z));
                float mx = 0.0f;
#if SUN_MIS >= 2
                for (int j = 0; j < NG; ++j) wgpp[j] = wgp[j];
#endif
#if SUN_MIS
                for (int j = 0; j < NG; ++j) wgp[j] = wg[j];
                dwp = dw;
#endif
                for (int j = 0; j < NG; ++j) hv[j] = hg(c, gnode[j]);
                for (int j = 0; j < NG; ++j) { wg[j] *= hv[j]; mx = fmax(mx, wg[j]); }
                float im = 1.0f / mx;
                for (int j = 0; j < NG; ++j) wg[j] *= im;
#if SUN_MIS
                for (int j = 0; j < NG; ++j) wgp[j] *= im;
#endif
#if SUN_MIS >= 2
                for (int j = 0; j < NG; ++j) wgpp[j] *= im;
#endif
                dw = nw;
                {
                    const float csn = dot(nw, ts);
                    for (int j = 0; j < NG; ++j) { hsp[j] = hsn[j]; hsn[j] = hg(csn, gnode[j]); }
                }
                di = mat3_mul(w2i, nw);
                inv_di = safe_inv(di);
                tmax = box_exit(G, p, inv_di);
            }
        }
    }
    // held orders, then the tail at each albedo node
    for (int i = 0; i < (NK + NB) * NGS; ++i) AT(out, i) = 0.0f;
    for (int k = 2; k <= KMAX; ++k) {
        const int a = (k - 2) * NGS;
        if (slot[k] >= 0) {
            const int b = slot[k] * NGS;
            for (int i = 0; i < NGS; ++i) AT(out, b + i) = AT(F, a + i);
        }
        if (NB > 0 && k > NM) {
            for (int bb = 0; bb < NB; ++bb) {
                float bk = beta[bb * (KMAX + 1) + k];
                const int b = (NK + bb) * NGS;
                for (int i = 0; i < NGS; ++i) AT(out, b + i) += bk * AT(F, a + i);
            }
        }
    }
}
