// The end of an evaluation on the GPU, fused: what the driver's device path reads back
// once per evaluation (Simulation._device_tail), formed in two kernels instead of some
// fifty CuPy array operations. The CuPy forms (and the CPU path) are the driver's
// _bad_state, _rhs_ok, _dt_terms, _kicked and the backend's box_terms: the same values,
// bit for bit (counts, minima and maxima do not depend on the order; every sum of
// products is written with _rn intrinsics so that --fmad=true contracts nothing), but
// for |a|^2 = (a0^2 + a1^2) + a2^2 (numpy's order; CuPy's sum(axis=1) may group the
// terms otherwise on a device: t_f and the largest |a|^2 to 2 roundings).
//   tail_partial   one pass over the owned particles: per warp the partial count, min
//                  or max of each slot below; with KICK also the kept v, e (the
//                  leapfrog's corrector: v + kick (dv - dv_old) on fluid rows)
//   tail_combine   one warp per slot reduces the partials to out[slot]
//   drift          the leapfrog's drift: x += dt v; on fluid rows also x += dt^2/2 a,
//                  v += dt a, e += dt de (the driver's _leapfrog, the same roundings)
// Slots (psph.backends.gpu.TAIL_SLOTS names them; the box terms are (3, 2, DIM): min
// and max per axis of x, the kept v and dv, as box_terms).
// Without __syncthreads (warp shuffles only): correct for any warpSize, so the CPU
// simulation of tests/cudasim.py (a warp of one lane) runs the same code.
// Prefix (from psph.backends.gpu.build_sources): DIM.

typedef long long i64;

#define FLUID 0

// flags
#define T_S 1          // DF: S_a given (ok needs S_a = 0 or S_a > s_min_rel rho_a)
#define T_FB 2         // the DF fallback flags given (they make S_a irrelevant; counted)
#define T_COURANT_H 4  // adaptive courant: t_c, t_f
#define T_COURANT 8    // fixed-H courant: the largest vsig, |a|^2
#define T_CE 16        // the energy limit t_e
#define T_HMAX 32      // the largest H_a
#define T_KICK 64      // kept v, e = v, e + kick (dv - dv_old, de - de_old) on fluid rows
#define T_FINAL 128    // kept v, e = v, e (rk2: the state evaluated is the kept one)
#define T_BOX 256      // min, max of x, the kept v, dv per axis
#define T_CLOSURE 512  // adaptive: the closure's status counts and iterations
#define T_GUARD 1024   // the density guard's flags given (counted)

#define S_BAD_STATE 0
#define S_BAD_RHS 1
#define S_N_FB 2
#define S_N_FLUID 3
#define S_TC 4
#define S_TF 5
#define S_VSIG 6
#define S_AMAX2 7
#define S_TE 8
#define S_HMAX 9
#define S_KEPT_BAD 10
#define S_N_WIDER 11   // status 1 (density.cu: the root lies beyond the search radius)
#define S_N_STUCK 12   // status 2 (no convergence)
#define S_ITERS 13
#define S_N_GUARD 14   // fluid particles with the density guard's flag
#define S_BOX 15
#define NSLOT (S_BOX + 6 * DIM)

// 0: sum, 1: min, 2: max (NaN-propagating, as CuPy's min and max), 3, 4: min, max
// ignoring NaN (the box terms, as bbox_partial's fmin, fmax)
__device__ __forceinline__ int slot_op(int k)
{
    if (k == S_TC || k == S_TF || k == S_TE)
        return 1;
    if (k == S_VSIG || k == S_AMAX2 || k == S_HMAX)
        return 2;
    if (k >= S_BOX)
        return ((k - S_BOX) / DIM) % 2 == 0 ? 3 : 4;
    return 0;
}

__device__ __forceinline__ double slot_identity(int k)
{
    const double inf = __longlong_as_double(0x7ff0000000000000LL);
    const int op = slot_op(k);
    return op == 0 ? 0.0 : (op == 1 || op == 3) ? inf : -inf;
}

__device__ __forceinline__ double slot_apply(int op, double a, double b)
{
    switch (op) {
    case 0: return a + b;  // counts: exact
    case 1: return (a != a || b != b) ? a + b : (b < a ? b : a);
    case 2: return (a != a || b != b) ? a + b : (b > a ? b : a);
    case 3: return fmin(a, b);
    default: return fmax(a, b);
    }
}

extern "C" __global__ void tail_partial(
    i64 n, int flags, double kick, double s_min_rel, const double* __restrict__ rho,
    const double* __restrict__ p, const double* __restrict__ e, const double* __restrict__ x,
    const double* __restrict__ v, const double* __restrict__ dv,
    const double* __restrict__ de, const double* __restrict__ H,
    const unsigned char* __restrict__ kind, const double* __restrict__ vsig,
    const double* __restrict__ S, const unsigned char* __restrict__ fb,
    const unsigned char* __restrict__ guard, const double* __restrict__ dv_old, const double* __restrict__ de_old,
    const signed char* __restrict__ status, const int* __restrict__ iters,
    double* __restrict__ kept_v, double* __restrict__ kept_e, double* __restrict__ part)
{
    // part[w * NSLOT + k]: warp w's partial of slot k (w < gridDim blockDim / warpSize)
    double acc[NSLOT];
#pragma unroll
    for (int k = 0; k < NSLOT; ++k)
        acc[k] = slot_identity(k);
    const double inf = __longlong_as_double(0x7ff0000000000000LL);
    for (i64 i = blockIdx.x * (i64)blockDim.x + threadIdx.x; i < n;
         i += (i64)gridDim.x * blockDim.x) {
        const bool fluid = kind[i] == FLUID;
        const double r = rho[i], pi = p[i], ei = e[i];
        // _bad_state
        if (!(r > 0.0) || !(pi > 0.0) || !isfinite(r) || !isfinite(pi) || !isfinite(ei))
            acc[S_BAD_STATE] += 1.0;
        // _rhs_ok
        bool ok = isfinite(de[i]);
        double a2 = 0.0;  // |dv|^2 summed in axis order, as numpy's sum(axis=1)
#pragma unroll
        for (int a = 0; a < DIM; ++a) {
            const double d = dv[i * DIM + a];
            ok = ok && isfinite(d);
            a2 = a == 0 ? __dmul_rn(d, d) : __dadd_rn(a2, __dmul_rn(d, d));
        }
        if (flags & T_S) {
            const double s = S[i];
            bool keep = s == 0.0 || s > s_min_rel * r;
            if (flags & T_FB)
                keep = keep || fb[i] != 0;
            ok = ok && (!fluid || keep);
        }
        if (!ok)
            acc[S_BAD_RHS] += 1.0;
        const bool has_fb = (flags & T_S) && (flags & T_FB);
        if (has_fb && fluid)
            acc[S_N_FB] += (double)fb[i];
        if ((flags & T_GUARD) && fluid)
            acc[S_N_GUARD] += (double)guard[i];
        if (has_fb || (flags & T_GUARD))
            acc[S_N_FLUID] += fluid ? 1.0 : 0.0;
        // _dt_terms
        if (flags & T_COURANT_H) {
            const double vs = vsig[i], h = H[i];
            const double tc = (fluid && vs > 0.0) ? 0.5 * h / vs : inf;
            acc[S_TC] = slot_apply(1, acc[S_TC], tc);
            const double am = sqrt(a2);
            const double tf = (fluid && am > 0.0) ? sqrt(0.5 * h / am) : inf;
            acc[S_TF] = slot_apply(1, acc[S_TF], tf);
        }
        if (flags & T_COURANT) {
            acc[S_VSIG] = slot_apply(2, acc[S_VSIG], vsig[i]);
            acc[S_AMAX2] = slot_apply(2, acc[S_AMAX2], a2);
        }
        if (flags & T_CE) {
            const double dei = de[i];
            const double te = (fluid && dei < 0.0) ? ei / -dei : inf;
            acc[S_TE] = slot_apply(1, acc[S_TE], te);
        }
        if (flags & T_HMAX)
            acc[S_HMAX] = slot_apply(2, acc[S_HMAX], H[i]);
        if (flags & T_CLOSURE) {
            acc[S_N_WIDER] += status[i] == 1 ? 1.0 : 0.0;
            acc[S_N_STUCK] += status[i] == 2 ? 1.0 : 0.0;
            acc[S_ITERS] += (double)iters[i];
        }
        // the kept state (_kicked) and its check (_check_kept)
        if (flags & (T_KICK | T_FINAL)) {
            double ek = ei;
            if ((flags & T_KICK) && fluid)
                ek = __dadd_rn(ei, __dmul_rn(kick, __dsub_rn(de[i], de_old[i])));
            if (flags & T_KICK)
                kept_e[i] = ek;
            if (fluid && !(ek > 0.0))
                acc[S_KEPT_BAD] += 1.0;
#pragma unroll
            for (int a = 0; a < DIM; ++a) {
                const i64 j = i * DIM + a;
                double vk = v[j];
                if ((flags & T_KICK) && fluid)
                    vk = __dadd_rn(vk, __dmul_rn(kick, __dsub_rn(dv[j], dv_old[j])));
                if (flags & T_KICK)
                    kept_v[j] = vk;
                if (flags & T_BOX) {
                    const double xa = x[j], da = dv[j];
                    acc[S_BOX + 0 * DIM + a] = fmin(acc[S_BOX + 0 * DIM + a], xa);
                    acc[S_BOX + 1 * DIM + a] = fmax(acc[S_BOX + 1 * DIM + a], xa);
                    acc[S_BOX + 2 * DIM + a] = fmin(acc[S_BOX + 2 * DIM + a], vk);
                    acc[S_BOX + 3 * DIM + a] = fmax(acc[S_BOX + 3 * DIM + a], vk);
                    acc[S_BOX + 4 * DIM + a] = fmin(acc[S_BOX + 4 * DIM + a], da);
                    acc[S_BOX + 5 * DIM + a] = fmax(acc[S_BOX + 5 * DIM + a], da);
                }
            }
        }
    }
    const int lane = threadIdx.x % warpSize;
#pragma unroll
    for (int k = 0; k < NSLOT; ++k) {
        const int op = slot_op(k);
        for (int o = warpSize / 2; o > 0; o /= 2)
            acc[k] = slot_apply(op, acc[k], __shfl_xor_sync(0xffffffffu, acc[k], o));
    }
    if (lane == 0) {
        const i64 w = (blockIdx.x * (i64)blockDim.x + threadIdx.x) / warpSize;
#pragma unroll
        for (int k = 0; k < NSLOT; ++k)
            part[w * NSLOT + k] = acc[k];
    }
}

extern "C" __global__ void tail_combine(i64 nthreads, const double* __restrict__ part,
                                        double* __restrict__ out)
{
    // block k (one warp): out[k] over the nthreads / warpSize rows of tail_partial
    const int k = blockIdx.x;
    const int op = slot_op(k);
    const i64 rows = nthreads / warpSize;
    const int lane = threadIdx.x % warpSize;
    double a = slot_identity(k);
    for (i64 w = lane; w < rows; w += warpSize)
        a = slot_apply(op, a, part[w * NSLOT + k]);
    for (int o = warpSize / 2; o > 0; o /= 2)
        a = slot_apply(op, a, __shfl_xor_sync(0xffffffffu, a, o));
    if (lane == 0)
        out[k] = a;
}

extern "C" __global__ void drift(i64 n, double dt, double h, const unsigned char* __restrict__ kind,
                                 double* __restrict__ x, double* __restrict__ v,
                                 double* __restrict__ e, const double* __restrict__ dv,
                                 const double* __restrict__ de)
{
    // h = 0.5 dt dt as the host forms it; each line one CuPy operation's roundings
    const i64 i = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (i >= n)
        return;
    const bool fluid = kind[i] == FLUID;
#pragma unroll
    for (int a = 0; a < DIM; ++a) {
        const i64 j = i * DIM + a;
        double xa = __dadd_rn(x[j], __dmul_rn(dt, v[j]));  // frozen rows drift too
        if (fluid) {
            xa = __dadd_rn(xa, __dmul_rn(h, dv[j]));
            v[j] = __dadd_rn(v[j], __dmul_rn(dt, dv[j]));
        }
        x[j] = xa;
    }
    if (fluid)
        e[i] = __dadd_rn(e[i], __dmul_rn(dt, de[i]));
}
