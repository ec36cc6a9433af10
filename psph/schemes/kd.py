"""KD: the classic kernel-derivative SPH equations (DESIGN.md section 1).

    dv_a/dt = -sum_b m_b (p_a/rho_a^2 + p_b/rho_b^2 + Pi_ab) grad_a W_ab
    de_a/dt = (p_a/rho_a^2) sum_b m_b v_ab . grad_a W_ab
              + sum_b m_b (Pi_ab v_ab / 2 + Theta_ab r_ab / r) . grad_a W_ab

with grad_a W_ab = f(r) r_ab, f = dW/dr / r, r_ab = r_a - r_b, v_ab = v_a - v_b. The pair
force is antisymmetric in a and b bit for bit (every factor is a commutative sum or
product of the pair's values), so momentum is conserved to the rounding of the sums.
"""
import numpy as np
from numba import njit, prange

from .common import FROZEN, conductivity_theta, kernel_f, viscosity_pi

NAME = "KD"
HALO_FIELDS = ("rho", "p", "c")


@njit(parallel=True, cache=True)
def rhs(n_owned, x, v, e, rho, p, c, kind, me,
        xs, vs, es, ms, rhos, ps, cs, lo, hi,
        H, n, gc, normf, use_av, alpha, beta, eps, use_ac, alpha_tc, gc_av, own_av,
        dv, de, vsig):
    """Fill dv, de and the signal speed vsig of owned FLUID particles (0 for FROZEN).
    ``normf`` = sigma / H^(d+2). With ``own_av`` the AV and AC terms use the kernel
    gradient of ``gc_av`` (the positive base kernel CkO2) instead of the kernel's own."""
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
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if j == me[i]:
                    continue
                dx0 = x[i, 0] - xs[j, 0]
                dv0 = v[i, 0] - vs[j, 0]
                r2 = dx0 * dx0
                vr = dx0 * dv0
                dx1 = 0.0
                dx2 = 0.0
                if dim > 1:
                    dx1 = x[i, 1] - xs[j, 1]
                    r2 += dx1 * dx1
                    vr += dx1 * (v[i, 1] - vs[j, 1])
                if dim > 2:
                    dx2 = x[i, 2] - xs[j, 2]
                    r2 += dx2 * dx2
                    vr += dx2 * (v[i, 2] - vs[j, 2])
                if r2 >= H2 or r2 == 0.0:
                    continue
                r = np.sqrt(r2)
                f = kernel_f(r * inv_H, n, gc) * normf
                rhobar = 0.5 * (rho[i] + rhos[j])
                pi_ab = 0.0
                if use_av:
                    pi_ab = viscosity_pi(vr, r2, H, eps, alpha, beta, 0.5 * (c[i] + cs[j]), rhobar)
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
