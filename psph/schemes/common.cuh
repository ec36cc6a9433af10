// Pair functions shared by the schemes (CUDA), the mirror of psph/schemes/common.py:
// same names, same arguments (less the compile-time ones), same order of operations.
//
// Kernel evaluation in the stable form of psph.kernels:
//     W(q)      = sigma (1 - q)^n Q(q) / H^d
//     dW/dr / r = sigma (1 - q)^(n-1) G(q) / H^(d+2)     (grad_a W_ab = that * r_ab)
// The loops multiply by sigma / H^d (or / H^(d+2)) once per pair, as the numba loops do.
//
// This file is not compiled alone: psph.backends.gpu.build_sources() puts a prefix
// before it that defines, as compile-time constants,
//     real            double (default) or float: the sorted-copy and sum type
//     preal           the pair arithmetic type: real, or float with real = double
//                     (dtype = mixed, MIXED 1): differences of particle values (r_ab,
//                     v_ab, p_a - p_b, e_a - e_b) are formed in double and rounded, the
//                     kernels and pair terms are float, the sums over pairs double
//     DIM             1, 2 or 3
//     KERNEL_N        exponent n of (1 - q)
//     KERNEL_NQ, KERNEL_QC   number and list {c0, c1, ...} of Q's coefficients
//     KERNEL_NG, KERNEL_GC   the same for G         (both from Kernel.packed())
//     KERNEL_NGA, KERNEL_GCA G of the AV/AC terms (gc_av of the CPU backend)
//     OWN_AV          1: gc_av differs from G (av_kernel = base with an O4/O6 kernel)
//     DF_MOMENT       1: DF normalised by the moment sum (df_norm = moment)
//     USE_AV, USE_AC  artificial viscosity / conductivity on (1) or off (0)
//     SHIFT_X         1: sorted positions are stored as x - xmin (float32 mode)
//     NROWS           number of key ranges (rows of cells) per cell: (2 NSUB + 1)^(d-1)
//     BLOCK           threads per block of every launch
//     NB_COMPACT, NB_CAP   neighbour walk with per-lane lists (1) or direct (0); list size
//     ADAPTIVE        1: per-particle support radii H_a (h_mode = adaptive)
//     HIGH_ORDER      1: the kernel is O4/O6 (its base kernel CkO2 differs from it)
//     KERNEL_NQB, KERNEL_QCB, KERNEL_NGB, KERNEL_GCB   Q and G of the base kernel CkO2
//                     (defined when ADAPTIVE or AV_SWITCH)
//     AV_SWITCH       1: per-particle AV switch (av_switch = balsara): the density pass
//                     also forms div v and |curl v| with the base kernel's gradient, the
//                     rhs multiplies Pi_ab by (s_a + s_b) / 2 (s: the sorted av_s)
// and it inlines this file where a .cu file says #include "common.cuh".
//
// Neighbours: the particles are sorted by cell key (psph/backends/grid.cu). Thread t
// works on sorted particle t; ``order[t]`` is its index in the ParticleSet, ``scell[t]``
// its occupied-cell number and ``ranges[scell[t] * NROWS + k]`` = (lo, hi) the k-th key
// range of sorted neighbour candidates, in the same order as the numba backend's lo, hi.
#pragma once

#define R(x) ((real)(x))
#define PR(x) ((preal)(x))  // a constant of the pair arithmetic
#define FROZEN 1  // psph.particles.FROZEN

typedef long long i64;

// One sorted particle in three 4-wide records (unused slots are 0):
//   P = (x, y, z, m)   V = (vx, vy, vz, e)   T = (rho, p, c, p / rho^2)
struct __align__(4 * sizeof(real)) Vec4 {
    real x, y, z, w;
};


__device__ __forceinline__ double psqrt(double a) { return sqrt(a); }
__device__ __forceinline__ float psqrt(float a) { return sqrtf(a); }
__device__ __forceinline__ double pabs(double a) { return fabs(a); }
__device__ __forceinline__ float pabs(float a) { return fabsf(a); }
__device__ __forceinline__ double pmin(double a, double b) { return fmin(a, b); }
__device__ __forceinline__ float pmin(float a, float b) { return fminf(a, b); }

template <int NC, int NPOW>
__device__ __forceinline__ preal wendland_poly(preal q, const preal (&c)[NC])
{
    // (1 - q)^NPOW P(q), P's coefficients c lowest power first (Horner, then the power
    // by repeated multiplication: the numba loops' order)
    preal poly = c[NC - 1];
#pragma unroll
    for (int k = NC - 2; k >= 0; --k)
        poly = poly * q + c[k];
    const preal t = PR(1.0) - q;
    preal tn = PR(1.0);
#pragma unroll
    for (int k = 0; k < NPOW; ++k)
        tn *= t;
    return tn * poly;
}

__device__ __forceinline__ preal kernel_w(preal q)
{
    // sigma^-1 H^d W: (1 - q)^n Q(q)
    const preal qc[KERNEL_NQ] = KERNEL_QC;
    return wendland_poly<KERNEL_NQ, KERNEL_N>(q, qc);
}

__device__ __forceinline__ preal kernel_f(preal q)
{
    // sigma^-1 H^(d+2) dW/dr / r: (1 - q)^(n-1) G(q)
    const preal gc[KERNEL_NG] = KERNEL_GC;
    return wendland_poly<KERNEL_NG, KERNEL_N - 1>(q, gc);
}

#ifdef KERNEL_NQB  // adaptive: the base kernel CkO2 (same n and sigma)
__device__ __forceinline__ preal kernel_w_base(preal q)
{
    const preal qc[KERNEL_NQB] = KERNEL_QCB;
    return wendland_poly<KERNEL_NQB, KERNEL_N>(q, qc);
}

__device__ __forceinline__ preal kernel_f_base(preal q)
{
    const preal gc[KERNEL_NGB] = KERNEL_GCB;
    return wendland_poly<KERNEL_NGB, KERNEL_N - 1>(q, gc);
}
#endif

#ifdef KERNEL_NGA  // rhs modules only
__device__ __forceinline__ preal kernel_f_av(preal q)
{
    // kernel_f with gc_av, the gradient the AV and AC terms use: the kernel's own
    // (av_kernel = same) or that of its positive base kernel CkO2 (av_kernel = base;
    // same n and sigma)
    const preal gc[KERNEL_NGA] = KERNEL_GCA;
    return wendland_poly<KERNEL_NGA, KERNEL_N - 1>(q, gc);
}
#endif

#if defined(KERNEL_NGA) && defined(KERNEL_NQB)
// dW/dr / r of support h at distance r (0 for r >= h): sigma (1 - q)^(n-1) G(q) / h^(d+2)
// with the kernel's own G, the base kernel's or the AV kernel's (psph.schemes.common.
// kernel_f_h, same order of operations), from a Support: h with its reciprocal and
// sigma / h^(d+2), formed once per sorted particle (gather_rhs: HZ = (H, zeta, 1 / H,
// sigma / H^(d+2)), kernel_f_h's operations in its order, so the same values).
struct Support {
    preal h, inv, nf;
};

__device__ __forceinline__ Support support_of(const Vec4& hz)
{
    Support s;
    s.h = PR(hz.x);
    s.inv = PR(hz.z);
    s.nf = PR(hz.w);
    return s;
}

#define KERNEL_F_S(NAME, FN)                                                        \
    __device__ __forceinline__ preal NAME(preal r, const Support& s)                \
    {                                                                               \
        if (r >= s.h)                                                               \
            return PR(0.0);                                                         \
        return FN(r * s.inv) * s.nf;                                                \
    }
KERNEL_F_S(kernel_f_s, kernel_f)
KERNEL_F_S(kernel_f_s_base, kernel_f_base)
KERNEL_F_S(kernel_f_s_av, kernel_f_av)
#endif

__device__ __forceinline__ preal viscosity_pi(preal vr, preal r2, preal H, preal eps,
                                              preal alpha, preal beta, preal cbar,
                                              preal rhobar)
{
    // Pi_ab = (-alpha cbar mu + beta mu^2) / rhobar for approaching pairs (v_ab.r_ab < 0),
    // mu_ab = H v_ab.r_ab / (r^2 + eps H^2); 0 for receding pairs.
    if (vr >= PR(0.0))
        return PR(0.0);
    const preal mu = H * vr / (r2 + eps * H * H);
    return (-alpha * cbar * mu + beta * mu * mu) / rhobar;
}

__device__ __forceinline__ preal conductivity_theta(preal alpha_tc, real pa, real pb, real ea,
                                                    real eb, preal rhobar)
{
    // Theta_ab = alpha_tc vsig (e_a - e_b) / rhobar, vsig = sqrt(|p_a - p_b| / rhobar);
    // the differences in real (double in mixed mode), the rest in preal
    return alpha_tc * psqrt(pabs(PR(pa - pb)) / rhobar) * PR(ea - eb) / rhobar;
}

// ---- the neighbour walk ----------------------------------------------------------------
//
// The candidates of sorted particle t are the entries of its cell's NROWS key ranges,
// row by row, each ascending: the numba loop order, so sums are formed in the same
// order. for_each_neighbour() calls body(j, pb, dx0, dx1, dx2, r2) for every candidate
// j with r^2 < H^2; with SELF = false it skips j = t and r^2 = 0 (the rhs), with SELF
// = true it keeps them (the density's self term).
//
// NB_COMPACT = 0: test and body in one loop. Lanes of a warp then run the body
// whenever ANY lane has a neighbour (about 1 candidate in 6 is one, in 3D with cells
// of size H), so the expensive body runs for nearly every candidate.
// NB_COMPACT = 1: the warp walks its candidates in lock step, each lane appending its
// neighbours' indices to its own NB_CAP-entry list in shared memory; when any list is
// full, or all walks are done, every lane runs the body over its list (in candidate
// order: same sums). Lanes then idle only for the difference of their list lengths.
// All lanes of a warp must call it (``active`` = false for idle ones): it votes.
// Measured on an H100 (tools/NOTES.md): the lists gain nothing (rhs -10% to +9%,
// density +40% slower), so divergence is not what limits these loops; default off.

__device__ __forceinline__ preal pair_r2(const Vec4& pa, const Vec4& pb, preal& dx0,
                                         preal& dx1, preal& dx2)
{
    // r_ab = r_a - r_b formed in real, then rounded to preal (mixed: the geometry in
    // float relative to particle a); r^2 in preal
    dx0 = PR(pa.x - pb.x);
    preal r2 = dx0 * dx0;
    dx1 = PR(0.0);
    dx2 = PR(0.0);
    if (DIM > 1) {
        dx1 = PR(pa.y - pb.y);
        r2 += dx1 * dx1;
    }
    if (DIM > 2) {
        dx2 = PR(pa.z - pb.z);
        r2 += dx2 * dx2;
    }
    return r2;
}

// One candidate j of sorted particle t: body(j, pb, dx0, dx1, dx2, r2) if r^2 < H^2
// (SELF = false: not t itself, not at r = 0). Both walks (grid, list) call it.
template <bool SELF, typename Body>
__device__ __forceinline__ void visit(int j, i64 t, const Vec4& pa, const Vec4* __restrict__ P,
                                      preal H2, Body& body)
{
    if (!SELF && j == t)
        return;
    const Vec4 pb = P[j];
    preal dx0, dx1, dx2;
    const preal r2 = pair_r2(pa, pb, dx0, dx1, dx2);
    if (SELF ? r2 < H2 : (r2 < H2 && r2 != PR(0.0)))
        body(j, pb, dx0, dx1, dx2, r2);
}

__device__ __forceinline__ preal pair_vr(const Vec4& va, const Vec4& vb, preal dx0,
                                         preal dx1, preal dx2)
{
    // v_ab . r_ab, summed in the numba loops' order (v_ab formed in real)
    preal vr = dx0 * PR(va.x - vb.x);
    if (DIM > 1)
        vr += dx1 * PR(va.y - vb.y);
    if (DIM > 2)
        vr += dx2 * PR(va.z - vb.z);
    return vr;
}

__device__ __forceinline__ preal pair_curl(const Vec4& va, const Vec4& vb, preal dx0,
                                           preal dx1, preal dx2, preal& k0, preal& k1,
                                           preal& k2)
{
    // v_ab . r_ab (returned) and v_ab x r_ab (2D: z only; 1D: 0), psph.schemes.common.
    // pair_curl's operations in its order
    const preal dv0 = PR(va.x - vb.x);
    preal vr = dx0 * dv0;
    k0 = PR(0.0);
    k1 = PR(0.0);
    k2 = PR(0.0);
    if (DIM > 1) {
        const preal dv1 = PR(va.y - vb.y);
        vr += dx1 * dv1;
        k2 = dv0 * dx1 - dv1 * dx0;
        if (DIM > 2) {
            const preal dv2 = PR(va.z - vb.z);
            vr += dx2 * dv2;
            k0 = dv1 * dx2 - dv2 * dx1;
            k1 = dv2 * dx0 - dv0 * dx2;
        }
    }
    return vr;
}

__device__ __forceinline__ real curl_norm(real k0, real k1, real k2)
{
    return psqrt(k0 * k0 + k1 * k1 + k2 * k2);
}

struct Walk {
    int k, j, jend;  // current row, candidate, end of the row
};

__device__ __forceinline__ bool walk_row(Walk& w, const int2* __restrict__ rr)
{
    // move to the next non-empty row if the current one is done; false when none left
    while (w.j >= w.jend) {
        if (++w.k >= NROWS)
            return false;
        const int2 r = rr[w.k];
        w.j = r.x;
        w.jend = r.y;
    }
    return true;
}

template <bool SELF, typename Body>
__device__ __forceinline__ void for_each_neighbour(bool active, i64 t, const Vec4& pa,
                                                   const Vec4* __restrict__ P,
                                                   const int2* __restrict__ rr, preal H2,
                                                   Body body)
{
#if NB_COMPACT
    __shared__ int nb_list[NB_CAP * BLOCK];
    int* list = nb_list + threadIdx.x;  // entry s at list[s * BLOCK]: no bank conflicts
    Walk w = {-1, 0, 0};
    bool more = active && walk_row(w, rr);
    int cnt = 0;
    while (__any_sync(0xffffffffu, more)) {
        if (more) {
            const int j = w.j;
            preal dx0, dx1, dx2;
            const preal r2 = pair_r2(pa, P[j], dx0, dx1, dx2);
            if (SELF ? r2 < H2 : (r2 < H2 && r2 != PR(0.0) && j != t))
                list[cnt++ * BLOCK] = j;
            ++w.j;
            more = walk_row(w, rr);
        }
        // a list is full, or every walk is done: empty the lists (order kept)
        if (__any_sync(0xffffffffu, cnt == NB_CAP) || !__any_sync(0xffffffffu, more)) {
            for (int s = 0; s < cnt; ++s) {
                const int j = list[s * BLOCK];
                const Vec4 pb = P[j];
                preal dx0, dx1, dx2;
                const preal r2 = pair_r2(pa, pb, dx0, dx1, dx2);
                body(j, pb, dx0, dx1, dx2, r2);
            }
            cnt = 0;
        }
    }
#else
    if (!active)
        return;
    for (int k = 0; k < NROWS; ++k) {
        const int2 rg = rr[k];
        for (int j = rg.x; j < rg.y; ++j)
            visit<SELF>(j, t, pa, P, H2, body);
    }
#endif
}

// ---- per-particle neighbour lists (adaptive mode) -------------------------------------
//
// density_adaptive's first pass walks the grid's candidates and writes, for sorted
// particle t, every candidate j with r < max(top_t, top_j) (top = the closure's bracket
// top, the largest support radius a particle can take this evaluation) to
// lists[k * n + t], k = 0, 1, ... in candidate order, and their number to lcount[t]
// (-1: no list). Later closure passes and the rhs walk the list instead of the
// candidates: the same pairs in the same order, so the same sums, for a fraction of
// the candidates. A list longer than its capacity K is not used (lcount > K): that
// particle walks the candidates as before.
template <bool SELF, typename Body>
__device__ __forceinline__ void for_each_listed(bool active, i64 t, const Vec4& pa,
                                                const Vec4* __restrict__ P,
                                                const int* __restrict__ lists, int cnt,
                                                i64 n, preal H2, Body body)
{
    if (!active)
        return;
    const int* l = lists + t;
    for (int k = 0; k < cnt; ++k)
        visit<SELF>(l[(i64)k * n], t, pa, P, H2, body);
}

// The walk of sorted particle t: its list where it has a complete one (0 <= lcount[t]
// <= K), else the grid's candidates. (The lists need NB_COMPACT = 0: the compact walk
// votes across the warp.)
template <bool SELF, typename Body>
__device__ __forceinline__ void for_each_pair(bool active, i64 t, const Vec4& pa,
                                              const Vec4* __restrict__ P,
                                              const int2* __restrict__ rr,
                                              const int* __restrict__ lists,
                                              const int* __restrict__ lcount, int K, i64 n,
                                              preal H2, Body body)
{
    const int cnt = (active && K > 0) ? lcount[t] : -1;
    if (cnt >= 0 && cnt <= K)
        for_each_listed<SELF>(active, t, pa, P, lists, cnt, n, H2, body);
    else
        for_each_neighbour<SELF>(active, t, pa, P, rr, H2, body);
}

// ---- gathers: ParticleSet order (float64) -> sorted records (real) -------------------

__device__ __forceinline__ real sorted_pos(const double* x, i64 o, int a, double xmin)
{
#if SHIFT_X
    return (real)(x[o * DIM + a] - xmin);  // float32: small numbers near the box origin
#else
    return (real)x[o * DIM + a];           // float64: bit-identical to the numba loops
#endif
}

extern "C" __global__ void gather_pos(i64 n, const i64* __restrict__ order,
                                      const double* __restrict__ x,
                                      const double* __restrict__ m, double xmin0,
                                      double xmin1, double xmin2, Vec4* __restrict__ P)
{
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    const i64 o = order[t];
    Vec4 a;
    a.x = sorted_pos(x, o, 0, xmin0);
    a.y = DIM > 1 ? sorted_pos(x, o, DIM > 1 ? 1 : 0, xmin1) : R(0.0);
    a.z = DIM > 2 ? sorted_pos(x, o, DIM > 2 ? 2 : 0, xmin2) : R(0.0);
    a.w = (real)m[o];
    P[t] = a;
}

extern "C" __global__ void gather_vel(i64 n, const i64* __restrict__ order,
                                      const double* __restrict__ v, Vec4* __restrict__ V)
{
    // velocities of the sorted particles (the density pass's div v and curl v)
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    const i64 o = order[t];
    Vec4 b;
    b.x = (real)v[o * DIM];
    b.y = DIM > 1 ? (real)v[o * DIM + (DIM > 1 ? 1 : 0)] : R(0.0);
    b.z = DIM > 2 ? (real)v[o * DIM + (DIM > 2 ? 2 : 0)] : R(0.0);
    b.w = R(0.0);
    V[t] = b;
}

extern "C" __global__ void gather_rhs(i64 n, const i64* __restrict__ order,
                                      const double* __restrict__ x,
                                      const double* __restrict__ v,
                                      const double* __restrict__ m,
                                      const double* __restrict__ e,
                                      const double* __restrict__ rho,
                                      const double* __restrict__ p,
                                      const double* __restrict__ c,
                                      const double* __restrict__ Hp,
                                      const double* __restrict__ zeta,
                                      const double* __restrict__ av_s, double xmin0,
                                      double xmin1, double xmin2, real sigma,
                                      Vec4* __restrict__ P, Vec4* __restrict__ V,
                                      Vec4* __restrict__ T, Vec4* __restrict__ HZ,
                                      real* __restrict__ AS)
{
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    const i64 o = order[t];
    Vec4 a, b, s;
    a.x = sorted_pos(x, o, 0, xmin0);
    a.y = DIM > 1 ? sorted_pos(x, o, DIM > 1 ? 1 : 0, xmin1) : R(0.0);
    a.z = DIM > 2 ? sorted_pos(x, o, DIM > 2 ? 2 : 0, xmin2) : R(0.0);
    a.w = (real)m[o];
    b.x = (real)v[o * DIM];
    b.y = DIM > 1 ? (real)v[o * DIM + (DIM > 1 ? 1 : 0)] : R(0.0);
    b.z = DIM > 2 ? (real)v[o * DIM + (DIM > 2 ? 2 : 0)] : R(0.0);
    b.w = (real)e[o];
    s.x = (real)rho[o];
    s.y = (real)p[o];
    s.z = (real)c[o];
    s.w = s.y / (s.x * s.x);  // p_b / rho_b^2: the same value the numba loop forms per pair
    P[t] = a;
    V[t] = b;
    T[t] = s;
#if ADAPTIVE
    // HZ = (H, zeta, 1 / H, sigma / H^(d+2)): kernel_f_h's operations in real (Support)
    const real h = (real)Hp[o];
    const real inv = R(1.0) / h;
    real nf = sigma * inv * inv;
    for (int k = 0; k < DIM; ++k)
        nf *= inv;
    HZ[t] = Vec4{h, (real)zeta[o], inv, nf};
#endif
#if AV_SWITCH
    AS[t] = (real)av_s[o];
#endif
}
