"""Small numeric helpers shared by the laws (numpy only, kernel-compatible).

Kernel-compatible means: plain functions of float64 arrays and scalars that run unchanged in
CPython and under ``numba.njit`` (see ``flightstack.accel``).
"""

import numpy as np

#: Denominator floor of :func:`safe_div` (dimension of whatever is divided).
EPS_DIV = 1e-9


def sig(x, a):
    """``sig^a(x) = |x|^a sign(x)`` elementwise (the paper's Notations)."""
    # sig^a(x) = [|x_1|^a sign(x_1), ..., |x_n|^a sign(x_n)]
    return np.sign(x) * np.abs(x) ** a


def safe_div(num, den, eps=EPS_DIV):
    """Elementwise ``num / den`` with ``|den|`` floored at ``eps`` (sign kept, 0 counts as +)."""
    den_safe = np.where(np.abs(den) < eps, np.where(den < 0.0, -eps, eps), den)
    return num / den_safe


def safe_div_scalar(num, den, eps=EPS_DIV):
    """:func:`safe_div` on two floats (the same floor, the same division)."""
    if abs(den) < eps:
        den = -eps if den < 0.0 else eps
    return num / den


def clip_norm(v, vmax):
    """Scale the 3-vector ``v`` down to norm ``vmax`` if it is longer."""
    n = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n > vmax and n > 0.0:
        return v * (vmax / n)
    return v.copy()
