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
def pair_r2(x, i, xs, j):
    """|x_i - xs_j|^2, the components summed in axis order."""
    r2 = 0.0
    for a in range(x.shape[1]):
        d = x[i, a] - xs[j, a]
        r2 += d * d
    return r2


@njit(cache=True, inline="always")
def pair_geometry(x, v, i, xs, vs, j, dim):
    """(dx0, dx1, dx2, r^2, v_ab . r_ab) of owned particle i and sorted particle j,
    r_ab = r_a - r_b, v_ab = v_a - v_b; the unused components are 0. The one pair set-up
    of the KD and DF loops (same order of operations in every loop)."""
    dx0 = x[i, 0] - xs[j, 0]
    r2 = dx0 * dx0
    vr = dx0 * (v[i, 0] - vs[j, 0])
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
    return dx0, dx1, dx2, r2, vr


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


@njit(cache=True, inline="always")
def pair_curl(x, v, i, xs, vs, j, dim):
    """(v_ab . r_ab, (v_ab x r_ab)_x, _y, _z) of owned particle i and sorted particle j;
    in 2D only the z component (the others 0), in 1D all three 0. The pair term of the
    velocity divergence and curl estimates (:func:`velocity_gradients`)."""
    dx0 = x[i, 0] - xs[j, 0]
    dv0 = v[i, 0] - vs[j, 0]
    vr = dx0 * dv0
    k0 = 0.0
    k1 = 0.0
    k2 = 0.0
    if dim > 1:
        dx1 = x[i, 1] - xs[j, 1]
        dv1 = v[i, 1] - vs[j, 1]
        vr += dx1 * dv1
        k2 = dv0 * dx1 - dv1 * dx0
        if dim > 2:
            dx2 = x[i, 2] - xs[j, 2]
            dv2 = v[i, 2] - vs[j, 2]
            vr += dx2 * dv2
            k0 = dv1 * dx2 - dv2 * dx1
            k1 = dv2 * dx0 - dv0 * dx2
    return vr, k0, k1, k2


@njit(cache=True, inline="always")
def curl_norm(k0, k1, k2):
    """|(k0, k1, k2)|, the components summed in axis order."""
    return np.sqrt(k0 * k0 + k1 * k1 + k2 * k2)


@njit(parallel=True, cache=True)
def density(n_owned, x, kind, xs, ms, lo, hi, H, n, qc, norm, rho,
            grad, v, vs, gcb, normf, div, curl):
    """rho_a = sum_b m_b W_ab over all neighbours, self term included, for owned FLUID
    particles; FROZEN particles keep their rho. ``norm`` = sigma / H^d.

    With ``grad`` also the SPH velocity divergence and curl of the same pass, with the
    gradient of the positive base kernel CkO2 (``gcb``, ``normf`` = sigma / H^(d+2)):
        div v_a  = -(1 / rho_a) sum_b m_b v_ab . grad_a W~_ab
        curl v_a =  (1 / rho_a) sum_b m_b v_ab x grad_a W~_ab
    into ``div`` (signed) and ``curl`` (its magnitude) (the AV switch,
    :func:`balsara_switch`); FROZEN particles: 0."""
    H2 = H * H
    inv_H = 1.0 / H
    dim = x.shape[1]
    for i in prange(n_owned):
        if kind[i] == FROZEN:
            if grad:
                div[i] = 0.0
                curl[i] = 0.0
            continue
        s = 0.0
        sd = 0.0   # sum m f~ v_ab . r_ab
        c0 = 0.0   # sum m f~ v_ab x r_ab
        c1 = 0.0
        c2 = 0.0
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                r2 = pair_r2(x, i, xs, j)
                if r2 < H2:
                    q = np.sqrt(r2) * inv_H
                    s += ms[j] * kernel_w(q, n, qc)
                    if grad and r2 != 0.0:
                        vr, k0, k1, k2 = pair_curl(x, v, i, xs, vs, j, dim)
                        fm = ms[j] * kernel_f(q, n, gcb)
                        sd += fm * vr
                        c0 += fm * k0
                        c1 += fm * k1
                        c2 += fm * k2
        rho[i] = s * norm
        if grad:
            g = normf / rho[i]
            div[i] = -sd * g
            curl[i] = curl_norm(c0, c1, c2) * g


def balsara_switch(xp, div, curl, c, H, eps, s_min, out):
    """The per-particle AV switch factor s_a of av_switch = balsara (Balsara 1995,
    J. Comput. Phys. 121, 357), elementwise (numpy or cupy ``xp``: the same operations,
    so the same values on both backends):
        f_a = |div v_a| / (|div v_a| + |curl v_a| + eps c_a / H_a),  s_a = max(f_a, s_min)
    (s_min = alpha_min / alpha); 0 <= f_a < 1: f -> 1 for pure compression, 0 for pure
    rotation and for a uniform state. The pair's viscosity is Pi_ab (s_a + s_b) / 2, so
    alpha_ab = alpha (s_a + s_b) / 2 lies in [alpha_min, alpha]. Writes ``out``."""
    a = xp.abs(div)
    den = a + curl + eps * c / H
    f = a / xp.where(den > 0.0, den, 1.0)  # den = 0 only where a = 0 (c = 0: cold gas)
    out[...] = xp.maximum(f, s_min)
    return out


@njit(cache=True, inline="always")
def kernel_f_h(r, h, sigma, n, gc, dim):
    """dW/dr / r of support h at distance r (0 for r >= h): sigma (1 - q)^(n-1) G(q) / h^(d+2)."""
    if r >= h:
        return 0.0
    inv = 1.0 / h
    nf = sigma * inv * inv
    for _ in range(dim):
        nf *= inv
    return kernel_f(r * inv, n, gc) * nf


# status codes of density_adaptive, per particle
H_OK = 0
H_NEEDS_WIDER = 1   # the closure's root lies beyond the search radius h_search
H_NO_CONVERGENCE = 2


@njit(parallel=True, cache=True)
def density_adaptive(n_owned, x, kind, m, xs, ms, lo, hi, sigma, n, qc, gc, qcb, gcb,
                     high_order, eta_d, tol, max_iter, h_search, grow, H, rho, zeta, status,
                     iters, guard_frac, guard, grad, v, vs, div, curl):
    """Adaptive support radius (h_mode = adaptive), density and grad-h factor of owned
    FLUID particles (FROZEN ones keep H, rho; zeta = 0).

    Closure (DESIGN.md 1b), solved with the positive base kernel W~ = CkO2 so that it
    has exactly one root: F(h) = rho~(h) h^d - m_a eta^d = sigma sum_b m_b w~(r/h)
    - m_a eta^d, increasing in h. Newton, F'(h) = -(sigma / h) sum_b m_b q^2 g~(q)
    (g = H^(d+2) sigma^-1 dW/dr / r), with a bisection safeguard inside the bracket
    [lo, hi] of the signs seen; starts from H[i] (last step's value, or the driver's
    prediction); once the Newton step s from the h of the last sums is below tol h it
    accepts H_a = h + s (the root to O(s^2): the H_a of successive evaluations then
    carry no noise of size tol, so the driver's secant predicts them, h_predict) with
    rho_a and the guard's base density moved to it to first order (d rho / d h =
    -(sigma / h^(d+1)) sum m (d w + q^2 g) from the same sums; zeta_a and div v,
    curl v stay those of h). The bracket's top is
    min(grow H_a, h_search) (grow <= 0: h_search, the radius the grid and halos
    cover): a root beyond it sets status H_NEEDS_WIDER (the driver widens the search
    and repeats). The per-particle top bounds every H_a this evaluation can give, so
    the GPU backend's neighbour lists (r < max(top_a, top_b)) hold every pair.

    rho_a = sum m_b W_ab(H_a) with the run's kernel (high order or not), and the
    grad-h factor of the variational KD force (H_a depends on x through rho~_a):
        zeta_a = sum_b m_b (d w(q) + q^2 g(q)) / T~,   T~ = -sum_b m_b q^2 g~(q)
    so that grad_a rho_a + (d rho_a / d H_a) grad_a H_a = sum_b m_b [grad W_ab(H_a) +
    zeta_a grad W~_ab(H_a)]; for an O2 kernel 1 + zeta_a = 1 / Omega_a (Springel &
    Hernquist 2002; Price 2012 eq. 93). ``iters`` counts the sums formed.

    With ``grad`` also div v_a and |curl v_a| (as :func:`density`) with the base kernel's
    gradient at the accepted H_a, formed in the same passes as the closure's sums.

    Guard (``guard_frac`` > 0, high-order kernels; config rho_guard): where the run's
    kernel gives rho_a < guard_frac rho~_a (its negative lobe outweighs its centre: a
    sparse neighbourhood at a vacuum edge), rho_a and zeta_a are the base kernel's (as
    in a run with the base kernel) and ``guard[i]`` = 1
    (the DF rhs then takes the KD form with the base kernel for that particle);
    ``guard`` of length 0: not written."""
    dim = x.shape[1]
    for i in prange(n_owned):
        status[i] = H_OK
        iters[i] = 0
        if guard.shape[0]:
            guard[i] = 0
        if kind[i] == FROZEN:
            zeta[i] = 0.0
            if grad:
                div[i] = 0.0
                curl[i] = 0.0
            continue
        target = m[i] * eta_d
        top = min(grow * H[i], h_search) if grow > 0.0 else h_search
        h = min(H[i], top)
        b_lo = 0.0
        b_hi = top
        hi_seen = False
        done = False
        sw = 0.0
        swh = 0.0
        tq = 0.0
        th = 0.0
        sd = 0.0
        c0 = 0.0
        c1 = 0.0
        c2 = 0.0
        s_acc = 0.0  # the accepted Newton step (H_a = h + s_acc)
        for it in range(max_iter):
            iters[i] = it + 1
            h2 = h * h
            inv_h = 1.0 / h
            sw = 0.0    # sum m w~(q)
            tq = 0.0    # -sum m q^2 g~(q)
            swh = 0.0   # sum m w(q), run's kernel
            th = 0.0    # sum m (d w(q) + q^2 g(q)), run's kernel
            sd = 0.0    # grad: sum m g~ v_ab . r_ab
            c0 = 0.0    # grad: sum m g~ v_ab x r_ab
            c1 = 0.0
            c2 = 0.0
            for k in range(lo.shape[1]):
                for j in range(lo[i, k], hi[i, k]):
                    r2 = pair_r2(x, i, xs, j)
                    if r2 < h2:
                        q = np.sqrt(r2) * inv_h
                        wb = kernel_w(q, n, qcb)
                        gb = kernel_f(q, n, gcb)
                        sw += ms[j] * wb
                        tq -= ms[j] * q * q * gb
                        if grad and r2 != 0.0:
                            vr, k0, k1, k2 = pair_curl(x, v, i, xs, vs, j, dim)
                            fm = ms[j] * gb
                            sd += fm * vr
                            c0 += fm * k0
                            c1 += fm * k1
                            c2 += fm * k2
                        if high_order:
                            wh = kernel_w(q, n, qc)
                            gh = kernel_f(q, n, gc)
                            swh += ms[j] * wh
                            th += ms[j] * (dim * wh + q * q * gh)
            F = sigma * sw - target
            if F < 0.0:
                b_lo = h
            else:
                b_hi = h
                hi_seen = True
            if tq > 0.0:
                step = -F * h / (sigma * tq)
            else:  # no neighbour inside h: grow
                step = h
            if abs(step) < tol * h:
                done = True
                if b_lo < h + step < b_hi:
                    s_acc = step
                break
            hn = h + step
            if not (b_lo < hn < b_hi):
                if hi_seen:
                    hn = 0.5 * (b_lo + b_hi)
                elif h >= top:
                    break  # F < 0 at the bracket top: the root lies beyond
                else:
                    hn = top if hn >= b_hi else 0.5 * (b_lo + h)
            h = hn
        if not done:
            status[i] = H_NEEDS_WIDER if (not hi_seen and h >= top) else H_NO_CONVERGENCE
        if not high_order or (guard_frac > 0.0 and swh < guard_frac * sw):
            if high_order and guard.shape[0]:
                guard[i] = 1
            swh = sw
            th = dim * sw - tq
        inv_h = 1.0 / h
        norm = sigma
        for _ in range(dim):
            norm *= inv_h
        H[i] = h + s_acc
        rho[i] = (swh - s_acc * inv_h * th) * norm
        if grad:
            g = norm * inv_h * inv_h / rho[i]   # sigma / h^(d+2) / rho_a
            div[i] = -sd * g
            curl[i] = curl_norm(c0, c1, c2) * g
        # zeta = 0 where the closure did not set H_a (its root lies beyond h_search: the
        # driver widens, or at the cap H_a = h_search does not follow rho_a)
        zeta[i] = th / tq if (tq > 0.0 and done) else 0.0
