"""DF: the derivative-free scheme (DESIGN.md section 1).

Pressure gradient and velocity divergence use the kernel itself and differences,
normalised by the neighbour sum without the self term, S_a = rho_a - m_a W_aa:

    dv_a/dt = -d sum_{b!=a} m_b (p_a - p_b) r_ab W_ab / (S_a rho_b r^2)
              - sum_b m_b Pi_ab grad_a W_ab
    de_a/dt = -d (p_a / S_a) sum_{b!=a} (m_b / rho_b) (v_ab . r_ab / r^2) W_ab
              + sum_b m_b (Pi_ab v_ab / 2 + Theta_ab r_ab / r) . grad_a W_ab

The factor d makes both estimates exact for linear fields on a lattice in every
dimension (the isotropic average of r_hat r_hat is I / d). DF conserves neither momentum
nor energy exactly.

Regularisations (both off by default): ``eps_df`` replaces r^2 by r^2 + eps_df H^2 in the
DF denominators (W / r^2 is singular as r -> 0, which lets close pairs clump);
``s_floor`` floors S_a at s_floor * rho_a. Softening alone breaks the exactness for
linear fields (the normalisation no longer matches the softened weights);
``df_norm = moment`` restores it for any eps_df by replacing S_a with the moment sum

    M_a = rho_a sum_{b!=a} (m_b / rho_b) W_ab r^2 / (r^2 + eps_df H^2)

(which equals S_a on a uniform lattice when eps_df = 0). A pair at exactly the same
position has r_ab = 0 and contributes nothing; a particle with no neighbour within H
(counted; S_a is set to 0) feels no DF force, while S_a <= 1e-6 rho_a with neighbours
(an order-6 kernel with too few neighbours) stops the run.

Fallback to the KD form, per particle and step (a posteriori limiting in its simplest
form, DESIGN.md 1c): where the pressure ratio among the particle's neighbours exceeds
``df_kd_jump`` (a strong shock or contact: DF's differences of p over a jump of 1e5 wreck
e) or S_a < ``df_kd_s`` rho_a (a deficient neighbourhood: vacuum edge, where 1/S_a
blows up), the particle's pressure force and p dV work are KD's,
-sum m_b (p_a/rho_a^2 + p_b/rho_b^2) grad W_ab and (p_a/rho_a^2) sum m_b v_ab . grad W_ab
(with the mean gradient of H_a and H_b in adaptive mode); AV and AC as for DF. The
fallback particles are counted (``fallback`` = 1) and reported as a fraction. A particle
whose density the guard took from the base kernel (config rho_guard, adaptive mode)
falls back too, with the base kernel's gradient in that KD form.

Adaptive support radii (h_mode = adaptive): gather form, every DF sum of particle a
uses W_ab(H_a) over r < H_a and S_a = rho_a - m_a W_aa(H_a) (still exact for linear
fields on a lattice, whatever H_a); the AV and AC terms use the symmetrised gradient
(grad W_ab(H_a) + grad W_ab(H_b)) / 2 and Hbar = (H_a + H_b) / 2 over r < max(H_a, H_b),
as in KD.
"""
import numpy as np
from numba import njit, prange

from .common import (FROZEN, conductivity_theta, kernel_f, kernel_f_h, kernel_w,
                     pair_geometry, viscosity_pi)

NAME = "DF"
HALO_FIELDS = ("rho", "p", "c")
HALO_FIELDS_ADAPTIVE = ("rho", "p", "c", "H")


@njit(parallel=True, cache=True)
def rhs(n_owned, x, v, e, rho, p, c, m, kind, me,
        xs, vs, es, ms, rhos, ps, cs, lo, hi,
        H, n, qc, gc, normw, normf, w0, use_av, alpha, beta, eps, use_ac, alpha_tc,
        eps_df, s_floor, moment_norm, gc_av, adaptive, Ha_arr, Hs, sigma,
        kd_jump, kd_s, guard, gcb, av_switch, av_s, av_ss, dv, de, vsig, S, fallback):
    """Fill dv, de, vsig and S of owned FLUID particles. ``normw`` = sigma / H^d,
    ``normf`` = sigma / H^(d+2), ``w0`` = W(0); ``gc_av`` is the kernel gradient used
    by the AV and AC terms (the kernel's own, or the positive base kernel CkO2).
    With ``adaptive`` the support radii are ``Ha_arr`` / ``Hs`` (sorted) and H, normw,
    normf, w0 are unused (module doc). Fallback to the KD form per particle (module
    doc): ``kd_jump`` (pressure ratio, 0: off) and ``kd_s`` (S_a / rho_a, 0: off);
    ``fallback[i]`` = 1 where it was used. ``guard`` (length n_owned, or 0: none): the
    density guard's flags (psph.schemes.common.density_adaptive): a flagged particle
    falls back too, with the base kernel's gradient ``gcb`` in its KD form.
    ``av_switch``: Pi_ab (s_a + s_b) / 2 (as KD)."""
    dim = x.shape[1]
    H2 = H * H
    inv_H = 1.0 / H
    soft = eps_df * H2
    for i in prange(n_owned):
        for a in range(dim):
            dv[i, a] = 0.0
        de[i] = 0.0
        vsig[i] = 0.0
        Ha = Ha_arr[i] if adaptive else H
        normw_a = normw
        inv_Ha = inv_H
        soft_a = soft
        if adaptive:
            inv_Ha = 1.0 / Ha
            normw_a = sigma
            for _ in range(dim):
                normw_a *= inv_Ha
            soft_a = eps_df * Ha * Ha
            S[i] = rho[i] - m[i] * qc[0] * normw_a
        else:
            S[i] = rho[i] - m[i] * w0
        if kind[i] == FROZEN:
            continue
        g0 = 0.0   # sum m_b (p_a - p_b) r_ab W / (rho_b r^2)
        g1 = 0.0
        g2 = 0.0
        a0 = 0.0   # AV: -sum m_b Pi grad W
        a1 = 0.0
        a2 = 0.0
        div = 0.0  # sum (m_b / rho_b) (v_ab . r_ab / r^2) W
        msum = 0.0  # sum (m_b / rho_b) W r^2 / (r^2 + eps_df H^2), for df_norm = moment
        heat = 0.0
        nnb = 0     # neighbours in the DF sums (0: isolated)
        p_lo = p[i]  # pressure range of the neighbourhood
        p_hi = p[i]
        pa_rho2 = p[i] / (rho[i] * rho[i])
        vmax = c[i]
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if j == me[i]:
                    continue
                dx0, dx1, dx2, r2, vr = pair_geometry(x, v, i, xs, vs, j, dim)
                Hb = H
                if adaptive:
                    Hb = Hs[j]
                    hm = max(Ha, Hb)
                    if r2 >= hm * hm or r2 == 0.0:
                        continue
                elif r2 >= H2 or r2 == 0.0:
                    continue
                r = np.sqrt(r2)
                q = r * inv_Ha
                if q < 1.0:  # gather: the DF sums over r < H_a
                    nnb += 1
                    wr = kernel_w(q, n, qc) * normw_a / (rhos[j] * (r2 + soft_a))
                    gp = ms[j] * (p[i] - ps[j]) * wr
                    g0 += gp * dx0
                    g1 += gp * dx1
                    g2 += gp * dx2
                    div += ms[j] * vr * wr
                    msum += ms[j] * wr * r2
                if ps[j] < p_lo:
                    p_lo = ps[j]
                if ps[j] > p_hi:
                    p_hi = ps[j]
                if use_av or use_ac:
                    if adaptive:
                        f = 0.5 * (kernel_f_h(r, Ha, sigma, n, gc_av, dim)
                                   + kernel_f_h(r, Hb, sigma, n, gc_av, dim))
                    else:
                        f = kernel_f(q, n, gc_av) * normf
                    rhobar = 0.5 * (rho[i] + rhos[j])
                    h = 0.0
                    if use_av:
                        pi_ab = viscosity_pi(vr, r2, 0.5 * (Ha + Hb), eps, alpha, beta,
                                             0.5 * (c[i] + cs[j]), rhobar)
                        if av_switch:
                            pi_ab *= 0.5 * (av_s[i] + av_ss[j])
                        coef = ms[j] * pi_ab * f
                        a0 -= coef * dx0
                        a1 -= coef * dx1
                        a2 -= coef * dx2
                        h += 0.5 * pi_ab * vr * f
                    if use_ac:
                        h += conductivity_theta(alpha_tc, p[i], ps[j], e[i], es[j], rhobar) * f * r
                    heat += ms[j] * h
                w = c[i] + cs[j] - 3.0 * min(0.0, vr / r)
                if w > vmax:
                    vmax = w
        Sa = S[i]
        fallback[i] = 0
        guarded = guard.shape[0] > 0 and guard[i] != 0
        if nnb > 0 and (guarded or (kd_jump > 0.0 and p_hi > kd_jump * p_lo)
                        or (kd_s > 0.0 and Sa < kd_s * rho[i])):
            # a discontinuity (pressure ratio within H_a above kd_jump) or a deficient
            # neighbourhood (free surface): the KD form for this particle and step, from
            # a second walk over its neighbours (rare: the first walk stays lean)
            fallback[i] = 1
            gk = gcb if guarded else gc  # the guard: the base kernel's gradient
            k0 = 0.0    # sum m_b (p_a/rho_a^2 + p_b/rho_b^2) grad W
            k1 = 0.0
            k2 = 0.0
            kwork = 0.0  # sum m_b v_ab . grad W
            for k in range(lo.shape[1]):
                for j in range(lo[i, k], hi[i, k]):
                    if j == me[i]:
                        continue
                    dx0, dx1, dx2, r2, vr = pair_geometry(x, v, i, xs, vs, j, dim)
                    if adaptive:
                        Hb = Hs[j]
                        hm = max(Ha, Hb)
                        if r2 >= hm * hm or r2 == 0.0:
                            continue
                        r = np.sqrt(r2)
                        fk = 0.5 * (kernel_f_h(r, Ha, sigma, n, gk, dim)
                                    + kernel_f_h(r, Hb, sigma, n, gk, dim))
                    else:
                        if r2 >= H2 or r2 == 0.0:
                            continue
                        fk = kernel_f(np.sqrt(r2) * inv_Ha, n, gc) * normf
                    ck = ms[j] * (pa_rho2 + ps[j] / (rhos[j] * rhos[j])) * fk
                    k0 += ck * dx0
                    k1 += ck * dx1
                    k2 += ck * dx2
                    kwork += ms[j] * vr * fk
            dv[i, 0] = -k0 + a0
            if dim > 1:
                dv[i, 1] = -k1 + a1
            if dim > 2:
                dv[i, 2] = -k2 + a2
            de[i] = pa_rho2 * kwork + heat
            vsig[i] = vmax
            continue
        if moment_norm:
            Sa = rho[i] * msum
        if s_floor > 0.0 and Sa < s_floor * rho[i]:
            Sa = s_floor * rho[i]
        # no neighbour within H_a (alone in vacuum): no DF force. (Not a test on S_a:
        # rho_a - m_a W(0) of an isolated particle is rounding noise, 1e-7 rho_a in float32.)
        if nnb == 0:
            Sa = 0.0
        S[i] = Sa
        fac = dim / Sa if Sa != 0.0 else 0.0
        dv[i, 0] = -fac * g0 + a0
        if dim > 1:
            dv[i, 1] = -fac * g1 + a1
        if dim > 2:
            dv[i, 2] = -fac * g2 + a2
        de[i] = -fac * p[i] * div + heat
        vsig[i] = vmax
