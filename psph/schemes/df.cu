// DF: the derivative-free scheme (DESIGN.md section 1), the CUDA version of
// psph/schemes/df.py (same names, order of operations and comments).
//
// Pressure gradient and velocity divergence use the kernel itself and differences,
// normalised by the neighbour sum without the self term, S_a = rho_a - m_a W_aa:
//
//     dv_a/dt = -d sum_{b!=a} m_b (p_a - p_b) r_ab W_ab / (S_a rho_b r^2)
//               - sum_b m_b Pi_ab grad_a W_ab
//     de_a/dt = -d (p_a / S_a) sum_{b!=a} (m_b / rho_b) (v_ab . r_ab / r^2) W_ab
//               + sum_b m_b (Pi_ab v_ab / 2 + Theta_ab r_ab / r) . grad_a W_ab
//
// Regularisations (both off when 0): eps_df replaces r^2 by r^2 + eps_df H^2 in the DF
// denominators; s_floor floors S_a at s_floor * rho_a. DF_MOMENT (df_norm = moment)
// replaces S_a by the moment sum M_a = rho_a sum_{b!=a} (m_b / rho_b) W_ab r^2 /
// (r^2 + eps_df H^2). The AV and AC terms use the gradient kernel_f_av (gc_av). A pair
// at exactly the same position has r_ab = 0 and contributes nothing.
// ADAPTIVE (h_mode = adaptive): gather form, the DF sums of a over r < H_a with W(H_a)
// and S_a = rho_a - m_a W_aa(H_a); AV and AC over r < max(H_a, H_b) with the mean
// gradient and Hbar (the walk's radius H is the search radius). A particle with no
// neighbour in its DF sums feels no DF force (S_a = 0). AV_SWITCH: Pi_ab times
// (s_a + s_b) / 2 (as KD), AS = the sorted switch factors av_s.
// use_guard (adaptive): guard[i] = the density guard's flag of owned particle i
// (density_adaptive): a flagged particle falls back, with the base kernel's gradient.
// Thread t: sorted particle t (see common.cuh); results go to ParticleSet index order[t].
#include "common.cuh"

extern "C" __global__ void rhs_df(i64 n, i64 n_owned, const i64* __restrict__ order,
                                  const unsigned char* __restrict__ kind,
                                  const Vec4* __restrict__ P, const Vec4* __restrict__ V,
                                  const Vec4* __restrict__ T, const int* __restrict__ scell,
                                  const int2* __restrict__ ranges, real H, real normw,
                                  real normf, real w0, real alpha, real beta, real eps,
                                  real alpha_tc, real eps_df, real s_floor,
                                  const Vec4* __restrict__ HZ, real sigma, real kd_jump,
                                  real kd_s, const int* __restrict__ lists,
                                  const int* __restrict__ lcount, int K,
                                  const real* __restrict__ AS,
                                  const unsigned char* __restrict__ guard, int use_guard,
                                  unsigned char* __restrict__ fallback,
                                  double* __restrict__ dv, double* __restrict__ de,
                                  double* __restrict__ vsig, double* __restrict__ S)
{
    // Fill dv, de, vsig and S of owned FLUID particles. ``normw`` = sigma / H^d,
    // ``normf`` = sigma / H^(d+2), ``w0`` = W(0). Adaptive: the neighbour lists of
    // density_adaptive where complete (K > 0, see common.cuh). No early return: every
    // lane of a warp takes part in the neighbour walk (the fallback's second walk:
    // only the lanes that fall back).
    const i64 t = blockIdx.x * (i64)blockDim.x + threadIdx.x;
    const i64 i = t < n ? order[t] : n_owned;
    const bool owned = i < n_owned;
    const bool active = owned && kind[i] != FROZEN;
    const Vec4 pa = owned ? P[t] : Vec4{};
    const Vec4 va = owned ? V[t] : Vec4{};
    const Vec4 ta = owned ? T[t] : Vec4{};   // rho, p, c, p / rho^2
    const preal H2 = PR(H * H);
#if ADAPTIVE
    const Vec4 hza = owned ? HZ[t] : Vec4{R(1.0), R(0.0), R(1.0), R(0.0)};
    const real Ha = hza.x;
    const preal Ha_p = PR(Ha);
    const Support sa = support_of(hza);   // HZ = (H, zeta, 1 / H, sigma / H^(d+2))
    const real inv_Ha = R(1.0) / Ha;
    real normw_a = sigma;
    for (int k = 0; k < DIM; ++k)
        normw_a *= inv_Ha;
    const real soft_a = eps_df * Ha * Ha;
    real Sa = ta.x - pa.w * R(KERNEL_Q0) * normw_a;
#else
    const real inv_Ha = R(1.0) / H;
    const real normw_a = normw;
    const real soft_a = eps_df * (H * H);
    real Sa = ta.x - pa.w * w0;
#endif
    // the pair arithmetic's copies (the same values unless mixed)
    const preal inv_Ha_p = PR(inv_Ha), normw_a_p = PR(normw_a), soft_a_p = PR(soft_a);
    const preal normf_p = PR(normf), alpha_p = PR(alpha), beta_p = PR(beta), eps_p = PR(eps);
    const preal alpha_tc_p = PR(alpha_tc), rho_a = PR(ta.x), c_a = PR(ta.z);
    int nnb = 0;         // neighbours in the DF sums (0: isolated)
    real p_lo = ta.y, p_hi = ta.y;  // pressure range of the neighbourhood
    const real pa_rho2 = ta.w;
    const preal pa_rho2_p = PR(pa_rho2);   // in the fallback's pair terms
    real g0 = R(0.0);    // sum m_b (p_a - p_b) r_ab W / (rho_b r^2)
    real g1 = R(0.0);
    real g2 = R(0.0);
    real a0 = R(0.0);    // AV: -sum m_b Pi grad W
    real a1 = R(0.0);
    real a2 = R(0.0);
    real div = R(0.0);   // sum (m_b / rho_b) (v_ab . r_ab / r^2) W
    real msum = R(0.0);  // sum (m_b / rho_b) W r^2 / (r^2 + eps_df H^2), for DF_MOMENT
    real heat = R(0.0);
    real vmax = ta.z;
#if AV_SWITCH
    const preal sw_a = active ? PR(AS[t]) : PR(0.0);   // switch factor s_a
#endif
    const int2* rr = ranges + (active ? (i64)scell[t] * NROWS : 0);
    for_each_pair<false>(active, t, pa, P, rr, lists, lcount, K, n, H2,
        [&](int j, const Vec4& pb, preal dx0, preal dx1, preal dx2, preal r2) {
#if ADAPTIVE
            const Vec4 hzb = HZ[j];
            const preal Hb = PR(hzb.x);
            const preal hm = Ha_p > Hb ? Ha_p : Hb;
            if (r2 >= hm * hm)
                return;
#else
            const preal Ha_p = PR(H), Hb = PR(H);
#endif
            const Vec4 vb = V[j];
            const Vec4 tb = T[j];
            const preal mb = PR(pb.w);
            const preal rho_b = PR(tb.x), c_b = PR(tb.z);
            const preal vr = pair_vr(va, vb, dx0, dx1, dx2);
            const preal r = psqrt(r2);
            const preal q = r * inv_Ha_p;
            if (q < PR(1.0)) {  // gather: the DF sums over r < H_a
                ++nnb;
                const preal wr = kernel_w(q) * normw_a_p / (rho_b * (r2 + soft_a_p));
                const preal gp = mb * PR(ta.y - tb.y) * wr;
                g0 += gp * dx0;
                g1 += gp * dx1;
                g2 += gp * dx2;
                div += mb * vr * wr;
                msum += mb * wr * r2;
            }
            p_lo = tb.y < p_lo ? tb.y : p_lo;
            p_hi = tb.y > p_hi ? tb.y : p_hi;
#if USE_AV || USE_AC
#if ADAPTIVE
            const Support sb = support_of(hzb);
            const preal f = PR(0.5) * (kernel_f_s_av(r, sa) + kernel_f_s_av(r, sb));
#else
            const preal f = kernel_f_av(q) * normf_p;
#endif
            const preal rhobar = PR(0.5) * (rho_a + rho_b);
            preal h = PR(0.0);
#if USE_AV
            preal pi_ab = viscosity_pi(vr, r2, PR(0.5) * (Ha_p + Hb), eps_p, alpha_p, beta_p,
                                       PR(0.5) * (c_a + c_b), rhobar);
#if AV_SWITCH
            pi_ab *= PR(0.5) * (sw_a + PR(AS[j]));
#endif
            const preal coef = mb * pi_ab * f;
            a0 -= coef * dx0;
            a1 -= coef * dx1;
            a2 -= coef * dx2;
            h += PR(0.5) * pi_ab * vr * f;
#endif
#if USE_AC
            h += conductivity_theta(alpha_tc_p, ta.y, tb.y, va.w, vb.w, rhobar) * f * r;
#endif
            heat += mb * h;
#endif
            const preal w = c_a + c_b - PR(3.0) * pmin(PR(0.0), vr / r);
            if (w > vmax)
                vmax = w;
        });
    const bool guarded = use_guard && active && guard[i] != 0;
    const bool fall = nnb > 0 && (guarded || (kd_jump > R(0.0) && p_hi > kd_jump * p_lo)
                                  || (kd_s > R(0.0) && Sa < kd_s * ta.x));
    // a discontinuity or a deficient neighbourhood: the KD form (psph/schemes/df.py),
    // from a second walk over the neighbours of the particles that fall back
    real k0 = R(0.0);    // sum m_b (p_a/rho_a^2 + p_b/rho_b^2) grad W
    real k1 = R(0.0);
    real k2 = R(0.0);
    real kwork = R(0.0); // sum m_b v_ab . grad W
    for_each_pair<false>(active && fall, t, pa, P, rr, lists, lcount, K, n, H2,
        [&](int j, const Vec4& pb, preal dx0, preal dx1, preal dx2, preal r2) {
#if ADAPTIVE
            const Vec4 hzb = HZ[j];
            const preal hm = Ha_p > PR(hzb.x) ? Ha_p : PR(hzb.x);
            if (r2 >= hm * hm)
                return;
            const preal r = psqrt(r2);
            const Support sb = support_of(hzb);
            const preal fk = guarded  // the guard: the base kernel's gradient
                ? PR(0.5) * (kernel_f_s_base(r, sa) + kernel_f_s_base(r, sb))
                : PR(0.5) * (kernel_f_s(r, sa) + kernel_f_s(r, sb));
#else
            const preal fk = kernel_f(psqrt(r2) * inv_Ha_p) * normf_p;
#endif
            const Vec4 vb = V[j];
            const Vec4 tb = T[j];
            const preal mb = PR(pb.w);
            const preal vr = pair_vr(va, vb, dx0, dx1, dx2);
            const preal ck = mb * (pa_rho2_p + PR(tb.w)) * fk;
            k0 += ck * dx0;
            k1 += ck * dx1;
            k2 += ck * dx2;
            kwork += mb * vr * fk;
        });
    if (!owned)
        return;
    if (!active) {  // FROZEN: S = rho - m W(0) only
        S[i] = (double)Sa;
        for (int a = 0; a < DIM; ++a)
            dv[i * DIM + a] = 0.0;
        de[i] = 0.0;
        vsig[i] = 0.0;
        return;
    }
    fallback[i] = 0;
    if (fall) {
        fallback[i] = 1;
        dv[i * DIM] = (double)(-k0 + a0);
        if (DIM > 1)
            dv[i * DIM + (DIM > 1 ? 1 : 0)] = (double)(-k1 + a1);
        if (DIM > 2)
            dv[i * DIM + (DIM > 2 ? 2 : 0)] = (double)(-k2 + a2);
        de[i] = (double)(pa_rho2 * kwork + heat);
        vsig[i] = (double)vmax;
        S[i] = (double)Sa;
        return;
    }
#if DF_MOMENT
    Sa = ta.x * msum;
#endif
    if (s_floor > R(0.0) && Sa < s_floor * ta.x)
        Sa = s_floor * ta.x;
    // no neighbour within H_a (alone in vacuum): no DF force (not a test on S_a: an
    // isolated particle's rho - m W(0) is rounding noise, 1e-7 rho in float32)
    if (nnb == 0)
        Sa = R(0.0);
    S[i] = (double)Sa;
    const real fac = (Sa != R(0.0)) ? R(DIM) / Sa : R(0.0);
    dv[i * DIM] = (double)(-fac * g0 + a0);
    if (DIM > 1)
        dv[i * DIM + (DIM > 1 ? 1 : 0)] = (double)(-fac * g1 + a1);
    if (DIM > 2)
        dv[i * DIM + (DIM > 2 ? 2 : 0)] = (double)(-fac * g2 + a2);
    de[i] = (double)(-fac * ta.y * div + heat);
    vsig[i] = (double)vmax;
}
