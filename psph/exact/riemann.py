"""Exact Riemann solver for the 1D Euler equations of an ideal gas.

Follows E. F. Toro, "Riemann Solvers and Numerical Methods for Fluid
Dynamics", 3rd ed., Springer 2009, chapter 4:

* star pressure from Newton iteration on f(p) = f_L(p) + f_R(p) + (u_R - u_L)
  with f_K of eqs. (4.6)/(4.7) and derivative (4.37);
* star velocity u* = (u_L + u_R)/2 + (f_R(p*) - f_L(p*))/2, eq. (4.9);
* sampling of the self-similar solution in S = (x - x0)/t, sec. 4.5;
* vacuum generation when (Delta u)_crit = 2 (a_L + a_R)/(gamma - 1) <= u_R - u_L,
  the pressure positivity condition (4.40), sampled as in sec. 4.6.

States are ``(rho, u, p)`` tuples; output arrays are named rho, v, p, e with
specific internal energy e = p / ((gamma - 1) rho) (set to 0 in vacuum).
"""

import numpy as np

__all__ = ["star_state", "riemann_exact", "wave_positions"]

_TOL = 1e-14      # relative change in p that ends the Newton iteration
_MAXITER = 100


def _check_state(state, name, gamma):
    rho, u, p = (float(q) for q in state)
    if not (rho > 0.0 and p > 0.0):
        raise ValueError(f"{name} state needs rho > 0 and p > 0, got rho={rho}, p={p}"
                         " (initial vacuum is not supported)")
    if not np.isfinite(u):
        raise ValueError(f"{name} state velocity must be finite, got u={u}")
    return rho, u, p, np.sqrt(gamma * p / rho)


def _check_gamma(gamma):
    if not gamma > 1.0:
        raise ValueError(f"gamma must be > 1, got {gamma}")
    return float(gamma)


def _f_K(p, rho, pK, a, gamma):
    """Toro (4.6)/(4.7): velocity change across the K wave and its derivative (4.37)."""
    if p > pK:  # shock: Rankine-Hugoniot
        A = 2.0 / ((gamma + 1.0) * rho)
        B = (gamma - 1.0) / (gamma + 1.0) * pK
        q = np.sqrt(A / (p + B))
        return (p - pK) * q, q * (1.0 - 0.5 * (p - pK) / (p + B))
    # rarefaction: isentropic, Riemann invariant
    r = (p / pK) ** ((gamma - 1.0) / (2.0 * gamma))
    return 2.0 * a / (gamma - 1.0) * (r - 1.0), (p / pK) ** (-(gamma + 1.0) / (2.0 * gamma)) / (rho * a)


def _guess(L, R, gamma):
    """Adaptive initial pressure, Toro sec. 9.5.1 / 4.3.2 (PVRS, TRRS, TSRS)."""
    rL, uL, pL, aL = L
    rR, uR, pR, aR = R
    p_pv = max(0.0, 0.5 * (pL + pR) - 0.125 * (uR - uL) * (rL + rR) * (aL + aR))
    if p_pv <= min(pL, pR):
        # two-rarefaction approximation (4.46): exact if both waves are rarefactions
        z = (gamma - 1.0) / (2.0 * gamma)
        num = aL + aR - 0.5 * (gamma - 1.0) * (uR - uL)
        return (num / (aL / pL**z + aR / pR**z)) ** (1.0 / z)
    # two-shock approximation (4.47) evaluated at the PVRS guess
    gL = np.sqrt(2.0 / ((gamma + 1.0) * rL) / (p_pv + (gamma - 1.0) / (gamma + 1.0) * pL))
    gR = np.sqrt(2.0 / ((gamma + 1.0) * rR) / (p_pv + (gamma - 1.0) / (gamma + 1.0) * pR))
    return (gL * pL + gR * pR - (uR - uL)) / (gL + gR)


def _star(L, R, gamma):
    rL, uL, pL, aL = L
    rR, uR, pR, aR = R
    du = uR - uL
    # Pressure positivity condition (4.40): f(0) >= 0 means the rarefactions
    # cannot be joined at positive pressure, so a vacuum opens between them.
    if 2.0 * (aL + aR) / (gamma - 1.0) <= du:
        return 0.0, np.nan
    p = max(_guess(L, R, gamma), _TOL * min(pL, pR))
    for _ in range(_MAXITER):
        fL, dL = _f_K(p, rL, pL, aL, gamma)
        fR, dR = _f_K(p, rR, pR, aR, gamma)
        p_new = p - (fL + fR + du) / (dL + dR)
        # f is increasing and concave, so Newton from below converges
        # monotonically; an overshoot below zero is clipped back to p > 0.
        p_new = max(p_new, _TOL * min(pL, pR))
        done = abs(p_new - p) <= _TOL * 0.5 * (p_new + p)
        p = p_new
        if done:
            break
    else:
        raise RuntimeError("Newton iteration for p* did not converge")
    fL, _ = _f_K(p, rL, pL, aL, gamma)
    fR, _ = _f_K(p, rR, pR, aR, gamma)
    return float(p), float(0.5 * (uL + uR) + 0.5 * (fR - fL))


def star_state(left, right, gamma):
    """Star-region pressure and velocity (p*, u*), Toro eqs. (4.5), (4.9).

    Returns ``(0.0, nan)`` when the data generate a vacuum (condition (4.40)):
    there is no star region then, only two rarefactions bounding the vacuum.
    """
    gamma = _check_gamma(gamma)
    return _star(_check_state(left, "left", gamma), _check_state(right, "right", gamma), gamma)


def _sample_left(S, K, p_star, u_edge, gamma):
    """Solution left of the contact (S <= u_edge), Toro sec. 4.5.1, Fig. 4.14.

    The right side is sampled with the same function on the mirrored problem
    (x -> -x: u -> -u, S -> -S).  For vacuum generation p_star = 0 and u_edge
    is the vacuum front speed u_L + 2 a_L/(gamma - 1); the star region is then empty.
    """
    rK, uK, pK, aK = K
    g1, g2 = (gamma - 1.0) / (gamma + 1.0), (gamma - 1.0) / (2.0 * gamma)
    rho = np.full_like(S, rK)
    v = np.full_like(S, uK)
    p = np.full_like(S, pK)
    if p_star > pK:
        # shock, speed (4.52); the star density follows from (4.50)
        S_K = uK - aK * np.sqrt((gamma + 1.0) / (2.0 * gamma) * p_star / pK + g2)
        r_star = rK * (p_star / pK + g1) / (g1 * p_star / pK + 1.0)
        star = S >= S_K
    else:
        # rarefaction: head (4.55), tail (4.56), isentropic star density (4.53)
        r_star = rK * (p_star / pK) ** (1.0 / gamma)
        S_head = uK - aK
        S_tail = u_edge - aK * (p_star / pK) ** g2
        star = S >= S_tail
        fan = (S > S_head) & ~star
        # fan state (4.56): left Riemann invariant carried through the fan
        base = 2.0 / (gamma + 1.0) + g1 / aK * (uK - S[fan])
        rho[fan] = rK * base ** (2.0 / (gamma - 1.0))
        v[fan] = 2.0 / (gamma + 1.0) * (aK + 0.5 * (gamma - 1.0) * uK + S[fan])
        p[fan] = pK * base ** (2.0 * gamma / (gamma - 1.0))
    rho[star], v[star], p[star] = r_star, u_edge, p_star
    return rho, v, p


def _mirror(K):
    rK, uK, pK, aK = K
    return rK, -uK, pK, aK


def _edges(L, R, p_star, u_star, gamma):
    """Speeds bounding the left and right sampling domains (equal to u* unless vacuum)."""
    if p_star > 0.0:
        return u_star, u_star
    # vacuum fronts, Toro (4.76)/(4.79)
    return L[1] + 2.0 * L[3] / (gamma - 1.0), R[1] - 2.0 * R[3] / (gamma - 1.0)


def riemann_exact(x, t, left, right, gamma, x0=0.5):
    """Sample the exact solution at positions ``x`` and time ``t``.

    Returns a dict of numpy arrays ``rho, v, p, e`` (plus scalars ``p_star``,
    ``u_star``).  At t = 0 the initial step is returned (x < x0 is left).
    Generated vacuum is returned as rho = p = e = v = 0.
    """
    gamma = _check_gamma(gamma)
    L, R = _check_state(left, "left", gamma), _check_state(right, "right", gamma)
    if t < 0:
        raise ValueError(f"t must be >= 0, got {t}")
    x = np.atleast_1d(np.asarray(x, dtype=float))
    p_star, u_star = _star(L, R, gamma)
    rho, v, p = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
    if t == 0:
        lm = x < x0
        for m, K in ((lm, L), (~lm, R)):
            rho[m], v[m], p[m] = K[0], K[1], K[2]
    else:
        S = (x - x0) / t
        uL_edge, uR_edge = _edges(L, R, p_star, u_star, gamma)
        lm, rm = S <= uL_edge, S > uR_edge   # in between: vacuum (only if p* = 0)
        rho[lm], v[lm], p[lm] = _sample_left(S[lm], L, p_star, uL_edge, gamma)
        rr, vr, pr = _sample_left(-S[rm], _mirror(R), p_star, -uR_edge, gamma)
        rho[rm], v[rm], p[rm] = rr, -vr, pr
    e = np.divide(p, (gamma - 1.0) * rho, out=np.zeros_like(p), where=rho > 0)
    return {"rho": rho, "v": v, "p": p, "e": e, "p_star": p_star, "u_star": u_star}


def wave_positions(left, right, gamma, t, x0=0.5):
    """Positions at time t of the waves that exist.

    Keys: ``left_head``/``left_tail`` (left rarefaction) or ``left_shock``;
    ``contact``; ``right_tail``/``right_head`` or ``right_shock``.  With vacuum
    generation there is no contact and ``left_tail``/``right_tail`` are the
    vacuum fronts.  Speeds from Toro (4.52), (4.55), (4.56), (4.59)-(4.64).
    """
    gamma = _check_gamma(gamma)
    L, R = _check_state(left, "left", gamma), _check_state(right, "right", gamma)
    p_star, u_star = _star(L, R, gamma)
    uL_edge, uR_edge = _edges(L, R, p_star, u_star, gamma)
    g2 = (gamma - 1.0) / (2.0 * gamma)
    out = {}
    for side, K, sgn, u_edge in (("left", L, -1.0, uL_edge), ("right", R, 1.0, uR_edge)):
        _, uK, pK, aK = K
        # sgn = -1 for left-running waves: they move at u - a, u* - a*.
        if p_star > pK:
            out[f"{side}_shock"] = uK + sgn * aK * np.sqrt((gamma + 1.0) / (2.0 * gamma) * p_star / pK + g2)
        else:
            out[f"{side}_head"] = uK + sgn * aK
            out[f"{side}_tail"] = u_edge + sgn * aK * (p_star / pK) ** g2
    if p_star > 0.0:
        out["contact"] = u_star
    # ordered left to right, so that consecutive keys bound the solution regions
    return dict(sorted(((k, float(x0 + s * t)) for k, s in out.items()), key=lambda kv: kv[1]))
