"""KD: the classic kernel-derivative SPH equations (DESIGN.md section 1).

    dv_a/dt = -sum_b m_b (p_a/rho_a^2 + p_b/rho_b^2 + Pi_ab) grad_a W_ab
    de_a/dt = (p_a/rho_a^2) sum_b m_b v_ab . grad_a W_ab
              + sum_b m_b (Pi_ab v_ab / 2 + Theta_ab r_ab / r) . grad_a W_ab

with grad_a W_ab = f(r) r_ab, f = dW/dr / r, r_ab = r_a - r_b, v_ab = v_a - v_b. The pair
force is antisymmetric in a and b bit for bit (every factor is a commutative sum or
product of the pair's values), so momentum is conserved to the rounding of the sums.

Adaptive support radii (h_mode = adaptive, DESIGN.md 1b): each particle has its own H_a
from the closure of :func:`psph.schemes.common.density_adaptive`, and the force is the
variational one with the grad-h factor zeta,

    G_a(ab) = grad_a W_ab(H_a) + zeta_a grad_a W~_ab(H_a)       (W~: the base kernel CkO2)
    dv_a/dt = -sum_b m_b [ p_a/rho_a^2 G_a(ab) + p_b/rho_b^2 G_b(ab) + Pi_ab Gbar_ab ]
    de_a/dt = p_a/rho_a^2 sum_b m_b v_ab . G_a(ab) + (AV, AC with Gbar_ab)

over pairs with r < max(H_a, H_b); G_b(ab) = -G_b(ba), so momentum and (in time-continuous
form) energy are conserved to rounding. The AV and AC use the symmetrised gradient
Gbar_ab = (grad W_ab(H_a) + grad W_ab(H_b)) / 2 (of the AV kernel, no zeta) and
mu_ab with Hbar = (H_a + H_b) / 2. For an O2 kernel G_a = grad W(H_a) / Omega_a.
"""
import numpy as np
from numba import njit, prange

from .common import (FROZEN, conductivity_theta, kernel_f, kernel_f_h, pair_geometry,
                     viscosity_pi)

NAME = "KD"
HALO_FIELDS = ("rho", "p", "c")
HALO_FIELDS_ADAPTIVE = ("rho", "p", "c", "H", "zeta")


@njit(parallel=True, cache=True)
def rhs(n_owned, x, v, e, rho, p, c, kind, me,
        xs, vs, es, ms, rhos, ps, cs, lo, hi,
        H, n, gc, normf, use_av, alpha, beta, eps, use_ac, alpha_tc, gc_av, own_av,
        adaptive, Ha_arr, zeta, Hs, zetas, sigma, gcb, high_order,
        av_switch, av_s, av_ss, dv, de, vsig):
    """Fill dv, de and the signal speed vsig of owned FLUID particles (0 for FROZEN).
    ``normf`` = sigma / H^(d+2). With ``own_av`` the AV and AC terms use the kernel
    gradient of ``gc_av`` (the positive base kernel CkO2) instead of the kernel's own.
    With ``adaptive`` the support radii are ``Ha_arr`` (ParticleSet order) and ``Hs``
    (sorted), with grad-h factors ``zeta`` / ``zetas`` and base-kernel gradient ``gcb``
    (module doc); H, normf are then unused. With ``av_switch`` the pair's viscosity is
    Pi_ab (s_a + s_b) / 2, s = ``av_s`` (ParticleSet order) / ``av_ss`` (sorted), the
    switch factors of :func:`psph.schemes.common.balsara_switch`."""
    dim = x.shape[1]
    H2 = H * H
    inv_H = 1.0 / H
    for i in prange(n_owned):
        for a in range(dim):
            dv[i, a] = 0.0
        de[i] = 0.0
        vsig[i] = 0.0
        if kind[i] == FROZEN:
            continue
        pa_rho2 = p[i] / (rho[i] * rho[i])
        acc0 = 0.0
        acc1 = 0.0
        acc2 = 0.0
        work_p = 0.0   # sum_b m_b v_ab . grad W
        heat = 0.0     # AV and AC heating
        vmax = c[i]
        Ha = Ha_arr[i]
        za = zeta[i]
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
                    rhobar = 0.5 * (rho[i] + rhos[j])
                    fha = kernel_f_h(r, Ha, sigma, n, gc, dim)
                    fhb = kernel_f_h(r, Hb, sigma, n, gc, dim)
                    fba = fha
                    fbb = fhb
                    if high_order:
                        fba = kernel_f_h(r, Ha, sigma, n, gcb, dim)
                        fbb = kernel_f_h(r, Hb, sigma, n, gcb, dim)
                    f = fha + za * fba                 # G_a(ab) / r_ab
                    fb_ = fhb + zetas[j] * fbb         # G_b(ab) / r_ab
                    if own_av:
                        fa = 0.5 * (fba + fbb)
                    else:
                        fa = 0.5 * (fha + fhb)
                    pi_ab = 0.0
                    if use_av:
                        pi_ab = viscosity_pi(vr, r2, 0.5 * (Ha + Hb), eps, alpha, beta,
                                             0.5 * (c[i] + cs[j]), rhobar)
                        if av_switch:
                            pi_ab *= 0.5 * (av_s[i] + av_ss[j])
                    coef = ms[j] * (pa_rho2 * f + ps[j] / (rhos[j] * rhos[j]) * fb_ + pi_ab * fa)
                else:
                    if r2 >= H2 or r2 == 0.0:
                        continue
                    r = np.sqrt(r2)
                    f = kernel_f(r * inv_H, n, gc) * normf
                    rhobar = 0.5 * (rho[i] + rhos[j])
                    pi_ab = 0.0
                    if use_av:
                        pi_ab = viscosity_pi(vr, r2, H, eps, alpha, beta, 0.5 * (c[i] + cs[j]), rhobar)
                        if av_switch:
                            pi_ab *= 0.5 * (av_s[i] + av_ss[j])
                    fa = f
                    if own_av:
                        fa = kernel_f(r * inv_H, n, gc_av) * normf
                    coef = ms[j] * ((pa_rho2 + ps[j] / (rhos[j] * rhos[j])) * f + pi_ab * fa)
                acc0 -= coef * dx0
                acc1 -= coef * dx1
                acc2 -= coef * dx2
                work_p += ms[j] * vr * f
                # v_ab . grad W = f vr ;  (r_ab / r) . grad W = f r
                h = 0.5 * pi_ab * vr * fa
                if use_ac:
                    h += conductivity_theta(alpha_tc, p[i], ps[j], e[i], es[j], rhobar) * fa * r
                heat += ms[j] * h
                w = c[i] + cs[j] - 3.0 * min(0.0, vr / r)
                if w > vmax:
                    vmax = w
        dv[i, 0] = acc0
        if dim > 1:
            dv[i, 1] = acc1
        if dim > 2:
            dv[i, 2] = acc2
        de[i] = pa_rho2 * work_p + heat
        vsig[i] = vmax
