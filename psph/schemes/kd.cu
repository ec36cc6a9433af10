// KD: the classic kernel-derivative SPH equations (DESIGN.md section 1), the CUDA
// version of psph/schemes/kd.py (same names, order of operations and comments).
//
//     dv_a/dt = -sum_b m_b (p_a/rho_a^2 + p_b/rho_b^2 + Pi_ab) grad_a W_ab
//     de_a/dt = (p_a/rho_a^2) sum_b m_b v_ab . grad_a W_ab
//               + sum_b m_b (Pi_ab v_ab / 2 + Theta_ab r_ab / r) . grad_a W_ab
//
// with grad_a W_ab = f(r) r_ab, f = dW/dr / r, r_ab = r_a - r_b, v_ab = v_a - v_b.
// ADAPTIVE (h_mode = adaptive, psph/schemes/kd.py): per-particle H_a, HZ = (H, zeta,
// 1 / H, sigma / H^(d+2)) (common.cuh, support_of),
// pairs r < max(H_a, H_b) (the walk's radius H is the search radius), the force with
// the grad-h gradients G_a(ab) = grad W_ab(H_a) + zeta_a grad W~_ab(H_a), AV and AC with
// the mean gradient and Hbar = (H_a + H_b) / 2.
// Thread t: sorted particle t (see common.cuh); results go to ParticleSet index order[t].
// The velocity and thermodynamic records of b are read only for pairs inside H (the
// order of the vr sum is the numba loop's, it is only formed later).
#include "common.cuh"

extern "C" __global__ void rhs_kd(i64 n, i64 n_owned, const i64* __restrict__ order,
                                  const unsigned char* __restrict__ kind,
                                  const Vec4* __restrict__ P, const Vec4* __restrict__ V,
                                  const Vec4* __restrict__ T, const int* __restrict__ scell,
                                  const int2* __restrict__ ranges, real H, real normf,
                                  real alpha, real beta, real eps, real alpha_tc,
                                  const Vec4* __restrict__ HZ, real sigma,
                                  const int* __restrict__ lists,
                                  const int* __restrict__ lcount, int K,
                                  const real* __restrict__ AS,
                                  double* __restrict__ dv, double* __restrict__ de,
                                  double* __restrict__ vsig)
{
    // Fill dv, de and the signal speed vsig of owned FLUID particles (0 for FROZEN).
    // ``normf`` = sigma / H^(d+2). With OWN_AV the AV and AC terms use the kernel
    // gradient kernel_f_av (the positive base kernel CkO2). AV_SWITCH: Pi_ab times
    // (s_a + s_b) / 2, AS = the sorted switch factors av_s. Adaptive: the neighbour
    // lists of density_adaptive where complete (K > 0, see common.cuh). No early
    // return: every lane of a warp takes part in the neighbour walk.
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    const i64 i = t < n ? order[t] : n_owned;
    const bool owned = i < n_owned;
    const bool active = owned && kind[i] != FROZEN;
    const preal H2 = PR(H * H);
    const preal inv_H = PR(R(1.0) / H);
    const Vec4 pa = active ? P[t] : Vec4{};
    const Vec4 va = active ? V[t] : Vec4{};
    const Vec4 ta = active ? T[t] : Vec4{};   // rho, p, c, p / rho^2
    const real pa_rho2 = ta.w;             // per particle: real
    const preal pa_rho2_p = PR(pa_rho2);   // in the pair terms
    // the pair arithmetic's copies of the run's constants (the same values unless mixed)
    const preal normf_p = PR(normf), alpha_p = PR(alpha), beta_p = PR(beta), eps_p = PR(eps);
    const preal alpha_tc_p = PR(alpha_tc), rho_a = PR(ta.x), c_a = PR(ta.z);
    real acc0 = R(0.0);
    real acc1 = R(0.0);
    real acc2 = R(0.0);
    real work_p = R(0.0);   // sum_b m_b v_ab . grad W
    real heat = R(0.0);     // AV and AC heating
    real vmax = ta.z;
#if AV_SWITCH
    const preal sw_a = active ? PR(AS[t]) : PR(0.0);   // switch factor s_a
#endif
#if ADAPTIVE
    const Vec4 hza = active ? HZ[t] : Vec4{R(1.0), R(0.0), R(1.0), R(0.0)};
    const preal Ha = PR(hza.x);
    const preal za = PR(hza.y);
    const Support sa = support_of(hza);
#endif
    const int2* rr = ranges + (active ? (i64)scell[t] * NROWS : 0);
    for_each_pair<false>(active, t, pa, P, rr, lists, lcount, K, n, H2,
        [&](int j, const Vec4& pb, preal dx0, preal dx1, preal dx2, preal r2) {
#if ADAPTIVE
            const Vec4 hzb = HZ[j];
            const preal Hb = PR(hzb.x);
            const preal hm = Ha > Hb ? Ha : Hb;
            if (r2 >= hm * hm)
                return;
#endif
            const Vec4 vb = V[j];
            const Vec4 tb = T[j];
            const preal mb = PR(pb.w);
            const preal rho_b = PR(tb.x), c_b = PR(tb.z), pb_rho2 = PR(tb.w);
            const preal vr = pair_vr(va, vb, dx0, dx1, dx2);
            const preal r = psqrt(r2);
#if ADAPTIVE
            const preal rhobar = PR(0.5) * (rho_a + rho_b);
            const Support sb = support_of(hzb);
            const preal fha = kernel_f_s(r, sa);
            const preal fhb = kernel_f_s(r, sb);
#if HIGH_ORDER
            const preal fba = kernel_f_s_base(r, sa);
            const preal fbb = kernel_f_s_base(r, sb);
#else
            const preal fba = fha;
            const preal fbb = fhb;
#endif
            const preal f = fha + za * fba;          // G_a(ab) / r_ab
            const preal fb_ = fhb + PR(hzb.y) * fbb; // G_b(ab) / r_ab
#if OWN_AV
            const preal fa = PR(0.5) * (fba + fbb);
#else
            const preal fa = PR(0.5) * (fha + fhb);
#endif
            preal pi_ab = PR(0.0);
#if USE_AV
            pi_ab = viscosity_pi(vr, r2, PR(0.5) * (Ha + Hb), eps_p, alpha_p, beta_p,
                                 PR(0.5) * (c_a + c_b), rhobar);
#if AV_SWITCH
            pi_ab *= PR(0.5) * (sw_a + PR(AS[j]));
#endif
#endif
            const preal coef = mb * (pa_rho2_p * f + pb_rho2 * fb_ + pi_ab * fa);
#else
            const preal f = kernel_f(r * inv_H) * normf_p;
            const preal rhobar = PR(0.5) * (rho_a + rho_b);
            preal pi_ab = PR(0.0);
#if USE_AV
            pi_ab = viscosity_pi(vr, r2, PR(H), eps_p, alpha_p, beta_p, PR(0.5) * (c_a + c_b),
                                 rhobar);
#if AV_SWITCH
            pi_ab *= PR(0.5) * (sw_a + PR(AS[j]));
#endif
#endif
#if OWN_AV
            const preal fa = kernel_f_av(r * inv_H) * normf_p;
#else
            const preal fa = f;
#endif
            const preal coef = mb * ((pa_rho2_p + pb_rho2) * f + pi_ab * fa);
#endif
            acc0 -= coef * dx0;
            acc1 -= coef * dx1;
            acc2 -= coef * dx2;
            work_p += mb * vr * f;
            // v_ab . grad W = f vr ;  (r_ab / r) . grad W = f r
            preal h = PR(0.5) * pi_ab * vr * fa;
#if USE_AC
            h += conductivity_theta(alpha_tc_p, ta.y, tb.y, va.w, vb.w, rhobar) * fa * r;
#endif
            heat += mb * h;
            const preal w = c_a + c_b - PR(3.0) * pmin(PR(0.0), vr / r);
            if (w > vmax)
                vmax = w;
        });
    if (!owned)
        return;
    if (!active) {  // FROZEN
        acc0 = acc1 = acc2 = work_p = heat = vmax = R(0.0);
    }
    dv[i * DIM] = (double)acc0;
    if (DIM > 1)
        dv[i * DIM + (DIM > 1 ? 1 : 0)] = (double)acc1;
    if (DIM > 2)
        dv[i * DIM + (DIM > 2 ? 2 : 0)] = (double)acc2;
    de[i] = (double)(pa_rho2 * work_p + heat);
    vsig[i] = (double)vmax;
}
