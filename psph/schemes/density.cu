// Density summation, equation of state and neighbour count: the CUDA versions of
// psph.schemes.common.density, CPUBackend.eos and psph.backends.cpu._count_neighbours.
// Compile-time constants and the neighbour layout: see common.cuh.
#include "common.cuh"

extern "C" __global__ void density(i64 n, i64 n_owned, const i64* __restrict__ order,
                                   const unsigned char* __restrict__ kind,
                                   const Vec4* __restrict__ P, const int* __restrict__ scell,
                                   const int2* __restrict__ ranges, real H, real norm,
                                   double* __restrict__ rho, const Vec4* __restrict__ V,
                                   real normf, double* __restrict__ div,
                                   double* __restrict__ curl)
{
    // rho_a = sum_b m_b W_ab over all neighbours, self term included, for owned FLUID
    // particles; FROZEN particles keep their rho. ``norm`` = sigma / H^d.
    // AV_SWITCH: also div v_a = -(1/rho_a) sum_b m_b v_ab . grad W~_ab and |curl v_a|,
    // curl v_a = (1/rho_a) sum_b m_b v_ab x grad W~_ab, with the base kernel's gradient
    // (``normf`` = sigma / H^(d+2); V: sorted velocities), FROZEN: 0 (psph.schemes.
    // common.density).
    // No early return: every lane of a warp takes part in the neighbour walk.
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    const i64 i = t < n ? order[t] : n_owned;
    const bool active = i < n_owned && kind[i] != FROZEN;
    const preal H2 = PR(H * H);
    const preal inv_H = PR(R(1.0) / H);
    const Vec4 a = active ? P[t] : Vec4{};
    const int2* rr = ranges + (active ? (i64)scell[t] * NROWS : 0);
    real s = R(0.0);
#if AV_SWITCH
    const Vec4 va = active ? V[t] : Vec4{};
    real sd = R(0.0);   // sum m f~ v_ab . r_ab
    real c0 = R(0.0);   // sum m f~ v_ab x r_ab
    real c1 = R(0.0);
    real c2 = R(0.0);
#endif
    for_each_neighbour<true>(active, t, a, P, rr, H2,
        [&](int j, const Vec4& b, preal dx0, preal dx1, preal dx2, preal r2) {
#if MIXED
            if (j == t)
                return;  // the self term: after the walk, in real
#endif
            const preal q = psqrt(r2) * inv_H;
            s += PR(b.w) * kernel_w(q);
#if AV_SWITCH
            if (r2 != PR(0.0)) {
                preal k0, k1, k2;
                const preal vr = pair_curl(va, V[j], dx0, dx1, dx2, k0, k1, k2);
                const preal fm = PR(b.w) * kernel_f_base(q);
                sd += fm * vr;
                c0 += fm * k0;
                c1 += fm * k1;
                c2 += fm * k2;
            }
#endif
        });
#if MIXED
    // the self term m_a W(0) in real (mixed): DF's S_a = rho_a - m_a W(0) cancels it
    if (active)
        s += a.w * R(KERNEL_Q0);
#endif
    if (i < n_owned && !active) {  // FROZEN
#if AV_SWITCH
        div[i] = 0.0;
        curl[i] = 0.0;
#endif
        return;
    }
    if (active) {
        const real rh = s * norm;
        rho[i] = (double)rh;
#if AV_SWITCH
        const real g = normf / rh;
        div[i] = (double)(-sd * g);
        curl[i] = (double)(curl_norm(c0, c1, c2) * g);
#endif
    }
}

extern "C" __global__ void eos(i64 n_owned, const unsigned char* __restrict__ kind,
                               const double* __restrict__ rho, const double* __restrict__ e,
                               double gamma, double* __restrict__ p, double* __restrict__ c)
{
    // ideal gas p = (gamma - 1) rho e, c = sqrt(gamma p / rho), owned FLUID particles;
    // always float64, on the ParticleSet's own arrays
    const i64 i = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (i >= n_owned || kind[i] != 0)
        return;
    const double pi = (gamma - 1.0) * rho[i] * e[i];
    p[i] = pi;
    c[i] = sqrt(gamma * pi / rho[i]);
}

extern "C" __global__ void count_neighbours(i64 n, i64 n_owned, const i64* __restrict__ order,
                                            const Vec4* __restrict__ P,
                                            const int* __restrict__ scell,
                                            const int2* __restrict__ ranges, real H,
                                            const double* __restrict__ Hp,
                                            int* __restrict__ nb, int* __restrict__ cand)
{
    // Diagnostic: neighbours (r < H, or r < H_a = Hp[i] when ADAPTIVE; self excluded)
    // and candidates (entries of the key ranges, self included) of each owned
    // particle, in ParticleSet order.
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n)
        return;
    const i64 i = order[t];
    if (i >= n_owned)
        return;
#if ADAPTIVE
    const real Ha = (real)Hp[i];
    const real H2 = Ha * Ha;
#else
    const real H2 = H * H;
#endif
    const Vec4 a = P[t];
    const int2* rr = ranges + (i64)scell[t] * NROWS;
    int cnt = 0, all = 0;
    for (int k = 0; k < NROWS; ++k) {
        const int2 r = rr[k];
        all += r.y - r.x;
        for (int j = r.x; j < r.y; ++j) {
            const Vec4 b = P[j];
            real d = a.x - b.x;
            real r2 = d * d;
            if (DIM > 1) {
                d = a.y - b.y;
                r2 += d * d;
            }
            if (DIM > 2) {
                d = a.z - b.z;
                r2 += d * d;
            }
            if (r2 < H2)
                ++cnt;
        }
    }
    nb[i] = cnt - 1;
    cand[i] = all;
}

#if ADAPTIVE
extern "C" __global__ void density_adaptive(i64 n, i64 n_owned, const i64* __restrict__ order,
                                            const unsigned char* __restrict__ kind,
                                            const Vec4* __restrict__ P,
                                            const int* __restrict__ scell,
                                            const int2* __restrict__ ranges, real sigma,
                                            real eta_d, real tol, int max_iter, real h_search,
                                            real grow, const real* __restrict__ Hs,
                                            int* __restrict__ lists, int* __restrict__ lcount,
                                            int K, double* __restrict__ Hp,
                                            double* __restrict__ rho,
                                            double* __restrict__ zeta,
                                            signed char* __restrict__ status,
                                            int* __restrict__ iters, real guard_frac,
                                            unsigned char* __restrict__ guard,
                                            const Vec4* __restrict__ V,
                                            double* __restrict__ div,
                                            double* __restrict__ curl, int stage,
                                            real* __restrict__ st_h,
                                            real* __restrict__ st_lo,
                                            real* __restrict__ st_hi,
                                            int* __restrict__ pend,
                                            const int* __restrict__ idx,
                                            const int* __restrict__ n_pend)
{
    // psph.schemes.common.density_adaptive: the H_a closure with the base kernel
    // (Newton, bisection safeguard, bracket top min(grow H_a, h_search); grow <= 0:
    // h_search), rho_a with the run's kernel and the grad-h factor zeta_a, for owned
    // FLUID particles (FROZEN: zeta = 0).
    // K > 0: the first pass also writes the particle's neighbour list (see common.cuh;
    // Hs = the sorted H before this closure) and later passes walk it.
    // AV_SWITCH: also div v_a and |curl v_a| with the base kernel's gradient at the
    // accepted H_a, in the closure's passes (V: sorted velocities).
    // guard_frac > 0 (HIGH_ORDER, config rho_guard): where the run's kernel's density is
    // below guard_frac times the base kernel's, rho_a and zeta_a are the base kernel's
    // and guard[i] = 1 (else 0; guard is written only with guard_frac > 0).
    // stage 0: the whole closure, thread t = sorted particle t. stage 1: its first pass
    // only; a particle that needs more passes keeps its trial h and bracket in st_h,
    // st_lo, st_hi (sorted index; st_hi < 0: no sign change seen yet) with pend[t] = 1
    // (else 0) and writes nothing else but lcount. stage 2: the later passes of the
    // pending particles only, thread u = the u-th of them (idx, their number *n_pend):
    // warps of the few particles that are not done after one pass (the same per-particle
    // arithmetic as stage 0, so the same results).
    // Every lane of a warp stays in the loop until all of its lanes are done.
    const i64 u = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    const i64 t = stage == 2 ? (u < *n_pend ? (i64)idx[u] : n) : u;
    const i64 i = t < n ? order[t] : n_owned;
    const bool owned = i < n_owned;
    const bool active = owned && kind[i] != FROZEN;
    const Vec4 a = active ? P[t] : Vec4{};
    const int2* rr = ranges + (active ? (i64)scell[t] * NROWS : 0);
    const real target = a.w * eta_d;
    const real H0 = active ? (real)Hp[i] : R(1.0);
    const real top = grow > R(0.0) ? pmin(grow * H0, h_search) : h_search;
    real h = pmin(H0, top);
    real b_lo = R(0.0), b_hi = top;
    bool hi_seen = false, done = false, go = active;
    real sw = R(0.0), tq = R(0.0), swh = R(0.0), th = R(0.0);
#if AV_SWITCH
    const Vec4 va = active ? V[t] : Vec4{};
    real sd = R(0.0), c0 = R(0.0), c1 = R(0.0), c2 = R(0.0);
#endif
    int it_count = 0;
    int cnt = -1;  // list length (-1: none)
    real s_acc = R(0.0);  // the accepted Newton step (H_a = h + s_acc)
    int it0 = 0, it_end = max_iter;
    if (stage == 1)
        it_end = 1;
    if (stage == 2) {  // resume a pending closure after its first pass
        it0 = 1;
        if (active) {
            h = st_h[t];
            b_lo = st_lo[t];
            b_hi = st_hi[t];
            hi_seen = b_hi > R(0.0);
            b_hi = pabs(b_hi);
            it_count = 1;
            cnt = K > 0 ? lcount[t] : -1;
        }
    }
    for (int it = it0; it < it_end; ++it) {
        if (!__any_sync(0xffffffffu, go))
            break;
        if (go)
            it_count = it + 1;
        const real inv_h = R(1.0) / h;
        if (go) {  // a lane that is done keeps the sums of its accepted h
            sw = R(0.0);    // sum m w~(q)
            tq = R(0.0);    // -sum m q^2 g~(q)
            swh = R(0.0);   // sum m w(q), run's kernel
            th = R(0.0);    // sum m (d w(q) + q^2 g(q)), run's kernel
#if AV_SWITCH
            sd = R(0.0);    // sum m g~ v_ab . r_ab
            c0 = R(0.0);    // sum m g~ v_ab x r_ab
            c1 = R(0.0);
            c2 = R(0.0);
#endif
        }
        const preal h2 = PR(h * h);
        const preal inv_hp = PR(inv_h);
        auto sums = [&](int j, const Vec4& b, preal dx0, preal dx1, preal dx2, preal r2) {
#if MIXED
            if (j == t)
                return;  // the self term: after the walk, in real (see density)
#endif
            const preal q = psqrt(r2) * inv_hp;
            const preal mb = PR(b.w);
            const preal wb = kernel_w_base(q);
            const preal gb = kernel_f_base(q);
            sw += mb * wb;
            tq -= mb * q * q * gb;
#if AV_SWITCH
            if (r2 != PR(0.0)) {
                preal k0, k1, k2;
                const preal vr = pair_curl(va, V[j], dx0, dx1, dx2, k0, k1, k2);
                const preal fm = mb * gb;
                sd += fm * vr;
                c0 += fm * k0;
                c1 += fm * k1;
                c2 += fm * k2;
            }
#endif
#if HIGH_ORDER
            const preal wh = kernel_w(q);
            const preal gh = kernel_f(q);
            swh += mb * wh;
            th += mb * (PR(DIM) * wh + q * q * gh);
#endif
        };
        if (K > 0 && it == 0) {
            // the first pass: every candidate within the search radius; the list gets
            // those with r < max(top_a, top_b), the sums those with r < h
            cnt = go ? 0 : -1;
            const bool grown = grow > R(0.0);
            const preal grow_p = PR(grow), hsearch_p = PR(h_search), top_p = PR(top);
            for_each_neighbour<true>(go, t, a, P, rr, PR(h_search * h_search),
                [&](int j, const Vec4& b, preal dx0, preal dx1, preal dx2, preal r2) {
                    const preal tb = grown ? pmin(grow_p * PR(Hs[j]), hsearch_p) : hsearch_p;
                    const preal tm = top_p > tb ? top_p : tb;
                    if (r2 < tm * tm) {
                        if (cnt < K)
                            lists[(i64)cnt * n + t] = j;
                        ++cnt;
                    }
                    if (r2 < h2)
                        sums(j, b, dx0, dx1, dx2, r2);
                });
        } else if (cnt >= 0 && cnt <= K) {
            for_each_listed<true>(go, t, a, P, lists, cnt, n, h2, sums);
        } else {
            for_each_neighbour<true>(go, t, a, P, rr, h2, sums);
        }
        if (!go)
            continue;
#if MIXED
        // the self pair (q = 0: w~ = Q~(0), w = Q(0), g terms 0), added in real
        sw += a.w * R(KERNEL_Q0B);
#if HIGH_ORDER
        swh += a.w * R(KERNEL_Q0);
        th += a.w * (R(DIM) * R(KERNEL_Q0));
#endif
#endif
        const real F = sigma * sw - target;
        if (F < R(0.0)) {
            b_lo = h;
        } else {
            b_hi = h;
            hi_seen = true;
        }
#if MIXED
        // float32 pair arithmetic makes F a step function of h (q = r float(1 / h) moves
        // in steps of up to 1.2e-7 of q): Newton's step may never fall below tol h, so a
        // bracket narrower than tol h also ends the closure (its h is within that of the
        // computed F's sign change)
        if (hi_seen && b_hi - b_lo < tol * h) {
            done = true;
            go = false;
            continue;
        }
#endif
        const real step = tq > R(0.0) ? -F * h / (sigma * tq) : h;
        if (pabs(step) < tol * h) {
            done = true;
            go = false;
#if !MIXED  // (float32 sums: s carries their noise, so mixed keeps h)
            if (b_lo < h + step && h + step < b_hi)
                s_acc = step;  // H_a = h + s: the root to O(s^2) (see common.py)
#endif
            continue;
        }
        real hn = h + step;
        if (!(b_lo < hn && hn < b_hi)) {
            if (hi_seen) {
                hn = R(0.5) * (b_lo + b_hi);
            } else if (h >= top) {
                go = false;  // F < 0 at the bracket top: the root lies beyond
                continue;
            } else {
                hn = hn >= b_hi ? top : R(0.5) * (b_lo + h);
            }
        }
        h = hn;
    }
    if (stage != 2 && K > 0 && t < n)
        lcount[t] = cnt;
    if (stage == 1 && t < n) {
        // still going after the first pass (with passes left): suspend, for stage 2
        const bool later = go && max_iter > 1;
        pend[t] = later ? 1 : 0;
        if (later) {
            st_h[t] = h;
            st_lo[t] = b_lo;
            st_hi[t] = hi_seen ? b_hi : -b_hi;
            return;
        }
    }
    if (!owned)
        return;
    if (guard_frac > R(0.0))
        guard[i] = 0;
    if (!active) {
        zeta[i] = 0.0;
        status[i] = 0;
        iters[i] = 0;
#if AV_SWITCH
        div[i] = 0.0;
        curl[i] = 0.0;
#endif
        return;
    }
    status[i] = done ? 0 : ((!hi_seen && h >= top) ? 1 : 2);
    iters[i] = it_count;
#if HIGH_ORDER
    if (guard_frac > R(0.0) && swh < guard_frac * sw) {
        guard[i] = 1;
        swh = sw;
        th = R(DIM) * sw - tq;
    }
#else
    swh = sw;
    th = R(DIM) * sw - tq;
#endif
    const real inv_h = R(1.0) / h;
    real norm = sigma;
    for (int k = 0; k < DIM; ++k)
        norm *= inv_h;
    Hp[i] = (double)(h + s_acc);
    const real rh = (swh - s_acc * inv_h * th) * norm;  // rho_a moved to h + s_acc
    rho[i] = (double)rh;
#if AV_SWITCH
    const real g = norm * inv_h * inv_h / rh;   // sigma / h^(d+2) / rho_a
    div[i] = (double)(-sd * g);
    curl[i] = (double)(curl_norm(c0, c1, c2) * g);
#endif
    zeta[i] = (tq > R(0.0) && done) ? (double)(th / tq) : 0.0;  // 0: H_a not set by rho_a
}

extern "C" __global__ void closure_pending(i64 n, const int* __restrict__ pend,
                                          const int* __restrict__ scan,
                                          int* __restrict__ idx)
{
    // the pending closures' sorted indices in ascending order: idx[scan[t] - 1] = t
    // where pend[t] = 1 (scan: the inclusive scan of pend)
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t < n && pend[t])
        idx[scan[t] - 1] = (int)t;
}
#endif
