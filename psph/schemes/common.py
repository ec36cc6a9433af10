"""Pair functions shared by the schemes (numba, CPU), and the density summation.

Kernel evaluation in the stable form of :mod:`psph.kernels`:
    W(q)      = sigma (1 - q)^n Q(q) / H^d
    dW/dr / r = sigma (1 - q)^(n-1) G(q) / H^(d+2)     (grad_a W_ab = that * r_ab)
The loops multiply by sigma / H^d (or / H^(d+2)) once per particle, not per pair.

numba's on-disk cache (cache=True) keys a function on its own file only: after editing
this file, delete the cached kd/df entries (``find psph -name '*.nb[ic]' -delete``) or
they keep the old inlined pair functions.

Neighbours come as ranges ``lo[i, k] <= j < hi[i, k]`` into the arrays sorted by cell
(suffix ``s``: ``xs``, ``ms``, ...); ``me[i]`` is particle i's own sorted index.
"""
import numpy as np
from numba import njit, prange

FROZEN = 1  # psph.particles.FROZEN; numba needs it as a global constant here


@njit(cache=True, inline="always")
def kernel_w(q, n, qc):
    """sigma^-1 H^d W: (1 - q)^n Q(q), Q's coefficients lowest power first."""
    m = qc.shape[0]
    poly = qc[m - 1]
    for k in range(m - 2, -1, -1):
        poly = poly * q + qc[k]
    t = 1.0 - q
    tn = 1.0
    for _ in range(n):
        tn *= t
    return tn * poly


@njit(cache=True, inline="always")
def kernel_f(q, n, gc):
    """sigma^-1 H^(d+2) dW/dr / r: (1 - q)^(n-1) G(q)."""
    m = gc.shape[0]
    poly = gc[m - 1]
    for k in range(m - 2, -1, -1):
        poly = poly * q + gc[k]
    t = 1.0 - q
    tn = 1.0
    for _ in range(n - 1):
        tn *= t
    return tn * poly


@njit(cache=True, inline="always")
def viscosity_pi(vr, r2, H, eps, alpha, beta, cbar, rhobar):
    """Pi_ab = (-alpha cbar mu + beta mu^2) / rhobar for approaching pairs (v_ab.r_ab < 0),
    mu_ab = H v_ab.r_ab / (r^2 + eps H^2); 0 for receding pairs."""
    if vr >= 0.0:
        return 0.0
    mu = H * vr / (r2 + eps * H * H)
    return (-alpha * cbar * mu + beta * mu * mu) / rhobar


@njit(cache=True, inline="always")
def conductivity_theta(alpha_tc, pa, pb, ea, eb, rhobar):
    """Theta_ab = alpha_tc vsig (e_a - e_b) / rhobar, vsig = sqrt(|p_a - p_b| / rhobar)."""
    return alpha_tc * np.sqrt(abs(pa - pb) / rhobar) * (ea - eb) / rhobar


@njit(parallel=True, cache=True)
def density(n_owned, x, kind, xs, ms, lo, hi, H, n, qc, norm, rho):
    """rho_a = sum_b m_b W_ab over all neighbours, self term included, for owned FLUID
    particles; FROZEN particles keep their rho. ``norm`` = sigma / H^d."""
    dim = x.shape[1]
    H2 = H * H
    inv_H = 1.0 / H
    for i in prange(n_owned):
        if kind[i] == FROZEN:
            continue
        s = 0.0
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                r2 = 0.0
                for a in range(dim):
                    d = x[i, a] - xs[j, a]
                    r2 += d * d
                if r2 < H2:
                    s += ms[j] * kernel_w(np.sqrt(r2) * inv_H, n, qc)
        rho[i] = s * norm
