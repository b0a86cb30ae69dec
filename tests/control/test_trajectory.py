"""The minimum-jerk forms agree: the unit basis, the scalar profile with its derivatives (held
against finite differences) and the Cartesian reference."""

import numpy as np
import pytest

from pbhw.control.trajectory import min_jerk, min_jerk_basis, min_jerk_profile

S = np.linspace(-0.2, 1.2, 141)


def test_basis_profile_and_cartesian_reference_agree() -> None:
    m, dm, ddm = np.array([min_jerk_profile(float(s)) for s in S]).T
    assert np.allclose(min_jerk_basis(S), m, rtol=0, atol=1e-15)
    T, p0, p1 = 2.0, np.array([0.1, -0.2, 0.3]), np.array([0.4, 0.0, 0.1])
    for s, mi, dmi, ddmi in zip(S, m, dm, ddm, strict=True):
        p, v, a = min_jerk(p0, p1, T, float(s) * T)
        assert p == pytest.approx(p0 + mi * (p1 - p0), abs=1e-15)
        assert v == pytest.approx(dmi * (p1 - p0) / T, abs=1e-14)
        assert a == pytest.approx(ddmi * (p1 - p0) / T**2, abs=1e-13)
    assert (m[0], m[-1], dm[0], dm[-1], ddm[-1]) == (0.0, 1.0, 0.0, 0.0, 0.0)


def test_profile_derivatives_match_finite_differences() -> None:
    h = 1e-6
    for s in np.linspace(0.01, 0.99, 50):
        m_lo, dm_lo, _ = min_jerk_profile(s - h)
        m_hi, dm_hi, _ = min_jerk_profile(s + h)
        _, dm, ddm = min_jerk_profile(s)
        assert dm == pytest.approx((m_hi - m_lo) / (2 * h), abs=1e-7)
        assert ddm == pytest.approx((dm_hi - dm_lo) / (2 * h), abs=1e-6)
