"""Wendland kernels CkOp and their high-order (sign-changing) variants.

Name ``CkOp``: Wendland base Ck (k = 2, 4, 6), order of accuracy p (2 = classical,
4, 6).  With ``q = r / H`` (H is the support radius, W = 0 for q >= 1)

    W(r) = sigma_d / H^d * P(q^2) * w(q),

``w`` the Wendland function of Dehnen & Aly (2012, MNRAS 425, 1068, table 1) with its
normalisation ``sigma_d``, and ``P = 1`` (O2), ``A + B q^2`` (O4), ``A + B q^2 + C q^4``
(O6).  The coefficients of P follow from the moment conditions in d dimensions,

    int W d^dr = 1,   int r^2 W d^dr = 0   (and int r^4 W d^dr = 0 for O6),

solved here once in exact rational arithmetic.  This module is the single source of
truth for kernel coefficients: the numba and CUDA backends evaluate the same
polynomials, taken from :func:`get_kernel`.

Evaluation form (stable near q = 1, no cancellation of large expanded coefficients):

    W(q)      = sigma_d (1 - q)^n Q(q) / H^d
    dW/dr / r = sigma_d (1 - q)^(n-1) G(q) / H^(d+2)

with ``Q = P(q^2) * poly(q)`` and ``G = (-n Q + (1 - q) Q') / q`` (a polynomial: every
Wendland function has w'(0) = 0).  ``grad_a W_ab = (dW/dr / r) r_ab`` needs no division
by r, so the pair loops are regular at r = 0.
"""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
import math

import numpy as np

BASES = ("C2", "C4", "C6")
ORDERS = (2, 4, 6)
KERNELS = tuple(f"{b}O{p}" for b in BASES for p in ORDERS)
DIMENSIONS = (1, 2, 3)

# Wendland functions: exponent n of (1 - q) and the polynomial factor, lowest power
# first.  Dehnen & Aly (2012) table 1.  d = 2 and 3 share the same functions.
_WENDLAND = {
    (1, "C2"): (3, (1, 3)),
    (1, "C4"): (5, (1, 5, 8)),
    (1, "C6"): (7, (1, 7, 19, 21)),
    (3, "C2"): (4, (1, 4)),
    (3, "C4"): (6, (1, 6, Fraction(35, 3))),
    (3, "C6"): (8, (1, 8, 25, 32)),
}
# sigma_d as (rational factor, power of 1/pi).
_SIGMA = {
    (1, "C2"): (Fraction(5, 4), 0), (1, "C4"): (Fraction(3, 2), 0),
    (1, "C6"): (Fraction(55, 32), 0),
    (2, "C2"): (Fraction(7), 1), (2, "C4"): (Fraction(9), 1),
    (2, "C6"): (Fraction(78, 7), 1),
    (3, "C2"): (Fraction(21, 2), 1), (3, "C4"): (Fraction(495, 32), 1),
    (3, "C6"): (Fraction(1365, 64), 1),
}
# Surface of the unit sphere in d dimensions as (rational factor, power of pi).
_SURFACE = {1: (Fraction(2), 0), 2: (Fraction(2), 1), 3: (Fraction(4), 1)}


def _pmul(a, b):
    out = [Fraction(0)] * (len(a) + len(b) - 1)
    for i, ai in enumerate(a):
        for j, bj in enumerate(b):
            out[i + j] += ai * bj
    return out


def _one_minus_q_pow(n):
    out = [Fraction(1)]
    for _ in range(n):
        out = _pmul(out, [Fraction(1), Fraction(-1)])
    return out


def _radial_moment(d, base, k):
    """sigma_d * S_d * int_0^1 q^(d-1+k) w(q) dq, exact; the pi factors cancel."""
    n, poly = _WENDLAND[(1 if d == 1 else 3, base)]
    w = _pmul(_one_minus_q_pow(n), [Fraction(c) for c in poly])
    integral = sum(c / (i + d + k) for i, c in enumerate(w))
    s_fac, s_pi = _SIGMA[(d, base)]
    a_fac, a_pi = _SURFACE[d]
    assert s_pi == a_pi  # sigma ~ 1/pi^k and S_d ~ pi^k: the product is rational
    return s_fac * a_fac * integral


def _solve_exact(matrix, rhs):
    """Gauss elimination on Fractions (at most 3 x 3)."""
    n = len(rhs)
    a = [list(row) + [r] for row, r in zip(matrix, rhs)]
    for col in range(n):
        piv = next(r for r in range(col, n) if a[r][col] != 0)
        a[col], a[piv] = a[piv], a[col]
        for r in range(n):
            if r != col and a[r][col] != 0:
                f = a[r][col] / a[col][col]
                a[r] = [x - f * y for x, y in zip(a[r], a[col])]
    return [a[i][n] / a[i][i] for i in range(n)]


@lru_cache(maxsize=None)
def p_coefficients(name: str, d: int) -> tuple[Fraction, ...]:
    """Exact coefficients (A, B, ...) of P(q^2) from the moment conditions."""
    base, order = _parse(name)
    m = order // 2  # number of coefficients
    # Row i: int q^(2i) W = delta_i0, i.e. sum_j c_j M_(2j + 2i) = delta_i0.
    matrix = [[_radial_moment(d, base, 2 * (i + j)) for j in range(m)] for i in range(m)]
    rhs = [Fraction(1)] + [Fraction(0)] * (m - 1)
    return tuple(_solve_exact(matrix, rhs))


def _parse(name):
    if name not in KERNELS:
        raise ValueError(f"unknown kernel {name!r}; allowed: {', '.join(KERNELS)}")
    return name[:2], int(name[3])


@dataclass(frozen=True)
class Kernel:
    """A kernel in d dimensions, as the polynomials the backends evaluate.

    ``q_coef`` and ``g_coef`` are float64 arrays, lowest power first; ``n`` is the
    exponent of (1 - q); ``sigma`` the normalisation constant (pi included).
    """
    name: str
    dim: int
    n: int
    sigma: float
    q_coef: np.ndarray
    g_coef: np.ndarray
    p_coef: tuple  # exact A, B[, C] of P(q^2)

    # numpy reference evaluation -----------------------------------------------
    def w(self, r, H):
        """W(r) for support radius H."""
        q = np.asarray(r, dtype=float) / H
        qc = np.minimum(q, 1.0)
        val = self.sigma * (1.0 - qc) ** self.n * np.polynomial.polynomial.polyval(qc, self.q_coef)
        return np.where(q < 1.0, val, 0.0) / H ** self.dim

    def dw_dr(self, r, H):
        """dW/dr."""
        return self.f(r, H) * np.asarray(r, dtype=float)

    def f(self, r, H):
        """dW/dr / r, regular at r = 0: grad_a W_ab = f(r_ab) r_ab."""
        q = np.asarray(r, dtype=float) / H
        qc = np.minimum(q, 1.0)
        val = self.sigma * (1.0 - qc) ** (self.n - 1) * np.polynomial.polynomial.polyval(qc, self.g_coef)
        return np.where(q < 1.0, val, 0.0) / H ** (self.dim + 2)

    def w0(self, H):
        """Self contribution W(0)."""
        return self.sigma * self.q_coef[0] / H ** self.dim

    def packed(self):
        """(n, sigma, Q coefficients, G coefficients) for the compiled backends."""
        return self.n, self.sigma, self.q_coef.copy(), self.g_coef.copy()


@lru_cache(maxsize=None)
def get_kernel(name: str, dim: int) -> Kernel:
    """The kernel ``name`` (e.g. 'C4O4') in ``dim`` dimensions."""
    base, _ = _parse(name)
    if dim not in DIMENSIONS:
        raise ValueError(f"unknown dimension {dim!r}; allowed: 1, 2, 3")
    n, poly = _WENDLAND[(1 if dim == 1 else 3, base)]
    pc = p_coefficients(name, dim)
    p_poly = []  # P(q^2) as a polynomial in q
    for c in pc:
        p_poly += [c, Fraction(0)]
    Q = _pmul(p_poly[:-1], [Fraction(c) for c in poly])
    dQ = [i * c for i, c in enumerate(Q)][1:] + [Fraction(0)]
    # R = -n Q + (1 - q) Q' ; R(0) = 0 exactly, so G = R / q.
    one_minus_q_dQ = _pmul([Fraction(1), Fraction(-1)], dQ)
    R = [-n * a + b for a, b in zip(Q + [Fraction(0)] * 2, one_minus_q_dQ + [Fraction(0)])]
    assert R[0] == 0, (name, dim)
    G = R[1:]
    while len(Q) > 1 and Q[-1] == 0:
        Q.pop()
    while len(G) > 1 and G[-1] == 0:
        G.pop()
    s_fac, s_pi = _SIGMA[(dim, base)]
    sigma = float(s_fac) / math.pi ** s_pi
    return Kernel(name, dim, n, sigma, np.array([float(c) for c in Q]),
                  np.array([float(c) for c in G]), pc)
