"""The minimum-jerk trajectory: the rest-to-rest profile 10 s³ − 15 s⁴ + 6 s⁵ (zero velocity and
acceleration at both ends), as a unit profile for DMP bases and scripted moves, and as a
Cartesian reference (position, velocity, acceleration) for the controller.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from pbhw.samples import FloatArray


def min_jerk_basis(s: ArrayLike) -> FloatArray:
    """The unit minimum-jerk profile m(s) = 10 s³ − 15 s⁴ + 6 s⁵ for s clipped to [0, 1],
    elementwise (a DMP's ψ_0 basis over many phases at once)."""
    u: FloatArray = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return np.asarray(u**3 * (10.0 - 15.0 * u + 6.0 * u**2), dtype=float)


def min_jerk_profile(s: float) -> tuple[float, float, float]:
    """m(s) of :func:`min_jerk_basis` and its first two derivatives with respect to s, for one
    s clipped to [0, 1] (the derivatives are zero outside (0, 1)). Plain floats: it runs every
    control tick of a scripted move, where NumPy's per-call overhead would dominate."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (
        s**3 * (10.0 - 15.0 * s + 6.0 * s**2),
        30.0 * s**2 * (1.0 - s) ** 2,
        60.0 * s * (1.0 - s) * (1.0 - 2.0 * s),
    )


def min_jerk(p0: FloatArray, p1: FloatArray, T_s: float, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position [m], velocity [m/s] and acceleration [m/s²] of the minimum-jerk path p0 → p1 over
    ``T_s`` [s] at ``t_s`` [s] (held at p1 after T_s).

    The same profile as :func:`min_jerk_basis`, written in its expanded form: evaluation runs
    are compared bit for bit across versions, and the two forms differ in the last bit."""
    s = min(max(t_s / T_s, 0.0), 1.0)
    pos = 10 * s**3 - 15 * s**4 + 6 * s**5
    vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / T_s
    acc = (60 * s - 180 * s**2 + 120 * s**3) / T_s**2
    d = p1 - p0
    return p0 + pos * d, vel * d, acc * d


def rotation_angle_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    """The angle [deg] of the rotation between the orientations ``R_a`` and ``R_b`` (3, 3)."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
