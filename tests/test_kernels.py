"""Kernels: moments, continuity at q = 1, dW/dr against finite differences, the
coefficients of DESIGN.md's table, in 1D, 2D and 3D for all nine kernels."""
from fractions import Fraction

import numpy as np
import pytest
from scipy.integrate import quad

from psph.kernels import DIMENSIONS, KERNELS, get_kernel, p_coefficients

SURFACE = {1: 2.0, 2: 2.0 * np.pi, 3: 4.0 * np.pi}
ALL = [(k, d) for k in KERNELS for d in DIMENSIONS]


def moment(kern, k, H=1.0):
    """int r^k W d^d r (radial quadrature, split where the polynomial is smooth)."""
    d = kern.dim
    f = lambda r: SURFACE[d] * r ** (d - 1 + k) * float(kern.w(r, H))
    return quad(f, 0.0, H, epsabs=1e-14, epsrel=1e-13, limit=200)[0]


@pytest.mark.parametrize("name,dim", ALL)
def test_moments(name, dim):
    kern = get_kernel(name, dim)
    H = 0.7
    assert moment(kern, 0, H) == pytest.approx(1.0, abs=1e-10)
    order = int(name[3])
    for k in range(2, order, 2):  # vanishing moments of a p-th order kernel
        assert abs(moment(kern, k, H)) < 1e-10 * H ** k
    if order < 6:  # the first non-vanishing moment is really there
        assert abs(moment(kern, order, H)) > 1e-4 * H ** order


@pytest.mark.parametrize("name,dim", ALL)
def test_continuous_at_support(name, dim):
    kern = get_kernel(name, dim)
    H = 1.3
    for eps in (1e-4, 1e-6):
        r = H * (1 - eps)
        assert abs(kern.w(r, H)) < 1e3 * eps ** 3 * kern.w(0.0, H)
        assert abs(kern.dw_dr(r, H)) < 1e3 * eps ** 2 * kern.w(0.0, H) / H
    assert kern.w(H, H) == 0.0 and kern.w(2 * H, H) == 0.0 and kern.dw_dr(H, H) == 0.0


@pytest.mark.parametrize("name,dim", ALL)
def test_derivative_matches_finite_differences(name, dim):
    kern = get_kernel(name, dim)
    H = 0.9
    r = np.linspace(0.01, 0.99, 97) * H
    h = 1e-6 * H
    fd = (kern.w(r + h, H) - kern.w(r - h, H)) / (2 * h)
    scale = np.abs(kern.dw_dr(r, H)).max()
    np.testing.assert_allclose(kern.dw_dr(r, H), fd, rtol=0, atol=1e-7 * scale)
    assert kern.f(0.0, H) == pytest.approx(kern.f(1e-8 * H, H), rel=1e-6)  # regular at 0


@pytest.mark.parametrize("name,dim", ALL)
def test_self_value(name, dim):
    kern = get_kernel(name, dim)
    assert kern.w0(2.0) == pytest.approx(float(kern.w(0.0, 2.0)), rel=1e-14)


TABLE = {  # DESIGN.md section 2: (A, B[, C])
    (1, "C2O4"): (Fraction(21, 13), Fraction(-84, 13)),
    (1, "C4O4"): (Fraction(30, 19), Fraction(-165, 19)),
    (1, "C6O4"): (Fraction(39, 25), Fraction(-273, 25)),
    (1, "C4O6"): (2.082086047, -25.58534204, 51.44728237),
    (1, "C6O6"): (2.032689459, -30.99652661, 76.01357514),
    (3, "C2O4"): (Fraction(50, 17), Fraction(-165, 17)),
    (3, "C4O4"): (Fraction(65, 23), Fraction(-273, 23)),
    (3, "C6O4"): (Fraction(80, 29), Fraction(-408, 29)),
    (3, "C4O6"): (5.610972283, -51.53350128, 90.56116205),
    (3, "C6O6"): (5.350326113, -58.64283742, 121.5851654),
}


@pytest.mark.parametrize("dim,name", sorted(TABLE))
def test_coefficients_match_design_table(dim, name):
    got = p_coefficients(name, dim)
    want = TABLE[(dim, name)]
    assert len(got) == len(want)
    for g, w in zip(got, want):
        if isinstance(w, Fraction):
            assert g == w
        else:
            assert float(g) == pytest.approx(w, rel=2e-9)


def test_classical_kernels_are_positive_and_high_order_change_sign():
    for dim in DIMENSIONS:
        for name in KERNELS:
            w = get_kernel(name, dim).w(np.linspace(0, 0.999, 500), 1.0)
            if name.endswith("O2"):
                assert (w > 0).all()
            else:
                assert (w < 0).any()


def test_unknown_kernel_is_rejected():
    with pytest.raises(ValueError, match="C4O4"):
        get_kernel("C5O4", 3)
