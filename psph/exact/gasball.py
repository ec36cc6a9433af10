"""Exact homologous free expansion of a uniform gas ball into vacuum.

Self-similar solution used as an SPH test in Davydov et al., Commun. Comput.
Phys. 38(2), 439 (2025).  A ball of radius R0, uniform density rho0 and
parabolic pressure p0 (1 - xi^2) starting from rest expands with velocity
linear in r, staying uniform in density.  With xi = r / R(t):

    v   = r Rdot / R,
    rho = rho0 (R0/R)^3                              (xi < 1, 0 outside),
    p   = p0 (R0/R)^(3 gamma) (1 - xi^2),
    e   = p / ((gamma - 1) rho) = U^2 (3/4) y (1 - xi^2),   y = (R0/R)^(3(gamma-1)),

and energy conservation fixes the radius:

    Rdot^2 = U^2 (1 - y),      U^2 = 4 p0 / (3 (gamma - 1) rho0).

For gamma = 5/3 (3(gamma-1) = 2) this integrates to R = sqrt(R0^2 + U^2 t^2).
Otherwise t(R) = int_{R0}^{R} dR'/Rdot(R') is evaluated by quadrature and
inverted with a bracketing root finder.
"""

import numpy as np
from scipy.integrate import quad
from scipy.optimize import brentq

__all__ = ["GasBall"]


class GasBall:
    """Free expansion of a gas ball; see the module docstring for the equations.

    ``force_quadrature=True`` uses the quadrature path even for gamma = 5/3
    (to test it against the explicit formula).
    """

    def __init__(self, R0=1.0, rho0=1.0, p0=1.0, gamma=1.4, force_quadrature=False):
        if not (R0 > 0 and rho0 > 0 and p0 > 0):
            raise ValueError(f"GasBall needs R0, rho0, p0 > 0, got {R0}, {rho0}, {p0}")
        if not gamma > 1:
            raise ValueError(f"gamma must be > 1, got {gamma}")
        self.R0, self.rho0, self.p0, self.gamma = float(R0), float(rho0), float(p0), float(gamma)
        self.k = 3.0 * (self.gamma - 1.0)   # exponent of y = (R0/R)^k
        self.explicit = abs(self.gamma - 5.0 / 3.0) < 1e-14 and not force_quadrature

    @property
    def U(self):
        """Asymptotic expansion speed of the surface, U = sqrt(4 p0 / (3 (gamma-1) rho0))."""
        return np.sqrt(4.0 * self.p0 / (3.0 * (self.gamma - 1.0) * self.rho0))

    def _one_minus_y(self, R):
        # 1 - (R0/R)^k without cancellation near R = R0
        return -np.expm1(-self.k * np.log(R / self.R0))

    def _t_of_R(self, R):
        """t(R) = int dR'/Rdot with R' = R0 + s^2, which removes the 1/sqrt(R'-R0) singularity."""
        R0, k, U = self.R0, self.k, self.U

        def integrand(s):
            if s == 0.0:  # limit: 1 - y ~ k s^2 / R0
                return 2.0 * np.sqrt(R0 / k) / U
            return 2.0 * s / (U * np.sqrt(-np.expm1(-k * np.log1p(s * s / R0))))

        return quad(integrand, 0.0, np.sqrt(R - R0), epsabs=0.0, epsrel=1e-13, limit=200)[0]

    def _R_scalar(self, t):
        if t < 0:
            raise ValueError(f"t must be >= 0, got {t}")
        if t == 0:
            return self.R0
        if self.explicit:
            return np.sqrt(self.R0**2 + (self.U * t) ** 2)
        # Rdot <= U, so R(t) lies in [R0, R0 + U t]
        return brentq(lambda R: self._t_of_R(R) - t, self.R0, self.R0 + self.U * t,
                      xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)

    def R(self, t):
        """Ball radius R(t); scalar or array t."""
        t = np.asarray(t, dtype=float)
        out = np.array([self._R_scalar(ti) for ti in t.ravel()]).reshape(t.shape)
        return out[()] if out.ndim == 0 else out

    def Rdot(self, t):
        """Surface velocity Rdot = U sqrt(1 - (R0/R)^(3(gamma-1))) (expanding, > 0)."""
        return self.U * np.sqrt(self._one_minus_y(self.R(t)))

    def _e(self, xi, R):
        y = (self.R0 / R) ** self.k
        return np.where(xi < 1.0, self.p0 / ((self.gamma - 1.0) * self.rho0) * y * (1.0 - xi**2), 0.0)

    def e_exact(self, xi, t):
        """Specific internal energy e(xi, t) = p0/((gamma-1) rho0) (R0/R)^(3(gamma-1)) (1 - xi^2), 0 for xi >= 1."""
        return self._e(np.asarray(xi, dtype=float), self.R(t))

    def profiles(self, r, t):
        """Profiles rho, v_r, p, e at radii r and scalar time t; all 0 outside the ball."""
        r = np.asarray(r, dtype=float)
        R = self.R(t)
        Rdot = self.U * np.sqrt(self._one_minus_y(R))
        xi = r / R
        inside = xi < 1.0
        rho = np.where(inside, self.rho0 * (self.R0 / R) ** 3, 0.0)
        v_r = np.where(inside, r * Rdot / R, 0.0)
        p = np.where(inside, self.p0 * (self.R0 / R) ** (3.0 * self.gamma) * (1.0 - xi**2), 0.0)
        return {"rho": rho, "v_r": v_r, "p": p, "e": self._e(xi, R)}
