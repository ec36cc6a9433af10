// The bare pair-loop ceiling (tools/bench_ceiling.py): psph's fixed-H density and KD
// force pair bodies (psph/schemes/density.cu, kd.cu: the same records, pair functions
// and kernel polynomials from common.cuh) on a cubic lattice, the neighbours of each
// particle found by lattice offsets instead of a grid search: no sort, no cell tables,
// no halos, no integrator. Threads run over the interior particles (those whose whole
// support lies inside the lattice), in lattice order (x fastest).
#include "common.cuh"

struct Off {
    int x, y, z;
};

struct Site {
    int ix, iy, iz;
    i64 a;  // lattice index
};

__device__ __forceinline__ Site interior_site(i64 t, int n, int w)
{
    // interior particle t (lattice order, x fastest) -> its lattice coordinates, index
    const int m = n - 2 * w;
    Site s;
    s.ix = w + (int)(t % m);
    s.iy = DIM > 1 ? w + (int)((t / m) % m) : 0;
    s.iz = DIM > 2 ? w + (int)(t / ((i64)m * m)) : 0;
    s.a = s.ix + (i64)n * (s.iy + (i64)n * s.iz);
    return s;
}

template <bool SELF, typename Body>
__device__ __forceinline__ void for_each_offset(const Site& s, int n, const Vec4* __restrict__ P,
                                               const Off* __restrict__ offs, int noff,
                                               preal H2, Body body)
{
    // body(b, pb, r_ab, r^2) for every offset b within H of site s (SELF: r = 0, the
    // particle itself, too)
    const int ix = s.ix, iy = s.iy, iz = s.iz;
    const Vec4 pa = P[s.a];
    for (int k = 0; k < noff; ++k) {
        const Off o = offs[k];
        const i64 b = (ix + o.x) + (i64)n * ((iy + o.y) + (i64)n * (iz + o.z));
        const Vec4 pb = P[b];
        preal dx0, dx1, dx2;
        const preal r2 = pair_r2(pa, pb, dx0, dx1, dx2);
        if (SELF ? r2 < H2 : (r2 < H2 && r2 != PR(0.0)))
            body(b, pb, dx0, dx1, dx2, r2);
    }
}

extern "C" __global__ void ceiling_density(i64 n_in, int n, int w, const Vec4* __restrict__ P,
                                           const Off* __restrict__ offs, int noff, real H,
                                           real normw, double* __restrict__ rho)
{
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n_in)
        return;
    const preal inv_H = PR(R(1.0) / H);
    real sum = R(0.0);
    const Site s = interior_site(t, n, w);
    for_each_offset<true>(s, n, P, offs, noff, PR(H * H),
        [&](i64 b, const Vec4& pb, preal dx0, preal dx1, preal dx2, preal r2) {
            sum += PR(pb.w) * kernel_w(psqrt(r2) * inv_H);
        });
    rho[s.a] = (double)(sum * normw);
}

extern "C" __global__ void ceiling_force(i64 n_in, int n, int w, const Vec4* __restrict__ P,
                                         const Vec4* __restrict__ V,
                                         const Vec4* __restrict__ T,
                                         const Off* __restrict__ offs, int noff, real H,
                                         real normf, real alpha, real beta, real eps,
                                         real alpha_tc, double* __restrict__ dv,
                                         double* __restrict__ de, double* __restrict__ vsig)
{
    // kd.cu's fixed-H pair body (USE_AV, USE_AC, OWN_AV as compiled: psph's defaults)
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    if (t >= n_in)
        return;
    const preal inv_H = PR(R(1.0) / H);
    const Site s = interior_site(t, n, w);
    const i64 a = s.a;
    const Vec4 va = V[a], ta = T[a];
    const real pa_rho2 = ta.w;
    const preal pa_rho2_p = PR(pa_rho2);
    const preal normf_p = PR(normf), alpha_p = PR(alpha), beta_p = PR(beta), eps_p = PR(eps);
    const preal alpha_tc_p = PR(alpha_tc), rho_a = PR(ta.x), c_a = PR(ta.z);
    real acc0 = R(0.0), acc1 = R(0.0), acc2 = R(0.0), work_p = R(0.0), heat = R(0.0);
    real vmax = ta.z;
    for_each_offset<false>(s, n, P, offs, noff, PR(H * H),
        [&](i64 b, const Vec4& pb, preal dx0, preal dx1, preal dx2, preal r2) {
            const Vec4 vb = V[b];
            const Vec4 tb = T[b];
            const preal mb = PR(pb.w);
            const preal rho_b = PR(tb.x), c_b = PR(tb.z), pb_rho2 = PR(tb.w);
            const preal vr = pair_vr(va, vb, dx0, dx1, dx2);
            const preal r = psqrt(r2);
            const preal f = kernel_f(r * inv_H) * normf_p;
            const preal rhobar = PR(0.5) * (rho_a + rho_b);
            preal pi_ab = PR(0.0);
#if USE_AV
            pi_ab = viscosity_pi(vr, r2, PR(H), eps_p, alpha_p, beta_p, PR(0.5) * (c_a + c_b),
                                 rhobar);
#endif
#if OWN_AV
            const preal fa = kernel_f_av(r * inv_H) * normf_p;
#else
            const preal fa = f;
#endif
            const preal coef = mb * ((pa_rho2_p + pb_rho2) * f + pi_ab * fa);
            acc0 -= coef * dx0;
            acc1 -= coef * dx1;
            acc2 -= coef * dx2;
            work_p += mb * vr * f;
            preal h = PR(0.5) * pi_ab * vr * fa;
#if USE_AC
            h += conductivity_theta(alpha_tc_p, ta.y, tb.y, va.w, vb.w, rhobar) * fa * r;
#endif
            heat += mb * h;
            const preal wv = c_a + c_b - PR(3.0) * pmin(PR(0.0), vr / r);
            if (wv > vmax)
                vmax = wv;
        });
    dv[a * DIM] = (double)acc0;
    if (DIM > 1)
        dv[a * DIM + (DIM > 1 ? 1 : 0)] = (double)acc1;
    if (DIM > 2)
        dv[a * DIM + (DIM > 2 ? 2 : 0)] = (double)acc2;
    de[a] = (double)(pa_rho2 * work_p + heat);
    vsig[a] = (double)vmax;
}
